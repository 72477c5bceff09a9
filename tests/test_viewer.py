"""view.rrd (pipeline/viewer.py) and `extwin view`: the file is verified and read back by rerun's own tools."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

RERUN = Path(sys.executable).parent / "rerun"


def _chunks(path: Path) -> dict[str, list]:
    """Entity path -> its chunks' record batches, read back with rerun's RRD reader."""
    from rerun.chunk import RrdReader
    out: dict[str, list] = {}
    for c in RrdReader(path).stream().collect().stream():
        out.setdefault(c.entity_path, []).append(c.to_record_batch())
    return out


def _rows(batches: list, column: str) -> list:
    """Every row of a component column over an entity's chunks (those that hold it)."""
    return [v for b in batches if column in b.schema.names for v in b.column(column).to_pylist()]


@pytest.fixture(scope="module")
def monitored(short_run, tmp_path_factory):
    """`extwin monitor` of the shared two-dig recording: its run folder (view.rrd among the outputs)."""
    from pipeline.cli import main
    d = short_run["dir"]
    out = tmp_path_factory.mktemp("view") / "mon"
    assert main(["monitor", str(d / "recording.mcap"), "--truth", str(d / "truth.json"), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def raw_view(short_run, tmp_path_factory):
    """The recording alone (no monitoring), written with a cap that the stereo frames exceed."""
    from pipeline.viewer import write_recording_view
    out = tmp_path_factory.mktemp("raw") / "raw.rrd"
    s = write_recording_view(short_run["dir"] / "recording.mcap", out, max_points=7000)
    return out, s


def test_view_rrd_passes_rerun_verify(monitored, raw_view):
    for f in (monitored / "view.rrd", raw_view[0]):
        r = subprocess.run([str(RERUN), "rrd", "verify", str(f)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        assert "verified without error" in r.stdout + r.stderr


def test_view_holds_the_entities_timeline_and_blueprint(monitored):
    from rerun.chunk import RrdReader
    rd = RrdReader(monitored / "view.rrd")
    assert len(rd.recordings()) == 1 and len(rd.blueprints()) == 1   # it opens laid out
    store = rd.stream().collect()
    assert [str(c) for c in store.schema().index_columns()] == ["Index(timeline:sim_time)"]
    paths = set(store.schema().entity_paths())
    expected = {"/world/house", "/world/house/boom", "/world/house/boom/arm", "/world/house/boom/arm/bucket",
                "/world/clouds/stereo", "/world/clouds/bucket_cam", "/world/clouds/lidar",
                "/world/stereo_left_optical/image", "/world/bucket_cam_left_optical/image",
                "/world/machine/tip", "/world/machine/tip_path", "/world/machine/mesh",
                "/world/truth/terrain", "/world/estimate/ground", "/world/estimate/bucket_scan",
                "/maps/truth/height", "/maps/ground/height", "/maps/ground/error",
                "/series/strokes/boom", "/series/strokes/arm", "/series/strokes/bucket", "/series/swing",
                "/series/force/bucket_net", "/dig/ground_volume/estimate", "/dig/ground_volume/truth",
                "/dig/bucket_volume/estimate", "/dig/bucket_volume/truth", "/events", "/info/viewer"}
    expected |= {f"/series/pressure/{c}_{s}" for c in ("boom", "arm", "bucket") for s in ("head", "rod")}
    assert expected <= paths, sorted(expected - paths)
    assert any(p.startswith("/maps/map5d/") for p in paths)   # the 5D map's layers, from its own stage
    assert {"/maps/occlusion/reference_labels", "/maps/occlusion/digs/dig_0/labels"} <= paths, \
        sorted(p for p in paths if "occlusion" in p)             # and the occlusion stage's


def test_series_and_dig_scalars_match_the_recording_and_metrics(monitored, short_run):
    from pipeline.recording import load_proprio
    pro = load_proprio(short_run["dir"] / "recording.mcap")
    ch = _chunks(monitored / "view.rrd")
    boom = [v[0] for v in _rows(ch["/series/strokes/boom"], "Scalars:scalars")]
    assert len(boom) == len(pro.t)                     # every joint-state sample, none dropped
    assert np.allclose(sorted(boom), sorted(pro.strokes[:, 0]))
    assert len(_rows(ch["/series/pressure/bucket_rod"], "Scalars:scalars")) == len(pro.pressure["bucket/rod"])
    m = json.loads((monitored / "metrics.json").read_text())
    est = [v[0] for v in _rows(ch["/dig/ground_volume/estimate"], "Scalars:scalars")]
    assert sorted(est) == pytest.approx(sorted(d["ground_volume_m3"] for d in m["digs"]), abs=1e-12)  # any order
    truth = [v[0] for v in _rows(ch["/dig/ground_volume/truth"], "Scalars:scalars")]
    assert sorted(truth) == pytest.approx(sorted(d["ground_volume_truth_m3"] for d in short_run["truth"]["digs"]))
    # the tip's moving point and the machine's links move over time
    assert len(_rows(ch["/world/machine/tip"], "Points3D:positions")) > 100
    assert len(_rows(ch["/world/house/boom"], "Transform3D:translation")) > 100


def test_clouds_are_capped_and_the_factor_is_in_the_file(raw_view, short_run):
    from pipeline.clouds import pointcloud2_xyz
    from pipeline.recording import iter_messages
    path, s = raw_view
    sizes = [len(pointcloud2_xyz(m.msg)) for m in iter_messages(short_run["dir"] / "recording.mcap",
                                                                 {"/stereo/points"})]
    assert max(sizes) > 7000                           # the cap bites
    ch = _chunks(path)
    got = [len(p) for p in _rows(ch["/world/clouds/stereo"], "Points3D:positions")]
    # every k-th point of each frame (the reader returns the chunks in no set order: compared as multisets)
    assert sorted(got) == sorted(len(range(0, n, math.ceil(n / 7000))) for n in sizes)
    assert max(got) <= 7000
    props = ch["/__properties/viewer"][0]
    assert props.column("max_points_per_frame").to_pylist() == [[7000]]
    assert props.column("stereo_downsample_factor").to_pylist() == [[max(math.ceil(n / 7000) for n in sizes)]]
    text = _rows(ch["/info/viewer"], "TextDocument:text")[0][0]
    assert "at most 7000 points a frame" in text
    # a raw recording has no pipeline layers, but its truth terrain when one lies beside it is not taken
    # unless asked for: write_recording_view was given none
    assert not any(p.startswith(("/maps/ground", "/dig/", "/world/estimate", "/world/truth")) for p in ch)
    assert s.clouds["lidar"].frames_logged < s.clouds["lidar"].frames_read   # decimated in time


def test_no_view_writes_none(short_run, tmp_path):
    from pipeline.state import MonitorConfig, RunState
    from pipeline.viewer import write_view
    st = RunState(short_run["dir"] / "recording.mcap", cfg=MonitorConfig(view=False), out=tmp_path)
    assert write_view(st) is None and not (tmp_path / "view.rrd").exists()


def test_no_view_flag_reaches_the_pipeline(short_run, tmp_path, monkeypatch):
    import pipeline.monitor
    from pipeline.cli import main
    seen = []

    def fake(recording, truth=None, cfg=None, out=None, **kw):
        seen.append(cfg.view)
        raise ValueError("stop here")   # the CLI's one-line error path; nothing is monitored

    monkeypatch.setattr(pipeline.monitor, "run_pipeline", fake)
    rec = str(short_run["dir"] / "recording.mcap")
    assert main(["monitor", rec, "--out", str(tmp_path / "a"), "--no-view"]) == 2
    assert main(["monitor", rec, "--out", str(tmp_path / "b")]) == 2
    assert seen == [False, True]


def test_view_cli_headless_prints_how_to_serve(monitored, monkeypatch, capsys):
    from pipeline.cli import main
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(monitored)]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and "--serve-web" in out[0] and str(monitored / "view.rrd") in out[0]


def test_view_cli_spawns_the_viewer_where_a_display_exists(monitored, monkeypatch, capsys):
    import subprocess as sp
    from pipeline.cli import main
    calls = []
    monkeypatch.setenv("DISPLAY", ":0")
    monkeypatch.setattr(sp, "Popen", lambda args, **kw: calls.append(args))
    assert main(["view", str(monitored)]) == 0
    assert len(calls) == 1 and calls[0][0].endswith("rerun") and calls[0][1] == str(monitored / "view.rrd")


def test_view_cli_shows_a_raw_recording(short_run, tmp_path, monkeypatch, capsys):
    from pipeline.cli import main
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    out = tmp_path / "raw.rrd"
    assert main(["view", str(short_run["dir"] / "recording.mcap"), "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    paths = set(_chunks(out))
    # the truth terrain beside a twin recording comes along; no stage's layer does
    assert {"/world/clouds/stereo", "/series/strokes/boom", "/world/truth/terrain"} <= paths
    assert not any(p.startswith(("/dig/", "/world/estimate", "/maps/map5d")) for p in paths)


@pytest.mark.parametrize("what", ["missing", "folder_without_view", "not_mcap", "not_rrd", "rrd_magic_then_garbage"])
def test_view_cli_bad_path_is_one_line(what, tmp_path, capsys):
    from pipeline.cli import main
    p = {"missing": tmp_path / "nope", "folder_without_view": tmp_path, "not_mcap": tmp_path / "x.mcap",
         "not_rrd": tmp_path / "x.rrd", "rrd_magic_then_garbage": tmp_path / "g.rrd"}[what]
    if what in ("not_mcap", "not_rrd"):
        p.write_text("not a recording")
    if what == "rrd_magic_then_garbage":   # only the magic was checked: the viewer was handed garbage
        p.write_bytes(b"RRF2" + np.random.default_rng(0).bytes(3000))
    assert main(["view", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and str(p) in err[0]


def test_grid_mesh_drops_unknown_cells():
    from pipeline.viewer import downsample, grid_mesh
    z = np.array([[0.0, 1.0, 2.0], [3.0, np.nan, 5.0], [6.0, 7.0, 8.0]])
    v, tri, keep = grid_mesh(z, 10.0, 20.0, 0.5)
    assert len(v) == 8 and 4 not in keep
    assert np.allclose(v[keep.tolist().index(5)], [11.0, 20.5, 5.0])   # cell (j=1, i=2)
    assert (tri < len(v)).all() and np.isfinite(v[tri]).all()
    # of the 8 triangles over the 2 x 2 quads, the 6 with a corner on the unknown centre cell go
    assert len(tri) == 2
    z[1, 1] = 4.0
    assert len(grid_mesh(z, 0, 0, 1)[1]) == 8
    assert downsample(np.arange(10), 3)[1] == 4 and len(downsample(np.arange(10), 3)[0]) == 3


def test_each_stage_logs_its_own_layers_right_after_it_ran(short_run, tmp_path):
    """The view hooks run with their stage (the later stages' parts still empty), and a hook added to a stage
    that had none puts its layer in the file: a new layer is a small plugin beside its stage."""
    import dataclasses
    from rerun.chunk import RrdReader
    from pipeline.monitor import STAGES, run_pipeline
    adds = [s.adds for s in STAGES]
    seen = {}

    def traced(stage):
        def view(state, v):
            seen[stage.adds] = [a for a in adds[adds.index(stage.adds) + 1:] if getattr(state, a) is not None]
            stage.view(state, v)
        return dataclasses.replace(stage, view=view) if stage.view is not None else stage

    def roi_layer(state, v):
        v.log("maps/custom/roi", v.rr.Image(np.flipud(state.region.roi).astype(np.uint8) * 255), static=True)

    stages = [dataclasses.replace(s, view=roi_layer) if s.adds == "region" else traced(s) for s in STAGES]
    d = short_run["dir"]
    st = run_pipeline(d / "recording.mcap", d / "truth.json", out=tmp_path / "o", stages=stages)
    assert {"ground", "occlusion", "bucket_volumes", "map5d", "scores"} <= set(seen)
    assert all(later == [] for later in seen.values()), seen      # nothing after its stage existed yet
    assert st.viewlog is None and st.timing_s["view"] > 0
    paths = set(RrdReader(tmp_path / "o" / "view.rrd").stream().collect().schema().entity_paths())
    assert "/maps/custom/roi" in paths and "/maps/ground/error" in paths and "/dig/bucket_volume/estimate" in paths


def test_a_failed_stage_closes_the_view_and_no_hook_runs_without_an_output_folder(short_run, tmp_path):
    import dataclasses
    from pipeline.monitor import STAGES, run_pipeline

    def boom(state):
        raise RuntimeError("stage failed")

    calls = []
    stages = [dataclasses.replace(s, fn=boom) if s.adds == "calibration" else
              dataclasses.replace(s, view=lambda st, v, f=s.view: (calls.append(1), f(st, v))) if s.view else s
              for s in STAGES]
    rec = short_run["dir"] / "recording.mcap"
    with pytest.raises(RuntimeError, match="stage failed"):
        run_pipeline(rec, out=tmp_path / "o", stages=stages)
    assert calls   # the hooks before the failure ran, into a file that was then closed
    r = subprocess.run([str(RERUN), "rrd", "verify", str(tmp_path / "o" / "view.rrd")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    calls.clear()
    st = run_pipeline(rec, stages=[s for s in stages if s.adds != "calibration"])
    assert calls == [] and st.viewlog is None and not (tmp_path / "view.rrd").exists()


def test_a_truncated_truth_terrain_is_a_note_in_the_view_and_one_line_for_scoring(short_run, tmp_path, capsys):
    import shutil
    from pipeline.cli import main
    from pipeline.recording import RecordingError
    from pipeline.scoring import read_truth_terrain
    d = tmp_path / "run"
    d.mkdir()
    shutil.copy(short_run["dir"] / "recording.mcap", d / "recording.mcap")
    good = (short_run["dir"] / "truth_terrain.npz").read_bytes()
    (d / "truth_terrain.npz").write_bytes(good[: len(good) // 3])
    with pytest.raises(RecordingError, match=r"truth_terrain.npz: unreadable truth terrain") as exc:
        read_truth_terrain(d / "truth_terrain.npz")
    assert "\n" not in str(exc.value)
    out = tmp_path / "v.rrd"
    assert main(["view", str(d / "recording.mcap"), "--out", str(out)]) == 0   # the recording is still shown
    text = _rows(_chunks(out)["/info/viewer"], "TextDocument:text")[0][0]
    assert "not drawn" in text and "unreadable truth terrain" in text


def test_view_out_onto_the_recording_or_a_folder_is_refused_and_destroys_nothing(short_run, tmp_path, capsys):
    """--out naming the recording itself replaced it with the .rrd before failing: 11 MB of log lost."""
    import shutil
    from pipeline.cli import main
    rec = tmp_path / "good.mcap"
    shutil.copy(short_run["dir"] / "recording.mcap", rec)
    before = rec.read_bytes()
    folder = tmp_path / "a_folder"
    folder.mkdir()
    for out, says in ((rec, "is the recording itself"), (folder, "a folder")):
        assert main(["view", str(rec), "--out", str(out)]) == 2
        err = capsys.readouterr().err.splitlines()
        assert len(err) == 1 and says in err[0] and "Traceback" not in err[0], err
    assert rec.read_bytes() == before and list(folder.iterdir()) == []
    assert not list(tmp_path.glob(".*partial*"))
