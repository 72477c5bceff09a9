"""plots/*.png of a monitoring run: estimate vs truth per dig (like the paper's Fig. 17), height change, clouds."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.contract import GROUND_VOLUME
from pipeline.state import RunState

CLOUD_SAMPLE = 60000  # points per scatter panel: enough to see the ground, quick to draw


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
    if state.soil_classes is not None and state.soil_classes.model_info.get("heldout"):
        paths.append(_soil_confusion(state, plt, plots / "soil_confusion.png"))
    return paths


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
    ax.set_xlabel("dig")
    ax.set_ylabel("accumulated ground volume (m³)")
    ax.set_xticks(idx)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"Ground excavation volume — {state.metadata.scenario}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _height_difference(state: RunState, plt, path: Path) -> Path:
    ref = state.ground.reference
    last = state.ground.digs[max(state.ground.digs)]
    g = ref.grid
    ext = [g.x0 - g.cell / 2, g.x0 + (g.nx - 0.5) * g.cell, g.y0 - g.cell / 2, g.y0 + (g.ny - 0.5) * g.cell]
    fig, ax = plt.subplots(figsize=(5, 6))
    im = ax.imshow(ref.mean - last.grid.mean, origin="lower", extent=ext, cmap="RdBu_r", vmin=-0.2, vmax=0.2)
    polygon = list(state.region.polygon)
    poly = np.asarray(polygon + [polygon[0]])
    ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1)
    fig.colorbar(im, ax=ax, label="height removed since the reference (m)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Height difference after the last dig")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
