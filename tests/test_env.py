"""ExcavationTwin-v0 (sim/env.py): gymnasium's checker, seeded replay, action scaling, reward terms, vector envs."""
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim.env  # noqa: F401  (registers ExcavationTwin-v0)
from sim.env import ENV_ID, ExcavationTwinEnv, bank_volume
from sim.world import CTRL_DT


@pytest.fixture(scope="module")
def env():
    e = ExcavationTwinEnv()
    yield e
    e.close()


def test_registered_and_passes_check_env():
    made = gym.make(ENV_ID)
    assert made.spec.id == ENV_ID and made.spec.max_episode_steps == 6000
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(made.unwrapped)
    ours = [str(w.message) for w in caught if "gymnasium" in str(w.filename) or "env_checker" in str(w.message)]
    assert not ours, ours


def test_seeded_reset_replays_the_episode_exactly():
    rng = np.random.default_rng(5)
    actions = np.clip(rng.normal(0, 0.6, (120, 4)), -1, 1).astype(np.float32)

    def episode(seed):
        e = ExcavationTwinEnv()
        obs, info = e.reset(seed=seed)
        out = [obs]
        rewards = []
        for a in actions:
            obs, r, *_ = e.step(a)
            out.append(obs)
            rewards.append(r)
        return out, rewards, info["terrain_seed"]

    a, ra, sa = episode(11)
    b, rb, sb = episode(11)
    c, _, sc = episode(12)
    assert sa == sb and sa != sc
    assert ra == rb
    for oa, ob in zip(a, b):
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
    assert not np.array_equal(a[0]["heightmap"], c[0]["heightmap"])  # another seed, another ground


def test_action_scaling_follows_the_flow_limits_and_clips(env):
    obs, _ = env.reset(seed=0)
    w = env.world
    c0 = obs["command"].astype(float)
    obs, *_ = env.step(np.array([1.0, -1.0, 0.5, 1.0], np.float32))
    c1 = obs["command"].astype(float)
    np.testing.assert_allclose(c1[0] - c0[0], w.servo.v_out[0] * CTRL_DT, rtol=1e-4)   # extend at Q / A_head
    np.testing.assert_allclose(c1[1] - c0[1], -w.servo.v_in[1] * CTRL_DT, rtol=1e-4)   # retract at Q / A_rod
    np.testing.assert_allclose(c1[2] - c0[2], 0.5 * w.servo.v_out[2] * CTRL_DT, rtol=1e-4)
    np.testing.assert_allclose(c1[3] - c0[3], w.servo.swing_speed * CTRL_DT, rtol=1e-4)
    obs, *_ = env.step(np.array([7.0, 0.0, 0.0, 0.0], np.float32))  # clipped to +1
    np.testing.assert_allclose(obs["command"][0] - c1[0], w.servo.v_out[0] * CTRL_DT, rtol=1e-4)
    for _ in range(300):  # the boom's command stops at its stroke end
        obs, *_ = env.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    assert obs["command"][0] == pytest.approx(w.servo.smax[0], abs=1e-7)


def test_joint_limit_push_is_penalised(env):
    env.reset(seed=0)
    # bucket curled in at home: drive the bucket cylinder to its end, then keep pushing
    for _ in range(400):
        _, r, _, _, info = env.step(np.array([0.0, 0.0, 1.0, 0.0], np.float32))
    assert info["joint_limit"] == 1
    _, r_push, _, _, info = env.step(np.array([0.0, 0.0, 1.0, 0.0], np.float32))
    _, r_hold, _, _, info_hold = env.step(np.zeros(4, np.float32))
    assert info["joint_limit"] == 1 and info_hold["joint_limit"] == 0
    assert r_push < r_hold - 0.5 * env.weights[3]


def test_moving_soil_from_target_to_dump_is_positive_volume(env):
    env.reset(seed=0)
    s = env.world.soil
    rows_t, cols_t, mask_t = env.target_window
    rows_d, cols_d, mask_d = env.dump_window
    # carry 0.01 m3 of bank by hand: lower the target's bank, add the mass as loose soil on the dump
    jt, it = np.nonzero(mask_t)
    jd, id_ = np.nonzero(mask_d)
    jt, it = jt[:100] + rows_t.start, it[:100] + cols_t.start
    jd, id_ = jd[:100] + rows_d.start, id_[:100] + cols_d.start
    dz = 0.01 / (100 * s.cell_area)
    rho = s.rho_bank[s.bank_mat[jt, it]]
    before_t, before_d = bank_volume(s, env.target_window), bank_volume(s, env.dump_window)
    s.bank_top[jt, it] -= dz
    s.deposit(jd, id_, np.ones(len(jd)), float((rho * dz * s.cell_area).sum()), int(s.bank_mat[jt[0], it[0]]))
    assert before_t - bank_volume(s, env.target_window) == pytest.approx(0.01, rel=1e-9)
    assert bank_volume(s, env.dump_window) - before_d == pytest.approx(0.01, rel=1e-6)
    _, r, _, _, info = env.step(np.zeros(4, np.float32))
    assert info["volume_moved_m3"] == pytest.approx(0.01, rel=1e-6)
    assert r > 0.9 * env.weights[0] * 0.01
    # and back: soil taken from the dump into the target undoes it
    s.deposit(jt, it, np.ones(len(jt)), float((rho * dz * s.cell_area).sum()), int(s.bank_mat[jt[0], it[0]]))
    _, r_back, _, _, info = env.step(np.zeros(4, np.float32))
    assert info["volume_moved_m3"] == pytest.approx(0.0, abs=1e-6) and r_back < 0


def test_energy_is_paid_for_motion(env):
    env.reset(seed=0)
    _, r_still, _, _, i_still = env.step(np.zeros(4, np.float32))
    for _ in range(20):
        _, r_move, _, _, i_move = env.step(np.array([1.0, 0.0, 0.0, 0.0], np.float32))
    assert i_move["energy_j"] > 10.0 * max(i_still["energy_j"], 1e-9) and r_move < 0


def test_collision_with_the_machine_is_flagged(env):
    env.reset(seed=0)
    _, r_free, _, _, info = env.step(np.zeros(4, np.float32))
    assert not info["collision"]
    w = env.world
    # the bucket curled back into the tracks, low in front of the machine (reachable within the limits)
    q = w.lk.angles_from_tip(np.array([[0.4, -0.35]]), np.radians(-220.0))
    assert np.isfinite(q).all() and w.lk.within_limits(q)[0]
    w.ex.set_pose(0.0, q[0])
    assert env._collision()


def test_async_vector_env_steps():
    venv = gym.vector.AsyncVectorEnv([lambda: gym.make(ENV_ID) for _ in range(2)])
    try:
        obs, _ = venv.reset(seed=[1, 2])
        assert obs["strokes"].shape == (2, 3) and obs["heightmap"].shape == (2, 32, 32)
        for _ in range(3):
            obs, r, term, trunc, info = venv.step(venv.action_space.sample())
        assert r.shape == (2,) and np.isfinite(r).all() and not term.any()
        assert not np.array_equal(obs["heightmap"][0], obs["heightmap"][1])
    finally:
        venv.close()


def test_rgb_array_render_and_camera_heightmap():
    e = ExcavationTwinEnv(render_mode="rgb_array", heightmap="camera")
    obs, _ = e.reset(seed=0)
    img = e.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[:2] == (e.sc.sensors.stereo.height, e.sc.sensors.stereo.width) and img.std() > 5
    truth = ExcavationTwinEnv(heightmap="truth")
    ot, _ = truth.reset(seed=0)
    d = obs["heightmap"] - ot["heightmap"]
    assert np.sqrt(np.mean(d ** 2)) < 0.02   # the camera's map is the ground's within its noise
    assert ExcavationTwinEnv().render() is None


@pytest.mark.parametrize("kw, field", [
    ({"heightmap": "lidar"}, "heightmap"), ({"render_mode": "human"}, "render_mode"),
    ({"heightmap_shape": (0, 3)}, "heightmap_shape"), ({"dump_radius_m": -1.0}, "dump_radius_m"),
    ({"energy_weight": float("nan")}, "energy_weight"), ({"scenario": "no_such_scenario"}, "scenario"),
    ({"heightmap_shape": (400, 400)}, "heightmap_shape"),
])
def test_bad_arguments_are_one_line_value_errors(kw, field):
    with pytest.raises(ValueError) as exc:
        ExcavationTwinEnv(**kw)
    msg = str(exc.value)
    assert "\n" not in msg and field in msg and msg.startswith(ENV_ID)


def test_a_random_policy_no_longer_stacks_the_soil_out_of_the_height_field():
    """Seed 0's random actions drove a full bucket through bank and the overflow ring left the height field at
    step 488 (terminated). Spilled overflow now spreads and slumps: the episode goes on, the soil stays low."""
    e = ExcavationTwinEnv()
    e.reset(seed=0)
    rng = np.random.default_rng(0)
    top0 = float(e.world.soil.height().max())
    for k in range(1500):
        _, _, term, _, info = e.step(rng.uniform(-1, 1, 4))
        assert not term, (k, info.get("instability"))
    assert e.world.tool.widened_spills > 0                     # the case arose
    assert float(e.world.soil.height().max()) < top0 + 0.8     # no spike metres high
    e.close()


def test_the_scripted_dig_policy_moves_the_built_in_cycles_volume_within_10_percent(capsys):
    """experiments/scripted_dig_policy.py on one dig of the default scenario: its exit code is the 10 % check."""
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "experiments" / "scripted_dig_policy.py"
    spec = importlib.util.spec_from_file_location("scripted_dig_policy", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    code = mod.main(["default", "--digs", "1"])
    text = capsys.readouterr().out
    line = next(l for l in text.splitlines() if l.startswith("moved volume"))
    pct = float(line.split("cycle ")[1].split("%")[0])
    assert code == 0 and abs(pct) <= 10.0, text
    import re
    moved = [float(re.findall(r"-?\d+\.\d+", l)[0]) for l in text.splitlines()
             if l.startswith(("scripted policy", "built-in"))]
    assert len(moved) == 2 and min(moved) > 0.005, text    # both really moved soil (1 dig: ~0.02 m^3)


@pytest.mark.parametrize("action", [[np.inf, 0, 0, 0], [0, 0, 0], 0.5, None, "abcd", {"a": 1}, [1j, 0, 0, 0],
                                    [[0, 0], [0, 0]]])
def test_a_bad_action_is_one_valueerror_naming_it(env, action):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"ExcavationTwin-v0: action: expected 4 finite numbers") as exc:
        env.step(action)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("kw, field", [({"seed": -1}, "seed"), ({"seed": "a"}, "seed"), ({"seed": 1.5}, "seed"),
                                       ({"options": 5}, "options"), ({"options": "abc"}, "options")])
def test_bad_reset_arguments_are_one_valueerror_naming_them(env, kw, field):
    with pytest.raises(ValueError, match=rf"ExcavationTwin-v0: reset: {field}: expected"):
        env.reset(**kw)


@pytest.mark.parametrize("kw", [{"randomize_terrain": "no"}, {"sensor_noise": "false"}])
def test_a_string_for_a_flag_is_refused_not_read_as_true(kw):
    with pytest.raises(ValueError, match=f"{next(iter(kw))}: expected True or False"):
        ExcavationTwinEnv(**kw)
