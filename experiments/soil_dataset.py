"""Ground-patch images of each soil material, rendered with the twin's camera, as an ImageFolder-style tree.

    python experiments/soil_dataset.py OUT [--classes 6|3] [--seeds 150] [--views 6] [--size 64]

writes OUT/{train,val,test}/<material>/<material>_s<seed>_v<view>.png. One terrain seed is one patch of
ground (its own relief and texture); its views differ in camera pose, light, moisture, blur and noise. The
split is by seed (seed % 10: 0-6 train, 7-8 val, 9 test), so test images come from unseen terrain.

Rendering: the patch is a height grid ray-cast by the twin's camera (`sim.sensors.stereo.StereoCamera` on
`sim.scene.terrain_scene`, one ray per pixel); the colour of each hit comes from one of two appearance styles:
- "twin" (TWIN_FRACTION of the views): exactly the twin's `Scene` appearance, the material's colour times
  (1 + texture_contrast * N(0,1)) per 2 cm cell, shaded by `sim.scene.shade` under the twin's sun;
- "field": a richer ground whose structure depends on the material (TEXTURE below: grain, clods, cracks,
  ripples, pebbles, organic specks, and for the mixture a two-phase pattern of sand and soil at a random sand
  fraction), under a random sun (direction, strength, sky light), partial shadows, moisture (darker, less
  contrast), texture scale, white balance and exposure, then defocus blur and sensor noise.
Exposure and white balance make the mean colour a poor cue (the nearest-centroid baseline of
train_soil_cnn.py measures how poor); the materials' colours are those of models/materials.yaml.
The per-material structure of the field style lives here, not in the material table: the twin's Scene
renders colour and contrast only.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.ndimage import gaussian_filter

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from sim.scene import shade, terrain_scene  # noqa: E402
from sim.sensors.stereo import StereoCamera  # noqa: E402
from sim.soil import load_materials  # noqa: E402

CLASSES6 = ("sand", "sand_soil_mixture", "soil", "natural_ground_1", "natural_ground_2", "natural_ground_3")
CLASSES3 = ("sand", "sand_soil_mixture", "soil")  # the paper's three classes
SPLITS = ("train", "val", "test")
TWIN_FRACTION = 0.2
TWIN_SUN = (0.3, -0.4, 0.87)  # sim.scene.shade's default
PATCH_M = 2.4          # terrain patch side, m
GEOM_CELL = 0.02       # the twin's soil cell, m
TEX_CELL = 0.005       # texture grid of the field style, m

# field-style structure per material: relative amplitudes, scales in m
TEXTURE = {
    "sand": dict(grain=0.05, grain_m=0.006, ripple=0.07, ripple_m=(0.04, 0.09)),
    "soil": dict(grain=0.08, grain_m=0.006, clod=0.20, clod_m=(0.012, 0.025), crack=0.55, crack_m=0.05),
    "sand_soil_mixture": dict(phase_m=(0.02, 0.07), sand_fraction=(0.3, 0.7)),
    "natural_ground_1": dict(grain=0.10, grain_m=0.008, clod=0.08, clod_m=(0.02, 0.03),
                             pebbles=(250, 550), pebble_r=(0.006, 0.014), pebble_rgb=(0.78, 0.75, 0.70)),
    "natural_ground_2": dict(grain=0.10, grain_m=0.006, specks=(1500, 2500), speck_r=(0.003, 0.006),
                             speck_gain=0.45, veg=0.35, veg_m=0.06),
    "natural_ground_3": dict(grain=0.07, grain_m=0.006, mottle=0.22, mottle_m=(0.08, 0.15), crack=0.35,
                             crack_m=0.12),
}


def split_of(seed: int) -> str:
    """train / val / test of a terrain seed (70/20/10)."""
    r = seed % 10
    return "train" if r < 7 else "val" if r < 9 else "test"


def _noise(rng, shape, scale_cells: float) -> np.ndarray:
    n = gaussian_filter(rng.standard_normal(shape), max(scale_cells, 0.3), mode="wrap")
    return n / max(n.std(), 1e-12)


def _discs(rng, n_tex: int, density: float, r_range, scale: float) -> np.ndarray:
    """Mask (n_tex, n_tex) of random discs: density per m^2, radius range m."""
    mask = np.zeros((n_tex, n_tex), bool)
    n = rng.poisson(density * PATCH_M ** 2)
    c = rng.uniform(0, n_tex, (n, 2))
    r = rng.uniform(*r_range, n) * scale / TEX_CELL
    for (cy, cx), rr in zip(c, r):
        k = int(math.ceil(rr))
        y0, y1, x0, x1 = max(int(cy) - k, 0), min(int(cy) + k + 1, n_tex), max(int(cx) - k, 0), min(int(cx) + k + 1, n_tex)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        mask[y0:y1, x0:x1] |= (yy - cy) ** 2 + (xx - cx) ** 2 <= rr * rr
    return mask


def _material_texture(name: str, colour: np.ndarray, rng, n_tex: int, scale: float) -> np.ndarray:
    """(n_tex, n_tex, 3) unshaded field-style albedo of one material at texture scale `scale`."""
    p = TEXTURE[name]
    c = lambda m: m * scale / TEX_CELL  # noqa: E731  (m -> texture cells)
    if name == "sand_soil_mixture":
        mats = {m.name: np.array(m.color) for m in load_materials()}
        sand = _material_texture("sand", mats["sand"], rng, n_tex, scale)
        soil = _material_texture("soil", mats["soil"], rng, n_tex, scale)
        f = rng.uniform(*p["sand_fraction"])
        field = _noise(rng, (n_tex, n_tex), c(rng.uniform(*p["phase_m"])))
        w = np.clip((field - np.quantile(field, 1 - f)) / 0.3 + 0.5, 0, 1)[..., None]  # soft phase edge
        return w * sand + (1 - w) * soil
    rel = 1.0 + p.get("grain", 0) * _noise(rng, (n_tex, n_tex), c(p.get("grain_m", 0.006)))
    if "clod" in p:
        rel += p["clod"] * _noise(rng, (n_tex, n_tex), c(rng.uniform(*p["clod_m"])))
    if "mottle" in p:
        rel += p["mottle"] * _noise(rng, (n_tex, n_tex), c(rng.uniform(*p["mottle_m"])))
    if "ripple" in p:
        a = rng.uniform(0, math.pi)
        lam = c(rng.uniform(*p["ripple_m"]))
        yy, xx = np.mgrid[0:n_tex, 0:n_tex]
        warp = 1.5 * _noise(rng, (n_tex, n_tex), 4 * lam)
        rel += p["ripple"] * rng.uniform(0.3, 1.0) * np.sin(2 * math.pi * (xx * math.cos(a) + yy * math.sin(a)) / lam + warp)
    rgb = colour * np.clip(rel, 0.2, 2.0)[..., None]
    if "crack" in p:  # thin dark lines: the zero crossings of a smooth field
        f = _noise(rng, (n_tex, n_tex), c(p["crack_m"]))
        width = 0.12 * rng.uniform(0.6, 1.4)
        rgb *= (1 - p["crack"] * np.clip(1 - np.abs(f) / width, 0, 1))[..., None]
    if "veg" in p:  # greener organic patches
        v = np.clip(_noise(rng, (n_tex, n_tex), c(p["veg_m"])) - 0.5, 0, 1)[..., None]
        rgb *= 1 + p["veg"] * v * (np.array([0.75, 1.0, 0.6]) - 1)
    if "specks" in p:
        m = _discs(rng, n_tex, rng.uniform(*p["specks"]), p["speck_r"], scale)
        rgb[m] *= p["speck_gain"]
    if "pebbles" in p:
        m = _discs(rng, n_tex, rng.uniform(*p["pebbles"]), p["pebble_r"], scale)
        peb = np.array(p["pebble_rgb"]) * rng.uniform(0.75, 1.1, (n_tex, n_tex, 1))
        rgb[m] = peb[m]
    return rgb


class Patch:
    """One terrain seed of one material: relief, the twin's per-cell texture and the field-style albedo."""

    def __init__(self, material: str, seed: int):
        mats = {m.name: m for m in load_materials()}
        self.mat = mats[material]
        self.seed = seed
        rng = np.random.default_rng([CLASSES6.index(material), seed, 11])
        n = int(round(PATCH_M / GEOM_CELL))
        self.x0 = self.y0 = -PATCH_M / 2
        z = rng.uniform(0.004, 0.03) * _noise(rng, (n, n), rng.uniform(0.08, 0.4) / GEOM_CELL)
        self.height = z
        self.scene = terrain_scene(z, self.x0, self.y0, GEOM_CELL)
        self.twin_texture = rng.standard_normal((n, n))  # as sim.scene.Scene: one N(0,1) per cell
        self.tex_scale = float(np.exp(rng.uniform(math.log(0.7), math.log(1.4))))
        n_tex = int(round(PATCH_M / TEX_CELL))
        self.albedo = _material_texture(material, np.array(self.mat.color), rng, n_tex, self.tex_scale)

    def _cells(self, pts, cell):
        n = int(round(PATCH_M / cell))
        i = np.clip(np.round((pts[:, 0] - self.x0) / cell).astype(int), 0, n - 1)
        j = np.clip(np.round((pts[:, 1] - self.y0) / cell).astype(int), 0, n - 1)
        return j, i

    def render(self, view: int, size: int = 64) -> np.ndarray:
        """(size, size, 3) uint8 image of view `view` of this patch (seeded by the patch and the view)."""
        rng = np.random.default_rng([CLASSES6.index(self.mat.name), self.seed, view, 23])
        twin = rng.random() < TWIN_FRACTION
        # viewpoint: the twin's post (2.5-4.5 m, steep) or anywhere from 1.5 to 5 m, 30-85 deg elevation
        d = rng.uniform(2.5, 4.5) if twin else rng.uniform(1.5, 5.0)
        el = math.radians(rng.uniform(50, 80) if twin else rng.uniform(30, 85))
        az = rng.uniform(0, 2 * math.pi)
        gsd = rng.uniform(0.007, 0.013) if twin else rng.uniform(0.005, 0.014)   # m per pixel on the axis
        look = np.array([rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), 0.0])
        pos = look + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        cfg = SimpleNamespace(position=pos.tolist(), look_at=look.tolist(), roll_deg=float(rng.uniform(-180, 180)),
                              width=size, height=size, fx=d / gsd, baseline=0.12, max_range=20.0,
                              texture_threshold=6.0, dropout_max=0.9)
        cam = StereoCamera(cfg)
        colour = self._twin_colour() if twin else self._field_colour(rng)
        img = cam.render(self.scene, colour, (cam.R, cam.t)).img.astype(float)
        if not twin:
            blur = rng.uniform(0.0, 1.2) if rng.random() < 0.7 else 0.0
            if blur > 0.05:
                img = gaussian_filter(img, (blur, blur, 0))
            sigma = rng.uniform(0.0, 8.0)   # grey levels
            img = img + rng.normal(0, 1, img.shape) * sigma
        return np.clip(np.round(img), 0, 255).astype(np.uint8)

    def _twin_colour(self):
        base = np.array(self.mat.color) * (1.0 + self.mat.texture_contrast * self.twin_texture)[..., None]

        def colour(pts, normals):
            j, i = self._cells(pts, GEOM_CELL)
            return shade(base[j, i], normals, TWIN_SUN)
        return colour

    def _field_colour(self, rng):
        moist = rng.uniform(0, 1) if rng.random() < 0.4 else 0.0
        sun_el, sun_az = math.radians(rng.uniform(20, 90)), rng.uniform(0, 2 * math.pi)
        sun = np.array([math.cos(sun_el) * math.cos(sun_az), math.cos(sun_el) * math.sin(sun_az), math.sin(sun_el)])
        sky = rng.uniform(0.2, 0.55)
        strength = rng.uniform(0.6, 1.0)
        gain = math.exp(rng.uniform(math.log(0.7), math.log(1.35)))
        wb = rng.normal(1.0, 0.05, 3)
        mean = self.albedo.mean(axis=(0, 1))
        albedo = (mean + (self.albedo - mean) * (1 - 0.45 * moist)) * (1 - 0.4 * moist)
        shadow = None
        if rng.random() < 0.35:   # a shadow edge of something outside the view, soft
            a = rng.uniform(0, 2 * math.pi)
            off, soft = rng.uniform(-0.4, 0.4), rng.uniform(0.005, 0.05)
            shadow = (math.cos(a), math.sin(a), off, soft)

        def colour(pts, normals):
            j, i = self._cells(pts, TEX_CELL)
            lam = np.clip(normals @ sun, 0, 1)
            if shadow is not None:
                cx, cy, off, soft = shadow
                s = pts[:, 0] * cx + pts[:, 1] * cy - off
                lam = lam * np.clip(0.5 + s / (2 * soft), 0, 1)
            light = sky + strength * (1 - sky) * lam
            return albedo[j, i] * light[:, None] * gain * wb
        return colour


def render_views(material: str, seed: int, views: int, size: int = 64) -> list[np.ndarray]:
    """The `views` images of one terrain seed of one material."""
    p = Patch(material, seed)
    return [p.render(v, size) for v in range(views)]


def render_split(classes, split: str, seeds: int, views: int, size: int = 64):
    """(images (N,size,size,3) uint8, labels (N,)) of one split, in memory: what write_tree writes."""
    xs, ys = [], []
    for k, name in enumerate(classes):
        for s in range(seeds):
            if split_of(s) == split:
                xs += render_views(name, s, views, size)
                ys += [k] * views
    return np.stack(xs), np.array(ys)


def write_tree(out: Path, classes=CLASSES6, seeds: int = 150, views: int = 6, size: int = 64,
               progress: bool = True) -> dict:
    """Render the dataset to out/<split>/<class>/*.png; returns the image count per split."""
    from PIL import Image
    from tqdm import tqdm
    counts = {s: 0 for s in SPLITS}
    bar = tqdm(total=len(classes) * seeds, desc="rendering", disable=not progress)
    for name in classes:
        for s in range(seeds):
            split = split_of(s)
            d = out / split / name
            d.mkdir(parents=True, exist_ok=True)
            for v, img in enumerate(render_views(name, s, views, size)):
                Image.fromarray(img).save(d / f"{name}_s{s:04d}_v{v}.png")
                counts[split] += 1
            bar.update()
    bar.close()
    return counts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--classes", type=int, choices=(3, 6), default=6)
    ap.add_argument("--seeds", type=int, default=150, help="terrain seeds per class")
    ap.add_argument("--views", type=int, default=6, help="views per terrain seed")
    ap.add_argument("--size", type=int, default=64, help="image side, px")
    a = ap.parse_args(argv)
    counts = write_tree(a.out, CLASSES6 if a.classes == 6 else CLASSES3, a.seeds, a.views, a.size)
    print(f"wrote {a.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
