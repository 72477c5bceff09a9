"""`extwin` command line."""
from __future__ import annotations

import argparse
import math
import re
import sys
from pathlib import Path
from typing import Any, Sequence

SEED_MAX = 2 ** 32 - 1  # the scenario schema's limit for `seed`


def _scenario(args):
    """The validated scenario of `extwin sim/run`, with --seed applied and its recording size checked."""
    from sim import check_recording_size, load_scenario
    sc = load_scenario(args.scenario)
    if args.seed is not None:
        sc.seed = args.seed
    if not args.allow_large:
        check_recording_size(sc, str(args.scenario or "default scenario"))
    return sc


def _scenario_error(exc: Exception, args) -> int:
    """One line naming the scenario file (a ScenarioError names it already); exit code 2."""
    from sim import ScenarioError
    where = "" if isinstance(exc, ScenarioError) else f"{args.scenario or 'default scenario'}: "
    print(f"error: {where}{exc}", file=sys.stderr)
    return 2


def _default_out(sc) -> Path:
    """runs/<name>: the scenario name is a plain file name (sim.scenario.NAME_RE), never a path."""
    out = Path("runs") / sc.name
    if out.parent != Path("runs") or sc.name in ("", ".", ".."):
        raise ValueError(f"name: {sc.name!r} cannot name a folder under runs/; give --out")
    return out


def _sim(args) -> int:
    from pipeline.outdir import OutputError, staged_output
    from sim import InstabilityError, ScenarioError, UnreachableDig
    try:
        sc = _scenario(args)
        args.target = Path(args.out)
    except (ScenarioError, ValueError) as exc:
        return _scenario_error(exc, args)
    from sim import simulate  # the physics loads only for a valid scenario
    try:
        with staged_output(args.target) as stage:
            res = simulate(sc, stage, progress=not args.quiet, allow_large=True)
    except (UnreachableDig, InstabilityError) as exc:
        return _scenario_error(exc, args)
    except OutputError as exc:
        return _error(exc, args)
    print(f"scenario {sc.name} (seed {sc.seed}): {res.sim_time_s:.1f} s simulated in {res.wall_time_s:.1f} s "
          f"({res.sim_time_s / res.wall_time_s:.1f}x real time)")
    print(dig_table(res.digs))
    print(f"wrote {args.target / 'recording.mcap'}, truth.json, truth_terrain.npz, truth_trajectory.npz")
    return 0


def _error(exc: Exception, args) -> int:
    """One line, exit code 2; a path inside the run's staging folder is named by where it was going."""
    text = re.sub(r"[^\s:]*\.[^/\s]+\.staging-\d+", str(getattr(args, "target", "")), str(exc))
    print(f"error: {text}", file=sys.stderr)
    return 2


def dig_table(digs: Sequence[Any]) -> str:
    """Per-dig truth of a simulation (sim.SimResult.digs) as a plain-text table: m³, m, N."""
    head = f"{'dig':>3} {'material':<18} {'bank cut m3':>11} {'loose carried m3':>16} {'contact depth m':>15} " \
           f"{'peak bucket F N':>15}"
    rows = [head, "-" * len(head)]
    for d in digs:
        rows.append(f"{d.index:>3} {d.material:<18} {d.bank_volume_cut_m3:>11.4f} {d.loose_volume_carried_m3:>16.4f} "
                    f"{d.contact_depth_m:>15.3f} {d.peak_bucket_net_force_measured_n:>15.0f}")
    return "\n".join(rows)


def _run(args) -> int:
    from pipeline.outdir import OutputError, staged_output
    from pipeline.recording import RecordingError
    from pipeline.report import volume_table
    from pipeline.sweep import simulate_and_monitor
    from sim import InstabilityError, ScenarioError, UnreachableDig
    try:
        sc = _scenario(args)
        args.target = Path(args.out) if args.out else _default_out(sc)
    except (ScenarioError, ValueError) as exc:
        return _scenario_error(exc, args)
    try:
        # the recording, the truth and the monitoring outputs land together or not at all; a sweep's runs go
        # through the same function, so they match single runs
        with staged_output(args.target) as stage:
            res, st = simulate_and_monitor(sc, stage, progress=not args.quiet, view=not args.no_view)
    except (UnreachableDig, InstabilityError) as exc:
        return _scenario_error(exc, args)
    except (RecordingError, OutputError) as exc:
        return _error(exc, args)
    print(f"scenario {sc.name} (seed {sc.seed}): simulated {res.sim_time_s:.1f} s in {res.wall_time_s:.1f} s, "
          f"monitored in {st.timing_s['pipeline']:.1f} s")
    print(volume_table(st))
    print(f"wrote {args.target / 'metrics.json'}, {args.target / 'report.md'}, {args.target / 'plots'}"
          + _map5d_written(st, args.target) + _view_written(st, args.target))
    return 0


def _view_written(st, target: Path) -> str:
    """', view.rrd' where the run wrote its rerun file (extwin view opens it)."""
    return f", {target / st.view.name} (extwin view {target})" if getattr(st, "view", None) is not None else ""


def _map5d_written(st, target: Path) -> str:
    """', map5d.las, map5d.ply' where the run wrote its 5D map; else why not (the map's note)."""
    mp = st.map5d
    if mp is not None and mp.las is not None:
        return f", {target / mp.las.name}, {target / mp.ply.name}"
    return f" ({mp.note})" if mp is not None and mp.note else ""


def _monitor(args) -> int:
    from pipeline.monitor import MonitorConfig, run_pipeline
    from pipeline.outdir import OutputError, staged_output
    from pipeline.recording import RecordingError
    from pipeline.report import volume_table
    try:
        region = _parse_region(args.region) if args.region else None
        cal = None
        if args.calibration:
            from pipeline.calibration import load_calibration
            load_calibration(args.calibration)  # a bad file fails now, before the slow stages
            cal = Path(args.calibration)
        model = None
        if args.machine_model:
            from perception.machine_model import MachineModel
            MachineModel.load(args.machine_model)  # a bad file fails now, in one line
            model = Path(args.machine_model)
        topics = None
        if args.topics:
            from pipeline.logs import TopicMap
            TopicMap.load(args.topics)  # a bad map fails now, in one line
            topics = Path(args.topics)
        args.target = Path(args.out)
        with staged_output(args.target) as stage:
            st = run_pipeline(args.recording, args.truth,
                              MonitorConfig(region=region, calibration=cal, view=not args.no_view,
                                            machine_model=model, topics=topics), out=stage)
    except (RecordingError, OutputError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(volume_table(st))
    print(f"wrote {args.target / 'metrics.json'}, {args.target / 'report.md'}, {args.target / 'plots'}"
          + _map5d_written(st, args.target) + _view_written(st, args.target))
    return 0


def _sweep(args) -> int:
    """extwin sweep SWEEP.yaml: every run of a sweep (simulate + monitor) into OUT/<run>, then results.csv,
    summary.csv, summary.png; exit 0 when every run succeeded, 1 when some failed, 2 for bad input."""
    from pipeline.sweep import SweepError, load_sweep, run_sweep, summary_table
    try:
        sw = load_sweep(args.sweep)
        if args.ray is not None and args.workers is not None:
            raise SweepError("--workers: goes with local processes; a Ray cluster schedules its own (drop --ray)")
        out = Path(args.out) if args.out else Path("runs") / "sweeps" / sw.name
        if args.ray is not None:
            from pipeline.sweep import ray_module
            ray_module()  # a missing Ray fails now, before anything runs
        res = run_sweep(sw, out, workers=args.workers, ray_address=args.ray, progress=not args.quiet,
                        view=args.view)
    except SweepError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"sweep {sw.name}: {len(sw.runs)} runs: {len(res.ran)} succeeded now, {len(res.skipped)} already complete "
          f"(skipped), {len(res.failed)} failed")
    print(summary_table(sw, res.summary))
    for name, err in res.failed.items():
        print(f"failed: {name}: {err}")
    png = f"{out / 'summary.png'}, " if res.plotted else ""
    print(f"wrote {out / 'results.csv'}, {out / 'summary.csv'}, {png}{out / 'failures.json'}")
    return 1 if res.failed else 0


def _positive_int(text: str) -> int:
    """--workers, --epochs: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {text}")
    return v


def _rerun_binary() -> str | None:
    """The rerun viewer's executable: beside this Python (the venv's), else on PATH."""
    import shutil
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.is_file() else shutil.which("rerun")


def _view_file(args) -> Path:
    """The .rrd that `extwin view PATH` shows: a run folder's view.rrd, an .rrd, or one written from a recording."""
    from pipeline.recording import check_recording
    from pipeline.viewer import VIEW_FILE
    path = Path(args.path)
    if path.is_dir():
        rrd = path / VIEW_FILE
        if not rrd.is_file():
            rec = path / "recording.mcap"
            also = f"; view its recording with: extwin view {rec}" if rec.is_file() else ""
            raise ValueError(f"{path}: no {VIEW_FILE} in this folder (extwin run and monitor write it unless "
                             f"--no-view){also}")
    elif not path.exists():
        raise ValueError(f"{path}: no such run folder or recording")
    elif path.suffix == ".rrd":
        rrd = path
    else:
        import tempfile
        import zlib
        from perception.files import atomic_write
        from pipeline.viewer import write_recording_view
        status = check_recording(path)   # not MCAP, empty, or nothing readable: one line before anything is written
        # one file per recording path (not per call): viewing it again replaces it instead of piling up copies
        rrd = Path(args.out) if args.out else Path(tempfile.gettempdir()) / \
            f"extwin-view-{path.stem}-{zlib.crc32(str(path.resolve()).encode()):08x}.rrd"
        if rrd.exists() and (rrd.is_dir() or rrd.resolve() == path.resolve()):
            raise ValueError(f"{rrd}: --out: " + ("a folder; name the .rrd file to write" if rrd.is_dir() else
                                                  "is the recording itself; name another file"))
        try:
            rrd.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"{rrd}: --out: cannot make its folder ({exc.strerror or type(exc).__name__})") from None
        views = []
        try:   # an earlier view stays until this one is whole
            atomic_write(rrd, lambda p: views.append(write_recording_view(path, p, truth_terrain=path.with_name(
                "truth_terrain.npz"))))
        except RuntimeError as exc:   # rerun's file sink: the folder is not writable
            raise ValueError(f"{rrd}: --out: cannot write it ({exc})") from None
        s = views[0]
        note = f"; {status.notice()}" if status.notice() else ""
        print(f"wrote {rrd} from {path} in {s.wall_s:.1f} s (no monitoring: extwin monitor adds its layers){note}")
        return rrd
    with open(rrd, "rb") as fh:
        if fh.read(4) not in (b"RRF2", b"RRF0", b"RRIS"):   # the rerun file magics
            raise ValueError(f"{rrd}: not a rerun .rrd file")
    from rerun.chunk import RrdReader
    try:   # reads the file's index (ms on a 78 MB view), so a body that is not rerun's is said here, not in the viewer
        found = RrdReader(rrd).recordings()
    except Exception as exc:  # noqa: BLE001  rerun's reader raises RuntimeError with its own message
        raise ValueError(f"{rrd}: not a readable rerun file ({' '.join(str(exc).split())[:200]})") from None
    if not found:
        raise ValueError(f"{rrd}: holds no recording")
    return rrd


def _view(args) -> int:
    """extwin view RUN_DIR | RECORDING.mcap | FILE.rrd: the rerun viewer where a display exists; otherwise one
    line saying how to serve the file to a browser (exit 0)."""
    import os
    import subprocess
    from pipeline.recording import RecordingError
    try:
        rrd = _view_file(args)
    except (RecordingError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    exe = _rerun_binary()
    if exe is None:
        print(f"error: {rrd}: the rerun viewer is not installed (pip install rerun-sdk)", file=sys.stderr)
        return 2
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        # detached, so the viewer stays open after this command returns
        subprocess.Popen([exe, str(rrd)], start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        print(f"opened {rrd} in the rerun viewer")
    else:
        print(f"no display: serve it to a browser with `{exe} --serve-web --bind 127.0.0.1 {rrd}` "
              f"and open http://127.0.0.1:9090")
    return 0


def _parse_region(text: str) -> list[list[float]]:
    try:
        pts = [[float(v) for v in p.split(",")] for p in text.split(";")]
    except ValueError:
        raise ValueError(f"--region: expected 'x,y;x,y;x,y', got {text!r}") from None
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise ValueError(f"--region: expected at least 3 'x,y' points, got {text!r}")
    if not all(math.isfinite(v) for p in pts for v in p):
        raise ValueError(f"--region: expected finite numbers, got {text!r}")
    return pts


def _volume(args) -> int:
    import json
    from perception.volume import cloud_cut_fill
    from pipeline.clouds import read_cloud
    try:
        roi = _parse_roi(args.roi) if args.roi else None
        ref, cur = read_cloud(args.ref), read_cloud(args.cur)
        kw = {} if args.lod_k is None else {"lod_k": args.lod_k}
        v = cloud_cut_fill(ref, cur, args.cell, roi, args.fill, names=(args.ref, args.cur), **kw)
    except ValueError as exc:  # CloudError is one
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res = {**v.as_dict(), "added_m3": -v.net_m3, "cell_m": args.cell, "points": [len(ref), len(cur)]}
    print(json.dumps(res) if args.json else f"{v.summary()}   (cells of {args.cell} m)")
    return 0


def _parse_roi(text: str) -> tuple[float, float, float, float]:
    try:
        x0, x1, y0, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--roi: expected xmin,xmax,ymin,ymax, got {text!r}") from None
    if not all(math.isfinite(v) for v in (x0, x1, y0, y1)):
        raise ValueError(f"--roi: expected finite numbers, got {text!r}")
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"--roi: min must be below max, got {text!r}")
    return x0, x1, y0, y1


def _bucket(args) -> int:
    """extwin bucket SCAN: the loose soil volume (m³) in one scanned bucket, the scan registered to the mesh.

    Exit 0 with a volume, or with volume null and the note (a rejected registration, a bucket partly out of
    view); exit 2, one line on stderr, for bad input: a file that cannot be read, a cloud with NaNs, a
    malformed --init or mesh, and a scan with no bucket in view where --init puts it."""
    import json
    import numpy as np
    from perception.bucket_volume import (bucket_from_mesh, estimate_bucket_volume, offset_bound,
                                          pose_from_xyz_rpy, xyz_rpy_from_pose)
    from pipeline.clouds import read_cloud
    try:
        init = None
        if args.init is not None:
            try:
                vals = [float(v) for v in args.init.split(",")]
            except ValueError:
                vals = []
            if len(vals) != 6 or not all(math.isfinite(v) for v in vals):
                raise ValueError(f"--init: expected six finite numbers x,y,z,roll_deg,pitch_deg,yaw_deg, "
                                 f"got {args.init!r}")
            init = pose_from_xyz_rpy(*vals)
        if args.model is None:
            from perception.bucket import Bucket
            bucket = Bucket.load()
        else:
            bucket = bucket_from_mesh(args.model)
        pts = read_cloud(args.scan)
        # the guess (--init, or the scan in the mesh's frame) is taken to be within 5 cm and 5 deg
        r = estimate_bucket_volume(pts, bucket, init, noise_m=args.noise, max_offset_m=offset_bound(bucket, 0.05, 5.0))
    except ValueError as exc:  # CloudError is one
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if r.status == "no_bucket":
        print(f"error: {args.scan}: {r.note}", file=sys.stderr)
        return 2
    finite = lambda v: float(v) if v is not None and math.isfinite(v) else None
    res = {"scan": str(args.scan), "points": int(len(pts)), "volume_m3": finite(r.volume_m3),
           "sigma_m3": finite(r.sigma_m3), "coverage": r.coverage, "status": r.status, "note": r.note,
           "registration": {"fitness": r.fitness, "rmse_m": finite(r.rmse_m), "accepted": r.accepted,
                            "transform": np.asarray(r.transform, float).tolist()}}
    if args.json:
        print(json.dumps(res))
        return 0
    x, y, z, roll, pitch, yaw = xyz_rpy_from_pose(r.transform)
    reg = (f"registration fitness {r.fitness:.3f}, rmse {r.rmse_m * 1000:.1f} mm; mesh in the scan at "
           f"x,y,z {x:.4f},{y:.4f},{z:.4f} m, roll,pitch,yaw {roll:.2f},{pitch:.2f},{yaw:.2f} deg")
    if r.volume_m3 is None:
        print(f"no volume: {r.note}\n{reg}")
    else:
        print(f"loose soil in the bucket {r.volume_m3:.4f} m3 +- {r.sigma_m3:.4f} (1 sigma), "
              f"{r.coverage:.0%} of the opening seen\n{reg}")
    return 0


def _seed(text: str) -> int:
    """--seed: an integer in the scenario schema's range [0, 2**32 - 1]."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text} is out of range [0, {SEED_MAX}]")
    return v


def _number(text: str, what: str, allow_zero: bool) -> float:
    """A finite number > 0 (or >= 0 with allow_zero) for an option, or argparse's one-line error."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and (v >= 0 if allow_zero else v > 0)):
        raise argparse.ArgumentTypeError(f"expected a finite {what}, got {text!r}")
    return v


def _lod_k(text: str) -> float:
    """--lod-k: a finite number of standard errors >= 0."""
    return _number(text, "k >= 0", allow_zero=True)


def _cell(text: str) -> float:
    """--cell: a finite length > 0, m."""
    return _number(text, "cell size > 0 m", allow_zero=False)


def _classify(args) -> int:
    """Soil class and confidence per image, or (--train) a network trained on a folder of class folders."""
    import json
    from perception.soil_cnn import SoilClassifier, SoilCnnError, read_image
    try:
        if args.train is not None:
            return _classify_train(args)
        if not args.images:
            raise SoilCnnError("classify: give IMAGE... to classify, or --train DIR --out WEIGHTS")
        if args.out is not None:
            raise SoilCnnError("classify: --out goes with --train DIR")
        images = [read_image(p) for p in args.images]   # every file checked before the network loads
        clf = SoilClassifier.load(args.weights)
        probs = clf.probabilities(images)
    except SoilCnnError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    rows = [{"image": str(p), "class": clf.classes[int(r.argmax())], "confidence": float(r.max()),
             "probabilities": {c: float(v) for c, v in zip(clf.classes, r)}} for p, r in zip(args.images, probs)]
    if args.json:
        print(json.dumps(rows))
    else:
        w = max(len(r["image"]) for r in rows)
        for r in rows:
            print(f"{r['image']:<{w}}  {r['class']:<18} {r['confidence']:.3f}")
    return 0


def _classify_train(args) -> int:
    """extwin classify --train DIR --out WEIGHTS: DIR/<class>/images (or DIR/train and DIR/val trees)."""
    import numpy as np
    from tqdm import tqdm
    from perception.soil_cnn import (SoilCnnError, TrainConfig, confusion, confusion_text, read_image_folder,
                                     read_weights, save, train)
    if args.out is None:
        raise SoilCnnError("classify --train: give --out WEIGHTS (the file to write)")
    if args.images:
        raise SoilCnnError("classify --train: takes no IMAGE arguments")
    root = Path(args.train)
    cfg = TrainConfig(epochs=args.epochs, seed=args.seed or 0)
    if (root / "train").is_dir() and (root / "val").is_dir():
        tr = read_image_folder(root / "train")
        va = read_image_folder(root / "val", tr.classes)
        x_tr, y_tr = tr.images(cfg.input_size), tr.labels
        x_va, y_va, held = va.images(cfg.input_size), va.labels, f"{root / 'val'}"
    else:
        tr = read_image_folder(root)
        x, y = tr.images(cfg.input_size), tr.labels
        # every 5th image of a class (in file order) is held out, where the class has five or more
        rank = np.concatenate([np.arange((y == k).sum()) for k in range(len(tr.classes))])
        hold = (rank % 5 == 4) & np.isin(y, [k for k in range(len(tr.classes)) if (y == k).sum() >= 5])
        x_tr, y_tr = [a for a, h in zip(x, hold) if not h], y[~hold]
        x_va, y_va = ([a for a, h in zip(x, hold) if h], y[hold]) if hold.any() else (x_tr, y_tr)
        held = "every 5th image per class" if hold.any() else "the training images (too few to hold any out)"
    if len(tr.classes) < 2:
        raise SoilCnnError(f"{root}: one class folder ({tr.classes[0]}); training needs two or more")
    init = read_weights(args.weights) if args.weights else None
    if init is not None and "state_dict" in init:
        init = init["state_dict"]
    bar = tqdm(desc="training", unit="batch")

    def progress(step, steps, loss, acc):
        bar.total = steps
        bar.set_postfix(loss=f"{loss:.3f}", acc=f"{acc:.3f}", refresh=False)
        bar.update()

    clf = train(x_tr, y_tr, tr.classes, cfg, init=init, init_where=str(args.weights), progress=progress)
    bar.close()
    pred = clf.probabilities(x_va).argmax(1)
    m = confusion(y_va, pred, len(clf.classes))
    clf.info = {"trained_on": str(root), "images": len(y_tr), "validation": held,
                "val_accuracy": float(np.trace(m) / max(m.sum(), 1)), "confusion": m.tolist()}
    save(clf, args.out)
    print(f"confusion matrix on {held} ({len(y_va)} images):")
    print(confusion_text(m, clf.classes))
    print(f"wrote {args.out}")
    return 0


class _Parser(argparse.ArgumentParser):
    """Usage errors on one line (argparse prints the usage first): 'error: ... (see extwin CMD --help)'."""

    def error(self, message: str):
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _schema(args) -> int:
    from sim import schema_rows
    print("| key | unit | default | meaning |\n|---|---|---|---|")
    for key, unit, default, doc in schema_rows():
        print(f"| `{key}` | {unit} | {('`' + default + '`') if default else ''} | {doc} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = _Parser(prog="extwin", description="Excavation digital twin and monitoring pipeline")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    p = sub.add_parser("sim", help="simulate a scenario: recording.mcap + truth files")
    p.add_argument("scenario", nargs="?", default=None, help="scenario YAML (default: the bundled default.yaml)")
    p.add_argument("--out", default="runs/sim", help="output folder (default: runs/sim)")
    p.add_argument("--seed", type=_seed, default=None, help="override the scenario's seed (0 to 2**32-1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--allow-large", action="store_true",
                   help="run even if the recording is estimated above the scenario's limits.max_recording_gb")
    p.set_defaults(func=_sim)
    p = sub.add_parser("run", help="simulate a scenario and monitor it: metrics.json, report.md, plots/, map5d.las, "
                                   "view.rrd")
    p.add_argument("scenario", nargs="?", default=None, help="scenario YAML (default: the bundled default.yaml)")
    p.add_argument("--out", default=None, help="output folder (default: runs/<scenario name>)")
    p.add_argument("--seed", type=_seed, default=None, help="override the scenario's seed (0 to 2**32-1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--allow-large", action="store_true",
                   help="run even if the recording is estimated above the scenario's limits.max_recording_gb")
    p.add_argument("--no-view", action="store_true", help="do not write view.rrd (the rerun viewer's file)")
    p.set_defaults(func=_run)
    p = sub.add_parser("sweep", help="run a sweep of scenarios (simulate + monitor each): results.csv, summary.csv, "
                                     "summary.png",
                       description="A sweep file: base (a bundled scenario or a YAML), fixed (overrides of every run), "
                                   "grid (every combination) or runs (a list) of dotted keys, seeds. Each run goes "
                                   "into OUT/<run name>; a run with a complete metrics.json is skipped. Exit 0: every "
                                   "run succeeded; 1: some failed (listed); 2: bad input.")
    p.add_argument("sweep", help="sweep YAML")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="local processes (default: the machine's cores)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run on the Ray cluster at ADDRESS ('auto': the local one, started if none runs); needs "
                        "pip install '.[ray]'")
    p.add_argument("--out", default=None, help="output folder (default: runs/sweeps/<sweep name>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--view", action="store_true",
                   help="write each run's view.rrd too (off: a view per run costs ~12 %% of its time and 40-80 MB)")
    p.set_defaults(func=_sweep)
    p = sub.add_parser("monitor", help="monitor a recording (twin or field log)")
    p.add_argument("recording", help="recording.mcap, a ROS 2 bag (folder or .db3; sqlite3 or MCAP storage) or a "
                                     "ROS 1 .bag")
    p.add_argument("--truth", default=None, help="truth.json to score against")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--topics", default=None,
                   help="topic and frame map YAML: which of the log's topics are the contract's streams, frame "
                        "renames, joint angles or strokes (default: the contract's names)")
    p.add_argument("--region", default=None, help="dig region 'x,y;x,y;x,y;...' in world m "
                                                   "(default: the recording's metadata)")
    p.add_argument("--calibration", default=None,
                   help="a ground-vs-bucket calibration fitted on another run (its metrics.json, or a JSON with "
                        "slope and offset_m3): predicts this run's ground volume from its bucket volumes alone")
    p.add_argument("--machine-model", default=None,
                   help="the machine's MJCF or URDF for the self-filter (default: the twin's, used only when the "
                        "recording's machine is the twin's)")
    p.add_argument("--no-view", action="store_true", help="do not write view.rrd (the rerun viewer's file)")
    p.set_defaults(func=_monitor)
    p = sub.add_parser("view", help="open a run's view.rrd (or a raw recording) in the rerun viewer",
                       description="RUN_DIR: its view.rrd; RECORDING.mcap: the recording alone (no monitoring), "
                                   "written to an .rrd first; FILE.rrd: that file. Spawns the viewer where a display "
                                   "exists, otherwise prints how to serve the file to a browser.")
    p.add_argument("path", metavar="RUN_DIR|RECORDING", help="a run folder, a recording (.mcap) or an .rrd file")
    p.add_argument("--out", default=None, metavar="FILE",
                   help="with a recording: the .rrd to write (default: one in the system's temporary folder)")
    p.set_defaults(func=_view)
    p = sub.add_parser("volume", help="cut/fill volume between two point clouds (PLY, PCD, XYZ, LAS)")
    p.add_argument("ref", help="reference (earlier) cloud")
    p.add_argument("cur", help="current (later) cloud")
    p.add_argument("--cell", type=_cell, default=0.05, help="grid cell in m (default 0.05)")
    p.add_argument("--roi", default=None, help="xmin,xmax,ymin,ymax in m (default: the clouds' footprint)")
    p.add_argument("--fill", action="store_true", help="interpolate empty cells inside the ROI (reported)")
    p.add_argument("--lod-k", type=_lod_k, default=None,
                   help="level of detection: cut and fill count a cell only where its change exceeds k standard "
                        "errors (default 1.96; 0 counts every change)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_volume)
    p = sub.add_parser("bucket", help="loose soil volume in one scanned bucket (PLY, PCD, XYZ, LAS), the scan "
                                      "registered to the bucket's mesh",
                       description="Exit 0 with the volume, or with volume null and a note where the registration "
                                   "is rejected or the bucket is partly out of view; exit 2 (one line on stderr) "
                                   "for bad input and for a scan with no bucket where the guess puts it.")
    p.add_argument("scan", help="the scan of the bucket (m)")
    p.add_argument("--model", default=None, metavar="MESH",
                   help="the bucket's mesh (STL, PLY, OBJ; m; an open-topped shell in the bucket frame: opening "
                        "on z = 0, cavity at z > 0; default: the project's models/meshes/bucket.stl)")
    p.add_argument("--init", default=None, metavar="x,y,z,roll_deg,pitch_deg,yaw_deg",
                   help="guess of the mesh's pose in the scan's frame (mesh -> scan), m and degrees, rotations "
                        "extrinsic x-y-z (R = Rz Ry Rx), within 5 cm and 5 deg; write --init=-0.1,... when "
                        "the first value is negative (default: the scan is roughly in the mesh's frame)")
    p.add_argument("--noise", type=lambda t: _number(t, "noise > 0 m", allow_zero=False), default=0.003,
                   metavar="M", help="the scan's depth noise, 1 sigma in m (default 0.003)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_bucket)
    p = sub.add_parser("classify", help="soil class of ground images (CNN); --train: train one on class folders")
    p.add_argument("images", nargs="*", metavar="IMAGE", help="image files (PNG, JPEG, ...)")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped models/soil_cnn.pt); "
                                                   "with --train, the weights to start from")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--train", default=None, metavar="DIR", help="train on DIR/<class>/<images> "
                                                                "(or DIR/train and DIR/val trees)")
    p.add_argument("--out", default=None, metavar="WEIGHTS", help="with --train: the weights file to write")
    p.add_argument("--epochs", type=_positive_int, default=14, help="with --train: passes over the images (default 14)")
    p.add_argument("--seed", type=_seed, default=None, help="with --train: seed of the training (default 0)")
    p.set_defaults(func=_classify)
    p = sub.add_parser("schema", help="print the scenario schema as a Markdown table")
    p.set_defaults(func=_schema)
    args = ap.parse_args(_glue_negative_values(sys.argv[1:] if argv is None else argv))
    return _interruptible(args)


def _interruptible(args) -> int:
    """Run the command; SIGINT and SIGTERM end it in one line with the shell's codes (130, 143).

    The run's recording is closed with its footer on the way out (sim.simulate), and its folder is set
    aside as <out>.interrupted (pipeline.outdir): the earlier results stay as they were.
    """
    import signal
    from pipeline.outdir import Interrupted

    def on_term(signum, frame):
        raise Interrupted("SIGTERM", 143)

    previous = signal.signal(signal.SIGTERM, on_term)
    # a parent may hand down a mask that blocks them (e.g. forked while multiprocessing spawned its resource
    # tracker): blocked, they would stay pending and the run would end as if never signalled
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    try:
        return args.func(args)
    except (KeyboardInterrupt, Interrupted) as exc:
        name, code = (exc.name, exc.code) if isinstance(exc, Interrupted) else ("SIGINT", 130)
        target = getattr(args, "target", None)
        kept = f"; this run's partial output is in {target}.interrupted" if target is not None and \
            Path(f"{target}.interrupted").exists() else ""
        print(f"error: interrupted by {name}{kept}; earlier results are untouched", file=sys.stderr)
        return code
    finally:
        signal.signal(signal.SIGTERM, previous)


def _glue_negative_values(argv: list[str]) -> list[str]:
    """Let `--roi -1,1,-1,1` (and --region, --init) through: argparse would take '-1,1,...' for an option."""
    out, k = [], 0
    while k < len(argv):
        if argv[k] in ("--roi", "--region", "--init") and k + 1 < len(argv) and argv[k + 1].startswith("-"):
            out.append(f"{argv[k]}={argv[k + 1]}")
            k += 2
        else:
            out.append(argv[k])
            k += 1
    return out


if __name__ == "__main__":
    sys.exit(main())
