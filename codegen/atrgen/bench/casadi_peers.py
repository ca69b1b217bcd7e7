"""CasADi's own solvers as peers: `ipopt`, `sqpmethod` (QP by `qrqp`) and `alpaqa`, through `nlpsol`.

They take the distance band as hard constraints `(l-delta)^2 <= d_i^2 <= (l+delta)^2` (the penalty form's
`max(0, .)` is not twice differentiable, which IPOPT and SQP need); the feasible set is the same.
Each solve records the solver's own time (`stats()["t_wall_total"]`) and the wall time of the call.

CasADi 3.8's alpaqa plugin fixes its parameters (ALM tolerance 1e-10, L-BFGS memory 2) and prints a
report to stdout on every solve; that output is sent to /dev/null (the printing stays in its time).
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from atrgen.bench.formulation import BenchProblem
from atrgen.bench.records import Results


@dataclass(frozen=True)
class CasadiPeer:
    """One `nlpsol` plugin with its options; `iterations_key` names the stat counted as iterations."""

    name: str
    plugin: str
    options: dict[str, Any] = field(default_factory=dict)
    iterations_key: str = "iter_count"
    quiet_stdout: bool = False


PEERS = (
    CasadiPeer(
        "ipopt",
        "ipopt",
        {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "record_time": True},
    ),
    CasadiPeer(
        "sqpmethod",
        "sqpmethod",
        {
            "qpsol": "qrqp",
            "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False, "error_on_fail": False},
            "print_iteration": False,
            "print_header": False,
            "print_status": False,
            "print_time": False,
            "record_time": True,
            "error_on_fail": False,
        },
    ),
    # alpaqa reports no iteration count; its gradient-of-psi evaluations are one per PANOC iteration.
    CasadiPeer("alpaqa", "alpaqa", {"print_time": False, "record_time": True}, "n_call_nlp_grad_psi", True),
)


@contextlib.contextmanager
def _stdout_to_devnull(enabled: bool) -> Iterator[None]:
    """Silence C++ writes to fd 1 (std::cout), which Python's redirect_stdout cannot reach."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def make_solver(problem: BenchProblem, peer: CasadiPeer) -> ca.Function:
    """The `nlpsol` of `peer` for the hard-constrained form of `problem`."""
    nlp = {"x": problem.u, "p": problem.p, "f": problem.cost, "g": problem.dist_sq}
    return ca.nlpsol(f"bench_{peer.name}", peer.plugin, nlp, peer.options)


def replay(problem: BenchProblem, peer: CasadiPeer, params: np.ndarray, warm: bool) -> Results:
    """Solve every row of `params` in order; warm: start from the previous solution (else from zero)."""
    solver = make_solver(problem, peer)
    lbg, ubg = problem.g_bounds
    n = params.shape[0]
    wall = np.zeros(n)
    own = np.zeros(n)
    iters = np.zeros(n, dtype=int)
    cost = np.zeros(n)
    sols = np.zeros((n, problem.n_u))
    status: list[str] = []
    u = np.zeros(problem.n_u)
    with _stdout_to_devnull(peer.quiet_stdout):
        for k in range(n):
            x0 = u if warm else np.zeros(problem.n_u)
            t0 = time.perf_counter()
            sol = solver(x0=x0, p=params[k], lbx=problem.umin, ubx=problem.umax, lbg=lbg, ubg=ubg)
            wall[k] = time.perf_counter() - t0
            st = solver.stats()
            own[k] = float(st.get("t_wall_total", wall[k]))
            iters[k] = int(st.get(peer.iterations_key, 0))
            status.append("Converged" if st.get("success", False) else str(st.get("return_status", "Failed")))
            u = np.asarray(sol["x"], dtype=float).reshape(-1)
            sols[k] = u
            cost[k] = float(sol["f"])
    return Results(wall, own, status, np.ones(n, dtype=int), iters, cost, sols)
