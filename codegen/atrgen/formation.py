"""The built-in problem: differential-drive ATRs carrying one object (REFERENCE §2, thesis §5.3 "approach C").

Two robots by default (the thesis's problem); `robots = n` (2..8) with their positions in the object's frame
(`formation`) holds every pair's distance to its nominal value ± delta. Optional: circular obstacles whose
centres and radii are parameters (`obstacles = K`), and limits on the change of the inputs per step
(`a_max`, `alpha_max`), the first step measured from the previously applied input (a parameter); these are part
of the decision set U, a `RateLimitedBox` the solver projects on exactly.

State `x = [X1 Y1 phi1 .. Xn Yn phin]` (3n), input `u = [v1 w1 .. vn wn]` (2n) per stage, horizon N,
single shooting. Parameter vector (DESIGN.md §3, `ParameterLayout`):
`p = [x0 (3n) | xref_0 .. xref_N (3n each) | uref_0 .. uref_{N-1} (2n each) | obstacles (cx cy r, 3 each)
| u_prev (2n, only with a_max or alpha_max)]`; for two robots without extras `[x0 (6) | xref (6 each) | uref (4 each)]`.
Every number is a field of `FormationConfig`, overridable from Python or a TOML file.

The model functions (`unicycle_rhs`, `exact_unicycle_step`, `rk4_step`, `euler_step`) accept CasADi
symbols or numpy arrays, so the simulation can use the same formulas as the controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, NamedTuple, overload

import casadi as ca
import numpy as np

from atrgen.constraints import BallInf, RateLimitedBox, Rectangle
from atrgen.errors import ConfigError
from atrgen.ocp import OptimalControlProblem, euler_step, exact_unicycle_step, is_symbolic, rk4_step, unicycle_rhs
from atrgen.problem import Problem
from atrgen.settings import SolverSettings, check_unknown_keys

__all__ = [
    "NX",
    "NU",
    "MAX_ROBOTS",
    "MAX_OBSTACLES",
    "FormationConfig",
    "FormationParameters",
    "ParameterLayout",
    "default_formation",
    "formation_pairs",
    "pair_distances_squared",
    "obstacle_clearance_squared",
    "unicycle_rhs",
    "rk4_step",
    "euler_step",
    "exact_unicycle_step",
    "formation_ocp",
    "formation_problem",
    "formation_problem_with_rate_rows",
    "parameter_length",
    "pack_parameters",
    "unpack_parameters",
    "distance_penalty",
    "formation_notes",
    "input_bounds",
    "distance_squared",
    "formation_solver_settings",
    "DISTANCE_CONSTRAINTS",
]

NX = 6  # [X1 Y1 phi1 X2 Y2 phi2]: the two-robot default (FormationConfig.nx in general)
NU = 4  # [v1 w1 v2 w2] (FormationConfig.nu in general)
MAX_ROBOTS = 8
#: An upper bound on `obstacles` (each adds robots * N constraint rows).
MAX_OBSTACLES = 32
DISCRETISATIONS = ("rk4", "euler", "exact")
DISTANCE_CONSTRAINTS = ("penalty", "alm")


def formation_solver_settings(**overrides: Any) -> SolverSettings:
    """The built-in problem's solver settings: Optimization Engine's defaults, changed where the distance band
    binds (docs/BENCHMARKS.md, "Binding band"): the band is soft with an exact penalty (`exact_penalty`), the
    inner and constraint tolerances are tight enough for a band violation <= 1e-5 m and a cost within 1e-3 of
    IPOPT's, and the per-constraint penalties start at 1000 and grow tenfold, for at most 30 outer iterations.
    The L-BFGS memory is 30 pairs instead of 10: where the band binds, the inner problems at large penalties
    are ill-conditioned and take 38 % fewer iterations and 21 % fewer instructions (callgrind, 300 binding
    instances; the case-2 replay is unchanged, its solves never fill 10 pairs)."""
    base: dict[str, Any] = dict(
        tolerance=1e-5,
        initial_tolerance=1e-5,
        delta_tolerance=5e-6,
        initial_penalty=1000.0,
        penalty_update_factor=10.0,
        max_outer_iterations=30,
        exact_penalty=True,
        lbfgs_memory=30,
    )
    base.update(overrides)
    return SolverSettings(**base)


def _diag(name: str, value: Any, n: int) -> tuple[float, ...]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(f"FormationConfig.{name}: got {value!r}, expected a list of {n} numbers (the diagonal)")
    if len(value) != n:
        raise ConfigError(f"FormationConfig.{name}: got {len(value)} values, expected {n} (the diagonal)")
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ConfigError(f"FormationConfig.{name}[{i}]: got {v!r}, expected a finite number >= 0")
        out.append(float(v))
    return tuple(out)


def _positive(name: str, value: Any, *, allow_zero: bool = False) -> float:
    ok = not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
    ok = ok and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise ConfigError(
            f"FormationConfig.{name}: got {value!r}, expected a finite number {'>= 0' if allow_zero else '> 0'}"
        )
    return float(value)


def _optional_positive(name: str, value: Any) -> float | None:
    return None if value is None else _positive(name, value)


def _integer(field: str, value: Any, lo: int, hi: int | None = None) -> int:
    """`value` as the integer `field` in [lo, hi] (no upper bound without `hi`); ConfigError naming both otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        expected = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise ConfigError(f"{field}: got {value!r}, expected {expected}")
    return value


def _points(value: Any, robots: int) -> tuple[tuple[float, float], ...]:
    """The `formation` field: `robots` finite (x, y) pairs."""
    where = "FormationConfig.formation"
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence):
        raise ConfigError(f"{where}: got {value!r}, expected a list of {robots} [x, y] positions (metres)")
    if len(value) != robots:
        raise ConfigError(f"{where}: got {len(value)} positions, expected {robots} (one per robot, robots = {robots})")
    out = []
    for i, point in enumerate(value):
        if isinstance(point, (str, bytes)) or not isinstance(point, Sequence) or len(point) != 2:
            raise ConfigError(f"{where}[{i}]: got {point!r}, expected [x, y] (two numbers, metres)")
        for v in point:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ConfigError(f"{where}[{i}]: got {point!r}, expected two finite numbers")
        out.append((float(point[0]), float(point[1])))
    return tuple(out)


def default_formation(robots: int, l: float) -> tuple[tuple[float, float], ...]:  # noqa: E741
    """The formation used when none is given: a regular polygon of side l, robot 1 at the origin, robot 2 at
    (l, 0), counter-clockwise (two robots: [(0, 0), (l, 0)], the thesis's object)."""
    if robots == 2:
        return ((0.0, 0.0), (l, 0.0))
    points = [(0.0, 0.0)]
    x = y = 0.0
    for k in range(robots - 1):
        heading = 2 * math.pi * k / robots
        x, y = x + l * math.cos(heading), y + l * math.sin(heading)
        points.append((x, y))
    return tuple(points)


def formation_pairs(robots: int) -> tuple[tuple[int, int], ...]:
    """Every pair i < j in the order of the distance rows: (0, 1), (0, 2) .. (1, 2) .."""
    return tuple((i, j) for i in range(robots) for j in range(i + 1, robots))


@dataclass(frozen=True)
class FormationConfig:
    """Every number of the formation controller (defaults: thesis Table 5.2, two robots).

    q, qf, r are the scalar weights of Q = q I, Qf = qf I, R = r I; `Q`, `Qf`, `R` given as full
    diagonals (3n, 3n, 2n numbers) take precedence. Inputs are bounded by |v| <= v_max, |omega| <= w_max.

    distance_constraint: "alm" (default) keeps d_i^2 in [(l - delta)^2, (l + delta)^2] as augmented-Lagrangian
    constraints, soft with an exact penalty of weight band_penalty_weight (per m^2 of d^2 outside the band) where
    the band is out of reach; "penalty" is the thesis's form, max(0, ...) = 0 by the quadratic penalty method.
    The obstacle clearances are handled the same way (ALM or penalty); the input-rate limits are part of the
    decision set U (a `RateLimitedBox`, projected on exactly) in either form.

    robots: n in [2, 8]; formation: their positions in the object's frame (metres), every pair (i < j) held at
    its nominal distance ± delta; None is `default_formation(robots, l)` (two robots: l apart).
    obstacles: K circles given as parameters (cx, cy, r each), every robot at stages 1..N kept at a distance
    >= r + obstacle_margin from each centre. a_max [m/s^2], alpha_max [rad/s^2]: |v_k - v_{k-1}| <= a_max Ts and
    |omega_k - omega_{k-1}| <= alpha_max Ts, with u_{-1} the previously applied input (parameter u_prev).

    band_margin tightens the controller's band to delta - band_margin (constraint tightening for the error of the
    state estimate: a plan that keeps the estimated distance that far inside the band keeps the true one inside it
    while the estimate is off by less); the object's band, the simulation's judge, stays delta. Default 0.
    """

    N: int = 10
    Ts: float = 0.01
    q: float = 100.0
    qf: float = 2000.0
    r: float = 0.1
    l: float = 0.5  # noqa: E741 - the thesis's name for the object length
    delta: float = 0.005
    v_max: float = 1.0
    w_max: float = 10.0
    discretisation: str = "rk4"
    Q: tuple[float, ...] | None = None
    Qf: tuple[float, ...] | None = None
    R: tuple[float, ...] | None = None
    distance_constraint: str = "alm"
    band_penalty_weight: float = 1e5
    solver: SolverSettings = field(default_factory=formation_solver_settings)
    robots: int = 2
    formation: tuple[tuple[float, float], ...] | None = None
    obstacles: int = 0
    obstacle_margin: float = 0.05
    a_max: float | None = None
    alpha_max: float | None = None
    band_margin: float = 0.0

    def __post_init__(self) -> None:
        _integer("FormationConfig.N", self.N, 1, 1000)
        for name in ("Ts", "l", "v_max", "w_max"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("q", "qf", "r", "delta"):
            object.__setattr__(self, name, _positive(name, getattr(self, name), allow_zero=True))
        if self.delta >= self.l:
            raise ConfigError(f"FormationConfig.delta: got {self.delta!r}, expected a number < l = {self.l!r}")
        _integer("FormationConfig.robots", self.robots, 2, MAX_ROBOTS)
        if self.formation is not None:
            object.__setattr__(self, "formation", _points(self.formation, self.robots))
            for (i, j), d in zip(self.pairs, self.pair_distances, strict=True):
                if d <= self.delta:
                    raise ConfigError(
                        f"FormationConfig.formation: robots {i + 1} and {j + 1} are {d!r} m apart, expected more "
                        f"than delta = {self.delta!r} m (every pair's distance is held to its nominal value ± delta)"
                    )
        _integer("FormationConfig.obstacles", self.obstacles, 0, MAX_OBSTACLES)
        object.__setattr__(self, "obstacle_margin", _positive("obstacle_margin", self.obstacle_margin, allow_zero=True))
        for name in ("a_max", "alpha_max"):
            object.__setattr__(self, name, _optional_positive(name, getattr(self, name)))
        if self.discretisation not in DISCRETISATIONS:
            raise ConfigError(
                f"FormationConfig.discretisation: got {self.discretisation!r}, expected one of {list(DISCRETISATIONS)}"
            )
        if self.distance_constraint not in DISTANCE_CONSTRAINTS:
            raise ConfigError(
                f"FormationConfig.distance_constraint: got {self.distance_constraint!r}, "
                f"expected one of {list(DISTANCE_CONSTRAINTS)}"
            )
        object.__setattr__(self, "band_penalty_weight", _positive("band_penalty_weight", self.band_penalty_weight))
        object.__setattr__(self, "band_margin", _positive("band_margin", self.band_margin, allow_zero=True))
        if self.band_margin >= self.delta:
            raise ConfigError(
                f"FormationConfig.band_margin: got {self.band_margin!r}, expected a number < delta = {self.delta!r}"
            )
        for name, n in (("Q", self.nx), ("Qf", self.nx), ("R", self.nu)):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _diag(name, v, n))
        if not isinstance(self.solver, SolverSettings):
            raise ConfigError(f"FormationConfig.solver: got {self.solver!r}, expected SolverSettings")

    # -- dimensions ---------------------------------------------------------------------------

    @property
    def nx(self) -> int:
        """State size of one stage: 3 per robot."""
        return self.layout.nx

    @property
    def nu(self) -> int:
        """Input size of one stage: 2 per robot."""
        return self.layout.nu

    @property
    def input_rate(self) -> bool:
        """Whether the input-rate limits (and so the parameter u_prev) are on."""
        return self.a_max is not None or self.alpha_max is not None

    @property
    def layout(self) -> ParameterLayout:
        """Where each part of p is."""
        return ParameterLayout(self.N, self.robots, self.obstacles, self.input_rate)

    @property
    def n_parameters(self) -> int:
        """Length of p: 3n + 3n (N + 1) + 2n N + 3K (+ 2n with rate limits); 112 for the default."""
        return self.layout.length

    @property
    def formation_points(self) -> tuple[tuple[float, float], ...]:
        """The robots' positions in the object's frame (given, or `default_formation`)."""
        return self.formation if self.formation is not None else default_formation(self.robots, self.l)

    @property
    def pairs(self) -> tuple[tuple[int, int], ...]:
        """The robot pairs (i < j) whose distances are held, in the order of their constraint rows."""
        return formation_pairs(self.robots)

    @property
    def pair_distances(self) -> tuple[float, ...]:
        """The nominal distance of every pair [m], in `pairs` order (two robots without a formation: l)."""
        if self.formation is None and self.robots == 2:
            return (self.l,)
        pts = self.formation_points
        return tuple(math.hypot(pts[j][0] - pts[i][0], pts[j][1] - pts[i][1]) for i, j in self.pairs)

    @property
    def is_two_robot_default(self) -> bool:
        """Two robots, no formation, no obstacles, no rate limits: the thesis's problem, built as before."""
        return self.robots == 2 and self.formation is None and self.obstacles == 0 and not self.input_rate

    def pack_parameters(self, x0: Any, xref: Any, uref: Any, obstacles: Any = None, u_prev: Any = None) -> np.ndarray:
        """`pack_parameters` checked against this configuration (robots, N, K obstacles, u_prev iff rate limits)."""
        lay = self.layout
        obs = np.zeros((0, 3)) if obstacles is None else obstacles
        if np.asarray(obs, dtype=float).reshape(-1).shape[0] != 3 * lay.obstacles:
            raise ConfigError(
                f"obstacles: got {np.shape(obs)}, expected ({lay.obstacles}, 3) rows of cx, cy, r "
                f"(FormationConfig.obstacles = {lay.obstacles})"
            )
        if lay.input_rate and u_prev is None:
            raise ConfigError(f"u_prev: got None, expected the previously applied input ({lay.nu},) (rate limits on)")
        if not lay.input_rate and u_prev is not None:
            raise ConfigError("u_prev: got an input, expected None (no a_max or alpha_max in this configuration)")
        p = pack_parameters(x0, xref, uref, obstacles, u_prev)
        if p.shape[0] != lay.length:
            raise ConfigError(f"p: got {p.shape[0]} values, expected {lay.length} (robots = {lay.robots}, N = {lay.N})")
        return p

    def unpack_parameters(self, p: Any) -> FormationParameters:
        """The parts of p (always all five; obstacles (K, 3), u_prev None without rate limits)."""
        return self.layout.unpack(p)

    # -- effective weights --------------------------------------------------------------------

    @property
    def q_diag(self) -> tuple[float, ...]:
        """Diagonal of the stage state weight Q."""
        return self.Q if self.Q is not None else (self.q,) * self.nx

    @property
    def qf_diag(self) -> tuple[float, ...]:
        """Diagonal of the terminal state weight Qf."""
        return self.Qf if self.Qf is not None else (self.qf,) * self.nx

    @property
    def r_diag(self) -> tuple[float, ...]:
        """Diagonal of the input weight R."""
        return self.R if self.R is not None else (self.r,) * self.nu

    @property
    def controller_delta(self) -> float:
        """Half-width of the band the controller keeps: delta - band_margin."""
        return self.delta - self.band_margin

    # -- construction ---------------------------------------------------------------------------

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FormationConfig:
        """Build from a mapping (keys = field names, `solver` a sub-table); unknown keys are rejected by name."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"formation config: got {data!r}, expected a table")
        data = dict(data)
        check_unknown_keys(cls, data, "formation config")
        if "solver" in data and not isinstance(data["solver"], SolverSettings):
            table = data["solver"]
            if not isinstance(table, dict):
                raise ConfigError(f"solver: got {table!r}, expected a table of settings")
            check_unknown_keys(SolverSettings, table, "solver")
            # keys not given keep the built-in problem's defaults, not the generic ones
            data["solver"] = formation_solver_settings(**table)
        for name in ("Q", "Qf", "R"):
            if isinstance(data.get(name), list):
                data[name] = tuple(data[name])
        return cls(**data)

    @classmethod
    def from_toml(cls, path: str | Path) -> FormationConfig:
        """Read a TOML file: top-level keys are fields, `[solver]` holds SolverSettings."""
        import toml

        path = Path(path)
        try:
            data = toml.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"--config: got {str(path)!r}, expected an existing TOML file") from None
        except (toml.TomlDecodeError, UnicodeDecodeError) as err:
            raise ConfigError(f"--config: {str(path)!r} is not valid TOML ({err})") from None
        return cls.from_dict(data)

    def with_overrides(self, **overrides: Any) -> FormationConfig:
        """A copy with some fields replaced (validated again)."""
        check_unknown_keys(type(self), overrides, "formation_problem")
        return replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (for the manifest). The n-robot, obstacle and rate fields appear only when they differ from
        their defaults, so the two-robot problem's manifest (and crate) is what it was before they existed."""
        d = asdict(self)
        d["solver"] = self.solver.to_dict()
        for f in fields(self)[_FIRST_FLEET_FIELD:]:
            if d[f.name] == f.default:
                del d[f.name]
            elif f.name == "formation":
                d[f.name] = [list(pt) for pt in self.formation_points]
        return d


#: Fields from `robots` on (the fleet extensions, then band_margin) are left out of to_dict at their defaults.
_FIRST_FLEET_FIELD = [f.name for f in fields(FormationConfig)].index("robots")


class FormationParameters(NamedTuple):
    """The parts of one parameter vector."""

    x0: np.ndarray  # (3n,)
    xref: np.ndarray  # (N + 1, 3n)
    uref: np.ndarray  # (N, 2n)
    obstacles: np.ndarray  # (K, 3): cx, cy, r
    u_prev: np.ndarray | None  # (2n,), with rate limits only


@dataclass(frozen=True)
class ParameterLayout:
    """Offsets of the parts of p = [x0 | xref_0..N | uref_0..N-1 | obstacles (cx cy r each) | u_prev]."""

    N: int
    robots: int = 2
    obstacles: int = 0
    input_rate: bool = False

    def __post_init__(self) -> None:
        # No class prefix: unpack_parameters and parameter_length build a layout from their arguments.
        _integer("N", self.N, 1)
        _integer("robots", self.robots, 2, MAX_ROBOTS)
        _integer("obstacles", self.obstacles, 0)
        if not isinstance(self.input_rate, bool):
            raise ConfigError(f"input_rate: got {self.input_rate!r}, expected True or False")

    @property
    def nx(self) -> int:
        """State size of one stage."""
        return 3 * self.robots

    @property
    def nu(self) -> int:
        """Input size of one stage."""
        return 2 * self.robots

    @property
    def xref_offset(self) -> int:
        """Start of xref_0."""
        return self.nx

    @property
    def uref_offset(self) -> int:
        """Start of uref_0."""
        return self.nx + self.nx * (self.N + 1)

    @property
    def obstacles_offset(self) -> int:
        """Start of the obstacle block (cx, cy, r of obstacle 1, ...)."""
        return self.uref_offset + self.nu * self.N

    @property
    def u_prev_offset(self) -> int:
        """Start of u_prev (present with rate limits only)."""
        return self.obstacles_offset + 3 * self.obstacles

    @property
    def length(self) -> int:
        """Length of p."""
        return self.u_prev_offset + (self.nu if self.input_rate else 0)

    def unpack(self, p: Any) -> FormationParameters:
        """The parts of p, copied."""
        pa = np.asarray(p, dtype=float).reshape(-1)
        if pa.shape[0] != self.length:
            raise ConfigError(
                f"p: got {pa.shape[0]} values, expected {self.length} for N = {self.N}, robots = {self.robots}, "
                f"obstacles = {self.obstacles}{', with u_prev' if self.input_rate else ''}"
            )
        x0 = pa[: self.nx].copy()
        xref = pa[self.xref_offset : self.uref_offset].reshape(self.N + 1, self.nx).copy()
        uref = pa[self.uref_offset : self.obstacles_offset].reshape(self.N, self.nu).copy()
        obstacles = pa[self.obstacles_offset : self.u_prev_offset].reshape(self.obstacles, 3).copy()
        u_prev = pa[self.u_prev_offset :].copy() if self.input_rate else None
        return FormationParameters(x0, xref, uref, obstacles, u_prev)


def parameter_length(n: int, robots: int = 2, obstacles: int = 0, input_rate: bool = False) -> int:
    """Length of the parameter vector for horizon n (`ParameterLayout`): 112 for two robots and N = 10."""
    return ParameterLayout(n, robots, obstacles, input_rate).length


def pack_parameters(x0: Any, xref: Any, uref: Any, obstacles: Any = None, u_prev: Any = None) -> np.ndarray:
    """p = [x0 | xref_0 .. xref_N | uref_0 .. uref_{N-1} | obstacles | u_prev] from x0 (3n,), xref (N+1, 3n),
    uref (N, 2n), obstacles (K, 3) rows of cx, cy, r (None: none) and u_prev (2n,) (None: no rate limits).
    The number of robots n is x0's length / 3."""
    x0a = np.asarray(x0, dtype=float)
    if x0a.ndim != 1 or x0a.shape[0] % 3 or not 2 <= x0a.shape[0] // 3 <= MAX_ROBOTS:
        raise ConfigError(
            f"x0: got shape {x0a.shape}, expected ({NX},) (two robots) or (3n,) for n in [2, {MAX_ROBOTS}] robots"
        )
    nx = x0a.shape[0]
    nu = 2 * (nx // 3)
    xr = np.asarray(xref, dtype=float)
    ur = np.asarray(uref, dtype=float)
    if xr.ndim != 2 or xr.shape[1] != nx or xr.shape[0] < 2:
        raise ConfigError(f"xref: got shape {xr.shape}, expected (N+1, {nx}) with N >= 1")
    n = xr.shape[0] - 1
    if ur.shape != (n, nu):
        raise ConfigError(f"uref: got shape {ur.shape}, expected ({n}, {nu}) to match xref's N = {n}")
    parts = [x0a, xr.reshape(-1), ur.reshape(-1)]
    if obstacles is not None:
        obs = np.asarray(obstacles, dtype=float)
        if obs.ndim != 2 or obs.shape[1] != 3:
            raise ConfigError(f"obstacles: got shape {obs.shape}, expected (K, 3): rows of cx, cy, r")
        if not np.all(np.isfinite(obs)) or np.any(obs[:, 2] < 0):
            raise ConfigError(f"obstacles: got {obs.tolist()!r}, expected finite cx, cy and a radius r >= 0")
        parts.append(obs.reshape(-1))
    if u_prev is not None:
        up = np.asarray(u_prev, dtype=float)
        if up.shape != (nu,):
            raise ConfigError(f"u_prev: got shape {up.shape}, expected ({nu},), the previously applied input")
        parts.append(up)
    return np.concatenate(parts)


@overload
def unpack_parameters(
    p: Any, n: int, *, robots: int = 2, obstacles: Literal[0] = 0, input_rate: Literal[False] = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


@overload
def unpack_parameters(
    p: Any, n: int, *, robots: int = 2, obstacles: int = 0, input_rate: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | FormationParameters: ...


def unpack_parameters(
    p: Any, n: int, *, robots: int = 2, obstacles: int = 0, input_rate: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | FormationParameters:
    """Inverse of `pack_parameters`: (x0 (3n,), xref (N+1, 3n), uref (N, 2n)), or with obstacles or rate limits
    a `FormationParameters` (x0, xref, uref, obstacles (K, 3), u_prev)."""
    parts = ParameterLayout(n, robots, obstacles, input_rate).unpack(p)
    if obstacles == 0 and not input_rate:
        return parts.x0, parts.xref, parts.uref
    return parts


def distance_penalty(x: Any, l: float, delta: float) -> Any:  # noqa: E741
    """[max(0, d^2 - (l+delta)^2), max(0, (l-delta)^2 - d^2)] with d the distance between the robots."""
    if is_symbolic(x):
        d2 = (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2
        return ca.vertcat(ca.fmax(0, d2 - (l + delta) ** 2), ca.fmax(0, (l - delta) ** 2 - d2))
    xa = np.asarray(x, dtype=float).reshape(-1)
    d2 = (xa[0] - xa[3]) ** 2 + (xa[1] - xa[4]) ** 2
    return np.array([max(0.0, d2 - (l + delta) ** 2), max(0.0, (l - delta) ** 2 - d2)])


def pair_distances_squared(x: Any, pairs: Sequence[tuple[int, int]] = ((0, 1),)) -> Any:
    """d_ij^2 = (Xi - Xj)^2 + (Yi - Yj)^2 for each pair (robots counted from 0), in order; symbolic or numeric.
    One pair gives the bare expression (for (0, 1) the same as `distance_squared`)."""
    if is_symbolic(x):
        rows = [(x[3 * i] - x[3 * j]) ** 2 + (x[3 * i + 1] - x[3 * j + 1]) ** 2 for i, j in pairs]
        return rows[0] if len(rows) == 1 else ca.vertcat(*rows)
    xa = np.asarray(x, dtype=float).reshape(-1)
    return np.array([(xa[3 * i] - xa[3 * j]) ** 2 + (xa[3 * i + 1] - xa[3 * j + 1]) ** 2 for i, j in pairs])


def obstacle_clearance_squared(x: Any, obstacles: Any, robots: int, margin: float) -> Any:
    """||(Xi, Yi) - c_k||^2 - (r_k + margin)^2 for every obstacle k and robot i (obstacle-major), >= 0 when clear.

    `obstacles` holds cx, cy, r per obstacle (a flat vector of 3K, symbolic or numeric, or a (K, 3) array).
    """
    if is_symbolic(x, obstacles):
        k_count = obstacles.numel() // 3
        rows = []
        for k in range(k_count):
            cx, cy, r = obstacles[3 * k], obstacles[3 * k + 1], obstacles[3 * k + 2]
            for i in range(robots):
                rows.append((x[3 * i] - cx) ** 2 + (x[3 * i + 1] - cy) ** 2 - (r + margin) ** 2)
        return ca.vertcat(*rows)
    xa = np.asarray(x, dtype=float).reshape(-1)
    obs = np.asarray(obstacles, dtype=float).reshape(-1, 3)
    pos = np.stack([xa[0 : 3 * robots : 3], xa[1 : 3 * robots : 3]], axis=1)
    d2 = ((pos[None, :, :] - obs[:, None, :2]) ** 2).sum(axis=2)
    return (d2 - (obs[:, 2:3] + margin) ** 2).reshape(-1)


def _band_penalty(d2: Any, nominal: float, delta: float) -> Any:
    return ca.vertcat(ca.fmax(0, d2 - (nominal + delta) ** 2), ca.fmax(0, (nominal - delta) ** 2 - d2))


def _config_with(config: FormationConfig | None, overrides: dict[str, Any]) -> FormationConfig:
    """`config` (the built-in one when None) with the builders' keyword `overrides` applied, if any."""
    cfg = config or FormationConfig()
    return cfg.with_overrides(**overrides) if overrides else cfg


def formation_ocp(config: FormationConfig | None = None, **overrides: Any) -> OptimalControlProblem:
    """The formation problem as an optimal-control problem (before lowering; the input-rate limits, which couple
    consecutive stages, are added by `formation_problem` to U, by `formation_problem_with_rate_rows` as rows)."""
    cfg = _config_with(config, overrides)
    n, nx, nu = cfg.N, cfg.nx, cfg.nu
    q = ca.diag(ca.DM(cfg.q_diag))
    qf = ca.diag(ca.DM(cfg.qf_diag))
    r = ca.diag(ca.DM(cfg.r_diag))
    uref_off = nx * (n + 1)

    def stage_cost(x: Any, u: Any, params: Any, i: int) -> Any:
        xt = x - params[nx * i : nx * (i + 1)]
        ut = u - params[uref_off + nu * i : uref_off + nu * (i + 1)]
        return 0.5 * (ca.bilin(q, xt, xt) + ca.bilin(r, ut, ut))

    def terminal_cost(x: Any, params: Any) -> Any:
        xt = x - params[nx * n : nx * (n + 1)]
        return 0.5 * ca.bilin(qf, xt, xt)

    discretisation = "exact_unicycle" if cfg.discretisation == "exact" else cfg.discretisation
    ocp = OptimalControlProblem(nx, nu, n, cfg.Ts, unicycle_rhs, discretisation, cfg.n_parameters - nx)
    box = input_bounds(cfg)
    ocp = ocp.with_stage_cost(stage_cost).with_terminal_cost(terminal_cost).with_input_bounds(box.xmin, box.xmax)
    pairs, nominal = cfg.pairs, cfg.pair_distances
    stages = range(1, n + 1)
    half = cfg.controller_delta  # the band the controller keeps (band_margin inside delta)
    if cfg.distance_constraint == "alm":
        band = Rectangle(tuple((d - half) ** 2 for d in nominal), tuple((d + half) ** 2 for d in nominal))
        ocp = ocp.with_alm_constraint(lambda x, u, params, i: pair_distances_squared(x, pairs), band, stages)
    elif len(pairs) == 1 and nominal == (cfg.l,):
        ocp = ocp.with_penalty_constraint(lambda x, u, params, i: distance_penalty(x, cfg.l, half), stages)
    else:
        ocp = ocp.with_penalty_constraint(
            lambda x, u, params, i: ca.vertcat(
                *(
                    _band_penalty(pair_distances_squared(x, (pair,)), d, half)
                    for pair, d in zip(pairs, nominal, strict=True)
                )
            ),
            stages,
        )
    if cfg.obstacles:
        lay = cfg.layout
        start, stop = lay.obstacles_offset - nx, lay.u_prev_offset - nx  # params = p[nx:]

        def clearance(x: Any, u: Any, params: Any, i: int) -> Any:
            return obstacle_clearance_squared(x, params[start:stop], cfg.robots, cfg.obstacle_margin)

        if cfg.distance_constraint == "alm":
            rows = cfg.obstacles * cfg.robots
            ocp = ocp.with_alm_constraint(clearance, Rectangle((0.0,) * rows, (math.inf,) * rows), stages)
        else:
            ocp = ocp.with_penalty_constraint(lambda x, u, params, i: ca.fmax(0, -clearance(x, u, params, i)), stages)
    return ocp


def _rate_rows(cfg: FormationConfig, u: Any, p: Any) -> tuple[Any, list[float]]:
    """The input changes u_k - u_{k-1} that are limited (u_{-1} = u_prev), stage-major, and each one's bound."""
    nu, lay = cfg.nu, cfg.layout
    limits = [(j, limit * cfg.Ts) for j, limit in enumerate((cfg.a_max, cfg.alpha_max)) if limit is not None]
    previous = p[lay.u_prev_offset : lay.u_prev_offset + nu]
    rows, bounds = [], []
    for k in range(cfg.N):
        current = u[nu * k : nu * (k + 1)]
        for robot in range(cfg.robots):
            for j, bound in limits:
                rows.append(current[2 * robot + j] - previous[2 * robot + j])
                bounds.append(bound)
        previous = current
    return ca.vertcat(*rows), bounds


def formation_problem(config: FormationConfig | None = None, **overrides: Any) -> Problem:
    """The formation problem lowered to a single-shooting Problem (4N inputs, 112 parameters for the default).

    With `distance_constraint = "alm"` the band is F1 = (d_1^2 .. d_N^2) in one box
    [(l - delta)^2, (l + delta)^2]^N, and the multipliers are kept in BallInf(band_penalty_weight): with the
    solver's `exact_penalty` that bound is the weight of an exact (L1) penalty, so a band the robots cannot
    reach at the first stages is violated by the least (weighted) amount instead of driving the penalty up.
    For n robots F1 holds every pair's d^2 per stage (pair order), then the obstacle clearances (stages 1..N,
    obstacle-major, in [0, inf)); with "penalty" F2 holds max(0, .) of the same rows.

    The input-rate limits (a_max, alpha_max) are part of U, whichever the distance_constraint: U is a
    `RateLimitedBox` (the input box and |u_k - u_k-1| <= limit * Ts per channel, u_-1 = u_prev read from p),
    onto which the runtime projects exactly. As constraint rows they made the augmented Lagrangian
    ill-conditioned (docs/BENCHMARKS.md, "Fleets"); `formation_problem_with_rate_rows` is the row form, for
    peers that have no such set.
    """
    cfg = _config_with(config, overrides)
    prob = _with_distance_rows(cfg, formation_ocp(cfg).to_problem(), None, [])
    return prob.with_constraints(_rate_limited_inputs(cfg)) if cfg.input_rate else prob


def formation_problem_with_rate_rows(config: FormationConfig | None = None, **overrides: Any) -> Problem:
    """`formation_problem` with the input-rate limits as constraint rows instead of in U: after the band and the
    clearance rows, the input changes (stage-major, robot, v then omega) in [-a Ts, a Ts] as F1 rows ("alm") or
    max(0, |du| - a Ts) as F2 rows ("penalty"), and U the plain input box. The form of IPOPT's hard-constrained
    reference and of Optimization Engine, which has no rate-limited set (`atrgen.bench.fleet`). Without rate
    limits it is `formation_problem`."""
    cfg = _config_with(config, overrides)
    prob = formation_ocp(cfg).to_problem()
    rate, rate_bounds = _rate_rows(cfg, prob.u, prob.p) if cfg.input_rate else (None, [])
    return _with_distance_rows(cfg, prob, rate, rate_bounds)


def _rate_limited_inputs(cfg: FormationConfig) -> RateLimitedBox:
    """U with rate limits: every stage's input box, each channel's change per step at most its limit * Ts (v:
    a_max, omega: alpha_max; a limit not given is inf), u_-1 = u_prev from p."""
    box = input_bounds(cfg)
    assert box.xmin is not None and box.xmax is not None
    limits = tuple(math.inf if a is None else a * cfg.Ts for a in (cfg.a_max, cfg.alpha_max)) * cfg.robots
    return RateLimitedBox(cfg.N, box.xmin, box.xmax, limits, cfg.layout.u_prev_offset)


def _with_distance_rows(cfg: FormationConfig, prob: Problem, rate: Any, rate_bounds: list[float]) -> Problem:
    """The band and clearance rows of `prob` (from `formation_ocp`) as the ALM's F1 in its box (penalty form: they
    are already F2), with the rate rows `rate` (bounds +-rate_bounds) after them, or none (rate None)."""
    if cfg.distance_constraint == "alm":
        n = cfg.N
        half = cfg.controller_delta
        lower = tuple((d - half) ** 2 for d in cfg.pair_distances) * n
        upper = tuple((d + half) ** 2 for d in cfg.pair_distances) * n
        clear_rows = n * cfg.obstacles * cfg.robots
        lower += (0.0,) * clear_rows + tuple(-b for b in rate_bounds)
        upper += (math.inf,) * clear_rows + tuple(rate_bounds)
        f1 = prob.f1 if rate is None else ca.vertcat(prob.f1, rate)
        prob = prob.with_aug_lagrangian_constraints(f1, Rectangle(lower, upper), BallInf(cfg.band_penalty_weight))
    elif rate is not None:
        bound = ca.DM(rate_bounds)
        prob = prob.with_penalty_constraints(ca.vertcat(prob.f2, ca.fmax(0, rate - bound), ca.fmax(0, -rate - bound)))
    return prob


def distance_squared(x: Any) -> Any:
    """d^2 = (X1 - X2)^2 + (Y1 - Y2)^2."""
    return (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2


def formation_notes(config: FormationConfig) -> str:
    """Markdown for the generated README: what u and p hold."""
    n = config.N
    if not config.is_two_robot_default:
        return _fleet_notes(config)
    return (
        f"Two ATRs, state `[X1 Y1 phi1 X2 Y2 phi2]`, input `[v1 w1 v2 w2]`, horizon N = {n}, Ts = {config.Ts} s, "
        f"{config.discretisation} discretisation, distance l = {config.l} m ± {config.delta} m "
        f"{_margin_words(config)}"
        f"({_band_words(config)}, stages 1..N).\n\n"
        f"- `u = [u_0 .. u_{n - 1}]`, 4 numbers per stage; "
        f"|v| <= {config.v_max} m/s, |omega| <= {config.w_max} rad/s.\n"
        f"- `p = [x0 (6) | xref_0 .. xref_{n} (6 each) | uref_0 .. uref_{n - 1} (4 each)]`, "
        f"{parameter_length(n)} numbers."
    )


def _fleet_notes(config: FormationConfig) -> str:
    """The notes of an n-robot / obstacle / rate-limited problem: what each constraint and each part of p is."""
    n, k, m = config.N, config.robots, config.obstacles
    nx, nu, lay = config.nx, config.nu, config.layout
    points = ", ".join(f"({x:g}, {y:g})" for x, y in config.formation_points)
    pairs = ", ".join(
        f"{i + 1}-{j + 1}: {d:.6g} m" for (i, j), d in zip(config.pairs, config.pair_distances, strict=True)
    )
    lines = [
        f"{k} ATRs at {points} m in the object's frame, state `[X1 Y1 phi1 .. X{k} Y{k} phi{k}]` ({nx}), "
        f"input `[v1 w1 .. v{k} w{k}]` ({nu}), horizon N = {n}, Ts = {config.Ts} s, {config.discretisation} "
        f"discretisation. Every pair's distance is held to its nominal value ± {config.delta} m "
        f"({_band_words(config)}, stages 1..N): {pairs}.",
        "",
        f"- `u = [u_0 .. u_{n - 1}]`, {nu} numbers per stage; |v| <= {config.v_max} m/s, "
        f"|omega| <= {config.w_max} rad/s.",
    ]
    if m:
        lines.append(
            f"- {m} circular obstacle(s): every robot at stages 1..N at least r + {config.obstacle_margin} m from "
            f"each centre ({'augmented Lagrangian' if config.distance_constraint == 'alm' else 'penalty'}); an "
            "obstacle not in use can be parked far away (e.g. 1e3 m, r = 0)."
        )
    if config.input_rate:
        parts = []
        if config.a_max is not None:
            parts.append(f"|v_k - v_(k-1)| <= {config.a_max} m/s^2 * Ts")
        if config.alpha_max is not None:
            parts.append(f"|omega_k - omega_(k-1)| <= {config.alpha_max} rad/s^2 * Ts")
        lines.append(
            f"- Input rate: {' and '.join(parts)}, u_(-1) = u_prev (the input applied last). Part of U "
            "(`RateLimitedBox`, projected on exactly); a u_prev outside the input box is clamped into it first."
        )
    layout = [
        f"x0 ({nx}) @0",
        f"xref_0 .. xref_{n} ({nx} each) @{lay.xref_offset}",
        f"uref_0 .. uref_{n - 1} ({nu} each) @{lay.uref_offset}",
    ]
    if m:
        layout.append(f"obstacles (cx cy r, {m} x 3) @{lay.obstacles_offset}")
    if config.input_rate:
        layout.append(f"u_prev ({nu}) @{lay.u_prev_offset}")
    lines.append(f"- `p = [{' | '.join(layout)}]`, {lay.length} numbers (`@` = offset).")
    return "\n".join(lines)


def _margin_words(config: FormationConfig) -> str:
    # empty for the default (no margin), so the default crate's notes keep their bytes
    return f"(kept to ± {config.controller_delta:g} m, margin {config.band_margin:g} m) " if config.band_margin else ""


def _band_words(config: FormationConfig) -> str:
    if config.distance_constraint == "alm":
        return f"augmented Lagrangian on d^2, exact penalty {config.band_penalty_weight:g} where out of reach"
    return "penalty"


def input_bounds(config: FormationConfig) -> Rectangle:
    """The input box of one stage: the problem's bound on every stage and the simulation's saturation."""
    b = (config.v_max, config.w_max) * config.robots
    return Rectangle(tuple(-v for v in b), b)
