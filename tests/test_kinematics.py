"""perception.kinematics against MuJoCo's linkage, round trips, and the parameter tables."""
from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

from perception.contract import CYLINDERS, TIP_NOISE_FREE_M
from perception.kinematics import Linkage
from sim.excavator import Excavator, build_model

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="module")
def lk():
    return Linkage.default()


@pytest.fixture(scope="module")
def ex():
    return Excavator(build_model(20, 20, -1.0, -1.0, 0.1, -2.4, 4.5))


def stroke_grid(lk, n=9):
    g = [np.linspace(0.0, m, n) for m in lk.stroke_max]
    return np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)


def test_tip_and_strokes_match_mujoco_over_the_workspace(lk, ex):
    s = stroke_grid(lk, 7)
    q = lk.joint_angles(s)
    assert np.all(np.isfinite(q))
    swing = np.linspace(-2.0, 2.0, len(q))
    tip_err, stroke_err = 0.0, 0.0
    for qi, si, sw in zip(q, s, swing):
        ex.set_pose(sw, qi)
        tip_err = max(tip_err, np.abs(ex.tip() - lk.tip_world(qi, sw)[0]).max())
        stroke_err = max(stroke_err, np.abs(ex.cylinder_lengths() - lk.l0 - si).max())
        # the bucket four-bar must actually be closed in the MuJoCo model
        d = ex.data
        gap = d.site_xpos[ex.model.site("bucket_link_Q").id] - d.site_xpos[ex.model.site("bucket_Q").id]
        assert np.linalg.norm(gap) < 1e-9
    # the README states agreement with MuJoCo's sites to better than 1e-12 m
    assert tip_err <= 1e-12
    assert stroke_err <= 1e-12


def test_tip_from_strokes_under_physics(lk, ex):
    """With the loop closed by the equality constraint and the servos holding under gravity."""
    rng = np.random.default_rng(3)
    for s in rng.uniform(0.05, 0.95, (6, 3)) * lk.stroke_max:
        q = lk.joint_angles(s[None])[0]
        ex.set_pose(0.3, q)
        ex.data.ctrl[1:] = ex.cylinder_lengths()
        mujoco.mj_step(ex.model, ex.data, nstep=300)
        measured = ex.cylinder_lengths() - lk.l0
        est = lk.tip_world(lk.joint_angles(measured[None]), ex.swing())[0]
        assert np.linalg.norm(est - ex.tip()) <= TIP_NOISE_FREE_M


def test_round_trips(lk):
    s = stroke_grid(lk, 11)
    assert np.abs(lk.strokes(lk.joint_angles(s)) - s).max() <= 1e-9
    q = lk.joint_angles(s)
    assert np.abs(lk.joint_angles(lk.strokes(q)) - q).max() <= 1e-9
    phi = q.sum(axis=1)
    assert np.abs(lk.angles_from_tip(lk.tip(q), phi) - q).max() <= 1e-9


def test_stroke_ends_are_the_joint_limits(lk):
    ends = lk.joint_angles(np.stack([np.zeros(3), lk.stroke_max]))
    lo, hi = np.degrees(ends.min(0)), np.degrees(ends.max(0))
    assert np.allclose(lo, np.degrees(lk.limits[:, 0]), atol=0.05)
    assert np.allclose(hi, np.degrees(lk.limits[:, 1]), atol=0.05)


def test_extension_raises_boom_crowds_arm_curls_bucket(lk):
    base = lk.joint_angles(np.array([[0.1, 0.1, 0.1]]))[0]
    for k in range(3):
        s = np.array([[0.1, 0.1, 0.1]])
        s[0, k] += 0.01
        d = lk.joint_angles(s)[0] - base
        assert d[k] > 0 if k == 0 else d[k] < 0


def test_closed_form_constants_match_kinematics_md(lk):
    assert np.degrees(lk.C_B) == pytest.approx(-104.0, abs=1e-3)
    assert np.degrees(lk.C_A) == pytest.approx(11.5, abs=1e-3)
    assert np.degrees(lk.lam) == pytest.approx(165.0, abs=1e-3)
    assert np.degrees(lk.alpha_k) == pytest.approx(87.0, abs=1e-3)


def test_bad_shape_is_a_clear_error(lk):
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        lk.joint_angles(np.zeros((4, 2)))


def test_mjcf_sites_are_the_machine_table(ex):
    from models import MACHINE_YAML
    m = yaml.safe_load(MACHINE_YAML.read_text())
    for body, pins in m["pins"].items():
        for name, (x, y) in pins.items():
            assert np.allclose(ex.model.site(f"{body}_{name}").pos, [x, 0.0, y], atol=1e-9)


@pytest.mark.skipif(not (SHARED / "kinematics-params.yaml").exists(), reason="no ../shared")
def test_machine_table_is_the_shared_kinematics():
    from models import MACHINE_YAML
    mine = yaml.safe_load(MACHINE_YAML.read_text())
    ref = yaml.safe_load((SHARED / "kinematics-params.yaml").read_text())
    for body in ("base", "boom", "arm", "side_link", "bucket_link", "bucket"):
        for name, xy in ref[body].items():
            assert mine["pins"][body][name] == xy
    for c in CYLINDERS:
        for k in ("from", "to", "l0", "stroke_max"):
            assert mine["cylinders"][c][k] == ref["cylinders"][c][k]


def test_generated_model_files_are_current(tmp_path, monkeypatch):
    import importlib.util
    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("build_models", root / "experiments/tools/build_models.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    from models import MACHINE_YAML, MODELS_DIR
    m = yaml.safe_load(MACHINE_YAML.read_text())
    assert mod.mjcf(m) == (MODELS_DIR / "excavator.xml").read_text()
    v, f = mod.bucket_mesh(np.asarray(m["bucket_profile"]), m["link_lengths"]["bucket_width"])
    mod.write_stl(tmp_path / "b.stl", v, f)
    assert (tmp_path / "b.stl").read_bytes() == (MODELS_DIR / "meshes" / "bucket.stl").read_bytes()


def test_bucket_mesh_is_open_and_closes_to_its_struck_capacity():
    import trimesh
    from models import BUCKET_STL
    from perception.bucket import Bucket
    b = Bucket.load()
    mesh = trimesh.load(BUCKET_STL, force="mesh")
    assert not mesh.is_watertight  # open top
    assert mesh.extents[1] == pytest.approx(0.381, abs=1e-6)
    # close it with the strike plane: the mesh's boundary loop lies in it
    cap = trimesh.Trimesh(*_strike_cap(mesh))
    closed = trimesh.util.concatenate([mesh, cap])
    closed.merge_vertices()
    assert closed.is_watertight
    # three ways: trimesh's volume of the closed solid, the shoelace area of the profile x width, Bucket's
    x, z = b.profile[:, 0], b.profile[:, 1]
    shoelace = abs(0.5 * (np.dot(x, np.roll(z, -1)) - np.dot(z, np.roll(x, -1)))) * b.width
    assert abs(closed.volume) == pytest.approx(shoelace, rel=1e-6)  # the STL stores float32
    assert b.struck_m3 == pytest.approx(shoelace, rel=1e-6)


def test_heaped_capacity_is_a_1_to_1_heap_over_the_opening():
    from perception.bucket import Bucket
    b = Bucket.load()
    length = float(np.linalg.norm(b.profile[-1] - b.profile[0]))
    # numerically: over the opening, the heap is as high as the distance to the nearest edge
    n = 801
    u, v = np.meshgrid((np.arange(n) + 0.5) / n * length, (np.arange(n) + 0.5) / n * b.width)
    height = np.minimum.reduce([u, length - u, v, b.width - v])
    heap = height.sum() * (length / n) * (b.width / n)
    assert b.heaped_m3 - b.struck_m3 == pytest.approx(heap, rel=1e-4)
    from perception.machine import Machine
    m = Machine.load()  # the edge runs through the tip pin T, over the machine file's half width
    hw = m.cutting_edge_half_width
    assert np.allclose(b.cutting_edge[:, [0, 2]], m.pin("bucket", "T"))
    assert np.allclose(np.sort(b.cutting_edge[:, 1]), [-hw, hw])


def _strike_cap(mesh):
    import trimesh
    edges = mesh.edges_sorted
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    ids = np.unique(boundary)
    pts = mesh.vertices[ids]
    assert np.allclose(pts[:, 2], 0.0, atol=1e-9)  # the strike plane is the chord z = 0
    hull = trimesh.convex.convex_hull(np.vstack([pts, pts + [0, 0, -1e-3]]))
    top = hull.vertices[:, 2] > -5e-4
    faces = [f for f in hull.faces if top[f].all()]
    return hull.vertices, np.asarray(faces)


def test_a_cad_mesh_of_another_bucket_is_refused(tmp_path):
    import trimesh
    from models import BUCKET_STL
    from perception.bucket import Bucket
    mesh = trimesh.load(BUCKET_STL, force="mesh")
    mesh.apply_scale(1.2)  # 73 % more volume than the machine file's profile
    path = tmp_path / "other.stl"
    mesh.export(path)
    with pytest.raises(ValueError, match="not the same bucket") as e:
        Bucket.load(mesh_path=path)
    assert str(path) in str(e.value)
    (tmp_path / "junk.stl").write_text("not a mesh")
    with pytest.raises(ValueError, match="junk.stl"):
        Bucket.load(mesh_path=tmp_path / "junk.stl")
