"""Unit tests of the simulation's models: plant, sensors, Kalman filter (no cargo, no solver)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from atrgen.sim.kalman import P0, KalmanFilter
from atrgen.sim.plant import body_speeds, euler_step, formation_step, unicycle_step, wheel_speeds
from atrgen.sim.sensors import Q_ODOM, R_PHOTO, Odometry, Photogrammetry, wrap_angle


def arc_by_geometry(x: tuple[float, float, float], v: float, w: float, ts: float) -> np.ndarray:
    """Rotate the robot about its instantaneous centre of curvature (no use of 3.7's algebra)."""
    X, Y, phi = x
    radius = v / w
    cx, cy = X - radius * math.sin(phi), Y + radius * math.cos(phi)  # centre: left of the heading for w > 0
    a = w * ts
    rx, ry = X - cx, Y - cy
    return np.array([cx + rx * math.cos(a) - ry * math.sin(a), cy + rx * math.sin(a) + ry * math.cos(a), phi + a])


@pytest.mark.parametrize(
    "x, v, w, ts",
    [
        ((0.0, 0.0, 0.0), 0.2, 0.25, 0.01),
        ((1.3, -0.4, 2.1), 0.7, -3.0, 0.05),
        ((-2.0, 5.0, -1.0), -0.3, 10.0, 0.2),
        ((0.1, 0.2, 3.1), 1.0, 0.5, 1.0),
    ],
)
def test_exact_step_matches_the_circular_arc(x, v, w, ts):
    got = unicycle_step(np.array(x), np.array([v, w]), ts)
    np.testing.assert_allclose(got, arc_by_geometry(x, v, w, ts), rtol=0, atol=1e-12)


def test_exact_step_keeps_the_turning_radius_and_the_arc_length():
    # Over a full circle the robot comes back where it started.
    x = np.array([0.3, 0.4, 0.5])
    v, w = 0.2, 0.25
    ts = 2 * math.pi / w / 100
    y = x.copy()
    for _ in range(100):
        y = unicycle_step(y, np.array([v, w]), ts)
    np.testing.assert_allclose(y[:2], x[:2], atol=1e-12)
    assert y[2] == pytest.approx(x[2] + 2 * math.pi, abs=1e-12)


@pytest.mark.parametrize("w", [1e-3, 1e-6, 1e-9, 1e-12, 0.0, -1e-7])
def test_exact_step_tends_to_euler_as_omega_goes_to_zero(w):
    x = np.array([1.0, 2.0, 0.7])
    u = np.array([0.5, w])
    ts = 0.1
    # The two steps differ by the heading change inside the step: |ΔX| <= v ts * |w| ts / 2.
    bound = abs(u[0]) * ts * abs(w) * ts / 2 + 1e-15
    diff = np.abs(unicycle_step(x, u, ts) - euler_step(x, u, ts))
    assert np.all(diff[:2] <= bound)
    assert diff[2] == 0.0


def test_euler_is_used_when_not_turning():
    x = np.array([1.0, 2.0, 0.7])
    u = np.array([0.5, 0.0])
    expected = np.array([1.0 + 0.05 * math.cos(0.7), 2.0 + 0.05 * math.sin(0.7), 0.7])
    np.testing.assert_array_equal(unicycle_step(x, u, 0.1), euler_step(x, u, 0.1))
    np.testing.assert_allclose(unicycle_step(x, u, 0.1), expected, atol=1e-15)


def test_two_robots_step_at_once_like_one_by_one():
    x = np.array([0.0, 0.0, 0.3, 0.5, -0.1, 0.2])
    u = np.array([0.2, 0.5, 0.1, 0.0])
    both = formation_step(x, u, 0.01)
    np.testing.assert_allclose(both[:3], arc_by_geometry(tuple(x[:3]), 0.2, 0.5, 0.01), atol=1e-14)
    np.testing.assert_allclose(both[3:], euler_step(x[3:], u[2:], 0.01), atol=1e-15)
    with pytest.raises(ValueError, match=r"shape \(3n,\) and an input of shape \(2n,\).*got \(5,\), \(4,\)"):
        formation_step(x[:5], u, 0.01)


def test_wheel_conversions_follow_3_5_and_invert():
    vr, vl = wheel_speeds(0.2, 0.5, 0.4)
    assert (float(vr), float(vl)) == pytest.approx((0.3, 0.1))
    v, w = body_speeds(vr, vl, 0.4)
    assert (float(v), float(w)) == pytest.approx((0.2, 0.5))


# -- sensors ------------------------------------------------------------------------------------


def test_wrap_angle_maps_into_minus_pi_pi():
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi / 2, -7.0, 13.0])
    w = wrap_angle(a)
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert w[2] == pytest.approx(math.pi)


def test_covariances_are_the_thesis_values():
    np.testing.assert_allclose(np.diag(Q_ODOM), [0.1 / 764**2, 0.1 / 764**2, 0.1745 / 764**2])
    np.testing.assert_allclose(np.diag(R_PHOTO), [1 / 223**2, 1 / 265**2, 1 / 569**2])


def test_odometry_noise_scales_with_the_distance_driven():
    rng = np.random.default_rng(1)
    odo = Odometry(rng)
    n = 40000
    before = np.zeros((n, 3))
    after = np.tile([0.002, 0.0, 0.0], (n, 1))
    ds = np.full(n, 0.5)
    noise = odo.measure(before, after, ds) - (after - before)
    cov = np.cov(noise.T)
    # Sample covariance of n normal draws: relative standard error sqrt(2/n) ~ 0.7 %; allow 4 %.
    np.testing.assert_allclose(np.diag(cov), 0.5 * np.diag(Q_ODOM), rtol=0.04)
    assert abs(cov[0, 1]) < 0.04 * 0.5 * Q_ODOM[0, 0]
    np.testing.assert_array_equal(odo.measure(before[:3], after[:3], np.zeros(3)), after[:3])
    quiet = Odometry(rng, noise=False)
    np.testing.assert_array_equal(quiet.measure(before[:3], after[:3], ds[:3]), after[:3])


def test_photogrammetry_noise_has_r_photo_and_a_wrapped_angle():
    rng = np.random.default_rng(2)
    cam = Photogrammetry(rng)
    n = 40000
    x = np.tile([1.0, -2.0, math.pi - 1e-4], (n, 1))
    z = cam.measure(x)
    assert np.all(z[:, 2] <= math.pi) and np.all(z[:, 2] > -math.pi)
    err = z - x
    err[:, 2] = wrap_angle(err[:, 2])
    # The mean of n draws has standard error sigma / sqrt(n): allow 4 of them.
    assert np.all(np.abs(np.mean(err, axis=0)) < 4 * np.sqrt(np.diag(R_PHOTO) / n))
    np.testing.assert_allclose(np.var(err, axis=0), np.diag(R_PHOTO), rtol=0.04)


def test_same_seed_same_noise():
    a = Photogrammetry(np.random.default_rng(7)).measure(np.zeros((2, 3)))
    b = Photogrammetry(np.random.default_rng(7)).measure(np.zeros((2, 3)))
    c = Photogrammetry(np.random.default_rng(8)).measure(np.zeros((2, 3)))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# -- Kalman filter --------------------------------------------------------------------------------


def test_kalman_covariance_follows_the_textbook_recursion():
    """P- = P + Q|ds|, K = P- (P- + R)^-1, P = (I - K) P-, written out independently per diagonal entry."""
    kf = KalmanFilter(np.zeros((2, 3)))
    p = np.diag(P0).copy()  # all matrices are diagonal, so the recursion is scalar per entry
    q, r = np.diag(Q_ODOM), np.diag(R_PHOTO)
    rng = np.random.default_rng(3)
    for _ in range(200):
        ds = np.array([0.002, 0.001])
        kf.predict(np.column_stack([ds, np.zeros(2), np.zeros(2)]), ds)
        kf.update(rng.normal(size=(2, 3)) * 1e-3)
    for _ in range(200):
        p_minus = p + q * 0.002
        p = (1 - p_minus / (p_minus + r)) * p_minus
    np.testing.assert_allclose(np.diag(kf.P[0]), p, rtol=1e-10)
    assert np.count_nonzero(kf.P[0] - np.diag(np.diag(kf.P[0]))) == 0


def test_kalman_state_update_is_the_gain_weighted_innovation():
    x0 = np.array([[1.0, 2.0, 0.5], [1.5, 2.0, 0.5]])
    kf = KalmanFilter(x0)
    dx = np.array([[0.01, 0.0, 0.001], [0.01, 0.0, 0.001]])
    kf.predict(dx, ds=[0.01, 0.01])
    x_minus = x0 + dx
    p_minus = np.diag(P0) + np.diag(Q_ODOM) * 0.01
    gain = p_minus / (p_minus + np.diag(R_PHOTO))
    z = x_minus + np.array([[0.003, -0.002, 0.01], [0.0, 0.001, -0.02]])
    kf.update(z)
    np.testing.assert_allclose(kf.x, x_minus + gain * (z - x_minus), atol=1e-14)
    np.testing.assert_allclose(kf.state, kf.x.reshape(-1))


def test_kalman_innovation_angle_is_wrapped():
    kf = KalmanFilter(np.array([[0.0, 0.0, math.pi - 0.01]]))
    kf.update(np.array([[0.0, 0.0, -math.pi + 0.01]]))  # 0.02 rad further on, seen through the wrap
    gain = P0[2, 2] / (P0[2, 2] + R_PHOTO[2, 2])
    assert kf.x[0, 2] == pytest.approx(math.pi - 0.01 + gain * 0.02, abs=1e-12)


def test_kalman_filter_reduces_the_photogrammetry_error():
    rng = np.random.default_rng(4)
    odo, cam = Odometry(rng), Photogrammetry(rng)
    x = np.array([[0.0, 0.0, 0.0]])
    kf = KalmanFilter(x)
    est_err, cam_err = [], []
    for _ in range(2000):
        x_next = unicycle_step(x, np.array([[0.2, 0.1]]), 0.01)
        kf.predict(odo.measure(x, x_next, [0.002]))
        z = cam.measure(x_next)
        kf.update(z)
        x = x_next
        est_err.append(np.hypot(*(kf.x[0, :2] - x[0, :2])))
        cam_err.append(np.hypot(*(z[0, :2] - x[0, :2])))
    assert np.mean(est_err[1000:]) < 0.2 * np.mean(cam_err[1000:])
