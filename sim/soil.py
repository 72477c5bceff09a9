"""Height-field soil: bank and loose layers on a world-aligned grid, mirrored into a MuJoCo hfield.

State per cell: bank surface height (m, world z), bank material, loose layer as mass per area (kg/m^2)
and its material. Storing the loose layer as mass keeps mass conservation exact whatever the labels do;
its thickness is mass / loose density. Cell (j, i) is the square centred at (x0 + i*cell, y0 + j*cell).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import yaml
from scipy.ndimage import binary_dilation

G = 9.81
LOOSE_EPS = 1e-9  # m: a loose film thinner than this does not slide (it keeps its mass where it is)


@dataclass(frozen=True)
class Material:
    """One soil material; see models/materials.yaml for units."""
    name: str
    density: float
    swell: float
    cohesion: float
    friction_deg: float
    wall_friction_deg: float
    repose_deg: float
    reflectivity: float
    color: tuple[float, float, float]
    texture_contrast: float

    @property
    def loose_density(self) -> float:
        """Density of the loosened (excavated or dumped) material, kg/m^3."""
        return self.density / self.swell


MATERIAL_KEYS = tuple(f.name for f in fields(Material) if f.name != "name")


def load_materials(path: str | Path | None = None, overrides: dict | None = None) -> list[Material]:
    """Material table from YAML (default models/materials.yaml) with per-material overrides applied."""
    if path is None:
        from models import MATERIALS_YAML
        path = MATERIALS_YAML
    table = yaml.safe_load(Path(path).read_text())
    for name, over in (overrides or {}).items():
        table[name] = {**table.get(name, {}), **over}
    out = []
    for name, row in table.items():
        missing = [k for k in MATERIAL_KEYS if k not in row]
        if missing:
            raise ValueError(f"{path}: material '{name}' lacks {', '.join(missing)}")
        out.append(Material(name=name, **{k: (tuple(row[k]) if k == "color" else float(row[k]))
                                          for k in MATERIAL_KEYS}))
    return out


@dataclass
class CutResult:
    """What one carving step removed: bank volume (m^3) and mass per material (kg)."""
    bank_volume: float
    mass: np.ndarray
    cells: tuple[np.ndarray, np.ndarray]
    depth: np.ndarray
    footprint: tuple[np.ndarray, np.ndarray]  # every cell under the points, cut or not


class Soil:
    """Grid soil with carving, deposition and angle-of-repose relaxation."""

    def __init__(self, x0: float, y0: float, cell: float, bank_top: np.ndarray, bank_mat: np.ndarray,
                 materials: list[Material], datum: float):
        self.x0, self.y0, self.cell = float(x0), float(y0), float(cell)
        self.bank_top = np.array(bank_top, dtype=float)
        self.bank_mat = np.array(bank_mat, dtype=np.int16)
        self.loose_mass = np.zeros_like(self.bank_top)
        self.loose_mat = self.bank_mat.copy()
        self.materials = materials
        self.names = [m.name for m in materials]
        self.rho_bank = np.array([m.density for m in materials])
        self.rho_loose = np.array([m.loose_density for m in materials])
        self.tan_repose = np.tan(np.radians([m.repose_deg for m in materials]))
        self.datum = float(datum)
        if np.any(self.bank_top <= self.datum):
            raise ValueError("terrain: ground reaches below the soil datum")
        self._hf: np.ndarray | None = None
        self._hf_stride = 1
        self.version = 0  # counts edits: a ray-cast scene rebuilds only when it changed
        self.top = float(self.height().max())  # upper bound of the surface: a cheap "above ground" test

    # --- state ------------------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray | float]:
        """Copies of every evolving array (for snapshots)."""
        return {"bank_top": self.bank_top.copy(), "bank_mat": self.bank_mat.copy(),
                "loose_mass": self.loose_mass.copy(), "loose_mat": self.loose_mat.copy(), "top": self.top}

    def set_state(self, st: dict) -> None:
        """Return to a state() of this soil; the hfield follows."""
        for k in ("bank_top", "bank_mat", "loose_mass", "loose_mat"):
            getattr(self, k)[...] = st[k]
        self.top = float(st["top"])
        self.sync()

    # --- geometry ---------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.bank_top.shape

    @property
    def cell_area(self) -> float:
        return self.cell * self.cell

    def loose_thickness(self) -> np.ndarray:
        """Loose layer thickness per cell, m."""
        return self.loose_mass / self.rho_loose[self.loose_mat]

    def height(self, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
        """Surface height per cell (bank + loose) of a window (default: all), world z in m."""
        lm = self.loose_mass[rows, cols]
        return self.bank_top[rows, cols] + lm / self.rho_loose[self.loose_mat[rows, cols]]

    def top_material(self) -> np.ndarray:
        """Material label of the surface layer per cell."""
        return np.where(self.loose_mass > 0.0, self.loose_mat, self.bank_mat)

    def cell_index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(P,2) world xy in m -> row, column indices and a mask of points inside the grid."""
        xy = np.asarray(xy, dtype=float)
        i = np.floor((xy[:, 0] - self.x0) / self.cell + 0.5).astype(np.int64)
        j = np.floor((xy[:, 1] - self.y0) / self.cell + 0.5).astype(np.int64)
        ny, nx = self.shape
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        return j, i, ok

    def height_at_point(self, x: float, y: float) -> float:
        """Surface height at one world point (nearest cell; NaN outside the grid), m: the per-tick scalar path."""
        i = math.floor((x - self.x0) / self.cell + 0.5)
        j = math.floor((y - self.y0) / self.cell + 0.5)
        ny, nx = self.bank_top.shape
        if not (0 <= i < nx and 0 <= j < ny):
            return math.nan
        return float(self.bank_top[j, i] + self.loose_mass[j, i] / self.rho_loose[self.loose_mat[j, i]])

    def height_at(self, xy: np.ndarray) -> np.ndarray:
        """Surface height at (P,2) world xy (nearest cell; NaN outside the grid), m."""
        j, i, ok = self.cell_index(np.atleast_2d(xy))
        h = np.full(len(j), np.nan)
        jj, ii = j[ok], i[ok]
        h[ok] = self.bank_top[jj, ii] + self.loose_mass[jj, ii] / self.rho_loose[self.loose_mat[jj, ii]]
        return h

    def total_mass(self) -> float:
        """Mass of the ground above the datum, kg."""
        bank = (self.bank_top - self.datum) * self.rho_bank[self.bank_mat]
        return float(self.cell_area * (bank.sum() + self.loose_mass.sum()))

    # --- MuJoCo mirror ----------------------------------------------------------------------------
    def attach_hfield(self, model, hfield_id: int, z0: float, stride: int = 1) -> None:
        """Mirror the heights into model.hfield_data (in place: rays and contacts see edits at once).

        z0 is the world z of hfield value 0 (the hfield geom's height). With stride > 1 the hfield has a
        sample every `stride` cells (sim.excavator.build_model), each the highest soil cell within
        stride - 1 cells of it, so that no soil cell stands above the coarse surface's samples.
        """
        from sim.excavator import coarse_count
        ny, nx = self.shape
        if model.hfield_nrow[hfield_id] != coarse_count(ny, stride) or \
                model.hfield_ncol[hfield_id] != coarse_count(nx, stride):
            raise ValueError("hfield size does not match the soil grid")
        adr = model.hfield_adr[hfield_id]
        nr, nc = model.hfield_nrow[hfield_id], model.hfield_ncol[hfield_id]
        self._hf = model.hfield_data[adr: adr + nr * nc].reshape(nr, nc)
        self._hf_z0, self._hf_dz = float(z0), float(model.hfield_size[hfield_id][2])
        self._hf_stride = int(stride)
        self.sync()

    def sync(self, rows: slice = slice(None), cols: slice = slice(None)) -> None:
        """Copy the surface heights of a window into the hfield."""
        self.version += 1
        if self._hf is None:
            return
        h = self.height(rows, cols)
        v = (h - self._hf_z0) / self._hf_dz
        if v.size and (v.min() < 0.0 or v.max() > 1.0):
            raise ValueError("terrain: surface left the height-field range")
        s = self._hf_stride
        if s == 1:
            self._hf[rows, cols] = v
            return
        from sim.soil_kernels import coarse_surface  # compiled on first use (numba, cached on disk)
        (r0, r1, _), (c0, c1, _) = rows.indices(self.shape[0]), cols.indices(self.shape[1])
        if r0 < r1 and c0 < c1:
            # the samples whose window (+-(s-1) cells) meets the edited cells
            kr = (max(0, -(-(r0 - s + 1) // s)), min(self._hf.shape[0], (r1 + s - 2) // s + 1))
            kc = (max(0, -(-(c0 - s + 1) // s)), min(self._hf.shape[1], (c1 + s - 2) // s + 1))
            coarse_surface(self.bank_top, self.loose_mass, self.loose_mat, self.rho_loose, kr, kc, s,
                           self._hf_z0, self._hf_dz, self._hf)

    # --- carving ----------------------------------------------------------------------------------
    def carve(self, points: np.ndarray) -> CutResult:
        """Lower every cell above the lowest of (P,3) world points falling in it (the bucket at its centres)."""
        from sim.soil_kernels import carve_cells  # compiled on first use (numba, cached on disk)
        nmat = len(self.materials)
        foot_j, foot_i, jj, ii, cut, d_bank, m_loose, lm, bm = carve_cells(
            np.ascontiguousarray(points, float), self.x0, self.y0, self.cell, self.bank_top, self.loose_mass,
            self.loose_mat, self.bank_mat, self.rho_loose)
        if len(jj) == 0:
            return CutResult(0.0, np.zeros(nmat), (jj, ii), cut, (foot_j, foot_i))
        a = self.cell_area
        mass = (np.bincount(lm, m_loose * a, nmat) + np.bincount(bm, d_bank * self.rho_bank[bm] * a, nmat))
        self.sync_cells(jj, ii)
        return CutResult(float(d_bank.sum() * a), mass, (jj, ii), cut, (foot_j, foot_i))

    def sync_cells(self, jj: np.ndarray, ii: np.ndarray) -> None:
        """Copy the heights of the cells' bounding box into the hfield."""
        if len(jj):
            self.sync(slice(jj.min(), jj.max() + 1), slice(ii.min(), ii.max() + 1))

    # --- deposition and relaxation ----------------------------------------------------------------
    def deposit(self, jj: np.ndarray, ii: np.ndarray, weights: np.ndarray, mass: float, material: int,
                sync: bool = True) -> None:
        """Spread `mass` kg of loose `material` over cells (jj, ii) in proportion to weights (sync=False: the
        hfield is not updated, for a caller that relaxes the cells before they are shown to the physics)."""
        if mass <= 0.0 or len(jj) == 0:
            return
        w = np.asarray(weights, float)
        w = w / w.sum()
        add = mass * w / self.cell_area
        empty = self.loose_mass[jj, ii] <= 0.0
        self.loose_mat[jj[empty], ii[empty]] = material
        np.add.at(self.loose_mass, (jj, ii), add)
        self.top = max(self.top, float((self.bank_top[jj, ii] + self.loose_mass[jj, ii]
                                        / self.rho_loose[self.loose_mat[jj, ii]]).max()))
        if sync:
            self.sync_cells(jj, ii)

    def ring(self, jj: np.ndarray, ii: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
        """Cells within `width` cells of a cell set but not in it (where a full bucket pushes soil)."""
        rows, cols = self.window(jj, ii, width)
        m = np.zeros((rows.stop - rows.start, cols.stop - cols.start), bool)
        m[jj - rows.start, ii - cols.start] = True
        rj, ri = np.nonzero(binary_dilation(m, iterations=width) & ~m)
        return rj + rows.start, ri + cols.start

    def deposit_disk(self, xy: tuple[float, float], radius: float, mass: float, material: int) -> None:
        """Deposit `mass` kg of loose material uniformly on a disk of `radius` m around world xy."""
        r = max(radius, self.cell)
        n = int(math.ceil(r / self.cell))
        cj, ci, ok = self.cell_index(np.array([xy]))
        if not ok[0]:
            raise ValueError(f"dump spot {xy} lies outside the terrain")
        dj, di = np.mgrid[-n:n + 1, -n:n + 1]
        inside = (dj * dj + di * di) * self.cell ** 2 <= r * r
        jj, ii = (cj[0] + dj[inside]), (ci[0] + di[inside])
        ny, nx = self.shape
        keep = (jj >= 0) & (jj < ny) & (ii >= 0) & (ii < nx)
        self.deposit(jj[keep], ii[keep], np.ones(keep.sum()), mass, material)

    def slope_excess(self, rows: slice = slice(None), cols: slice = slice(None)) -> np.ndarray:
        """Per cell, the largest drop to one of its 8 neighbours beyond the repose slope where loose material lies, m."""
        h = self.height(rows, cols)
        tc = self.tan_repose[self.loose_mat[rows, cols]] * self.cell
        out = np.zeros_like(h)
        for src, dst, dist in _neighbour_slices(h.shape):
            out[src] = np.maximum(out[src], h[src] - h[dst] - tc[src] * dist)
        film = self.loose_mass[rows, cols] > LOOSE_EPS * self.rho_loose[self.loose_mat[rows, cols]]
        return np.where(film, out, 0.0)

    def relax(self, rows: slice = slice(None), cols: slice = slice(None), tol: float = 1e-5,
              max_iter: int = 20000) -> int:
        """Let loose material slide until no slope to any of the 8 neighbours exceeds its angle of repose.

        Converges to within tol m of height per neighbour step; returns the iterations used.
        """
        from sim.soil_kernels import relax_window  # compiled on first use (numba, cached on disk)
        b = np.ascontiguousarray(self.bank_top[rows, cols])
        m = np.ascontiguousarray(self.loose_mass[rows, cols])
        mat = np.ascontiguousarray(self.loose_mat[rows, cols])
        it = relax_window(b, m, mat, self.rho_loose, self.tan_repose, self.cell, LOOSE_EPS, tol, max_iter)
        self.loose_mass[rows, cols] = m
        self.loose_mat[rows, cols] = mat
        self.sync(rows, cols)
        return it

    def settle(self, rows: slice = slice(None), cols: slice = slice(None), tol: float = 1e-4,
               margin: int = 8, rounds: int = 20) -> int:
        """Relax only around the cells of a window whose slopes exceed repose (by more than tol m).

        Repeats on the grown neighbourhood while material keeps sliding out of it; returns iterations.
        """
        total = 0
        r0, c0 = rows.start or 0, cols.start or 0
        for _ in range(rounds):
            jj, ii = np.nonzero(self.slope_excess(rows, cols) > tol)
            if len(jj) == 0:
                break
            win = self.window(jj + r0, ii + c0, margin)
            total += self.relax(*win, tol=tol)
            # what slid to the edge of the relaxed window may now be too steep just outside it
            rows = slice(max(win[0].start - margin, 0), win[0].stop + margin)
            cols = slice(max(win[1].start - margin, 0), win[1].stop + margin)
            r0, c0 = rows.start, cols.start
        return total

    def box_window(self, x0: float, x1: float, y0: float, y1: float) -> tuple[slice, slice] | None:
        """Row and column slices of the cells whose nearest-cell squares meet the world box [x0, x1] x [y0, y1]
        (m), clipped to the grid; None where that is empty (off the grid)."""
        ny, nx = self.shape
        i0 = min(max(math.floor((x0 - self.x0) / self.cell + 0.5), 0), nx)
        i1 = min(max(math.floor((x1 - self.x0) / self.cell + 0.5) + 1, 0), nx)
        j0 = min(max(math.floor((y0 - self.y0) / self.cell + 0.5), 0), ny)
        j1 = min(max(math.floor((y1 - self.y0) / self.cell + 0.5) + 1, 0), ny)
        return None if i0 >= i1 or j0 >= j1 else (slice(j0, j1), slice(i0, i1))

    def window(self, jj: np.ndarray, ii: np.ndarray, margin: int) -> tuple[slice, slice]:
        """Slices of the cells' bounding box grown by `margin` cells, clipped to the grid."""
        ny, nx = self.shape
        return (slice(max(int(jj.min()) - margin, 0), min(int(jj.max()) + margin + 1, ny)),
                slice(max(int(ii.min()) - margin, 0), min(int(ii.max()) + margin + 1, nx)))


def _neighbour_slices(shape: tuple[int, int]) -> list[tuple[tuple, tuple, float]]:
    """(source cells, their neighbour cells, distance in cells) for the 8 neighbour directions."""
    ny, nx = shape
    out = []
    for dj in (-1, 0, 1):
        for di in (-1, 0, 1):
            if dj == di == 0:
                continue
            src = (slice(max(-dj, 0), ny - max(dj, 0)), slice(max(-di, 0), nx - max(di, 0)))
            dst = (slice(max(dj, 0), ny - max(-dj, 0)), slice(max(di, 0), nx - max(-di, 0)))
            out.append((src, dst, math.hypot(dj, di)))
    return out


@functools.lru_cache(maxsize=64)
def _fee_fans(friction_deg: float, wall_friction_deg: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """The rake-independent parts of the FEE over the failure-plane angles: (delta rad, tan(beta + phi), cot beta,
    1 + cot beta / tan(beta + phi)); cached, as the resistance is evaluated every physics substep of a cut."""
    phi = math.radians(friction_deg)
    beta = np.radians(np.linspace(5.0, 85.0, 161))
    tan_bp, cot_b = np.tan(beta + phi), 1.0 / np.tan(beta)
    for a in (tan_bp, cot_b):
        a.flags.writeable = False
    nc_num = 1.0 + cot_b / tan_bp
    nc_num.flags.writeable = False
    return math.radians(wall_friction_deg), tan_bp, cot_b, nc_num


def fee_resistance(mat: Material, depth: float, width: float, rake: float, surcharge: float,
                   loose: bool) -> float:
    """Fundamental Earthmoving Equation (McKyes): cutting resistance in N for a blade at `rake` rad, depth m."""
    if depth <= 0.0:
        return 0.0
    delta, tan_bp, cot_b, nc_num = _fee_fans(mat.friction_deg, mat.wall_friction_deg)
    c = 0.0 if loose else mat.cohesion
    gamma = (mat.loose_density if loose else mat.density) * G
    rho = min(max(rake, math.radians(10.0)), math.radians(90.0))
    den = math.cos(rho + delta) + math.sin(rho + delta) / tan_bp
    den = np.where(den > 1e-6, den, np.nan)
    cot_r = 1.0 / math.tan(rho)
    n_gamma = (cot_r + cot_b) / (2.0 * den)
    n_c = nc_num / den
    n_q = (cot_r + cot_b) / den
    f = width * (gamma * depth ** 2 * n_gamma + c * depth * n_c + surcharge * depth * n_q)
    f = f[np.isfinite(f) & (f > 0)]
    return float(f.min()) if f.size else 0.0
