"""Point-cloud files (PLY, PCD, XYZ, LAS) and ROS 2 PointCloud2 messages -> (N,3) float64 arrays."""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

_PC2_TYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32, 7: np.float32,
              8: np.float64}
_PC2_NAMES = {1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16", 5: "INT32", 6: "UINT32", 7: "FLOAT32", 8: "FLOAT64"}
_PC2_FLOATS = (7, 8)
_HEADER_BYTES = 65536  # a PLY or PCD header must end within this many bytes


class CloudError(ValueError):
    """A cloud that cannot be used; one line naming the file and the problem."""


def _declared_points(path: Path, ext: str) -> int:
    """Points a PLY or PCD header declares, checked against what the file's size can hold (a header that
    claims 10^12 points must not make the parser allocate them)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(_HEADER_BYTES)
    end = head.find(b"end_header" if ext == ".ply" else b"\nDATA ")
    if ext == ".ply" and not head.startswith(b"ply"):
        raise CloudError(f"{path}: not a PLY file (no 'ply' at its start)")
    if end < 0:
        raise CloudError(f"{path}: no {'end_header' if ext == '.ply' else 'DATA'} line in its first "
                         f"{_HEADER_BYTES // 1024} KiB: not a {ext[1:].upper()} header")
    lines = [ln.split() for ln in head[:end + 40].decode("latin-1").splitlines()]
    n, factor = None, 1
    for parts in lines:
        if ext == ".ply" and parts[:2] == ["element", "vertex"] and len(parts) == 3:
            n = parts[2]
        elif ext == ".pcd" and parts[:1] == ["POINTS"] and len(parts) == 2:
            n = parts[1]
        elif ext == ".pcd" and parts[:1] == ["DATA"] and parts[1:2] == ["binary_compressed"]:
            factor = 256  # LZF: a compressed file may hold many more points than bytes
    if n is None:
        raise CloudError(f"{path}: the header declares no {'element vertex' if ext == '.ply' else 'POINTS'}")
    try:
        count = int(n)
    except ValueError:
        raise CloudError(f"{path}: the header's point count {n!r} is not an integer") from None
    if count > factor * size:
        raise CloudError(f"{path}: the header declares {count} points, more than its {size} bytes can hold")
    return count


def read_cloud(path: str | Path) -> np.ndarray:
    """Read a PLY, PCD, XYZ (text x y z ...) or LAS file; errors on a missing, empty or non-finite cloud.

    Every failure is a CloudError naming the file: unreadable, a header that claims more points than the file
    holds, no point, a NaN or infinite coordinate."""
    path = Path(path)
    if not path.is_file():
        raise CloudError(f"{path}: no such file")
    ext = path.suffix.lower()
    declared = None
    try:
        if ext in (".xyz", ".txt", ".csv"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # an empty file: reported below, on one line
                pts = np.loadtxt(path, delimiter="," if ext == ".csv" else None, ndmin=2, usecols=(0, 1, 2))
        elif ext == ".las":
            import laspy
            with laspy.open(path) as reader:
                h = reader.header
                room = path.stat().st_size - h.offset_to_point_data
                if h.point_count * h.point_format.size > max(room, 0) and not h.are_points_compressed:
                    raise CloudError(f"{path}: the header declares {h.point_count} points, more than its "
                                     f"{path.stat().st_size} bytes can hold")
                las = reader.read()
            pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], 1)
        elif ext in (".ply", ".pcd"):
            import open3d as o3d
            declared = _declared_points(path, ext)
            with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):  # no warnings on stdout
                pc = o3d.io.read_point_cloud(str(path), remove_nan_points=False, remove_infinite_points=False)
            pts = np.asarray(pc.points)
        else:
            raise CloudError(f"{path}: unknown cloud format '{ext}' (PLY, PCD, XYZ, LAS)")
    except CloudError:
        raise
    except Exception as exc:  # a parser's own message, kept on one line
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CloudError(f"{path}: cannot read ({text})") from None
    pts = np.asarray(pts)
    if pts.size == 0 or len(pts) == 0:
        if declared:
            raise CloudError(f"{path}: cannot read: the header declares {declared} points, none could be read")
        raise CloudError(f"{path}: the cloud is empty")
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise CloudError(f"{path}: {int(bad.sum())} of {len(pts)} points have NaN or infinite coordinates")
    return np.asarray(pts, np.float64)


def pointcloud2_xyz(msg) -> np.ndarray:
    """x, y, z of a sensor_msgs/PointCloud2 as an (N,3) array (non-finite points dropped).

    x, y and z must be single FLOAT32 or FLOAT64 fields inside the point; anything else is a CloudError.
    """
    return pointcloud2_fields(msg)["xyz"]


def pointcloud2_fields(msg, extra: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """{"xyz": (N,3), and each of `extra` (e.g. "intensity", "ring"): (N,)} float64 arrays of a PointCloud2,
    points with a non-finite coordinate dropped. Every field must be one number of a known type inside the
    point; a missing or malformed field is a CloudError naming it."""
    fields = {f.name: f for f in msg.fields}
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    names = ("x", "y", "z") + tuple(extra)
    for k in names:
        f = fields.get(k)
        if f is None:
            raise CloudError(f"PointCloud2 has no field '{k}'")
        if k in "xyz" and f.datatype not in _PC2_FLOATS:
            name = _PC2_NAMES.get(f.datatype, f"unknown datatype {f.datatype}")
            raise CloudError(f"PointCloud2 field '{k}' is {name}, expected FLOAT32 or FLOAT64")
        if f.datatype not in _PC2_TYPES:
            raise CloudError(f"PointCloud2 field '{k}' has unknown datatype {f.datatype}")
        if f.count != 1 or f.offset + _PC2_TYPES[f.datatype]().itemsize > step:
            raise CloudError(f"PointCloud2 field '{k}' (offset {f.offset}, count {f.count}) does not fit "
                             f"a point of {step} bytes")
    data = np.asarray(msg.data, np.uint8)
    if n and (msg.row_step * msg.height > len(data) or msg.width * step > msg.row_step):
        raise CloudError(f"PointCloud2 of {msg.width} x {msg.height} points of {step} bytes (rows of "
                         f"{msg.row_step}) needs more than its {len(data)} bytes of data")
    if n == 0:
        return {"xyz": np.zeros((0, 3)), **{k: np.zeros(0) for k in extra}}
    dt = np.dtype({"names": list(names), "formats": [_PC2_TYPES[fields[k].datatype] for k in names],
                   "offsets": [fields[k].offset for k in names], "itemsize": step})
    if msg.is_bigendian:
        dt = dt.newbyteorder(">")
    rows = data[:msg.row_step * msg.height].reshape(msg.height, msg.row_step)[:, :msg.width * step]
    rec = np.frombuffer(np.ascontiguousarray(rows).tobytes(), dtype=dt, count=n)
    with np.errstate(invalid="ignore", over="ignore"):
        pts = np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float64)
    ok = np.isfinite(pts).all(axis=1)
    return {"xyz": pts[ok], **{k: rec[k].astype(np.float64)[ok] for k in extra}}
