"""One linear Kalman filter per robot (thesis §3.2.2, 5.41-5.42).

With A = B = C = I3 the filter predicts with the odometry increment and corrects with the
photogrammetry pose:

    predict:  x- = x + dx_odom,          P- = P + Q_odom |ds|
    update:   K  = P- (P- + R)^-1,       x  = x- + K wrap(z - x-),   P = (I - K) P-

The innovation's angle is wrapped so a camera angle near ±pi does not pull the estimate round a full turn;
the estimate's own angle stays continuous, like the plant's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.sim.sensors import Q_ODOM, R_PHOTO, wrap_angle

__all__ = ["P0", "P0_PLACED", "KalmanFilter"]

#: Initial state covariance, (5.42): a start pose known to ~3 cm and ~0.013 rad, for the cameras to localise.
P0 = np.diag([0.001, 0.001, 0.0001745])
#: Initial covariance of a start pose the robots were placed at, known to 1 mm and 1 mrad (standard deviations):
#: the filter's prior when the robots start at once, with no camera frames first (see `atrgen.sim.runner`).
P0_PLACED = np.diag([1e-6, 1e-6, 1e-6])


class KalmanFilter:
    """Filters `n_robots` poses at once; `x` has shape ``(n_robots, 3)``, `P` ``(n_robots, 3, 3)``."""

    def __init__(
        self,
        x0: ArrayLike,
        p0: ArrayLike = P0,
        q_per_metre: ArrayLike = Q_ODOM,
        r: ArrayLike = R_PHOTO,
    ) -> None:
        self.x = np.array(x0, dtype=float).reshape(-1, 3)
        n = self.x.shape[0]
        self.P = np.broadcast_to(np.asarray(p0, dtype=float), (n, 3, 3)).copy()
        self.q_per_metre = np.asarray(q_per_metre, dtype=float)
        self.R = np.asarray(r, dtype=float)

    def predict(self, dx: ArrayLike, ds: ArrayLike | None = None) -> None:
        """Add the odometry increment `dx` ``(n, 3)``; the covariance grows by ``Q_odom * |ds|``.

        `ds` is the distance each robot's odometry measured; by default the length of the measured
        position increment.
        """
        step = np.asarray(dx, dtype=float).reshape(self.x.shape)
        arc = np.hypot(step[:, 0], step[:, 1]) if ds is None else np.asarray(ds, dtype=float)
        arc = np.abs(arc).reshape(-1)
        self.x = self.x + step
        self.P = self.P + arc[:, None, None] * self.q_per_metre

    def update(self, z: ArrayLike) -> None:
        """Correct with the photogrammetry poses `z` ``(n, 3)``."""
        z = np.asarray(z, dtype=float).reshape(self.x.shape)
        innovation = z - self.x
        innovation[:, 2] = wrap_angle(innovation[:, 2])
        S = self.P + self.R
        # K = P S^-1, computed as the solution of S^T K^T = P^T (S and P are symmetric).
        K = np.linalg.solve(S, self.P).transpose(0, 2, 1)
        self.x = self.x + np.einsum("nij,nj->ni", K, innovation)
        eye = np.eye(3)
        self.P = (eye - K) @ self.P
        self.P = 0.5 * (self.P + self.P.transpose(0, 2, 1))

    @property
    def state(self) -> NDArray[np.float64]:
        """The stacked estimate ``[X1 Y1 phi1 X2 Y2 phi2 ...]``."""
        stacked: NDArray[np.float64] = self.x.reshape(-1).copy()
        return stacked
