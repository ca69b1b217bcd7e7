"""The built-in problem: two differential-drive ATRs carrying one object (REFERENCE §2, thesis §5.3 "approach C").

State `x = [X1 Y1 phi1 X2 Y2 phi2]`, input `u = [v1 w1 v2 w2]`, horizon N, single shooting.
Parameter vector (DESIGN.md §3): `p = [x0 (6) | xref_0 .. xref_N (6 each) | uref_0 .. uref_{N-1} (4 each)]`.
Every number is a field of `FormationConfig`, overridable from Python or a TOML file.

The model functions (`unicycle_rhs`, `exact_unicycle_step`, `rk4_step`, `euler_step`) accept CasADi
symbols or numpy arrays, so the simulation can use the same formulas as the controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from atrgen.constraints import BallInf, Rectangle
from atrgen.errors import ConfigError
from atrgen.ocp import OptimalControlProblem, euler_step, exact_unicycle_step, is_symbolic, rk4_step, unicycle_rhs
from atrgen.problem import Problem
from atrgen.settings import SolverSettings, check_unknown_keys

__all__ = [
    "NX",
    "NU",
    "FormationConfig",
    "unicycle_rhs",
    "rk4_step",
    "euler_step",
    "exact_unicycle_step",
    "formation_ocp",
    "formation_problem",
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

NX = 6  # [X1 Y1 phi1 X2 Y2 phi2]
NU = 4  # [v1 w1 v2 w2]
DISCRETISATIONS = ("rk4", "euler", "exact")
DISTANCE_CONSTRAINTS = ("penalty", "alm")


def formation_solver_settings(**overrides: Any) -> SolverSettings:
    """The built-in problem's solver settings: Optimization Engine's defaults, changed where the distance band
    binds (docs/BENCHMARKS.md, "Binding band"): the band is soft with an exact penalty (`exact_penalty`), the
    inner and constraint tolerances are tight enough for a band violation <= 1e-5 m and a cost within 1e-3 of
    IPOPT's, and the per-constraint penalties start at 1000 and grow tenfold, for at most 30 outer iterations."""
    base: dict[str, Any] = dict(
        tolerance=1e-5,
        initial_tolerance=1e-5,
        delta_tolerance=5e-6,
        initial_penalty=1000.0,
        penalty_update_factor=10.0,
        max_outer_iterations=30,
        exact_penalty=True,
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


@dataclass(frozen=True)
class FormationConfig:
    """Every number of the two-ATR controller (defaults: thesis Table 5.2).

    q, qf, r are the scalar weights of Q = q I6, Qf = qf I6, R = r I4; `Q`, `Qf`, `R` given as full
    diagonals (6, 6, 4 numbers) take precedence. Inputs are bounded by |v| <= v_max, |omega| <= w_max.

    distance_constraint: "alm" (default) keeps d_i^2 in [(l - delta)^2, (l + delta)^2] as augmented-Lagrangian
    constraints, soft with an exact penalty of weight band_penalty_weight (per m^2 of d^2 outside the band) where
    the band is out of reach; "penalty" is the thesis's form, max(0, ...) = 0 by the quadratic penalty method.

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
    band_margin: float = 0.0
    solver: SolverSettings = field(default_factory=formation_solver_settings)

    def __post_init__(self) -> None:
        if isinstance(self.N, bool) or not isinstance(self.N, int) or not 1 <= self.N <= 1000:
            raise ConfigError(f"FormationConfig.N: got {self.N!r}, expected an integer in [1, 1000]")
        for name in ("Ts", "l", "v_max", "w_max"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        for name in ("q", "qf", "r", "delta"):
            object.__setattr__(self, name, _positive(name, getattr(self, name), allow_zero=True))
        if self.delta >= self.l:
            raise ConfigError(f"FormationConfig.delta: got {self.delta!r}, expected a number < l = {self.l!r}")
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
        for name, n in (("Q", NX), ("Qf", NX), ("R", NU)):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _diag(name, v, n))
        if not isinstance(self.solver, SolverSettings):
            raise ConfigError(f"FormationConfig.solver: got {self.solver!r}, expected SolverSettings")

    # -- effective weights --------------------------------------------------------------------

    @property
    def q_diag(self) -> tuple[float, ...]:
        """Diagonal of the stage state weight Q."""
        return self.Q if self.Q is not None else (self.q,) * NX

    @property
    def qf_diag(self) -> tuple[float, ...]:
        """Diagonal of the terminal state weight Qf."""
        return self.Qf if self.Qf is not None else (self.qf,) * NX

    @property
    def r_diag(self) -> tuple[float, ...]:
        """Diagonal of the input weight R."""
        return self.R if self.R is not None else (self.r,) * NU

    @property
    def controller_delta(self) -> float:
        """Half-width of the band the controller keeps: delta - band_margin."""
        return self.delta - self.band_margin

    @property
    def n_parameters(self) -> int:
        """Length of p: 6 + 6 (N + 1) + 4 N."""
        return parameter_length(self.N)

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
        """Plain dict (for the manifest)."""
        d = asdict(self)
        d["solver"] = self.solver.to_dict()
        return d


def parameter_length(n: int) -> int:
    """Length of the parameter vector for horizon n."""
    return NX + NX * (n + 1) + NU * n


def pack_parameters(x0: Any, xref: Any, uref: Any) -> np.ndarray:
    """p = [x0 | xref_0 .. xref_N | uref_0 .. uref_{N-1}] from x0 (6,), xref (N+1, 6), uref (N, 4)."""
    x0a = np.asarray(x0, dtype=float)
    xr = np.asarray(xref, dtype=float)
    ur = np.asarray(uref, dtype=float)
    if x0a.shape != (NX,):
        raise ConfigError(f"x0: got shape {x0a.shape}, expected ({NX},)")
    if xr.ndim != 2 or xr.shape[1] != NX or xr.shape[0] < 2:
        raise ConfigError(f"xref: got shape {xr.shape}, expected (N+1, {NX}) with N >= 1")
    n = xr.shape[0] - 1
    if ur.shape != (n, NU):
        raise ConfigError(f"uref: got shape {ur.shape}, expected ({n}, {NU}) to match xref's N = {n}")
    return np.concatenate([x0a, xr.reshape(-1), ur.reshape(-1)])


def unpack_parameters(p: Any, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of `pack_parameters`: (x0 (6,), xref (N+1, 6), uref (N, 4))."""
    pa = np.asarray(p, dtype=float).reshape(-1)
    if pa.shape[0] != parameter_length(n):
        raise ConfigError(f"p: got {pa.shape[0]} values, expected {parameter_length(n)} for N = {n}")
    x0 = pa[:NX].copy()
    xref = pa[NX : NX + NX * (n + 1)].reshape(n + 1, NX).copy()
    uref = pa[NX + NX * (n + 1) :].reshape(n, NU).copy()
    return x0, xref, uref


def distance_penalty(x: Any, l: float, delta: float) -> Any:  # noqa: E741
    """[max(0, d^2 - (l+delta)^2), max(0, (l-delta)^2 - d^2)] with d the distance between the robots."""
    if is_symbolic(x):
        d2 = (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2
        return ca.vertcat(ca.fmax(0, d2 - (l + delta) ** 2), ca.fmax(0, (l - delta) ** 2 - d2))
    xa = np.asarray(x, dtype=float).reshape(-1)
    d2 = (xa[0] - xa[3]) ** 2 + (xa[1] - xa[4]) ** 2
    return np.array([max(0.0, d2 - (l + delta) ** 2), max(0.0, (l - delta) ** 2 - d2)])


def formation_ocp(config: FormationConfig | None = None, **overrides: Any) -> OptimalControlProblem:
    """The two-ATR problem as an optimal-control problem (before lowering)."""
    cfg = (config or FormationConfig()).with_overrides(**overrides) if overrides else (config or FormationConfig())
    n = cfg.N
    q = ca.diag(ca.DM(cfg.q_diag))
    qf = ca.diag(ca.DM(cfg.qf_diag))
    r = ca.diag(ca.DM(cfg.r_diag))
    uref_off = NX * (n + 1)

    def stage_cost(x: Any, u: Any, params: Any, i: int) -> Any:
        xt = x - params[NX * i : NX * (i + 1)]
        ut = u - params[uref_off + NU * i : uref_off + NU * (i + 1)]
        return 0.5 * (ca.bilin(q, xt, xt) + ca.bilin(r, ut, ut))

    def terminal_cost(x: Any, params: Any) -> Any:
        xt = x - params[NX * n : NX * (n + 1)]
        return 0.5 * ca.bilin(qf, xt, xt)

    discretisation = "exact_unicycle" if cfg.discretisation == "exact" else cfg.discretisation
    ocp = OptimalControlProblem(NX, NU, n, cfg.Ts, unicycle_rhs, discretisation, parameter_length(n) - NX)
    box = input_bounds(cfg)
    ocp = ocp.with_stage_cost(stage_cost).with_terminal_cost(terminal_cost).with_input_bounds(box.xmin, box.xmax)
    half = cfg.controller_delta
    if cfg.distance_constraint == "alm":
        band = Rectangle(((cfg.l - half) ** 2,), ((cfg.l + half) ** 2,))
        return ocp.with_alm_constraint(lambda x, u, params, i: distance_squared(x), band, range(1, n + 1))
    return ocp.with_penalty_constraint(lambda x, u, params, i: distance_penalty(x, cfg.l, half), range(1, n + 1))


def formation_problem(config: FormationConfig | None = None, **overrides: Any) -> Problem:
    """The two-ATR problem lowered to a single-shooting Problem (4N inputs, 112 parameters for N = 10).

    With `distance_constraint = "alm"` the band is F1 = (d_1^2 .. d_N^2) in one box
    [(l - delta)^2, (l + delta)^2]^N, and the multipliers are kept in BallInf(band_penalty_weight): with the
    solver's `exact_penalty` that bound is the weight of an exact (L1) penalty, so a band the robots cannot
    reach at the first stages is violated by the least (weighted) amount instead of driving the penalty up.
    """
    cfg = (config or FormationConfig()).with_overrides(**overrides) if overrides else (config or FormationConfig())
    prob = formation_ocp(cfg).to_problem()
    if cfg.distance_constraint == "alm":
        n = cfg.N
        half = cfg.controller_delta
        band = Rectangle(((cfg.l - half) ** 2,) * n, ((cfg.l + half) ** 2,) * n)
        prob = prob.with_aug_lagrangian_constraints(prob.f1, band, BallInf(cfg.band_penalty_weight))
    return prob


def distance_squared(x: Any) -> Any:
    """d^2 = (X1 - X2)^2 + (Y1 - Y2)^2."""
    return (x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2


def formation_notes(config: FormationConfig) -> str:
    """Markdown for the generated README: what u and p hold."""
    n = config.N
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


def _margin_words(config: FormationConfig) -> str:
    # empty for the default (no margin), so the default crate's notes keep their bytes
    return f"(kept to ± {config.controller_delta:g} m, margin {config.band_margin:g} m) " if config.band_margin else ""


def _band_words(config: FormationConfig) -> str:
    if config.distance_constraint == "alm":
        return f"augmented Lagrangian on d^2, exact penalty {config.band_penalty_weight:g} where out of reach"
    return "penalty"


def input_bounds(config: FormationConfig) -> Rectangle:
    """The input box of one stage: the problem's bound on every stage and the simulation's saturation."""
    b = (config.v_max, config.w_max, config.v_max, config.w_max)
    return Rectangle(tuple(-v for v in b), b)
