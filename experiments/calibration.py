"""The paper's Scenario 3 procedure (§6.2.3, Table 2, Fig. 20): fit ground volume against accumulated bucket
volume on some scenarios, then predict another scenario's ground volume from its bucket volumes alone and
score the prediction against the twin's truth (out of sample).

    python experiments/calibration.py [--fit scenario1 scenario2] [--apply scenario3] [--out runs/calibration]

Each scenario is simulated and monitored into OUT/<name>/ (the simulation is skipped when OUT/<name>/ holds
the truth of the same scenario file: its scenario.yaml).
The fit pools every dig of the fitting scenarios with both estimates (each scenario accumulates from its own
reference); it is written to OUT/calibration.json and applied to each --apply scenario through
`extwin monitor --calibration` semantics (MonitorConfig.calibration). Prints the fits (estimated and true) and
the per-dig predictions with their errors against the 5 % target.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.contract import CALIBRATED_GROUND_VOLUME, PAPER_CALIBRATION_OFFSET_M3  # noqa: E402
from pipeline.calibration import fit_calibration, predictions  # noqa: E402
from pipeline.monitor import MonitorConfig, run_pipeline  # noqa: E402
from sim import load_scenario  # noqa: E402
from sim.run import simulate  # noqa: E402

SCENARIOS = ROOT / "experiments" / "scenarios"


def simulator_digest() -> str:
    """sha256 of what a simulation depends on besides its scenario: the simulator's sources and the models."""
    import hashlib
    h = hashlib.sha256()
    models = ROOT / "models"
    for f in sorted([*(ROOT / "sim").rglob("*.py"), *models.glob("*.yaml"), *models.glob("*.xml")]):
        h.update(f.relative_to(ROOT).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def run(name: str, out: Path, cal: Path | None = None):
    """Simulate (unless already recorded) and monitor one scenario; the run state."""
    d = out / name
    # the scenario it was simulated from and the simulator's digest: an edited scenario, material table or
    # simulator is simulated again
    src = (SCENARIOS / f"{name}.yaml").read_text() + f"\n# simulator {simulator_digest()}\n"
    stamp = d / "scenario.yaml"
    if not ((d / "truth.json").is_file() and stamp.is_file() and stamp.read_text() == src):
        simulate(load_scenario(SCENARIOS / f"{name}.yaml"), d, progress=True)
        stamp.write_text(src)
    return run_pipeline(d / "recording.mcap", d / "truth.json", MonitorConfig(calibration=cal), out=d / "monitor")


def pairs(state, truth: bool = False) -> tuple[list, list]:
    """(ground, accumulated bucket) per dig, m³: estimates, or the twin's truth."""
    g, b = [], []
    acc = 0.0
    for e in state.estimates():
        bv = state.bucket_volumes.digs.get(e.index) if state.bucket_volumes else None
        if truth:
            t = state.truth_of(e.index)
            acc += t.bucket_volume_truth_m3
            g.append(t.ground_volume_truth_m3)
            b.append(acc)
        else:
            g.append(None if e.ground is None else e.ground.volume.net_m3)
            b.append(None if bv is None else bv.accumulated_m3)
    return g, b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fit", nargs="+", default=["scenario1", "scenario2"])
    ap.add_argument("--apply", nargs="+", default=["scenario3"])
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "calibration")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    g, b, gt, bt = [], [], [], []
    for name in a.fit:
        st = run(name, a.out)
        x, y = pairs(st)
        g += x
        b += y
        x, y = pairs(st, truth=True)
        gt += x
        bt += y
    fit = fit_calibration(g, b, source="+".join(a.fit))
    tfit = fit_calibration(gt, bt, source="truth of " + "+".join(a.fit))
    path = a.out / "calibration.json"
    path.write_text(json.dumps({"slope": fit.slope, "offset_m3": fit.offset_m3, "r2": fit.r2, "n": fit.n,
                                "swell": fit.swell, "source": fit.source}, indent=1))
    print(f"fit on {fit.source}: ground = {fit.slope:.4f} x bucket {fit.offset_m3:+.4f} m3 (r2 {fit.r2:.4f}, "
          f"n {fit.n}, swell {fit.swell:.3f}); truth: {tfit.slope:.4f} x bucket {tfit.offset_m3:+.4f} m3 "
          f"(swell {tfit.swell:.3f}); the paper's average offset {PAPER_CALIBRATION_OFFSET_M3} m3")
    worst = 0.0
    for name in a.apply:
        st = run(name, a.out, path)
        print(f"\n{name}: ground predicted from bucket volumes alone (out of sample)")
        print(f"{'dig':>3} {'bucket acc m3':>13} {'predicted m3':>12} {'truth m3':>9} {'error %':>8} {'within':>6}")
        for p in predictions(st):
            print(f"{p.index:>3} {p.bucket_accumulated_m3:>13.4f} {p.ground_predicted_m3:>12.4f} "
                  f"{p.ground_volume_truth_m3:>9.4f} {p.error_pct:>8.2f} {str(p.within_target):>6}")
            worst = max(worst, abs(p.error_pct))
    print(f"\nworst out-of-sample error {worst:.2f} % (target {CALIBRATED_GROUND_VOLUME.text})")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
