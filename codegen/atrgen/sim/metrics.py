"""The errors and timings the thesis reports (§5.4, Tables 6.1-6.5), measured on the true states.

* T: position error from the trajectory point of the same step (the last point once the reference ended).
* P: position error from the path, the nearest point of the piecewise-linear reference path, regardless of time.
* angle error to the path angle, the reference heading interpolated at that nearest point.
* distance error |d - l| between the two robots.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.sim.sensors import wrap_angle

__all__ = [
    "nearest_on_path",
    "path_errors",
    "trajectory_errors",
    "distance_errors",
    "time_stats",
    "status_counts",
]

_CHUNK = 128  # query points per block: bounds the (points x segments) work arrays to a few MB


def nearest_on_path(
    points: ArrayLike, path: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Nearest point of the polyline `path` ``(m, 2)`` to each of `points` ``(n, 2)``.

    Returns the distance ``(n,)``, the index i of the segment ``path[i] -> path[i+1]`` it lies on, and the
    fraction t in [0, 1] along it. A path of one point (or of repeated points only) is that point.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if path.shape[0] == 1:
        path = np.vstack([path, path])
    a = path[:-1]
    seg = path[1:] - a
    len2 = np.einsum("ij,ij->i", seg, seg)
    safe = np.where(len2 > 0.0, len2, 1.0)
    dist = np.empty(pts.shape[0])
    index = np.empty(pts.shape[0], dtype=np.int64)
    frac = np.empty(pts.shape[0])
    for start in range(0, pts.shape[0], _CHUNK):
        p = pts[start : start + _CHUNK]
        rel = p[:, None, :] - a[None, :, :]  # (c, s, 2)
        t = np.where(len2 > 0.0, np.einsum("csk,sk->cs", rel, seg) / safe, 0.0)
        t = np.clip(t, 0.0, 1.0)
        diff = rel - t[:, :, None] * seg[None, :, :]
        d2 = np.einsum("csk,csk->cs", diff, diff)
        best = np.argmin(d2, axis=1)
        rows = np.arange(p.shape[0])
        dist[start : start + p.shape[0]] = np.sqrt(d2[rows, best])
        index[start : start + p.shape[0]] = best
        frac[start : start + p.shape[0]] = t[rows, best]
    return dist, index, frac


def path_errors(
    positions: ArrayLike, headings: ArrayLike, path: ArrayLike, path_heading: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position error from the path (P) and angle error to the path angle, for one robot.

    `positions` ``(n, 2)`` and `headings` ``(n,)`` are the robot's; `path` ``(m, 2)`` and `path_heading` ``(m,)``
    the reference's. The path angle at the nearest point is interpolated linearly along its segment.
    Returns (distance ``(n,)``, signed angle error wrapped to (-pi, pi] ``(n,)``).
    """
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    ph = np.asarray(path_heading, dtype=float).reshape(-1)
    if ph.shape[0] == 1:
        ph = np.concatenate([ph, ph])
    dist, i, t = nearest_on_path(positions, path)
    heading_ref = ph[i] + t * wrap_angle(ph[i + 1] - ph[i])
    return dist, wrap_angle(np.asarray(headings, dtype=float).reshape(-1) - heading_ref)


def trajectory_errors(positions: ArrayLike, reference: ArrayLike) -> NDArray[np.float64]:
    """Position error from the trajectory point (T): step k against reference point min(k, last)."""
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    ref = np.asarray(reference, dtype=float).reshape(-1, 2)
    idx = np.minimum(np.arange(pos.shape[0]), ref.shape[0] - 1)
    return np.hypot(*(pos - ref[idx]).T)


def distance_errors(states: ArrayLike, distance: float) -> NDArray[np.float64]:
    """|d - l| for formation states ``(n, 6)``."""
    x = np.asarray(states, dtype=float).reshape(-1, 6)
    return np.abs(np.hypot(x[:, 0] - x[:, 3], x[:, 1] - x[:, 4]) - distance)


def time_stats(times_ms: Sequence[float] | NDArray[np.float64]) -> dict[str, float]:
    """Mean, median, 99th percentile and maximum of a list of times (NaN for an empty list)."""
    t = np.asarray(times_ms, dtype=float)
    if t.size == 0:
        return {"mean": float("nan"), "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "mean": float(np.mean(t)),
        "p50": float(np.percentile(t, 50)),
        "p99": float(np.percentile(t, 99)),
        "max": float(np.max(t)),
    }


def status_counts(statuses: Sequence[str]) -> dict[str, Any]:
    """How often each exit status occurred, and how many steps did not converge."""
    counts = dict(sorted(Counter(statuses).items()))
    return {"exit_status": counts, "not_converged": int(sum(n for s, n in counts.items() if s != "Converged"))}
