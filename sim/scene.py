"""What the cameras (and later the LiDAR) see: one ray-casting scene of the world, and its appearance.

The scene is the terrain mesh through the soil's cell centres (Open3D RaycastingScene, ~30 ms to build for
250 x 250 cells), rebuilt only when the soil has changed since the last build, and the bucket: its CAD mesh
at its true pose with the free surface of its load (sim.bucket_load), a small second scene (~1k triangles)
rebuilt only when the bucket has moved or its load changed. A ray takes the nearer of the two hits.
The appearance is each material's procedural texture, fixed per cell on the ground and per bucket-frame
position on the bucket and its load (so it moves with the bucket), Lambert-shaded.

The whole machine enters the scene with the occlusion work (issue 9); until then only the bucket does, and
only for the sensors that ask for it (the bucket camera): the ground camera's pipeline has no self-filter yet.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d


def matmul_rows(a: np.ndarray, b: np.ndarray, rows: int = 2048) -> np.ndarray:
    """a @ b for a tall a (P,k) and a small b (k,m) or (k,), in blocks of rows: the same numbers as one
    matmul, but each block below BLAS's threading threshold, so no thread hand-off that stalls on a busy
    machine (a one-shot 230 400 x 3 product could take 1 ms or 90 ms)."""
    out = np.empty((len(a),) + b.shape[1:], np.result_type(a, b))
    for k in range(0, len(a), rows):
        np.matmul(a[k:k + rows], b, out=out[k:k + rows])
    return out


def terrain_mesh(height: np.ndarray, x0: float, y0: float, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh through the cell centres of a height grid: (V,3) vertices, (F,3) faces."""
    ny, nx = height.shape
    X, Y = np.meshgrid(x0 + np.arange(nx) * cell, y0 + np.arange(ny) * cell)
    v = np.stack([X.ravel(), Y.ravel(), height.ravel()], 1)
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def terrain_scene(height: np.ndarray, x0: float, y0: float, cell: float) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene of the terrain mesh."""
    v, f = terrain_mesh(height, x0, y0, cell)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(f.astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def shade(base_rgb: np.ndarray, normals: np.ndarray, sun=(0.3, -0.4, 0.87)) -> np.ndarray:
    """Lambert shading of a base colour under a sun plus sky light."""
    sun = np.asarray(sun) / np.linalg.norm(sun)
    lam = np.clip(np.abs(matmul_rows(normals, sun)), 0.0, 1.0)
    return base_rgb * (0.35 + 0.65 * lam[:, None])


BUCKET_TEXTURE_CONTRAST = 0.35   # worn paint, scratches and caked soil: enough texture for stereo matching
TEXTURE_CELL_M = 0.01            # grain of the bucket's and the load's texture, m
MOVED_M = 1e-4                   # the bucket scene is rebuilt once the bucket has moved more than this, m


class Scene:
    """The world as the ray-casting sensors see it; up to date with the soil at each `raycaster()` call and
    with the bucket at each `place_bucket()` call."""

    def __init__(self, soil, materials: list, texture_rng: np.random.Generator, bucket=None,
                 bucket_rgb=(0.95, 0.65, 0.05)):
        self.soil = soil
        self.materials = materials
        self.bucket = bucket
        self.bucket_rgb = np.asarray(bucket_rgb, float)
        self._bucket_scene = None
        self._bucket_key = None       # (R, p, loose volume, material) of the current bucket scene
        self.bucket_version = 0
        self.bucket_pose = None       # (R, p) of the bucket as the scene holds it
        self.bucket_load_m3 = 0.0
        # a fixed 3D texture in the bucket's frame: the pattern moves with the bucket
        self._btex = texture_rng.standard_normal((64, 64, 64))
        self._surface_key, self._surface = None, None  # the load surface in the bucket frame, and its (volume, material)
        # a fixed texture per cell: the ground's pattern stays put while the camera looks again
        self.texture = texture_rng.standard_normal(soil.shape)
        self.mat_rgb = np.array([m.color for m in materials])
        self.mat_contrast = np.array([m.texture_contrast for m in materials])
        self._scene = None
        self._version = -1
        self._base = None  # (ny, nx, 3) unshaded colour of each cell's surface material and texture

    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """The ray-casting scene of the current world (rebuilt only if the soil changed)."""
        s = self.soil
        if self._scene is None or self._version != s.version:
            self._scene = terrain_scene(s.height(), s.x0, s.y0, s.cell)
            top = s.top_material()
            self._base = self.mat_rgb[top] * (1.0 + self.mat_contrast[top] * self.texture)[..., None]
            self._version = s.version
        return self._scene

    @property
    def terrain_version(self) -> int:
        """The soil edit counter the terrain scene was built at (-1 before the first build)."""
        return self._version

    def place_bucket(self, R: np.ndarray, p: np.ndarray, loose_volume_m3: float, material: int) -> None:
        """Put the bucket (bucket -> world rotation R, origin p, m) with `loose_volume_m3` m^3 of `material`
        in it into the scene; rebuilt only if it moved more than MOVED_M or its load changed."""
        R, p = np.asarray(R, float), np.asarray(p, float)
        key = self._bucket_key
        if key is not None and abs(key[2] - loose_volume_m3) < 1e-9 and key[3] == material and \
                np.abs(key[1] - p).max() < MOVED_M and np.abs(key[0] - R).max() * 0.5 < MOVED_M:
            return
        b = self.bucket
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor((np.asarray(b.mesh.vertices) @ R.T + p).astype(np.float32)),
                         o3d.core.Tensor(np.asarray(b.mesh.faces, np.uint32)))
        v = 0.0
        surf = self._load_surface(R, loose_volume_m3, material)
        if surf is not None:
            sc.add_triangles(o3d.core.Tensor((np.asarray(surf.vertices) @ R.T + p).astype(np.float32)),
                             o3d.core.Tensor(np.asarray(surf.faces, np.uint32)))
            v = loose_volume_m3
        self._bucket_scene = sc
        self._bucket_key = (R.copy(), p.copy(), loose_volume_m3, material)
        self.bucket_pose = (R.copy(), p.copy())
        self.bucket_load_m3 = v
        self.bucket_version += 1

    def _load_surface(self, R: np.ndarray, loose_volume_m3: float, material: int):
        """The load's free surface in the bucket frame. It settles level when the load changes and is then
        carried rigidly: soil at rest within its angle of repose does not reflow as the bucket turns a little
        (so the show's holds see one surface); None when empty or tipped past where a load can rest."""
        from sim.bucket_load import load_surface
        key = (round(loose_volume_m3, 12), material)
        if self._surface_key == key:
            return self._surface
        surf = None
        if loose_volume_m3 > 1e-7:
            try:
                surf = load_surface(self.bucket, min(loose_volume_m3, self.bucket.heaped_m3),
                                    self.materials[material].repose_deg, R)
            except ValueError:  # tipped past where a load can rest: it is pouring out, no surface to show
                surf = None
            if surf is not None and not len(surf.faces):
                surf = None
        self._surface_key, self._surface = key, surf
        return surf

    def cast(self, rays: np.ndarray, with_bucket: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Cast (N,6) float32 rays (origin, direction) m: per ray the hit distance (inf where none, in units of
        the direction's length) and the (N,3) RGB 0..1 of what it hit (shaded)."""
        terrain = self.raycaster()
        hit = terrain.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        normals = hit["primitive_normals"].numpy()
        on_bucket = np.zeros(len(t), bool)
        on_load = np.zeros(len(t), bool)
        if with_bucket and self._bucket_scene is not None:
            bh = self._bucket_scene.cast_rays(o3d.core.Tensor(rays))
            tb = bh["t_hit"].numpy()
            nearer = tb < t
            t = np.where(nearer, tb, t)
            normals = np.where(nearer[:, None], bh["primitive_normals"].numpy(), normals)
            gid = bh["geometry_ids"].numpy()
            on_bucket, on_load = nearer & (gid == 0), nearer & (gid == 1)
        ok = np.isfinite(t)
        rgb = np.zeros((len(t), 3))
        pts = rays[ok, :3] + rays[ok, 3:] * t[ok, None]
        ground = ok & ~on_bucket & ~on_load
        rgb[ground] = self.colour(pts[ground[ok]], normals[ground])
        for mask, base, contrast in ((on_bucket, self.bucket_rgb, BUCKET_TEXTURE_CONTRAST),
                                     (on_load, None, None)):
            if not mask.any():
                continue
            R, p = self.bucket_pose
            pb = (pts[mask[ok]] - p) @ R
            idx = np.floor(pb / TEXTURE_CELL_M).astype(int) % self._btex.shape[0]
            tex = self._btex[idx[:, 0], idx[:, 1], idx[:, 2]]
            if base is None:
                m = self.materials[self._bucket_key[3]]
                base, contrast = np.asarray(m.color, float), m.texture_contrast
            rgb[mask] = shade(base[None, :] * (1.0 + contrast * tex)[:, None], normals[mask])
        return t, rgb

    def colour(self, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(P,3) RGB in 0..1 of world points on the ground with their normals."""
        s = self.soil
        j, i, _ = s.cell_index(pts[:, :2])
        j, i = np.clip(j, 0, s.shape[0] - 1), np.clip(i, 0, s.shape[1] - 1)
        return shade(self._base[j, i], normals)
