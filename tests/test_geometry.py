"""Geometry: quaternion helpers, hand-computed tables and properties."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nbv import geometry as g

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 1e-3
)


def test_zero_quaternion_is_identity_not_nan():
    q = g.normalize_quat(np.zeros(4))
    assert np.allclose(q, [0, 0, 0, 1])
    assert np.all(np.isfinite(g.normalize_quat(np.zeros((3, 4)))))


@pytest.mark.parametrize(
    ("axis", "angle_deg", "point", "expected"),
    [
        ((0, 0, 1), 90, (1, 0, 0), (0, 1, 0)),
        ((1, 0, 0), 180, (0, 1, 0), (0, -1, 0)),
        ((0, 1, 0), 90, (0, 0, 1), (1, 0, 0)),
    ],
)
def test_rotation_table(axis, angle_deg, point, expected):
    q = g.axis_angle_to_quat(np.array(axis, float), np.radians(angle_deg))
    assert np.allclose(g.quat_to_matrix(q) @ np.array(point, float), expected, atol=1e-12)
    assert g.quat_angle_deg(q, g.IDENTITY_QUAT) == pytest.approx(angle_deg)


@settings(max_examples=50, deadline=None)
@given(quats, quats)
def test_multiply_matches_matrices(a, b):
    a, b = g.normalize_quat(np.array(a)), g.normalize_quat(np.array(b))
    assert np.allclose(
        g.quat_to_matrix(g.quat_multiply(a, b)),
        g.quat_to_matrix(a) @ g.quat_to_matrix(b),
        atol=1e-9,
    )
    assert g.quat_angle_deg(a, a) == pytest.approx(0.0, abs=1e-4)
    assert 0.0 <= g.quat_angle_deg(a, b) <= 180.0


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-2, 2, allow_nan=False), min_size=4, max_size=4),
    quats,
    st.lists(st.floats(0, 1, allow_nan=False), min_size=2, max_size=40),
    st.integers(0, 39),
)
def test_one_quaternion_fast_paths_give_the_batch_paths_numbers(q, r, probs, target):
    """normalize_quat, quat_angle_deg, quat_to_matrix and confidence_difference take a scalar
    path for one quaternion / one view (the env's step): bit for bit the batch path's numbers
    (a run's numbers do not change with the speed-up)."""
    from nbv.classifier.metrics import confidence_difference

    one, row = np.array(q), np.array([q])
    assert np.array_equal(g.normalize_quat(one), g.normalize_quat(row)[0])
    assert np.array_equal(g.quat_to_matrix(one), g.quat_to_matrix(row)[0])
    assert g.quat_angle_deg(one, np.array(r)) == g.quat_angle_deg(row, np.array([r]))[0]
    p, k = np.array(probs), target % len(probs)
    assert confidence_difference(p, k) == confidence_difference(p[None], np.array([k]))[0]


def test_uniform_sampler_is_uniform():
    q = g.random_quat_uniform(np.random.default_rng(0), 20000)
    assert np.allclose(np.linalg.norm(q, axis=1), 1)
    # for uniform rotations the rotation angle has density (1 - cos t) / pi: mean = pi/2 + 2/pi
    angles = np.radians(g.quat_angle_deg(q, np.tile(g.IDENTITY_QUAT, (len(q), 1))))
    assert angles.mean() == pytest.approx(np.pi / 2 + 2 / np.pi, abs=0.02)
    # the image of the z axis is uniform on the sphere: each coordinate has mean 0, variance 1/3
    z = g.quat_to_matrix(q)[:, :, 2]
    assert np.allclose(z.mean(0), 0, atol=0.02)
    assert np.allclose(z.var(0), 1 / 3, atol=0.02)


def test_poses_in_box_and_seeded():
    lo, hi = np.array([0.4, 0.22, 0.5]), np.array([0.8, 0.32, 0.6])
    a = g.sample_poses(np.random.default_rng(1), 100, lo, hi)
    b = g.sample_poses(np.random.default_rng(1), 100, lo, hi)
    c = g.sample_poses(np.random.default_rng(2), 100, lo, hi, sampler="paper")
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    for p in (a, c):
        assert np.all(p[:, :3] >= lo) and np.all(p[:, :3] <= hi)
        assert np.allclose(np.linalg.norm(p[:, 3:], axis=1), 1)
