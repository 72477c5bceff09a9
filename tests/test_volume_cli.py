"""`extwin volume` on PLY, PCD, XYZ and LAS clouds with known volumes, and its bad-input errors."""
import json

import numpy as np
import pytest

from pipeline.cli import main


def surface(rng, fn, n=200_000, half=1.5, noise=0.003):
    xy = rng.uniform(-half, half, (n, 2))
    return np.column_stack([xy, fn(xy[:, 0], xy[:, 1]) + rng.normal(0, noise, n)])


def write(path, pts):
    ext = path.suffix
    if ext == ".xyz":
        np.savetxt(path, pts, fmt="%.6f")
    elif ext == ".las":
        import laspy
        h = laspy.LasHeader(point_format=3, version="1.2")
        h.scales = [0.0001] * 3
        h.offsets = pts.min(axis=0)
        las = laspy.LasData(h)
        las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
        las.write(path)
    else:
        import open3d as o3d
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        o3d.io.write_point_cloud(str(path), pc)
    return path


PIT = lambda x, y: np.where((np.abs(x) < 0.5) & (np.abs(y) < 0.4), -0.3, 0.0)  # 0.24 m3
FLAT = lambda x, y: np.zeros_like(x)


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz", ".las"])
def test_box_pit_in_every_format(tmp_path, capsys, ext):
    rng = np.random.default_rng(1)
    ref = write(tmp_path / f"ref{ext}", surface(rng, FLAT))
    cur = write(tmp_path / f"cur{ext}", surface(rng, PIT))
    assert main(["volume", str(ref), str(cur), "--cell", "0.05", "--roi", "-1,1,-1,1", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["net_m3"] == pytest.approx(0.24, rel=0.01)
    assert r["cut_m3"] >= r["net_m3"] and r["coverage"] == 1.0
    assert r["points"] == [200_000, 200_000]


def test_plain_output_and_fill(tmp_path, capsys):
    rng = np.random.default_rng(2)
    ref = write(tmp_path / "r.xyz", surface(rng, FLAT, n=20_000))
    cur = write(tmp_path / "c.xyz", surface(rng, PIT, n=20_000))
    assert main(["volume", str(ref), str(cur), "--cell", "0.05", "--fill"]) == 0
    out = capsys.readouterr().out
    assert "cut" in out and "net " in out and "beyond 1.96 sigma" in out
    filled = int(out.split(" filled)")[0].rsplit(" ", 1)[1])
    assert filled > 0  # 20 k points on 3.6 k cells of 5 cm leave a few holes, filled and said so
    net = float(out.split("net ")[1].split()[0])
    assert net == pytest.approx(0.24, rel=0.03)


@pytest.mark.parametrize("case", ["missing", "empty", "nan", "outside", "format", "roi"])
def test_bad_input_is_one_line_and_non_zero(tmp_path, capsys, case):
    rng = np.random.default_rng(3)
    good = write(tmp_path / "good.xyz", surface(rng, FLAT, n=1000))
    other = tmp_path / "other.xyz"
    args = ["volume", str(good), str(other)]
    if case == "missing":
        pass
    elif case == "empty":
        other.write_text("")
    elif case == "nan":
        p = surface(rng, FLAT, n=100)
        p[5, 2] = np.nan
        np.savetxt(other, p)
    elif case == "outside":
        write(other, surface(rng, FLAT, n=100) + [50.0, 50.0, 0.0])
        args += ["--roi=-1,1,-1,1"]
    elif case == "format":
        other = tmp_path / "other.obj"
        other.write_text("v 0 0 0\n")
        args = ["volume", str(good), str(other)]
    elif case == "roi":
        write(other, surface(rng, FLAT, n=100))
        args += ["--roi", "1,0,2"]
    before = other.read_bytes() if other.exists() else None
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error:")
    assert (other.name in err) or ("--roi" in err)
    assert (other.read_bytes() if other.exists() else None) == before
