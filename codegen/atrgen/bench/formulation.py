"""The two-ATR controller problem as CasADi expressions, shared by every benchmarked solver.

Every peer (IPOPT, sqpmethod, alpaqa, Optimization Engine) and the accuracy check are built from one
`BenchProblem`, so all of them solve the same instance. When `atrgen.formation` is importable the
expressions come from its `formation_problem()`, the very problem atrgen generates; otherwise they are
built here from REFERENCE §2 (single shooting, RK4, penalty constraints on the distance).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from atrgen.errors import ConfigError


@dataclass(frozen=True)
class BenchProblem:
    """min cost(u, p) s.t. umin <= u <= umax and the distance band at every predicted stage.

    `f2` are the penalty constraints `max(0, d^2-(l+delta)^2)`, `max(0, (l-delta)^2-d^2)` (F2(u,p) = 0);
    `dist_sq` are the squared predicted distances d_1^2..d_N^2, the hard form of the same band that the
    NLP peers take as `g` with bounds `[(l-delta)^2, (l+delta)^2]`.
    """

    u: ca.SX
    p: ca.SX
    cost: ca.SX
    f2: ca.SX
    dist_sq: ca.SX
    umin: np.ndarray
    umax: np.ndarray
    length: float
    delta: float
    horizon: int
    source: str

    @property
    def n_u(self) -> int:
        """Number of decision variables (4N)."""
        return int(self.u.numel())

    @property
    def n_p(self) -> int:
        """Number of parameters (6 + 6(N+1) + 4N)."""
        return int(self.p.numel())

    @property
    def g_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of `dist_sq` for the hard-constrained NLP."""
        n = int(self.dist_sq.numel())
        return (np.full(n, (self.length - self.delta) ** 2), np.full(n, (self.length + self.delta) ** 2))

    def metrics_function(self) -> ca.Function:
        """`(u, p) -> (cost, d_1..d_N)`: the figures every solution is judged by."""
        return ca.Function("bench_metrics", [self.u, self.p], [self.cost, ca.sqrt(self.dist_sq)])


def _unicycle_pair(x: ca.SX, u: ca.SX) -> ca.SX:
    return ca.vertcat(
        u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1], u[2] * ca.cos(x[5]), u[2] * ca.sin(x[5]), u[3]
    )


def _rk4(x: ca.SX, u: ca.SX, ts: float) -> ca.SX:
    k1 = _unicycle_pair(x, u)
    k2 = _unicycle_pair(x + ts / 2 * k1, u)
    k3 = _unicycle_pair(x + ts / 2 * k2, u)
    k4 = _unicycle_pair(x + ts * k3, u)
    return x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def reference_problem(
    horizon: int = 10,
    ts: float = 0.01,
    q: float = 100.0,
    qf: float = 2000.0,
    r: float = 0.1,
    length: float = 0.5,
    delta: float = 0.005,
    v_max: float = 1.0,
    w_max: float = 10.0,
) -> BenchProblem:
    """The two-ATR problem of REFERENCE §2 built directly (used when `atrgen.formation` is absent)."""
    if horizon < 1:
        raise ConfigError(f"horizon: got {horizon}, expected an integer >= 1")
    if not 0 < delta < length:
        raise ConfigError(f"delta: got {delta}, expected 0 < delta < length ({length})")
    n = horizon
    u = ca.SX.sym("u", 4 * n)
    p = ca.SX.sym("p", 6 + 6 * (n + 1) + 4 * n)
    off_uref = 6 + 6 * (n + 1)
    x = p[0:6]
    cost = 0
    dist_sq = []
    for i in range(n):
        ui = u[4 * i : 4 * i + 4]
        xt = x - p[6 + 6 * i : 12 + 6 * i]
        ut = ui - p[off_uref + 4 * i : off_uref + 4 * i + 4]
        cost += 0.5 * (q * ca.dot(xt, xt) + r * ca.dot(ut, ut))
        x = _rk4(x, ui, ts)
        dist_sq.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
    xt = x - p[6 + 6 * n : 12 + 6 * n]
    cost += 0.5 * qf * ca.dot(xt, xt)
    d2 = ca.vertcat(*dist_sq)
    f2 = ca.vertcat(ca.fmax(0, d2 - (length + delta) ** 2), ca.fmax(0, (length - delta) ** 2 - d2))
    umax = np.tile([v_max, w_max, v_max, w_max], n).astype(float)
    return BenchProblem(u, p, cost, f2, d2, -umax, umax, length, delta, n, "atrgen.bench.formulation")


def from_formation(config: "FormationConfig | None" = None) -> BenchProblem:  # noqa: F821
    """The problem atrgen generates (`atrgen.formation.formation_problem`), plus the hard distance band.

    The cost, F2 and the input box are taken from the lowered `Problem`; the predicted distances for
    the hard-constrained NLP peers are rolled out with the same step function on the same symbols.
    """
    from atrgen.formation import FormationConfig, formation_ocp

    cfg = config or FormationConfig()
    ocp = formation_ocp(cfg)
    prob = ocp.to_problem()
    step = ocp.step_function()
    x = prob.p[0:6]
    dist_sq = []
    for i in range(cfg.N):
        x = step(x, prob.u[4 * i : 4 * i + 4], float(cfg.Ts))
        dist_sq.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
    u_set = prob.u_set
    umin = np.asarray(u_set.xmin, dtype=float)
    umax = np.asarray(u_set.xmax, dtype=float)
    return BenchProblem(
        prob.u, prob.p, prob.cost, prob.f2_expr(), ca.vertcat(*dist_sq), umin, umax,
        float(cfg.l), float(cfg.delta), int(cfg.N), "atrgen.formation.formation_problem",
    )


def bench_problem() -> BenchProblem:
    """The benchmark's problem: atrgen's own `formation_problem()` (every solver solves exactly it)."""
    return from_formation()
