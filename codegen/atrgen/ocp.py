"""The optimal-control layer: states, inputs, dynamics, horizon, costs, bounds, path constraints.

`OptimalControlProblem.to_problem()` lowers it to a single-shooting `Problem`: the decision
vector is the stacked inputs `u = [u_0 .. u_{N-1}]`, the states are rolled out from
`x_0 = p[:nx]` with the chosen discretisation, and the parameter vector is
`p = [x_0 (nx) | params (n_params)]`.

Like `Problem`, every `with_*` method returns a new object.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from atrgen.constraints import CartesianProduct, Constraint, NoConstraints, Rectangle
from atrgen.errors import ConfigError
from atrgen.problem import Problem
from atrgen.stage_model import StageRows, stage_structure

__all__ = [
    "OptimalControlProblem",
    "rk4_step",
    "euler_step",
    "unicycle_rhs",
    "exact_unicycle_step",
    "DISCRETISATIONS",
    "is_symbolic",
]

Vector = Any  # a CasADi SX/MX/DM column or a numpy array
Dynamics = Callable[[Vector, Vector], Vector]
Step = Callable[[Vector, Vector, float], Vector]


def rk4_step(f: Dynamics, x: Vector, u: Vector, ts: float) -> Vector:
    """Classic 4th-order Runge-Kutta step of dx/dt = f(x, u) with the input held over `ts` (thesis 3.10)."""
    k1 = f(x, u)
    k2 = f(x + ts / 2 * k1, u)
    k3 = f(x + ts / 2 * k2, u)
    k4 = f(x + ts * k3, u)
    return x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def euler_step(f: Dynamics, x: Vector, u: Vector, ts: float) -> Vector:
    """Forward Euler step (thesis 3.9)."""
    return x + ts * f(x, u)


# Below this |omega * Ts / 2| the exact step uses the Taylor series of sin(h)/h (error < 1e-21).
_SINC_SWITCH = 1e-3


def is_symbolic(*xs: Any) -> bool:
    """True when any argument is a CasADi symbol (SX/MX): model functions then build expressions, not numbers."""
    return any(isinstance(x, (ca.SX, ca.MX)) for x in xs)


def unicycle_rhs(x: Any, u: Any) -> Any:
    """Continuous dynamics of k stacked unicycles (thesis 3.4): x = [X Y phi]*k, u = [v omega]*k."""
    if is_symbolic(x, u):
        k = x.numel() // 3
        rows = []
        for j in range(k):
            phi, v, w = x[3 * j + 2], u[2 * j], u[2 * j + 1]
            rows += [v * ca.cos(phi), v * ca.sin(phi), w]
        return ca.vertcat(*rows)
    x = np.asarray(x, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    out = np.empty_like(x)
    out[0::3] = u[0::2] * np.cos(x[2::3])
    out[1::3] = u[0::2] * np.sin(x[2::3])
    out[2::3] = u[1::2]
    return out


def _sinc_sym(h: Any) -> Any:
    small = ca.fabs(h) < _SINC_SWITCH
    # The guarded denominator keeps sin(h)/h (and its derivative) finite on the branch not taken.
    safe = ca.if_else(small, 1.0, h)
    return ca.if_else(small, 1 - h**2 / 6 + h**4 / 120, ca.sin(safe) / safe)


def _sinc_num(h: np.ndarray) -> np.ndarray:
    small = np.abs(h) < _SINC_SWITCH
    safe = np.where(small, 1.0, h)
    return np.where(small, 1 - h**2 / 6 + h**4 / 120, np.sin(safe) / safe)


def exact_unicycle_step(x: Any, u: Any, ts: float) -> Any:
    """Exact motion along a circular arc over `ts` (thesis 3.7), k stacked unicycles.

    Written as X+ = X + v ts sinc(w ts/2) cos(phi + w ts/2) (same for Y with sin), which equals (3.7)
    for w != 0 and tends smoothly to the straight-line step as w -> 0, so it is safe to differentiate.
    """
    if is_symbolic(x, u):
        k = x.numel() // 3
        rows = []
        for j in range(k):
            X, Y, phi = x[3 * j], x[3 * j + 1], x[3 * j + 2]
            v, w = u[2 * j], u[2 * j + 1]
            h = w * ts / 2
            s = v * ts * _sinc_sym(h)
            rows += [X + s * ca.cos(phi + h), Y + s * ca.sin(phi + h), phi + w * ts]
        return ca.vertcat(*rows)
    x = np.asarray(x, dtype=float).reshape(-1)
    u = np.asarray(u, dtype=float).reshape(-1)
    v, w = u[0::2], u[1::2]
    h = w * ts / 2
    s = v * ts * _sinc_num(h)
    out = np.empty_like(x)
    out[0::3] = x[0::3] + s * np.cos(x[2::3] + h)
    out[1::3] = x[1::3] + s * np.sin(x[2::3] + h)
    out[2::3] = x[2::3] + w * ts
    return out


class UnicycleRk4:
    """`rk4_step(unicycle_rhs, x, u, ts)` for symbolic inputs with half the transcendental functions.

    For a unicycle the RK4 stages see the headings phi, phi + a, phi + a, phi + 2a (a = w ts / 2), so
    with sin/cos of phi and of a the other two follow by angle addition, and sin/cos of the next heading
    (phi + 2a) are carried to the next step of the same rollout instead of being computed again: one
    sin/cos pair per unicycle and step instead of three. The expressions are the same function up to
    rounding (the carried sin/cos drift by ~1e-16 per step). Numeric inputs go to `rk4_step`.
    One instance per rollout: it remembers the headings of its last output.
    """

    def __init__(self) -> None:
        self._carried: list[tuple[Any, Any, Any]] = []  # (heading SX, sin, cos) of the last output

    def _sin_cos(self, phi: Any) -> tuple[Any, Any]:
        for known, s, c in self._carried:
            if ca.is_equal(phi, known, 0):
                return s, c
        return ca.sin(phi), ca.cos(phi)

    def __call__(self, x: Any, u: Any, ts: float) -> Any:
        if not is_symbolic(x, u):
            return rk4_step(unicycle_rhs, x, u, ts)
        k = x.numel() // 3
        rows, carried = [], []
        for j in range(k):
            X, Y, phi = x[3 * j], x[3 * j + 1], x[3 * j + 2]
            v, w = u[2 * j], u[2 * j + 1]
            s0, c0 = self._sin_cos(phi)
            a = ts / 2 * w
            sa, ca_ = ca.sin(a), ca.cos(a)
            s1, c1 = s0 * ca_ + c0 * sa, c0 * ca_ - s0 * sa  # heading phi + a (stages 2 and 3)
            s2, c2 = s1 * ca_ + c1 * sa, c1 * ca_ - s1 * sa  # heading phi + 2a (stage 4, next step)
            # x + ts/6 (k1 + 2 k2 + 2 k3 + k4), stages 2 and 3 being equal for a unicycle
            phi_next = phi + ts / 6 * (w + 2 * w + 2 * w + w)
            rows += [
                X + ts / 6 * (v * c0 + 4 * (v * c1) + v * c2),
                Y + ts / 6 * (v * s0 + 4 * (v * s1) + v * s2),
                phi_next,
            ]
            carried.append((phi_next, s2, c2))
        self._carried = carried
        return ca.vertcat(*rows)


DISCRETISATIONS = ("rk4", "euler", "exact_unicycle")


@dataclass(frozen=True)
class _PathConstraint:
    fn: Callable[..., Any]
    stages: tuple[int, ...]
    c_set: Constraint | None  # None = penalty (F2 = 0)


@dataclass(frozen=True)
class OptimalControlProblem:
    """A discrete-time optimal control problem over `horizon` steps of length `ts`.

    dynamics: continuous `xdot = f(x, u)` (used with "rk4" or "euler"); may be None with
      "exact_unicycle" (k stacked unicycles, thesis 3.7) or a callable `step(x, u, ts) -> x_next`.
    n_params: length of the user parameter block after `x_0` in `p`.
    Cost callables: `stage_cost(x_i, u_i, params, i)` for i = 0..N-1, `terminal_cost(x_N, params)`.
    Path constraints: `fn(x_i, u_i, params, i)` at the given stages (default 1..N, the predicted
      states); `u_i` is None at stage N.
    """

    nx: int
    nu: int
    horizon: int
    ts: float
    dynamics: Dynamics | None = None
    discretisation: str | Step = "rk4"
    n_params: int = 0
    stage_cost: Callable[..., Any] | None = None
    terminal_cost: Callable[..., Any] | None = None
    input_lower: tuple[tuple[float, ...], ...] | None = None
    input_upper: tuple[tuple[float, ...], ...] | None = None
    path_constraints: tuple[_PathConstraint, ...] = field(default=())

    def __post_init__(self) -> None:
        for name in ("nx", "nu", "horizon"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"OptimalControlProblem.{name}: got {v!r}, expected an integer >= 1")
        if isinstance(self.n_params, bool) or not isinstance(self.n_params, int) or self.n_params < 0:
            raise ConfigError(f"OptimalControlProblem.n_params: got {self.n_params!r}, expected an integer >= 0")
        if (
            isinstance(self.ts, bool)
            or not isinstance(self.ts, (int, float))
            or not (math.isfinite(self.ts) and self.ts > 0)
        ):
            raise ConfigError(f"OptimalControlProblem.ts: got {self.ts!r}, expected a number > 0")
        d = self.discretisation
        if isinstance(d, str):
            if d not in DISCRETISATIONS:
                raise ConfigError(
                    f"OptimalControlProblem.discretisation: got {d!r}, expected one of {list(DISCRETISATIONS)} "
                    "or a callable step(x, u, ts)"
                )
            if d == "exact_unicycle":
                if self.nx % 3 or self.nu != 2 * (self.nx // 3):
                    raise ConfigError(
                        f"OptimalControlProblem.discretisation: 'exact_unicycle' needs k stacked unicycles "
                        f"(nx = 3k, nu = 2k), got nx = {self.nx}, nu = {self.nu}"
                    )
            elif not callable(self.dynamics):
                raise ConfigError(
                    f"OptimalControlProblem.dynamics: got {self.dynamics!r}, expected a callable f(x, u) -> xdot "
                    f"(needed by discretisation {d!r})"
                )
        elif not callable(d):
            raise ConfigError(f"OptimalControlProblem.discretisation: got {d!r}, expected a string or a callable")
        for name in ("stage_cost", "terminal_cost"):
            v = getattr(self, name)
            if v is not None and not callable(v):
                raise ConfigError(f"OptimalControlProblem.{name}: got {v!r}, expected a callable")

    # -- builders ---------------------------------------------------------------------------

    def with_stage_cost(self, fn: Callable[..., Any]) -> OptimalControlProblem:
        """Set the stage cost `fn(x_i, u_i, params, i)` summed over i = 0..N-1."""
        if not callable(fn):
            raise ConfigError(f"stage_cost: got {fn!r}, expected a callable (x, u, params, i) -> scalar")
        return replace(self, stage_cost=fn)

    def with_terminal_cost(self, fn: Callable[..., Any]) -> OptimalControlProblem:
        """Set the terminal cost `fn(x_N, params)`."""
        if not callable(fn):
            raise ConfigError(f"terminal_cost: got {fn!r}, expected a callable (x, params) -> scalar")
        return replace(self, terminal_cost=fn)

    def with_input_bounds(self, lower: Sequence[Any] | None, upper: Sequence[Any] | None) -> OptimalControlProblem:
        """Bound the inputs: `lower`/`upper` of length nu (same every stage) or shape (N, nu) (per stage).

        Use +-inf (or None for a whole side) where there is no bound.
        """
        lo = None if lower is None else self._stage_bounds("input lower bound", lower)
        hi = None if upper is None else self._stage_bounds("input upper bound", upper)
        if lo is not None and hi is not None:
            for i, (a, b) in enumerate(zip(lo, hi, strict=True)):
                for j, (x, y) in enumerate(zip(a, b, strict=True)):
                    if x > y:
                        raise ConfigError(f"input lower bound[{i}][{j}]: got {x}, expected <= upper bound {y}")
        return replace(self, input_lower=lo, input_upper=hi)

    def _stage_bounds(self, name: str, b: Sequence[Any]) -> tuple[tuple[float, ...], ...]:
        arr = np.asarray(b, dtype=float) if not isinstance(b, (str, bytes)) else None
        if arr is None or arr.ndim not in (1, 2):
            raise ConfigError(f"{name}: got {b!r}, expected {self.nu} numbers or an ({self.horizon}, {self.nu}) array")
        if arr.ndim == 1:
            if arr.shape[0] != self.nu:
                raise ConfigError(f"{name}: got {arr.shape[0]} values, expected nu = {self.nu}")
            arr = np.tile(arr, (self.horizon, 1))
        if arr.shape != (self.horizon, self.nu):
            raise ConfigError(f"{name}: got shape {arr.shape}, expected ({self.horizon}, {self.nu})")
        if np.isnan(arr).any():
            raise ConfigError(f"{name}: got NaN, expected numbers or +-inf")
        return tuple(tuple(float(v) for v in row) for row in arr)

    def _stages(self, stages: Sequence[int] | None) -> tuple[int, ...]:
        st = tuple(range(1, self.horizon + 1)) if stages is None else tuple(stages)
        if not st:
            raise ConfigError("stages: got no stages, expected at least one in 0..N")
        for s in st:
            if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s <= self.horizon:
                raise ConfigError(f"stages: got {s!r}, expected an integer in [0, {self.horizon}]")
        return st

    def with_penalty_constraint(
        self, fn: Callable[..., Any], stages: Sequence[int] | None = None
    ) -> OptimalControlProblem:
        """Add `fn(x_i, u_i, params, i) = 0` at each stage, handled by the penalty method."""
        if not callable(fn):
            raise ConfigError(f"penalty constraint: got {fn!r}, expected a callable (x, u, params, i) -> vector")
        pc = _PathConstraint(fn, self._stages(stages), None)
        return replace(self, path_constraints=self.path_constraints + (pc,))

    def with_alm_constraint(
        self, fn: Callable[..., Any], c_set: Constraint, stages: Sequence[int] | None = None
    ) -> OptimalControlProblem:
        """Add `fn(x_i, u_i, params, i) in c_set` at each stage, handled by the augmented Lagrangian."""
        if not callable(fn):
            raise ConfigError(f"ALM constraint: got {fn!r}, expected a callable (x, u, params, i) -> vector")
        if not isinstance(c_set, Constraint):
            raise ConfigError(f"C: got {c_set!r}, expected a set from atrgen.constraints")
        pc = _PathConstraint(fn, self._stages(stages), c_set)
        return replace(self, path_constraints=self.path_constraints + (pc,))

    # -- lowering ---------------------------------------------------------------------------

    def step_function(self) -> Step:
        """The discrete step `x_next = step(x, u, ts)` this problem uses."""
        d = self.discretisation
        if d == "rk4":
            if self.dynamics is unicycle_rhs:
                return UnicycleRk4()
            return lambda x, u, ts: rk4_step(self.dynamics, x, u, ts)  # type: ignore[arg-type]
        if d == "euler":
            return lambda x, u, ts: euler_step(self.dynamics, x, u, ts)  # type: ignore[arg-type]
        if d == "exact_unicycle":
            return exact_unicycle_step
        return d  # type: ignore[return-value]

    def to_problem(self) -> Problem:
        """Lower to single shooting: u = [u_0 .. u_{N-1}], p = [x_0 | params]."""
        if self.stage_cost is None and self.terminal_cost is None:
            raise ConfigError("cost: got no stage or terminal cost, expected at least one (with_stage_cost)")
        n, nx, nu = self.horizon, self.nx, self.nu
        u = ca.SX.sym("u", nu * n)
        p = ca.SX.sym("p", nx + self.n_params)
        params = p[nx:]
        step = self.step_function()

        xs = [p[:nx]]
        for i in range(n):
            x_next = _column(f"step at stage {i}", step(xs[i], u[i * nu : (i + 1) * nu], float(self.ts)), nx)
            xs.append(x_next)
        us = [u[i * nu : (i + 1) * nu] for i in range(n)]

        cost = ca.SX(0)
        if self.stage_cost is not None:
            for i in range(n):
                cost += _scalar_expr(f"stage_cost at stage {i}", self.stage_cost(xs[i], us[i], params, i))
        if self.terminal_cost is not None:
            cost += _scalar_expr("terminal_cost", self.terminal_cost(xs[n], params))

        prob = Problem(u, p, cost)
        if self.input_lower is not None or self.input_upper is not None:
            lo = None if self.input_lower is None else tuple(v for row in self.input_lower for v in row)
            hi = None if self.input_upper is None else tuple(v for row in self.input_upper for v in row)
            all_free = all(v == -math.inf for v in (lo or [-math.inf])) and all(
                v == math.inf for v in (hi or [math.inf])
            )
            prob = prob.with_constraints(NoConstraints() if all_free else Rectangle(lo, hi))

        f2_rows: list[Any] = []
        f1_rows: list[Any] = []
        c_parts: list[tuple[int, Constraint]] = []
        # The same rows in one stage's own symbols, for the stage model (Gauss–Newton direction).
        x_sym, u_sym = ca.SX.sym("x", nx), ca.SX.sym("u_stage", nu)
        f1_stage_rows: list[StageRows] = []
        f2_stage_rows: list[StageRows] = []
        for k, pc in enumerate(self.path_constraints):
            for i in pc.stages:
                ui = us[i] if i < n else None
                expr = _column_any(f"path constraint {k} at stage {i}", pc.fn(xs[i], ui, params, i))
                local = StageRows(i, _column_any("", pc.fn(x_sym, u_sym if i < n else None, params, i)))
                if pc.c_set is None:
                    f2_rows.append(expr)
                    f2_stage_rows.append(local)
                else:
                    pc.c_set.check_dimension(expr.numel(), f"C of path constraint {k}")
                    f1_rows.append(expr)
                    f1_stage_rows.append(local)
                    c_parts.append((expr.numel(), pc.c_set))
        if f2_rows:
            prob = prob.with_penalty_constraints(ca.vertcat(*f2_rows))
        if f1_rows:
            if len(c_parts) == 1:
                c_set = c_parts[0][1]
            else:
                ends, total = [], 0
                for size, _ in c_parts:
                    total += size
                    ends.append(total)
                c_set = CartesianProduct(tuple(ends), tuple(s for _, s in c_parts))
            prob = prob.with_aug_lagrangian_constraints(ca.vertcat(*f1_rows), c_set)
        stages = stage_structure(
            nx,
            nu,
            self.step_function(),
            float(self.ts),
            xs,
            us,
            p,
            self.stage_cost,
            self.terminal_cost,
            f1_stage_rows,
            f2_stage_rows,
            prob.f1_expr(),
            prob.f2_expr(),
            x_sym,
            u_sym,
        )
        return replace(prob, stages=stages)


def _column_any(name: str, e: Any) -> ca.SX:
    if isinstance(e, (list, tuple)):
        e = ca.vertcat(*e)
    try:
        e = ca.SX(e)
    except Exception:  # CasADi raises NotImplementedError/RuntimeError on foreign types
        raise ConfigError(f"{name}: got {type(e).__name__}, expected a CasADi SX vector") from None
    if e.size2() != 1:
        if e.size1() == 1:
            e = e.T
        else:
            raise ConfigError(f"{name}: got shape {e.shape}, expected a vector")
    return e


def _column(name: str, e: Any, n: int) -> ca.SX:
    e = _column_any(name, e)
    if e.numel() != n:
        raise ConfigError(f"{name}: got {e.numel()} values, expected nx = {n}")
    return e


def _scalar_expr(name: str, e: Any) -> ca.SX:
    e = _column_any(name, e)
    if e.numel() != 1:
        raise ConfigError(f"{name}: got shape {e.shape}, expected a scalar")
    return e
