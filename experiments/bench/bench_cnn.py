"""Soil-CNN inference time per 224 x 224 image on the CPU (target <= 20 ms), printed not asserted.

    python experiments/bench/bench_cnn.py [--weights F] [--n 200] [--threads 2]

One image at a time, as `extwin classify` and the pipeline stage run it: Pillow's resize to the model's input
size, normalisation and the forward pass; then the same images in batches of 32.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from perception.soil_cnn import SoilClassifier  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    clf = SoilClassifier.load(a.weights)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(a.n)]
    for im in imgs[:10]:   # warm-up
        clf.probabilities([im])
    t = []
    for im in imgs:
        t0 = time.perf_counter()
        clf.probabilities([im])
        t.append(time.perf_counter() - t0)
    t = np.array(t) * 1000
    t0 = time.perf_counter()
    clf.probabilities(imgs, batch=32)
    tb = (time.perf_counter() - t0) * 1000 / len(imgs)
    print(f"soil CNN ({len(clf.classes)} classes, input {clf.input_size} px, {a.threads} threads): 224x224 image "
          f"one at a time median {np.median(t):.2f} ms, p95 {np.percentile(t, 95):.2f} ms (target <= 20 ms); "
          f"batched {tb:.2f} ms per image")
    return 0


if __name__ == "__main__":
    sys.exit(main())
