"""Bias of the direct ground-volume estimate over seeded runs of one scenario (printed, not asserted).

Each seed is a new terrain roughness, sensor noise and camera sway. For every dig the signed relative error
of the accumulated ground volume against the simulator's truth is collected; the mean over all runs and its
standard error are printed per dig and overall (overall, over the per-run means: the digs of one run share
its reference and registration, so they are not independent). Target (issue 7): the mean within +-0.3 % of truth.

    python experiments/bench/bench_bias.py [SCENARIO] [--seeds 20] [--noise-scale 1.0] [--out DIR]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline.monitor import run_pipeline
from sim import load_scenario, simulate


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=None)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--noise-scale", type=float, default=1.0, help="multiplies the stereo disparity noise")
    ap.add_argument("--out", default=None, help="keep the per-seed errors as JSON here")
    args = ap.parse_args()
    rel = []
    for seed in tqdm(range(args.seeds), unit="run"):
        sc = load_scenario(args.scenario)
        sc.seed = seed
        sc.sensors.stereo.disparity_sigma_px *= args.noise_scale
        with tempfile.TemporaryDirectory() as d:
            simulate(sc, d, progress=False)
            st = run_pipeline(Path(d) / "recording.mcap", Path(d) / "truth.json")
            truth = {t["index"]: t["ground_volume_truth_m3"] for t in json.loads((Path(d) / "truth.json").read_text())["digs"]}
        row = []
        for est in st.estimates():
            v = est.ground.volume.net_m3 if est.ground is not None else np.nan
            row.append((v - truth[est.capture.index]) / truth[est.capture.index])
        rel.append(row)
    e = np.array(rel) * 100.0
    n = np.sum(np.isfinite(e), axis=0)
    mean, se = np.nanmean(e, axis=0), np.nanstd(e, axis=0, ddof=1) / np.sqrt(n)
    print(f"scenario {sc.name}: {args.seeds} seeds, disparity noise x{args.noise_scale}")
    print(f"{'dig':>4}{'mean error %':>14}{'std err %':>11}{'under':>7}")
    for k in range(e.shape[1]):
        print(f"{k:>4}{mean[k]:>14.3f}{se[k]:>11.3f}{int(np.sum(e[:, k] < 0)):>7}")
    flat = e[np.isfinite(e)]
    # one run's digs share its reference capture and registration: the runs, not the digs, are independent
    runs = np.nanmean(e, axis=1)
    print(f"all {flat.mean():>13.3f}{runs.std(ddof=1) / np.sqrt(len(runs)):>11.3f}{int(np.sum(flat < 0)):>7}"
          f"  of {flat.size} digs; standard error over the {len(runs)} run means; target: mean within +-0.3 %")
    if args.out:
        Path(args.out).write_text(json.dumps({"relative_error_pct": e.tolist()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
