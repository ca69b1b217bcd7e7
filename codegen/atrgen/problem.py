"""The problem description: min f(u, p)  s.t.  u in U,  F1(u, p) in C,  F2(u, p) = 0.

`Problem` is immutable: every `with_*` method returns a new `Problem`, so a base problem
can be shared and specialised without surprises.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import casadi as ca

from atrgen.constraints import Constraint, NoConstraints
from atrgen.errors import ConfigError

if TYPE_CHECKING:
    from atrgen.stage_model import StageStructure

__all__ = ["Problem", "Dimensions"]


@dataclass(frozen=True)
class Dimensions:
    """Sizes of a problem, as in the runtime's `Dimensions`."""

    n_u: int
    n_p: int
    n_f1: int
    n_f2: int


def _check_symbol(name: str, x: object) -> ca.SX | ca.MX:
    """A column vector of purely symbolic CasADi entries (e.g. `SX.sym('u', n)`)."""
    if not isinstance(x, (ca.SX, ca.MX)):
        raise ConfigError(
            f"{name}: got {type(x).__name__}, expected a CasADi SX or MX symbol (e.g. SX.sym('{name}', n))"
        )
    if x.size2() != 1:
        raise ConfigError(f"{name}: got shape {x.shape}, expected a column vector (n, 1)")
    if x.numel() == 0 and name == "u":
        raise ConfigError("u: got 0 decision variables, expected at least 1")
    if not x.is_valid_input():
        raise ConfigError(f"{name}: got an expression, expected purely symbolic entries (SX.sym / MX.sym)")
    return x


def _as_expr(name: str, e: object, like: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """Coerce numbers/lists of expressions to a column expression of the same kind as the symbols."""
    kind = type(like)
    if isinstance(e, (ca.SX, ca.MX)):
        if type(e) is not kind:
            raise ConfigError(f"{name}: got a {type(e).__name__} expression, expected {kind.__name__} like u and p")
        expr = e
    elif isinstance(e, (list, tuple)):
        try:
            expr = ca.vertcat(*e) if e else kind(0, 1)
        except Exception as err:  # CasADi raises plain RuntimeError/NotImplementedError on bad entries
            raise ConfigError(f"{name}: got {e!r}, expected a list of CasADi expressions ({err})") from None
        if type(expr) is not kind:
            expr = kind(expr)
    elif isinstance(e, (int, float, ca.DM)):
        expr = kind(e)
    else:
        raise ConfigError(f"{name}: got {type(e).__name__}, expected a CasADi expression")
    if expr.numel() and expr.size2() != 1:
        if expr.size1() == 1:
            expr = expr.T
        else:
            raise ConfigError(f"{name}: got shape {expr.shape}, expected a vector")
    return expr


def _check_parameter_reach(u_set: Constraint, n_p: int) -> None:
    """A U that reads p (a rate-limited box's previous input) must find what it reads in p."""
    need = u_set.parameter_length()
    if need > n_p:
        raise ConfigError(
            f"U: {type(u_set).__name__} reads p[..{need}] (its prev_offset + channels), expected at most "
            f"n_p = {n_p} entries"
        )


def _check_depends_only(name: str, expr: ca.SX | ca.MX, u: ca.SX | ca.MX, p: ca.SX | ca.MX) -> None:
    """CasADi refuses functions with free symbols; turn that into a ConfigError naming `name`."""
    try:
        ca.Function("check", [u, p], [expr])
    except RuntimeError as err:
        free = ""
        if "free" in str(err):
            free = " (it uses symbols that are neither u nor p)"
        raise ConfigError(f"{name}: got an expression that is not a function of (u, p) only{free}") from None


@dataclass(frozen=True)
class Problem:
    """min_u f(u,p) s.t. u in U, F1(u,p) in C, F2(u,p) = 0.

    Build with `Problem(u, p, cost)` and refine with `with_constraints`, `with_penalty_constraints`
    and `with_aug_lagrangian_constraints`; each returns a new Problem.
    """

    u: ca.SX | ca.MX
    p: ca.SX | ca.MX
    cost: ca.SX | ca.MX
    u_set: Constraint = NoConstraints()
    f1: ca.SX | ca.MX | None = None
    c_set: Constraint | None = None
    y_set: Constraint | None = None
    f2: ca.SX | ca.MX | None = None
    #: The stages of the optimal-control problem this was lowered from (`OptimalControlProblem.to_problem`),
    #: for the Gauss–Newton direction; None for a problem written directly.
    stages: StageStructure | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        u = _check_symbol("u", self.u)
        p = _check_symbol("p", self.p)
        if type(u) is not type(p):
            raise ConfigError(f"p: got {type(p).__name__}, expected {type(u).__name__} like u")
        try:
            ca.Function("inputs", [u, p], [])
        except RuntimeError:
            # CasADi: "the input expressions are not independent" -- a symbol used twice
            raise ConfigError(
                f"u, p: got {u} and {p}, expected distinct symbols (none repeated within u, "
                "none shared between u and p)"
            ) from None
        cost = _as_expr("cost", self.cost, u)
        if cost.numel() != 1:
            raise ConfigError(f"cost: got shape {cost.shape}, expected a scalar (1, 1)")
        _check_depends_only("cost", cost, u, p)
        object.__setattr__(self, "cost", cost)
        if not isinstance(self.u_set, Constraint):
            raise ConfigError(f"U: got {self.u_set!r}, expected a set from atrgen.constraints")
        self.u_set.check_dimension(u.numel(), "U")
        _check_parameter_reach(self.u_set, p.numel())

    # -- builders ---------------------------------------------------------------------------

    def with_constraints(self, u_set: Constraint) -> Problem:
        """Constrain the decision variables to `u_set` (projected on by PANOC); `__post_init__` checks it."""
        return replace(self, u_set=u_set)

    def with_penalty_constraints(self, f2: object) -> Problem:
        """Set F2(u, p) = 0 (replacing any earlier F2), handled by the quadratic penalty method."""
        expr = _as_expr("F2", f2, self.u)
        if expr.numel() == 0:
            raise ConfigError("F2: got an empty expression, expected at least one row")
        _check_depends_only("F2", expr, self.u, self.p)
        return replace(self, f2=expr)

    def with_aug_lagrangian_constraints(
        self, f1: object, c_set: Constraint, y_set: Constraint | None = None
    ) -> Problem:
        """Set F1(u, p) in C (replacing any earlier F1), handled by the augmented Lagrangian method.

        `c_set` must be convex. `y_set` bounds the multipliers (convex and bounded); by default a
        large box, as in Optimization Engine, so that the multiplier update stays finite.
        """
        expr = _as_expr("F1", f1, self.u)
        if expr.numel() == 0:
            raise ConfigError("F1: got an empty expression, expected at least one row")
        _check_depends_only("F1", expr, self.u, self.p)
        if not isinstance(c_set, Constraint):
            raise ConfigError(f"C: got {c_set!r}, expected a set from atrgen.constraints")
        c_set.check_dimension(expr.numel(), "C")
        if not c_set.is_convex():
            raise ConfigError(f"C: got {type(c_set).__name__}, expected a convex set (ALM needs one)")
        if y_set is None:
            from atrgen.constraints import BallInf

            y_set = BallInf(radius=1e12)
        if not isinstance(y_set, Constraint):
            raise ConfigError(f"Y: got {y_set!r}, expected a set from atrgen.constraints")
        y_set.check_dimension(expr.numel(), "Y")
        # the multiplier update projects onto Y; its convergence theory needs Y convex and compact
        if not (y_set.is_convex() and y_set.is_bounded()):
            raise ConfigError(
                f"Y: got {y_set!r}, expected a convex, bounded set (e.g. BallInf(1e12) or a finite Rectangle)"
            )
        return replace(self, f1=expr, c_set=c_set, y_set=y_set)

    # -- queries ----------------------------------------------------------------------------

    @property
    def n_u(self) -> int:
        """Number of decision variables."""
        return int(self.u.numel())

    @property
    def n_p(self) -> int:
        """Number of parameters."""
        return int(self.p.numel())

    @property
    def n_f1(self) -> int:
        """Rows of F1 (ALM constraints)."""
        return 0 if self.f1 is None else int(self.f1.numel())

    @property
    def n_f2(self) -> int:
        """Rows of F2 (penalty constraints)."""
        return 0 if self.f2 is None else int(self.f2.numel())

    @property
    def dimensions(self) -> Dimensions:
        """All sizes at once."""
        return Dimensions(self.n_u, self.n_p, self.n_f1, self.n_f2)

    def f1_expr(self) -> ca.SX | ca.MX:
        """F1 as a column (empty when there is none)."""
        return type(self.u)(0, 1) if self.f1 is None else self.f1

    def f2_expr(self) -> ca.SX | ca.MX:
        """F2 as a column (empty when there is none)."""
        return type(self.u)(0, 1) if self.f2 is None else self.f2

    def to_problem(self) -> Problem:
        """A Problem is already lowered (the optimal-control layer has the same method)."""
        return self
