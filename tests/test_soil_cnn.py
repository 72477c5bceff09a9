"""Soil CNN: the shipped weights against their reported held-out accuracy, the colour baseline, deterministic
training, weight loading errors, the image-folder reader, and the pipeline's per-segment classes."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import soil_dataset as ds  # noqa: E402
from perception.soil_cnn import (ColourBaseline, SoilClassifier, SoilCnnError, SoilNet, TrainConfig,  # noqa: E402
                                 load_state, read_image_folder, save, train)

MODELS = ROOT / "models"
SHIPPED = [("soil_cnn.pt", ds.CLASSES6, 0.90), ("soil_cnn.3class.pt", ds.CLASSES3, 0.95)]


@pytest.fixture(scope="module")
def heldout():
    """The held-out test split of the shipped models, rendered again (seeded): unseen terrain seeds."""
    info = json.loads((MODELS / "soil_cnn.json").read_text())
    d = info["dataset"]
    return ds.render_split(ds.CLASSES6, "test", d["seeds_per_class"], d["views"], d["size"])


@pytest.mark.parametrize("name,classes,target", SHIPPED)
def test_shipped_weights_reproduce_their_heldout_accuracy(heldout, name, classes, target):
    path = MODELS / name
    assert path.stat().st_size <= 5e6
    info = json.loads(path.with_suffix(".json").read_text())
    clf = SoilClassifier.load(path, expect_classes=classes)
    assert clf.info["heldout"]["accuracy"] == info["heldout"]["accuracy"]
    x, y = heldout
    keep = np.isin(y, [ds.CLASSES6.index(c) for c in classes])
    x = x[keep]
    y = np.array([classes.index(ds.CLASSES6[k]) for k in y[keep]])
    assert len(y) == info["heldout"]["n"]
    acc = float((clf.probabilities(list(x)).argmax(1) == y).mean())
    assert abs(acc - info["heldout"]["accuracy"]) <= 0.01
    assert acc >= target
    # the network beats the mean-colour nearest-centroid baseline by a margin whose interval excludes zero
    assert info["margin_over_baseline"]["ci95"][0] > 0
    assert info["colour_baseline"]["accuracy"] < acc - 0.05


def test_dataset_is_split_by_seed_and_seeded():
    splits = [ds.split_of(s) for s in range(100)]
    assert (splits.count("train"), splits.count("val"), splits.count("test")) == (70, 20, 10)
    a = ds.render_views("sand_soil_mixture", 3, 2)
    b = ds.render_views("sand_soil_mixture", 3, 2)
    assert a[0].shape == (64, 64, 3) and a[0].dtype == np.uint8
    assert all(np.array_equal(u, v) for u, v in zip(a, b))
    assert not np.array_equal(a[0], a[1])   # another view: pose, light, ...
    assert not np.array_equal(a[0], ds.render_views("sand_soil_mixture", 4, 1)[0])


def test_colour_alone_does_not_separate_the_classes():
    """Exposure and white balance: mean colours of one class overlap another's (what the CNN must see past)."""
    x, y = ds.render_split(ds.CLASSES6, "val", 20, 4)
    base = ColourBaseline.fit(list(x), y, len(ds.CLASSES6))
    assert (base.predict(list(x)) == y).mean() < 0.8   # even on its own training images


def _tiny(n=12, size=24, seed=0):
    rng = np.random.default_rng(seed)
    imgs = [np.clip(rng.normal(60 + 120 * (k % 2), 20, (size, size, 3)), 0, 255).astype(np.uint8) for k in range(n)]
    return imgs, np.arange(n) % 2


def test_training_is_deterministic_and_learns():
    x, y = _tiny(32)
    cfg = TrainConfig(epochs=15, batch=8, input_size=24, threads=1)
    a = train(x, y, ["dark", "bright"], cfg)
    b = train(x, y, ["dark", "bright"], cfg)
    for (k, u), v in zip(a.net.state_dict().items(), b.net.state_dict().values()):
        assert torch.equal(u, v), k
    xt, yt = _tiny(8, seed=1)
    assert (a.probabilities(xt).argmax(1) == yt).mean() == 1.0


def test_weights_round_trip_and_bad_files(tmp_path):
    x, y = _tiny(8)
    clf = train(x, y, ["a", "b"], TrainConfig(epochs=1, batch=4, input_size=24, threads=1))
    p = save(clf, tmp_path / "w.pt")
    back = SoilClassifier.load(p)
    assert back.classes == ["a", "b"] and back.input_size == 24
    assert np.allclose(back.probabilities(x), clf.probabilities(x))
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(p.read_bytes()[:200])
    with pytest.raises(SoilCnnError, match="not a readable weights file") as e:
        SoilClassifier.load(bad)
    assert "\n" not in str(e.value)
    ck = torch.load(p, weights_only=True)
    ck["state_dict"]["fc.weight"] = torch.zeros(2, 7)
    torch.save(ck, tmp_path / "shape.pt")
    with pytest.raises(SoilCnnError, match=r"layer 'fc.weight' has shape \[2, 7\]") as e:
        SoilClassifier.load(tmp_path / "shape.pt")
    assert "\n" not in str(e.value)
    torch.save(clf.net.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(SoilCnnError, match="not a soil-CNN checkpoint"):
        SoilClassifier.load(tmp_path / "bare.pt")
    with pytest.raises(SoilCnnError, match="classes"):
        SoilClassifier.load(p, expect_classes=["x", "y"])


def test_transfer_learning_keeps_the_body_and_skips_another_head():
    src = SoilNet(6)
    dst = SoilNet(3)
    load_state(dst, src.state_dict(), "src", skip_head=True)
    assert torch.equal(dst.features[0][0].weight, src.features[0][0].weight)
    with pytest.raises(SoilCnnError, match="fc.weight"):
        load_state(dst, src.state_dict(), "src")
    sd = src.state_dict()
    sd["features.0.0.weight"] = torch.zeros(8, 3, 3, 3)
    with pytest.raises(SoilCnnError, match="features.0.0.weight"):
        load_state(dst, sd, "src", skip_head=True)


def test_image_folder_reader(tmp_path):
    from PIL import Image
    with pytest.raises(SoilCnnError, match="no class folders"):
        read_image_folder(tmp_path)
    (tmp_path / "sand").mkdir()
    with pytest.raises(SoilCnnError, match="no image files"):
        read_image_folder(tmp_path)
    (tmp_path / "soil").mkdir()
    for c in ("sand", "soil"):
        for k in range(2):
            Image.fromarray(np.full((30, 40, 3), 100, np.uint8)).save(tmp_path / c / f"{k}.jpg")
    (tmp_path / "soil" / "notes.txt").write_text("x")
    f = read_image_folder(tmp_path)
    assert f.classes == ["sand", "soil"] and list(f.labels) == [0, 0, 1, 1]
    assert f.images(16)[0].shape == (16, 16, 3)


def test_pipeline_classifies_each_segment(short_run):
    """The short scenario's sand segment in natural_ground_2, seen in the reference capture's left image."""
    from pipeline.metrics import metrics_dict
    from pipeline.monitor import run_pipeline
    rec, truth = short_run["dir"] / "recording.mcap", short_run["dir"] / "truth.json"
    st = run_pipeline(rec, truth)
    segs = metrics_dict(st)["map5d"]["terrain_segments"]
    assert [s["name"] for s in segs] == ["segment_0"]
    s = segs[0]
    assert s["material_truth"] == "sand"
    assert s["cnn_windows"] >= 1 and s["cnn_class"] == "sand" and s["cnn_confidence"] > 0.5
    # a field log: no truth, segments from the configuration; one outside the view gets a note
    from pipeline.state import MonitorConfig
    cfg = MonitorConfig(segments=[{"name": "a", "x": [1.7, 2.3], "y": [0.1, 0.7]},
                                  {"name": "behind", "x": [-3.0, -2.5], "y": [0.0, 0.5]}])
    st = run_pipeline(rec, None, cfg)
    m = metrics_dict(st)["map5d"]
    assert "material_truth" not in m["terrain_segments"][0] and m["terrain_segments"][0]["cnn_class"] == "sand"
    assert m["terrain_segments"][1]["cnn_class"] is None and m["terrain_segments"][1]["note"]


def test_windows_are_never_smaller_than_the_floor_and_may_exceed_the_input_size():
    """A window spans the CNN's training scale of ground or more (pipeline.soil_classes.MIN_WINDOW_GROUND_M):
    in px, a floor that a close camera (0.0035 m/px: 92 px for 0.32 m) puts above the CNN's 64 px input, so a
    window may be larger than the input (it is resized); an area holding no square that large gets none, and
    the note names the size needed."""
    from pipeline.soil_classes import MIN_WINDOW_PX, WINDOW_PX, _unclassified, _windows
    mask = np.zeros((200, 300), bool)
    mask[20:140, 30:250] = True                     # holds a 120 px square
    side, corners = _windows(mask)
    assert side == WINDOW_PX and corners
    side, corners = _windows(mask, min_px=92)
    assert side == 92 and corners
    assert all(mask[v:v + side, u:u + side].all() for v, u in corners)
    assert _windows(mask, min_px=130)[1] == []        # no 130 px square fits
    small = np.zeros((200, 300), bool)
    small[50:80, 50:90] = True                      # a 30 px square at most
    assert _windows(small)[0] >= MIN_WINDOW_PX and _windows(small)[1]
    img = np.zeros((200, 300, 3), np.uint8)
    sc, crops = _unclassified(img, "dig 0", [], small, 8, 40)
    assert crops == [] and sc.cnn_class is None and "40 px needed" in sc.note


def test_the_fallback_takes_the_largest_windows_up_to_the_floor_not_the_input_size():
    """Where no growth of a footprint holds windows at the floor (a close camera: 92 px), the fallback takes the
    largest windows the area holds: a 79 px square, not the CNN's 64 px input (0.28 m of ground, not 0.22)."""
    from pipeline.soil_classes import _windows
    mask = np.zeros((200, 300), bool)
    mask[20:99, 30:250] = True                      # 79 px high
    assert _windows(mask, min_px=92)[1] == []
    side, corners = _windows(mask, max_px=92)
    assert side == 79 and corners


def test_a_later_capture_without_an_accepted_registration_gives_no_view():
    """A capture whose registration was rejected (or is missing) would put the wrong ground under its image: the
    map's segments are not classified from it."""
    from types import SimpleNamespace

    from pipeline.soil_classes import capture_in_world
    cap = SimpleNamespace(index=1, t=10.0, points=np.zeros((5, 3)))
    def boom(index):
        raise AssertionError("a rejected alignment was used")
    state = SimpleNamespace(captures=SimpleNamespace(digs=[cap]), registration={1: SimpleNamespace(accepted=False)},
                            capture_to_world=boom, recording="missing.mcap")
    assert capture_in_world(state, 1) is None
    state.registration = {}
    assert capture_in_world(state, 1) is None
    state.registration = None
    assert capture_in_world(state, 1) is None
