"""The generated fleet solvers against IPOPT (issue 13 item 5): n = 3 and n = 4 robots, obstacles and rate limits.

`atrgen.bench.fleet` makes random instances on which an obstacle ahead of one robot and the input-rate limits
bind; IPOPT through CasADi with every constraint hard is the reference. Targets, per instance IPOPT solves:
the band and the rate limits held to 1e-5 (m, m/s, rad/s), the clearance to 3e-5 m (the solver's own
tolerance on the squared-distance row, `bench.fleet.CLEARANCE_TOLERANCE`), the cost within 1e-3 (relative) of
IPOPT's or lower, and every solve converges (the rate limits are U, a `RateLimitedBox`, projected on exactly;
as ALM rows, before, up to a quarter stopped at the iteration limit).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from atrgen.bench.fleet import (
    COST_TOLERANCE,
    PARKED,
    FleetIpopt,
    feasible_instances,
    fleet_config,
    generate_instances,
    judge,
)
from atrgen.errors import ConfigError

COUNT = 24


def _build(robots: int, out: Path) -> Path:
    from atrgen.build import build_spec
    from atrgen.problems import formation_spec
    from atrgen.settings import BuildSettings

    spec = formation_spec(fleet_config(robots))
    result = build_spec(spec, BuildSettings(name=f"atr_fleet{robots}", out_dir=out))
    assert result.binary is not None and result.binary.is_file()
    return out


@pytest.fixture(scope="module", params=[3, 4], ids=["n3", "n4"])
def fleet(request: pytest.FixtureRequest) -> tuple[int, FleetIpopt, list]:
    robots = request.param
    ref = FleetIpopt(fleet_config(robots))
    kept = feasible_instances(ref, generate_instances(ref.config, COUNT, seed=robots))
    return robots, ref, kept


def test_instances_make_the_obstacle_and_the_rate_limits_bind(fleet) -> None:
    robots, ref, kept = fleet
    assert len(kept) >= COUNT // 2, len(kept)
    for _, sol in kept:
        assert sol.min_clearance_slack_m <= 1e-6 and sol.max_rate_use >= 1 - 1e-6
    # without the obstacles (all parked) IPOPT's plan enters the clearance circle: the obstacle matters
    inst, sol = kept[0]
    lay = ref.config.layout
    free = inst.p.copy()
    free[lay.obstacles_offset : lay.u_prev_offset] = np.tile([PARKED, PARKED, 0.0], ref.config.obstacles)
    free_plan = ref.solve(free)
    assert ref.evaluate(free_plan.u, inst.p).clearance_violation_m > 1e-4
    assert ref.evaluate(free_plan.u, inst.p).cost < sol.cost


def test_instances_need_obstacles_and_rate_limits() -> None:
    with pytest.raises(ConfigError, match="expected at least one obstacle and a_max or alpha_max"):
        generate_instances(fleet_config(3, obstacles=0), 1)
    with pytest.raises(ConfigError, match="robots: got 5, expected 3 or 4"):
        fleet_config(5)


@pytest.mark.cargo
def test_fleet_solver_meets_ipopt(fleet, tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> None:
    from atrgen.client import SolverServer
    from atrgen.formation import formation_problem

    robots, ref, kept = fleet
    crate = _build(robots, tmp_path_factory.mktemp("fleet") / f"atr_fleet{robots}")
    n_f1 = formation_problem(ref.config).f1.numel()  # the band and clearance rows (the rate limits are in U)
    failures, not_converged = [], 0
    with SolverServer(crate) as server, server.client() as client:
        for inst, reference in kept:
            r = client.solve(
                inst.p,
                initial_guess=ref.initial_guess(inst.p),
                initial_y=np.zeros(n_f1),
                initial_penalty=ref.config.solver.initial_penalty,
            )
            solution = ref.evaluate(np.asarray(r.solution), inst.p)
            verdict = judge(reference, r.exit_status, solution)
            assert solution.rate_violation <= 1e-12, solution  # U is exact: the rate limits hold to rounding
            not_converged += not verdict.converged
            if not verdict.constraints_within or verdict.cost_gap > COST_TOLERANCE:
                failures.append((r.exit_status, verdict))
    assert not failures, failures
    # every solve converges (measured: 22 of 22 for n = 3 in 64-512 inner iterations, 12 of 12 for n = 4 in
    # 71-1454; with the rate limits as ALM rows 2 of 8 stopped at 30 x 500)
    assert not_converged == 0, (not_converged, len(kept))
