"""The stage-wise model of a single-shooting problem, for the runtime's Gauss–Newton direction.

`OptimalControlProblem.to_problem()` knows what the lowered `Problem` forgets: u = (u_0 .. u_{N-1}), the
states x_k of the rollout, and which stage each cost term and constraint row belongs to. It records that
here (`StageStructure`), and with `SolverSettings(gauss_newton=True)` the code generator emits one more C
function from it:

    NAME_stage_model(u, p) -> (A, B, Q, R, S, J1, J2, F1, F2)

(every matrix row-major, as the runtime's `StageModel`): A_k = dx_{k+1}/dx_k and B_k = dx_{k+1}/du_k along
the rollout, the exact Hessians of the cost terms of each stage (Q_k of x_k for k = 1..N, R_k and S_k of
(u_k, u_k) and (u_k, x_k)), and every F1 / F2 row's gradient with respect to its own stage's (x, u). The
runtime adds the active rows' terms and solves the model by a Riccati recursion.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import casadi as ca

if TYPE_CHECKING:
    from atrgen.problem import Problem

__all__ = [
    "StageStructure",
    "StageMatrices",
    "StageRows",
    "stage_structure",
    "gauss_newton_unavailable",
    "build_stage_model",
]


@dataclass(frozen=True)
class StageRows:
    """Constraint rows of one stage: their expression in that stage's own symbols (x, u)."""

    stage: int
    rows: ca.SX  # column, a function of (x_sym, u_sym, p)


@dataclass(frozen=True)
class StageMatrices:
    """The outputs of `NAME_stage_model` except F1 and F2, as expressions of (u, p)."""

    a: ca.SX
    b: ca.SX
    q: ca.SX
    r: ca.SX
    s: ca.SX
    j1: ca.SX
    j2: ca.SX


@dataclass(frozen=True)
class StageStructure:
    """What `OptimalControlProblem.to_problem()` knows of the stages of the problem it lowered."""

    horizon: int
    nx: int
    nu: int
    f1_stages: tuple[int, ...]
    f2_stages: tuple[int, ...]
    #: The F1 and F2 the rows above describe: a later `with_*_constraints` that replaces them makes the
    #: structure stale, which `gauss_newton_unavailable` detects.
    f1: ca.SX
    f2: ca.SX
    #: Derives `matrices`; only a crate built with the Gauss–Newton direction needs them, and the Jacobians and
    #: Hessians cost more than the rest of the lowering, so they wait until asked for.
    derive: Callable[[], StageMatrices] = field(compare=False, repr=False)

    @cached_property
    def matrices(self) -> StageMatrices:
        return self.derive()


def _row_major(m: ca.SX) -> ca.SX:
    return ca.vec(m.T)


def stage_structure(
    nx: int,
    nu: int,
    step: Callable[[Any, Any, float], Any],
    ts: float,
    xs: Sequence[ca.SX],
    us: Sequence[ca.SX],
    p: ca.SX,
    stage_cost: Callable[..., Any] | None,
    terminal_cost: Callable[..., Any] | None,
    f1_rows: Sequence[StageRows],
    f2_rows: Sequence[StageRows],
    f1: ca.SX,
    f2: ca.SX,
    x_sym: ca.SX,
    u_sym: ca.SX,
) -> StageStructure:
    """The stages of the problem along the rollout `xs` (x_0 .. x_N) for inputs `us`; the model's matrices are
    derived when `matrices` is first read.

    `step` is a fresh discrete step (one that carries nothing from an earlier call); the stage functions and
    rows are written in the symbols `x_sym` (nx) and `u_sym` (nu) and evaluated at every stage's (x_k, u_k);
    `f1` and `f2` are the lowered problem's rows they describe.
    """
    n = len(us)

    def derive() -> StageMatrices:
        """The Jacobians and Hessians, derived only when a Gauss–Newton crate reads `matrices`."""
        params = p[nx:]
        z = ca.vertcat(x_sym, u_sym)
        x_next = step(x_sym, u_sym, ts)
        jac_step = ca.Function(
            "step_jacobians", [x_sym, u_sym], [ca.jacobian(x_next, x_sym), ca.jacobian(x_next, u_sym)]
        )
        a_k, b_k = [], []
        for k in range(n):
            ak, bk = jac_step(xs[k], us[k])
            a_k.append(_row_major(ak))
            b_k.append(_row_major(bk))

        q_k: list[ca.SX] = [ca.SX.zeros(nx, nx) for _ in range(n)]  # for x_1 .. x_N
        r_k: list[ca.SX] = [ca.SX.zeros(nu, nu) for _ in range(n)]
        s_k: list[ca.SX] = [ca.SX.zeros(nu, nx) for _ in range(n)]
        for k in range(n):
            if stage_cost is None:
                break
            cost = stage_cost(x_sym, u_sym, params, k)
            hess = ca.Function("stage_hessian", [x_sym, u_sym, p], [ca.hessian(cost, z)[0]])(xs[k], us[k], p)
            if k >= 1:
                q_k[k - 1] += hess[:nx, :nx]
            r_k[k] += hess[nx:, nx:]
            s_k[k] += hess[nx:, :nx]
        if terminal_cost is not None:
            cost = terminal_cost(x_sym, params)
            q_k[n - 1] += ca.Function("terminal_hessian", [x_sym, p], [ca.hessian(cost, x_sym)[0]])(xs[n], p)

        def jacobians(rows: Sequence[StageRows]) -> ca.SX:
            out = []
            for part in rows:
                k = part.stage
                jac = ca.jacobian(part.rows, z)
                u_k = us[k] if k < n else ca.SX.zeros(nu)
                out.append(_row_major(ca.Function("row_jacobians", [x_sym, u_sym, p], [jac])(xs[k], u_k, p)))
            return ca.vertcat(*out) if out else ca.SX(0, 1)

        return StageMatrices(
            a=ca.vertcat(*a_k),
            b=ca.vertcat(*b_k),
            q=ca.vertcat(*(_row_major(m) for m in q_k)),
            r=ca.vertcat(*(_row_major(m) for m in r_k)),
            s=ca.vertcat(*(_row_major(m) for m in s_k)),
            j1=jacobians(f1_rows),
            j2=jacobians(f2_rows),
        )

    def stages(rows: Sequence[StageRows]) -> tuple[int, ...]:
        return tuple(part.stage for part in rows for _ in range(part.rows.numel()))

    return StageStructure(
        horizon=n,
        nx=nx,
        nu=nu,
        f1_stages=stages(f1_rows),
        f2_stages=stages(f2_rows),
        f1=f1,
        f2=f2,
        derive=derive,
    )


def _same(a: ca.SX | None, b: ca.SX) -> bool:
    if a is None:
        return int(b.numel()) == 0
    if not isinstance(a, ca.SX) or a.shape != b.shape:
        return False
    return all(bool(ca.is_equal(a[i], b[i], 1)) for i in range(a.numel()))


def gauss_newton_unavailable(problem: Problem) -> str | None:
    """Why `problem` cannot have the Gauss–Newton direction, or None when it can."""
    st = problem.stages
    if st is None:
        return "the problem has no stage structure (it was not lowered from an OptimalControlProblem)"
    if not problem.u_set.is_separable():
        return f"U is a {type(problem.u_set).__name__}; the direction needs a box (a product of intervals)"
    if problem.n_f1 and not (
        problem.c_set is not None
        and problem.c_set.is_separable()
        and (problem.y_set is None or problem.y_set.is_separable())
    ):
        return "C and Y must be boxes (products of intervals) for the direction's per-row weights"
    if not (_same(problem.f1, st.f1) and _same(problem.f2, st.f2)):
        return "F1 or F2 was replaced after lowering, so their stages are unknown"
    return None


def build_stage_model(problem: Problem, name: str) -> ca.Function:
    """`NAME_stage_model(u, p) -> (a, b, q, r, s, j1, j2, f1, f2)`; the caller checked availability."""
    st = problem.stages
    assert st is not None
    # Dense: generated C writes an output's structural nonzeros only, and the runtime reads full matrices.
    m = st.matrices
    parts = (m.a, m.b, m.q, m.r, m.s, m.j1, m.j2, problem.f1_expr(), problem.f2_expr())
    outputs = [ca.densify(e) for e in parts]
    names = ["a", "b", "q", "r", "s", "j1", "j2", "f1", "f2"]
    return ca.Function(f"{name}_stage_model", [problem.u, problem.p], outputs, ["u", "p"], names, {"cse": True})
