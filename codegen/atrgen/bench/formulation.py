"""The two-ATR controller problem as CasADi expressions, shared by every benchmarked solver.

Every peer (IPOPT, sqpmethod, alpaqa, Optimization Engine) and the accuracy check are built from one
`BenchProblem`, so all of them solve the same instance: the expressions come from
`atrgen.formation.formation_problem()`, the very problem atrgen generates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import casadi as ca
import numpy as np

from atrgen.constraints import Rectangle
from atrgen.errors import ConfigError

if TYPE_CHECKING:
    from atrgen.formation import FormationConfig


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


def from_formation(config: FormationConfig | None = None) -> BenchProblem:
    """The problem atrgen generates (`atrgen.formation.formation_problem`), plus the hard distance band.

    The cost, F2 and the input box are taken from the lowered `Problem`; the predicted distances for
    the hard-constrained NLP peers are rolled out with the same step function on the same symbols.
    """
    from atrgen.formation import FormationConfig, formation_ocp, formation_problem

    cfg = config or FormationConfig()
    ocp = formation_ocp(cfg)
    prob = formation_problem(cfg)
    step = ocp.step_function()
    x = prob.p[0:6]
    dist_sq = []
    for i in range(cfg.N):
        x = step(x, prob.u[4 * i : 4 * i + 4], float(cfg.Ts))
        dist_sq.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
    u_set = prob.u_set
    if not isinstance(u_set, Rectangle) or u_set.xmin is None or u_set.xmax is None:
        raise ConfigError(f"the formation problem's input set: got {u_set!r}, expected a bounded Rectangle")
    umin = np.asarray(u_set.xmin, dtype=np.float64)
    umax = np.asarray(u_set.xmax, dtype=np.float64)
    return BenchProblem(
        prob.u,
        prob.p,
        prob.cost,
        prob.f2_expr(),
        ca.vertcat(*dist_sq),
        umin,
        umax,
        float(cfg.l),
        float(cfg.controller_delta),  # the band the problem encodes (delta unless a band_margin tightens it)
        int(cfg.N),
        "atrgen.formation.formation_problem",
    )


def bench_problem() -> BenchProblem:
    """The benchmark's problem: atrgen's own `formation_problem()` in the thesis's penalty form.

    Its cost, rollout, input box and band are those of the default (ALM) problem too; the penalty form's F2 is
    what the peers that take penalty constraints (Optimization Engine) are given.
    """
    from atrgen.formation import FormationConfig

    return from_formation(FormationConfig(distance_constraint="penalty"))
