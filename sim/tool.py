"""Soil-tool interaction: the bucket cuts the soil, carries it, spills its overflow, resists, and dumps.

The bucket never collides with the height field; the soil acts on it only through what is here: carving
the cells above the bucket at their centres, the weight of its contents, and the Fundamental Earthmoving
Equation's resistance against the tip's motion.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.bucket import Bucket
from sim.soil import G, Soil, fee_resistance

DUMP_TIME = 0.6          # s to empty the bucket once it faces down
TIPPED = -0.3            # the opening's world z component below which contents pour out
SPILL_RING = 2           # cells around the bucket's footprint that take its overflow
SPILL_MAX_RISE_M = 0.15  # m: a tick's overflow that would raise its ring more than this spreads wider (the
                         # dig cycle's heaped loads raised it by at most 0.063 m a tick: scenario2, measured
                         # on natural ground 3)
SPILL_RING_MAX = 64      # cells: the widest such ring
FEE_SPEED = 0.02         # m/s over which the resistance ramps up from standstill


@dataclass
class CutReport:
    """What the bucket did to the soil in one tick: bank volume cut (m^3), masses per material (kg)."""
    bank_volume: float
    cut_mass: np.ndarray
    spilled_mass: np.ndarray
    released_kg: float = 0.0


BLADE_TICK_TRAVEL_M = 0.02  # m the blade travels in one 10 ms tick near the soil, at most (2 m/s)

def prism_floor(profile: np.ndarray, width: float, R: np.ndarray, p: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Lowest world z (m) where the vertical line through each world xy (N,2) m meets the bucket posed at (R, p):
    its closed cross-section `profile` ((K,2) x, z in the bucket frame, m) extruded over `width` m along the
    frame's y; inf where the line misses it. The prism's end caps are not crossed: the bucket's y axis stays
    horizontal (the twin's joints are a swing about z and hinges about y), so a vertical line meets its sides
    only through the extruded faces."""
    c = np.column_stack([xy - p[:2], np.full(len(xy), -p[2])]) @ R   # the line's point at world z = 0, bucket frame
    d = R[2]                                                          # world +z in the bucket frame
    if not len(xy):
        return np.full(0, np.inf)
    a = profile
    e = np.roll(profile, -1, axis=0)                                  # the faces a -> e of the closed section
    ex, ez = (e - a).T
    den = d[0] * ez - d[2] * ex
    face = np.abs(den) >= 1e-12   # a face parallel to the line: its neighbours bound the solid there
    a, ex, ez, den = a[face, :, None], ex[face, None], ez[face, None], den[face, None]
    # all faces at once, (faces, lines): the per-face loop's Python overhead ran at every tick of a cut
    t = -((c[:, 0] - a[:, 0]) * ez - (c[:, 2] - a[:, 1]) * ex) / den   # world z of the crossing
    xb, zb, yb = c[:, 0] + t * d[0], c[:, 2] + t * d[2], c[:, 1] + t * d[1]
    u = ((xb - a[:, 0]) * ex + (zb - a[:, 1]) * ez) / (ex * ex + ez * ez)
    hit = (u >= 0.0) & (u <= 1.0) & (np.abs(yb) <= 0.5 * width)
    if not len(t):   # every face parallel to the line
        return np.full(len(xy), np.inf)
    return np.where(hit, t, np.inf).min(axis=0)


class BucketTool:
    """The bucket as a soil tool: its contents (kg per material) and what it does to the soil."""

    def __init__(self, bucket: Bucket, soil: Soil, materials: list):
        self.bucket = bucket
        self.soil = soil
        self.materials = materials
        self.capacity = bucket.heaped_m3
        # the prism's bounding box (bucket frame): a cheap "is it near the ground" test before each cut
        (x_lo, z_lo), (x_hi, z_hi) = bucket.profile.min(0), bucket.profile.max(0)
        lo, hi = (x_lo, -0.5 * bucket.width, z_lo), (x_hi, 0.5 * bucket.width, z_hi)
        self.box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        self.cavity_centre = bucket.cavity_centre
        self.plate = bucket.floor_direction
        p = bucket.profile
        self.lip = np.array([(p[0, 0] + p[-1, 0]) / 2.0, 0.0, (p[0, 1] + p[-1, 1]) / 2.0])
        self.load = np.zeros(len(materials))
        self.pour_rate = 0.0  # kg/s while tipped over
        self.releases = 0
        self.widened_spills = 0   # times a tick's overflow ring was widened (SPILL_MAX_RISE_M)
        self.spill_window: tuple[int, int, int, int] | None = None   # rows j0:j1, columns i0:i1
        self.mark_ground()

    # --- state ------------------------------------------------------------------------------------
    def loose_volume(self) -> float:
        """Loose volume of the contents, m^3."""
        return float((self.load / self.soil.rho_loose).sum())

    def mark_ground(self) -> None:
        """Remember the ground as a dig begins: the cutting resistance counts depth from it."""
        self.ref_height = self.soil.height()
        self.ref_mat = self.soil.top_material()
        self.ref_loose = self.soil.loose_mass > 0

    def ground_ref_at(self, xy: np.ndarray) -> tuple[float, int, bool]:
        """(height m, material, loose) of the remembered ground at world xy; -inf outside the grid."""
        s = self.soil
        i = math.floor((float(xy[0]) - s.x0) / s.cell + 0.5)
        j = math.floor((float(xy[1]) - s.y0) / s.cell + 0.5)
        ny, nx = s.shape
        if not (0 <= i < nx and 0 <= j < ny):
            return -math.inf, 0, False
        return float(self.ref_height[j, i]), int(self.ref_mat[j, i]), bool(self.ref_loose[j, i])

    # --- forces -----------------------------------------------------------------------------------
    def near_soil(self, tip: np.ndarray, margin: float) -> bool:
        """Whether the blade at world `tip` (m) may resist within the tick: the tip within `reach` of the highest
        cell within one cell and `reach` of it, reach = max(margin, one cell + BLADE_TICK_TRAVEL_M). wrench reads
        the ground one cell ahead of the tip along its motion (down, that point lies up to a cell below it), so
        coarse cells need more than the margin. The local soil, not the site's highest: a dump pile or a raised
        layer elsewhere would keep it true over most of a cycle."""
        s = self.soil
        x, y, z = float(tip[0]), float(tip[1]), float(tip[2])
        reach = max(margin, s.cell + BLADE_TICK_TRAVEL_M)
        if z >= s.top + reach:
            return False
        grow = s.cell + reach
        win = s.box_window(x - grow, x + grow, y - grow, y + grow)
        if win is None:
            return False  # off the grid: no soil to cut
        return z < float(s.height(*win).max()) + reach

    def wrench(self, R: np.ndarray, p: np.ndarray, com: np.ndarray, tip: np.ndarray, v: np.ndarray,
               resist: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Force and torque about the bucket's COM (N, N m): the contents' weight and the FEE resistance.

        The resistance acts whenever the blade moves into soil, whatever the machine is doing, with the
        depth of cut counted from the ground remembered at the dig's start. It reads the ground one cell ahead
        of the tip along its motion. In scalars: this runs at every physics substep near the soil, where numpy's
        per-call overhead on 3-vectors was most of its cost.
        """
        fx = fy = fz = tx = ty = tz = 0.0
        mass = float(self.load.sum())
        if mass > 0:
            fz = -mass * G
            c = p + R @ self.cavity_centre - com
            tx, ty = float(c[1]) * fz, -float(c[0]) * fz   # (c x (0, 0, fz))
        vx, vy, vz = float(v[0]), float(v[1]), float(v[2])
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if resist and speed > 1e-6:
            ux, uy, uz = vx / speed, vy / speed, vz / speed
            x, y, z = float(tip[0]), float(tip[1]), float(tip[2])
            cell = self.soil.cell
            h_ahead = self.soil.height_at_point(x + ux * cell, y + uy * cell)
            if h_ahead > z + uz * cell:  # the blade meets soil ahead (NaN, off the grid, compares False)
                ref_h, ref_mat, ref_loose = self.ground_ref_at((x, y))
                depth = max(ref_h, h_ahead) - z
                # the plate runs from the edge back into the bucket: moving back along it (into its own cut) the
                # blade meets no new soil; leading with the edge, or sideways (the side plates, as a 90 deg
                # blade), it cuts. McKyes' rake is the plate's angle to the travel direction behind the edge:
                # acos(-plate.u). Resisting any motion (and with acos(+plate.u), a 90 deg blade at every cut)
                # made the explicit 10 ms force reverse the tip every tick: a 50 Hz chatter of several kN.
                pl = R @ self.plate
                lead = -(float(pl[0]) * ux + float(pl[1]) * uy + float(pl[2]) * uz)
                if depth > 0 and lead >= 0.0:
                    mat = self.materials[ref_mat]
                    rake = math.acos(min(lead, 1.0))
                    q = mat.loose_density * G * self.loose_volume() / (self.bucket.width * 0.3)
                    k = -fee_resistance(mat, depth, self.bucket.width, rake, q, loose=ref_loose) \
                        * math.tanh(speed / FEE_SPEED)
                    gx, gy, gz = ux * k, uy * k, uz * k
                    rx, ry, rz = x - float(com[0]), y - float(com[1]), z - float(com[2])
                    fx, fy, fz = fx + gx, fy + gy, fz + gz
                    tx, ty, tz = tx + ry * gz - rz * gy, ty + rz * gx - rx * gz, tz + rx * gy - ry * gx
        return np.array([fx, fy, fz]), np.array([tx, ty, tz])

    # --- cutting ----------------------------------------------------------------------------------
    def carve(self, R: np.ndarray, p: np.ndarray) -> CutReport | None:
        """Lower the cells above the bucket at pose (R, p) to it at their centres; the cut enters the bucket."""
        box = self.box @ R.T + p  # cheap test on the bucket's bounding box before the cells under it
        lo = float(box[:, 2].min())
        s = self.soil
        if lo >= s.top:
            return None
        (x0, y0), (x1, y1) = box[:, :2].min(0), box[:, :2].max(0)
        win = s.box_window(float(x0), float(x1), float(y0), float(y1))
        if win is None or lo >= s.height(*win).max():
            return None
        cut = s.carve(self.centre_floor(R, p, *win))
        if cut.mass.sum() <= 0:
            return None
        self.load += cut.mass
        spill = np.zeros_like(self.load)
        vol = self.loose_volume()
        if vol > self.capacity:
            spill = self.load * ((vol - self.capacity) / vol)
            self.load -= spill
            kg, mat = float(spill.sum()), int(np.argmax(spill))
            rj, ri = self._spill_cells(cut.footprint, kg / float(s.rho_loose[mat]))
            s.deposit(rj, ri, np.ones(len(rj)), kg, mat)
            if len(rj):   # the box of the cells spilled on since the last take_spill_window()
                box = (int(rj.min()), int(rj.max()) + 1, int(ri.min()), int(ri.max()) + 1)
                w = self.spill_window
                self.spill_window = box if w is None else (min(w[0], box[0]), max(w[1], box[1]),
                                                           min(w[2], box[2]), max(w[3], box[3]))
        return CutReport(cut.bank_volume, cut.mass, spill)

    def centre_floor(self, R: np.ndarray, p: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
        """(N,3) world points m: the bucket's lowest surface at pose (R, p) over the centre of each cell of the
        window that it lies over.

        The height field is its cells' centre heights (the physics' and the cameras' terrain runs through them),
        so a cut lowers a cell to the bucket at its centre. Lowering it to the lowest bucket point anywhere over
        its square (the envelope's points in it) widened every trench by half a cell each side: 7-12 % more bank
        than the bucket sweeps on a 0.4 m drag, by heading and pitch (9-10 % in `tests/test_soil.py`)."""
        s = self.soil
        jj, ii = np.mgrid[rows, cols]
        x, y = s.x0 + ii.ravel() * s.cell, s.y0 + jj.ravel() * s.cell
        z = prism_floor(self.bucket.profile, self.bucket.width, R, p, np.stack([x, y], axis=1))
        ok = np.isfinite(z)
        return np.stack([x[ok], y[ok], z[ok]], axis=1)

    def _spill_cells(self, footprint: tuple[np.ndarray, np.ndarray], volume: float) -> tuple[np.ndarray, np.ndarray]:
        """The ring round the footprint that takes a tick's overflow of `volume` m^3 (loose): SPILL_RING cells
        wide, widened (doubling) until it rises at most SPILL_MAX_RISE_M.

        Why: a bucket driven under the surface pushes a whole column aside in one tick; in the narrow ring it
        would stand metres high and leave the height field. Loose soil would slump at once; the wider ring is
        that slump's cheap stand-in (a relaxation there cost 5x the physics step)."""
        s, width = self.soil, SPILL_RING
        rj, ri = s.ring(*footprint, width)
        while len(rj) and volume / (len(rj) * s.cell_area) > SPILL_MAX_RISE_M and width < SPILL_RING_MAX:
            width *= 2
            rj, ri = s.ring(*footprint, width)
            self.widened_spills += 1
        return rj, ri

    def take_spill_window(self, margin: int) -> tuple[slice, slice] | None:
        """The cells spilled on since the last call, as (rows, columns) grown by margin cells; None if none."""
        w, self.spill_window = self.spill_window, None
        if w is None:
            return None
        return self.soil.window(np.array([w[0], w[1] - 1]), np.array([w[2], w[3] - 1]), margin)

    # --- dumping ----------------------------------------------------------------------------------
    def pour(self, R: np.ndarray, p: np.ndarray, dt: float) -> float:
        """Pour contents out for dt s while the opening faces down; returns kg released.

        The rate is fixed as the bucket tips over, so that a full bucket empties in DUMP_TIME.
        """
        opening = -R[:, 2]
        if opening[2] > TIPPED or self.load.sum() <= 0:
            self.pour_rate = 0.0
            return 0.0
        if self.pour_rate <= 0.0:
            self.pour_rate = float(self.load.sum()) / DUMP_TIME
        return self.release(min(self.pour_rate * dt, float(self.load.sum())), R, p)

    def release(self, kg: float, R: np.ndarray, p: np.ndarray) -> float:
        """Let kg of the contents fall under the lip (a disk of loose material); returns kg released."""
        if kg <= 0:
            return 0.0
        lip = p + R @ self.lip
        part = self.load * (kg / float(self.load.sum()))
        xy = (float(lip[0]), float(lip[1]))
        self.soil.deposit_disk(xy, 0.12, float(part.sum()), int(np.argmax(part)))
        self.releases += 1
        if self.releases % 10 == 0:  # let the growing heap slump while it is poured, coarsely
            j, i, _ = self.soil.cell_index(np.array([xy]))
            self.soil.relax(*self.soil.window(j, i, 30), tol=2e-3, max_iter=200)
        self.load -= part
        self.load[self.load < 1e-12] = 0.0
        return float(part.sum())
