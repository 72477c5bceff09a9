"""The rerun viewer file of a run (`view.rrd`): the recording and the pipeline's results on one timeline.

Each stage with a view hook (`monitor.Stage.view`, in the stage's own module) logs its layers through the
run's `ViewLog` right after it ran; the output stage `view` (`write_view`) then adds the recording's streams
and the blueprint and closes the file. `write_recording_view` writes a raw recording without monitoring
(`extwin view RECORDING.mcap`). The timeline `sim_time` is the pipeline's time: seconds since the
recording's first message (`recording.Stamped.t`), so the captures, the dig markers and every stage's result
line up with the sensor streams. What is logged (entity paths):

- `world/...` (3D, z up): the /tf tree as nested transforms (`world/house/boom/arm/bucket`, the camera and
  LiDAR mounts of /tf_static under their parents), each camera's `image` (pinhole + image) under its frame;
  the clouds in world (`world/clouds/stereo`, `bucket_cam`, `lidar`: the /tf_static extrinsic applied as
  `pipeline.reading` does; at most `max_points` a frame, every k-th point, and one LiDAR scan every
  `lidar_period_s`, the factors in `info/viewer` and the recording property `viewer`); the machine's mesh
  (`world/machine/mesh`, perception.machine_model posed from the joint states), the bucket tip
  (`world/machine/tip`, and `world/machine/tip_path` per dig cycle); the true terrain (`world/truth/terrain`,
  truth_terrain.npz, coloured by material) at each capture; the estimated ground (`world/estimate/ground`)
  coloured by its error against the truth (by height without one); the merged bucket scan and the CAD bucket at
  its registered pose; the 5D map's cells;
- `maps/...` (2D, x right, y up): height grids as images (truth, estimate, its change and error), the 5D map's
  layers and segments, any occlusion layer;
- `series/...`: strokes, swing, the six chamber pressures (MPa), the bucket cylinder's net force (eq. 14, N);
- `dig/...`: per dig estimate vs truth (ground volume, bucket volume, force index, the calibration's
  prediction), as points at the dig's capture time;
- `events` (dig-cycle markers as a text log), `info/viewer` (the recording, the downsampling, notes).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from perception.contract import (BUCKET_CAM_FRAME, BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, BUCKET_CAM_POINTS, CAPTURE,
                                 CHAMBERS, CYLINDERS, DIG_EVENTS, FORCE_INDEX_CYLINDER, JOINT_NAMES, JOINT_STATES,
                                 LIDAR_FRAME, LIDAR_POINTS, PRESSURE_TOPICS, REFERENCE, STEREO_FRAME, STEREO_IMAGE,
                                 STEREO_INFO, STEREO_POINTS, TF, TF_STATIC, WORLD)
from pipeline.clouds import CloudError, pointcloud2_fields
from pipeline.reading import machine_of, quat_matrix
from pipeline.recording import JointStateRows, iter_messages
from pipeline.state import RunState

VIEW_FILE = "view.rrd"
APP_ID = "excavation-twin"
TIMELINE = "sim_time"              # s since the recording's first message
MAX_POINTS = 50_000                # per cloud frame: a stereo frame (~120k points) is logged 1 in 3
LIDAR_PERIOD_S = 0.5               # one LiDAR scan logged every this (the 10 Hz scanner: 1 in 5)
MESH_PERIOD_S = 2.0                # the machine's mesh posed every this (its links' frames move at the /tf rate)
TIP_PERIOD_S = 0.05                # the bucket tip's moving point every this
IMAGE_PLANE_M = 0.4                # camera frusta drawn this deep in 3D
JPEG_QUALITY = 85                  # camera images compressed (a raw 640x360 frame is 0.7 MB)
CLOUDS = {STEREO_POINTS: ("stereo", STEREO_FRAME), BUCKET_CAM_POINTS: ("bucket_cam", BUCKET_CAM_FRAME),
          LIDAR_POINTS: (LIDAR_FRAME, LIDAR_FRAME)}
IMAGES = {STEREO_IMAGE: STEREO_FRAME, BUCKET_CAM_IMAGE: BUCKET_CAM_FRAME}
INFOS = {STEREO_INFO: STEREO_FRAME, BUCKET_CAM_INFO: BUCKET_CAM_FRAME}


@dataclass
class CloudStats:
    """What one sensor's clouds became in the file: frames read and logged, points, the largest stride."""
    frames_read: int = 0
    frames_logged: int = 0
    points_read: int = 0
    points_logged: int = 0
    max_factor: int = 1            # every k-th point kept in the frame that needed the most


@dataclass
class ViewSummary:
    """What `write_recording_view` wrote: the file, its entity paths, the clouds' downsampling, time taken (s)."""
    path: Path
    entities: list[str]
    clouds: dict[str, CloudStats]
    max_points: int
    lidar_period_s: float
    wall_s: float
    notes: list[str] = field(default_factory=list)


def _rr():
    import rerun as rr  # loaded with the first view written: the other commands do not pay for it
    return rr


def downsample(points: np.ndarray, max_points: int) -> tuple[np.ndarray, int]:
    """(every k-th row of points, k) with k the smallest stride leaving at most max_points rows."""
    k = max(1, math.ceil(len(points) / max(int(max_points), 1)))
    return points[::k], k


@functools.lru_cache(maxsize=None)
def _lut(name: str) -> np.ndarray:
    """(256, 4) uint8 RGBA table of a matplotlib colormap."""
    from matplotlib import colormaps
    return (colormaps[name](np.linspace(0.0, 1.0, 256)) * 255).astype(np.uint8)


def colormap(values: np.ndarray, vmin: float, vmax: float, name: str = "viridis") -> np.ndarray:
    """(..., 4) uint8 RGBA of values over [vmin, vmax] through a matplotlib colormap; NaN transparent."""
    lut = _lut(name)
    v = np.asarray(values, float)
    span = vmax - vmin if math.isfinite(vmax - vmin) and vmax > vmin else 1.0
    with np.errstate(invalid="ignore"):
        idx = np.clip((v - vmin) / span * 255.0, 0, 255)
    out = lut[np.nan_to_num(idx, nan=0.0).astype(np.int64)]
    out[~np.isfinite(v)] = 0
    return out


def value_range(values: np.ndarray, symmetric: bool = False) -> tuple[float, float]:
    """2nd-98th percentile of the finite values (symmetric about 0 if asked); (0, 1) without any."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    if not v.size:
        return 0.0, 1.0
    if symmetric:
        a = float(np.percentile(np.abs(v), 98)) or 1e-3
        return -a, a
    lo, hi = (float(x) for x in np.percentile(v, [2, 98]))
    return (lo, hi) if hi > lo else (lo - 1e-3, lo + 1e-3)


def grid_mesh(z: np.ndarray, x0: float, y0: float, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangles over a height grid z (ny, nx) m, cell (j, i) centred at (x0 + i cell, y0 + j cell): (V,3)
    vertices of its finite cells, (T,3) triangles whose three corners are finite, (V,) their flat indices."""
    ny, nx = z.shape
    ok = np.isfinite(z).ravel()
    keep = np.flatnonzero(ok)
    remap = np.full(ny * nx, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    jj, ii = np.divmod(keep, nx)
    verts = np.column_stack([x0 + ii * cell, y0 + jj * cell, z.ravel()[keep]])
    a = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel()
    tris = np.concatenate([np.stack([a, a + 1, a + nx + 1], 1), np.stack([a, a + nx + 1, a + nx], 1)])
    tris = remap[tris]
    return verts, tris[(tris >= 0).all(axis=1)], keep


def map_image(values: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """A grid layer (ny, nx), row j at y0 + j cell, as an RGBA image with +y up (row 0 the largest y)."""
    return colormap(np.flipud(np.asarray(values, float)), vmin, vmax, cmap)


def _material_colours(names: list[str]) -> np.ndarray:
    """(K, 3) uint8 mean colour of each material name (models/materials.yaml 'color'); grey if unknown."""
    import yaml
    from models import MATERIALS_YAML
    table = yaml.safe_load(MATERIALS_YAML.read_text()) or {}
    return np.array([(np.asarray(table.get(n, {}).get("color", [0.6, 0.6, 0.6]), float) * 255).astype(np.uint8)
                     for n in names], np.uint8).reshape(-1, 3)


@dataclass
class _Frames:
    """The /tf and /tf_static trees: each frame's parent, its entity path, the static transforms."""
    parent: dict[str, str] = field(default_factory=dict)
    static: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # child -> (R, t) parent <- child

    def path(self, frame: str) -> str:
        """Entity path of a frame: world/<its ancestors>/<frame> (a chain not rooted in world goes under it)."""
        parts, f, seen = [], frame, set()
        while f != WORLD and f not in seen:
            seen.add(f)
            parts.append(f)
            f = self.parent.get(f, WORLD)
        return "/".join([WORLD, *reversed(parts)])

    def to_world(self, frame: str, dynamic: dict[str, Any]) -> tuple[np.ndarray, np.ndarray] | None:
        """(R, t) world <- frame through the chain (static mounts, and `dynamic`: the latest /tf
        TransformStamped of each link); None if a link of the chain is unknown."""
        R, t, f, hops = np.eye(3), np.zeros(3), frame, 0
        while f != WORLD:
            tr = self.static.get(f)
            if tr is None and f in dynamic:
                rt = _tf_rt(dynamic[f])
                tr = None if rt is None else rt[:2]
            if tr is None or hops > 32:
                return None
            R, t = tr[0] @ R, tr[0] @ t + tr[1]
            f, hops = self.parent.get(f, WORLD), hops + 1
        return R, t


def _tf_rt(tf: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(R, t, quaternion xyzw) of a TransformStamped; None if not a finite rigid transform."""
    tr, q = tf.transform.translation, tf.transform.rotation
    v = np.array([tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w], float)
    if not np.isfinite(v).all() or abs(np.linalg.norm(v[3:]) - 1) > 1e-3:
        return None
    return quat_matrix(q), v[:3], v[3:]


class ViewLog:
    """An open view.rrd: what the recording pass and each stage's view hook log through (times s, sim_time).

    A stage's hook is `fn(state, log)` (monitor.Stage.view): it logs that stage's own layers right after the
    stage ran, so a new layer is a new hook beside its stage, not an edit here.
    """

    def __init__(self, rec, path: Path, truth_terrain: Path | None = None, max_points: int = MAX_POINTS):
        self.rr = _rr()
        self.rec, self.path, self.max_points = rec, path, max_points
        self.entities: set[str] = set()
        self.notes: list[str] = []
        self.images: list[str] = []
        self.truth_terrain_path = truth_terrain
        self._truth: dict | None | bool = False   # not read yet
        self._truth_grid: tuple = (None, None)     # (grid key, the true heights of every state on it)

    def log(self, path: str, *parts, t: float | None = None, static: bool = False) -> None:
        """Log archetypes at path, at sim time t (s) or static."""
        if t is not None:
            self.rec.set_time(TIMELINE, duration=t)
        self.rec.log(path, *parts, static=static)
        self.entities.add(path)

    def columns(self, path: str, t: np.ndarray, cols) -> None:
        """Columns of one archetype at the times t (s)."""
        self.rec.send_columns(path, indexes=[self.rr.TimeColumn(TIMELINE, duration=np.asarray(t, float))],
                              columns=cols)
        self.entities.add(path)

    def series(self, path: str, t: np.ndarray, v: np.ndarray, name: str) -> None:
        """A scalar series (name: legend with its unit)."""
        self.log(path, self.rr.SeriesLines(names=name), static=True)
        self.columns(path, t, self.rr.Scalars.columns(scalars=np.asarray(v, float)))

    def dig_points(self, path: str, rows: list[tuple[float | None, float | None]], label: str) -> None:
        """Per-dig scalars as points at (time s, value); path ends in /truth or /estimate; non-finite rows left out."""
        rows = [(float(t), float(v)) for t, v in rows if t is not None and v is not None and math.isfinite(float(v))]
        if not rows:
            return
        truth = path.endswith("/truth")
        self.log(path, self.rr.SeriesPoints(names=label, colors=[230, 80, 40] if truth else [40, 120, 230],
                                            marker_sizes=6, markers="cross" if truth else "circle"), static=True)
        t, v = (np.array(x) for x in zip(*rows))
        self.columns(path, t, self.rr.Scalars.columns(scalars=v))

    def truth_heights(self) -> dict | None:
        """truth_terrain.npz (height (K, ny, nx) m per state, material, x0, y0, cell, names); None without."""
        if self._truth is False:
            self._truth = None
            npz = self.truth_terrain_path
            if npz is not None and Path(npz).is_file():
                from pipeline.recording import RecordingError
                from pipeline.scoring import read_truth_terrain   # (scoring's view hook imports this module)
                try:
                    self._truth = read_truth_terrain(Path(npz))
                except RecordingError as exc:
                    self.notes.append(f"not drawn: {exc}")
        return self._truth

    def truth_on(self, k: int, g) -> np.ndarray | None:
        """The true height state k resampled (bilinear) at a perception Grid's cell centres, m; None without."""
        truth = self.truth_heights()
        if truth is None or k >= len(truth["height"]):
            return None
        key = (g.x0, g.y0, g.cell, g.nx, g.ny)
        if self._truth_grid[0] != key:   # every state at once, for each grid the hooks ask about
            from pipeline.scoring import truth_on_grid
            self._truth_grid = (key, truth_on_grid(truth, g))
        return self._truth_grid[1][k]

    def close(self) -> None:
        """Flush and close the file with its footer."""
        self.rec.flush()
        self.rec.disconnect()


def capture_times(state: RunState) -> tuple[float, dict[int, float], float]:
    """(reference capture time, {dig: its capture time}, the last capture's time), s on sim_time."""
    caps = state.captures
    t_of = {c.index: c.t for c in caps.digs}
    return caps.reference.t, t_of, (caps.digs[-1].t if caps.digs else caps.reference.t)


class _Writer:
    """One pass over the recording, logging as it goes, into an open ViewLog."""

    def __init__(self, v: ViewLog, recording: Path, max_points: int, lidar_period_s: float, proprio=None):
        self.rr, self.rec, self.path = v.rr, v.rec, recording
        self.log, self.columns, self.series = v.log, v.columns, v.series
        self.entities, self.notes, self.images = v.entities, v.notes, v.images
        self.view = v
        self.max_points, self.lidar_period_s = max_points, lidar_period_s
        self.frames = _Frames()
        self.clouds = {name: CloudStats() for name, _ in CLOUDS.values()}
        self.pending: list[tuple[str, float, Any]] = []   # clouds and images that came before /tf_static
        self.tf: dict[str, dict[str, list]] = {}          # child -> {"t": [s], "v": [(x, y, z, qx, qy, qz, qw)]}
        self.link_pose: dict[str, Any] = {}               # the latest /tf TransformStamped of each link
        self.js = JointStateRows(recording)
        # the joint states (and pressures) a stage already read (recording.Proprio): not decoded again
        self.proprio = proprio if proprio is not None and len(getattr(proprio, "t", ())) else None
        self.pres: dict[str, tuple[list, list]] = {f"{c}/{s}": ([], []) for c, s in PRESSURE_TOPICS.values()}
        self.events: list[tuple[float, int, str]] = []
        self.infos: set[str] = set()
        self.last_lidar = -math.inf

    # -- the pass ----------------------------------------------------------------------------------------
    def read(self) -> None:
        keys = {topic: f"{c}/{s}" for topic, (c, s) in PRESSURE_TOPICS.items()}
        topics = {TF, TF_STATIC, DIG_EVENTS, *CLOUDS, *IMAGES, *INFOS}
        pro = self.proprio
        if pro is None:
            topics |= {JOINT_STATES, *keys}
        elif set(keys.values()) <= set(pro.pressure):
            for k, v in pro.pressure.items():
                self.pres[k] = (list(pro.pressure_t[k]), list(v))
        else:
            topics |= set(keys)
        for m in iter_messages(self.path, topics):
            tp = m.topic
            if tp == JOINT_STATES:
                self.js.add(m)
            elif tp in keys:
                tt, vv = self.pres[keys[tp]]
                tt.append(m.t)
                vv.append(m.msg.fluid_pressure)
            elif tp == TF:
                self._tf(m)
            elif tp == DIG_EVENTS:
                self.events.append((m.t, int(m.msg.index), str(m.msg.phase)))
                self.log("events", self.rr.TextLog(f"dig {int(m.msg.index)}: {m.msg.phase}"), t=m.t)
            elif tp == TF_STATIC:
                self._tf_static(m)
            elif tp == LIDAR_POINTS and m.t < self.last_lidar + self.lidar_period_s - 1e-6:
                self.clouds[LIDAR_FRAME].frames_read += 1   # decimated in time: the viewer needs its shape, not 10 Hz
            else:
                self._sensor(tp, m.t, m.msg)

    def _tf_static(self, m) -> None:
        for tf in m.msg.transforms:
            rt = _tf_rt(tf)
            if rt is None:
                self.notes.append(f"{TF_STATIC}: {tf.child_frame_id}: not a finite rigid transform, not drawn")
                continue
            self.frames.parent[tf.child_frame_id] = tf.header.frame_id
            self.frames.static[tf.child_frame_id] = rt[:2]
            self.log(self.frames.path(tf.child_frame_id), self.rr.Transform3D(translation=rt[1], quaternion=rt[2]),
                     self.rr.TransformAxes3D(0.15), static=True)
        pending, self.pending = self.pending, []
        for tp, t, msg in pending:
            self._sensor(tp, t, msg)

    def _tf(self, m) -> None:
        # kept raw (x, y, z, qx, qy, qz, qw) and checked as columns at the end: 50 Hz x 4 links of
        # rotation matrices per message cost more than the rest of the proprioceptive streams
        for tf in m.msg.transforms:
            child, tr, q = tf.child_frame_id, tf.transform.translation, tf.transform.rotation
            self.frames.parent.setdefault(child, tf.header.frame_id)
            self.link_pose[child] = tf
            col = self.tf.setdefault(child, {"t": [], "v": []})
            col["t"].append(m.t)
            col["v"].append((tr.x, tr.y, tr.z, q.x, q.y, q.z, q.w))

    def _sensor(self, tp: str, t: float, msg) -> None:
        frame = CLOUDS[tp][1] if tp in CLOUDS else IMAGES.get(tp) or INFOS.get(tp)
        if frame not in self.frames.static and frame not in self.frames.parent:
            self.pending.append((tp, t, msg))   # its mount comes with /tf_static
            return
        cam = self.frames.path(frame)
        if tp in INFOS:
            if tp not in self.infos:            # a fixed camera: its intrinsics once
                self.infos.add(tp)
                K = np.asarray(msg.k, float).reshape(3, 3)
                self.log(f"{cam}/image", self.rr.Pinhole(image_from_camera=K, width=int(msg.width),
                                                         height=int(msg.height), camera_xyz=self.rr.ViewCoordinates.RDF,
                                                         image_plane_distance=IMAGE_PLANE_M), static=True)
        elif tp in IMAGES:
            self._image(f"{cam}/image", t, msg)
        else:
            self._cloud(tp, t, msg)

    def _image(self, path: str, t: float, msg) -> None:
        if msg.encoding not in ("rgb8", "bgr8", "mono8"):
            self.notes.append(f"{path}: image encoding '{msg.encoding}' not drawn")
            return
        ch = 1 if msg.encoding == "mono8" else 3
        rows = np.asarray(msg.data, np.uint8)[:int(msg.step) * int(msg.height)].reshape(int(msg.height), int(msg.step))
        img = rows[:, :int(msg.width) * ch].reshape(int(msg.height), int(msg.width), ch)
        if msg.encoding == "bgr8":
            img = img[..., ::-1]
        im = self.rr.Image(img if ch == 3 else img[..., 0], color_model="RGB" if ch == 3 else "L")
        try:
            im = im.compress(jpeg_quality=JPEG_QUALITY)
        except Exception:  # no Pillow, or rerun refused: the raw image is as good, only larger
            pass
        self.log(path, im, t=t)
        if path not in self.images:
            self.images.append(path)

    def _cloud(self, tp: str, t: float, msg) -> None:
        name, frame = CLOUDS[tp]
        st = self.clouds[name]
        st.frames_read += 1
        extra = tuple(f for f in ("rgb", "intensity") if f in {x.name for x in msg.fields})
        try:
            f = pointcloud2_fields(msg, extra)
        except CloudError as exc:
            self.notes.append(f"{tp} at {t:.3f} s: {exc}; not drawn")
            return
        tr = self.frames.to_world(frame, self.link_pose)
        if tr is None:
            self.notes.append(f"{tp}: no pose of '{frame}' in world; not drawn")
            return
        if tp == LIDAR_POINTS:
            self.last_lidar = t
        n = len(f["xyz"])
        idx, k = downsample(np.arange(n), self.max_points)
        p = f["xyz"][idx] @ tr[0].T + tr[1]
        if "rgb" in f:
            c = f["rgb"][idx].astype(np.float32).view(np.uint32)   # the packed 0x00RRGGBB of ROS
            colors = np.stack([(c >> 16) & 255, (c >> 8) & 255, c & 255], 1).astype(np.uint8)
        elif "intensity" in f:
            colors = colormap(f["intensity"][idx], 0.0, 100.0, "turbo")   # VLP-16 reflectivity scale
        else:
            colors = None
        # (one columnar send of every LiDAR scan was measured 8x slower than a log each: rerun converts the
        # colours of a column in Python)
        self.log(f"{WORLD}/clouds/{name}", self.rr.Points3D(p, colors=colors, radii=0.01 if name == LIDAR_FRAME else 0.004),
                 t=t)
        st.frames_logged += 1
        st.points_read += n
        st.points_logged += len(p)
        st.max_factor = max(st.max_factor, k)

    # -- after the pass ----------------------------------------------------------------------------------
    def finish_streams(self, machine) -> None:
        """The /tf columns, the proprioceptive series, the machine's mesh and tip."""
        rr = self.rr
        for child, col in self.tf.items():
            if child in self.frames.static:
                continue
            path = self.frames.path(child)
            t, v = np.asarray(col["t"]), np.asarray(col["v"], float)
            ok = np.isfinite(v).all(axis=1) & (np.abs(np.linalg.norm(v[:, 3:], axis=1) - 1) <= 1e-3)
            if not ok.all():
                self.notes.append(f"{TF}: {child}: {int((~ok).sum())} transforms not finite and rigid, left out")
            self.log(path, rr.TransformAxes3D(0.25), static=True)
            self.columns(path, t[ok], rr.Transform3D.columns(translation=v[ok, :3], quaternion=v[ok, 3:]))
        for tp, (name, frame) in CLOUDS.items():
            if any(p[0] == tp for p in self.pending):
                self.notes.append(f"{tp}: no {TF_STATIC} mount for '{frame}'; its clouds are not drawn")
        for key, (tt, vv) in self.pres.items():
            if tt:
                cyl, side = key.split("/")
                self.series(f"series/pressure/{cyl}_{side}", np.asarray(tt), np.asarray(vv) * 1e-6,
                            f"{cyl} {side} pressure (MPa)")
        if self.proprio is None and not self.js.rows:
            self.notes.append(f"no {JOINT_STATES}: no strokes, tip or machine pose")
            return
        pro = self.proprio or self.js.proprio()
        for k, c in enumerate(CYLINDERS):
            self.series(f"series/strokes/{c}", pro.t, pro.strokes[:, k], f"{c} stroke (m)")
        self.series("series/swing", pro.t, pro.swing, "swing (rad)")
        self._net_force(machine)
        self._machine(machine, pro)

    def _net_force(self, machine) -> None:
        from perception.force_index import net_force
        k = CYLINDERS.index(FORCE_INDEX_CYLINDER)
        (th, ph), (tr, pr) = (self.pres[f"{FORCE_INDEX_CYLINDER}/{s}"] for s in CHAMBERS)
        if not th or not tr:
            return
        th, ph = np.asarray(th), np.asarray(ph)
        f = net_force(ph, np.interp(th, np.asarray(tr), np.asarray(pr)),
                      float(machine.cylinder_array("head_area")[k]), float(machine.cylinder_array("rod_area")[k]))
        self.series(f"series/force/{FORCE_INDEX_CYLINDER}_net", th, f, f"{FORCE_INDEX_CYLINDER} net force (N, eq. 14)")

    def _machine(self, machine, pro) -> None:
        """The tip from the strokes (Linkage), and the machine's mesh at every MESH_PERIOD_S."""
        from perception.kinematics import Linkage
        rr = self.rr
        lk = Linkage.from_machine(machine)
        q = lk.joint_angles(pro.strokes)
        tip = lk.tip_world(q, pro.swing)
        pick = _every(pro.t, TIP_PERIOD_S)
        self.log(f"{WORLD}/machine/tip", rr.Points3D.from_fields(radii=0.03, colors=[255, 60, 30]), static=True)
        self.columns(f"{WORLD}/machine/tip", pro.t[pick],
                     rr.Points3D.columns(positions=tip[pick]).partition(np.ones(len(pick), int)))
        # one strip per dig cycle (from its first marker to the next dig's), so each dig's path reads apart
        starts = sorted({(min(t for t, i2, _ in self.events if i2 == i), i) for _, i, ph in self.events
                         if ph not in (REFERENCE, CAPTURE)})
        bounds = [s[0] for s in starts] + [math.inf]
        strips, labels = [], []
        for (t0, i), t1 in zip(starts, bounds[1:]):
            m = (pro.t >= t0) & (pro.t < t1)
            if m.sum() >= 2:
                strips.append(tip[m][::2])
                labels.append(f"dig {i}")
        if not strips:
            strips, labels = [tip[::2]], ["tip"]
        self.log(f"{WORLD}/machine/tip_path", rr.LineStrips3D(strips, labels=labels, radii=0.005), static=True)
        try:
            from perception.machine_model import MachineModel
            from perception.machine import Machine
            if not machine.same_as(Machine.load()):
                self.notes.append("the recording's machine is not the twin's: no machine mesh (its links are drawn)")
                return
            model = MachineModel.load()
        except Exception as exc:  # no MuJoCo model to pose: the links' frames still show the machine
            self.notes.append(f"machine mesh not drawn ({exc.__class__.__name__}: {exc})")
            return
        pick = _every(pro.t, MESH_PERIOD_S)
        meshes = [model.mesh(lk, q[j], float(pro.swing[j])) for j in pick]
        m0 = meshes[0]
        vcol = np.zeros((len(m0.vertices), 3), np.uint8)
        vcol[m0.faces.ravel()] = (np.repeat(m0.part_rgb[m0.face_part], 3, axis=0) * 255).astype(np.uint8)
        path = f"{WORLD}/machine/mesh"
        self.log(path, rr.Mesh3D.from_fields(triangle_indices=m0.faces, vertex_colors=vcol), static=True)
        self.columns(path, pro.t[pick], rr.Mesh3D.columns(vertex_positions=np.concatenate([m.vertices for m in meshes]))
                     .partition(np.full(len(meshes), len(m0.vertices))))

    def event_times(self) -> tuple[float | None, dict[int, float]]:
        """(reference marker time, {dig: its capture marker time}) in s."""
        ref = next((t for t, _, ph in self.events if ph == REFERENCE), None)
        return ref, {i: t for t, i, ph in self.events if ph == CAPTURE}

    # -- the truth terrain and the pipeline's layers ---------------------------------------------------
    def truth_terrain(self) -> None:
        """truth_terrain.npz as meshes (by material) and height maps at the reference and each capture."""
        rr, truth = self.rr, self.view.truth_heights()
        if truth is None:
            return
        H, M = truth["height"], truth["material"]
        ref, caps = self.event_times()
        times = [0.0 if ref is None else ref] + [caps.get(k - 1) for k in range(1, len(H))]
        cols = _material_colours(truth["names"])
        vmin, vmax = value_range(H[0])
        for k, t in enumerate(times):
            if t is None:
                continue   # a dig the recording has no capture of
            v, tri, keep = grid_mesh(H[k], truth["x0"], truth["y0"], truth["cell"])
            mat = np.clip(M[k].ravel()[keep], 0, len(cols) - 1)
            self.log(f"{WORLD}/truth/terrain", rr.Mesh3D(vertex_positions=v, triangle_indices=tri,
                                                         vertex_colors=cols[mat]), t=t)
            self.log("maps/truth/height", rr.Image(map_image(H[k], vmin, vmax, "terrain")), t=t)


def log_part_layers(v: ViewLog, state: RunState, part: Any, prefix: str) -> None:
    """Any stage part read generically: its grid layers (arrays of the region grid's shape, height grids) as
    maps, boolean ones as masks, integer layers of a few values as class images, (K, 3) paths in world.

    A key or field that is a dig index takes that dig's capture time; a 'reference' entry the reference's."""
    if part is None or state.captures is None or state.region is None:
        return
    rr = v.rr
    shape = (state.region.grid.ny, state.region.grid.nx)
    t_ref, t_of, t = capture_times(state)
    for name, a, tk in _layers(part, prefix, t, t_of):
        tk = t_ref if "/reference" in name and "/dig_" not in name else tk
        if a.ndim == 2 and a.shape[1] == 3 and a.shape != shape and np.issubdtype(a.dtype, np.floating):
            v.log(f"{WORLD}/{name}", rr.LineStrips3D([a], radii=0.006, colors=[250, 200, 0]), t=tk)
        elif a.shape != shape:
            continue
        elif a.dtype == bool:
            v.log(f"maps/{name}", mask_image(rr, a), t=tk)
        elif np.issubdtype(a.dtype, np.integer) and len(np.unique(a)) <= 16:
            lo = int(a.min())
            v.log(f"maps/{name}", rr.AnnotationContext([(int(u) - lo + 1, str(int(u))) for u in np.unique(a)]),
                  static=True)
            v.log(f"maps/{name}", rr.SegmentationImage(np.flipud(a.astype(np.int64) - lo + 1).astype(np.uint16)),
                  t=tk)
        else:
            f = a.astype(float)
            v.log(f"maps/{name}", rr.Image(map_image(f, *value_range(f))), t=tk)


def mask_image(rr, mask: np.ndarray):
    """A boolean grid layer (row j at y0 + j cell) as a half-transparent orange mask image, +y up."""
    img = np.zeros((*mask.shape, 4), np.uint8)
    img[np.flipud(mask)] = (255, 140, 0, 170)
    return rr.Image(img)


def _layers(obj: Any, prefix: str, t: float, t_of: dict[int, float], depth: int = 0):
    """(path, 2-D array, time) of every 2-D array and height grid (its mean) inside a part: dataclass fields
    and dict keys name the path; an integer key that is a dig index takes that dig's capture time."""
    from perception.heightmap import HeightGrid
    if depth > 3 or obj is None:
        return
    if isinstance(obj, HeightGrid):
        yield prefix, np.asarray(obj.mean), t
        return
    if isinstance(obj, np.ndarray):
        if obj.ndim == 2 and obj.size and (obj.dtype == bool or np.issubdtype(obj.dtype, np.number)):
            yield prefix, obj, t
        return
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        items = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
    elif isinstance(obj, dict):
        items = list(obj.items())
    else:
        return
    for k, v in items:
        tk = t_of.get(k, t) if isinstance(k, int) else t
        seg = f"dig_{k}" if isinstance(k, int) else str(k)
        yield from _layers(v, f"{prefix}/{seg}", tk, t_of, depth + 1)


def _every(t: np.ndarray, period: float) -> np.ndarray:
    """Indices of samples at times t (s, increasing) at least `period` s apart, the first one included."""
    if not len(t):
        return np.zeros(0, int)
    b = np.floor((np.asarray(t) - t[0]) / period)
    return np.flatnonzero(np.r_[True, np.diff(b) > 0])


def _blueprint(rrb, entities: set[str], images: list[str]):
    """3D world beside the cameras and maps (tabs), the time series below."""
    maps = sorted({e for e in entities if e.startswith("maps/")})
    two_d = [rrb.Spatial2DView(origin=p, name=p.split("/")[-2].replace("_left_optical", "")) for p in images] + \
        [rrb.Spatial2DView(origin=p, name=p.removeprefix("maps/")) for p in maps]
    plots = [rrb.TimeSeriesView(origin=o, name=n) for o, n in
             (("series/strokes", "strokes"), ("series/pressure", "pressures"), ("series/force", "bucket net force"),
              ("dig/ground_volume", "ground volume"), ("dig/bucket_volume", "bucket volume"),
              ("dig/force_index", "force index"), ("series/swing", JOINT_NAMES[0]))
             if any(e == o or e.startswith(o + "/") for e in entities)]
    right = [rrb.Tabs(*two_d)] if two_d else []
    right.append(rrb.TextDocumentView(origin="info", name="info"))
    top = rrb.Horizontal(rrb.Spatial3DView(origin=WORLD, name=WORLD), rrb.Vertical(*right, row_shares=[3, 1][:len(right)]),
                         column_shares=[3, 2])
    body = rrb.Vertical(top, rrb.Tabs(*plots), row_shares=[3, 2]) if plots else top
    return rrb.Blueprint(body, rrb.TimePanel(state="expanded"), collapse_panels=False)


def open_view(out: str | Path, recording: Path, state: RunState, truth_terrain: str | Path | None = None,
              max_points: int = MAX_POINTS) -> ViewLog:
    """A new rerun file at out for a recording (state: its metadata, read here if not yet), ready to log."""
    from pipeline.reading import metadata
    rr = _rr()
    if state.metadata is None:
        state.metadata = metadata(state)
    meta = state.metadata
    rid = uuid.uuid5(uuid.NAMESPACE_URL, f"extwin:{meta.scenario}:{meta.seed}:{Path(recording).stat().st_size}")
    rec = rr.RecordingStream(APP_ID, recording_id=rid)
    rec.set_log_time_enabled(False)   # sim_time is the only clock: the file does not depend on when it was written
    rec.set_log_tick_enabled(False)
    rec.save(Path(out))
    v = ViewLog(rec, Path(out), None if truth_terrain is None else Path(truth_terrain), max_points)
    v.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return v


def view_of(state: RunState) -> ViewLog:
    """The run's open view.rrd (opened on first use, in the output folder), for the stages' view hooks."""
    if state.viewlog is None:
        npz = state.truth_path.with_name("truth_terrain.npz") if state.truth_path is not None else None
        state.out.mkdir(parents=True, exist_ok=True)   # as the other output stages do
        state.viewlog = open_view(state.out / VIEW_FILE, state.recording, state, npz,
                                  getattr(state.cfg, "view_max_points", MAX_POINTS))
    return state.viewlog


def log_stage_layers(state: RunState, v: ViewLog) -> None:
    """Every stage's view hook over a finished state (a state whose stages ran without the view open)."""
    from pipeline.monitor import STAGES
    for stage in STAGES:
        if stage.view is not None and getattr(state, stage.adds, None) is not None:
            stage.view(state, v)


def write_recording_view(recording: str | Path, out: str | Path, state: RunState | None = None,
                         truth_terrain: str | Path | None = None, max_points: int = MAX_POINTS,
                         lidar_period_s: float = LIDAR_PERIOD_S) -> ViewSummary:
    """Write a rerun file of a recording (and of a monitoring run's state, when given) to out; times in s."""
    t0 = time.perf_counter()
    recording = Path(recording)
    st = state if state is not None else RunState(recording)
    v = open_view(out, recording, st, truth_terrain, max_points)
    if state is not None:
        log_stage_layers(state, v)
    return _finish(v, recording, st, state is not None, max_points, lidar_period_s, t0)


def _finish(v: ViewLog, recording: Path, st: RunState, monitored: bool, max_points: int, lidar_period_s: float,
            t0: float) -> ViewSummary:
    """The recording's streams, the truth terrain, the info text and the blueprint; the file closed."""
    import rerun.blueprint as rrb
    rr, meta = v.rr, st.metadata
    joints = getattr(st.captures, "joints", None) if st.captures is not None else None
    w = _Writer(v, recording, max_points, lidar_period_s, joints)
    w.read()
    w.finish_streams(machine_of(st))
    w.truth_terrain()
    factors = {k: c.max_factor for k, c in w.clouds.items() if c.frames_read}
    v.rec.send_property("viewer", rr.AnyValues(max_points_per_frame=max_points, lidar_period_s=lidar_period_s,
                                               **{f"{k}_downsample_factor": f for k, f in factors.items()}))
    text = [f"# {meta.scenario} (seed {meta.seed})", "",
            f"Recording `{recording.name}`" + (", monitored" if monitored else "") +
            f"; timeline `{TIMELINE}`: s since its first message.", "",
            f"Clouds downsampled for the viewer: at most {max_points} points a frame (every k-th point); "
            f"one LiDAR scan every {lidar_period_s} s.", "",
            "| sensor | frames read | frames logged | points read | points logged | largest factor k |",
            "|---|---|---|---|---|---|"]
    text += [f"| {k} | {c.frames_read} | {c.frames_logged} | {c.points_read} | {c.points_logged} | {c.max_factor} |"
             for k, c in w.clouds.items()]
    if st.recording_status is not None and st.recording_status.notice():
        text += ["", st.recording_status.notice()]
    text += [""] + [f"- {n}" for n in v.notes]
    v.log("info/viewer", rr.TextDocument("\n".join(text), media_type=rr.MediaType.MARKDOWN), static=True)
    v.rec.send_blueprint(_blueprint(rrb, v.entities, v.images))
    v.close()   # closes the file with its footer before the run's folder is moved into place
    return ViewSummary(v.path, sorted(v.entities), w.clouds,
                       max_points, lidar_period_s, time.perf_counter() - t0, v.notes)


def write_view(state: RunState) -> Path | None:
    """Output stage: <out>/view.rrd of the recording and the layers the stages logged; None when cfg.view is off."""
    if not getattr(state.cfg, "view", True):
        return None
    t0 = time.perf_counter()
    fresh = state.viewlog is None
    v = view_of(state)
    if fresh:   # the stages ran without the view (a hand-made stage list): their layers now
        log_stage_layers(state, v)
    _finish(v, state.recording, state, True, getattr(state.cfg, "view_max_points", MAX_POINTS), LIDAR_PERIOD_S, t0)
    state.viewlog = None
    state.timing_s["view"] = state.timing_s.get("view", 0.0) + time.perf_counter() - t0
    return state.out / VIEW_FILE
