"""The simulated robots: differential-drive kinematics stepped exactly (thesis §3.1).

A robot's state is ``[X, Y, phi]`` and its input ``[v, omega]``. Arrays may carry any number of leading
axes, so the n robots of a formation (``(n, 3)`` states, ``(n, 2)`` inputs) step in one call.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "OMEGA_EPS",
    "unicycle_step",
    "euler_step",
    "formation_step",
    "wheel_speeds",
    "body_speeds",
]

#: Below this turning rate [rad/s] the robot is taken to drive straight and forward Euler is used (3.9).
OMEGA_EPS = 1e-9


def euler_step(x: ArrayLike, u: ArrayLike, ts: float) -> NDArray[np.float64]:
    """Forward Euler (thesis 3.9): ``x + ts * f(x, u)``; exact when omega = 0."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    v, w = u[..., 0], u[..., 1]
    phi = x[..., 2]
    return np.stack([x[..., 0] + ts * v * np.cos(phi), x[..., 1] + ts * v * np.sin(phi), phi + ts * w], axis=-1)


def unicycle_step(x: ArrayLike, u: ArrayLike, ts: float, eps: float = OMEGA_EPS) -> NDArray[np.float64]:
    """Exact motion along a circular arc for a constant input held for `ts` seconds (thesis 3.7).

    (3.7) is written here in its chord form, ``ΔX = (2v/ω) sin(ωts/2) cos(φ + ωts/2)`` (the same
    expression after a sum-to-product identity), which does not lose digits when ω is small.
    Robots with ``|omega| <= eps`` move by forward Euler (3.9), as in the thesis.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    if x.shape[-1] != 3 or u.shape[-1] != 2 or x.shape[:-1] != u.shape[:-1]:
        raise ValueError(f"unicycle_step: states {x.shape} and inputs {u.shape} do not match (..., 3) / (..., 2)")
    v, w = u[..., 0], u[..., 1]
    phi = x[..., 2]
    turning = np.abs(w) > eps
    half = 0.5 * w * ts
    safe_w = np.where(turning, w, 1.0)
    chord = np.where(turning, 2.0 * v / safe_w * np.sin(half), v * ts)
    heading = np.where(turning, phi + half, phi)
    return np.stack([x[..., 0] + chord * np.cos(heading), x[..., 1] + chord * np.sin(heading), phi + w * ts], axis=-1)


def formation_step(x: ArrayLike, u: ArrayLike, ts: float, eps: float = OMEGA_EPS) -> NDArray[np.float64]:
    """Step the stacked formation state ``[X1 Y1 phi1 .. Xn Yn phin]`` with ``[v1 w1 .. vn wn]`` (n robots)."""
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n = x.shape[0] // 3 if x.ndim == 1 else 0
    if n < 1 or x.shape != (3 * n,) or u.shape != (2 * n,):
        raise ValueError(
            f"formation_step: expected a state of shape (3n,) and an input of shape (2n,) for n robots, "
            f"got {x.shape}, {u.shape}"
        )
    return unicycle_step(x.reshape(n, 3), u.reshape(n, 2), ts, eps).reshape(3 * n)


def wheel_speeds(v: ArrayLike, omega: ArrayLike, b: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Right and left wheel speeds for a body speed and turning rate, wheels `b` metres apart (3.5)."""
    v = np.asarray(v, dtype=float)
    omega = np.asarray(omega, dtype=float)
    return v + 0.5 * omega * b, v - 0.5 * omega * b


def body_speeds(v_right: ArrayLike, v_left: ArrayLike, b: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Body speed and turning rate from the wheel speeds, wheels `b` metres apart (3.6)."""
    v_right = np.asarray(v_right, dtype=float)
    v_left = np.asarray(v_left, dtype=float)
    return 0.5 * (v_right + v_left), (v_right - v_left) / b
