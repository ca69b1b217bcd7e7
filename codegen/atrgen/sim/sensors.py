"""The robots' two sensors with the thesis's noise (5.40).

* Odometry (wheel encoders, §2.3) reports the pose increment since the last reading. Its error grows
  with the distance driven: the increment's noise covariance is ``Q_ODOM * |ds|`` with ds in metres.
* Photogrammetry (ceiling cameras reading AprilTags, §2.4) reports the absolute pose with covariance
  ``R_PHOTO``; the angle arrives wrapped to (-pi, pi], as a camera would give it.

All randomness comes from one `numpy.random.Generator`, so a seed fixes a whole run.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Q_ODOM", "R_PHOTO", "wrap_angle", "Odometry", "Photogrammetry"]

#: Odometry noise covariance per metre driven, (5.40a).
Q_ODOM = np.diag([0.1, 0.1, 0.1745]) / 764.0**2
#: Photogrammetry noise covariance, (5.40b).
R_PHOTO = np.diag([1.0 / 223.0**2, 1.0 / 265.0**2, 1.0 / 569.0**2])


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Map angles to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


class Odometry:
    """Noisy pose increments of a set of robots (states ``(..., 3)``).

    `covariance_per_metre` is diagonal in the thesis; any symmetric positive definite matrix works.
    """

    def __init__(self, rng: np.random.Generator, covariance_per_metre: ArrayLike = Q_ODOM, noise: bool = True) -> None:
        self.rng = rng
        self.covariance_per_metre = np.asarray(covariance_per_metre, dtype=float)
        self._chol = np.linalg.cholesky(self.covariance_per_metre) if noise else None
        self.noise = noise

    def measure(self, x_before: ArrayLike, x_after: ArrayLike, ds: ArrayLike) -> NDArray[np.float64]:
        """The increment ``x_after - x_before`` plus noise of covariance ``Q_odom * |ds|``.

        `ds` is the arc length each robot drove (``v * Ts``); the noise scales with its square root.
        """
        delta: NDArray[np.float64] = np.asarray(x_after, dtype=float) - np.asarray(x_before, dtype=float)
        if self._chol is None:
            return delta
        ds = np.abs(np.asarray(ds, dtype=float))
        white = self.rng.standard_normal(delta.shape)
        noisy: NDArray[np.float64] = delta + np.sqrt(ds)[..., None] * (white @ self._chol.T)
        return noisy


class Photogrammetry:
    """Noisy absolute poses of a set of robots (states ``(..., 3)``), angle wrapped to (-pi, pi]."""

    def __init__(self, rng: np.random.Generator, covariance: ArrayLike = R_PHOTO, noise: bool = True) -> None:
        self.rng = rng
        self.covariance = np.asarray(covariance, dtype=float)
        self._chol = np.linalg.cholesky(self.covariance) if noise else None
        self.noise = noise

    def measure(self, x: ArrayLike) -> NDArray[np.float64]:
        """The pose plus noise of covariance `R_photo`."""
        z = np.array(x, dtype=float)
        if self._chol is not None:
            z = z + self.rng.standard_normal(z.shape) @ self._chol.T
        z[..., 2] = wrap_angle(z[..., 2])
        return z
