"""Scenario sweeps: `extwin sweep SWEEP.yaml [--workers N] [--ray ADDRESS] [--out DIR]`.

A sweep file names a base scenario, overrides with dotted keys (`fixed` ones for every run, a `grid` whose
every combination is a run, or a list of `runs`) and the seeds; every run is `extwin run` (simulate + monitor)
into OUT/<run name>/, on local processes or on Ray. A run whose folder holds a complete metrics.json is
skipped, so a sweep resumes where it stopped. OUT gets results.csv (a row per run and dig), summary.csv (the
error per override, its spread over the seeds), summary.png and failures.json.

    name: stereo_noise                 # optional (default: the file's stem)
    base: default                      # a bundled scenario's name, or a YAML path (relative to this file)
    fixed: {digs: [{x: 2.05, y: 0.0}], sensors.lidar.enabled: false}
    grid: {sensors.stereo.disparity_sigma_px: [0.1, 0.2, 0.4]}   # or runs: [{"digs[0].depth": 0.08}, ...]
    seeds: [0, 1]                      # or a count: 3 means seeds 0, 1, 2
"""
from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import yaml

from perception.files import read_yaml
from sim import ScenarioError, check_recording_size, load_scenario, schema_rows

SWEEP_MARKER = ".extwin-sweep"   # in a sweep's --out folder: a rerun may write there, another command's folder not
SWEEP_KEYS = ("name", "base", "fixed", "grid", "runs", "seeds")
MAX_RUNS = 10_000        # a grid that expands past this is a typo, not a sweep
MAX_NAME = 120           # characters of a run folder's name; longer ones end in a hash of the full name
RAY_CONNECT_S = 20.0     # s a named Ray address gets to answer (issue 12: its error within 30 s)
SAFE = re.compile(r"[^A-Za-z0-9._-]+")
INDEX = re.compile(r"\[(\d+)\]")


class SweepError(ValueError):
    """A sweep file that cannot be run; the message is one line naming the file and the field."""


@dataclass
class Run:
    """One run of a sweep: its folder name, the overrides that make it (dotted key -> value) and its seed."""
    name: str
    overrides: dict[str, Any]
    seed: int
    scenario_yaml: str = ""


@dataclass
class Sweep:
    """A parsed, validated sweep: the file, its name, the swept keys (grid or list) and the runs."""
    path: Path
    name: str
    base: str
    keys: list[str]
    runs: list[Run] = field(default_factory=list)


# --- parsing ----------------------------------------------------------------------------------------
def _schema_keys() -> set[str]:
    return {k for k, *_ in schema_rows()}


def check_key(key: Any, src: str, where: str) -> str:
    """A dotted override key the scenario schema knows (list items as `digs[0].x`), or a SweepError."""
    if not isinstance(key, str) or not key or not key.isprintable():
        raise SweepError(f"{src}: {where}: {key!r} is not a dotted scenario key")
    if key == "name" or key == "seed":
        raise SweepError(f"{src}: {where}.{key}: set by the sweep itself (the run's folder names it; use seeds)")
    generic = INDEX.sub("[]", key)
    if generic.startswith("materials.") or generic in _schema_keys():
        return key
    raise SweepError(f"{src}: {where}.{key}: unknown scenario key (extwin schema lists them; list items as "
                     f"digs[0].depth)")


def apply_override(raw: dict, key: str, value: Any, src: str, where: str) -> None:
    """Set `key` (dotted, with [i] list indices) in a scenario mapping, creating missing mappings."""
    parts = [p for p in re.split(r"\.(?![^\[]*\])", key)]
    node: Any = raw
    for k, part in enumerate(parts):
        last = k == len(parts) - 1
        m = re.fullmatch(r"([^\[\]]+)((?:\[\d+\])*)", part)
        if m is None:
            raise SweepError(f"{src}: {where}.{key}: malformed key")
        name, idx = m.group(1), [int(i) for i in INDEX.findall(m.group(2))]
        if not isinstance(node, dict):
            raise SweepError(f"{src}: {where}.{key}: {'.'.join(parts[:k])} is not a mapping in the base scenario")
        if last and not idx:
            node[name] = value
            return
        node = node.setdefault(name, {} if not idx else [])
        for n, i in enumerate(idx):
            if not isinstance(node, list) or i >= len(node):
                have = len(node) if isinstance(node, list) else 0
                raise SweepError(f"{src}: {where}.{key}: index {i} is out of range (the scenario has {have})")
            if last and n == len(idx) - 1:
                node[i] = value
                return
            node = node[i]


def _label(v: Any) -> str:
    """A value as it appears in a run name: numbers and words as written, anything else by a short hash."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, float, str)):
        text = SAFE.sub("-", str(v)).strip("-")
        if text and len(text) <= 24:
            return text
    return hashlib.sha1(json.dumps(v, sort_keys=True, default=str).encode()).hexdigest()[:8]


def run_name(overrides: dict[str, Any], seed: int) -> str:
    """Stable folder name of a run: key=value parts (the key's last component) and the seed."""
    parts = [f"{SAFE.sub('-', k.split('.')[-1])}={_label(v)}" for k, v in overrides.items()]
    name = "__".join(parts + [f"seed={seed}"])
    if len(name) > MAX_NAME:  # stable too: the hash of the full name
        name = name[:MAX_NAME - 9] + "-" + hashlib.sha1(name.encode()).hexdigest()[:8]
    return name


def _seeds(v: Any, src: str) -> list[int]:
    if v is None:
        return []
    if isinstance(v, int) and not isinstance(v, bool):
        if not 1 <= v <= MAX_RUNS:
            raise SweepError(f"{src}: seeds: a count must be 1 to {MAX_RUNS}, got {v}")
        return list(range(v))
    if isinstance(v, list) and v and all(isinstance(s, int) and not isinstance(s, bool) for s in v):
        if not all(0 <= s <= 2 ** 32 - 1 for s in v):
            raise SweepError(f"{src}: seeds: each seed must be in [0, 2**32-1]")
        if len(set(v)) != len(v):
            raise SweepError(f"{src}: seeds: a seed is listed twice")
        return list(v)
    raise SweepError(f"{src}: seeds: expected a list of integers or a count, got {v!r}")


def _base_path(base: Any, src: Path) -> Path:
    from models import SCENARIOS_DIR
    if not isinstance(base, str) or not base:
        raise SweepError(f"{src}: base: expected a scenario name or a YAML path, got {base!r}")
    p = Path(base)
    if not p.is_absolute():
        p = src.parent / p
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise SweepError(f"{src}: base: no such scenario file {p}")
        return p
    bundled = SCENARIOS_DIR / f"{base}.yaml"
    if bundled.is_file():
        return bundled
    names = ", ".join(sorted(q.stem for q in SCENARIOS_DIR.glob("*.yaml")))
    raise SweepError(f"{src}: base: {base!r} is neither a scenario file nor a bundled scenario ({names})")


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file: every run's scenario is built and checked before anything runs."""
    src = Path(path)
    raw = read_yaml(src, SweepError, "sweep")
    if not isinstance(raw, dict):
        raise SweepError(f"{src}: expected a mapping with base, grid or runs, and seeds")
    for k in raw:
        if k not in SWEEP_KEYS:
            raise SweepError(f"{src}: {k}: unknown key (expected one of: {', '.join(SWEEP_KEYS)})")
    if "base" not in raw:
        raise SweepError(f"{src}: base: missing (a bundled scenario's name or a scenario YAML)")
    name = raw.get("name", src.stem)
    if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", name):
        raise SweepError(f"{src}: name: {name!r} is not a plain name (letters, digits, '.', '_', '-')")
    base_path = _base_path(raw["base"], src)
    try:
        base_raw = read_yaml(base_path, ScenarioError, "scenario") or {}
    except ScenarioError as exc:
        raise SweepError(f"{src}: base: {exc}") from None
    fixed = raw.get("fixed") or {}
    if not isinstance(fixed, dict):
        raise SweepError(f"{src}: fixed: expected a mapping of dotted keys to values")
    for k in fixed:
        check_key(k, src, "fixed")
    if "grid" in raw and "runs" in raw:
        raise SweepError(f"{src}: grid: give a grid or a list of runs, not both")
    combos: list[dict[str, Any]]
    keys: list[str] = []
    if "grid" in raw:
        grid = raw["grid"]
        if not isinstance(grid, dict) or not grid:
            raise SweepError(f"{src}: grid: expected a mapping of dotted keys to lists of values")
        for k, vals in grid.items():
            check_key(k, src, "grid")
            if not isinstance(vals, list) or not vals:
                raise SweepError(f"{src}: grid.{k}: expected a non-empty list of values")
        keys = list(grid)
        n = math.prod(len(v) for v in grid.values())
        if n > MAX_RUNS:
            raise SweepError(f"{src}: grid: {n:,} combinations exceed {MAX_RUNS:,}")
        combos = [dict(zip(keys, vals)) for vals in itertools.product(*grid.values())]
    elif "runs" in raw:
        lst = raw["runs"]
        if not isinstance(lst, list) or not lst or not all(isinstance(r, dict) for r in lst):
            raise SweepError(f"{src}: runs: expected a list of mappings of dotted keys to values")
        for i, r in enumerate(lst):
            for k in r:
                check_key(k, src, f"runs[{i}]")
                if k not in keys:
                    keys.append(k)
        combos = [dict(r) for r in lst]
    else:
        combos = [{}]
    seeds = _seeds(raw.get("seeds"), src)
    sw = Sweep(src, name, str(raw["base"]), keys)
    if not isinstance(base_raw, dict):
        raise SweepError(f"{src}: base: {base_path} is not a scenario mapping")
    with tempfile.TemporaryDirectory(prefix="extwin-sweep-") as tmp:
        for combo in combos:
            for seed in seeds or [None]:
                sc_raw = json.loads(json.dumps(base_raw))  # a deep copy of plain YAML data
                for k, v in fixed.items():
                    apply_override(sc_raw, k, v, src, "fixed")
                for k, v in combo.items():
                    apply_override(sc_raw, k, v, src, "grid" if "grid" in raw else "runs")
                if seed is None:
                    seed = int(sc_raw.get("seed", 0)) if isinstance(sc_raw.get("seed", 0), int) else 0
                sc_raw["seed"] = seed
                r = Run(run_name(combo, seed), combo, seed)
                text = yaml.safe_dump(sc_raw, sort_keys=False)
                probe = Path(tmp) / "scenario.yaml"
                probe.write_text(text)
                try:
                    check_recording_size(load_scenario(probe), "")
                except ScenarioError as exc:  # name the sweep file and the run, not the probe file
                    msg = str(exc).replace(f"{probe}: ", "").lstrip(": ")
                    raise SweepError(f"{src}: run {r.name}: {msg}") from None
                r.scenario_yaml = text
                sw.runs.append(r)
    names = [r.name for r in sw.runs]
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise SweepError(f"{src}: two runs share the name {dup} (the same overrides and seed)")
    return sw


# --- one run ----------------------------------------------------------------------------------------
def simulate_and_monitor(sc, stage: Path, progress: bool = False, view: bool = True):
    """`extwin run` into a staging folder: the simulation, then the monitoring scored on its truth.

    Returns (sim.SimResult, pipeline RunState). Raises what they raise; a pipeline refusal (ValueError) comes
    as RecordingError.
    """
    from pipeline.monitor import MonitorConfig, run_pipeline
    from pipeline.recording import RecordingError
    from sim import simulate
    res = simulate(sc, stage, progress=progress, allow_large=True)
    try:
        st = run_pipeline(stage / "recording.mcap", stage / "truth.json", MonitorConfig(view=view), out=stage,
                          sim_s=res.wall_time_s)
    except ValueError as exc:  # the pipeline's own refusals (a grid too large, a region unseen)
        raise RecordingError(str(exc)) from None
    return res, st


def is_complete(run_dir: Path, scenario_yaml: str | None = None) -> bool:
    """Whether a run folder holds a finished run: a metrics.json that parses, with its digs, and (given the
    run's scenario) the same scenario.yaml: a run of an edited base or `fixed` is not the run asked for."""
    try:
        m = json.loads((run_dir / "metrics.json").read_text())
        same = scenario_yaml is None or (run_dir / "scenario.yaml").read_text() == scenario_yaml
    except (OSError, ValueError):
        return False
    return same and isinstance(m, dict) and isinstance(m.get("digs"), list) and "timing_s" in m


def execute(job: dict) -> dict:
    """Run one sweep job {name, scenario_yaml, out}: returns {name, ok, error, wall_s}; never raises."""
    t0 = time.perf_counter()
    target = Path(job["out"])
    try:
        from pipeline.outdir import staged_output
        with staged_output(target) as stage:
            (stage / "scenario.yaml").write_text(job["scenario_yaml"])
            sc = load_scenario(stage / "scenario.yaml")
            simulate_and_monitor(sc, stage, progress=False, view=job.get("view", False))
        return {"name": job["name"], "ok": True, "error": None, "wall_s": time.perf_counter() - t0}
    except Exception as exc:  # noqa: BLE001  one failed run is reported, the others go on
        text = " ".join(str(exc).split()) or type(exc).__name__
        text = re.sub(r"[^\s:]*\.[^/\s]+\.staging-\d+", str(target), text)
        return {"name": job["name"], "ok": False, "error": f"{type(exc).__name__}: {text}",
                "wall_s": time.perf_counter() - t0}


# --- executors --------------------------------------------------------------------------------------
def run_local(jobs: list[dict], workers: int, done: Callable[[dict], None]) -> None:
    """Jobs on a process pool of `workers` processes (1: in this process); `done(result)` as each ends."""
    if workers <= 1:
        for j in jobs:
            done(execute(j))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    # spawn, not fork: a forked child inherits this process's threads (numba, Open3D) in whatever state
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(execute, j): j for j in jobs}
        for f in as_completed(futures):
            exc = f.exception()
            done(f.result() if exc is None else {"name": futures[f]["name"], "ok": False,
                                                 "error": f"worker died: {type(exc).__name__}: {exc}",
                                                 "wall_s": math.nan})


def ray_module():
    """The ray package, or a SweepError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise SweepError("--ray: Ray is not installed (pip install '.[ray]')") from None
    return ray


_RAY_PROBE = """
import sys
import ray
ray.init(address=sys.argv[1], log_to_driver=False)
ray.shutdown()
print("ok")
"""


def _last_line(text: str | bytes | None, limit: int = 300) -> str:
    """The last non-empty line of a child's output (a traceback's exception line, or Ray's last retry warning
    without its '[time level pid] file:line:' prefix), squeezed to one line."""
    if isinstance(text, bytes):
        text = text.decode(errors="replace")
    lines = [" ".join(ln.split()) for ln in (text or "").splitlines() if ln.strip()]
    if not lines:
        return ""
    last = re.sub(r"^\[[^\]]*\]\s*\S+:\d+:\s*", "", lines[-1])
    return last if len(last) <= limit else last[:limit - 3] + "..."


def probe_ray(address: str, timeout_s: float = RAY_CONNECT_S) -> bool:
    """Whether a Ray cluster answers at `address` within timeout_s: True, else a one-line SweepError. For
    'auto', False where Ray finds no cluster to connect to (so that one is started).

    A named address gets a TCP connection first (a closed port or an unreachable host fails at once, or within
    10 s). Then ray.init runs in a child process that is killed at the deadline: ray.init itself retries a
    GCS that does not answer (a wrong service, a hung or stale head node; for 'auto' the one named by
    RAY_ADDRESS or by the last `ray start`) for many minutes, writing each retry to the process's stderr."""
    import socket
    import subprocess
    import sys
    t_end = time.monotonic() + timeout_s
    if address != "auto":
        hostport = address.split("://", 1)[-1]
        host, _, port = hostport.rpartition(":")
        try:
            with socket.create_connection((host or "127.0.0.1", int(port)), timeout=min(timeout_s, 10.0)):
                pass
        except (OSError, ValueError) as exc:
            raise SweepError(f"--ray {address}: cannot connect ({type(exc).__name__}: {exc})") from None
    left = max(t_end - time.monotonic(), 1.0)
    try:
        r = subprocess.run([sys.executable, "-c", _RAY_PROBE, address], capture_output=True, text=True,
                           timeout=left, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired as exc:
        said = _last_line(exc.stderr, 200)
        which = " (the cluster that RAY_ADDRESS or the last `ray start` names; `ray stop` forgets a stale one)" \
            if address == "auto" else ""
        raise SweepError(f"--ray {address}: cannot connect (no Ray cluster answered within {timeout_s:.0f} s"
                         f"{which}{'; Ray: ' + said if said else ''})") from None
    if r.returncode == 0 and "ok" in r.stdout.split():
        return True
    why = _last_line(r.stderr) or f"exit status {r.returncode}"
    if address == "auto" and why.startswith(ConnectionError.__name__):
        return False
    raise SweepError(f"--ray {address}: cannot connect ({why})")


def connect_ray(address: str, timeout_s: float = RAY_CONNECT_S):
    """ray, initialised on `address` ('auto': the local cluster, started if none runs), or a SweepError.

    ray.init runs on the calling (main) thread: initialised from another thread, the driver lost its GCS
    connection a minute later. The address is probed first (probe_ray), so one that does not answer is a
    one-line error within timeout_s instead of Ray's own retries."""
    ray = ray_module()
    answers = probe_ray(address, timeout_s)
    try:
        if answers:
            ray.init(address=address, log_to_driver=False)
        else:  # 'auto' and no cluster runs: start one in this process
            ray.init(log_to_driver=False, include_dashboard=False)
    except Exception as exc:  # noqa: BLE001  any refusal of the address becomes one line
        why = " ".join(str(exc).split())[:300] or type(exc).__name__
        raise SweepError(f"--ray {address}: cannot connect ({why})") from None
    return ray


def run_ray(jobs: list[dict], address: str, done: Callable[[dict], None], ray=None) -> None:
    """Jobs as Ray tasks (one CPU each) on the cluster at `address` (`ray`: already connected to it);
    `done(result)` as each ends."""
    ray = ray or connect_ray(address)
    remote = ray.remote(num_cpus=1)(execute)
    pending = {remote.remote(j): j for j in jobs}
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                j = pending.pop(ref)
                try:
                    done(ray.get(ref))
                except Exception as exc:  # noqa: BLE001  a lost worker fails its run only
                    done({"name": j["name"], "ok": False, "error": f"ray: {type(exc).__name__}: {exc}",
                          "wall_s": math.nan})
    finally:
        ray.shutdown()


# --- results ----------------------------------------------------------------------------------------
def result_rows(sw: Sweep, out: Path, status: dict[str, dict]) -> list[dict]:
    """One row per run and dig from the runs' metrics.json (overrides, seed, estimates, truth, errors, s)."""
    rows = []
    for r in sw.runs:
        base = {"run": r.name, "seed": r.seed, **{k: _cell(r.overrides.get(k)) for k in sw.keys}}
        st = status.get(r.name, {})
        path = out / r.name / "metrics.json"
        if not is_complete(out / r.name, r.scenario_yaml):   # a failed rerun of an edited run keeps its old folder
            rows.append({**base, "status": "failed", "error": st.get("error") or "no metrics.json of this scenario"})
            continue
        m = json.loads(path.read_text())
        t = m.get("timing_s", {})
        for d in m["digs"]:
            rows.append({**base, "status": st.get("state", "ok"), "dig": d.get("index"),
                         "ground_volume_m3": d.get("ground_volume_m3"),
                         "ground_volume_truth_m3": d.get("ground_volume_truth_m3"),
                         "error_m3": d.get("error_m3"), "error_pct": _pct(d.get("error_m3"),
                                                                           d.get("ground_volume_truth_m3")),
                         "within_target": d.get("within_target"),
                         "bucket_volume_m3": d.get("bucket_volume_m3"),
                         "bucket_volume_truth_m3": d.get("bucket_volume_truth_m3"),
                         "bucket_error_m3": d.get("bucket_error_m3"),
                         "force_index_n": d.get("force_index_n"), "force_index_truth_n": d.get("force_index_truth_n"),
                         "sim_s": t.get("sim"), "pipeline_s": t.get("pipeline")})
    return rows


def _cell(v: Any) -> Any:
    return v if isinstance(v, (int, float, str, bool)) or v is None else json.dumps(v, sort_keys=True)


def _pct(err, truth) -> float | None:
    if err is None or not truth:
        return None
    return 100.0 * err / truth


def summarize(sw: Sweep, rows: list[dict]) -> list[dict]:
    """Per override combination: runs, the signed and absolute error (% of truth) with their spread over
    the seeds (the std of each run's mean), the share of digs within target and the mean pipeline s."""
    import numpy as np
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(_cell(r.get(k)) for k in sw.keys), []).append(r)
    out = []
    for combo, rs in groups.items():
        ok = [r for r in rs if r.get("status") != "failed" and r.get("error_pct") is not None]
        per_run: dict[str, list[float]] = {}
        for r in ok:
            per_run.setdefault(r["run"], []).append(r["error_pct"])
        means = np.array([np.mean(v) for v in per_run.values()]) if per_run else np.array([])
        abs_means = np.array([np.mean(np.abs(v)) for v in per_run.values()]) if per_run else np.array([])
        within = [bool(r["within_target"]) for r in ok if r.get("within_target") is not None]
        out.append({**dict(zip(sw.keys, combo)), "runs_ok": len(per_run),
                    "runs_failed": len({r["run"] for r in rs if r.get("status") == "failed"}),
                    "error_pct_mean": _f(means.mean()) if len(means) else None,
                    "error_pct_std_over_seeds": _f(means.std(ddof=1)) if len(means) > 1 else None,
                    "abs_error_pct_mean": _f(abs_means.mean()) if len(abs_means) else None,
                    "within_target_share": _f(np.mean(within)) if within else None,
                    "pipeline_s_mean": _f(np.mean([r["pipeline_s"] for r in ok if r.get("pipeline_s") is not None]))
                    if any(r.get("pipeline_s") is not None for r in ok) else None})
    return out


def _f(x) -> float:
    return float(x)


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows as CSV, the columns in order of first appearance."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})


def plot_summary(sw: Sweep, summary: list[dict], path: Path) -> bool:
    """Ground-volume error (% of truth) per override, mean and spread over seeds; False if nothing to plot."""
    pts = [s for s in summary if s["error_pct_mean"] is not None]
    if not pts:
        return False
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = [", ".join(f"{k.split('.')[-1]}={s[k]}" for k in sw.keys) or "base" for s in pts]
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(pts) + 2.0), 3.6))
    x = list(range(len(pts)))
    ax.errorbar(x, [s["error_pct_mean"] for s in pts], yerr=[s["error_pct_std_over_seeds"] or 0.0 for s in pts],
                fmt="o", capsize=4)
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("ground volume error, % of truth")
    ax.set_title(f"sweep {sw.name}: mean over digs and seeds, bars 1 std over seeds", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def summary_table(sw: Sweep, summary: list[dict]) -> str:
    """The summary as a plain-text table."""
    keys = sw.keys
    head = [k.split(".")[-1] for k in keys] + ["runs", "failed", "err % mean", "err % std", "|err| %", "within"]
    body = []
    for s in summary:
        fmt = lambda v, p=3: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
        body.append([str(s[k]) for k in keys] + [str(s["runs_ok"]), str(s["runs_failed"]),
                                                  fmt(s["error_pct_mean"]), fmt(s["error_pct_std_over_seeds"]),
                                                  fmt(s["abs_error_pct_mean"]), fmt(s["within_target_share"], 2)])
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(head, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths)) for b in body]
    return "\n".join(lines)


@dataclass
class SweepResult:
    """What a sweep did: runs run now, skipped (already complete) and failed (name -> one-line error)."""
    ran: list[str]
    skipped: list[str]
    failed: dict[str, str]
    summary: list[dict]
    out: Path
    plotted: bool = False           # summary.png written (there was something to plot)


def run_sweep(sw: Sweep, out: Path, workers: int | None = None, ray_address: str | None = None,
              progress: bool = True, view: bool = False) -> SweepResult:
    """Every run of the sweep not yet complete in out, then results.csv, summary.csv/png, failures.json; with
    view, each run's view.rrd too."""
    from tqdm import tqdm
    todo, skipped = [], []
    for r in sw.runs:
        (skipped if is_complete(out / r.name, r.scenario_yaml) else todo).append(r)
    # a Ray address that does not answer is bad input: said before anything is written
    ray = connect_ray(ray_address) if todo and ray_address is not None else None
    if out.is_dir() and not (out / SWEEP_MARKER).is_file() and any(out.iterdir()):
        raise SweepError(f"{out}: --out: a folder holding other files, not a sweep's (no {SWEEP_MARKER}): its "
                         f"results.csv, summary.csv and failures.json would be overwritten; name a new or empty folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / SWEEP_MARKER).write_text(f"{sw.name}\n")
    except OSError as exc:   # a file there, no permission, a read-only file system
        raise SweepError(f"{out}: --out: cannot make the sweep's folder ({exc.strerror or type(exc).__name__})") \
            from None
    status: dict[str, dict] = {r.name: {"state": "skipped"} for r in skipped}
    failed: dict[str, str] = {}
    jobs = [{"name": r.name, "scenario_yaml": r.scenario_yaml, "out": str(out / r.name), "view": view} for r in todo]
    bar = tqdm(total=len(sw.runs), initial=len(skipped), unit="run", disable=not progress, desc=sw.name)

    def done(res: dict) -> None:
        status[res["name"]] = {"state": "ok" if res["ok"] else "failed", "error": res["error"]}
        if not res["ok"]:
            failed[res["name"]] = res["error"]
        bar.update(1)
        bar.set_postfix_str(f"{len(failed)} failed" if failed else "")

    try:
        if jobs:
            if ray_address is not None:
                run_ray(jobs, ray_address, done, ray)
            else:
                run_local(jobs, workers or os.cpu_count() or 1, done)
    finally:
        bar.close()
    rows = result_rows(sw, out, status)
    write_csv(out / "results.csv", rows)
    summary = summarize(sw, rows)
    write_csv(out / "summary.csv", summary)
    plotted = plot_summary(sw, summary, out / "summary.png")
    if not plotted:   # nothing to plot now (every run failed): an earlier plot would no longer match summary.csv
        (out / "summary.png").unlink(missing_ok=True)
    (out / "failures.json").write_text(json.dumps(failed, indent=1))
    return SweepResult([r.name for r in todo if r.name not in failed], [r.name for r in skipped], failed, summary,
                       out, plotted)
