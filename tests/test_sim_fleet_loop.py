"""Case 3 in closed loop (issue 13): three robots carry a triangle along the S-curve past a person, with the
generated solver in this process (the case's own crate, built once per session), over 10 seeds."""

from __future__ import annotations

import numpy as np
import pytest

from atrgen.sim.controllers import InProcessController
from atrgen.sim.fleet import case3_config, case3_obstacles, case3_trajectory
from atrgen.sim.report import format_table
from atrgen.sim.runner import aggregate, simulate

pytestmark = pytest.mark.cargo

SEEDS = range(10)


@pytest.fixture(scope="module")
def case3_crate(case3_workdir):
    from atrgen.sim.fleet import CASE3_CRATE

    return case3_workdir / CASE3_CRATE  # built once per session (conftest.py), shared with the campaign tests


@pytest.fixture(scope="module")
def case3_runs(case3_crate):
    from atrgen.inprocess import load_solver

    cfg = case3_config()
    traj = case3_trajectory(cfg)
    person = case3_obstacles(traj, cfg.Ts)
    controller = InProcessController(load_solver(case3_crate), cfg)
    return [simulate(traj, controller, cfg, seed=seed, obstacles=person, reference="planner") for seed in SEEDS]


def test_case_3_keeps_the_formation_and_the_clearance_on_every_seed(case3_runs):
    cfg = case3_config()
    for r in case3_runs:
        m = r.metrics()
        assert m["reached_goal"], (r.seed, m["final_goal_error_m"])
        assert m["not_converged"] == 0, (r.seed, m["exit_status"])
        # Every pair within its band, with room: the filter's ~1 mm noise is the error's source.
        assert m["max_distance_error_m"] < 0.8 * cfg.delta, (r.seed, m["max_pair_distance_error_m"])
        # The robots' centres stay outside the person's circle and keep most of the margin.
        assert m["min_obstacle_clearance_m"] > 0.5 * cfg.obstacle_margin, (r.seed, m["min_obstacle_clearance_m"])


def test_case_3_the_robots_wait_at_the_clearance_circle(case3_runs):
    # The planner stops the reference at the solver's circle (radius r + margin) and waits while the person
    # stands there: the robots come up to the circle (their clearance nearly the margin) and stand for a while.
    cfg = case3_config()
    for r in case3_runs:
        m = r.metrics()
        assert m["reference_held_s"] > 0.5, (r.seed, m["reference_held_s"])
        assert m["min_obstacle_clearance_m"] < cfg.obstacle_margin + 0.02, (r.seed, m["min_obstacle_clearance_m"])
        # Slowing down, waiting and speeding up within the rate limits: the robots stay on the planner's reference.
        assert max(m["max_traj_error_m"]) < 0.01 and max(m["max_path_error_m"]) < 0.005, (r.seed, m)
        du = np.array(m["max_input_change"])
        assert np.all(du[0::2] <= cfg.a_max * cfg.Ts * 1.01) and np.all(du[1::2] <= cfg.alpha_max * cfg.Ts * 1.01)


def test_case_3_table_and_metrics_have_the_fleet_figures(case3_runs):
    agg = aggregate(case3_runs)
    assert agg["robots"] == 3 and agg["runs"] == len(SEEDS)
    assert set(agg["max_pair_distance_error_m"]) == {"1-2", "1-3", "2-3"}
    assert agg["max_distance_error_m"] == max(agg["max_pair_distance_error_m"].values())
    assert len(agg["max_traj_error_m"]) == len(agg["max_path_error_m"]) == 3
    assert len(agg["max_input_change"]) == 6
    table = format_table([("atrgen inprocess", agg)], 3)
    for row in ("max error ATR3 from T3", "max error ATR3 from P3", "max formation error, all pairs", "min obstacle"):
        assert row in table
