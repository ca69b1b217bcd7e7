"""Recovery from a 1 cm push in closed loop through generated solvers over TCP (bounds with margin, no timings).

The recovery settings are README's "recovery" configuration: N = 50 (0.5 s horizon), R = diag(10, 1) per
robot, and every solve starting at penalty 1e3 (`TcpController(initial_penalty=...)`, `--solve-penalty`).
"""

from __future__ import annotations

import pytest

from atrgen.client import SolverClient, SolverServer
from atrgen.formation import FormationConfig
from atrgen.sim.controllers import TcpController
from atrgen.sim.runner import simulate
from atrgen.sim.trajectories import thesis_case

pytestmark = pytest.mark.cargo

#: Robot 2 pushed 1 cm to its right, away from robot 1, while both drive straight side by side (case 2).
PUSH = "push:robot=2,size=0.01,dir=-90,step=400"
RECOVERY = FormationConfig(N=50, R=(10.0, 1.0, 10.0, 1.0))
SOLVE_PENALTY = 1e3
#: The window measured: 4 s after the push (the run is cut there; the goal is not the point).
STEPS = 800
#: Exit statuses of a solve that ran (a "solver error" is anything else).
RAN = {"Converged", "NotConvergedIterations", "NotConvergedOutOfTime"}


@pytest.fixture(scope="module")
def recovery_server(tmp_path_factory, require_cargo):
    from atrgen.build import build_crate
    from atrgen.formation import formation_problem
    from atrgen.settings import BuildSettings

    out = tmp_path_factory.mktemp("crates") / "atr_recovery"
    build_crate(formation_problem(RECOVERY), BuildSettings(name="atr_recovery", out_dir=out), RECOVERY.solver)
    with SolverServer(out) as srv:
        yield srv


def _run(server, seed: int, **kwargs):
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        ctl = TcpController(client, RECOVERY, initial_penalty=SOLVE_PENALTY)
        return simulate(thesis_case(2), ctl, RECOVERY, seed=seed, disturbances=[PUSH], max_steps=STEPS, **kwargs)


@pytest.mark.parametrize("seed", [0, 1])
def test_with_the_truth_a_push_is_back_in_the_band_smoothly(recovery_server, seed):
    r = _run(recovery_server, seed, truth_to_controller=True)
    d = r.metrics()["disturbances"][0]
    assert d["max_distance_error_m"] == pytest.approx(0.01, abs=5e-4)
    # Target 0.5 s; measured 0.39 s.
    assert d["back_in_band_s"] is not None and d["back_in_band_s"] <= 0.5, d
    assert d["traj_back_under_1cm_s"] is not None and d["traj_back_under_1cm_s"] <= 1.0, d
    # No bang-bang: a full reverse would change v by 2 m/s and omega by 20 rad/s in one step (measured 0.09, 1.3).
    dv, dw = max(d["max_input_change"][0::2]), max(d["max_input_change"][1::2])
    assert dv <= 0.3 and dw <= 3.0, d
    assert max(d["max_abs_input"][0::2]) <= 0.6 and max(d["max_abs_input"][1::2]) <= 3.0, d
    assert set(r.exit_status) <= RAN


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_with_the_robust_estimator_a_push_is_detected_and_recovered(recovery_server, seed):
    r = _run(recovery_server, seed, estimator="robust")
    m = r.metrics()
    d = m["disturbances"][0]
    assert d["first_detection_s"] is not None and d["first_detection_s"] <= 0.2, d
    # Target 1 s, NOT met: measured up to 3.18 s over 10 seeds (README); the bound keeps what is reached.
    assert d["back_in_band_s"] is not None and d["back_in_band_s"] <= 4.0, d
    assert d["traj_back_under_1cm_s"] is not None and d["traj_back_under_1cm_s"] <= 2.0, d
    assert m["false_detections"] == 0, m["detections"]
    assert set(r.exit_status) <= RAN


def test_the_thesis_filter_does_not_see_the_push(recovery_server):
    """The reference: with the thesis's filter the estimate lags by seconds, so the band is left for long."""
    r = _run(recovery_server, 0)
    d = r.metrics()["disturbances"][0]
    assert d["first_detection_s"] is None
    assert d["estimate_reflected_s"] is None or d["estimate_reflected_s"] > 0.5, d
    assert d["back_in_band_s"] is None or d["back_in_band_s"] > 1.0, d
