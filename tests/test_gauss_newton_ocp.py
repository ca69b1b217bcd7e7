"""`[solver] gauss_newton = true` end to end on an optimal-control problem a user writes, against IPOPT.

A torque-limited pendulum (x = (angle, rate), u = torque, RK4, N = 15) swung towards a target angle with the rate
held in [-1.2, 1.2] (ALM rows) and the torque box active: sizes the compiled-size Riccati recursion does not cover
(nx = 2, nu = 1), so the general recursion serves the crate. Both the Gauss–Newton crate and the same problem with
L-BFGS must reach IPOPT's solution (hard constraints, tolerance 1e-12); the Gauss–Newton one in fewer iterations.
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from test_codegen_integration import ipopt

from atrgen import constraints as C
from atrgen.build import build_crate
from atrgen.ocp import OptimalControlProblem
from atrgen.problem import Problem
from atrgen.settings import BuildSettings, SolverSettings
from atrgen.stage_model import gauss_newton_unavailable

N = 15
RATE = 1.2
TORQUE = 0.6
SETTINGS = dict(
    tolerance=1e-8,
    initial_tolerance=1e-8,
    delta_tolerance=1e-8,
    initial_penalty=100.0,
    penalty_update_factor=10.0,
    max_outer_iterations=30,
    max_inner_iterations=5000,
)


def pendulum() -> Problem:
    def rhs(x: ca.SX, u: ca.SX) -> ca.SX:
        return ca.vertcat(x[1], -ca.sin(x[0]) - 0.1 * x[1] + u[0])

    def stage_cost(x: ca.SX, u: ca.SX, params: ca.SX, i: int) -> ca.SX:
        return 0.5 * (10.0 * (x[0] - params[0]) ** 2 + 0.1 * x[1] ** 2 + 0.01 * u[0] ** 2)

    ocp = (
        OptimalControlProblem(2, 1, N, 0.1, rhs, "rk4", n_params=1)
        .with_stage_cost(stage_cost)
        .with_terminal_cost(lambda x, params: 0.5 * 100.0 * (x[0] - params[0]) ** 2 + 0.5 * x[1] ** 2)
        .with_input_bounds([-TORQUE], [TORQUE])
        .with_alm_constraint(lambda x, u, params, i: x[1], C.Rectangle([-RATE], [RATE]))
    )
    return ocp.to_problem()


@pytest.fixture(scope="module")
def crates(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> dict[bool, Path]:
    prob = pendulum()
    assert gauss_newton_unavailable(prob) is None
    out = {}
    for gn in (True, False):
        name = "itest_pendulum_gn" if gn else "itest_pendulum"
        crate = tmp_path_factory.mktemp(name) / "crate"
        result = build_crate(prob, BuildSettings(name=name, out_dir=crate), SolverSettings(gauss_newton=gn, **SETTINGS))
        assert result.binary is not None
        out[gn] = crate
    return out


@pytest.mark.cargo
@pytest.mark.parametrize("target", [0.8, 1.5, -1.0])
def test_gauss_newton_crate_matches_ipopt_in_fewer_iterations(crates: dict[bool, Path], target: float) -> None:
    from atrgen.client import SolverServer

    prob = pendulum()
    p = np.array([0.1, 0.0, target])  # x_0 = (0.1, 0), the target angle
    u_ref, cost_ref, _ = ipopt(prob, p, g=prob.f1, lbg=-RATE, ubg=RATE)
    assert np.isclose(np.abs(u_ref), TORQUE).sum() >= 2, "the torque box should bind"
    iterations = {}
    for gn, crate in crates.items():
        with SolverServer(crate) as server, server.client() as client:
            r = client.solve(p, initial_guess=np.zeros(N))
        assert r.exit_status == "Converged", r
        np.testing.assert_allclose(r.solution, u_ref, atol=1e-5, rtol=0)
        assert r.cost == pytest.approx(cost_ref, rel=1e-7, abs=1e-9)
        iterations[gn] = r.num_inner_iterations
    assert iterations[True] < iterations[False], iterations
