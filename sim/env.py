"""The twin as a gymnasium environment: `ExcavationTwin-v0`, registered when this module is imported.

    import gymnasium as gym
    import sim.env  # noqa: F401  (registers ExcavationTwin-v0)
    env = gym.make("ExcavationTwin-v0", scenario="default", heightmap="truth")

It wraps `sim.world.World` through its public API only (`reset`, `step(Command)`, the soil and the MuJoCo
data it holds), as the dig-cycle script does: an agent takes the script's place.
"""
from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from perception.contract import CYLINDERS
from perception.volume import polygon_mask
from sim.errors import InstabilityError
from sim.hydraulics import chamber_pressures, net_force
from sim.scenario import Scenario, load_scenario
from sim.sensors.proprio import read_lvdt, read_pressure, read_swing
from sim.terrain import cell_centres
from sim.world import CTRL_DT, Command, World

ENV_ID = "ExcavationTwin-v0"
HEIGHTMAP_SOURCES = ("truth", "camera")
G = 9.81                 # m/s^2
HEIGHT_BOUND_M = 2.0     # |height map| bound, m from the scenario's mean ground (the hfield spans -2 / +2.5 m)
LEVER_MIN_M = 0.05       # m: below this horizontal lever of the load the static estimate is held, not updated
STILL_S = 0.25          # s the command must hold still before the static load estimate is updated
LOAD_SMOOTHING = 0.1     # weight of each still tick's estimate in the running load estimate (noise ~1.6 kg a tick)
LOAD_MAX_FACTOR = 3.0    # the load estimate's range: this many heaped buckets of the densest loose material
DERIV_STEP = 1e-4        # rad, central difference of the bucket cylinder's length over its joint angle
BUCKET_GEOM = "bucket"   # the MJCF's bucket geom: the camera's scene holds the bucket with its load itself
MACHINE_BOXES = ("house", "undercarriage")  # MJCF box geoms the bucket must not enter
SLUMP_EVERY = 10         # steps: the bucket's spilled overflow slumps towards its angle of repose this often
SLUMP_MARGIN = 4         # cells round the spilled cells it may slump over (as the dig cycle lets it at each capture)
SLUMP_ITERATIONS = 20    # Jacobi sweeps per slump: a heap flattens over several slumps, which is all the range needs


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi), rad."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def bank_volume(soil, mask_window: tuple[slice, slice, np.ndarray]) -> float:
    """Bank-measure volume of the ground above the datum over a masked window of cells, m^3.

    Loose material counts by its mass over its bank density, so soil carried from one place to another keeps
    its volume whatever it swelled to in between.
    """
    rows, cols, mask = mask_window
    bank = soil.bank_top[rows, cols] - soil.datum
    loose = soil.loose_mass[rows, cols] / soil.rho_bank[soil.loose_mat[rows, cols]]
    return float(((bank + loose) * mask).sum() * soil.cell_area)


def _window(mask: np.ndarray) -> tuple[slice, slice, np.ndarray]:
    """The mask's bounding window (rows, cols) and the mask within it: sums over it skip the empty ground."""
    jj, ii = np.nonzero(mask)
    if len(jj) == 0:
        raise ValueError("region: covers no cell of the terrain")
    r, c = slice(jj.min(), jj.max() + 1), slice(ii.min(), ii.max() + 1)
    return r, c, mask[r, c]


def load_estimate_kg(lk, strokes: np.ndarray, f_bucket_n: float, bucket_mass_kg: float, bucket_com: np.ndarray,
                     load_centre: np.ndarray) -> float | None:
    """Static bucket load (kg) from the bucket cylinder's net force (N) and the measured strokes (m).

    Virtual work about the bucket pin D: F dl/dtheta_k = g (m_b x_b + m_L x_L), x the forward (boom-plane)
    offsets from D of the bucket's centre of mass and of the load's centre (both given in the bucket frame,
    m). None where |x_L| < LEVER_MIN_M (the load hangs under the pin: its weight has no lever).
    """
    q = lk.joint_angles(np.asarray(strokes, float)[None])[0]
    dq = np.array([[0.0, 0.0, DERIV_STEP], [0.0, 0.0, -DERIV_STEP]])
    s = lk.strokes(q + dq)[:, 2]
    dl = (s[0] - s[1]) / (2.0 * DERIV_STEP)   # m/rad: pin-to-pin length = l0 + stroke
    a = float(q.sum())                        # the bucket frame's turn in the boom plane (Ry(-a))
    c, sn = math.cos(a), math.sin(a)
    x_b = c * bucket_com[0] - sn * bucket_com[2]
    x_l = c * load_centre[0] - sn * load_centre[2]
    if abs(x_l) < LEVER_MIN_M:
        return None
    return float((f_bucket_n * dl / G - bucket_mass_kg * x_b) / x_l)


class ExcavationTwinEnv(gym.Env):
    """## Description
    The excavation twin's mini excavator (~1 t, `models/machine.yaml`) on a scenario's height-field soil
    (`sim.world.World`), stepped at the 10 ms control tick. The agent moves the three cylinders and the swing
    by velocity commands; the reward is the soil it moves from the scenario's dig region to its dump spot.

    ## Action Space
    `Box(-1, 1, (4,), float32)`: `[boom, arm, bucket, swing]`. For the cylinders, +1 extends at the pump-flow
    limit `Q/A_head` and -1 retracts at `Q/A_rod` (the machine file's flows and areas, as the stroke servo
    limits them); the swing's +-1 is `hydraulics.swing_speed_max` (rad/s). Each step the velocities times
    10 ms are added to the position command (`Command(strokes, swing)`), the strokes clipped to
    `[0, stroke_max]` (the joint limits coincide with the stroke ends). Actions outside [-1, 1] are clipped.

    ## Observation Space
    `Dict` of float32 arrays:
    - `strokes` (3,): LVDT strokes, m, in [0, stroke_max], with the scenario's LVDT noise.
    - `swing` (1,): swing encoder angle, rad, wrapped to [-pi, pi), with its noise.
    - `pressures` (6,): chamber pressures, MPa, `[boom head, boom rod, arm head, arm rod, bucket head,
      bucket rod]`, in [0, the transducer's full scale]: the proprio sensor's model
      (`sim.hydraulics.chamber_pressures` of the actuator forces, passive side at the return pressure,
      transducer noise, clipping).
    - `command` (4,): the integrated position command `[boom, arm, bucket]` m and swing (wrapped) rad.
    - `bucket_load` (1,): the load in the bucket, kg, estimated from the measured pressures and strokes, not
      the truth (`load_estimate_kg`: static moment balance of the bucket about its pin, the bucket cylinder's
      net force P_H A_H - P_R A_R through the four-bar's dl/dtheta). Updated only once the command has held
      still for 0.25 s (the joints' damping and the accelerations swamp it in motion), smoothed over the still
      ticks, held otherwise and where the load has no lever; 0 at the start; clipped to [0, 3 heaped buckets of
      the densest loose material]. Out of the soil it reads within ~2 kg of the truth (~47 kg full); held
      still in the soil it reads the cutting force as well.
    - `heightmap` (H, W): ground height, m above the scenario's `terrain.ground_z`, clipped to +-2 m, as
      block means over the dig region's bounding box grown by `heightmap_margin_m` (rows along world y,
      columns along x). From the soil itself (`heightmap="truth"`, every step) or from the stereo camera
      (`"camera"`: one frame rendered by `sim/scene.py` with the scenario's noise, in world through its
      nominal mount, the machine's own pixels dropped (a perfect self-filter), rasterised by
      `perception.heightmap.rasterize_heights` on the soil's cells; every `heightmap_period_s`; blocks it
      does not see keep their last value, at first the mean ground).

    ## Rewards
    `r = volume_weight * dV - energy_weight * E - collision_penalty * c - joint_limit_penalty * n`, per step:
    - `dV` (m^3): the step's change of `V = min(V_target_0 - V_target, V_dump - V_dump_0)`, with `V_region`
      the bank-measure volume of the ground over a region (`bank_volume`: bank height above the datum plus
      loose mass over bank density). The target is the scenario's `dig_region` (default: the box around its
      digs); the dump, a disk of `dump_radius_m` around `dump` less the target. Only soil that both left the
      target and arrived in the dump counts; the episode's sum telescopes to its final `V`.
    - `E` (J): hydraulic work of the step, sum over the cylinders of |F v| dt (actuator force times stroke
      velocity, both from the physics).
    - `c`: 1 where the world's MuJoCo contacts hold a machine link against the ground (its collision height
      field, the soil's highest cell every ~6 cm: `sim.excavator.COLLISION_CELL_M`), the bucket's
      bounding-box corners lie inside the house or the undercarriage, or the house's underside is below the
      soil under it; else 0.
    - `n`: how many cylinder commands the step's action pushed past a stroke end (clipped there).
    Defaults: 1000 per m^3 (1 per litre of bank), 1e-4 per J, 0.1 and 0.01 per step.

    ## Starting State
    The machine at the dig cycle's home pose (`sim.cycle.reset_at_home`: bucket curled in, close to the
    house, raised where the ground under it would hold the bucket), settled for 0.5 s; the bucket empty; the
    scenario's ground drawn from a terrain seed: the scenario's own `seed` with `randomize_terrain=False`,
    else one drawn from the environment's generator (or `options={"terrain_seed": k}`). Sensor noise comes
    from a generator seeded by the environment's.

    ## Episode End
    Terminated when the world cannot go on: the physics diverged (`InstabilityError`) or the soil left the
    height field's range (`ValueError`); the step's `info["instability"]` says why and the step costs
    `collision_penalty * 100`. (A full bucket drops its overflow in a ring round its footprint, widened so
    that one tick raises it at most `sim.tool.SPILL_MAX_RISE_M`; every `SLUMP_EVERY` steps the cells spilled
    on slump towards their angle of repose, so a bucket driven through bank no longer stacks it until it
    leaves the height field.)
    `reset()` starts again. Truncated by `gymnasium.make`'s TimeLimit at 6000 steps (60 s
    simulated) unless `max_episode_steps` says otherwise.

    ## Arguments
    - `scenario`: a `Scenario`, a scenario YAML path, or a bundled scenario's name (default `"default"`).
    - `heightmap`: `"truth"` (default) or `"camera"`.
    - `heightmap_shape`: (rows, columns), default (32, 32).
    - `heightmap_margin_m`: grows the dig region's box, m (default 0.3).
    - `heightmap_period_s`: seconds between camera height maps (default 1.0; the truth map is every step).
    - `render_mode`: None or `"rgb_array"` (the stereo camera's left image, (H, W, 3) uint8, its nominal pose).
    - `dump_radius_m`: the dump region's radius, m (default 0.75).
    - `randomize_terrain`: draw each episode's ground from the environment's seed (default True).
    - `sensor_noise`: the scenario's sensor noise on the observations (default True).
    - `volume_weight`, `energy_weight`, `collision_penalty`, `joint_limit_penalty`: the reward's weights (>= 0).

    `info`: `volume_moved_m3` (V), `bank_cut_m3` (bank volume the bucket cut this episode), `energy_j` (this
    step), `collision` (bool), `joint_limit` (n), `load_kg` (the true bucket load, for comparison), `t` (s).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, scenario: Scenario | str | Path = "default", heightmap: str = "truth",
                 heightmap_shape: tuple[int, int] = (32, 32), heightmap_margin_m: float = 0.3,
                 heightmap_period_s: float = 1.0, render_mode: str | None = None, dump_radius_m: float = 0.75,
                 randomize_terrain: bool = True, sensor_noise: bool = True, volume_weight: float = 1000.0,
                 energy_weight: float = 1e-4, collision_penalty: float = 0.1, joint_limit_penalty: float = 0.01):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"{ENV_ID}: render_mode: expected None or 'rgb_array', got {render_mode!r}")
        if heightmap not in HEIGHTMAP_SOURCES:
            raise ValueError(f"{ENV_ID}: heightmap: expected one of {', '.join(HEIGHTMAP_SOURCES)}, got {heightmap!r}")
        shape = tuple(heightmap_shape) if isinstance(heightmap_shape, (tuple, list)) else ()
        if len(shape) != 2 or not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and 1 <= n <= 512
                                      for n in shape):
            raise ValueError(f"{ENV_ID}: heightmap_shape: expected (rows, columns), each 1 to 512, got "
                             f"{heightmap_shape!r}")
        for name, v, lo_open in (("heightmap_margin_m", heightmap_margin_m, False),
                                 ("heightmap_period_s", heightmap_period_s, True),
                                 ("dump_radius_m", dump_radius_m, True),
                                 ("volume_weight", volume_weight, False), ("energy_weight", energy_weight, False),
                                 ("collision_penalty", collision_penalty, False),
                                 ("joint_limit_penalty", joint_limit_penalty, False)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or \
                    (lo_open and v == 0):
                raise ValueError(f"{ENV_ID}: {name}: expected a finite number {'> 0' if lo_open else '>= 0'}, "
                                 f"got {v!r}")
        self.sc = scenario_from(scenario)
        self.render_mode = render_mode
        self.heightmap_source = heightmap
        self.hm_margin = float(heightmap_margin_m)
        self.dump_radius = float(dump_radius_m)
        self.hm_shape = (int(shape[0]), int(shape[1]))
        self.hm_period = max(int(round(heightmap_period_s / CTRL_DT)), 1)
        for name, flag in (("randomize_terrain", randomize_terrain), ("sensor_noise", sensor_noise)):
            if not isinstance(flag, (bool, np.bool_)):   # bool("no") is True: a string would be taken as yes
                raise ValueError(f"{ENV_ID}: {name}: expected True or False, got {flag!r}")
        self.randomize_terrain = bool(randomize_terrain)
        self.sensor_noise = bool(sensor_noise)
        self.weights = (float(volume_weight), float(energy_weight), float(collision_penalty),
                        float(joint_limit_penalty))
        self.world = World(self.sc)
        w = self.world
        self.lk = w.lk
        self.smax = w.servo.smax.copy()
        self.v_out, self.v_in = w.servo.v_out.copy(), w.servo.v_in.copy()
        self.swing_speed = float(w.servo.swing_speed)
        m = w.machine
        self.head_area, self.rod_area = m.cylinder_array("head_area"), m.cylinder_array("rod_area")
        self.p_return = m.hydraulics.return_pressure
        self.p_max = float(self.sc.sensors.pressure_max_pa)
        b = w.ex.body["bucket"]
        self.bucket_mass = float(w.model.body_mass[b])
        self.bucket_com = w.model.body_ipos[b].copy()
        self.load_centre = w.bucket.cavity_centre
        rho_max = max(mat.loose_density for mat in w.materials)
        self.load_max = LOAD_MAX_FACTOR * w.bucket.heaped_m3 * rho_max
        self._regions()
        self._boxes = [w.model.geom(n).id for n in MACHINE_BOXES]
        self._terrain_geom = w.ex.terrain_geom
        ph = np.float32(self.p_max / 1e6)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        smax32 = self.smax.astype(np.float32)
        pi = np.float32(math.pi)
        self.observation_space = spaces.Dict({
            "strokes": spaces.Box(np.zeros(3, np.float32), smax32, (3,), np.float32),
            "swing": spaces.Box(-pi, pi, (1,), np.float32),
            "pressures": spaces.Box(np.float32(0.0), ph, (6,), np.float32),
            "command": spaces.Box(np.array([0, 0, 0, -pi], np.float32), np.array([*smax32, pi], np.float32),
                                  (4,), np.float32),
            "bucket_load": spaces.Box(np.float32(0.0), np.float32(self.load_max), (1,), np.float32),
            "heightmap": spaces.Box(np.float32(-HEIGHT_BOUND_M), np.float32(HEIGHT_BOUND_M), self.hm_shape,
                                    np.float32),
        })
        self._camera = None      # (StereoCamera, MachineModel or None): built on the first camera use
        self._scene = None       # sim.scene.Scene of the current episode's soil
        self._noise_rng = np.random.default_rng(0)
        self._terrain_seed = self.sc.seed
        self._still_ticks = int(round(STILL_S / CTRL_DT))
        self._still = 0
        self._ready = False

    # --- regions ----------------------------------------------------------------------------------
    def _regions(self) -> None:
        """Target (dig region) and dump masks over the soil's cells, and the height map's block labels."""
        sc, lk = self.sc, self.lk
        if sc.dig_region:
            region = sc.dig_region
        else:
            from sim.run import default_dig_region
            region = default_dig_region(lk, sc.digs)
        self.region = [list(map(float, p)) for p in region]
        X, Y = cell_centres(sc.terrain)
        target = polygon_mask(X, Y, self.region)
        dump = (np.hypot(X - sc.dump.x, Y - sc.dump.y) <= self.dump_radius) & ~target
        self.target_window = _window(target)
        self.dump_window = _window(dump)
        # height map: blocks of a box around the region, on the soil's own cells
        p = np.asarray(self.region)
        m = self.hm_margin
        x0, y0 = p[:, 0].min() - m, p[:, 1].min() - m
        x1, y1 = p[:, 0].max() + m, p[:, 1].max() + m
        t = sc.terrain
        cols = np.nonzero((X[0] >= x0) & (X[0] <= x1))[0]
        rows = np.nonzero((Y[:, 0] >= y0) & (Y[:, 0] <= y1))[0]
        if len(cols) < self.hm_shape[1] or len(rows) < self.hm_shape[0]:
            raise ValueError(f"{ENV_ID}: heightmap_shape: {self.hm_shape} blocks over {len(rows)} x {len(cols)} "
                             f"terrain cells: at most one block a cell (use a smaller shape or a larger margin)")
        self.hm_rows, self.hm_cols = slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)
        bj = (np.arange(len(rows)) * self.hm_shape[0]) // len(rows)
        bi = (np.arange(len(cols)) * self.hm_shape[1]) // len(cols)
        self.hm_label = (bj[:, None] * self.hm_shape[1] + bi[None, :]).ravel()
        self.hm_origin = (float(X[0, cols[0]]), float(Y[rows[0], 0]), t.cell, len(cols), len(rows))

    # --- gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """New episode: ground from the terrain seed, machine at home; returns (observation, info)."""
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise ValueError(f"{ENV_ID}: reset: seed: expected None or an integer >= 0, got {seed!r}")
        if options is not None and not isinstance(options, dict):
            raise ValueError(f"{ENV_ID}: reset: options: expected a dict (e.g. {{'terrain_seed': 3}}), got {options!r}")
        super().reset(seed=seed)
        from sim.cycle import reset_at_home
        options = options or {}
        if "terrain_seed" in options:
            ts = options["terrain_seed"]
            if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)) or not 0 <= ts <= 2 ** 32 - 1:
                raise ValueError(f"{ENV_ID}: options.terrain_seed: expected an integer in [0, 2**32-1], got {ts!r}")
            self._terrain_seed = int(ts)
        elif self.randomize_terrain:
            self._terrain_seed = int(self.np_random.integers(0, 2 ** 32 - 1))
        else:
            self._terrain_seed = self.sc.seed
        self._noise_rng = np.random.default_rng(self.np_random.integers(0, 2 ** 63))
        w = self.world
        reset_at_home(w, self._terrain_seed)
        self._scene = None
        self.cmd = w.strokes().clip(0.0, self.smax)
        self.cmd_swing = w.ex.swing()
        self._prev_strokes = w.strokes()
        self._v_target0 = bank_volume(w.soil, self.target_window)
        self._v_dump0 = bank_volume(w.soil, self.dump_window)
        self._moved = 0.0
        self._soil_version = w.soil.version
        self.bank_cut = 0.0
        self._steps = 0
        self._load = 0.0
        self._still = 0
        self._hm = np.zeros(self.hm_shape, np.float32)
        self._hm_version = -1
        self._ready = True
        self._update_heightmap(force=True)
        return self._observation(), self._info(0.0, False, 0)

    def step(self, action):
        """One 10 ms control tick; returns (observation, reward, terminated, truncated, info)."""
        if not self._ready:
            raise RuntimeError(f"{ENV_ID}: call reset() before step()")
        try:
            raw = np.asarray(action, np.float64)
        except (TypeError, ValueError):
            raw = None
        if raw is None or raw.shape not in ((4,), (1, 4)) or not np.isfinite(raw).all():
            raise ValueError(f"{ENV_ID}: action: expected 4 finite numbers in [-1, 1] (boom, arm, bucket, swing), "
                             f"got {action!r}")
        a = np.clip(raw.reshape(4), -1.0, 1.0)
        v = np.where(a[:3] >= 0.0, a[:3] * self.v_out, a[:3] * self.v_in)
        want = self.cmd + v * CTRL_DT
        pushed = int(((want < 0.0) & (a[:3] < 0)).sum() + ((want > self.smax) & (a[:3] > 0)).sum())
        cmd = np.clip(want, 0.0, self.smax)
        moved = np.abs(cmd - self.cmd).max() > 1e-6 or abs(a[3]) * self.swing_speed * CTRL_DT > 1e-6
        self._still = 0 if moved else self._still + 1
        self.cmd = cmd
        self.cmd_swing += float(a[3]) * self.swing_speed * CTRL_DT
        w = self.world
        wv, wcol, wlim = self.weights[1:]
        try:
            rep = w.step(Command(self.cmd.copy(), self.cmd_swing))
        except (InstabilityError, ValueError) as exc:  # diverged, or the soil left the height field's range
            self._ready = False
            info = self._info(0.0, True, pushed)
            info["instability"] = str(exc)
            return self._observation(), -100.0 * wcol, True, False, info
        if rep.cut is not None:
            self.bank_cut += rep.cut.bank_volume
        self._steps += 1
        if self._steps % SLUMP_EVERY == 0 and (win := w.tool.take_spill_window(SLUMP_MARGIN)) is not None:
            # a full bucket drops its overflow round its footprint at every tick; left there, a bucket driven
            # through bank stacks it until the soil leaves the height field. It slumps here, coarsely, as a
            # pour's heap does (sim.tool.release): only the height field's range is at stake, not the last mm
            try:
                w.soil.relax(*win, tol=5e-3, max_iter=SLUMP_ITERATIONS)
            except ValueError as exc:
                self._ready = False
                info = self._info(0.0, True, pushed)
                info["instability"] = str(exc)
                return self._observation(), -100.0 * wcol, True, False, info
        s = w.strokes()
        energy = float(np.abs(w.ex.cylinder_forces() * (s - self._prev_strokes)).sum())  # |F v| dt, J
        self._prev_strokes = s
        d_moved = 0.0
        if w.soil.version != self._soil_version:  # the volumes change only with the soil
            self._soil_version = w.soil.version
            moved = min(self._v_target0 - bank_volume(w.soil, self.target_window),
                        bank_volume(w.soil, self.dump_window) - self._v_dump0)
            d_moved, self._moved = moved - self._moved, moved
        hit = self._collision()
        reward = self.weights[0] * d_moved - wv * energy - wcol * float(hit) - wlim * pushed
        self._update_heightmap()
        obs = self._observation()
        return obs, float(reward), False, False, self._info(energy, hit, pushed)

    def render(self):
        """The stereo camera's left image at its nominal pose, (H, W, 3) uint8; None without render_mode."""
        if self.render_mode != "rgb_array":
            return None
        if not self._ready and self.world.soil is None:
            raise RuntimeError(f"{ENV_ID}: call reset() before render()")
        return self._camera_view().img

    def close(self):
        self._scene = None

    # --- observation ------------------------------------------------------------------------------
    def _observation(self) -> dict:
        w, cfg = self.world, self.sc.sensors
        rng = self._noise_rng
        noise = self.sensor_noise
        strokes = read_lvdt(w.strokes(), self.smax, cfg.lvdt_noise_m if noise else 0.0, rng)
        swing = read_swing(w.ex.swing(), cfg.swing_noise_rad if noise else 0.0, rng)
        ph, pr = chamber_pressures(w.ex.cylinder_forces(), self.head_area, self.rod_area, self.p_return)
        sig = cfg.pressure_noise_pa if noise else 0.0
        ph, pr = read_pressure(ph, sig, self.p_max, rng), read_pressure(pr, sig, self.p_max, rng)
        k = CYLINDERS.index("bucket")
        f = float(net_force(ph[k], pr[k], self.head_area[k], self.rod_area[k]))
        if self._still >= self._still_ticks:  # static balance: only while the machine holds still
            est = load_estimate_kg(self.lk, strokes, f, self.bucket_mass, self.bucket_com, self.load_centre)
            if est is not None:
                est = float(np.clip(est, 0.0, self.load_max))
                first = self._still == self._still_ticks
                self._load = est if first else self._load + LOAD_SMOOTHING * (est - self._load)
        pressures = np.stack([ph, pr], axis=1).reshape(-1) / 1e6  # CYLINDERS x CHAMBERS (head, rod) order
        return {
            "strokes": strokes.astype(np.float32),
            "swing": np.array([wrap_angle(swing)], np.float32),
            "pressures": np.clip(pressures, 0.0, self.p_max / 1e6).astype(np.float32),
            "command": np.array([*self.cmd, wrap_angle(self.cmd_swing)], np.float32),
            "bucket_load": np.array([self._load], np.float32),
            "heightmap": self._hm.copy(),
        }

    def _info(self, energy: float, hit: bool, pushed: int) -> dict:
        w = self.world
        return {"volume_moved_m3": self._moved, "bank_cut_m3": self.bank_cut, "energy_j": energy,
                "collision": bool(hit), "joint_limit": pushed, "load_kg": w.load_kg(), "t": w.t,
                "terrain_seed": self._terrain_seed}

    def _update_heightmap(self, force: bool = False) -> None:
        w = self.world
        if self.heightmap_source == "truth":
            if force or w.soil.version != self._hm_version:
                self._hm_version = w.soil.version
                self._hm = self._blocks(w.soil.height(self.hm_rows, self.hm_cols))
            return
        if force or self._steps % self.hm_period == 0:
            self._hm = self._blocks(self._camera_heights(), keep=self._hm if not force else None)

    def _blocks(self, fine: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        """Block means of a (rows, cols) grid of heights (m, NaN unknown) relative to the mean ground."""
        z = fine.ravel() - self.sc.terrain.ground_z
        ok = np.isfinite(z)
        n = self.hm_shape[0] * self.hm_shape[1]
        cnt = np.bincount(self.hm_label[ok], minlength=n)
        s = np.bincount(self.hm_label[ok], z[ok], minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = s / cnt
        prev = np.zeros(n) if keep is None else keep.ravel().astype(float)
        mean = np.where(cnt > 0, mean, prev)
        return np.clip(mean, -HEIGHT_BOUND_M, HEIGHT_BOUND_M).reshape(self.hm_shape).astype(np.float32)

    # --- camera -----------------------------------------------------------------------------------
    def _camera_view(self):
        """The stereo camera's View of the current scene from its nominal mount (sim.sensors.stereo)."""
        from sim.sensors.stereo import StereoCamera
        w = self.world
        seen = self.sc.sensors.machine_in_view
        if self._camera is None:
            from perception.machine_model import MachineModel
            self._camera = (StereoCamera(self.sc.sensors.stereo),
                            MachineModel(w.model, exclude=(BUCKET_GEOM,)) if seen else None)
        cam, machine = self._camera
        if self._scene is None:
            from sim.scene import Scene
            from sim.world import seed_streams
            texture = np.random.default_rng(seed_streams(self._terrain_seed)["texture"])
            self._scene = Scene(w.soil, w.materials, texture, w.bucket, w.ex.bucket_rgb(), machine)
        self._scene.raycaster()
        if seen:
            self._scene.place_bodies(w)
        return cam.render_scene(self._scene, (cam.R, cam.t), seen)

    def _camera_heights(self) -> np.ndarray:
        """One camera frame (noise and dropouts drawn) rasterised on the height map's soil cells, m (NaN unseen)."""
        from perception.heightmap import Grid, rasterize_heights
        from sim.sensors.stereo import View
        view = self._camera_view()
        cam = self._camera[0]
        if view.on_body is not None:  # a perfect self-filter, as the pipeline's from the joint states
            view = View(view.depth, view.valid & ~view.on_body, view.p_drop, view.img)
        pts, _, _ = cam.measure(view, self._noise_rng)
        world_pts = pts.astype(np.float64) @ cam.R.T + cam.t
        x0, y0, cell, nx, ny = self.hm_origin
        return rasterize_heights(world_pts, Grid(x0, y0, cell, nx, ny)).mean

    # --- penalties --------------------------------------------------------------------------------
    def _collision(self) -> bool:
        """A machine link touching the ground, the bucket inside the house or tracks, or the house in the soil."""
        w = self.world
        d, m = w.ex.data, w.model
        tg = self._terrain_geom
        for k in range(d.ncon):
            c = d.contact[k]
            if c.geom1 == tg or c.geom2 == tg:
                return True
        R, p = w.ex.bucket_frame()
        corners = w.tool.box @ R.T + p
        for g in self._boxes:
            local = (corners - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
            if np.any(np.all(np.abs(local) <= m.geom_size[g], axis=1)):
                return True
        g = self._boxes[0]  # the house's underside against the soil beneath it
        Rh, size = d.geom_xmat[g].reshape(3, 3), m.geom_size[g]
        u = np.array([[sx * size[0], sy * size[1], -size[2]] for sx in (-1, 0, 1) for sy in (-1, 0, 1)])
        under = u @ Rh.T + d.geom_xpos[g]
        h = w.soil.height_at(under[:, :2])
        return bool(np.any(np.isfinite(h) & (h > under[:, 2])))


def scenario_from(scenario: Scenario | str | Path) -> Scenario:
    """A Scenario from itself, a YAML path or a bundled scenario's name (ValueError, one line, if none)."""
    if isinstance(scenario, Scenario):
        return scenario
    if not isinstance(scenario, (str, Path)):
        raise ValueError(f"{ENV_ID}: scenario: expected a Scenario, a YAML path or a bundled scenario name, got "
                         f"{type(scenario).__name__}")
    path = Path(scenario)
    if not path.suffix and not path.exists():
        from models import SCENARIOS_DIR
        path = SCENARIOS_DIR / f"{scenario}.yaml"
        if not path.is_file():
            names = sorted(p.stem for p in SCENARIOS_DIR.glob("*.yaml"))
            raise ValueError(f"{ENV_ID}: scenario: no bundled scenario {str(scenario)!r} (bundled: {', '.join(names)})")
    return load_scenario(path)


gym.register(ENV_ID, entry_point="sim.env:ExcavationTwinEnv", max_episode_steps=6000)
