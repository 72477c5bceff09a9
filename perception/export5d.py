"""Export the 5D map: LAS 1.4 (laspy) and PLY, one point per observed cell, written atomically.

Per point: x, y, z (m, world), intensity (corrected reflectivity, counts 0-100 on the VLP-16 scale), force_index
(N, NaN where no dig cut the cell) and soil_class (CNN code, -1 unknown).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.files import atomic_write
from perception.map5d import Grid5D

LAS_VERSION = "1.4"
LAS_POINT_FORMAT = 6        # LAS 1.4's base format: xyz, 16-bit intensity, classification, GPS time
LAS_SCALE_M = 0.001         # coordinate resolution, m
# The LAS spec asks for intensity normalised to 16 bits: the VLP-16's 8-bit scale (0-255) times 256, so a
# stored value / 256 reads back as counts to 1/256 of a count, and a full-scale return is 65280.
LAS_INTENSITY_SCALE = 256.0
LAS_GROUND = 2              # ASPRS class 'ground': every point of the map is a ground cell
SOIL_CLASS_DTYPE = np.int8  # -1 unknown; the CNN has a handful of classes

_PLY_PROPS = (("x", "<f8", "double"), ("y", "<f8", "double"), ("z", "<f8", "double"),
              ("intensity", "<f4", "float"), ("force_index", "<f4", "float"), ("soil_class", "<i2", "short"))


def grid_to_points(g: Grid5D) -> dict[str, np.ndarray]:
    """One point per observed cell (count > 0): xyz (M,3) m at the cell centre and elevation, intensity counts
    (NaN where no return was kept), force_index N, soil_class code."""
    X, Y = g.grid.centres()
    L = g.layers
    m = (L["count"] > 0) & np.isfinite(L["elevation"])
    return {"xyz": np.column_stack([X[m], Y[m], L["elevation"][m]]),
            "intensity": L["intensity_mean"][m].copy(),
            "force_index": L["force_index"][m].copy(),
            "soil_class": L["soil_class"][m].astype(int)}


def _columns(xyz, intensity, force_index, soil_class):
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"xyz: expected a non-empty (N, 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("xyz: NaN or inf coordinates")
    out = [p]
    for name, a in (("intensity", intensity), ("force_index", force_index), ("soil_class", soil_class)):
        v = np.asarray(a)
        if v.shape != (len(p),):
            raise ValueError(f"{name}: shape {v.shape} does not match the {len(p)} points")
        out.append(v)
    if not np.isfinite(out[3].astype(float)).all():
        raise ValueError("soil_class: NaN or inf codes")
    return out


def write_las(path: str | Path, xyz: np.ndarray, intensity: np.ndarray, force_index: np.ndarray,
              soil_class: np.ndarray) -> Path:
    """LAS 1.4, point format 6: xyz at mm, intensity counts x 256 in the standard field (0 where unknown),
    extra dimensions force_index (float32, N, NaN: no dig) and soil_class (int8, -1 unknown)."""
    import laspy

    p, inten, force, cls = _columns(xyz, intensity, force_index, soil_class)
    header = laspy.LasHeader(point_format=LAS_POINT_FORMAT, version=LAS_VERSION)
    header.global_encoding.wkt = True  # LAS 1.4 requires the WKT bit for point formats 6-10 (no CRS is written)
    header.scales = np.full(3, LAS_SCALE_M)
    header.offsets = np.floor(p.min(axis=0))
    header.add_extra_dims([
        laspy.ExtraBytesParams("force_index", "float32", "net force at dig contact, N"),
        laspy.ExtraBytesParams("soil_class", "int8", "CNN soil class, -1 unknown"),
    ])
    las = laspy.LasData(header)
    las.x, las.y, las.z = p[:, 0], p[:, 1], p[:, 2]
    i = np.nan_to_num(inten.astype(np.float64), nan=0.0)
    las.intensity = np.clip(np.rint(i * LAS_INTENSITY_SCALE), 0, 65535).astype(np.uint16)
    las.classification = np.full(len(p), LAS_GROUND, np.uint8)
    las.return_number = np.ones(len(p), np.uint8)   # one synthetic return per cell: readers reject 0
    las.number_of_returns = np.ones(len(p), np.uint8)
    las.force_index = force.astype(np.float32)
    las.soil_class = np.clip(cls.astype(np.int64), -128, 127).astype(SOIL_CLASS_DTYPE)
    return atomic_write(path, lambda tmp: las.write(str(tmp)))


def write_ply(path: str | Path, xyz: np.ndarray, intensity: np.ndarray, force_index: np.ndarray,
              soil_class: np.ndarray) -> Path:
    """Binary little-endian PLY: x y z double (m), intensity float (counts), force_index float (N), soil_class
    short (-1 unknown); one vertex per point."""
    p, inten, force, cls = _columns(xyz, intensity, force_index, soil_class)
    rec = np.empty(len(p), dtype=[(n, t) for n, t, _ in _PLY_PROPS])
    rec["x"], rec["y"], rec["z"] = p[:, 0], p[:, 1], p[:, 2]
    rec["intensity"], rec["force_index"], rec["soil_class"] = inten, force, cls
    head = ("ply\nformat binary_little_endian 1.0\ncomment excavation-twin 5D map\n"
            f"element vertex {len(p)}\n" + "".join(f"property {ply} {n}\n" for n, _, ply in _PLY_PROPS)
            + "end_header\n").encode("ascii")

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(head)
            f.write(rec.tobytes())
    return atomic_write(path, write)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY written by write_ply: xyz (M,3) m, intensity, force_index, soil_class."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"ply: {path} is not a PLY file")
    lines = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError(f"ply: {path} is not binary little-endian")
    n = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
    rec = np.frombuffer(data, dtype=[(nm, t) for nm, t, _ in _PLY_PROPS], count=n, offset=end + len(b"end_header\n"))
    return {"xyz": np.column_stack([rec["x"], rec["y"], rec["z"]]), "intensity": rec["intensity"].astype(float),
            "force_index": rec["force_index"].astype(float), "soil_class": rec["soil_class"].astype(int)}
