"""The Kalman filter's default path (no `ds` given) against the thesis's recursion, REFERENCE.md §3.

The covariance grows by ``Q_odom * |ds|`` with ds the distance the odometry measured, in metres: the
length of the position increment, ``hypot(dx, dy)``. A heading change is not distance. The reference
below is written from the formulas (5.41-5.42, A = B = C = I3), with full (non-diagonal) covariances,
random increments that turn as well as drive, and several robots at once.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from atrgen.sim.kalman import KalmanFilter
from atrgen.sim.sensors import Q_ODOM


def _spd(rng: np.random.Generator, scale: float) -> np.ndarray:
    """A random symmetric positive definite 3x3 matrix with off-diagonal terms, of size ~scale."""
    a = rng.normal(size=(3, 3))
    return scale * (a @ a.T + 0.1 * np.eye(3))


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


def _reference_step(x, P, Q, R, dx, z):
    """One predict + update of one robot, from the formulas (plain loops, no shortcuts)."""
    ds = math.sqrt(dx[0] ** 2 + dx[1] ** 2)  # travelled distance: position increment only
    x_pred = x + dx
    P_pred = P + Q * ds
    K = P_pred @ np.linalg.inv(P_pred + R)
    innovation = z - x_pred
    innovation[2] = _wrap(innovation[2])
    return x_pred + K @ innovation, (np.eye(3) - K) @ P_pred, P_pred


@pytest.mark.parametrize("seed", range(20))
def test_default_ds_is_the_position_increment_with_full_covariances(seed):
    rng = np.random.default_rng(seed)
    n = 3
    x0 = rng.normal(size=(n, 3))
    P0 = _spd(rng, 1e-3)
    Q = _spd(rng, 1e-6)
    R = _spd(rng, 1e-4)
    kf = KalmanFilter(x0, p0=P0, q_per_metre=Q, r=R)
    xs = [x0[i].copy() for i in range(n)]
    Ps = [P0.copy() for _ in range(n)]
    for _ in range(10):
        # Increments that drive a few cm and turn by up to a radian (the turn must not count).
        dx = np.column_stack([rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n), rng.uniform(-1.0, 1.0, n)])
        z = np.array([xs[i] + dx[i] for i in range(n)]) + rng.normal(scale=0.01, size=(n, 3))
        kf.predict(dx)
        for i in range(n):
            P_pred = Ps[i] + Q * math.hypot(dx[i, 0], dx[i, 1])
            np.testing.assert_allclose(kf.P[i], P_pred, rtol=1e-12, atol=0)
        kf.update(z)
        for i in range(n):
            xs[i], Ps[i], _ = _reference_step(xs[i], Ps[i], Q, R, dx[i], z[i])
            np.testing.assert_allclose(kf.x[i], xs[i], rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(kf.P[i], Ps[i], rtol=1e-8, atol=1e-16)


def test_a_turn_on_the_spot_does_not_grow_the_covariance():
    """Pure rotation: ds = 0, so P is unchanged by the prediction (the thesis's Q_odom * |ds|)."""
    rng = np.random.default_rng(7)
    P0 = _spd(rng, 1e-3)
    kf = KalmanFilter(np.zeros((2, 3)), p0=P0, q_per_metre=Q_ODOM)
    kf.predict([[0.0, 0.0, 1.2], [0.0, 0.0, -3.0]])
    np.testing.assert_array_equal(kf.P, np.broadcast_to(P0, (2, 3, 3)))
    # And driving 0.3 m east and 0.4 m north is 0.5 m whatever the turn.
    kf.predict([[0.3, 0.4, 2.5], [-0.3, -0.4, 0.0]])
    np.testing.assert_allclose(kf.P, np.broadcast_to(P0 + 0.5 * Q_ODOM, (2, 3, 3)), rtol=1e-13)


def test_an_explicit_ds_overrides_the_increment_length():
    rng = np.random.default_rng(3)
    P0, Q = _spd(rng, 1e-3), _spd(rng, 1e-6)
    kf = KalmanFilter(np.zeros((1, 3)), p0=P0, q_per_metre=Q)
    kf.predict([[0.3, 0.4, 0.0]], ds=[-0.25])  # |ds| is used: odometry driving backwards
    np.testing.assert_allclose(kf.P[0], P0 + 0.25 * Q, rtol=1e-13)
