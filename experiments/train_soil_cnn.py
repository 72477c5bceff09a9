"""Train the shipped soil CNN on twin-rendered ground patches and measure it against a colour baseline.

    python experiments/train_soil_cnn.py [--data DIR] [--classes 6|3] [--out models/soil_cnn.pt] [--epochs N]

Renders the dataset first if DIR lacks it (experiments/soil_dataset.py: 150 terrain seeds x 6 views per class,
64 px, split 70/20/10 by seed), trains on train/ (seeded, CPU, 2 threads), and reports on val/ and on the
held-out test/ split (unseen terrain seeds and lighting): the CNN's accuracy and the mean-colour
nearest-centroid baseline's, each with its 95 % Wilson interval, and the CNN's margin over the baseline with
a 95 % interval of the paired difference. Writes the weights and, beside them, <out>.json (classes, input
size, the held-out accuracy and confusion matrix, the baseline, the training time).
The six-class model is models/soil_cnn.pt; the paper's three classes models/soil_cnn.3class.pt.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from experiments import soil_dataset as ds  # noqa: E402
from perception.soil_cnn import (ColourBaseline, TrainConfig, confusion, confusion_text, read_image_folder,  # noqa: E402
                                 save, train, wilson)

SEEDS, VIEWS, SIZE = 150, 6, 64


def evaluate(clf, images, labels) -> dict:
    """Accuracy, Wilson interval, confusion matrix and per-image correctness of a classifier."""
    pred = clf.probabilities(images).argmax(1)
    ok = pred == labels
    return {"accuracy": float(ok.mean()), "ci95": list(wilson(int(ok.sum()), len(ok))), "n": int(len(ok)),
            "confusion": confusion(labels, pred, len(clf.classes)).tolist(), "_ok": ok}


def paired_margin(a_ok: np.ndarray, b_ok: np.ndarray) -> dict:
    """Mean of a_ok - b_ok over the same images with its 95 % normal interval."""
    d = a_ok.astype(float) - b_ok.astype(float)
    se = d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.inf
    return {"difference": float(d.mean()), "ci95": [float(d.mean() - 1.96 * se), float(d.mean() + 1.96 * se)]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=Path("runs/soil_dataset"))
    ap.add_argument("--classes", type=int, choices=(3, 6), default=6)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=TrainConfig.threads,
                    help="torch threads (1 on a machine shared with other jobs: two threads stall when a core is busy)")
    a = ap.parse_args(argv)
    classes = list(ds.CLASSES6 if a.classes == 6 else ds.CLASSES3)
    out = a.out or ROOT / "models" / ("soil_cnn.pt" if a.classes == 6 else "soil_cnn.3class.pt")
    if not all((a.data / s / c).is_dir() for s in ds.SPLITS for c in classes):
        print(f"rendering the dataset into {a.data}")
        ds.write_tree(a.data, ds.CLASSES6, SEEDS, VIEWS, SIZE)
    sets = {s: read_image_folder(a.data / s, classes) for s in ds.SPLITS}
    data = {s: (f.images(SIZE), f.labels) for s, f in sets.items()}
    from tqdm import tqdm
    cfg = TrainConfig(epochs=a.epochs, seed=a.seed, input_size=SIZE, threads=a.threads)
    bar = tqdm(desc=f"training {a.classes}-class", unit="batch")

    def progress(step, steps, loss, acc):
        bar.total = steps
        bar.set_postfix(loss=f"{loss:.3f}", acc=f"{acc:.3f}", refresh=False)
        bar.update()

    t0 = time.perf_counter()
    clf = train(*data["train"], classes, cfg, progress=progress)
    train_s = time.perf_counter() - t0
    bar.close()
    val = evaluate(clf, *data["val"])
    test = evaluate(clf, *data["test"])
    base = ColourBaseline.fit(*data["train"], len(classes))
    b_ok = base.predict(data["test"][0]) == data["test"][1]
    baseline = {"accuracy": float(b_ok.mean()), "ci95": list(wilson(int(b_ok.sum()), len(b_ok))),
                "confusion": confusion(data["test"][1], base.predict(data["test"][0]), len(classes)).tolist()}
    margin = paired_margin(test["_ok"], b_ok)
    info = {"classes": classes, "input_size": SIZE,
            "heldout": {k: v for k, v in test.items() if k != "_ok"},
            "val": {k: v for k, v in val.items() if k not in ("_ok", "confusion")},
            "colour_baseline": baseline, "margin_over_baseline": margin,
            "training": {"seconds": round(train_s, 1), "epochs": cfg.epochs, "batch": cfg.batch, "lr": cfg.lr,
                         "seed": cfg.seed, "threads": cfg.threads, "images": len(data["train"][1])},
            "dataset": {"generator": "experiments/soil_dataset.py", "seeds_per_class": SEEDS, "views": VIEWS,
                        "size": SIZE, "split": "seed % 10: 0-6 train, 7-8 val, 9 test"}}
    clf.info = info
    save(clf, out)
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(confusion_text(np.array(test["confusion"]), classes))
    lo, hi = test["ci95"]
    print(f"held-out CNN {test['accuracy']:.4f} [{lo:.4f}, {hi:.4f}] (n {test['n']}); "
          f"val {val['accuracy']:.4f}; colour baseline {baseline['accuracy']:.4f} "
          f"[{baseline['ci95'][0]:.4f}, {baseline['ci95'][1]:.4f}]; margin {margin['difference']:+.4f} "
          f"[{margin['ci95'][0]:+.4f}, {margin['ci95'][1]:+.4f}]; trained in {train_s:.0f} s")
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
