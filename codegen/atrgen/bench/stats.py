"""The figures of a benchmark: time statistics, ratios to atrgen, accuracy against IPOPT.

Pure numpy, no solver: these are the functions the tests check on synthetic data.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from atrgen.errors import ConfigError

#: Below this |cost| the relative gap divides by this floor instead (a solve that tracks the reference
#: perfectly has cost ~0, where a relative figure says nothing).
COST_FLOOR = 1e-6


def time_summary(times_s: Sequence[float] | np.ndarray) -> dict[str, float]:
    """median, p90, p99, max and mean of solve times, in microseconds (linear-interpolated percentiles)."""
    t = np.asarray(times_s, dtype=float).reshape(-1)
    if t.size == 0:
        raise ConfigError("times: got an empty sequence, expected at least one solve time")
    if not np.all(np.isfinite(t)) or np.any(t < 0):
        raise ConfigError("times: got NaN, infinite or negative values, expected finite times >= 0")
    us = t * 1e6
    return {
        "n": int(us.size),
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "mean_us": float(np.mean(us)),
    }


def iteration_summary(iterations: Sequence[int] | np.ndarray) -> dict[str, float]:
    """median, p99, max and mean of per-solve iteration counts."""
    it = np.asarray(iterations, dtype=float).reshape(-1)
    if it.size == 0:
        raise ConfigError("iterations: got an empty sequence, expected at least one count")
    return {
        "median": float(np.median(it)),
        "p99": float(np.percentile(it, 99)),
        "max": float(np.max(it)),
        "mean": float(np.mean(it)),
    }


def ratio(peer_us: float, atrgen_us: float) -> float:
    """How many times slower the peer is than atrgen (peer / atrgen); inf when atrgen took no time."""
    if atrgen_us < 0 or peer_us < 0 or not np.isfinite(peer_us) or not np.isfinite(atrgen_us):
        raise ConfigError(f"ratio: got peer {peer_us!r} and atrgen {atrgen_us!r}, expected finite times >= 0")
    if atrgen_us == 0:
        return float("inf")
    return float(peer_us / atrgen_us)


def ratio_where_both_ok(
    peer_s: Sequence[float] | np.ndarray,
    this_s: Sequence[float] | np.ndarray,
    peer_ok: Sequence[bool] | np.ndarray,
    this_ok: Sequence[bool] | np.ndarray,
) -> tuple[float | None, int]:
    """Speed at equal accuracy: the ratio of medians peer / this over only the solves that both solvers got
    within the targets (same workload, solve by solve), and how many those are; (None, 0) when there are none."""
    peer, this = np.asarray(peer_s, dtype=float).reshape(-1), np.asarray(this_s, dtype=float).reshape(-1)
    both = np.asarray(peer_ok, dtype=bool).reshape(-1) & np.asarray(this_ok, dtype=bool).reshape(-1)
    if not peer.size == this.size == both.size:
        raise ConfigError(
            f"times and verdicts: got {peer.size} and {this.size} times, {both.size} verdicts, expected one of each "
            "per solve of the same workload"
        )
    if not both.any():
        return None, 0
    return ratio(float(np.median(peer[both])), float(np.median(this[both]))), int(both.sum())


def ratios(summaries: Mapping[str, Mapping[str, float]], baseline: str, key: str = "median_us") -> dict[str, float]:
    """`ratio(s[key], s[baseline][key])` for every run `s` in `summaries`."""
    if baseline not in summaries:
        raise ConfigError(f"baseline: got {baseline!r}, expected one of {sorted(summaries)}")
    base = summaries[baseline][key]
    return {name: ratio(s[key], base) for name, s in summaries.items()}


def relative_cost_gap(cost: np.ndarray, reference: np.ndarray, floor: float = COST_FLOOR) -> np.ndarray:
    """(cost - reference) / max(|reference|, floor), per solve (negative: cheaper than the reference)."""
    c = np.asarray(cost, dtype=float)
    r = np.asarray(reference, dtype=float)
    if c.shape != r.shape:
        raise ConfigError(f"cost: got shape {c.shape}, expected the reference's shape {r.shape}")
    gap: np.ndarray = (c - r) / np.maximum(np.abs(r), floor)
    return gap


def distance_violation(distances: np.ndarray, length: float, delta: float) -> np.ndarray:
    """Per solve, max over the predicted stages of |d - l| - delta (<= 0: the band is held)."""
    d = np.asarray(distances, dtype=float)
    if d.ndim != 2:
        raise ConfigError(f"distances: got shape {d.shape}, expected (n_solves, N)")
    worst: np.ndarray = np.max(np.abs(d - length) - delta, axis=1)
    return worst


def accuracy_summary(
    cost: np.ndarray,
    reference_cost: np.ndarray,
    distances: np.ndarray,
    length: float,
    delta: float,
    cost_tolerance: float = 1e-3,
    distance_tolerance: float = 0.0,
) -> dict[str, float]:
    """Cost gap to the reference and distance-band violation over a run, and how many solves pass both.

    `solves_within_tolerance` counts exactly the solves whose relative cost gap is <= cost_tolerance (at
    most that much above the reference's cost; any amount cheaper also passes) and whose band violation
    is <= distance_tolerance (metres outside l ± delta). A solve cheaper than the reference because it
    leaves the band by more than distance_tolerance does not pass.
    """
    gap = relative_cost_gap(cost, reference_cost)
    viol = distance_violation(distances, length, delta)
    ok = (gap <= cost_tolerance) & (viol <= distance_tolerance)
    return {
        "max_abs_rel_cost_gap": float(np.max(np.abs(gap))),
        "median_rel_cost_gap": float(np.median(gap)),
        "p99_abs_rel_cost_gap": float(np.percentile(np.abs(gap), 99)),
        "max_distance_violation_m": float(np.max(viol)),
        "solves_within_tolerance": int(np.sum(ok)),
        "solves": int(gap.size),
        "fraction_within_tolerance": float(np.mean(ok)),
        "cost_tolerance": float(cost_tolerance),
        "distance_tolerance_m": float(distance_tolerance),
    }
