"""`extwin bucket` on synthetic bucket scans (the CAD mesh and a known load, ray cast from the bucket camera's
two holds as in test_bucket_volume) written as PLY, PCD, XYZ and LAS, and its bad-input errors.

Exit codes: 0 with a volume, or with volume null and a note (registration rejected, bucket partly out of
view); 2 with one line on stderr for bad input (a missing or unreadable file, NaNs, a malformed --init or
mesh) and for a scan with no bucket where the guess puts it."""
import json

import numpy as np
import pytest

from perception.bucket import Bucket
from perception.bucket_volume import bucket_from_mesh, pose_from_xyz_rpy, xyz_rpy_from_pose
from perception.contract import BUCKET_POSE_ROTATION_DEG, BUCKET_POSE_TRANSLATION_M, BUCKET_VOLUME
from pipeline.cli import main
from test_bucket_volume import pose_error, two_hold_scan
from test_volume_cli import write


@pytest.fixture(scope="module")
def bucket():
    return Bucket.load()


@pytest.fixture(scope="module")
def loaded(bucket):
    """A scan of 0.02 m3 in the bucket, in the (kinematic) bucket frame, and its true mesh -> scan pose."""
    return two_hold_scan(bucket, 0.02, np.random.default_rng(17))


def run(capsys, args):
    code = main(args)
    out, err = capsys.readouterr()
    return code, out, err


def check(bucket, r, T_true, v):
    assert r["status"] == "ok" and r["registration"]["accepted"], r["note"]
    assert BUCKET_VOLUME.within(r["volume_m3"], v), (r["volume_m3"], v)
    ang, dt = pose_error(bucket, np.array(r["registration"]["transform"]), T_true)
    assert ang <= BUCKET_POSE_ROTATION_DEG and dt <= BUCKET_POSE_TRANSLATION_M, (ang, dt)
    assert r["sigma_m3"] > 0 and 0 < r["coverage"] <= 1 and 0 < r["registration"]["rmse_m"] < 0.006


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".las"])
def test_every_format(tmp_path, capsys, bucket, loaded, ext):
    pts, T_true = loaded
    f = write(tmp_path / f"scan{ext}", pts)
    code, out, err = run(capsys, ["bucket", str(f), "--json"])
    assert code == 0 and err == ""
    r = json.loads(out)
    check(bucket, r, T_true, 0.02)
    assert r["points"] == len(pts) and r["scan"] == str(f)


def test_field_scan_in_the_cameras_frame_with_init(tmp_path, capsys, bucket):
    """The scan in a frame of its own (a camera 1 m off, turned), the guess off by ~3 cm and ~3 deg."""
    rng = np.random.default_rng(23)
    v = 0.012
    pts_b, T_b = two_hold_scan(bucket, v, rng)
    M = pose_from_xyz_rpy(0.4, -1.1, 0.6, 20.0, -35.0, 110.0)  # scan frame <- the scan's bucket frame
    pts = pts_b @ M[:3, :3].T + M[:3, 3]
    T_true = M @ T_b
    guess = np.array(xyz_rpy_from_pose(T_true)) + [0.02, -0.02, 0.015, 2.0, -2.0, 1.5]
    f = write(tmp_path / "field.ply", pts)
    code, out, err = run(capsys, ["bucket", str(f), "--init=" + ",".join(f"{g:.6f}" for g in guess), "--json"])
    assert code == 0, err
    check(bucket, json.loads(out), T_true, v)


def test_model_option(tmp_path, capsys, bucket, loaded):
    """--model with the project's own STL gives the default's answer; a bigger bucket's mesh, its own volume."""
    from models import BUCKET_STL
    pts, T_true = loaded
    f = write(tmp_path / "scan.ply", pts)
    _, out_default, _ = run(capsys, ["bucket", str(f), "--json"])
    code, out, err = run(capsys, ["bucket", str(f), "--model", str(BUCKET_STL), "--json"])
    assert code == 0, err
    assert json.loads(out)["volume_m3"] == pytest.approx(json.loads(out_default)["volume_m3"], rel=1e-9)

    big = bucket.mesh.copy()
    big.apply_scale(1.25)  # a 0.48 m wide bucket, which the machine file does not describe
    big.export(tmp_path / "big.stl")
    bb = bucket_from_mesh(tmp_path / "big.stl")
    pts, T_true = two_hold_scan(bb, 0.04, np.random.default_rng(29))
    f = write(tmp_path / "big_scan.ply", pts)
    code, out, err = run(capsys, ["bucket", str(f), "--model", str(tmp_path / "big.stl"), "--json"])
    assert code == 0, err
    check(bb, json.loads(out), T_true, 0.04)


def test_plain_output(tmp_path, capsys, loaded):
    f = write(tmp_path / "scan.xyz", loaded[0])
    code, out, err = run(capsys, ["bucket", str(f)])
    assert code == 0 and err == ""
    lines = out.strip().splitlines()
    assert len(lines) == 2 and "m3" in lines[0] and "1 sigma" in lines[0] and "fitness" in lines[1]
    v = float(lines[0].split("bucket ")[1].split()[0])
    assert BUCKET_VOLUME.within(v, 0.02)


def test_partial_view_is_null_with_a_note_and_exit_0(tmp_path, capsys, loaded):
    pts, T_true = loaded
    pb = (pts - T_true[:3, 3]) @ T_true[:3, :3]
    f = write(tmp_path / "half.ply", pts[pb[:, 0] > 0.22])
    code, out, err = run(capsys, ["bucket", str(f), "--json"])
    assert code == 0 and err == ""
    r = json.loads(out)
    assert r["volume_m3"] is None and r["sigma_m3"] is None and r["status"] == "partial"
    assert "out of view" in r["note"]
    code, out, _ = run(capsys, ["bucket", str(f)])
    assert code == 0 and out.startswith("no volume: the bucket is partly out of view")


def test_rejected_registration_is_null_with_a_note_and_exit_0(tmp_path, capsys, bucket):
    """A scan much noisier (2 cm) than --noise says: rejected, not a wrong number."""
    pts, _ = two_hold_scan(bucket, 0.02, np.random.default_rng(31), noise=0.02)
    f = write(tmp_path / "noisy.ply", pts)
    code, out, err = run(capsys, ["bucket", str(f), "--json"])
    assert code == 0 and err == ""
    r = json.loads(out)
    assert r["volume_m3"] is None and r["status"] == "rejected" and not r["registration"]["accepted"]
    assert "rejected" in r["note"]


def one_line_error(code, out, err):
    assert code == 2 and out == "" and err.startswith("error: ") and err.count("\n") == 1, (code, out, err)


@pytest.mark.parametrize("case", ["missing", "empty", "nan", "format", "garbage_ply"])
def test_bad_scan_files(tmp_path, capsys, loaded, case):
    f = tmp_path / "scan.xyz"
    if case == "empty":
        f.write_text("")
    elif case == "nan":
        p = loaded[0][:1000].copy()
        p[7, 1] = np.nan
        np.savetxt(f, p)
    elif case == "format":
        f = tmp_path / "scan.obj"
        f.write_text("v 0 0 0\n")
    elif case == "garbage_ply":
        f = tmp_path / "scan.ply"
        f.write_bytes(b"not a ply\n" * 10)
    code, out, err = run(capsys, ["bucket", str(f)])
    one_line_error(code, out, err)
    assert str(f) in err


@pytest.mark.parametrize("case", ["ground", "far_guess"])
def test_no_bucket_in_view_is_exit_2(tmp_path, capsys, loaded, case):
    rng = np.random.default_rng(5)
    if case == "ground":
        pts = np.column_stack([rng.uniform(-2, 2, 20000), rng.uniform(-2, 2, 20000), rng.normal(0.5, 0.01, 20000)])
        args = []
    else:
        pts = loaded[0]
        args = ["--init=1.0,0,0,0,0,0"]  # the guess puts the bucket a metre from where it is
    f = write(tmp_path / "scan.ply", pts)
    code, out, err = run(capsys, ["bucket", str(f), *args])
    one_line_error(code, out, err)
    assert "no bucket in view" in err and str(f) in err


@pytest.mark.parametrize("init", ["1,2,3", "a,b,c,d,e,f", "0,0,0,0,0,nan", "0,0,0,0,0,inf", "0,0,0,0,0,0,0", ""])
def test_malformed_init(tmp_path, capsys, loaded, init):
    f = write(tmp_path / "scan.ply", loaded[0][:5000])
    code, out, err = run(capsys, ["bucket", str(f), f"--init={init}"])
    one_line_error(code, out, err)
    assert "--init" in err


@pytest.mark.parametrize("case", ["missing", "shifted", "junk"])
def test_bad_model(tmp_path, capsys, bucket, loaded, case):
    m = tmp_path / "mesh.stl"
    if case == "shifted":
        mesh = bucket.mesh.copy()
        mesh.apply_translation([0.0, 0.0, 0.3])
        mesh.export(m)
    elif case == "junk":
        m.write_bytes(b"\x00" * 100)
    f = write(tmp_path / "scan.ply", loaded[0][:5000])
    code, out, err = run(capsys, ["bucket", str(f), "--model", str(m)])
    one_line_error(code, out, err)
    assert str(m) in err


@pytest.mark.parametrize("noise", ["0", "-1", "x", "nan"])
def test_bad_noise_is_a_usage_error(tmp_path, capsys, loaded, noise):
    f = write(tmp_path / "scan.ply", loaded[0][:5000])
    with pytest.raises(SystemExit) as e:
        main(["bucket", str(f), f"--noise={noise}"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
