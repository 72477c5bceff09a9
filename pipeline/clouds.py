"""Point-cloud files (PLY, PCD, XYZ, LAS) and ROS 2 PointCloud2 messages -> (N,3) float64 arrays."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

_PC2_TYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32, 7: np.float32,
              8: np.float64}


class CloudError(ValueError):
    """A cloud that cannot be used; one line naming the file and the problem."""


def read_cloud(path: str | Path) -> np.ndarray:
    """Read a PLY, PCD, XYZ (text x y z ...) or LAS file; errors on a missing, empty or non-finite cloud."""
    path = Path(path)
    if not path.is_file():
        raise CloudError(f"{path}: no such file")
    ext = path.suffix.lower()
    try:
        if ext in (".xyz", ".txt", ".csv"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # an empty file: reported below, on one line
                pts = np.loadtxt(path, delimiter="," if ext == ".csv" else None, ndmin=2, usecols=(0, 1, 2))
        elif ext == ".las":
            import laspy
            las = laspy.read(path)
            pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], 1)
        elif ext in (".ply", ".pcd"):
            import open3d as o3d
            pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
            pts = np.asarray(pc.points)
        else:
            raise CloudError(f"{path}: unknown cloud format '{ext}' (PLY, PCD, XYZ, LAS)")
    except CloudError:
        raise
    except Exception as exc:  # a parser's own message, kept on one line
        raise CloudError(f"{path}: cannot read ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if pts.size == 0 or len(pts) == 0:
        raise CloudError(f"{path}: the cloud is empty")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise CloudError(f"{path}: {int(bad.sum())} of {len(pts)} points have NaN or infinite coordinates")
    return np.asarray(pts, np.float64)


def pointcloud2_xyz(msg) -> np.ndarray:
    """x, y, z of a sensor_msgs/PointCloud2 as an (N,3) array (non-finite points dropped)."""
    fields = {f.name: f for f in msg.fields}
    for k in ("x", "y", "z"):
        if k not in fields:
            raise ValueError(f"PointCloud2 has no field '{k}'")
    n = msg.width * msg.height
    dt = np.dtype({"names": ["x", "y", "z"],
                   "formats": [_PC2_TYPES[fields[k].datatype] for k in ("x", "y", "z")],
                   "offsets": [fields[k].offset for k in ("x", "y", "z")], "itemsize": msg.point_step})
    if msg.is_bigendian:
        dt = dt.newbyteorder(">")
    rec = np.frombuffer(np.asarray(msg.data, np.uint8).tobytes(), dtype=dt, count=n)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    return pts[np.isfinite(pts).all(axis=1)]
