"""The errors and timings the thesis reports (§5.4, Tables 6.1-6.5), measured on the true states.

* T: position error from the trajectory point of the same step (the last point once the reference ended).
* P: position error from the path, the nearest point of the piecewise-linear reference path, regardless of time.
* angle error to the path angle, the reference heading interpolated at that nearest point.
* distance error |d - l| between the two robots; for n robots |d_ij - l_ij| of every pair.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.sim.sensors import wrap_angle

__all__ = [
    "nearest_on_path",
    "path_errors",
    "trajectory_errors",
    "distance_errors",
    "pair_distance_errors",
    "time_stats",
    "status_counts",
]

_PAIRS = 1 << 20  # (point, segment) pairs evaluated at once: bounds the work arrays to a few tens of MB


def nearest_on_path(
    points: ArrayLike, path: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Nearest point of the polyline `path` ``(m, 2)`` to each of `points` ``(n, 2)``.

    Returns the distance ``(n,)``, the index i of the segment ``path[i] -> path[i+1]`` it lies on (the lowest
    index on a tie), and the fraction t in [0, 1] along it. A path of one point (or of repeated points only)
    is that point.

    The search is exact but pruned, so a long trajectory costs about n log m rather than n m: point k is
    at most its distance r_k to the path vertex k away from the path (for a robot following its reference
    that is millimetres), and a segment of half-length h whose midpoint is farther than r_k + h cannot be
    nearer. Only segments whose midpoints lie within that reach along one coordinate are evaluated.
    """
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    path = np.asarray(path, dtype=float).reshape(-1, 2)
    if path.shape[0] == 1:
        path = np.vstack([path, path])
    n = pts.shape[0]
    a = path[:-1]
    seg = path[1:] - a
    len2 = np.einsum("ij,ij->i", seg, seg)
    safe = np.where(len2 > 0.0, len2, 1.0)
    dist = np.empty(n)
    index = np.empty(n, dtype=np.int64)
    frac = np.empty(n)
    if n == 0:
        return dist, index, frac

    anchor = path[np.minimum(np.arange(n), path.shape[0] - 1)]
    bound = np.hypot(pts[:, 0] - anchor[:, 0], pts[:, 1] - anchor[:, 1])
    mid = a + 0.5 * seg
    # A margin against rounding, so the segment next to the anchor vertex is always a candidate.
    reach = (bound + 0.5 * float(np.sqrt(len2.max()))) * (1.0 + 1e-9) + 1e-12
    axis = 0 if np.ptp(mid[:, 0]) >= np.ptp(mid[:, 1]) else 1
    order = np.argsort(mid[:, axis], kind="stable")
    keys = mid[order, axis]
    lo = np.searchsorted(keys, pts[:, axis] - reach, side="left")
    hi = np.searchsorted(keys, pts[:, axis] + reach, side="right")
    empty = hi <= lo  # cannot happen in exact arithmetic; search those points over the whole path
    lo[empty], hi[empty] = 0, keys.shape[0]
    counts = hi - lo

    begin = 0
    while begin < n:
        # As many points as fit the pair budget (at least one).
        total = np.cumsum(counts[begin:])
        stop = begin + max(1, int(np.searchsorted(total, _PAIRS, side="right")))
        c = counts[begin:stop]
        starts = np.cumsum(c) - c
        pidx = np.repeat(np.arange(begin, stop), c)
        sidx = order[np.repeat(lo[begin:stop] - starts, c) + np.arange(int(c.sum()))]
        rel = pts[pidx] - a[sidx]
        t = np.where(len2[sidx] > 0.0, np.einsum("ij,ij->i", rel, seg[sidx]) / safe[sidx], 0.0)
        t = np.clip(t, 0.0, 1.0)
        diff = rel - t[:, None] * seg[sidx]
        d2 = np.einsum("ij,ij->i", diff, diff)
        # Per point: the smallest d2, and on a tie the lowest segment index.
        best = np.lexsort((sidx, d2, pidx))[starts]
        dist[begin:stop] = np.sqrt(d2[best])
        index[begin:stop] = sidx[best]
        frac[begin:stop] = t[best]
        begin = stop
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
    errors: NDArray[np.float64] = np.hypot(*(pos - ref[idx]).T)
    return errors


def distance_errors(states: ArrayLike, distance: float) -> NDArray[np.float64]:
    """|d - l| for formation states ``(n, 6)``."""
    x = np.asarray(states, dtype=float).reshape(-1, 6)
    errors: NDArray[np.float64] = np.abs(np.hypot(x[:, 0] - x[:, 3], x[:, 1] - x[:, 4]) - distance)
    return errors


def pair_distance_errors(
    states: ArrayLike, pairs: Sequence[tuple[int, int]], distances: Sequence[float]
) -> NDArray[np.float64]:
    """|d_ij - l_ij| of every pair (i, j) (0-based robots) against its nominal distance, ``(T, n_pairs)``."""
    x = np.asarray(states, dtype=float)
    x = x.reshape(x.shape[0] if x.ndim > 1 else 1, -1)
    errors: NDArray[np.float64] = np.column_stack(
        [
            np.abs(np.hypot(x[:, 3 * i] - x[:, 3 * j], x[:, 3 * i + 1] - x[:, 3 * j + 1]) - d)
            for (i, j), d in zip(pairs, distances, strict=True)
        ]
    )
    return errors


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
