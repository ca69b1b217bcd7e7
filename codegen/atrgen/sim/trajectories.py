"""Reference trajectories of the two robots: the thesis's two cases and user files (thesis §5.4).

A trajectory is, per time step k and robot j, ``T_k^j = [X, Y, phi, v, omega]`` (5.38). The thesis's
trajectory 2 is trajectory 1 translated by the object length l, so the two reference points are exactly
l apart at every step. The translation is perpendicular to the direction of travel at the start, robot 2
on the right of robot 1.

Case 1 drives straight up the Y axis (1000 steps). Case 2 (3200 steps) starts along the X axis, drives
1 m straight, then an S of 4 m whose heading rises smoothly to +90° and back to 0°
(``phi(s) = pi/4 (1 - cos(2 pi s / 4 m))``, curvature at most 1.23 1/m), then straight to the end.
Both use the thesis's speed profile: 0 -> 0.2 m/s over the first 100 steps, cruise, 0.2 -> 0 m/s over the
last 200 steps. The reference states are generated with the plant's exact arc step, so the reference
inputs drive the plant exactly along the reference.

User files give the same ten numbers per step (see `load_trajectory`).
"""

from __future__ import annotations

import csv
import json
import math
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
    "speed_profile",
    "leader_trajectory",
    "formation_from_leader",
    "straight_line",
    "s_curve",
    "thesis_case",
    "load_trajectory",
    "check_formation",
]

#: The header of a trajectory CSV file, in any order.
CSV_COLUMNS = ("X1", "Y1", "phi1", "v1", "omega1", "X2", "Y2", "phi2", "v2", "omega2")
_FIELDS = ("X", "Y", "phi", "v", "omega")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Reference of both robots: each field has shape ``(n_steps, 2)`` (column j = robot j+1)."""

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
            if a.ndim != 2 or a.shape[1] != 2 or a.shape != shape:
                raise ConfigError(
                    f"Trajectory {self.name!r}: field {f} has shape {a.shape}, expected {shape} = (n_steps, 2)"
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

    def states(self) -> NDArray[np.float64]:
        """Reference formation states ``[X1 Y1 phi1 X2 Y2 phi2]``, shape ``(n_steps, 6)``."""
        return np.stack(
            [self.X[:, 0], self.Y[:, 0], self.phi[:, 0], self.X[:, 1], self.Y[:, 1], self.phi[:, 1]], axis=1
        )

    def inputs(self) -> NDArray[np.float64]:
        """Reference formation inputs ``[v1 w1 v2 w2]``, shape ``(n_steps, 4)``."""
        return np.stack([self.v[:, 0], self.omega[:, 0], self.v[:, 1], self.omega[:, 1]], axis=1)

    def window(self, k: int, horizon: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """References of an MPC solve at step k: states k..k+N ``(N+1, 6)``, inputs k..k+N-1 ``(N, 4)``.

        Past the end the last point is repeated (the robots are asked to stand still there).
        """
        last = self.n_steps - 1
        idx = np.minimum(np.arange(k, k + horizon + 1), last)
        return self._states[idx], self._inputs[idx[:-1]]

    def positions(self, robot: int) -> NDArray[np.float64]:
        """Reference positions of robot 0 or 1, shape ``(n_steps, 2)``."""
        return np.stack([self.X[:, robot], self.Y[:, robot]], axis=1)

    def end_positions(self) -> NDArray[np.float64]:
        """Last reference position of each robot, shape ``(2, 2)``."""
        return np.stack([self.X[-1], self.Y[-1]], axis=1)

    def reference_distance(self) -> NDArray[np.float64]:
        """Distance between the two reference points at every step."""
        return np.hypot(self.X[:, 0] - self.X[:, 1], self.Y[:, 0] - self.Y[:, 1])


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


def formation_from_leader(leader: NDArray[np.float64], distance: float, name: str) -> Trajectory:
    """Trajectory 2 = trajectory 1 translated by `distance`, perpendicular to the start heading, to the right."""
    phi0 = leader[0, 2]
    dx, dy = distance * math.sin(phi0), -distance * math.cos(phi0)
    follower = leader.copy()
    follower[:, 0] += dx
    follower[:, 1] += dy
    X, Y, phi, v, omega = (np.column_stack([leader[:, i], follower[:, i]]) for i in range(5))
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
) -> Trajectory:
    """Case 2: straight along X for `straight_before` m, an S of `s_length` m (heading 0 -> 90° -> 0), straight."""

    def heading(s: NDArray[np.float64]) -> NDArray[np.float64]:
        sigma = np.clip(s - straight_before, 0.0, s_length)
        return 0.25 * math.pi * (1.0 - np.cos(2.0 * math.pi * sigma / s_length))

    v = speed_profile(n_steps, v_cruise)
    leader = leader_trajectory(v, ts, heading, (0.0, 0.0))
    return formation_from_leader(leader, distance, "case 2 (S-curve)")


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


def _load_csv(path: Path) -> Trajectory:
    """CSV: one header line naming the ten columns `CSV_COLUMNS` (any order), then one row per step.

    Blank lines and lines starting with '#' are skipped; line numbers in errors are the file's.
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
        raise ConfigError(f"{path}: empty file, expected a header line {','.join(CSV_COLUMNS)} and one row per step")
    header_line, header_text = rows[0]
    header = [h.strip() for h in next(csv.reader([header_text]))]
    missing = [c for c in CSV_COLUMNS if c not in header]
    unknown = [h for h in header if h not in CSV_COLUMNS]
    duplicate = sorted({h for h in header if header.count(h) > 1})
    if missing or unknown or duplicate:
        problems = []
        if missing:
            problems.append(f"missing {', '.join(missing)}")
        if unknown:
            problems.append(f"unknown {', '.join(map(repr, unknown))}")
        if duplicate:
            problems.append(f"repeated {', '.join(duplicate)}")
        raise ConfigError(
            f"{path}: line {header_line}: header has {'; '.join(problems)}; "
            f"expected the columns {','.join(CSV_COLUMNS)}"
        )
    data = np.empty((len(rows) - 1, len(CSV_COLUMNS)))
    for r, (line_no, line) in enumerate(rows[1:]):
        cells = next(csv.reader([line]))
        if len(cells) != len(header):
            raise ConfigError(
                f"{path}: line {line_no}: got {len(cells)} values, "
                f"expected {len(header)} (one per column of the header)"
            )
        for name, cell in zip(header, cells, strict=True):
            data[r, CSV_COLUMNS.index(name)] = _number(cell.strip(), f"{path}: line {line_no}, column {name}")
    if data.shape[0] < 2:
        raise ConfigError(f"{path}: got {data.shape[0]} row(s) of data, expected at least 2")
    X, Y, phi, v, omega = (data[:, [i, i + 5]] for i in range(5))
    return Trajectory(X, Y, phi, v, omega, name=str(path))


def _load_json(path: Path, ts: float | None) -> Trajectory:
    """JSON: ``{"ts": 0.01, "robots": [{"X": [...], "Y": [...], "phi": [...], "v": [...], "omega": [...]}, {...}]}``.

    Exactly two robots; all ten lists of equal length (at least 2); `ts` optional, and when given it must
    equal the controller's sampling time.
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
    robots = doc.get("robots")
    if not isinstance(robots, list) or len(robots) != 2:
        raise ConfigError(f"{path}: robots: got {robots!r:.60}, expected a list of 2 objects (one per robot)")
    n = None
    cols: dict[str, list[list[float]]] = {f: [] for f in _FIELDS}
    for j, robot in enumerate(robots):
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


def load_trajectory(path: str | Path, ts: float | None = None) -> Trajectory:
    """Read a user trajectory from a ``.csv`` or ``.json`` file (formats in `_load_csv` / `_load_json`).

    Units: metres, radians, m/s, rad/s; one row (list entry) per sampling period of the controller.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"trajectory file: {path} does not exist or is not a file")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return _load_csv(path)
    if suffix == ".json":
        return _load_json(path, ts)
    raise ConfigError(f"trajectory file: {path} has suffix {path.suffix!r}, expected .csv or .json")


def check_formation(traj: Trajectory, distance: float, delta: float, v_max: float, w_max: float) -> None:
    """Reject a trajectory the formation cannot follow: reference distance outside l ± delta or inputs out of bounds."""
    d = traj.reference_distance()
    bad = np.flatnonzero(np.abs(d - distance) > delta)
    if bad.size:
        k = int(bad[0])
        raise ConfigError(
            f"{traj.name}: step {k}: the two reference positions are {d[k]:.6g} m apart, "
            f"expected {distance} ± {delta} m (the object length) at every step"
        )
    for f, bound in (("v", v_max), ("omega", w_max)):
        a = getattr(traj, f)
        over = np.argwhere(np.abs(a) > bound)
        if over.size:
            k, j = (int(i) for i in over[0])
            raise ConfigError(
                f"{traj.name}: step {k}, {f}{j + 1}: got {a[k, j]:.6g}, expected a value in [-{bound}, {bound}]"
            )
