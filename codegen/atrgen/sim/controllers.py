"""The controllers the closed loop can use, behind one small protocol.

* `TcpController`: the generated PANOC solver behind its TCP server (approach C); the server keeps a
  warm start per connection, so one controller = one connection.
* `InProcessController`: the same solver as a Python extension in this process (`atrgen.load_solver`),
  warm-started per object as the server does per connection; same requests, same answers, no TCP.
* `IpoptController`: the baseline through CasADi and IPOPT with the same cost, dynamics and horizon,
  but the distance kept by HARD constraints ``(l - delta)^2 <= d_i^2 <= (l + delta)^2`` (the thesis's
  approach B), warm-started with the previous solution shifted by one stage.

Both take the same thing each step: the state estimate ``(6,)``, the reference states ``(N+1, 6)`` and the
reference inputs ``(N, 4)``, and return the first input ``(4,)`` with a dict of solver facts
(``exit_status``, ``iterations``, ``solve_time_ms``; ``"Converged"`` means the solver met its tolerances).
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from atrgen.formation import (
    NU,
    NX,
    FormationConfig,
    euler_step,
    exact_unicycle_step,
    pack_parameters,
    rk4_step,
    unicycle_rhs,
)
from atrgen.interrupt import sigint_after_call

__all__ = ["Controller", "TcpController", "InProcessController", "IpoptController", "CONVERGED"]

#: The exit status of a solve that met its tolerances (the server's word, used for IPOPT too).
CONVERGED = "Converged"


@runtime_checkable
class Controller(Protocol):
    """One MPC solve per simulation step."""

    name: str
    horizon: int

    def solve(
        self, x_hat: NDArray[np.float64], xref: NDArray[np.float64], uref: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """The input to apply now, ``(4,)``, and facts about the solve."""
        ...

    def reset(self) -> None:
        """Forget any warm start (called before each run)."""
        ...


class TcpController:
    """The generated solver over TCP: `client` is an `atrgen.client.SolverClient` (or anything with its `solve`)."""

    name = "tcp"

    def __init__(
        self, client: Any, config: FormationConfig | None = None, initial_penalty: float | None = None
    ) -> None:
        """`initial_penalty`, when given, starts every solve's penalty there instead of at the previous
        solve's final penalty (the server's warm start), so a penalty raised by one infeasible step does not
        carry over to the next ones."""
        self.client = client
        self.config = config or FormationConfig()
        self.horizon = self.config.N
        self.initial_penalty = initial_penalty

    def reset(self) -> None:
        """Reconnect when the client can, so no warm start leaks from the previous run."""
        reconnect = getattr(self.client, "reconnect", None)
        if callable(reconnect):
            reconnect()

    def solve(
        self, x_hat: NDArray[np.float64], xref: NDArray[np.float64], uref: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Send p = [x_hat | xref | uref] and apply the first stage of the solution."""
        p = pack_parameters(x_hat, xref, uref)
        if self.initial_penalty is None:
            result = self.client.solve(p)
        else:
            result = self.client.solve(p, initial_penalty=self.initial_penalty)
        u = np.asarray(result.solution, dtype=float)
        info = {
            "exit_status": str(result.exit_status),
            "iterations": int(result.num_inner_iterations),
            "outer_iterations": int(getattr(result, "num_outer_iterations", 0)),
            "solve_time_ms": float(result.solve_time_ms),
            "cost": float(getattr(result, "cost", math.nan)),
            "penalty": float(getattr(result, "penalty", math.nan)),
        }
        return u[:NU].copy(), info


class InProcessController(TcpController):
    """The generated solver in this process: `solver` is what `atrgen.load_solver` returns.

    Its `solve` is the TCP client's, so the steps are exactly the TCP controller's; only the channel differs.
    """

    name = "inprocess"

    def reset(self) -> None:
        """Forget the warm start, as a new TCP connection would."""
        self.client.reset()


class IpoptController:
    """Approach B: IPOPT through CasADi, single shooting, the distance as hard constraints."""

    name = "ipopt"

    def __init__(self, config: FormationConfig | None = None, ipopt_options: dict[str, Any] | None = None) -> None:
        self.config = cfg = config or FormationConfig()
        self.horizon = n = cfg.N
        u = ca.SX.sym("u", NU * n)
        p = ca.SX.sym("p", NX + NX * (n + 1) + NU * n)
        xref = p[NX : NX + NX * (n + 1)]
        uref = p[NX + NX * (n + 1) :]
        q = ca.diag(ca.DM(cfg.q_diag))
        qf = ca.diag(ca.DM(cfg.qf_diag))
        r = ca.diag(ca.DM(cfg.r_diag))

        def step(x: Any, ui: Any) -> Any:
            if cfg.discretisation == "rk4":
                return rk4_step(unicycle_rhs, x, ui, cfg.Ts)
            if cfg.discretisation == "euler":
                return euler_step(unicycle_rhs, x, ui, cfg.Ts)
            return exact_unicycle_step(x, ui, cfg.Ts)

        x = p[:NX]
        cost = 0
        g = []
        for i in range(n):
            ui = u[NU * i : NU * (i + 1)]
            xt = x - xref[NX * i : NX * (i + 1)]
            ut = ui - uref[NU * i : NU * (i + 1)]
            cost += 0.5 * (ca.bilin(q, xt, xt) + ca.bilin(r, ut, ut))
            x = step(x, ui)
            g.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
        xt = x - xref[NX * n : NX * (n + 1)]
        cost += 0.5 * ca.bilin(qf, xt, xt)
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
        options.update(ipopt_options or {})
        self._solver = ca.nlpsol("atr_ipopt", "ipopt", {"x": u, "p": p, "f": cost, "g": ca.vertcat(*g)}, options)
        bound = np.tile([cfg.v_max, cfg.w_max, cfg.v_max, cfg.w_max], n)
        self._lbx, self._ubx = -bound, bound
        self._lbg = np.full(n, (cfg.l - cfg.controller_delta) ** 2)
        self._ubg = np.full(n, (cfg.l + cfg.controller_delta) ** 2)
        self._previous: NDArray[np.float64] | None = None

    def reset(self) -> None:
        """Start the next solve from the reference inputs again."""
        self._previous = None

    def solve(
        self, x_hat: NDArray[np.float64], xref: NDArray[np.float64], uref: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Solve from the previous solution shifted by one stage (the reference inputs at the first step)."""
        p = pack_parameters(x_hat, xref, uref)
        if self._previous is None:
            guess = np.asarray(uref, dtype=float).reshape(-1)
        else:
            guess = np.concatenate([self._previous[NU:], self._previous[-NU:]])
        guess = np.clip(guess, self._lbx, self._ubx)
        t0 = time.perf_counter()
        with sigint_after_call():  # IPOPT would swallow Ctrl-C
            sol = self._solver(x0=guess, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        elapsed_ms = 1e3 * (time.perf_counter() - t0)
        stats = self._solver.stats()
        u = np.asarray(sol["x"], dtype=float).reshape(-1)
        self._previous = u
        info = {
            "exit_status": CONVERGED if stats.get("success", False) else str(stats.get("return_status", "unknown")),
            "iterations": int(stats.get("iter_count", 0)),
            "outer_iterations": 1,
            # CasADi 3.8 reports no total wall time for IPOPT: time the call itself.
            "solve_time_ms": elapsed_ms,
            "cost": float(sol["f"]),
        }
        return u[:NU].copy(), info
