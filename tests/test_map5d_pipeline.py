"""The 5D map end to end (issue 10): scenario5d (the paper's Fig. 10 layout, one dig per segment) simulated, then
monitored: segments and their materials against the simulator's truth, the force index against the true net
force, map5d.las read back by an independent reader; a recording without the LiDAR runs without the map."""
import json
import math

import numpy as np
import pytest
import yaml

from perception.contract import LIDAR_POINTS
from perception.map5d import load_material_table
from pipeline.map5d import MATERIALS

PAPER_FORCE_N = (1900.0, 2300.0)  # Table 3's force indices span 1.9-2.3 kN
FORCE_REL = 0.03                  # issue 10: the force index within 3 % of the simulated true net force
INTENSITY_COUNTS = 3.0            # issue 10: a segment's mean intensity within +-3 of the material's reflectivity


@pytest.fixture(scope="module")
def run5d(tmp_path_factory):
    from pipeline.metrics import metrics_dict
    from pipeline.monitor import run_pipeline
    from sim import load_scenario, simulate
    from models import SCENARIOS_DIR
    d = tmp_path_factory.mktemp("s5d")
    simulate(load_scenario(SCENARIOS_DIR / "scenario5d.yaml"), d / "run", progress=False)
    st = run_pipeline(d / "run" / "recording.mcap", d / "run" / "truth.json", out=d / "mon")
    return d, st, metrics_dict(st), json.loads((d / "run" / "truth.json").read_text())


def test_each_segment_gets_its_material_from_the_fused_layers(run5d):
    _, st, m, _ = run5d
    mp = m["map5d"]
    segs = mp["segments"]
    table = load_material_table(MATERIALS)
    # the six materials of the layout each found (natural ground 1 is also the ground around them: one segment)
    assert sorted(s["material_truth"] for s in segs) == sorted(table)
    assert all(s["correct"] for s in segs), [(s["material_estimate"], s["material_truth"]) for s in segs]
    assert mp["accuracy"]["fused"] == 1.0
    for s in segs:
        assert abs(s["intensity_mean"] - table[s["material_truth"]]["reflectivity"]) <= INTENSITY_COUNTS, s
    # intensity alone separates every material whose reflectivity differs by 5 or more from the others'
    for s in segs:
        rho = table[s["material_truth"]]["reflectivity"]
        if all(abs(rho - v["reflectivity"]) >= 5 for k, v in table.items() if k != s["material_truth"]):
            assert s["correct_intensity_only"], s
    assert mp["coverage"] >= 0.8  # of the dig region's map cells, from one capture's scans


def test_the_cnn_classifies_the_ground_it_sees_not_the_arm_over_it(run5d):
    """The machine parks its arm and bucket over the near row's middle segment (natural ground 2) in the
    reference image. The projected outline classified them: the sand+soil mixture, 0.55. The image area is now
    the pixels of the reference points on the segment's ground: that segment is too small in the image to
    classify (a note), and every segment the CNN does classify is right."""
    _, _, m, _ = run5d
    segs = m["map5d"]["terrain_segments"]
    classified = [s for s in segs if s["cnn_class"] is not None]
    assert len(classified) >= 5 and all(s["cnn_correct"] for s in classified), \
        [(s["material_truth"], s["cnn_class"]) for s in segs]
    hidden = [s for s in segs if s["cnn_class"] is None]
    assert len(hidden) == 1 and hidden[0]["material_truth"] == "natural_ground_2" and "too small" in hidden[0]["note"]


def test_a_map_segment_no_terrain_segment_outlines_is_classified_from_its_own_ground(run5d):
    """The ground around the patches (natural ground 1, the largest segment) lies in no terrain segment; its
    CNN class had been that of the terrain segment holding its centre: none. On a held-out layout (scenario5d's
    rows swapped, natural ground 2 around them) that left its natural ground 2 to the force index alone, 2073 N
    between the mixture's 2000 and its own 2250, and read the mixture. Now a segment no classified terrain
    segment holds the most of is classified from its own ground in the reference image, in windows spanning
    0.32 m of ground or more; where that image shows too little of it (natural ground 2 under the parked arm:
    21 px windows, 0.19 m, which read the mixture at 0.87), from the first capture after a dig that shows its
    ground undug. With no terrain segments at all (a field log's), every segment is classified, and rightly."""
    from dataclasses import replace
    from pipeline.map5d import _segment_cnn
    _, st, m, _ = run5d
    segs = m["map5d"]["segments"]
    base = max(segs, key=lambda s: s["cells"])
    assert base["cnn_class"] == base["material_truth"] == "natural_ground_1", base
    assert all(s["cnn_class"] == s["material_truth"] for s in segs), segs
    g, labels = st.map5d.grid, st.map5d.labels
    k = segs.index(base)
    code = st.soil_classes.classes.index("natural_ground_1")
    assert (g.layers["soil_class"][labels == k] == code).mean() > 0.5  # the layer holds it too
    hidden = next(n for n, s in enumerate(segs) if s["material_truth"] == "natural_ground_2")
    assert (g.layers["soil_class"][labels == hidden] == st.soil_classes.classes.index("natural_ground_2")).mean() > 0.5
    # a field log: no terrain segments
    field = replace(st, soil_classes=replace(st.soil_classes, segments=[]))
    g2 = replace(g, layers={**g.layers, "soil_class": np.full(g.shape, -1.0)})
    got = _segment_cnn(field, g2, labels, len(segs))
    assert [c for c, _ in got] == [s["material_truth"] for s in segs], got
    assert (g2.layers["soil_class"][labels == k] == code).mean() > 0.5


def test_a_digs_ground_is_classified_in_windows_spanning_the_cnns_training_scale(run5d):
    """The CNN's training crops span 0.32 m of ground or more (64 px at 0.005-0.014 m/px). A dig's footprint
    had been classified in whatever windows it held: 27-35 px here, 0.24-0.32 m, and natural ground 1 and 3 read
    as the sand+soil mixture (0.70, 0.42), whose swell is 0.20 for their 0.30 and 0.35. Now the footprint grows
    until its windows span the floor, and every dig's ground is its own material; where no growth reaches the
    floor (natural ground 2, under the parked arm), the largest windows it holds."""
    from pipeline.soil_classes import footprint_classes
    _, st, _, truth = run5d
    feet = {i: st.region.roi & np.isfinite(od.envelope) for i, od in st.occlusion.digs.items()}
    classes, why = footprint_classes(st, feet)
    assert why is None and set(classes) == set(feet) == set(range(len(truth["digs"])))
    for i, sc in classes.items():
        assert sc.cnn_class == truth["digs"][i]["material"], (i, sc)
    # at the floor where it was reached: natural grounds 1 and 3 read from it, by a majority of the six classes.
    # One 43 px window holds natural ground 3's: its confidence moved 0.87 -> 0.58 with a 1 px shift of the crop
    # when the registration's second pass (change mask) moved that capture by a millimetre (flips and quarter
    # turns averaged: 0.68 -> 0.61); the class stayed.
    for i, sc in classes.items():
        if truth["digs"][i]["material"] in ("natural_ground_1", "natural_ground_3"):
            assert sc.cnn_confidence > 0.5 and "too small" not in (sc.note or ""), (i, sc)


def test_force_index_per_dig_against_the_true_net_force(run5d):
    _, _, m, truth = run5d
    for d, t in zip(m["digs"], truth["digs"]):
        assert d["force_index_n"] == pytest.approx(t["force_index_truth_n"], rel=FORCE_REL), d
        assert PAPER_FORCE_N[0] <= d["force_index_n"] <= PAPER_FORCE_N[1], (t["material"], d["force_index_n"])
        assert d["force_cells"] > 0 and len(d["contact_point"]) == 3
        assert d["force_index_drag_median_n"] is not None  # the robust alternative, reported beside it
    # the dug cells carry their dig's index, and the segment its dig's
    for s in m["map5d"]["segments"]:
        assert s["force_index_n"] is not None and PAPER_FORCE_N[0] <= s["force_index_n"] <= PAPER_FORCE_N[1]


def test_map5d_las_and_ply_read_back_by_independent_readers(run5d):
    import laspy
    import open3d as o3d
    d, st, m, _ = run5d
    assert m["map5d"]["path"] == "map5d.las"
    las = laspy.read(d / "mon" / "map5d.las")
    assert las.header.version.major == 1 and las.header.version.minor == 4
    names = set(las.point_format.extra_dimension_names)
    assert {"force_index", "soil_class"} <= names
    g = st.map5d.grid
    observed = int((g.layers["count"] > 0).sum())
    assert len(las.points) == observed
    fi = np.asarray(las["force_index"])
    # the file holds the observed cells: a dug cell no beam returned from is not in it
    dug = (np.isfinite(g.layers["force_index"]) & (g.layers["count"] > 0) & np.isfinite(g.layers["elevation"])).sum()
    assert np.isfinite(fi).sum() == dug and np.nanmin(fi) >= PAPER_FORCE_N[0]
    assert np.asarray(las.intensity).max() > 0
    # the soil CNN's class over its classified segments (a field code: an index into its classes)
    cls = np.asarray(las["soil_class"])
    assert (cls >= 0).any() and set(np.unique(cls[cls >= 0])) <= set(range(len(st.soil_classes.classes)))
    ply = o3d.io.read_point_cloud(str(d / "mon" / "map5d.ply"))
    assert len(ply.points) == observed
    assert np.allclose(np.sort(np.asarray(ply.points)[:, 0]), np.sort(np.asarray(las.x)), atol=1e-3)
    report = (d / "mon" / "report.md").read_text()
    assert "## 5D map" in report and "plots/map5d.png" in report


def test_a_recording_without_the_lidar_skips_the_map_with_a_note(tmp_path):
    from pipeline.metrics import metrics_dict
    from pipeline.monitor import run_pipeline
    from sim import load_scenario, simulate
    sc = {"name": "nolidar", "seed": 2, "terrain": {"material": "soil"},
          "digs": [{"x": 2.0, "y": 0.0, "depth": 0.08, "drag_length": 0.3}], "dump": {"x": 0.3, "y": 1.9},
          "sensors": {"lidar": {"enabled": False}, "bucket_cam": {"enabled": False}}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(sc))
    simulate(load_scenario(tmp_path / "s.yaml"), tmp_path / "run", progress=False)
    st = run_pipeline(tmp_path / "run" / "recording.mcap", tmp_path / "run" / "truth.json", out=tmp_path / "mon")
    m = metrics_dict(st)
    assert m["map5d"]["note"] and LIDAR_POINTS in m["map5d"]["note"] and m["map5d"]["segments"] == []
    assert not (tmp_path / "mon" / "map5d.las").exists()
    assert m["digs"][0]["ground_volume_m3"] is not None  # the rest ran
    # the force index needs no LiDAR: it is in the metrics, on no map
    d = m["digs"][0]
    assert d["force_cells"] == 0
    assert d["force_index_n"] == pytest.approx(d["force_index_truth_n"], rel=FORCE_REL)
    assert math.isfinite(m["digs"][0]["ground_volume_m3"])


def test_an_unreadable_lidar_is_a_one_line_note_naming_the_file_and_topic(tmp_path):
    """A LiDAR scan in the wrong frame, or without an intensity field: _scans names the file, the topic, the
    time; the stage turns that into the map's note (the rest of the run goes on)."""
    from pipeline.map5d import _scans
    from pipeline.recording import RecordingError
    from pipeline.state import RunState
    from sim.recording import RecordingWriter
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    for frame, bad in (("camera", "frame 'camera'"), ("world", "frame 'world'")):
        path = tmp_path / f"{frame}.mcap"
        w = RecordingWriter(path, {"scenario": "x"})
        w.lidar_cloud(0.1, LIDAR_POINTS, frame, xyz, np.full(50, 10.0, np.float32), np.zeros(50, np.uint16),
                      np.zeros(50, np.float32))
        w.close()
        with pytest.raises(RecordingError, match=f"{path.name}.*{LIDAR_POINTS}.*{bad}"):
            _scans(RunState(path))
    # no intensity field: a plain xyz cloud on the LiDAR topic
    path = tmp_path / "xyz.mcap"
    w = RecordingWriter(path, {"scenario": "x"})
    w.pointcloud(0.1, LIDAR_POINTS, "lidar", xyz, None)
    w.close()
    with pytest.raises(RecordingError, match=f"{path.name}: {LIDAR_POINTS} at [0-9.]+ s: .*'intensity'"):
        _scans(RunState(path))



def test_a_scan_stamped_with_a_capture_marker_but_written_before_it_is_before_the_capture(tmp_path):
    """A scan published on the tick a capture is marked on and written before the marker shows the world before
    it (the twin settles the soil and empties the bucket at that instant): it is not one of the scans of the
    capture's window [t, t + map5d_window_s] (map5d._build); the scan written after the marker is."""
    from perception.contract import CAPTURE, LIDAR_FRAME, WORLD
    from pipeline.map5d import _scans
    from pipeline.state import RunState
    from sim.recording import RecordingWriter
    xyz = np.random.default_rng(1).normal(size=(20, 3)).astype(np.float32)
    path = tmp_path / "tie.mcap"
    w = RecordingWriter(path, {"scenario": "x"})
    w.tf(0.0, [(WORLD, LIDAR_FRAME, np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))], static=True)
    args = (LIDAR_POINTS, LIDAR_FRAME, xyz, np.full(20, 10.0, np.float32), np.zeros(20, np.uint16),
            np.zeros(20, np.float32))
    w.lidar_cloud(2.9, *args)
    w.lidar_cloud(3.0, *args)            # the tick of the marker, before it
    w.dig_event(3.0, 0, CAPTURE)
    w.lidar_cloud(3.0, *args)            # after it
    w.lidar_cloud(3.1, *args)
    w.close()
    _, scans = _scans(RunState(path))
    ts = [t for t, _, _ in scans]
    assert len(ts) == 4 and ts[0] < ts[1] < 3.0 == ts[2] < ts[3], ts
    assert sum(3.0 <= t <= 3.2 for t in ts) == 2

def test_a_level_ground_of_the_same_reflectivity_is_found_by_its_digs_force_index(tmp_path):
    """Natural ground 2 level inside a sand+soil mixture base (both reflect 27, no step between them), one dig in
    each: the intensity makes one segment of both (before: one segment, the mixture, at the base dig's index),
    and the digs (their force indices and the CNN on their ground) split it. Natural ground 2 is a segment of its own, at its dig's index, and the
    base keeps the mixture's dig."""
    from pipeline.metrics import metrics_dict
    from pipeline.monitor import run_pipeline
    from sim import load_scenario, simulate
    sc = {"name": "level_ng2_in_mixture", "seed": 71,
          "terrain": {"material": "sand_soil_mixture",
                      "segments": [{"material": "natural_ground_2", "x": [1.70, 2.30], "y": [-0.20, 0.40]}]},
          "digs": [{"x": 2.20, "y": 0.10, "depth": 0.078, "drag_length": 0.30},
                   {"x": 2.20, "y": -0.75, "depth": 0.07, "drag_length": 0.30}],
          "dump": {"x": 0.3, "y": -1.9}, "sensors": {"bucket_cam": {"enabled": False}}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(sc))
    simulate(load_scenario(tmp_path / "s.yaml"), tmp_path / "run", progress=False)
    st = run_pipeline(tmp_path / "run" / "recording.mcap", tmp_path / "run" / "truth.json", out=tmp_path / "mon")
    m = metrics_dict(st)
    segs = m["map5d"]["segments"]
    assert all(s["correct"] for s in segs), [(s["material_estimate"], s["material_truth"]) for s in segs]
    by = {s["material_truth"]: s for s in segs}
    assert set(by) == {"natural_ground_2", "sand_soil_mixture"}
    f = [d["force_index_n"] for d in m["digs"]]
    assert by["natural_ground_2"]["force_index_n"] == pytest.approx(f[0])
    assert by["sand_soil_mixture"]["force_index_n"] == pytest.approx(f[1])
    assert len(m["map5d"]["splits"]) == 1 and "natural_ground_2" in m["map5d"]["splits"][0]
    assert "Split by the force index" in (tmp_path / "mon" / "report.md").read_text()


def test_each_kind_of_split_is_reported_with_its_final_segments_and_indices():
    """The report's split lines name each dig group's material, the segment it ended in (after the undug rest
    joined) and that segment's force index; an 'undug' split names the digs' material and the undug ground's."""
    from perception.map5d import Split
    from pipeline.map5d import split_notes
    # pieces: 0 the rest, 1 and 2 two dig groups of one split; 3 a dig group and 4 the undug cells of another
    pieces = np.array([[0, 0, 1, 1, -1], [2, 2, 3, 4, 4]])
    joined = np.array([[1, 1, 1, 1, -1], [0, 0, 2, 3, 3]])   # the rest joined group 1 (now segment 1)
    force = np.array([2250.0, 1987.4, 1900.0, 2000.0])
    notes = split_notes([Split(0, [1, 2], ["sand_soil_mixture", "natural_ground_2"], "sure"),
                         Split(None, [3, 4], ["natural_ground_2", "sand_soil_mixture"], "undug")],
                        pieces, joined, force)
    assert len(notes) == 2
    assert ("sand_soil_mixture (map_segment_1, 1987 N), natural_ground_2 (map_segment_0, 2250 N); "
            "its undug rest joined map_segment_1") in notes[0]
    assert notes[1].endswith("natural_ground_2 (map_segment_2, 1900 N), its undug ground sand_soil_mixture "
                             "(map_segment_3)")
    # the rest's cells shared out between the groups; a split with no rest
    shared = np.array([[1, 0, 1, 1, -1], [0, 0, 2, 3, 3]])
    notes = split_notes([Split(0, [1, 2], ["soil", "sand"], "pair"), Split(None, [3], ["soil"], "sure")],
                        pieces, shared, force)
    assert "each joined the group nearest them" in notes[0] and notes[1].endswith("; no undug rest")
