"""A Kalman filter that notices a push or a wheel slip: a windowed innovation test on the camera residuals.

The thesis's filter (`KalmanFilter`, A = B = C = I3) trusts odometry far more than the camera: its
steady-state covariance is a fraction of a millimetre, so a push (which moves no wheel) or a slip (odometry
reporting motion that did not happen) leaves the estimate off by the full amount for seconds. Yet the camera
sees the jump at once: its residuals ``e = z - x-`` stop having zero mean.

`InnovationTestFilter` is that filter plus a generalised likelihood ratio test for a jump (Willsky & Jones'
GLR): it keeps each robot's last `window` innovations and, for every n = 1..window, tests whether the mean of
the last n is zero,

    g_n = n * mean_n' S^-1 mean_n          ~ chi-square(3) when nothing happened   (S = P- + R)

and declares a jump when ``max_n g_n`` exceeds the chi-square(3) quantile for a false-alarm probability of
``alpha / window`` (Bonferroni over the n: at most `alpha` false alarms per robot and step). On a detection the
estimate jumps by the mean of the n innovations that gave the largest g_n (the jump's maximum-likelihood
estimate), its covariance becomes that mean's, ``S / n``, and the window starts again. Without a jump it is
exactly the thesis's filter, step for step (the test only reads).

The chi-square(3) tail has a closed form, ``Q(t) = erfc(sqrt(t/2)) + sqrt(2t/pi) exp(-t/2)``, so no
statistics library is needed.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.errors import ConfigError
from atrgen.sim.kalman import P0, KalmanFilter
from atrgen.sim.sensors import Q_ODOM, R_PHOTO, wrap_angle

__all__ = ["InnovationTestFilter", "chi2_3_survival", "chi2_3_quantile", "WINDOW", "ALPHA"]

#: Innovations kept per robot (0.3 s at Ts = 0.01 s).
WINDOW = 30
#: False-alarm probability per robot and step; 20 runs of case 2 are ~1.3e5 robot-steps.
ALPHA = 1e-7


def chi2_3_survival(t: float) -> float:
    """P(X > t) for X ~ chi-square with 3 degrees of freedom."""
    if t <= 0:
        return 1.0
    return math.erfc(math.sqrt(0.5 * t)) + math.sqrt(2.0 * t / math.pi) * math.exp(-0.5 * t)


def chi2_3_quantile(p_tail: float) -> float:
    """The t with ``P(X > t) = p_tail`` for chi-square(3), by bisection on the closed-form tail."""
    if not 0.0 < p_tail < 1.0:
        raise ConfigError(f"chi-square tail probability: got {p_tail!r}, expected a number in (0, 1)")
    lo, hi = 0.0, 1.0
    while chi2_3_survival(hi) > p_tail:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if chi2_3_survival(mid) > p_tail:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class InnovationTestFilter(KalmanFilter):
    """`KalmanFilter` with a windowed GLR jump test on the camera innovations (see the module docstring).

    `detections` lists ``(update_index, robot_index, n, statistic)`` of every jump found; `update_index`
    counts calls to `update` from 0.
    """

    def __init__(
        self,
        x0: ArrayLike,
        p0: ArrayLike = P0,
        q_per_metre: ArrayLike = Q_ODOM,
        r: ArrayLike = R_PHOTO,
        window: int = WINDOW,
        alpha: float = ALPHA,
    ) -> None:
        super().__init__(x0, p0, q_per_metre, r)
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ConfigError(f"window: got {window!r}, expected an integer >= 1 (innovations kept per robot)")
        if not isinstance(alpha, (int, float)) or isinstance(alpha, bool) or not 0.0 < alpha < 1.0:
            raise ConfigError(f"alpha: got {alpha!r}, expected a false-alarm probability in (0, 1)")
        self.window = window
        self.alpha = float(alpha)
        self.threshold = chi2_3_quantile(self.alpha / window)
        n = self.x.shape[0]
        self._innovations = np.zeros((n, window, 3))
        self._count = np.zeros(n, dtype=np.int64)  # innovations in the window since the last detection
        self._head = -1  # slot of the newest innovation in the ring
        self._updates = 0
        self.detections: list[tuple[int, int, int, float]] = []

    def update(self, z: ArrayLike) -> None:
        """Test the innovations for a jump, then correct as the thesis's filter (or by the jump found)."""
        z = np.asarray(z, dtype=float).reshape(self.x.shape)
        innovation = z - self.x
        innovation[:, 2] = wrap_angle(innovation[:, 2])
        S = self.P + self.R
        self._head = (self._head + 1) % self.window
        self._innovations[:, self._head] = innovation
        self._count = np.minimum(self._count + 1, self.window)
        # Newest first: means of the last n innovations, n = 1..window, and their statistics n m' S^-1 m.
        order = (self._head - np.arange(self.window)) % self.window
        n_used = np.arange(1, self.window + 1)
        means = np.cumsum(self._innovations[:, order], axis=1) / n_used[None, :, None]
        g = n_used * np.einsum("nki,nij,nkj->nk", means, np.linalg.inv(S), means)
        g[n_used[None, :] > self._count[:, None]] = -np.inf  # only innovations since the last detection
        best = np.argmax(g, axis=1)
        jumped = [
            (j, int(best[j]) + 1, float(g[j, best[j]]), means[j, best[j]])
            for j in np.flatnonzero(g[np.arange(g.shape[0]), best] > self.threshold)
        ]
        predicted = self.x.copy()
        super().update(z)
        for j, n, g, mean in jumped:
            # The jump's estimate: the prediction moved by the mean of the n residuals.
            self.x[j] = predicted[j] + mean
            self.P[j] = S[j] / n
            self._count[j] = 0
            self._innovations[j] = 0.0
            self.detections.append((self._updates, int(j), n, g))
        self._updates += 1

    def reset_detections(self) -> None:
        """Forget the detections so far (the window is kept)."""
        self.detections = []

    @property
    def detection_steps(self) -> NDArray[np.int64]:
        """Update indices of the detections, in order."""
        return np.array([d[0] for d in self.detections], dtype=np.int64)
