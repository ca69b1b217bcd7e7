"""Obstacles that move over time: a person who walks into the robots' path, stands, and walks away.

The solver knows obstacles only as parameters (centre and radius of each circle, constant over its horizon),
so the closed loop passes each step where every obstacle is at that moment (`ObstacleSchedule.at`); the
solver does not know where a person will go next. The clearance the metrics report is the distance from a
robot's reference point (its centre) to the obstacle's edge.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.errors import ConfigError

__all__ = ["WalkingPerson", "ObstacleSchedule", "WaitingPlanner", "PERSON_RADIUS", "clearances"]

#: A standing person seen from above, as a circle [m] (shoulders ~0.5 m wide, plus some room for arms).
PERSON_RADIUS = 0.3


def _point(name: str, value: Sequence[float]) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"WalkingPerson.{name}: got {value!r}, expected a point [x, y] in metres") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise ConfigError(f"WalkingPerson.{name}: got {value!r}, expected finite coordinates")
    return x, y


@dataclass(frozen=True)
class WalkingPerson:
    """A circle of `radius` that walks at `speed` from `start` to `stand`, arriving at time `arrive_s`, stands
    there `stand_s` seconds, then walks at `speed` to `leave_to` and stays there.

    Before it sets off (at ``arrive_s - |stand - start| / speed``) it waits at `start`.
    """

    start: tuple[float, float]
    stand: tuple[float, float]
    leave_to: tuple[float, float]
    arrive_s: float
    stand_s: float = 3.0
    speed: float = 1.0
    radius: float = PERSON_RADIUS

    def __post_init__(self) -> None:
        for name in ("start", "stand", "leave_to"):
            object.__setattr__(self, name, _point(name, getattr(self, name)))
        for name, low in (("arrive_s", 0.0), ("stand_s", 0.0), ("speed", None), ("radius", None)):
            v = getattr(self, name)
            ok = not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
            ok = ok and (v >= low if low is not None else v > 0)
            if not ok:
                raise ConfigError(
                    f"WalkingPerson.{name}: got {v!r}, expected a finite number {'>= 0' if low is not None else '> 0'}"
                )
            object.__setattr__(self, name, float(v))

    def centre(self, t: float) -> tuple[float, float]:
        """Where the person is at time `t` [s]."""
        (x0, y0), (xs, ys), (x1, y1) = self.start, self.stand, self.leave_to
        walk_in = math.hypot(xs - x0, ys - y0) / self.speed
        leave = self.arrive_s + self.stand_s
        if t >= leave:
            walk_out = math.hypot(x1 - xs, y1 - ys) / self.speed
            f = 1.0 if walk_out == 0 else min(1.0, (t - leave) / walk_out)
            return xs + f * (x1 - xs), ys + f * (y1 - ys)
        if t >= self.arrive_s:
            return xs, ys
        f = 0.0 if walk_in == 0 else max(0.0, 1.0 - (self.arrive_s - t) / walk_in)
        return x0 + f * (xs - x0), y0 + f * (ys - y0)

    def describe(self) -> str:
        """One line for tables and plot titles."""
        return (
            f"person r = {self.radius:g} m: stands at ({self.stand[0]:g}, {self.stand[1]:g}) "
            f"from {self.arrive_s:g} s for {self.stand_s:g} s"
        )


@dataclass(frozen=True)
class ObstacleSchedule:
    """The K obstacles of a run, each with a position at any time."""

    obstacles: tuple[WalkingPerson, ...]

    def __post_init__(self) -> None:
        obstacles = tuple(self.obstacles)
        if not obstacles or not all(isinstance(o, WalkingPerson) for o in obstacles):
            raise ConfigError(f"ObstacleSchedule: got {self.obstacles!r}, expected one or more WalkingPerson")
        object.__setattr__(self, "obstacles", obstacles)

    def __len__(self) -> int:
        return len(self.obstacles)

    def at(self, t: float) -> NDArray[np.float64]:
        """``(K, 3)``: centre x, centre y and radius of every obstacle at time `t` [s] (the solver's parameters)."""
        return np.array([[*o.centre(t), o.radius] for o in self.obstacles])

    def describe(self) -> str:
        """One line for tables and plot titles."""
        return "; ".join(o.describe() for o in self.obstacles)


def clearances(states: ArrayLike, obstacles: ArrayLike) -> NDArray[np.float64]:
    """Per step, the smallest distance of any robot's centre from any obstacle's edge [m] (negative = inside).

    `states` ``(T, 3n)`` formation states, `obstacles` ``(T, K, 3)`` centre and radius per step.
    """
    x = np.asarray(states, dtype=float)
    obs = np.asarray(obstacles, dtype=float)
    n = x.shape[1] // 3
    pos = x.reshape(x.shape[0], n, 3)[:, :, None, :2]  # (T, n, 1, 2)
    gap = np.hypot(*np.moveaxis(pos - obs[:, None, :, :2], -1, 0)) - obs[:, None, :, 2]
    result: NDArray[np.float64] = gap.min(axis=(1, 2))
    return result


class WaitingPlanner:
    """The reference as a planner that sees the obstacles gives it: the trajectory re-timed so that it slows down
    and stops short of every obstacle's clearance circle widened by `buffer` (radius r + `margin` + `buffer`),
    waits while the way is blocked and speeds up again when it is clear.

    The planner's state is a progress index sigma along the trajectory (fractional: points between samples are
    interpolated linearly) and a pace s in [0, 1] (trajectory samples per step; 1 = the trajectory's own timing).
    The pace changes by at most `pace_step` per step, the trajectory's top speed times that per Ts being
    `decel` m/s^2, and is capped so that the reference can stop before the first blocked sample. A reference that
    ran on through a person would pull the robots into the constraint ever harder, and one that stopped at once
    would ask the robots to brake harder than their rate limits allow: the solver then mostly stops at its
    iteration limit (docs/BENCHMARKS.md). The windows' reference inputs are the trajectory's scaled by the pace.
    """

    def __init__(self, trajectory: Any, margin: float, ts: float, buffer: float = 0.0, decel: float = 0.25) -> None:
        self.trajectory = trajectory
        self.radius_extra = float(margin) + float(buffer)
        self._states = trajectory.states()
        self._inputs = trajectory.inputs()
        self._x = np.asarray(trajectory.X)
        self._y = np.asarray(trajectory.Y)
        top = float(np.max(np.abs(trajectory.v))) or 1.0
        self.pace_step = float(decel) * ts / top
        self.sigma = 0.0
        self.pace = 0.0

    def reset(self) -> None:
        """Back to the trajectory's start, standing."""
        self.sigma, self.pace = 0.0, 0.0

    def _stop_index(self, lookahead: int, obstacles: NDArray[np.float64]) -> float:
        """The last sample before the first one (from sigma on, `lookahead` samples) inside a widened circle."""
        last = self.trajectory.n_steps - 1
        first = int(math.floor(self.sigma))
        idx = np.arange(first, min(first + lookahead, last) + 1)
        obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
        gap = np.hypot(self._x[idx][:, :, None] - obs[:, 0], self._y[idx][:, :, None] - obs[:, 1])
        inside = np.any(gap < obs[:, 2] + self.radius_extra, axis=(1, 2))
        if not inside.any():
            return float(last)
        return max(self.sigma, float(idx[int(np.argmax(inside))] - 1))

    def _advance(self, sigma: float, pace: float, stop: float) -> tuple[float, float]:
        # Moving p now and then p - a, p - 2a, .. 0 (a = pace_step) covers about p^2 / 2a + p / 2 samples: the
        # largest p that still stops at `stop`.
        a = self.pace_step
        braking = a * (math.sqrt(0.25 + 2.0 * max(0.0, stop - sigma) / a) - 0.5)
        pace = max(0.0, min(1.0, pace + a, braking))
        return min(sigma + pace, stop), pace

    def _point(self, sigma: float, pace: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        k = int(math.floor(sigma))
        k1 = min(k + 1, self.trajectory.n_steps - 1)
        f = sigma - k
        state = (1.0 - f) * self._states[k] + f * self._states[k1]
        return state, pace * ((1.0 - f) * self._inputs[k] + f * self._inputs[k1])

    def reference_state(self) -> NDArray[np.float64]:
        """The reference state at the current progress (what the trajectory error is measured from)."""
        return self._point(self.sigma, self.pace)[0]

    def window(self, horizon: int, obstacles: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """References ``(N+1, 3n)``, ``(N, 2n)`` with `obstacles` ``(K, 3)`` where they are now; the planner then
        moves on by one step."""
        stop = self._stop_index(3 * horizon + int(math.ceil(0.5 / self.pace_step)) + 1, obstacles)
        sigma, pace = self.sigma, self.pace
        states, inputs = [], []
        for i in range(horizon + 1):
            next_sigma, next_pace = self._advance(sigma, pace, stop)
            x, u = self._point(sigma, next_pace)
            states.append(x)
            inputs.append(u)
            if i == 0:
                self.sigma, self.pace = next_sigma, next_pace
            sigma, pace = next_sigma, next_pace
        return np.array(states), np.array(inputs[:-1])
