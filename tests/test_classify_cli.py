"""extwin classify: images to classes (text and JSON), training on class folders, and bad input (one line, exit 2)."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments import soil_dataset as ds  # noqa: E402
from pipeline.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("imgs")
    out = []
    for name in ("sand", "soil"):
        for k, img in enumerate(ds.render_views(name, 9, 2)):   # seed 9: a test-split terrain
            p = d / f"{name}_{k}.png"
            Image.fromarray(img).resize((224, 224), Image.BILINEAR).save(p)
            out.append((p, name))
    return out


def _one_line_error(capsys, code, rc=2):
    err = capsys.readouterr().err.strip()
    assert code == rc and len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_classify_prints_class_and_confidence(images, capsys):
    assert main(["classify", *[str(p) for p, _ in images], "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["image"] for r in rows] == [str(p) for p, _ in images]
    assert all(0 < r["confidence"] <= 1 and abs(sum(r["probabilities"].values()) - 1) < 1e-5 for r in rows)
    assert sum(r["class"] == name for r, (_, name) in zip(rows, images)) >= len(images) - 1
    assert main(["classify", str(images[0][0])]) == 0
    line = capsys.readouterr().out.strip()
    assert line.split()[0] == str(images[0][0]) and float(line.split()[-1]) > 0


def test_classify_bad_input(images, tmp_path, capsys):
    txt = tmp_path / "notes.png"
    txt.write_text("not an image")
    assert "not an image" in _one_line_error(capsys, main(["classify", str(images[0][0]), str(txt)]))
    _one_line_error(capsys, main(["classify", str(tmp_path / "missing.png")]))
    bad = tmp_path / "bad.pt"
    bad.write_bytes((ROOT / "models" / "soil_cnn.pt").read_bytes()[:1000])
    assert "bad.pt" in _one_line_error(capsys, main(["classify", str(images[0][0]), "--weights", str(bad)]))
    import torch
    ck = torch.load(ROOT / "models" / "soil_cnn.pt", weights_only=True)
    ck["state_dict"]["fc.weight"] = ck["state_dict"]["fc.weight"][:, :5].clone()
    torch.save(ck, tmp_path / "shape.pt")
    assert "shape" in _one_line_error(capsys, main(["classify", str(images[0][0]), "--weights",
                                                    str(tmp_path / "shape.pt")]))
    _one_line_error(capsys, main(["classify"]))
    _one_line_error(capsys, main(["classify", "--train", str(tmp_path)]))   # no --out
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no class folders" in _one_line_error(capsys, main(["classify", "--train", str(empty), "--out",
                                                               str(tmp_path / "w.pt")]))
    (empty / "sand").mkdir()
    assert "no image files" in _one_line_error(capsys, main(["classify", "--train", str(empty), "--out",
                                                             str(tmp_path / "w.pt")]))
    assert not (tmp_path / "w.pt").exists()
    with pytest.raises(SystemExit) as e:   # a usage error: argparse's one line
        main(["classify", "--train", str(empty), "--out", "w.pt", "--epochs", "0"])
    _one_line_error(capsys, e.value.code)


def test_classify_train_on_class_folders(tmp_path, capsys):
    root = tmp_path / "photos"
    for name in ("sand", "soil"):
        (root / name).mkdir(parents=True)
        for s in range(3):
            for k, img in enumerate(ds.render_views(name, s, 2)):
                Image.fromarray(img).save(root / name / f"{s}_{k}.png")
    w = tmp_path / "mine.pt"
    assert main(["classify", "--train", str(root), "--out", str(w), "--epochs", "2"]) == 0
    cap = capsys.readouterr()
    assert "confusion matrix" in cap.out and "accuracy" in cap.out and "recall" in cap.out
    assert "loss=" in cap.err and "acc=" in cap.err   # the progress bar
    assert w.is_file()
    img = next((root / "sand").iterdir())
    assert main(["classify", str(img), "--weights", str(w), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)[0]["class"] in ("sand", "soil")
