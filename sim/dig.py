"""Dig-cycle planning: task-space waypoints -> joint trajectories at the control rate.

A cycle is penetrate -> drag -> curl -> lift -> swing -> dump (then the next cycle's approach, or return).
The bucket chord angle asked for at each waypoint is clipped to what the joint and stroke limits allow
at that tip position; a tip position with no feasible bucket angle makes the dig unreachable.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.kinematics import Linkage

PHI_SCAN = np.radians(np.arange(-260.0, 61.0, 1.0))
PHI_MARGIN = math.radians(3.0)
TOOL_SPEED = 0.25       # m/s, tip speed while in soil
STROKE_USE = 0.8        # fraction of the flow-limited cylinder speed the plan may use
# the drag falls this much over its length, about the dig's depth: the tip is lowest where the drag runs on into
# the curl, under load, as in the paper's trajectories (Fig. 26), not somewhere along a flat drag or at a stop
DRAG_FALL_M = 0.04
CURL_PHI, PEN_PHI, DRAG_PHI, DUMP_PHI = (math.radians(a) for a in (-205.0, -80.0, -115.0, -40.0))


class UnreachableDig(ValueError):
    """A dig (or the dump) that the linkage cannot reach."""


@dataclass
class Waypoint:
    swing: float   # rad
    r: float       # tip x in the boom plane, m
    z: float       # tip z, m (world z; the boom plane origin F is at z = 0)
    phi: float     # desired bucket chord angle, rad


@dataclass
class Phase:
    name: str
    dig: int
    swing: np.ndarray   # (n,) rad
    angles: np.ndarray  # (n, 3) rad


def phi_range(lk: Linkage, r: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Feasible bucket-angle interval [lo, hi] (rad) at each tip position; NaN where none."""
    n, k = len(r), len(PHI_SCAN)
    tip = np.repeat(np.stack([r, z], 1), k, axis=0)
    q = lk.angles_from_tip(tip, np.tile(PHI_SCAN, n))
    ok = lk.within_limits(q).reshape(n, k)
    lo = np.where(ok.any(1), PHI_SCAN[np.argmax(ok, axis=1)], np.nan)
    hi = np.where(ok.any(1), PHI_SCAN[k - 1 - np.argmax(ok[:, ::-1], axis=1)], np.nan)
    return lo, hi


def clip_bucket_angle(lk: Linkage, r, z, phi) -> np.ndarray:
    lo, hi = phi_range(lk, np.atleast_1d(r), np.atleast_1d(z))
    lo, hi = lo + PHI_MARGIN, np.maximum(hi - PHI_MARGIN, lo + PHI_MARGIN)
    return np.clip(phi, lo, hi)  # NaN propagates from unreachable positions


def plane_coords(lk: Linkage, x: float, y: float) -> tuple[float, float]:
    """World (x, y) -> (swing angle rad, tip x in the boom plane m)."""
    return math.atan2(y, x), math.hypot(x, y) - float(lk.boom_foot[0])


def _segment(lk: Linkage, a: Waypoint, b: Waypoint, tool_speed: float | None, v_limit: np.ndarray,
             swing_speed: float, label: str) -> tuple[np.ndarray, float]:
    """(clipped bucket angles on 101 path samples rad, the duration s a cosine time law needs from a to b)."""
    u = np.linspace(0.0, 1.0, 101)
    r, z, ph = (np.interp(u, [0, 1], [getattr(a, k), getattr(b, k)]) for k in ("r", "z", "phi"))
    ph = clip_bucket_angle(lk, r, z, ph)
    if np.any(np.isnan(ph)):
        k = int(np.argmax(np.isnan(ph)))
        raise UnreachableDig(f"{label}: tip position r={r[k]:.2f} m, z={z[k]:.2f} m is out of reach")
    q = lk.angles_from_tip(np.stack([r, z], 1), ph)
    s = lk.strokes(q)
    # stroke per unit of path parameter over the flow-limited speed: the duration each cylinder needs
    rate = np.abs(np.diff(s, axis=0)).max(axis=0) * (len(u) - 1) / (STROKE_USE * v_limit)
    need = [rate.max(), abs(b.swing - a.swing) / (STROKE_USE * swing_speed)]
    if tool_speed:
        need.append(math.hypot(b.r - a.r, b.z - a.z) / tool_speed)
    return ph, max(0.4, 0.5 * math.pi * max(need))


def interpolate_path(lk: Linkage, a: Waypoint, targets: list[Waypoint], dt: float, tool_speed: float | None,
                     v_limit: np.ndarray, swing_speed: float,
                     label: str) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(swing (n,) rad, joint angles (n, 3) rad, for each target but the last the first tick past it) of one
    cosine time law over the straight segments a -> targets[0] -> targets[1] ...

    The path stops only at its ends. Each segment gets the share of the time its own cosine law would need:
    the joined law's rate over a segment's share is at most that segment's own law's peak, so no cylinder runs
    faster than STROKE_USE of its flow-limited speed (it may run faster than on the segment's own law, whose
    peak can fall where the strokes change slowly).
    """
    pts = [a, *targets]
    segs = [_segment(lk, p, b, tool_speed, v_limit, swing_speed, label) for p, b in zip(pts, pts[1:])]
    T = sum(d for _, d in segs)
    edges = np.concatenate([[0.0], np.cumsum([d for _, d in segs]) / T])
    n = int(math.ceil(T / dt))
    tt = (1.0 - np.cos(np.pi * np.arange(1, n + 1) / n)) / 2.0
    k = np.clip(np.searchsorted(edges, tt, side="right") - 1, 0, len(segs) - 1)
    loc = np.clip((tt - edges[k]) / np.diff(edges)[k], 0.0, 1.0)
    sw, r, z, ph = (np.empty(n) for _ in range(4))
    u = np.linspace(0.0, 1.0, 101)
    for j, (p, b) in enumerate(zip(pts, pts[1:])):
        m = k == j
        for arr, key in ((sw, "swing"), (r, "r"), (z, "z")):
            arr[m] = np.interp(loc[m], [0, 1], [getattr(p, key), getattr(b, key)])
        # the feasible bucket angle varies smoothly along the path: clipped on the coarse samples, interpolated
        ph[m] = np.interp(loc[m], u, segs[j][0])
    q = lk.angles_from_tip(np.stack([r, z], 1), ph)
    if np.any(np.isnan(q)):
        raise UnreachableDig(f"{label}: the path leaves the workspace")
    return sw, q, [int(np.searchsorted(k, j)) for j in range(1, len(segs))]


def interpolate(lk: Linkage, a: Waypoint, b: Waypoint, dt: float, tool_speed: float | None,
                v_limit: np.ndarray, swing_speed: float, label: str) -> tuple[np.ndarray, np.ndarray]:
    """Joint trajectory from a to b with a cosine time law, slow enough for the flow-limited cylinders."""
    sw, q, _ = interpolate_path(lk, a, [b], dt, tool_speed, v_limit, swing_speed, label)
    return sw, q


def dig_waypoints(lk: Linkage, dig, height_at, clearance: float) -> dict[str, Waypoint]:
    """Penetrate/drag/curl/lift waypoints of one dig; height_at((P,2) world xy) gives the ground heights, m.

    The dig's depth counts from the current ground under the drag path (the median height under each half),
    so a dig repeated in the same place goes one depth deeper each time; it is the drag's mean depth (the drag
    falls DRAG_FALL_M over its length).
    """
    psi, r0 = plane_coords(lk, dig.x, dig.y)
    r1 = r0 - dig.drag_length
    c, s = math.cos(psi), math.sin(psi)
    bf = float(lk.boom_foot[0])
    rr = np.linspace(r0, r1, 11)
    lat = np.array([-0.15, 0.0, 0.15])
    R, L = np.meshgrid(bf + rr, lat, indexing="ij")
    h = height_at(np.stack([R * c - L * s, R * s + L * c], -1).reshape(-1, 2)).reshape(len(rr), len(lat))
    ra = bf + np.array([r0, r0 + 0.1, r0 + 0.2])
    front = height_at(np.stack([ra * c, ra * s], 1))
    if not (np.isfinite(h).all() and np.isfinite(front).all()):
        raise UnreachableDig(f"dig at ({dig.x}, {dig.y}): its drag path (length {dig.drag_length} m towards the "
                             f"machine) runs off the terrain")
    z0, z1 = float(np.median(h[:6])), float(np.median(h[5:]))
    z_front = float(np.max(front))
    top = float(np.nanmax(h)) + clearance
    return {
        "approach": Waypoint(psi, r0 + 0.05, max(z0, z_front) + 0.20, PEN_PHI),
        "penetrate": Waypoint(psi, r0, z0 - dig.depth + DRAG_FALL_M / 2, PEN_PHI),
        "drag": Waypoint(psi, r1, z1 - dig.depth - DRAG_FALL_M / 2, DRAG_PHI),
        "curl": Waypoint(psi, r1 - 0.08, z1 - dig.depth + 0.30, CURL_PHI),
        "lift": Waypoint(psi, r1 - 0.10, top, CURL_PHI),
    }


def dump_waypoints(lk: Linkage, dump, ground: float) -> dict[str, Waypoint]:
    """Carry-over and dump waypoints above the dump spot."""
    psi, r = plane_coords(lk, dump.x, dump.y)
    z = ground + dump.release_height
    return {"swing": Waypoint(psi, r, z, CURL_PHI), "dump": Waypoint(psi, r, z, DUMP_PHI)}


def bucket_points(lk: Linkage, profile: np.ndarray, width: float, swing: np.ndarray, r: np.ndarray,
                  z: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """(N, P, 3) world points on the bucket's cross-section (both sides and the middle) at N tip poses.

    Tip at (r, z) in the boom plane, bucket chord at absolute angle phi, swing in rad; profile (P', 2) m.
    """
    c, s = np.cos(phi)[:, None], np.sin(phi)[:, None]
    px, pz = profile[:, 0] - lk.bucket_t[0], profile[:, 1] - lk.bucket_t[1]  # relative to the tip
    x = r[:, None] + c * px - s * pz
    zz = z[:, None] + s * px + c * pz
    lat = np.array([-width / 2.0, 0.0, width / 2.0])
    R = (float(lk.boom_foot[0]) + x)[:, :, None] + 0.0 * lat
    Y = np.broadcast_to(lat, R.shape)
    cs, sn = np.cos(swing)[:, None, None], np.sin(swing)[:, None, None]
    Z = np.broadcast_to(zz[:, :, None], R.shape)
    return np.stack([cs * R - sn * Y, sn * R + cs * Y, Z], -1).reshape(len(r), -1, 3)


def clear_path(lk: Linkage, a: Waypoint, b: Waypoint, height_at, profile: np.ndarray, width: float,
               margin: float = 0.05, clearance: float = 0.10) -> list[Waypoint]:
    """Waypoints after a that take the bucket from a to b without touching the ground (heights m).

    The straight path if it stays `margin` m above the ground under the bucket everywhere; otherwise up
    from a, across at a height that clears everything under the way by `clearance` m, and down to b, as
    an operator lifts the bucket over a trench wall or a pile.
    """
    u = np.linspace(0.0, 1.0, 41)
    sw, r, z, ph = (np.interp(u, [0, 1], [getattr(a, k), getattr(b, k)]) for k in ("swing", "r", "z", "phi"))
    pts = bucket_points(lk, profile, width, sw, r, z, ph)
    ground = height_at(pts[..., :2].reshape(-1, 2)).reshape(pts.shape[:2])
    gap = pts[..., 2] - ground  # NaN outside the terrain: nothing to hit there
    if not np.any(gap < margin):
        return [b]
    # raise the tip until every sampled point is above the ground under it
    need = np.nanmax(np.where(np.isfinite(gap), margin + clearance - gap, -np.inf), axis=1)
    top = float(np.max(z + np.maximum(need, 0.0)))
    top = max(top, a.z, b.z)
    return [Waypoint(a.swing, a.r, top, a.phi), Waypoint(b.swing, b.r, top, b.phi), b]


def check_reachable(lk: Linkage, digs, dump, height_at) -> None:
    """Fail before simulating if any dig's or the dump's waypoints are out of reach."""
    for i, d in enumerate(digs):
        try:
            wps = dig_waypoints(lk, d, height_at, 0.35)
        except UnreachableDig as exc:
            raise UnreachableDig(f"digs[{i}]: {exc}") from None
        for name, w in wps.items():
            if np.isnan(clip_bucket_angle(lk, w.r, w.z, w.phi)).any():
                raise UnreachableDig(f"digs[{i}] ({d.x}, {d.y}, depth {d.depth}): the {name} point "
                                     f"(r={w.r:.2f} m from the boom foot, z={w.z:.2f} m) is out of reach")
    for name, w in dump_waypoints(lk, dump, float(height_at(np.array([[dump.x, dump.y]]))[0])).items():
        if np.isnan(clip_bucket_angle(lk, w.r, w.z, w.phi)).any():
            raise UnreachableDig(f"dump ({dump.x}, {dump.y}): the {name} point is out of reach")
