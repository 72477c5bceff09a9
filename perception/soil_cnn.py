"""Soil class from an image: an inception-style CNN in plain torch (paper §5.4), trained and run on the CPU.

The paper fine-tuned an ImageNet GoogLeNet; no pretrained weights are downloaded here and torchvision does not
import beside the pinned torch, so `SoilNet` is GoogLeNet's design scaled to small ground patches: a strided
convolution stem, Inception blocks (1x1 | 1x1->3x3 | 1x1->3x3->3x3, GoogLeNet's 5x5 branch as two 3x3 |
3x3 max-pool->1x1, every convolution with batch norm and ReLU), max-pool reductions, global average pooling,
dropout and one linear classifier. Any image is resized to the model's input size (`input_size`, px) first.

    clf = SoilClassifier.load("models/soil_cnn.pt")         # or SoilClassifier.load(None): the shipped model
    name, conf = clf.predict(rgb_uint8_image)[0]
    probs = clf.probabilities([img1, img2])                 # (N, classes)
    model = train(images, labels, classes, TrainConfig())   # deterministic (seeded) CPU training
    save(model, "weights.pt")

A weights file is a torch checkpoint {"format", "classes", "input_size", "arch", "state_dict"}; a bare state
dict (e.g. GoogLeNet-style weights converted elsewhere) can initialise a network for transfer learning
(`load_state`). A corrupt file, a layer of another shape or a missing layer is a `SoilCnnError` of one line.
`read_image_folder(root)` reads an ImageFolder-style tree (one folder per class) of photographs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

FORMAT = "extwin-soil-cnn-1"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm")
MEAN, STD = 0.45, 0.25   # input normalisation of 0..1 RGB
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "models" / "soil_cnn.pt"


class SoilCnnError(ValueError):
    """A bad weights file, image or training folder: one line naming the file."""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class ConvBN(nn.Sequential):
    """Convolution, batch norm, ReLU (GoogLeNet's BasicConv2d)."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1):
        super().__init__(nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class Inception(nn.Module):
    """GoogLeNet's Inception block: four branches concatenated along the channels."""

    def __init__(self, cin: int, c1: int, c3r: int, c3: int, c5r: int, c5: int, cp: int):
        super().__init__()
        self.b1 = ConvBN(cin, c1, 1)
        self.b2 = nn.Sequential(ConvBN(cin, c3r, 1), ConvBN(c3r, c3, 3))
        self.b3 = nn.Sequential(ConvBN(cin, c5r, 1), ConvBN(c5r, c5, 3), ConvBN(c5, c5, 3))
        self.b4 = nn.Sequential(nn.MaxPool2d(3, 1, 1), ConvBN(cin, cp, 1))
        self.cout = c1 + c3 + c5 + cp

    def forward(self, x):
        return torch.cat([self.b1(x), self.b2(x), self.b3(x), self.b4(x)], 1)


@dataclass(frozen=True)
class Arch:
    """Width of the network: stem channels and each Inception block's branch widths (GoogLeNet's / ~6)."""
    stem: tuple[int, int] = (24, 48)
    blocks: tuple[tuple[int, ...], ...] = ((16, 24, 32, 4, 8, 8), (24, 32, 48, 8, 16, 16), "pool",
                                           (48, 32, 64, 8, 16, 16), (48, 40, 64, 8, 16, 16))
    dropout: float = 0.2

    def as_dict(self) -> dict:
        return {"stem": list(self.stem), "blocks": [b if isinstance(b, str) else list(b) for b in self.blocks],
                "dropout": self.dropout}

    @classmethod
    def from_dict(cls, d: dict) -> "Arch":
        return cls(tuple(d["stem"]), tuple(b if isinstance(b, str) else tuple(b) for b in d["blocks"]),
                   float(d["dropout"]))


class SoilNet(nn.Module):
    """Inception-style classifier of RGB ground patches; any input size (global average pooling)."""

    def __init__(self, n_classes: int, arch: Arch = Arch()):
        super().__init__()
        self.arch = arch
        s0, s1 = arch.stem
        layers: list[nn.Module] = [ConvBN(3, s0, 3, 2), ConvBN(s0, s1, 3), nn.MaxPool2d(3, 2, 1)]
        c = s1
        for b in arch.blocks:
            if b == "pool":
                layers.append(nn.MaxPool2d(3, 2, 1))
            else:
                blk = Inception(c, *b)
                layers.append(blk)
                c = blk.cout
        self.features = nn.Sequential(*layers)
        self.dropout = nn.Dropout(arch.dropout)
        self.fc = nn.Linear(c, n_classes)

    def forward(self, x):
        x = self.features(x)
        return self.fc(self.dropout(torch.flatten(F.adaptive_avg_pool2d(x, 1), 1)))


# ---------------------------------------------------------------------------------------------- images


def to_input(images: Sequence[np.ndarray], size: int) -> torch.Tensor:
    """(N, 3, size, size) float tensor of RGB uint8 images (any size; resized with Pillow's antialiasing)."""
    from PIL import Image
    out = np.empty((len(images), size, size, 3), np.uint8)
    for k, im in enumerate(images):
        a = np.asarray(im)
        if a.ndim == 2:
            a = np.repeat(a[..., None], 3, 2)
        a = a[..., :3]
        if a.shape[:2] != (size, size):
            a = np.asarray(Image.fromarray(np.ascontiguousarray(a, np.uint8)).resize((size, size), Image.BILINEAR))
        out[k] = a
    t = torch.from_numpy(out).permute(0, 3, 1, 2).float().div_(255.0)
    return (t - MEAN) / STD


def read_image(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file, or a one-line SoilCnnError."""
    from PIL import Image, UnidentifiedImageError
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise SoilCnnError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise SoilCnnError(f"{path}: is a folder, not an image") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        kind = "not an image" if isinstance(exc, UnidentifiedImageError) else f"unreadable image ({_one_line(exc)})"
        raise SoilCnnError(f"{path}: {kind}") from None


@dataclass
class ImageFolder:
    """An ImageFolder-style tree: classes are the sorted sub-folder names, files sorted within each."""
    root: Path
    classes: list[str]
    paths: list[Path]
    labels: np.ndarray

    def images(self, size: int | None = None) -> list[np.ndarray]:
        from PIL import Image
        out = []
        for p in self.paths:
            a = read_image(p)
            if size is not None and a.shape[:2] != (size, size):
                a = np.asarray(Image.fromarray(a).resize((size, size), Image.BILINEAR))
            out.append(a)
        return out


def read_image_folder(root: str | Path, classes: Sequence[str] | None = None) -> ImageFolder:
    """The class folders of root (or the given classes, in that order) and their image files.

    A missing root, no class folder, or a class folder without images is a one-line SoilCnnError."""
    root = Path(root)
    if not root.is_dir():
        raise SoilCnnError(f"{root}: no such folder")
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    names = list(classes) if classes is not None else found
    if not names:
        raise SoilCnnError(f"{root}: no class folders (expected {root}/<class>/<image files>)")
    paths, labels = [], []
    for k, name in enumerate(names):
        d = root / name
        files = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES) \
            if d.is_dir() else []
        if not files:
            raise SoilCnnError(f"{d}: no image files ({', '.join(IMAGE_SUFFIXES)})")
        paths += files
        labels += [k] * len(files)
    return ImageFolder(root, names, paths, np.array(labels, int))


# --------------------------------------------------------------------------------------------- weights


def load_state(net: nn.Module, state: dict, where: str, skip_head: bool = False) -> None:
    """Copy a state dict into net; another shape or a missing layer is a one-line SoilCnnError.

    skip_head: transfer learning; the classifier (fc.*) keeps its fresh weights if its class count differs,
    and layers net lacks (e.g. GoogLeNet's auxiliary heads) are ignored."""
    own = net.state_dict()
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise SoilCnnError(f"{where}: entry '{k}' is not a tensor")
        if k not in own:
            if skip_head:
                continue
            raise SoilCnnError(f"{where}: layer '{k}' is not in the network")
        if tuple(v.shape) != tuple(own[k].shape):
            if skip_head and k.startswith("fc."):
                continue
            raise SoilCnnError(f"{where}: layer '{k}' has shape {list(v.shape)}, the network expects "
                               f"{list(own[k].shape)}")
    missing = [k for k in own if k not in state]
    if missing and not skip_head:
        raise SoilCnnError(f"{where}: {len(missing)} layers missing, first '{missing[0]}'")
    keep = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    own.update(keep)
    net.load_state_dict(own)


def read_weights(path: str | Path) -> dict:
    """The checkpoint dict of a weights file (torch's safe loader: tensors and plain data only)."""
    path = Path(path)
    if not path.is_file():
        raise SoilCnnError(f"{path}: no such weights file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds (pickle, zip, EOF, runtime) for a damaged file
        raise SoilCnnError(f"{path}: not a readable weights file ({_one_line(exc)})") from None
    if not isinstance(ck, dict):
        raise SoilCnnError(f"{path}: expected a checkpoint or state dict, got {type(ck).__name__}")
    return ck


@dataclass
class SoilClassifier:
    """A trained network with its class names and input size; CPU inference."""
    net: SoilNet
    classes: list[str]
    input_size: int
    info: dict = field(default_factory=dict)

    @classmethod
    def load(cls, path: str | Path | None = None, expect_classes: Sequence[str] | None = None) -> "SoilClassifier":
        """A weights file written by `save` (default: the shipped models/soil_cnn.pt)."""
        path = Path(path) if path is not None else DEFAULT_WEIGHTS
        ck = read_weights(path)
        if ck.get("format") != FORMAT:
            raise SoilCnnError(f"{path}: not a soil-CNN checkpoint (format {ck.get('format')!r}, expected "
                               f"{FORMAT!r}); a bare state dict initialises training (--train ... --weights)")
        try:
            classes, size, arch = list(ck["classes"]), int(ck["input_size"]), Arch.from_dict(ck["arch"])
            net = SoilNet(len(classes), arch)
        except Exception as exc:
            raise SoilCnnError(f"{path}: bad checkpoint header ({_one_line(exc)})") from None
        if expect_classes is not None and list(expect_classes) != classes:
            raise SoilCnnError(f"{path}: classes {classes}, expected {list(expect_classes)}")
        load_state(net, ck["state_dict"], str(path))
        net.eval()
        return cls(net, classes, size, dict(ck.get("info", {})))

    @torch.no_grad()
    def probabilities(self, images: Sequence[np.ndarray], batch: int = 64) -> np.ndarray:
        """(N, classes) softmax probabilities of RGB uint8 images."""
        self.net.eval()
        out = [F.softmax(self.net(to_input(images[k:k + batch], self.input_size)), 1).numpy()
               for k in range(0, len(images), batch)]
        return np.concatenate(out) if out else np.zeros((0, len(self.classes)))

    def predict(self, images: Sequence[np.ndarray]) -> list[tuple[str, float]]:
        """(class name, confidence) per image."""
        p = self.probabilities(images)
        return [(self.classes[int(k)], float(r[k])) for r, k in zip(p, p.argmax(1))]


def save(clf: SoilClassifier, path: str | Path) -> Path:
    """Write a weights file (half precision would save space; float32 keeps accuracy exactly reproducible)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arch = clf.net.arch
    torch.save({"format": FORMAT, "classes": list(clf.classes), "input_size": int(clf.input_size),
                "arch": arch.as_dict(), "state_dict": clf.net.state_dict(), "info": clf.info}, path)
    return path


# -------------------------------------------------------------------------------------------- training


@dataclass
class TrainConfig:
    """Deterministic CPU training: AdamW, one-cycle learning rate, flips and quarter turns as augmentation."""
    epochs: int = 14
    batch: int = 64
    lr: float = 4e-3
    weight_decay: float = 1e-4
    seed: int = 0
    input_size: int = 64
    threads: int = 2
    arch: Arch = Arch()


def _augment(x: torch.Tensor, g: torch.Generator) -> torch.Tensor:
    """Random flips and quarter turns per batch (the ground has no up), drawn from g."""
    k = int(torch.randint(0, 4, (1,), generator=g))
    x = torch.rot90(x, k, (2, 3))
    if int(torch.randint(0, 2, (1,), generator=g)):
        x = torch.flip(x, (3,))
    return x


def train(images: Sequence[np.ndarray], labels: np.ndarray, classes: Sequence[str], cfg: TrainConfig = TrainConfig(),
          init: dict | None = None, init_where: str = "", progress: Callable[[int, int, float, float], None] | None = None,
          ) -> SoilClassifier:
    """Train a SoilNet on RGB uint8 images (any size, resized to cfg.input_size), seeded and deterministic.

    init: a state dict to start from (transfer learning); progress(step, steps, loss, accuracy) per batch."""
    labels = np.asarray(labels, int)
    if len(images) == 0:
        raise SoilCnnError("no training images")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    torch.use_deterministic_algorithms(True)
    net = SoilNet(len(classes), cfg.arch)
    if init is not None:
        load_state(net, init, init_where, skip_head=True)
    x_all = to_input(images, cfg.input_size)
    y_all = torch.from_numpy(labels)
    n = len(x_all)
    steps_per_epoch = max(math.ceil(n / cfg.batch), 1)
    steps = cfg.epochs * steps_per_epoch
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps, pct_start=0.2)
    g = torch.Generator().manual_seed(cfg.seed)
    step, run_loss, run_acc = 0, None, None
    for _ in range(cfg.epochs):
        net.train()
        order = torch.randperm(n, generator=g)
        for b in range(steps_per_epoch):
            idx = order[b * cfg.batch:(b + 1) * cfg.batch]
            if len(idx) < 2:   # batch norm needs two samples
                continue
            x, y = _augment(x_all[idx], g), y_all[idx]
            out = net(x)
            loss = F.cross_entropy(out, y, label_smoothing=0.05)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            acc = float((out.argmax(1) == y).float().mean())
            lv = float(loss.detach())
            run_loss = lv if run_loss is None else 0.9 * run_loss + 0.1 * lv
            run_acc = acc if run_acc is None else 0.9 * run_acc + 0.1 * acc
            if progress is not None:
                progress(step, steps, run_loss, run_acc)
    net.eval()
    return SoilClassifier(net, list(classes), cfg.input_size)


def confusion(truth: np.ndarray, pred: np.ndarray, n: int) -> np.ndarray:
    """(n, n) counts: row = true class, column = predicted."""
    m = np.zeros((n, n), int)
    np.add.at(m, (np.asarray(truth, int), np.asarray(pred, int)), 1)
    return m


def confusion_text(m: np.ndarray, classes: Sequence[str]) -> str:
    """A confusion matrix as a plain-text table (rows true, columns predicted) with per-class recall."""
    w = max(max(len(c) for c in classes), 16)
    corner = "true \\ predicted"
    head = f"{corner:<{w}} " + " ".join(f"{c[:10]:>10}" for c in classes) + f" {'recall':>7}"
    rows = [head]
    for k, c in enumerate(classes):
        tot = m[k].sum()
        rec = f"{m[k, k] / tot:7.3f}" if tot else f"{'-':>7}"
        rows.append(f"{c:<{w}} " + " ".join(f"{v:>10d}" for v in m[k]) + f" {rec}")
    acc = np.trace(m) / max(m.sum(), 1)
    rows.append(f"accuracy {acc:.4f} ({np.trace(m)}/{m.sum()})")
    return "\n".join(rows)


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion k/n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (c - h, c + h)


def mean_colour(images: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 3) mean RGB 0..1 of each image: the feature of the colour baseline."""
    return np.stack([np.asarray(im, float)[..., :3].reshape(-1, 3).mean(0) / 255.0 for im in images])


@dataclass
class ColourBaseline:
    """Nearest-centroid classifier on the mean RGB of an image."""
    centroids: np.ndarray   # (classes, 3)

    @classmethod
    def fit(cls, images, labels, n: int) -> "ColourBaseline":
        f, y = mean_colour(images), np.asarray(labels, int)
        return cls(np.stack([f[y == k].mean(0) for k in range(n)]))

    def predict(self, images) -> np.ndarray:
        f = mean_colour(images)
        return ((f[:, None, :] - self.centroids[None]) ** 2).sum(-1).argmin(1)
