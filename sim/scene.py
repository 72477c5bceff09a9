"""What the cameras (and later the LiDAR) see: one ray-casting scene of the world, and its appearance.

Today the scene is the terrain mesh through the soil's cell centres (Open3D RaycastingScene, ~30 ms to
build for 250 x 250 cells); it is rebuilt only when the soil has changed since the last build. The
appearance is each material's procedural texture, fixed per cell, Lambert-shaded.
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


class Scene:
    """The world as the ray-casting sensors see it; up to date with the soil at each `raycaster()` call."""

    def __init__(self, soil, materials: list, texture_rng: np.random.Generator):
        self.soil = soil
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

    def colour(self, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(P,3) RGB in 0..1 of world points on the ground with their normals."""
        s = self.soil
        j, i, _ = s.cell_index(pts[:, :2])
        j, i = np.clip(j, 0, s.shape[0] - 1), np.clip(i, 0, s.shape[1] - 1)
        return shade(self._base[j, i], normals)
