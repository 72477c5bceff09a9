"""register(): recovers a rigid perturbation of a terrain cloud and reports a poor match as such."""
import numpy as np
import pytest

from perception.registration import register


def terrain(rng, n=60_000):
    xy = rng.uniform(-2, 2, (n, 2))
    z = 0.15 * np.sin(1.7 * xy[:, 0]) * np.cos(1.3 * xy[:, 1]) + 0.05 * np.sin(5 * xy[:, 1] + 1)
    return np.column_stack([xy, z])


def rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_recovers_two_degrees_and_five_centimetres():
    rng = np.random.default_rng(4)
    target = terrain(rng)
    R, t = rot([0.3, 1.0, 0.5], 2.0), np.array([0.03, -0.03, 0.025])
    source = (target - t) @ R  # target = R source + t
    source = source + rng.normal(0, 0.002, source.shape)
    r = register(source, target, max_distance=0.15, voxel=0.03)
    ang = np.degrees(np.arccos(np.clip((np.trace(r.transform[:3, :3].T @ R) - 1) / 2, -1, 1)))
    assert ang <= 0.1
    assert np.linalg.norm(r.transform[:3, 3] - t) <= 0.005
    assert r.fitness > 0.9 and r.rmse < 0.02  # point-to-point residual between 3 cm voxel samples


def test_unrelated_clouds_have_poor_fitness():
    rng = np.random.default_rng(6)
    a = terrain(rng)
    b = a + [0.0, 0.0, 1.0]  # a metre apart: nothing corresponds within the search distance
    r = register(a, b, max_distance=0.05)
    assert r.fitness < 0.1


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown method"):
        register(np.zeros((20, 3)), np.zeros((20, 3)), method="magic")
    with pytest.raises(ValueError, match="source"):
        register(np.zeros((3, 3)), np.zeros((20, 3)))
