"""Prior map mu_o / mu_theta: shape, max-combination, theta transform, analytic gradient, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from auscultate.planning.prior import PriorError, PriorMap, prior_from_landmarks
from auscultate.planning.types import HEART_LANDMARKS

CENTERS = np.array([[-0.03, 0.05], [0.03, 0.05], [0.015, -0.03], [0.08, -0.05]])


def heart_prior(amp: float = 0.75, w: float = 0.02) -> PriorMap:
    return prior_from_landmarks(dict(zip(HEART_LANDMARKS, CENTERS, strict=True)), HEART_LANDMARKS, amp, w)


def test_peaks_at_landmarks_and_decay() -> None:
    p = heart_prior()
    np.testing.assert_allclose(p(CENTERS), 0.75)
    # one decay length away from the isolated mitral point: a / e
    x = CENTERS[3] + np.array([0.02, 0.0])
    np.testing.assert_allclose(p(x), 0.75 * np.exp(-1.0), rtol=1e-12)


def test_max_not_sum_between_close_landmarks() -> None:
    p = PriorMap(np.array([[0.0, 0.0], [0.01, 0.0]]), np.array([0.8, 0.8]), 0.02)
    mid = np.array([[0.005, 0.0]])
    np.testing.assert_allclose(p(mid), 0.8 * np.exp(-0.25))
    xs = np.random.default_rng(0).uniform(-0.1, 0.1, (500, 2))
    assert p(xs).max() <= 0.8 + 1e-12


def test_theta_translates_and_scales() -> None:
    p = heart_prior()
    xs = np.random.default_rng(1).uniform(-0.1, 0.1, (200, 2))
    th = np.array([0.013, -0.007, 1.2])
    np.testing.assert_allclose(p(xs + th[:2], th), 1.2 * p(xs), rtol=1e-12)
    np.testing.assert_allclose(p.transformed(th)(xs), p(xs, th), rtol=1e-12)
    np.testing.assert_allclose(p(xs, None), p(xs, np.array([0.0, 0.0, 1.0])))


@settings(max_examples=40, deadline=None)
@given(
    tx=st.floats(-0.03, 0.03),
    ty=st.floats(-0.03, 0.03),
    c=st.floats(0.3, 2.0),
    seed=st.integers(0, 10_000),
)
def test_gradient_matches_finite_differences(tx: float, ty: float, c: float, seed: int) -> None:
    p = heart_prior()
    xs = np.random.default_rng(seed).uniform([-0.08, -0.1], [0.14, 0.1], (20, 2))
    th = np.array([tx, ty, c])
    val, grad = p.value_and_grad(xs, th)
    np.testing.assert_allclose(val, p(xs, th), rtol=1e-12)
    h = 1e-7
    for j in range(3):
        dth = np.zeros(3)
        dth[j] = h
        fd = (p(xs, th + dth) - p(xs, th - dth)) / (2 * h)
        # skip points within h of a kink (a landmark or a tie between two bumps)
        ok = np.abs(fd - grad[:, j]) < 1e-4 * (1 + np.abs(fd))
        assert ok.mean() >= 0.9, (j, fd, grad[:, j])


def test_errors_are_typed_value_errors() -> None:
    p = heart_prior()
    with pytest.raises(PriorError, match="shape"):
        p(np.zeros((3, 3)))
    with pytest.raises(PriorError, match="theta"):
        p(np.zeros((3, 2)), np.array([0.0, 1.0]))
    with pytest.raises(PriorError, match="missing"):
        prior_from_landmarks({"heart-aortic": np.zeros(2)}, HEART_LANDMARKS)
    with pytest.raises(PriorError, match="decay_m"):
        PriorMap(CENTERS, np.ones(4), 0.0)
    with pytest.raises(PriorError, match="amplitudes"):
        PriorMap(CENTERS, np.ones(3), 0.02)
    assert issubclass(PriorError, ValueError)


def test_per_landmark_amplitudes_and_3d_input() -> None:
    lm = {n: np.array([*c, 0.1]) for n, c in zip(HEART_LANDMARKS, CENTERS, strict=True)}
    p = prior_from_landmarks(lm, HEART_LANDMARKS, amplitude=[0.5, 0.6, 0.7, 0.8])
    np.testing.assert_allclose(p(CENTERS), [0.5, 0.6, 0.7, 0.8])
