"""register() on numpy arrays: the right transform, its fields, and errors."""

import numpy as np
import pytest

import matchpolicy as mp


def box_surface(rng, size, n):
    """Points on the surface of an axis-aligned box centred at 0."""
    size = np.asarray(size, float)
    faces = rng.integers(0, 6, n)
    p = (rng.random((n, 3)) - 0.5) * size
    axis = faces // 2
    p[np.arange(n), axis] = np.where(faces % 2 == 0, -0.5, 0.5) * size[axis]
    return p


def part(seed=0):
    """An asymmetric part: a 9 x 6 x 3 cm block with a 3 cm post off centre."""
    rng = np.random.default_rng(seed)
    body = box_surface(rng, [0.09, 0.06, 0.03], 6000)
    post = box_surface(rng, [0.02, 0.02, 0.03], 1500) + [0.025, 0.015, 0.03]
    return np.vstack([body, post])


def rotation(axis, degrees):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k


def test_recovers_a_known_transform():
    target = part()
    r_true = rotation([0.3, -0.5, 1.0], 50)
    t_true = np.array([0.04, -0.02, 0.01])
    # source = T^-1 target: registering it onto target must give T.
    source = (target - t_true) @ r_true
    res = mp.register(source, target, seed=3)
    m = res.transform
    assert m.shape == (4, 4)
    assert np.allclose(m[3], [0, 0, 0, 1])
    angle = np.degrees(np.arccos(np.clip((np.trace(m[:3, :3].T @ r_true) - 1) / 2, -1, 1)))
    assert angle < 1.0, angle
    assert np.linalg.norm(m[:3, 3] - t_true) < 0.002
    assert res.fitness > 0.9
    assert 0 <= res.inlier_rmse < 0.004
    assert res.timings_ms and all(v >= 0 for v in res.timings_ms.values())
    assert "fitness" in repr(res)


def test_float32_and_colours_are_accepted():
    target = part(1).astype(np.float32)
    source = target + np.float32(0.003)
    colors = np.tile(np.array([[200, 30, 30]], np.uint8), (len(target), 1))
    a = mp.register(source, target, source_colors=colors, target_colors=colors)
    b = mp.register(source, target, source_colors=colors / 255.0, target_colors=colors / 255.0)
    assert np.abs(a.transform[:3, 3] + 0.003).max() < 0.0015
    # uint8 and the same colours as floats in [0, 1] are the same input.
    assert np.array_equal(a.transform, b.transform)
    # numpy's default integers are 0-255 too, not floats to clamp.
    c = mp.register(source, target, source_colors=colors.astype(np.int64), target_colors=colors.astype(np.int64))
    assert np.array_equal(a.transform, c.transform)
    with pytest.raises(ValueError, match="0-255"):
        mp.register(source, target, source_colors=colors.astype(np.int64) + 100)


def test_same_seed_same_result():
    target = part(2)
    source = (target - [0.01, 0.0, 0.0]) @ rotation([0, 0, 1], 30)
    a = mp.register(source, target, seed=7)
    b = mp.register(source, target, seed=7)
    assert np.array_equal(a.transform, b.transform)


def test_bad_inputs_are_python_errors():
    with pytest.raises(ValueError, match="source"):
        mp.register(np.zeros((10, 2)), part())
    with pytest.raises(ValueError, match="target_colors"):
        mp.register(part(), part(), target_colors=np.zeros((5, 3), np.uint8))
    with pytest.raises(mp.MatchPolicyError, match="empty|points"):
        mp.register(np.zeros((0, 3)), part())
    with pytest.raises(mp.MatchPolicyError, match="voxel"):
        mp.register(part(), part(), voxel=-1.0)
