"""plots/*.png of a monitoring run: estimate vs truth per dig (like the paper's Fig. 17), height change, clouds."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.contract import GROUND_VOLUME
from pipeline import calibration as cal
from pipeline.state import RunState

CLOUD_SAMPLE = 60000  # points per scatter panel: enough to see the ground, quick to draw
MESH_SAMPLE = 20000   # points sampled on the bucket's CAD mesh for the registration figure


def write_plots(state: RunState) -> list[Path]:
    """Output stage: the figures under out/plots, in the order the report shows them."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plots = state.out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    paths = [_volume_vs_truth(state, plt, plots / "volume_vs_truth.png")]
    if state.ground.digs:
        paths.append(_height_difference(state, plt, plots / "height_difference.png"))
    if state.captures.digs:
        paths.append(_clouds(state, plt, plots / "cloud_before_after.png"))
    paths += bucket_plots(state, plt, plots)
    if state.soil_classes is not None and state.soil_classes.model_info.get("heldout"):
        paths.append(_soil_confusion(state, plt, plots / "soil_confusion.png"))
    if state.map5d is not None and state.map5d.grid is not None:
        paths.append(_map5d(state, plt, plots / "map5d.png"))
    if state.occlusion is not None and state.occlusion.digs:
        paths.append(_occlusion(state, plt, plots / OCCLUSION_PLOT))
    return paths


OCCLUSION_PLOT = "occlusion.png"


def extent(g) -> list[float]:
    """imshow's [left, right, bottom, top] of a grid's cells, m."""
    return [g.x0 - g.cell / 2, g.x0 + (g.nx - 0.5) * g.cell, g.y0 - g.cell / 2, g.y0 + (g.ny - 0.5) * g.cell]


def saved(plt, fig, path: Path, dpi: int = 100) -> Path:
    """Lay out, write and close a figure; its path."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _occlusion(state: RunState, plt, path: Path) -> Path:
    """Like the paper's Figs 21-24: which cells the camera saw and which the bucket's path rebuilt, the tip
    trajectory in 3D, the fused map, and (with truth) its deviation from the true surface."""
    from matplotlib.colors import ListedColormap
    from perception.occlusion import LABELS
    occ = state.occlusion
    last = max(occ.digs)
    od = occ.digs[last]
    g = od.fused.grid
    ext = extent(g)
    roi = state.region.roi
    fig = plt.figure(figsize=(18, 4.8))
    a0 = fig.add_subplot(1, 4, 1)
    cmap = ListedColormap(["#4c72b0", "#8fb0de", "#dd8452", "#55a868", "#bbbbbb", "#c44e52"])
    a0.imshow(np.where(roi, od.labels, np.nan), origin="lower", extent=ext, cmap=cmap, vmin=-0.5, vmax=5.5,
              interpolation="nearest")
    for k, name in LABELS.items():
        a0.plot([], [], "s", color=cmap(k), label=name)
    a0.legend(fontsize=7, loc="upper right")
    a0.set_title(f"after dig {last}: seen / rebuilt / unknown", fontsize=9)
    a1 = fig.add_subplot(1, 4, 2, projection="3d")
    X, Y = g.centres()
    z = np.where(roi, od.fused.mean, np.nan)
    a1.plot_surface(X, Y, z, cmap="terrain", linewidth=0, alpha=0.6, rstride=2, cstride=2)
    for i, d in sorted(occ.digs.items()):
        if d.tip_path is not None:
            a1.plot(*d.tip_path.T, lw=1.2, label=f"dig {i}")
    a1.set_title("bucket-tip trajectory over the fused map", fontsize=9)
    if any(d.tip_path is not None for d in occ.digs.values()):
        a1.legend(fontsize=6)
    a2 = fig.add_subplot(1, 4, 3)
    im = a2.imshow(z, origin="lower", extent=ext, cmap="terrain", interpolation="nearest")
    fig.colorbar(im, ax=a2, shrink=0.8, label="m")
    a2.set_title("fused map (seen + rebuilt)", fontsize=9)
    a3 = fig.add_subplot(1, 4, 4)
    dev = _deviation(state, last)
    if dev is not None:
        im = a3.imshow(np.where(roi, dev, np.nan), origin="lower", extent=ext, cmap="RdBu_r", vmin=-0.05, vmax=0.05,
                       interpolation="nearest")
        fig.colorbar(im, ax=a3, shrink=0.8, label="fused - true (m)")
        a3.set_title("deviation from the true surface", fontsize=9)
    else:
        a3.set_title("no truth: no deviation map", fontsize=9)
    for a in (a0, a2, a3):
        a.set_xlabel("x (m)")
        a.set_aspect("equal")
    return saved(plt, fig, path)


def _deviation(state: RunState, index: int):
    """(ny, nx) fused - true height after dig `index`, m, or None without truth."""
    if state.truth_path is None:
        return None
    from pipeline.occlusion import true_heights
    H = true_heights(state)
    if H is None or index + 1 >= len(H):
        return None
    return state.occlusion.digs[index].fused.mean - H[index + 1]


def bucket_plots(state: RunState, plt, folder: Path) -> list[Path]:
    """The bucket figures that have data: ground vs accumulated bucket per dig (paper Figs 18-19), the calibration
    fit (Fig. 20), a scan registered to the CAD mesh (Figs 13-14); none without a bucket volume."""
    bv = state.bucket_volumes
    if bv is None or not any(b.volume_m3 is not None for b in bv.digs.values()):
        return []
    paths = [_bucket_vs_ground(state, plt, folder / "bucket_vs_ground.png")]
    c = state.calibration
    if (c is not None and (c.fit is not None or c.applied is not None)) or cal.truth_fit(state) is not None:
        paths.append(_calibration_fit(state, plt, folder / "calibration_fit.png"))
    shown = [i for i, b in sorted(bv.digs.items())
             if b.volume is not None and b.volume.accepted and state.bucket_scans and i in state.bucket_scans
             and len(state.bucket_scans[i].points)]
    if shown:
        paths.append(_bucket_registration(state, plt, shown[-1], folder / "bucket_registration.png"))
    return paths


def _series(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], float)


def _bucket_vs_ground(state: RunState, plt, path: Path) -> Path:
    """Per dig: ground estimate and accumulated bucket estimate (±2σ), the ground predicted from the bucket volumes
    with the applied calibration, and the truths (m³)."""
    rows = cal.table2_rows(state)
    idx = [r["index"] + 1 for r in rows]
    ground = {e.index: e.ground for e in state.estimates()}
    gsig = [0.0 if ground.get(r["index"]) is None else ground[r["index"]].volume.sigma_m3 for r in rows]
    var, bsig = 0.0, {}
    for i, b in sorted(state.bucket_volumes.digs.items()):  # the accumulated bucket volume's σ: the digs' σ in quadrature
        var += (b.volume.sigma_m3 or 0.0) ** 2 if b.volume is not None and b.volume_m3 is not None else 0.0
        bsig[i] = np.sqrt(var)
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    ax.errorbar(idx, _series(r["ground_m3"] for r in rows), yerr=2 * np.array(gsig), marker="o", capsize=3,
                color="C0", label="ground estimate (stereo, ±2σ)")
    ax.errorbar(idx, _series(r["bucket_accumulated_m3"] for r in rows),
                yerr=2 * np.array([bsig.get(r["index"], 0.0) for r in rows]), marker="o", capsize=3, color="C1",
                label="accumulated bucket estimate (±2σ)")
    c = state.calibration
    if c is not None and c.predicted_m3:
        ax.plot(idx, _series(c.predicted_m3.get(r["index"]) for r in rows), "^:", color="C2",
                label="ground predicted from bucket" + (" (in sample)" if c.applied is c.fit else ""))
    gt = _series(r["ground_truth_m3"] for r in rows)
    if np.isfinite(gt).any():
        ax.plot(idx, gt, "s--", color="C0", mfc="none", label="ground truth")
        ax.plot(idx, _series(r["bucket_accumulated_truth_m3"] for r in rows), "s--", color="C1", mfc="none",
                label="accumulated bucket truth (loose)")
    return _save_per_dig(plt, fig, ax, idx, "accumulated volume (m³)",
                         f"Ground vs accumulated bucket volume — {state.metadata.scenario}", path, fontsize=8)


def _save_per_dig(plt, fig, ax, idx, ylabel: str, title: str, path: Path, **legend) -> Path:
    """Label a per-dig volume plot (x: dig index), write it to path and close it."""
    ax.set_xlabel("dig")
    ax.set_ylabel(ylabel)
    ax.set_xticks(idx)
    ax.grid(alpha=0.3)
    ax.legend(**legend)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _calibration_fit(state: RunState, plt, path: Path) -> Path:
    """Ground vs accumulated bucket volume (m³): the estimates with this run's fit line, the applied fit where it is
    another run's, the truths with the twin's exact fit."""
    rows = cal.table2_rows(state)
    c, tf = state.calibration, cal.truth_fit(state)
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    xs = [v for r in rows for v in (r["bucket_accumulated_m3"], r["bucket_accumulated_truth_m3"]) if v is not None]
    x = np.linspace(0.0, max(xs) * 1.05 if xs else 1.0, 50)
    ax.plot(_series(r["bucket_accumulated_m3"] for r in rows), _series(r["ground_m3"] for r in rows), "o",
            color="C0", label="estimates")
    lines = [(None if c is None else c.fit, "C0", "-", "fit")]
    if c is not None and c.applied is not None and c.applied is not c.fit:
        lines.append((c.applied, "C2", "-.", f"applied ({Path(c.applied.source).name})"))
    if tf is not None:
        ax.plot(_series(r["bucket_accumulated_truth_m3"] for r in rows), _series(r["ground_truth_m3"] for r in rows),
                "s", color="C1", mfc="none", label="truth")
        lines.append((tf, "C1", "--", "truth fit"))
    for f, colour, style, name in lines:
        if f is not None:
            r2 = "" if f.r2 != f.r2 else f", r² {f.r2:.3f}"
            ax.plot(x, cal.predict_ground(f, x), style, color=colour,
                    label=f"{name}: {f.slope:.3f}·b {'+' if f.offset_m3 >= 0 else '−'} {abs(f.offset_m3):.4f}{r2}")
    ax.plot(x, x, ":", color="grey", lw=0.8, label="ground = bucket")
    ax.set_xlabel("accumulated bucket volume (m³, loose)")
    ax.set_ylabel("ground volume (m³)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Ground vs accumulated bucket volume")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def scan_in_bucket_frame(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """(N, 3) scan points (m) into the registered bucket frame: inv(T) p, T the registration's bucket -> scan."""
    Ti = np.linalg.inv(np.asarray(transform, float))
    return np.asarray(points, float) @ Ti[:3, :3].T + Ti[:3, 3]


def _bucket_registration(state: RunState, plt, index: int, path: Path) -> Path:
    """One dig's merged bucket scan, mapped into the registered bucket frame (inverse of bucket -> scan), over
    points sampled on the CAD mesh: side (x-z) and opening (x-y) views, m."""
    import trimesh

    from perception.bucket import Bucket
    est, scan = state.bucket_volumes.digs[index], state.bucket_scans[index]
    T = np.asarray(est.volume.transform, float)
    mesh = Bucket.load(mesh_path=state.cfg.bucket_mesh).mesh
    model, _ = trimesh.sample.sample_surface(mesh, MESH_SAMPLE, seed=0)
    rng = np.random.default_rng(0)
    p = scan_in_bucket_frame(scan.points[np.all(np.isfinite(scan.points), axis=1)], T)
    # only what lies around the bucket (the camera also sees the ground behind it): the mesh's box grown by
    # the heap's height above the opening
    lo, hi = mesh.bounds
    p = p[np.all((p >= lo - [0.05, 0.05, 0.3]) & (p <= hi + 0.05), axis=1)]
    p = p[rng.choice(len(p), min(len(p), CLOUD_SAMPLE), replace=False)]
    v = est.volume
    # the side view is a slice across the middle of the width (a cross-section), the other looks into the opening
    y0, y1 = mesh.bounds[:, 1]
    band = 0.08 * (y1 - y0)
    mid = lambda q: np.abs(q[:, 1] - 0.5 * (y0 + y1)) < band
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), layout="constrained")
    views = (((0, 2), mid, f"cross-section: a {2 * band * 100:.0f} cm slice across the middle (x–z)"),
             ((0, 1), lambda q: np.ones(len(q), bool), "into the opening (x–y)"))
    for ax, ((a, b), keep, title) in zip(axes, views):
        m, q = model[keep(model)], p[keep(p)]
        ax.scatter(m[:, a], m[:, b], s=0.5, c="0.55", alpha=0.5, label="CAD model (sampled)")
        sc = ax.scatter(q[:, a], q[:, b], s=0.6, c=q[:, 2], cmap="viridis", label="scan, registered")
        ax.set_xlabel("xyz"[a] + " (m, bucket frame)")
        ax.set_ylabel("xyz"[b] + " (m, bucket frame)")
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
    axes[0].legend(fontsize=7, markerscale=10, loc="best")
    fig.colorbar(sc, ax=axes, label="scan z (m, bucket frame)", shrink=0.8)
    vol = "—" if v.volume_m3 is None else f"{v.volume_m3:.4f} m³"
    fig.suptitle(f"Bucket scan of dig {index} registered to the CAD mesh: fitness {v.fitness:.3f}, "
                 f"RMSE {v.rmse_m * 1000:.1f} mm, {scan.frames} frames; volume {vol}", fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _soil_confusion(state: RunState, plt, path: Path) -> Path:
    """The soil CNN's confusion matrix on its held-out images (from its weights file), and, with truth, the
    segments of this run (true material vs CNN class) marked on it."""
    sc = state.soil_classes
    info = sc.model_info["heldout"]
    m = np.asarray(info["confusion"], float)
    classes = sc.classes
    rec = m / np.maximum(m.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.1 * len(classes) + 3, 1.0 * len(classes) + 2))
    ax.imshow(rec, cmap="Blues", vmin=0, vmax=1)
    for i in range(len(classes)):
        for j in range(len(classes)):
            ax.text(j, i, f"{int(m[i, j])}", ha="center", va="center", color="white" if rec[i, j] > 0.5 else "black",
                    fontsize=8)
    truth = state.soil_truth or {}
    for s in sc.segments:
        t = truth.get(s.name)
        if s.cnn_class in classes and t in classes:
            ax.plot(classes.index(s.cnn_class), classes.index(t), "o", mfc="none", mec="red", ms=18, mew=1.5)
    short = [c.replace("natural_ground_", "natural ").replace("sand_soil_mixture", "mixture") for c in classes]
    ax.set_xticks(range(len(classes)), short, rotation=30, ha="right")
    ax.set_yticks(range(len(classes)), short)
    ax.set_xlabel("CNN class")
    ax.set_ylabel("true material")
    ax.set_title(f"soil CNN, held-out images: {info['accuracy'] * 100:.1f} % of {info['n']}"
                 + ("\n(red: this run's segments)" if truth else ""), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _map5d(state: RunState, plt, path: Path) -> Path:
    """Like the paper's Fig. 28: the 5D map's corrected intensity, elevation and force index, and its segments
    with the fused material (and, with truth, the true one)."""
    mp = state.map5d
    g, L = mp.grid.grid, mp.grid.layers
    ext = extent(g)
    fig, ax = plt.subplots(1, 4, figsize=(17, 4.6))
    panels = [("corrected intensity (counts)", L["intensity_mean"], "viridis"),
              ("elevation (m)", L["elevation"], "terrain"), ("force index (N)", L["force_index"], "magma")]
    for a, (title, v, cmap) in zip(ax, panels):
        im = a.imshow(v, origin="lower", extent=ext, cmap=cmap, interpolation="nearest")
        fig.colorbar(im, ax=a, shrink=0.8)
        a.set_title(title, fontsize=9)
    lab = np.where(mp.labels >= 0, mp.labels, np.nan).astype(float)
    ax[3].imshow(lab, origin="lower", extent=ext, cmap="tab10", interpolation="nearest", vmin=0, vmax=9)
    truth = (state.map5d_truth or {}).get("segments", {}) if state.map5d_truth else {}
    for s in mp.segments:
        t = truth.get(s.label)
        txt = s.material_estimate.replace("natural_ground_", "NG").replace("sand_soil_mixture", "mixture")
        if t is not None and t != s.material_estimate:
            txt += f"\n(true {t.replace('natural_ground_', 'NG').replace('sand_soil_mixture', 'mixture')})"
        ax[3].text(*s.centroid_xy, txt, ha="center", va="center", fontsize=7,
                   bbox={"fc": "white", "alpha": 0.7, "lw": 0})
    ax[3].set_title("segments: material from the fused layers", fontsize=9)
    for a in ax:
        a.set_xlabel("x (m)")
        a.set_aspect("equal")
    ax[0].set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _volume_vs_truth(state: RunState, plt, path: Path) -> Path:
    ests = state.estimates()
    idx = [e.index + 1 for e in ests]
    est = [np.nan if e.ground is None else e.ground.volume.net_m3 for e in ests]
    sig = [0.0 if e.ground is None else e.ground.volume.sigma_m3 for e in ests]
    truth = [None if state.truth_of(e.index) is None else state.truth_of(e.index).ground_volume_truth_m3
             for e in ests]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(idx, est, yerr=np.array(sig) * 2, marker="o", capsize=3, label="estimate (stereo, ±2σ)")
    if all(t is not None for t in truth):
        ax.plot(idx, truth, "s--", label="truth (simulator)")
        tol = [GROUND_VOLUME.tolerance(t) for t in truth]
        ax.fill_between(idx, np.subtract(truth, tol), np.add(truth, tol), alpha=0.2, label="target band")
    return _save_per_dig(plt, fig, ax, idx, "accumulated ground volume (m³)",
                         f"Ground excavation volume — {state.metadata.scenario}", path)


def _height_difference(state: RunState, plt, path: Path) -> Path:
    ref = state.ground.reference
    last = state.ground.digs[max(state.ground.digs)]
    g = ref.grid
    ext = extent(g)
    fig, ax = plt.subplots(figsize=(5, 6))
    im = ax.imshow(ref.mean - last.grid.mean, origin="lower", extent=ext, cmap="RdBu_r", vmin=-0.2, vmax=0.2)
    polygon = list(state.region.polygon)
    poly = np.asarray(polygon + [polygon[0]])
    ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1)
    fig.colorbar(im, ax=ax, label="height removed since the reference (m)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Height difference after the last dig")
    return saved(plt, fig, path, 110)


def _clouds(state: RunState, plt, path: Path) -> Path:
    before, after = state.captures.reference, state.captures.digs[-1]
    rng = np.random.default_rng(0)  # a fixed subsample, so reruns draw the same picture
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
    for ax, cap, title in zip(axes, (before, after), ("before excavation", f"after dig {after.index}")):
        p = cap.points[rng.choice(len(cap.points), min(len(cap.points), CLOUD_SAMPLE), replace=False)]
        sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.3, cmap="terrain", vmin=-0.6, vmax=-0.2)
        ax.set_title(f"stereo cloud, {title}")
        ax.set_xlabel("x (m)")
        ax.set_aspect("equal")
    axes[0].set_ylabel("y (m)")
    fig.colorbar(sc, ax=axes, label="z (m)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
