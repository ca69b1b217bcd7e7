"""The controllers the closed loop can use, behind one small protocol.

* `TcpController`: the generated PANOC solver behind its TCP server (approach C); the server keeps a
  warm start per connection, so one controller = one connection.
* `InProcessController`: the same solver as a Python extension in this process (`atrgen.load_solver`),
  warm-started per object as the server does per connection; same requests, same answers, no TCP.
* `IpoptController`: the baseline through CasADi and IPOPT with the same cost, dynamics and horizon,
  but the distance kept by HARD constraints ``(l - delta)^2 <= d_i^2 <= (l + delta)^2`` (the thesis's
  approach B), warm-started with the previous solution shifted by one stage.

Both take the same thing each step: the state estimate ``(3n,)``, the reference states ``(N+1, 3n)`` and the
reference inputs ``(N, 2n)`` (n = 2 robots: 6 and 4), and return the first input ``(2n,)`` with a dict of solver
facts (``exit_status``, ``iterations``, ``solve_time_ms``; ``"Converged"`` means the solver met its tolerances).
A problem with obstacles also takes their positions now (``obstacles``, ``(K, 3)`` rows of cx, cy, r), one with
input-rate limits the input applied in the previous step (``u_prev``, ``(2n,)``), both as keywords.
"""

from __future__ import annotations

import math
import time
from typing import Any, Protocol, runtime_checkable

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from atrgen.formation import (
    FormationConfig,
    euler_step,
    exact_unicycle_step,
    obstacle_clearance_squared,
    pair_distances_squared,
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
        """The input to apply now, ``(2n,)``, and facts about the solve (and `obstacles=`, `u_prev=` keywords when
        the problem has them)."""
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
        """`initial_penalty`, when given, starts every solve's penalty there instead of the server's warm
        start (the solver's initial penalty with ALM constraints, the previous final one for a penalty-only
        problem)."""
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
        self,
        x_hat: NDArray[np.float64],
        xref: NDArray[np.float64],
        uref: NDArray[np.float64],
        obstacles: NDArray[np.float64] | None = None,
        u_prev: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Send p = [x_hat | xref | uref | obstacles | u_prev] and apply the first stage of the solution."""
        p = self.config.pack_parameters(x_hat, xref, uref, obstacles, u_prev)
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
        return u[: self.config.nu].copy(), info


class InProcessController(TcpController):
    """The generated solver in this process: `solver` is what `atrgen.load_solver` returns.

    Its `solve` is the TCP client's, so the steps are exactly the TCP controller's; only the channel differs.
    """

    name = "inprocess"

    def reset(self) -> None:
        """Forget the warm start, as a new TCP connection would."""
        self.client.reset()


class IpoptController:
    """Approach B: IPOPT through CasADi, single shooting, the distance as hard constraints.

    n robots: every pair's distance in its band, every robot's obstacle clearance and the input-rate limits
    (first stage against u_prev) as hard constraints too, stage by stage.
    """

    name = "ipopt"

    def __init__(self, config: FormationConfig | None = None, ipopt_options: dict[str, Any] | None = None) -> None:
        self.config = cfg = config or FormationConfig()
        self.horizon = n = cfg.N
        nx, nu, lay = cfg.nx, cfg.nu, cfg.layout
        u = ca.SX.sym("u", nu * n)
        p = ca.SX.sym("p", cfg.n_parameters)
        xref = p[nx : lay.uref_offset]
        uref = p[lay.uref_offset : lay.obstacles_offset]
        obstacles = p[lay.obstacles_offset : lay.u_prev_offset]
        q = ca.diag(ca.DM(cfg.q_diag))
        qf = ca.diag(ca.DM(cfg.qf_diag))
        r = ca.diag(ca.DM(cfg.r_diag))

        def step(x: Any, ui: Any) -> Any:
            if cfg.discretisation == "rk4":
                return rk4_step(unicycle_rhs, x, ui, cfg.Ts)
            if cfg.discretisation == "euler":
                return euler_step(unicycle_rhs, x, ui, cfg.Ts)
            return exact_unicycle_step(x, ui, cfg.Ts)

        x = p[:nx]
        cost = 0
        g: list[Any] = []
        lbg: list[float] = []
        ubg: list[float] = []
        half = cfg.controller_delta  # the band the controller keeps, as the generated solver does
        band_lo = [(d - half) ** 2 for d in cfg.pair_distances]
        band_hi = [(d + half) ** 2 for d in cfg.pair_distances]
        clear_rows = cfg.obstacles * cfg.robots
        for i in range(n):
            ui = u[nu * i : nu * (i + 1)]
            xt = x - xref[nx * i : nx * (i + 1)]
            ut = ui - uref[nu * i : nu * (i + 1)]
            cost += 0.5 * (ca.bilin(q, xt, xt) + ca.bilin(r, ut, ut))
            x = step(x, ui)
            g.append(pair_distances_squared(x, cfg.pairs))
            lbg += band_lo
            ubg += band_hi
            if cfg.obstacles:
                g.append(obstacle_clearance_squared(x, obstacles, cfg.robots, cfg.obstacle_margin))
                lbg += [0.0] * clear_rows
                ubg += [math.inf] * clear_rows
        if cfg.input_rate:
            previous = p[lay.u_prev_offset : lay.length]
            limits = [(j, lim * cfg.Ts) for j, lim in enumerate((cfg.a_max, cfg.alpha_max)) if lim is not None]
            for i in range(n):
                ui = u[nu * i : nu * (i + 1)]
                for robot in range(cfg.robots):
                    for j, bound in limits:
                        g.append(ui[2 * robot + j] - previous[2 * robot + j])
                        lbg.append(-bound)
                        ubg.append(bound)
                previous = ui
        xt = x - xref[nx * n : nx * (n + 1)]
        cost += 0.5 * ca.bilin(qf, xt, xt)
        options = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"}
        options.update(ipopt_options or {})
        self._solver = ca.nlpsol("atr_ipopt", "ipopt", {"x": u, "p": p, "f": cost, "g": ca.vertcat(*g)}, options)
        box = np.tile([cfg.v_max, cfg.w_max], cfg.robots * n)
        self._lbx, self._ubx = -box, box
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)
        self._previous: NDArray[np.float64] | None = None

    def reset(self) -> None:
        """Start the next solve from the reference inputs again."""
        self._previous = None

    def solve(
        self,
        x_hat: NDArray[np.float64],
        xref: NDArray[np.float64],
        uref: NDArray[np.float64],
        obstacles: NDArray[np.float64] | None = None,
        u_prev: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Solve from the previous solution shifted by one stage (the reference inputs at the first step)."""
        p = self.config.pack_parameters(x_hat, xref, uref, obstacles, u_prev)
        nu = self.config.nu
        if self._previous is None:
            guess = np.asarray(uref, dtype=float).reshape(-1)
        else:
            guess = np.concatenate([self._previous[nu:], self._previous[-nu:]])
        guess = np.clip(guess, self._lbx, self._ubx)
        t0 = time.perf_counter()
        with sigint_after_call():  # IPOPT would swallow Ctrl-C
            sol = self._solver(x0=guess, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
            # Converted while Ctrl-C is held too: one landing in DM.__array__ would surface as a SystemError.
            u = np.asarray(sol["x"], dtype=float).reshape(-1)
        elapsed_ms = 1e3 * (time.perf_counter() - t0)
        stats = self._solver.stats()
        self._previous = u
        info = {
            "exit_status": CONVERGED if stats.get("success", False) else str(stats.get("return_status", "unknown")),
            "iterations": int(stats.get("iter_count", 0)),
            "outer_iterations": 1,
            # CasADi 3.8 reports no total wall time for IPOPT: time the call itself.
            "solve_time_ms": elapsed_ms,
            "cost": float(sol["f"]),
        }
        return u[:nu].copy(), info
