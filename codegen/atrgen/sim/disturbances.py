"""Disturbances of a closed-loop run: a push of one robot, a slip of one wheel.

Spec syntax (`atrgen sim --disturbance SPEC`, repeatable; also `parse_disturbance`)::

    push:robot=2,size=0.01,dir=90,step=1500
    slip:robot=1,wheel=left,size=0.01,duration=0.2,step=1500[,b=0.3]

* **push** — between step ``step - 1`` and ``step`` the robot is moved `size` metres in direction `dir`
  (degrees in the robot's own frame: 0 = straight ahead, 90 = to its left, -90 or 270 = to its right; default
  90). The true state moves; no wheel turns, so the odometry reports nothing of it. The camera frame at
  ``step`` sees the robot where it now is.
* **slip** — the robot's `wheel` (``left``, ``right`` or ``both``) spins in place: for `duration` seconds
  from step `step` (at least one step) its encoder counts `size` metres of travel in all, spread evenly
  over the steps, that the robot never made. The true state does not move; the odometry reports the phantom
  motion ``ds = size/2`` forward and ``dphi = -size/b`` (left wheel) or ``+size/b`` (right wheel) per (3.5),
  or ``ds = size`` and no turn (both wheels). `b` is the distance between the wheels (default 0.3 m, a
  simulation assumption: the thesis gives no number).

`robot` is any robot 1..n of the configuration simulated (`parse_disturbance` alone checks only ``>= 1``;
`as_disturbances` with `robots` and `check_robots` check the upper end). `step` counts controller steps of the
run (the first is step 0; a push needs ``step >= 1``). Bad specs raise a `ConfigError` naming the field, the
value and what was expected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from atrgen.errors import ConfigError

__all__ = [
    "Push",
    "Slip",
    "Disturbance",
    "parse_disturbance",
    "as_disturbances",
    "check_robots",
    "DEFAULT_WHEELBASE",
    "SPEC_HELP",
]

#: Distance between the wheels [m] a slip's turn is computed with unless the spec gives `b`.
DEFAULT_WHEELBASE = 0.3

SPEC_HELP = (
    "push:robot=1..n,size=M,dir=DEG,step=K  (robot moved M metres, DEG in its frame: 0 ahead, 90 left; "
    "odometry sees nothing) or slip:robot=1..n,wheel=left|right|both,size=M,duration=S,step=K[,b=M] "
    "(the wheel's encoder counts M metres the robot never drove, over S seconds)"
)


@dataclass(frozen=True)
class Push:
    """Robot `robot` (1..n) displaced by `size` m towards `direction_deg` (robot frame) before step `step`."""

    robot: int
    size: float
    step: int
    direction_deg: float = 90.0

    kind = "push"

    def steps(self, ts: float) -> int:
        """A push takes no time."""
        return 1

    def displacement(self, heading: float) -> NDArray[np.float64]:
        """World-frame change of ``[X, Y, phi]`` for a robot heading `heading`."""
        a = heading + math.radians(self.direction_deg)
        return np.array([self.size * math.cos(a), self.size * math.sin(a), 0.0])

    def effect(self) -> tuple[float, float]:
        """How far [m] and how much it turns [rad] the estimate off the truth: its position moves, not its heading."""
        return self.size, 0.0

    def describe(self) -> str:
        return f"push:robot={self.robot},size={self.size:g},dir={self.direction_deg:g},step={self.step}"


@dataclass(frozen=True)
class Slip:
    """Wheel `wheel` of robot `robot` reports `size` m it never drove, over `duration` s from step `step`."""

    robot: int
    wheel: str
    size: float
    duration: float
    step: int
    wheelbase: float = DEFAULT_WHEELBASE

    kind = "slip"

    def steps(self, ts: float) -> int:
        """The steps the phantom travel is spread over (at least one)."""
        return max(1, int(round(self.duration / ts)))

    def phantom_increment(self, heading: float, ts: float) -> NDArray[np.float64]:
        """The motion the odometry reports on top of the true one in one affected step (world frame)."""
        s = self.size / self.steps(ts)
        if self.wheel == "both":
            ds, dphi = s, 0.0
        else:
            ds = 0.5 * s
            dphi = (s if self.wheel == "right" else -s) / self.wheelbase
        a = heading + 0.5 * dphi
        return np.array([ds * math.cos(a), ds * math.sin(a), dphi])

    def effect(self) -> tuple[float, float]:
        """How far [m] and how much [rad] the phantom motion puts the odometry off the truth, in all."""
        if self.wheel == "both":
            return self.size, 0.0
        return 0.5 * self.size, self.size / self.wheelbase

    def describe(self) -> str:
        return (
            f"slip:robot={self.robot},wheel={self.wheel},size={self.size:g},duration={self.duration:g},"
            f"step={self.step},b={self.wheelbase:g}"
        )


Disturbance = Push | Slip

_FIELDS = {
    "push": {"robot", "size", "dir", "step"},
    "slip": {"robot", "wheel", "size", "duration", "step", "b"},
}
_REQUIRED = {"push": {"robot", "size", "step"}, "slip": {"robot", "wheel", "size", "duration", "step"}}


def _float(spec: str, name: str, text: str, *, positive: bool = False, nonneg: bool = False) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v) or (positive and not v > 0) or (nonneg and v < 0):
        want = "a number > 0" if positive else "a number >= 0" if nonneg else "a finite number"
        raise ConfigError(f"--disturbance {spec!r}: {name}={text!r}, expected {want}")
    return v


def _int(spec: str, name: str, text: str, allowed: str, lo: int, hi: int | None = None) -> int:
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or v < lo or (hi is not None and v > hi):
        raise ConfigError(f"--disturbance {spec!r}: {name}={text!r}, expected {allowed}")
    return v


def parse_disturbance(spec: str) -> Disturbance:
    """`Push` or `Slip` from ``KIND:key=value,...`` (see the module docstring)."""
    if not isinstance(spec, str):
        raise ConfigError(f"--disturbance: got {spec!r}, expected a string like {SPEC_HELP}")
    kind, sep, rest = spec.strip().partition(":")
    if not sep or kind not in _FIELDS:
        raise ConfigError(f"--disturbance {spec!r}: kind {kind!r}, expected push or slip: {SPEC_HELP}")
    values: dict[str, str] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in _FIELDS[kind]:
            raise ConfigError(
                f"--disturbance {spec!r}: field {item!r}, expected key=value with key one of {sorted(_FIELDS[kind])}"
            )
        if key in values:
            raise ConfigError(f"--disturbance {spec!r}: field {key!r} given twice, expected it at most once")
        values[key] = value.strip()
    missing = sorted(_REQUIRED[kind] - set(values))
    if missing:
        raise ConfigError(f"--disturbance {spec!r}: missing {', '.join(missing)}, expected {SPEC_HELP}")
    robot = _int(spec, "robot", values["robot"], "an integer >= 1 (robots are numbered from 1)", 1)
    size = _float(spec, "size", values["size"], positive=True)
    if kind == "push":
        step = _int(spec, "step", values["step"], "an integer >= 1 (a push happens between two steps)", 1)
        direction = _float(spec, "dir", values.get("dir", "90"))
        return Push(robot=robot, size=size, step=step, direction_deg=direction)
    step = _int(spec, "step", values["step"], "an integer >= 0", 0)
    wheel = values["wheel"]
    if wheel not in ("left", "right", "both"):
        raise ConfigError(f"--disturbance {spec!r}: wheel={wheel!r}, expected left, right or both")
    duration = _float(spec, "duration", values["duration"], nonneg=True)
    b = _float(spec, "b", values.get("b", str(DEFAULT_WHEELBASE)), positive=True)
    return Slip(robot=robot, wheel=wheel, size=size, duration=duration, step=step, wheelbase=b)


def _robot_range(robots: int) -> str:
    """The robot numbers of a configuration of `robots` robots, as an error message says them."""
    return "1 or 2" if robots == 2 else f"1..{robots}"


def check_robots(disturbances: Any, robots: int, where: str = "the configuration simulated") -> None:
    """Every disturbance's robot is one of the `robots` robots of the configuration (`where` says which one);
    ConfigError naming the disturbance, its robot and the robots there are otherwise."""
    for d in disturbances:
        if not 1 <= d.robot <= robots:
            raise ConfigError(
                f"--disturbance {d.describe()!r}: robot={d.robot}, expected {_robot_range(robots)} "
                f"(robots = {robots} in {where})"
            )


def as_disturbances(items: Any, robots: int | None = None) -> list[Disturbance]:
    """Specs or objects -> a list of disturbances sorted by step (ConfigError on anything else); with `robots`,
    each must name one of that many robots."""
    out: list[Disturbance] = []
    for item in items or ():
        if isinstance(item, (Push, Slip)):
            out.append(item)
        else:
            out.append(parse_disturbance(item))
    if robots is not None:
        check_robots(out, robots)
    return sorted(out, key=lambda d: d.step)
