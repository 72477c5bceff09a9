"""report.md and plots/*.png of a monitoring run (paper-style: estimate vs truth per dig, like Fig. 17)."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def _fmt(v, nd=4) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def dig_rows(metrics: dict) -> list[str]:
    """The per-dig table as Markdown rows."""
    rows = ["| dig | estimate m³ | truth m³ | error m³ | error % | 1σ m³ | coverage | filled cells | "
            "registration fitness / RMSE mm | within target |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for d in metrics["digs"]:
        truth = d.get("ground_volume_truth_m3")
        err = d.get("error_m3")
        pct = None if err is None or not truth else 100.0 * err / truth
        reg = d["registration"]
        rows.append(f"| {d['index']} | {_fmt(d['ground_volume_m3'])} | {_fmt(truth)} | {_fmt(err)} | "
                    f"{_fmt(pct, 1)} | {_fmt(d.get('ground_volume_sigma_m3'))} | {_fmt(d.get('coverage'), 3)} | "
                    f"{d.get('filled_cells', '—')} | {reg['fitness']:.3f} / {reg['rmse_m'] * 1000:.1f}"
                    f"{'' if reg['accepted'] else ' (rejected)'} | {d.get('within_target', '—')} |")
    return rows


def write_report(metrics: dict, out: Path) -> Path:
    """Write report.md and its figures into out/ (plots under out/plots)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    plots = out / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    digs = metrics["digs"]
    idx = [d["index"] + 1 for d in digs]
    est = [np.nan if d["ground_volume_m3"] is None else d["ground_volume_m3"] for d in digs]
    truth = [d.get("ground_volume_truth_m3") for d in digs]
    sig = [0.0 if d.get("ground_volume_sigma_m3") is None else d["ground_volume_sigma_m3"] for d in digs]

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(idx, est, yerr=np.array(sig) * 2, marker="o", capsize=3, label="estimate (stereo, ±2σ)")
    if all(t is not None for t in truth):
        ax.plot(idx, truth, "s--", label="truth (simulator)")
        tol = [max(0.03 * t, 0.002) for t in truth]
        ax.fill_between(idx, np.subtract(truth, tol), np.add(truth, tol), alpha=0.2, label="target band")
    ax.set_xlabel("dig")
    ax.set_ylabel("accumulated ground volume (m³)")
    ax.set_xticks(idx)
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"Ground excavation volume — {metrics['scenario']}")
    fig.tight_layout()
    fig.savefig(plots / "volume_vs_truth.png", dpi=110)
    plt.close(fig)

    grids = metrics.get("_grids", {})
    figs = ["volume_vs_truth.png"]
    if grids and len(grids) > 1:
        ref = grids["reference"]
        last = grids[max(k for k in grids if k != "reference")]
        g = ref.grid
        ext = [g.x0 - g.cell / 2, g.x0 + (g.nx - 0.5) * g.cell, g.y0 - g.cell / 2, g.y0 + (g.ny - 0.5) * g.cell]
        fig, ax = plt.subplots(figsize=(5, 6))
        im = ax.imshow(ref.mean - last.mean, origin="lower", extent=ext, cmap="RdBu_r", vmin=-0.2, vmax=0.2)
        poly = np.asarray(metrics["dig_region"] + [metrics["dig_region"][0]])
        ax.plot(poly[:, 0], poly[:, 1], "k-", lw=1)
        fig.colorbar(im, ax=ax, label="height removed since the reference (m)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title("Height difference after the last dig")
        fig.tight_layout()
        fig.savefig(plots / "height_difference.png", dpi=110)
        plt.close(fig)
        figs.append("height_difference.png")
    caps = metrics.get("_captures")
    if caps and caps[1] is not None:
        rng = np.random.default_rng(0)  # a fixed subsample, only for the picture
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharex=True, sharey=True)
        for ax, cap, title in zip(axes, caps, ("before excavation", f"after dig {caps[1].index}")):
            p = cap.points[rng.choice(len(cap.points), min(len(cap.points), 60000), replace=False)]
            sc = ax.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.3, cmap="terrain", vmin=-0.6, vmax=-0.2)
            ax.set_title(f"stereo cloud, {title}")
            ax.set_xlabel("x (m)")
            ax.set_aspect("equal")
        axes[0].set_ylabel("y (m)")
        fig.colorbar(sc, ax=axes, label="z (m)")
        fig.savefig(plots / "cloud_before_after.png", dpi=110)
        plt.close(fig)
        figs.append("cloud_before_after.png")

    lines = [f"# Excavation monitoring report — {metrics['scenario']}", "",
             f"Seed {metrics['seed']}; grid cell {metrics['grid']['cell']} m; dig region "
             f"{len(metrics['dig_region'])}-gon. Direct estimation (paper §3.1, §6.2.2): stereo clouds in `world`, "
             "point-to-plane ICP on the ground outside the dig region, height grids, cut − fill against the "
             "pre-excavation reference.", "",
             "Target (DESIGN.md): accumulated ground volume within 3 % or 0.002 m³ of truth, whichever is larger.",
             "", *dig_rows(metrics), ""]
    for f in figs:
        lines += [f"![{f}](plots/{f})", ""]
    t = metrics.get("timing_s", {})
    lines.append("Timing: " + ", ".join(f"{k} {v:.1f} s" for k, v in t.items()))
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
