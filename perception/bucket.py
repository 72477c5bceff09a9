"""The bucket's CAD model (models/meshes/bucket.stl, loaded with trimesh) and what follows from it.

Frame: the bucket body frame of the MJCF, origin at the arm-bucket pin D, x along D -> T (the tip), z the
CCW normal in the boom plane, y across the width. The mesh is open-topped: its free edges bound the
opening on the strike plane. Capacities are computed from the mesh itself, so a field bucket's own CAD
file gives its own numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.machine import Machine

PROFILE_TOLERANCE = 0.01  # relative: mesh and profile volumes of one bucket agree to float32 round-off


@dataclass(frozen=True)
class Bucket:
    """Bucket geometry in its body frame, m and m^3."""
    mesh: object                # trimesh.Trimesh, open top
    profile: np.ndarray         # (K, 2) cavity cross-section (x, z), CCW; first and last vertex on the strike plane
    width: float
    struck_m3: float            # volume under the strike plane
    heaped_m3: float            # struck + a heap at 1:1 slopes over the opening (SAE J296 style)
    opening: np.ndarray         # (4, 3) corners of the opening on the strike plane
    cutting_edge: np.ndarray    # (2, 3) ends of the cutting edge through the tip T

    @classmethod
    def load(cls, machine: Machine | None = None, mesh_path: str | Path | None = None) -> "Bucket":
        """The twin's bucket (default) or a field machine's: parameter file plus CAD mesh (STL, PLY, OBJ)."""
        machine = machine or Machine.load()
        if mesh_path is None:
            from models import BUCKET_STL
            mesh_path = BUCKET_STL
        mesh = load_mesh(mesh_path)
        opening = opening_corners(mesh)
        struck = volume_under_opening(mesh, opening)
        # carving and loads use the machine file's profile: it must describe the same bucket as the mesh
        x, z = machine.bucket_profile[:, 0], machine.bucket_profile[:, 1]
        profile_m3 = abs(0.5 * (np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1)))) * machine.bucket_width
        if not abs(struck - profile_m3) <= PROFILE_TOLERANCE * max(profile_m3, 1e-12):
            raise ValueError(f"{mesh_path}: holds {struck:.4f} m3 under its opening, but the machine file's "
                             f"bucket_profile x bucket_width is {profile_m3:.4f} m3: not the same bucket")
        t = machine.pin("bucket", "T")
        hw = machine.cutting_edge_half_width
        edge = np.array([[t[0], -hw, t[1]], [t[0], hw, t[1]]])
        return cls(mesh=mesh, profile=machine.bucket_profile, width=machine.bucket_width, struck_m3=struck,
                   heaped_m3=struck + hip_roof_volume(opening), opening=opening, cutting_edge=edge)

    @property
    def cavity_centre(self) -> np.ndarray:
        """Centroid of the profile's vertices at mid-width: where the load's weight acts, m."""
        c = self.profile.mean(axis=0)
        return np.array([c[0], 0.0, c[1]])

    @property
    def lip(self) -> np.ndarray:
        """Middle of the opening: where the contents pour out, m."""
        return self.opening.mean(axis=0)

    @property
    def floor_direction(self) -> np.ndarray:
        """Unit vector along the cutting plate, from the tip back into the bucket (its rake reference)."""
        d = self.profile[-2] - self.profile[-1]
        return np.array([d[0], 0.0, d[1]]) / np.linalg.norm(d)

    def envelope(self, spacing: float) -> np.ndarray:
        """(P,3) points on the closed cross-section's boundary, extruded over the width, at most `spacing` m apart."""
        closed = np.vstack([self.profile, self.profile[:1]])
        pts = []
        for a, b in zip(closed[:-1], closed[1:]):
            n = max(int(math.ceil(np.linalg.norm(b - a) / spacing)), 1)
            t = np.arange(n) / n
            pts.append(a + t[:, None] * (b - a))
        xz = np.vstack(pts)
        ny = max(int(math.ceil(self.width / spacing)), 1) + 1
        ys = np.linspace(-self.width / 2.0, self.width / 2.0, ny)
        return np.stack([np.repeat(xz[:, 0], ny), np.tile(ys, len(xz)), np.repeat(xz[:, 1], ny)], axis=1)


def load_mesh(mesh_path: str | Path):
    """A bucket CAD mesh (any format trimesh reads, m) as a trimesh.Trimesh, or a one-line ValueError."""
    import trimesh
    try:
        mesh = trimesh.load_mesh(str(mesh_path), process=True)
    except Exception as exc:  # trimesh raises many kinds; one line naming the file
        raise ValueError(f"{mesh_path}: cannot read the bucket mesh ({exc.__class__.__name__})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{mesh_path}: not a triangle mesh")
    return mesh


def opening_corners(mesh) -> np.ndarray:
    """(4,3) corners of an open-topped mesh's opening (its free edges), ordered around the rectangle."""
    import trimesh
    free = trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)
    if len(free) < 3:
        raise ValueError("bucket mesh: no open top (every edge is shared by two faces)")
    pts = mesh.vertices[np.unique(mesh.edges_sorted[free])]
    c = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c)
    u, w = vt[0], vt[1]
    a, b = (pts - c) @ u, (pts - c) @ w
    # the rectangle that the free edges bound, in its own axes
    return np.array([c + a.min() * u + b.min() * w, c + a.max() * u + b.min() * w,
                     c + a.max() * u + b.max() * w, c + a.min() * u + b.max() * w])


def volume_under_opening(mesh, opening: np.ndarray) -> float:
    """Volume between an open mesh and the plane of its opening, m^3.

    Sum of the signed tetrahedra from a point on that plane to every face: the cap that would close the
    opening lies in the plane, so its tetrahedra have no volume, and the sum is the closed solid's volume.
    """
    tri = np.asarray(mesh.triangles, float) - opening[0]
    return float(abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0)


def hip_roof_volume(opening: np.ndarray) -> float:
    """Heap over a rectangular opening with 1:1 slopes on all four sides (a hip roof), m^3."""
    sides = np.linalg.norm(np.diff(np.vstack([opening, opening[:1]]), axis=0), axis=1)
    long, short = max(sides[0], sides[1]), min(sides[0], sides[1])
    # a ridge of length long - short at height short/2: prism plus the two half-pyramids at its ends
    return short ** 2 / 4.0 * (long - short) + short ** 3 / 6.0
