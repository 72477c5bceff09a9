"""The 5D map's force index (paper §6.4.2, eq. 14): the bucket cylinder's net force at the dig's contact point.

F = P_H·A_H − P_R·A_R from the recorded head and rod pressures. The contact point is the lowest bucket-tip
point during the dig's penetrate/drag/curl phases (tip from the LVDT strokes and the swing through the
kinematics); the force index is F as the bucket arrives there (by default its Hann-weighted mean over the
0.25 s before it, which averages the pressure noise and the blade's oscillation; right after it the curl begins
and the blade's load drops within a tick, where the window's weights vanish). A
robust alternative is the median of F over the drag, which one pressure spike or an ambiguous lowest point (a
flat drag, a bucket stopped at its lowest) cannot move much; experiments/FORCE_CALIBRATION.md compares them.
Pure functions on arrays: no simulator, no recording reader.
"""
from __future__ import annotations

from statistics import NormalDist

import numpy as np

from perception.kinematics import Linkage

CONTACT_PHASES = ("penetrate", "drag", "curl")  # where the bucket is in the ground
CONTACT_WINDOW_S = 0.25  # s: the contact force is the Hann-weighted mean over this long before the contact time
# (0: interpolated). Under load the blade oscillates at 10-16 Hz by 0.4-1 kN: a flat mean keeps part of a period
# and moved by 4-8 % for a contact time 20 ms off (the flat 0.15 s window ending 0.05 s before it, until
# 2026-12-17: 16 of 330 digs over 3 %); a Hann window keeps a few percent of what a flat one keeps of an
# oscillation from 2 / 0.25 s = 8 Hz on (8 of 330 over 3 %, the 90th percentile 1.9 -> 1.3 %,
# experiments/FORCE_CALIBRATION.md §15), and it is centred where the flat window was, 0.125 s before the contact
CONTACT_GUARD_S = 0.0    # s: ... ending this long before it. The Hann weights vanish towards the window's end, so
# the curl's drop within a tick of the true lowest point weighs little in a window ending up to 40 ms late (the
# LVDT noise's reach; a flat window ending there read -10 %, hence a 0.05 s guard until 2026-12-17)
TIP_SMOOTH_S = 0.02      # s: half-width of the moving average of the tip height before its lowest point is taken
CURL_DROP_S = 0.06       # s: the contact time is looked for in the net force's drop into the curl within this of
# the lowest LVDT tip point (whose noise moves it by up to ~40 ms); the drop must stand DROP_SIGMAS above the
DROP_SIGMAS = 4.0        # tick-to-tick change of F over the drag before it (its robust spread), else the lowest point
ANCHOR_SIGMAS = 3.0      # the drag's end is the lowest point where the tip's smoothed height there lies within this
# many of its noise's sigmas of the level the drag's smoothed heights scatter about (their minimum plus its expected
# depth): on a flat drag the LVDT's lowest point wanders by up to 120 ms (held out: the index -11.7 %), while the
# true lowest lies within -50 ... +30 ms of the curl's marker (274 digs of 67 twin recordings): on the curl's first
# tick at 163, on the marker (the drag's last tick) at 69. The machine's inertia carries the tip down one more tick
# after the controller turns to the curl, so the drag's end is the curl's first tick, and the force's drop into the
# curl, mostly on the marker's tick, is not looked for there (it moved the contact time back to the marker: 20 of
# the 274 digs over 3 % against 15, the 90th percentile 2.2 against 1.7 %; experiments/FORCE_CALIBRATION.md §14)
DROP_FLOOR_N = 1.0       # N: the least spread that drop is measured against (a quantised force's MAD can be 0)
HOLD_SPEED_M_S = 0.05    # m/s: a tip slower than this while the index is read stood still (a hold, not a cut):
# the twin's resistance ramps in over 0.02 m/s (tanh), full at ~0.05; the LVDT noise alone reads ~0.01 m/s


def _finite_1d(x, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{what}: expected a non-empty 1-D array, got shape {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what}: contains NaN or inf")
    return a


def net_force(p_head, p_rod, a_head: float, a_rod: float) -> np.ndarray:
    """Paper eq. (14): cylinder net force F = P_H·A_H − P_R·A_R in N (pressures Pa, areas m²)."""
    ph, pr = np.asarray(p_head, dtype=float), np.asarray(p_rod, dtype=float)
    if ph.shape != pr.shape:
        raise ValueError(f"net_force: head pressures {ph.shape} and rod pressures {pr.shape} differ in shape")
    if ph.size == 0:
        raise ValueError("net_force: no pressure samples")
    if not (np.all(np.isfinite(ph)) and np.all(np.isfinite(pr))):
        raise ValueError("net_force: pressures contain NaN or inf")
    if not (np.isfinite(a_head) and np.isfinite(a_rod) and a_head > 0 and a_rod > 0):
        raise ValueError(f"net_force: areas must be positive, got A_H={a_head}, A_R={a_rod}")
    return ph * a_head - pr * a_rod


def phase_mask(t, events: list[tuple[float, int, str]], dig: int,
               phases: tuple[str, ...] = CONTACT_PHASES) -> np.ndarray:
    """(N,) bool: samples at times t (s) inside `phases` of dig `dig`, from (t s, dig index, phase) events.

    A phase runs from its marker (exclusive: that sample belongs to the phase before) to the next marker
    (inclusive: the last tick of the phase is stamped with the next marker's time).
    """
    tt = _finite_1d(t, "phase_mask: t")
    ev = sorted(events, key=lambda e: e[0])
    mask = np.zeros(len(tt), dtype=bool)
    for k, (t0, idx, name) in enumerate(ev):
        if idx != dig or name not in phases:
            continue
        t1 = ev[k + 1][0] if k + 1 < len(ev) else np.inf
        eps = 1e-6  # the markers' and the samples' stamps are the same clock, rounded to ns
        mask |= (tt > t0 + eps) & (tt <= t1 + eps)
    return mask


def tip_positions(lk: Linkage, strokes, swing) -> np.ndarray:
    """(N,3) bucket-tip positions in `world` (m) from (N,3) LVDT strokes (m) and (N,) swing angles (rad)."""
    s = np.asarray(strokes, dtype=float)
    sw = _finite_1d(swing, "tip_positions: swing")
    if s.ndim != 2 or s.shape != (len(sw), 3):
        raise ValueError(f"tip_positions: strokes {s.shape} must be ({len(sw)}, 3) to match swing")
    return lk.tip_world(lk.joint_angles(s), sw)


def _moving_average(x: np.ndarray, half: int) -> np.ndarray:
    """Centred moving average over 2*half+1 samples, shrinking at the ends (no padding bias)."""
    if half <= 0:
        return x
    c = np.concatenate([[0.0], np.cumsum(x)])
    k = np.arange(len(x))
    lo, hi = np.maximum(k - half, 0), np.minimum(k + half + 1, len(x))
    return (c[hi] - c[lo]) / (hi - lo)


def contact_point(t, tip_xyz, mask, smooth_s: float = 0.0,
                  drag_end: float | None = None) -> tuple[np.ndarray, float, int]:
    """(contact point xyz m, its time s, its sample index): the lowest tip point among the masked samples.

    smooth_s > 0 averages the tip height over +-smooth_s s first: on a flat drag the lowest point differs from
    its neighbours by less than the LVDT noise moves the computed tip, and the average keeps the choice
    where the tip truly was lowest. The point returned is the measured (unsmoothed) tip. drag_end (s, the
    curl's marker): the drag's end is the curl's first tick (the marker's own tick where the mask ends there);
    where the smoothed height there lies within ANCHOR_SIGMAS of its noise of the level the smoothed heights
    scatter about (their minimum plus its expected depth, _anchor_depth), a flat drag, the lowest point is the
    drag's end.
    """
    k, _ = _lowest(t, tip_xyz, mask, smooth_s, drag_end)
    return np.asarray(tip_xyz, dtype=float)[k].copy(), float(np.asarray(t, float)[k]), k


def _lowest(t, tip_xyz, mask, smooth_s: float, drag_end: float | None) -> tuple[int, bool]:
    """(the contact point's sample index, whether it is the drag's end): contact_point's rule, inputs checked."""
    tt = _finite_1d(t, "contact_point: t")
    tip = np.asarray(tip_xyz, dtype=float)
    m = np.asarray(mask, dtype=bool)
    if tip.shape != (len(tt), 3) or m.shape != tt.shape:
        raise ValueError(f"contact_point: t {tt.shape}, tip {tip.shape} and mask {m.shape} do not match")
    if not m.any():
        raise ValueError("contact_point: no sample inside the contact phases")
    if not np.all(np.isfinite(tip[m])):
        raise ValueError("contact_point: tip positions in the contact phases contain NaN or inf")
    z, sigma, n_ind = _smoothed_heights(tt, tip[:, 2], m, smooth_s)
    k = int(np.argmin(z))  # the first of equal minima: the moment the tip first reached its lowest
    if drag_end is not None:
        e = int(np.searchsorted(tt, drag_end + 1e-6))  # the curl's first tick (ANCHOR_SIGMAS: why)
        if not (e < len(tt) and np.isfinite(z[e])):
            e = int(np.searchsorted(tt, drag_end - 1e-6))  # a mask ending on the marker: its last tick
        if e < len(tt) and np.isfinite(z[e]) and z[e] - z[k] <= (ANCHOR_SIGMAS + _anchor_depth(n_ind)) * sigma:
            return e, True
    return k, False


def _anchor_depth(n: float) -> float:
    """The expected depth, in sigmas, of the lowest of n normal values below their mean (Blom's approximation of
    the normal order statistic; 0 for n <= 1). Approximate here: the smoothed heights are a moving average (not
    independent), and n counts the whole contact mask, whose penetrate and curl heights hardly compete for the
    minimum, so the bound it gives is, if anything, loose."""
    return NormalDist().inv_cdf((n - 0.375) / (n + 0.25)) if n > 1 else 0.0


def _smoothed_heights(t: np.ndarray, z: np.ndarray, m: np.ndarray,
                      smooth_s: float) -> tuple[np.ndarray, float, float]:
    """(the tip heights averaged over +-smooth_s s within the mask, inf outside it; their noise's sigma, m, from
    the masked heights' tick-to-tick changes about their median: the LVDT noise, not the motion; how many
    independent averages the mask holds)."""
    half = 0
    if smooth_s > 0.0 and len(t) > 1:
        dt = float(np.median(np.diff(t)))
        half = int(round(smooth_s / dt)) if dt > 0 else 0
    zs = z.copy()
    if half:
        # average only over contact-phase samples: the approach above the ground must not lift the ends
        zs = _moving_average(np.where(m, z, 0.0), half) / np.maximum(_moving_average(m.astype(float), half), 1e-12)
    dz = np.diff(z[m])
    sigma = 1.4826 * float(np.median(np.abs(dz - np.median(dz)))) / np.sqrt(2.0 * (2 * half + 1)) if len(dz) else 0.0
    return np.where(m, zs, np.inf), sigma, float(m.sum()) / (2 * half + 1)


def force_at(t_force, force, t_query: float) -> float:
    """Force (N) at time t_query (s), linearly interpolated between its samples (times s, increasing)."""
    tf, f = _finite_1d(t_force, "force_at: times"), _finite_1d(force, "force_at: force")
    if tf.shape != f.shape:
        raise ValueError(f"force_at: times {tf.shape} and forces {f.shape} differ in shape")
    if np.any(np.diff(tf) < 0):
        raise ValueError("force_at: times must be non-decreasing")
    if not (tf[0] - 1e-9 <= t_query <= tf[-1] + 1e-9):
        raise ValueError(f"force_at: {t_query:.3f} s lies outside the force samples [{tf[0]:.3f}, {tf[-1]:.3f}] s")
    return float(np.interp(t_query, tf, f))


def curl_onset(t_force, force, t_near: float, reach_s: float = CURL_DROP_S, sigmas: float = DROP_SIGMAS,
               before_s: float = 0.5) -> float | None:
    """The time (s) of the last force sample before the net force's first tick-to-tick drop within reach_s of
    t_near (s) that exceeds `sigmas` times the robust spread (1.4826 MAD) of F's tick-to-tick change over the
    before_s s before that reach; None without such a drop. The first, not the largest: the drag's thrust ends
    with a drop, the curl takes up part of the load, and unloads the cylinder with a larger drop ticks later
    (a held-out mixture dig read that one 60 ms late, -3.1 %).

    Why: at the lowest point the drag ends and the curl begins, and the curl unloads the bucket cylinder within a
    tick (0.5-0.7 kN on scenario5d's digs), where the tip's height, from LVDT strokes 2 mm noisy at the tip, is
    flat to within that noise over ±30 ms: the force's sharp drop times the end of the contact better than the
    height. The spread has a floor (a tenth of the changes' standard deviation, and DROP_FLOOR_N): a quantised or
    noise-free force has a MAD of 0, and any step would stand out of it."""
    tf, f = _finite_1d(t_force, "curl_onset: t_force"), _finite_1d(force, "curl_onset: force")
    if tf.shape != f.shape:
        raise ValueError(f"curl_onset: {len(tf)} force times but {len(f)} forces")
    if np.any(np.diff(tf) < 0):
        raise ValueError("curl_onset: force times must be non-decreasing")
    w = np.flatnonzero((tf > t_near - reach_s) & (tf <= t_near + reach_s))
    if len(w) < 2:
        return None
    drops = f[w[:-1]] - f[w[1:]]
    ref = np.flatnonzero((tf > t_near - reach_s - before_s) & (tf <= t_near - reach_s))
    if len(ref) < 10:
        return None
    dif = np.diff(f[ref])
    spread = max(1.4826 * float(np.median(np.abs(dif - np.median(dif)))), 0.1 * float(np.std(dif)), DROP_FLOOR_N)
    sure = np.flatnonzero(drops > sigmas * spread)
    # the first: the curl may load the cylinder again, even above the drag's level, before it unloads it (a
    # held-out sand dig: -586 N at the contact's end, then +1.4 kN over five ticks), so neither the largest drop
    # nor one that the force must not recover from marks the contact's end
    return float(tf[w[sure[0]]]) if len(sure) else None


def force_index(t, tip_xyz, mask, t_force, force, window_s: float = 0.0, smooth_s: float = 0.0,
                guard_s: float = 0.0, curl_drop: bool = False,
                drag_end: float | None = None) -> tuple[float, np.ndarray, float]:
    """(force index N, contact point xyz m, contact time s): net force at the lowest tip point of the mask.

    window_s = 0: the force interpolated at the contact time (the paper's reading); > 0: the Hann-weighted mean
    of the force samples over the window_s s ending guard_s s before it (contact_window_mean), the force with
    which the bucket arrives at its lowest point (one pressure sample's noise, the blade's oscillation and a
    contact time a few ticks off move it little; the turn into the curl, where the load drops within a tick,
    weighs little). smooth_s: see
    contact_point. curl_drop: the contact time is the force's drop into the curl near the lowest point where it
    has one (curl_onset), and the contact point the tip there; not where the lowest point is the drag's end
    (drag_end: see contact_point), which is the curl's first tick already.
    """
    k, anchored = _lowest(t, tip_xyz, mask, smooth_s, drag_end)
    cp, tc = np.asarray(tip_xyz, float)[k].copy(), float(np.asarray(t, float)[k])
    if curl_drop and not anchored:
        onset = curl_onset(t_force, force, tc, CURL_DROP_S)
        if onset is not None:
            tt = np.asarray(t, float)
            k = int(np.argmin(np.abs(tt - onset)))
            cp, tc = np.asarray(tip_xyz, float)[k].copy(), onset
    if window_s <= 0.0:
        return force_at(t_force, force, tc), cp, tc
    tf, f = _finite_1d(t_force, "force_index: times"), _finite_1d(force, "force_index: force")
    if tf.shape != f.shape:
        raise ValueError(f"force_index: times {tf.shape} and forces {f.shape} differ in shape")
    mean = contact_window_mean(tf, f, tc, window_s, guard_s)
    return (force_at(tf, f, tc) if mean is None else mean), cp, tc


def contact_window_mean(t_force: np.ndarray, force: np.ndarray, t_c: float, window_s: float = CONTACT_WINDOW_S,
                        guard_s: float = CONTACT_GUARD_S) -> float | None:
    """The force index's reading (N) of force samples (times s, increasing; N): their mean over
    (t_c - guard_s - window_s, t_c - guard_s] weighted by a Hann window, sin^2(pi u) at the fraction u of the
    window (CONTACT_WINDOW_S: why); None where no sample inside has a weight (the window's ends weigh nothing).
    On an even clock a tick-to-tick chatter cancels exactly; a dropped sample leaves one tick's share of it."""
    tf, f = np.asarray(t_force, float), np.asarray(force, float)
    if tf.ndim != 1 or tf.shape != f.shape:
        raise ValueError(f"contact_window_mean: times {tf.shape} and forces {f.shape} must be one-dimensional and "
                         f"of one length")
    if not (window_s > 0) or not np.isfinite(t_c):
        return None
    t0 = t_c - guard_s - window_s
    near = np.flatnonzero((tf > t0 + 1e-6) & (tf <= t0 + window_s + 1e-6))  # half-open: a whole number of ticks
    if not near.size:
        return None
    w = np.sin(np.pi * (tf[near] - t0) / window_s) ** 2
    w[w < 1e-12] = 0.0  # the window's ends (sin^2 of pi is 1e-32, not 0)
    return float(np.sum(w * f[near]) / np.sum(w)) if np.sum(w) > 0 else None


def force_index_median(t_force, force, drag_mask) -> float:
    """Robust force index: median of the net force (N) over the drag samples (mask over t_force)."""
    f = _finite_1d(force, "force_index_median: force")
    m = np.asarray(drag_mask, dtype=bool)
    if m.shape != f.shape or np.shape(t_force) != f.shape:
        raise ValueError(f"force_index_median: times {np.shape(t_force)}, forces {f.shape} and mask {m.shape} "
                         f"do not match")
    if not m.any():
        raise ValueError("force_index_median: no force sample inside the drag")
    return float(np.median(f[m]))


def tip_speed(t, tip_xyz, t0: float, t1: float, avg_s: float = TIP_SMOOTH_S) -> float:
    """Mean tip speed (m/s) from t0 to t1 (s): the distance between the tip's (N,3 m, times t s) mean positions
    within +-avg_s of each (the LVDT noise averaged) over t1 - t0; NaN where either has no sample."""
    tt = _finite_1d(t, "tip_speed: t")
    tip = np.asarray(tip_xyz, dtype=float)
    if tip.shape != (len(tt), 3):
        raise ValueError(f"tip_speed: tip {tip.shape} must be ({len(tt)}, 3)")
    if not t1 > t0:
        raise ValueError(f"tip_speed: t1 {t1} must come after t0 {t0}")
    near = [np.abs(tt - x) <= avg_s + 1e-9 for x in (t0, t1)]
    if not (near[0].any() and near[1].any()):
        return float("nan")
    return float(np.linalg.norm(tip[near[1]].mean(0) - tip[near[0]].mean(0)) / (t1 - t0))


def dig_force_index(lk: Linkage, t, strokes, swing, t_pressure, p_head, p_rod, a_head: float, a_rod: float,
                    events: list[tuple[float, int, str]], dig: int, window_s: float = CONTACT_WINDOW_S,
                    smooth_s: float = TIP_SMOOTH_S, guard_s: float = CONTACT_GUARD_S, curl_drop: bool = True,
                    anchor: bool = True) -> dict:
    """Per dig from recorded arrays: force_index_n, contact_point [x,y,z], contact_time_s, force_drag_median_n,
    contact_speed_m_s (the tip's mean speed over the index's window: below HOLD_SPEED_M_S the bucket stood still
    as it reached its lowest point, and the index is a hold's transient rather than a cut's force).

    t, strokes (N,3) and swing come from the joint states; t_pressure, p_head, p_rod (Pa) from the bucket
    cylinder's transducers; events as (t s, dig index, phase). The window before the contact time takes
    only force samples inside the contact phases. curl_drop: the contact time from the force's drop into the
    curl near the lowest tip point (curl_onset), where it has one and the drag's end was not taken. anchor: on
    a flat drag the lowest point is the drag's end, the curl's first tick after the dig's curl marker
    (force_index's drag_end), where the events have one.
    """
    tip = tip_positions(lk, strokes, swing)
    f = net_force(p_head, p_rod, a_head, a_rod)
    tp = _finite_1d(t_pressure, "dig_force_index: pressure times")
    fmask = phase_mask(tp, events, dig)
    if not fmask.any():
        raise ValueError(f"dig_force_index: dig {dig} has no pressure sample inside its contact phases")
    curl = [e[0] for e in events if e[1] == dig and e[2] == "curl"]
    fi, cp, tc = force_index(t, tip, phase_mask(t, events, dig), tp[fmask], f[fmask], window_s, smooth_s, guard_s,
                             curl_drop, min(curl) if curl and anchor else None)
    med = force_index_median(tp, f, phase_mask(tp, events, dig, ("drag",)))
    return {"force_index_n": fi, "contact_point": cp.tolist(), "contact_time_s": tc, "force_drag_median_n": med,
            "contact_speed_m_s": tip_speed(t, tip, *_reading_span(tc, window_s, guard_s))}


def _reading_span(tc: float, window_s: float, guard_s: float) -> tuple[float, float]:
    """(t0, t1) s: where the index is read, the middle half of its window (where the Hann weights lie; the
    window's end, at the contact, meets the curl's start), for the tip's speed there; an interpolated index
    (window_s 0) is read over the CONTACT_WINDOW_S before it."""
    w = window_s if window_s > 0 else CONTACT_WINDOW_S
    end = tc - guard_s
    return end - 0.75 * w, end - 0.25 * w
