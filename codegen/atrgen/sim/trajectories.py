"""Reference trajectories of the robots: the thesis's two cases, the fleet case 3 and user files (thesis §5.4).

A trajectory is, per time step k and robot j, ``T_k^j = [X, Y, phi, v, omega]`` (5.38), for 2..8 robots. The
thesis's trajectory 2 is trajectory 1 translated by the object length l, so the two reference points are exactly
l apart at every step. The translation is perpendicular to the direction of travel at the start, robot 2
on the right of robot 1. n robots carrying one object generalise that: robot j's trajectory is robot 1's
translated by its position in the object's frame (x to the right of the start heading, y ahead), so every
pair keeps its distance exactly and all robots drive the same inputs.

Case 1 drives straight up the Y axis (1000 steps). Case 2 (3200 steps) starts along the X axis, drives
1 m straight, then an S of 4 m whose heading rises smoothly to +90° and back to 0°
(``phi(s) = pi/4 (1 - cos(2 pi s / 4 m))``, curvature at most 1.23 1/m), then straight to the end.
Both use the thesis's speed profile: 0 -> 0.2 m/s over the first 100 steps, cruise, 0.2 -> 0 m/s over the
last 200 steps. The reference states are generated with the plant's exact arc step, so the reference
inputs drive the plant exactly along the reference.

Case 3 (`fleet_case`): the case-2 S-curve in seconds (32 s, 1 s up to speed, 2 s down) at any sampling time,
carried by a formation of n robots.

User files give the same five numbers per robot and step (see `load_trajectory`).
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from atrgen.errors import ConfigError
from atrgen.sim.plant import unicycle_step

__all__ = [
    "Trajectory",
    "CSV_COLUMNS",
    "MAX_ROBOTS",
    "csv_columns",
    "fleet_case",
    "speed_profile",
    "leader_trajectory",
    "formation_from_leader",
    "straight_line",
    "s_curve",
    "thesis_case",
    "load_trajectory",
    "check_formation",
    "formation_pairs",
]

#: The header of a two-robot trajectory CSV file, in any order.
CSV_COLUMNS = ("X1", "Y1", "phi1", "v1", "omega1", "X2", "Y2", "phi2", "v2", "omega2")
_FIELDS = ("X", "Y", "phi", "v", "omega")
#: The most robots a trajectory (and the formation problem) holds.
MAX_ROBOTS = 8


def csv_columns(n_robots: int) -> tuple[str, ...]:
    """The header of a trajectory CSV file for `n_robots` robots: X1,Y1,phi1,v1,omega1,X2,... (any order in a file)."""
    return tuple(f"{f}{j}" for j in range(1, n_robots + 1) for f in _FIELDS)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Reference of the robots: each field has shape ``(n_steps, n_robots)`` (column j = robot j+1), 2..8 robots."""

    X: NDArray[np.float64]
    Y: NDArray[np.float64]
    phi: NDArray[np.float64]
    v: NDArray[np.float64]
    omega: NDArray[np.float64]
    name: str = "trajectory"
    # Set in __post_init__: the stacked states and inputs the MPC windows are cut from.
    _states: NDArray[np.float64] = field(init=False, repr=False, compare=False)
    _inputs: NDArray[np.float64] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        shape = np.shape(self.X)
        for f in _FIELDS:
            a = np.asarray(getattr(self, f), dtype=float)
            if a.ndim != 2 or not 2 <= a.shape[1] <= MAX_ROBOTS or a.shape != shape:
                raise ConfigError(
                    f"Trajectory {self.name!r}: field {f} has shape {a.shape}, "
                    f"expected {shape} = (n_steps, n_robots) with 2 <= n_robots <= {MAX_ROBOTS}"
                )
            if not np.all(np.isfinite(a)):
                raise ConfigError(f"Trajectory {self.name!r}: field {f} holds a non-finite value")
            a.setflags(write=False)
            object.__setattr__(self, f, a)
        if shape[0] < 2:
            raise ConfigError(f"Trajectory {self.name!r}: got {shape[0]} step(s), expected at least 2")
        # The MPC asks for a window every step: stack once.
        object.__setattr__(self, "_states", self.states())
        object.__setattr__(self, "_inputs", self.inputs())

    @property
    def n_steps(self) -> int:
        """Number of time steps (reference points per robot)."""
        return int(self.X.shape[0])

    @property
    def n_robots(self) -> int:
        """Number of robots."""
        return int(self.X.shape[1])

    def states(self) -> NDArray[np.float64]:
        """Reference formation states ``[X1 Y1 phi1 X2 Y2 phi2 ...]``, shape ``(n_steps, 3 n_robots)``."""
        return np.stack([c for j in range(self.n_robots) for c in (self.X[:, j], self.Y[:, j], self.phi[:, j])], axis=1)

    def inputs(self) -> NDArray[np.float64]:
        """Reference formation inputs ``[v1 w1 v2 w2 ...]``, shape ``(n_steps, 2 n_robots)``."""
        return np.stack([c for j in range(self.n_robots) for c in (self.v[:, j], self.omega[:, j])], axis=1)

    def window(self, k: int, horizon: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """References of an MPC solve at step k: states k..k+N ``(N+1, 3n)``, inputs k..k+N-1 ``(N, 2n)``.

        Past the end the last point is repeated (the robots are asked to stand still there).
        """
        last = self.n_steps - 1
        idx = np.minimum(np.arange(k, k + horizon + 1), last)
        return self._states[idx], self._inputs[idx[:-1]]

    def positions(self, robot: int) -> NDArray[np.float64]:
        """Reference positions of robot `robot` (0-based), shape ``(n_steps, 2)``."""
        return np.stack([self.X[:, robot], self.Y[:, robot]], axis=1)

    def end_positions(self) -> NDArray[np.float64]:
        """Last reference position of each robot, shape ``(n_robots, 2)``."""
        return np.stack([self.X[-1], self.Y[-1]], axis=1)

    def reference_distance(self, i: int = 0, j: int = 1) -> NDArray[np.float64]:
        """Distance between the reference points of robots i and j (0-based; default 1 and 2) at every step."""
        return np.hypot(self.X[:, i] - self.X[:, j], self.Y[:, i] - self.Y[:, j])


def speed_profile(n_steps: int, v_cruise: float = 0.2, n_accel: int = 100, n_decel: int = 200) -> NDArray[np.float64]:
    """Reference speed per step: a linear ramp 0 -> v over steps 0..n_accel, cruise, v -> 0 over the last n_decel.

    ``v_k = v_cruise * min(1, k / n_accel, (n_steps - 1 - k) / (n_decel - 1))``, so v_0 = 0, v_{n_accel} = v,
    v_{n_steps - n_decel} = v and the last step's speed is 0.
    """
    if n_accel < 1 or n_decel < 2 or n_steps < n_accel + n_decel:
        raise ConfigError(
            f"speed_profile: got n_steps={n_steps}, n_accel={n_accel}, n_decel={n_decel}, "
            "expected n_accel >= 1, n_decel >= 2 and n_steps >= n_accel + n_decel"
        )
    k = np.arange(n_steps, dtype=float)
    return v_cruise * np.minimum(1.0, np.minimum(k / n_accel, (n_steps - 1 - k) / (n_decel - 1)))


def leader_trajectory(
    v: NDArray[np.float64],
    ts: float,
    heading: Callable[[NDArray[np.float64]], NDArray[np.float64]],
    start: tuple[float, float],
) -> NDArray[np.float64]:
    """States ``(n, 3)`` and inputs ``(n, 2)`` of one robot driving `v` along a path of given heading(s).

    The heading is a function of the arc length s driven so far. The inputs are the per-step averages
    (``omega_k = (phi(s_{k+1}) - phi(s_k)) / ts``) and the states follow from them by the exact arc step,
    so the plant driven by the reference inputs reproduces the reference states.
    Returns an ``(n, 5)`` array of ``[X, Y, phi, v, omega]``.
    """
    n = v.shape[0]
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * ts)])
    phi = heading(s)
    omega = np.zeros(n)
    omega[:-1] = np.diff(phi) / ts
    x = np.empty((n, 3))
    x[0] = (start[0], start[1], phi[0])
    for k in range(n - 1):
        x[k + 1] = unicycle_step(x[k], (v[k], omega[k]), ts)
    return np.column_stack([x, v, omega])


def formation_from_leader(leader: NDArray[np.float64], distance: float, name: str, formation: Any = None) -> Trajectory:
    """Trajectory 2 = trajectory 1 translated by `distance`, perpendicular to the start heading, to the right.

    With `formation` (robot positions in the object's frame, ``(n, 2)`` metres: x to the right of the start
    heading, y ahead), robot j is robot 1 translated by its position relative to robot 1's; `distance` is then
    not used. The default formation is ``[[0, 0], [distance, 0]]``, the thesis's pair.
    """
    phi0 = leader[0, 2]
    offsets = np.array([[0.0, 0.0], [distance, 0.0]]) if formation is None else np.asarray(formation, dtype=float)
    s, c = math.sin(phi0), math.cos(phi0)
    robots = [leader]
    for fx, fy in offsets[1:] - offsets[0]:
        follower = leader.copy()
        # Object frame -> world: x along (sin, -cos) of the start heading (its right), y along (cos, sin).
        follower[:, 0] += fx * s + fy * c
        follower[:, 1] += -fx * c + fy * s
        robots.append(follower)
    X, Y, phi, v, omega = (np.column_stack([r[:, i] for r in robots]) for i in range(5))
    return Trajectory(X, Y, phi, v, omega, name=name)


def straight_line(n_steps: int = 1000, ts: float = 0.01, distance: float = 0.5, v_cruise: float = 0.2) -> Trajectory:
    """Case 1: both robots drive straight up the Y axis, robot 2 `distance` to the right of robot 1."""
    v = speed_profile(n_steps, v_cruise)
    leader = leader_trajectory(v, ts, lambda s: np.full_like(s, math.pi / 2), (0.0, 0.0))
    return formation_from_leader(leader, distance, "case 1 (straight line)")


def s_curve(
    n_steps: int = 3200,
    ts: float = 0.01,
    distance: float = 0.5,
    v_cruise: float = 0.2,
    straight_before: float = 1.0,
    s_length: float = 4.0,
    *,
    n_accel: int = 100,
    n_decel: int = 200,
    formation: Any = None,
    name: str = "case 2 (S-curve)",
) -> Trajectory:
    """Case 2: straight along X for `straight_before` m, an S of `s_length` m (heading 0 -> 90° -> 0), straight.

    `formation` (see `formation_from_leader`) carries the object with n robots instead of the thesis's pair.
    """

    def heading(s: NDArray[np.float64]) -> NDArray[np.float64]:
        sigma = np.clip(s - straight_before, 0.0, s_length)
        return 0.25 * math.pi * (1.0 - np.cos(2.0 * math.pi * sigma / s_length))

    v = speed_profile(n_steps, v_cruise, n_accel, n_decel)
    leader = leader_trajectory(v, ts, heading, (0.0, 0.0))
    return formation_from_leader(leader, distance, name, formation)


def fleet_case(formation: Any, ts: float) -> Trajectory:
    """Case 3: the case-2 S-curve (32 s; 0 -> 0.2 m/s in 1 s, down to 0 in the last 2 s) sampled every `ts`
    seconds, carried by `formation` (robot positions in the object's frame, see `formation_from_leader`).

    At ts = 0.01 its robots 1 and 2 of ``[[0, 0], [0.5, 0], ...]`` follow case 2's trajectories exactly.
    """
    per_second = 1.0 / ts
    n_steps, n_accel, n_decel = (int(round(t * per_second)) for t in (32.0, 1.0, 2.0))
    n = len(formation)
    return s_curve(
        n_steps, ts, n_accel=n_accel, n_decel=n_decel, formation=formation, name=f"case 3 ({n} robots, S-curve)"
    )


def thesis_case(case: int, ts: float = 0.01, distance: float = 0.5) -> Trajectory:
    """The thesis's simulation case 1 (straight, 1000 steps) or 2 (S-curve, 3200 steps)."""
    if case == 1:
        return straight_line(ts=ts, distance=distance)
    if case == 2:
        return s_curve(ts=ts, distance=distance)
    raise ConfigError(f"case: got {case!r}, expected 1 (straight line), 2 (S-curve) or a trajectory file")


# --------------------------------------------------------------------------------------------------
# User trajectory files


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise ConfigError(f"{where}: got {value!r}, expected a finite number")
    try:
        f = float(value)
    except ValueError:
        raise ConfigError(f"{where}: got {value!r}, expected a finite number") from None
    if not math.isfinite(f):
        raise ConfigError(f"{where}: got {value!r}, expected a finite number")
    return f


_COLUMN = re.compile(r"(X|Y|phi|v|omega)([1-9][0-9]*)")


def _expected_robots(robots: int | None) -> str:
    return f"{robots} robots" if robots is not None else f"2 to {MAX_ROBOTS} robots"


def _csv_robots(header: list[str], robots: int | None) -> int:
    """How many robots a header names: `robots` when given, else the highest index of X1..omega8 (at least 2)."""
    if robots is not None:
        return robots
    indices = [int(m.group(2)) for m in map(_COLUMN.fullmatch, header) if m and int(m.group(2)) <= MAX_ROBOTS]
    return max([2, *indices])


def _load_csv(path: Path, robots: int | None = None) -> Trajectory:
    """CSV: one header line naming the columns ``csv_columns(n)`` (any order), then one row per step.

    The header decides the number of robots n (its highest index, 2..8; `robots` when given); every robot
    needs all five columns. Blank lines and lines starting with '#' are skipped; line numbers in errors are
    the file's.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the trajectory file ({e})") from None
    rows = [
        (n, line)
        for n, line in enumerate(text.splitlines(), start=1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise ConfigError(
            f"{path}: empty file, expected a header line {','.join(csv_columns(robots or 2))} and one row per step"
        )
    header_line, header_text = rows[0]
    header = [h.strip() for h in next(csv.reader([header_text]))]
    n_robots = _csv_robots(header, robots)
    columns = csv_columns(n_robots)
    missing = [c for c in columns if c not in header]
    unknown = [h for h in header if h not in columns]
    duplicate = sorted({h for h in header if header.count(h) > 1})
    if missing or unknown or duplicate:
        problems = []
        if missing:
            problems.append(f"missing {', '.join(missing)}")
        if unknown:
            problems.append(f"unknown {', '.join(map(repr, unknown))}")
        if duplicate:
            problems.append(f"repeated {', '.join(duplicate)}")
        shown = ",".join(columns) if n_robots == 2 else f"{','.join(columns[:5])},...,{','.join(columns[-5:])}"
        raise ConfigError(
            f"{path}: line {header_line}: header has {'; '.join(problems)}; "
            f"expected the columns {shown} ({_expected_robots(robots)}: X, Y, phi, v, omega of each)"
        )
    data = np.empty((len(rows) - 1, len(columns)))
    for r, (line_no, line) in enumerate(rows[1:]):
        cells = next(csv.reader([line]))
        if len(cells) != len(header):
            raise ConfigError(
                f"{path}: line {line_no}: got {len(cells)} values, "
                f"expected {len(header)} (one per column of the header)"
            )
        for name, cell in zip(header, cells, strict=True):
            data[r, columns.index(name)] = _number(cell.strip(), f"{path}: line {line_no}, column {name}")
    if data.shape[0] < 2:
        raise ConfigError(f"{path}: got {data.shape[0]} row(s) of data, expected at least 2")
    X, Y, phi, v, omega = (data[:, i :: len(_FIELDS)] for i in range(len(_FIELDS)))
    return Trajectory(X, Y, phi, v, omega, name=str(path))


def _load_json(path: Path, ts: float | None, robots: int | None = None) -> Trajectory:
    """JSON: ``{"ts": 0.01, "robots": [{"X": [...], "Y": [...], "phi": [...], "v": [...], "omega": [...]}, {...}]}``.

    2..8 robots (exactly `robots` when given); all lists of equal length (at least 2); `ts` optional, and when
    given it must equal the controller's sampling time.
    """
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the trajectory file ({e})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: line {e.lineno}, column {e.colno}: invalid JSON ({e.msg})") from None
    if not isinstance(doc, dict):
        raise ConfigError(
            f"{path}: got a JSON {type(doc).__name__}, expected an object with keys 'robots' and optionally 'ts'"
        )
    unknown = sorted(set(doc) - {"robots", "ts"})
    if unknown:
        raise ConfigError(
            f"{path}: unknown key(s) {', '.join(map(repr, unknown))}, expected 'robots' and optionally 'ts'"
        )
    if "ts" in doc and ts is not None:
        file_ts = _number(doc["ts"], f"{path}: ts")
        if not math.isclose(file_ts, ts, rel_tol=1e-9):
            raise ConfigError(f"{path}: ts: got {file_ts}, expected the controller's sampling time {ts}")
    entries = doc.get("robots")
    count_ok = robots is None or (isinstance(entries, list) and len(entries) == robots)
    if not isinstance(entries, list) or not 2 <= len(entries) <= MAX_ROBOTS or not count_ok:
        expected = f"{robots}" if robots is not None else f"2 to {MAX_ROBOTS}"
        raise ConfigError(f"{path}: robots: got {entries!r:.60}, expected a list of {expected} objects (one per robot)")
    n = None
    cols: dict[str, list[list[float]]] = {f: [] for f in _FIELDS}
    for j, robot in enumerate(entries):
        if not isinstance(robot, dict):
            raise ConfigError(
                f"{path}: robots[{j}]: got {type(robot).__name__}, expected an object with keys {', '.join(_FIELDS)}"
            )
        extra = sorted(set(robot) - set(_FIELDS))
        missing = [f for f in _FIELDS if f not in robot]
        if extra or missing:
            raise ConfigError(
                f"{path}: robots[{j}]: {'missing ' + ', '.join(missing) if missing else ''}"
                f"{'; ' if missing and extra else ''}{'unknown ' + ', '.join(map(repr, extra)) if extra else ''}; "
                f"expected the keys {', '.join(_FIELDS)}"
            )
        for f in _FIELDS:
            values = robot[f]
            if not isinstance(values, list):
                raise ConfigError(f"{path}: robots[{j}].{f}: got {type(values).__name__}, expected a list of numbers")
            if n is None:
                n = len(values)
            if len(values) != n:
                raise ConfigError(f"{path}: robots[{j}].{f}: got {len(values)} values, expected {n} like robots[0].X")
            cols[f].append([_number(x, f"{path}: robots[{j}].{f}[{i}]") for i, x in enumerate(values)])
    if n is None or n < 2:
        raise ConfigError(f"{path}: got {n or 0} step(s), expected at least 2")
    X, Y, phi, v, omega = (np.array(cols[f]).T for f in _FIELDS)
    return Trajectory(X, Y, phi, v, omega, name=str(path))


def load_trajectory(path: str | Path, ts: float | None = None, robots: int | None = None) -> Trajectory:
    """Read a user trajectory from a ``.csv`` or ``.json`` file (formats in `_load_csv` / `_load_json`).

    Units: metres, radians, m/s, rad/s; one row (list entry) per sampling period of the controller. `robots`,
    when given, is the number of robots the file must hold (the formation's); otherwise any of 2..8.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"trajectory file: {path} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _load_csv(path, robots)
    if suffix == ".json":
        return _load_json(path, ts, robots)
    raise ConfigError(f"trajectory file: {path} has suffix {path.suffix!r}, expected .csv or .json")


def formation_pairs(formation: Any) -> list[tuple[int, int, float]]:
    """Every pair (i, j), i < j (0-based), of a formation ``(n, 2)`` with its nominal distance."""
    f = np.asarray(formation, dtype=float)
    n = f.shape[0]
    return [(i, j, math.hypot(*(f[i] - f[j]))) for i in range(n) for j in range(i + 1, n)]


def check_formation(
    traj: Trajectory, distance: float, delta: float, v_max: float, w_max: float, formation: Any = None
) -> None:
    """Reject a trajectory the formation cannot follow: reference distance outside l ± delta or inputs out of bounds.

    With `formation` (robot positions in the object's frame, ``(n, 2)``) every pair's reference distance must be
    its nominal one ± delta, and the trajectory must have n robots; without it, two robots l = `distance` apart.
    """
    if formation is None:
        if traj.n_robots != 2:
            raise ConfigError(f"{traj.name}: got {traj.n_robots} robots, expected 2 (the two-robot formation)")
        d = traj.reference_distance()
        bad = np.flatnonzero(np.abs(d - distance) > delta)
        if bad.size:
            k = int(bad[0])
            raise ConfigError(
                f"{traj.name}: step {k}: the two reference positions are {d[k]:.6g} m apart, "
                f"expected {distance} ± {delta} m (the object length) at every step"
            )
    else:
        n = len(formation)
        if traj.n_robots != n:
            raise ConfigError(
                f"{traj.name}: got {traj.n_robots} robots, expected {n} (the formation's robots, one per position)"
            )
        for i, j, nominal in formation_pairs(formation):
            d = traj.reference_distance(i, j)
            bad = np.flatnonzero(np.abs(d - nominal) > delta)
            if bad.size:
                k = int(bad[0])
                raise ConfigError(
                    f"{traj.name}: step {k}: the reference positions of robots {i + 1} and {j + 1} are {d[k]:.6g} m "
                    f"apart, expected {nominal:.6g} ± {delta} m (their distance in the formation) at every step"
                )
    for f, bound in (("v", v_max), ("omega", w_max)):
        a = getattr(traj, f)
        over = np.argwhere(np.abs(a) > bound)
        if over.size:
            k, j = (int(i) for i in over[0])
            raise ConfigError(
                f"{traj.name}: step {k}, {f}{j + 1}: got {a[k, j]:.6g}, expected a value in [-{bound}, {bound}]"
            )
