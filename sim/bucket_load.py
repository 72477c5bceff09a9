"""The soil in the bucket as a surface the cameras can see (issue 8, item 1).

Everything is in the bucket body frame (perception/bucket.py): origin at pin D, the opening on the strike
plane z = 0, the cavity at z > 0, so the opening faces -z (the same convention sim/tool.py pours by).

The load is the cavity (the machine file's profile extruded over the width; it must be convex) below a
free surface:
- inside the cavity the surface is level in the world (perpendicular to world z, given the bucket's world
  rotation R): a flat patch, or a wedge when the bucket is tilted;
- above the opening it is a heap whose slopes, measured from the opening plane, are the material's angle of
  repose (a hip roof over the rectangular opening), cut off by that same level plane. Once the whole repose
  hip roof is full, more load steepens the slopes towards 1:1, the heap that defines the heaped capacity,
  so the surface is never higher than the capacity allows.
The level plane's height is solved so that the enclosed volume equals the loose volume carried.
"""
from __future__ import annotations

import math

import numpy as np

MIN_OPENING_UP = 0.2    # the opening's upward component below which no free surface rests in the bucket
_EPS = 1e-12


def load_surface(bucket, loose_volume_m3: float, repose_deg: float, R: np.ndarray | None = None):
    """Free surface of `loose_volume_m3` m^3 of loose soil in the bucket, in its frame, as a trimesh.Trimesh (m).

    R: the bucket's world rotation (bucket -> world, 3x3); None means level with the opening facing up.
    An empty load gives a mesh with no faces.
    """
    import trimesh
    geo = _Geometry(bucket)
    v = float(loose_volume_m3)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"load_surface: the loose volume must be a finite number >= 0 m3 (got {loose_volume_m3})")
    cap = float(bucket.heaped_m3)
    if v > cap * (1.0 + 1e-9):
        raise ValueError(f"load_surface: {v:.5f} m3 is {v - cap:.5f} m3 above the bucket's heaped capacity "
                         f"{cap:.5f} m3")
    if not (0.0 < float(repose_deg) < 90.0):
        raise ValueError(f"load_surface: the angle of repose must be in (0, 90) deg (got {repose_deg})")
    u = _up_in_bucket(R)
    if v <= 0.0:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int), process=False)
    k = math.tan(math.radians(repose_deg))
    full = geo.prism_volume + geo.hip1 * k
    if v >= full:
        # the whole repose heap is full: steepen its slopes (bucket frame) up to the capacity's 1:1
        k2 = min(max((v - geo.prism_volume) / geo.hip1, k), 1.0 / 1.0)
        tris = geo.heap_triangles(u, math.inf, k2)
    else:
        h_lo, h_hi = geo.height_range(u, k)
        h = _solve(lambda hh: geo.volume(u, hh, k) - v, h_lo, h_hi)
        tris = np.concatenate([geo.cap_triangles(u, h), geo.heap_triangles(u, h, k)])
    return trimesh.Trimesh(tris.reshape(-1, 3), np.arange(len(tris) * 3).reshape(-1, 3), process=True)


def load_volume(bucket, repose_deg: float, level_m: float, R: np.ndarray | None = None) -> float:
    """Loose volume (m^3) held under a level surface at world height `level_m` (m, along world z in the bucket frame's origin) with repose heaps."""
    geo = _Geometry(bucket)
    return geo.volume(_up_in_bucket(R), float(level_m), math.tan(math.radians(repose_deg)))


def _up_in_bucket(R) -> np.ndarray:
    if R is None:
        return np.array([0.0, 0.0, -1.0])
    R = np.asarray(R, float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ValueError("load_surface: R must be a finite 3x3 rotation (bucket -> world)")
    u = R.T @ np.array([0.0, 0.0, 1.0])
    if -u[2] < MIN_OPENING_UP:
        raise ValueError(f"load_surface: the opening faces {math.degrees(math.acos(np.clip(-u[2], -1, 1))):.0f} deg "
                         f"from up: no free surface rests in the bucket")
    return u


def _solve(f, lo: float, hi: float) -> float:
    from scipy.optimize import brentq
    return float(brentq(f, lo, hi, xtol=1e-12, rtol=1e-12, maxiter=200))


def _clip(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Convex polygon (M,2) clipped to a x + b y <= c (Sutherland-Hodgman)."""
    if len(poly) == 0:
        return poly
    d = poly @ np.array([a, b]) - c
    out = []
    for i in range(len(poly)):
        j = (i + 1) % len(poly)
        if d[i] <= 0:
            out.append(poly[i])
        if (d[i] < 0 < d[j]) or (d[j] < 0 < d[i]):
            t = d[i] / (d[i] - d[j])
            out.append(poly[i] + t * (poly[j] - poly[i]))
    return np.array(out).reshape(-1, 2)


def _fan(poly: np.ndarray) -> np.ndarray:
    """(M-2, 3, dim) triangles of a convex polygon."""
    if len(poly) < 3:
        return np.zeros((0, 3, poly.shape[1] if poly.ndim == 2 else 2))
    i = np.arange(1, len(poly) - 1)
    return np.stack([np.repeat(poly[:1], len(i), axis=0), poly[i], poly[i + 1]], axis=1)


class _Geometry:
    """The cavity prism and the rectangular opening of one bucket."""

    def __init__(self, bucket):
        prof = np.asarray(bucket.profile, float)
        if abs(prof[0, 1]) > 1e-6 or abs(prof[-1, 1]) > 1e-6:
            raise ValueError("load_surface: the profile must start and end on the strike plane z = 0")
        e = np.roll(prof, -1, axis=0) - prof
        cr = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        if not (np.all(cr >= -1e-12) or np.all(cr <= 1e-12)):
            raise ValueError("load_surface: the bucket profile is not convex; this load model needs a convex cavity")
        hw = bucket.width / 2.0
        k = len(prof)
        self.verts = np.vstack([np.column_stack([prof[:, 0], np.full(k, -hw), prof[:, 1]]),
                                np.column_stack([prof[:, 0], np.full(k, hw), prof[:, 1]])])
        ring = [(i, (i + 1) % k) for i in range(k)]
        self.edges = np.array(ring + [(a + k, b + k) for a, b in ring] + [(i, i + k) for i in range(k)])
        area = abs(0.5 * (np.dot(prof[:, 0], np.roll(prof[:, 1], -1)) - np.dot(prof[:, 1], np.roll(prof[:, 0], -1))))
        self.prism_volume = area * bucket.width
        op = np.asarray(bucket.opening, float)
        if np.abs(op[:, 2]).max() > 1e-6:
            raise ValueError("load_surface: the bucket's opening must lie on its strike plane z = 0")
        self.x0, self.x1 = op[:, 0].min(), op[:, 0].max()
        self.y0, self.y1 = op[:, 1].min(), op[:, 1].max()
        self.rect = np.array([[self.x0, self.y0], [self.x1, self.y0], [self.x1, self.y1], [self.x0, self.y1]])
        lx, ly = self.x1 - self.x0, self.y1 - self.y0
        lo, sh = max(lx, ly), min(lx, ly)
        self.hip1 = sh ** 2 / 4.0 * (lo - sh) + sh ** 3 / 6.0  # hip roof at 1:1; linear in the slope
        # the hip roof's vertices at slope 1 (corners on the rim, the ridge's ends at half the short side)
        cx, cy = (self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2
        if lx >= ly:
            ridge = np.array([[self.x0 + sh / 2, cy, sh / 2], [self.x1 - sh / 2, cy, sh / 2]])
        else:
            ridge = np.array([[cx, self.y0 + sh / 2, sh / 2], [cx, self.y1 - sh / 2, sh / 2]])
        self.hip_vertices = np.vstack([np.column_stack([self.rect, np.zeros(4)]), ridge])  # (x, y, s at k=1)

    # --- the part inside the cavity: prism below the plane p.u = h
    def _cut(self, u: np.ndarray, h: float):
        d = self.verts @ u - h
        a, b = self.edges[:, 0], self.edges[:, 1]
        cross = (d[a] < 0) != (d[b] < 0)
        t = d[a[cross]] / (d[a[cross]] - d[b[cross]])
        pts = self.verts[a[cross]] + t[:, None] * (self.verts[b[cross]] - self.verts[a[cross]])
        return self.verts[d <= 0], pts

    def prism_part(self, u: np.ndarray, h: float) -> float:
        from scipy.spatial import ConvexHull, QhullError
        below, pts = self._cut(u, h)
        p = np.vstack([below, pts])
        if len(p) < 4:
            return 0.0
        try:
            return float(ConvexHull(p).volume)
        except QhullError:  # flat: no volume
            return 0.0

    def cap_triangles(self, u: np.ndarray, h: float) -> np.ndarray:
        _, pts = self._cut(u, h)
        if len(pts) < 3:
            return np.zeros((0, 3, 3))
        # order the section's points around their centroid in the plane
        e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        c = pts.mean(axis=0)
        ang = np.arctan2((pts - c) @ e2, (pts - c) @ e1)
        pts = pts[np.argsort(ang)]
        keep = np.r_[True, np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12]
        return _fan(pts[keep])

    # --- the part above the opening: s(x, y) = min(level, hip roof) >= 0, s outwards (along -z)
    def _planes(self, u: np.ndarray, h: float, k: float) -> list[np.ndarray]:
        """Coefficients (a, b, c) of s = a x + b y + c for the level plane (if finite) and the four roof faces."""
        pl = [np.array([k, 0.0, -k * self.x0]), np.array([-k, 0.0, k * self.x1]),
              np.array([0.0, k, -k * self.y0]), np.array([0.0, -k, k * self.y1])]
        if math.isfinite(h):
            w = -u[2]
            pl.insert(0, np.array([-u[0] / w, -u[1] / w, h / w]))
        return pl

    def _heap_cells(self, u, h, k):
        pl = self._planes(u, h, k)
        dom = self.rect
        if math.isfinite(h):
            a, b, c = pl[0]
            dom = _clip(dom, -a, -b, c)  # level s >= 0
        for i, p in enumerate(pl):
            cell = dom
            for j, q in enumerate(pl):
                if j != i:
                    d = p - q
                    cell = _clip(cell, d[0], d[1], -d[2])  # p <= q
            if len(cell) >= 3:
                yield p, cell

    def heap_volume(self, u, h, k) -> float:
        v = 0.0
        for p, cell in self._heap_cells(u, h, k):
            for tri in _fan(cell):
                area = 0.5 * abs((tri[1, 0] - tri[0, 0]) * (tri[2, 1] - tri[0, 1])
                                 - (tri[1, 1] - tri[0, 1]) * (tri[2, 0] - tri[0, 0]))
                v += area * float(np.mean(tri @ p[:2] + p[2]))
        return v

    def heap_triangles(self, u, h, k) -> np.ndarray:
        out = []
        for p, cell in self._heap_cells(u, h, k):
            for tri in _fan(cell):
                s = tri @ p[:2] + p[2]
                if np.all(s < 1e-12):
                    continue  # lies on the opening plane: the level surface is the cap's, not a lid over the hole
                out.append(np.column_stack([tri, -s]))
        return np.array(out).reshape(-1, 3, 3)

    def volume(self, u, h, k) -> float:
        return self.prism_part(u, h) + self.heap_volume(u, h, k)

    def height_range(self, u, k) -> tuple[float, float]:
        """Level heights (m, world z relative to pin D) of the empty bucket and of the full repose heap."""
        hv = self.hip_vertices.copy()
        q = np.column_stack([hv[:, 0], hv[:, 1], -k * hv[:, 2]])
        return float((self.verts @ u).min()), float(max((self.verts @ u).max(), (q @ u).max())) + 1e-9
