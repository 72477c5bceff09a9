"""The paper's occlusion check (§6.3, Figs 23-24): a second camera on the opposite side sees what the first cannot.

The same scenario is simulated twice, the stereo camera on either side (experiments/scenarios/occlusion.yaml and
occlusion_opposite.yaml: same seed, terrain and digs, so the same soil evolution). For each dig, the cells that
camera A could not see and rebuilt from the bucket's trajectory are compared with camera B's measurement of them
(where B saw them) and with the simulator's true surface: a table per dig and a figure of the last dig.

    python experiments/occlusion_check.py [--a DIR_A --b DIR_B] [--out DIR]

DIR_A / DIR_B: folders with recording.mcap and truth.json (`extwin sim SCENARIO --out DIR`); without them both
scenarios are simulated into the output folder first (two runs, a few minutes each).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def simulate(scenario: Path, out: Path) -> Path:
    """Simulate a scenario into out (reused when its recording is already there)."""
    from sim import load_scenario, simulate as sim
    if not (out / "recording.mcap").is_file():
        sim(load_scenario(scenario), out, progress=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--a", type=Path, help="run folder of the first camera (occlusion.yaml)")
    ap.add_argument("--b", type=Path, help="run folder of the opposite camera (occlusion_opposite.yaml)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "occlusion_check")
    args = ap.parse_args()
    from perception.contract import OCCLUDED_VOLUME
    from perception.occlusion import REBUILT, SEEN
    from pipeline.monitor import run_pipeline
    from pipeline.occlusion import true_heights
    args.out.mkdir(parents=True, exist_ok=True)
    scen = ROOT / "experiments" / "scenarios"
    a = args.a or simulate(scen / "occlusion.yaml", args.out / "a")
    b = args.b or simulate(scen / "occlusion_opposite.yaml", args.out / "b")
    sa = run_pipeline(a / "recording.mcap", a / "truth.json")
    sb = run_pipeline(b / "recording.mcap", b / "truth.json")
    if sa.region.grid != sb.region.grid:
        print("the two runs have different dig regions: not the same scenario", file=sys.stderr)
        return 2
    H = true_heights(sa)
    roi, A = sa.region.roi, sa.region.grid.cell ** 2
    print("| dig | A rebuilt cells | of them B saw | A rebuilt - B seen (mm, mean) | A rebuilt - truth (mm, mean) | "
          "B seen - truth (mm) | A rebuilt vs truth (m³) | within 0.002 m³ |")
    print("|---|---|---|---|---|---|---|---|")
    for i, oa in sorted(sa.occlusion.digs.items()):
        ob = sb.occlusion.digs.get(i)
        reb = roi & (oa.labels == REBUILT)
        both = reb & (ob.labels == SEEN) if ob is not None else np.zeros_like(reb)
        za, zb, zt = oa.fused.mean, None if ob is None else ob.fused.mean, H[i + 1]
        dev = float((za - zt)[reb].sum() * A)
        mm = lambda v: f"{1000 * float(np.mean(v)):+.1f}" if np.size(v) else "—"  # noqa: E731
        print(f"| {i} | {int(reb.sum())} | {int(both.sum())} | {mm((za - zb)[both]) if zb is not None else '—'} | "
              f"{mm((za - zt)[reb])} | {mm((zb - zt)[both]) if zb is not None else '—'} | {dev:+.4f} | "
              f"{'yes' if OCCLUDED_VOLUME.within(dev, 0.0) else 'no'} |")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    last = max(sa.occlusion.digs)
    oa, ob = sa.occlusion.digs[last], sb.occlusion.digs[last]
    g = oa.fused.grid
    ext = [g.x0 - g.cell / 2, g.x0 + (g.nx - 0.5) * g.cell, g.y0 - g.cell / 2, g.y0 + (g.ny - 0.5) * g.cell]
    reb = roi & (oa.labels == REBUILT)
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.6))
    panels = [("camera A: rebuilt cells (from the trajectory)", np.where(reb, oa.fused.mean, np.nan), "terrain", None),
              ("camera B's map of them", np.where(reb & (ob.labels == SEEN), ob.fused.mean, np.nan), "terrain", None),
              ("A rebuilt - truth (m)", np.where(reb, oa.fused.mean - H[last + 1], np.nan), "RdBu_r", 0.05)]
    for axis, (title, img, cmap, lim) in zip(ax, panels):
        im = axis.imshow(img, origin="lower", extent=ext, cmap=cmap, interpolation="nearest",
                         vmin=None if lim is None else -lim, vmax=lim)
        fig.colorbar(im, ax=axis, shrink=0.8)
        axis.set_title(title, fontsize=9)
        axis.set_xlabel("x (m)")
    ax[0].set_ylabel("y (m)")
    fig.tight_layout()
    path = args.out / "occlusion_check.png"
    fig.savefig(path, dpi=100)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
