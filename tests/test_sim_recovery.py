"""Recovery from a 1 cm push in closed loop through generated solvers over TCP (bounds with margin, no timings).

The recovery settings are the shipped `configs/recovery.toml` (README, "Disturbances, the robust estimator and
recovery"): N = 50 (0.5 s horizon), R = diag(10, 1) per robot, the band's exact-penalty weight lowered to 100
(default 1e5), so a push is corrected by a smooth turn instead of at the input bounds, and the controller's band
tightened by 2 mm (`band_margin`) for the estimate's error; each solve warm-starts as the server does.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from atrgen.client import SolverClient, SolverServer
from atrgen.formation import FormationConfig
from atrgen.sim.controllers import TcpController
from atrgen.sim.runner import simulate
from atrgen.sim.trajectories import thesis_case

pytestmark = pytest.mark.cargo

#: Robot 2 pushed 1 cm to its right, away from robot 1, while both drive straight side by side (case 2).
PUSH = "push:robot=2,size=0.01,dir=-90,step=400"
RECOVERY_FILE = Path(__file__).resolve().parents[1] / "configs" / "recovery.toml"
RECOVERY = FormationConfig.from_toml(RECOVERY_FILE)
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
        ctl = TcpController(client, RECOVERY)
        return simulate(thesis_case(2), ctl, RECOVERY, seed=seed, disturbances=[PUSH], max_steps=STEPS, **kwargs)


def test_the_shipped_recovery_file_is_the_documented_one():
    assert (RECOVERY.N, RECOVERY.R, RECOVERY.band_penalty_weight, RECOVERY.band_margin) == (
        50,
        (10.0, 1.0, 10.0, 1.0),
        100.0,
        0.002,
    )
    assert RECOVERY.controller_delta == pytest.approx(0.003) and RECOVERY.delta == 0.005
    assert RECOVERY.solver == FormationConfig().solver


@pytest.mark.parametrize("seed", [0, 1])
def test_with_the_truth_a_push_is_back_in_the_band_smoothly(recovery_server, seed):
    r = _run(recovery_server, seed, truth_to_controller=True)
    d = r.metrics()["disturbances"][0]
    assert d["max_distance_error_m"] == pytest.approx(0.01, abs=5e-4)
    # Target 0.5 s; measured 0.23 s on seeds 0-2 (README; with the truth the noise does not reach the controller).
    assert d["back_in_band_s"] is not None and d["back_in_band_s"] <= 0.5, d
    assert d["traj_back_under_1cm_s"] is not None and d["traj_back_under_1cm_s"] <= 1.0, d  # measured 0.55 s
    # No bang-bang: a full reverse would change v by 2 m/s and omega by 20 rad/s in one step (measured 0.053, 0.79).
    dv, dw = max(d["max_input_change"][0::2]), max(d["max_input_change"][1::2])
    assert dv <= 0.15 and dw <= 2.0, d
    # Far inside the bounds 1 m/s, 10 rad/s (measured |v| <= 0.30, |omega| <= 0.79).
    assert max(d["max_abs_input"][0::2]) <= 0.5 and max(d["max_abs_input"][1::2]) <= 2.0, d
    assert set(r.exit_status) <= RAN


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_with_the_robust_estimator_a_push_is_detected_and_recovered(recovery_server, seed):
    r = _run(recovery_server, seed, estimator="robust")
    m = r.metrics()
    d = m["disturbances"][0]
    assert d["first_detection_s"] is not None and d["first_detection_s"] <= 0.2, d
    # Target 1 s on every seed; measured 0.23-0.37 s over 20 seeds (seeds 1 and 4 took 2.18 and 2.06 s without the
    # band margin: the estimate, ~1 mm off after the re-estimation, sat at the band's edge).
    assert d["back_in_band_s"] is not None and d["back_in_band_s"] <= 0.8, d
    # Target 2 s; measured <= 0.69 s over 20 seeds.
    assert d["traj_back_under_1cm_s"] is not None and d["traj_back_under_1cm_s"] <= 1.2, d
    dv, dw = max(d["max_input_change"][0::2]), max(d["max_input_change"][1::2])
    assert dv <= 0.15 and dw <= 2.0, d  # measured 0.105, 1.02 over 20 seeds
    assert m["false_detections"] == 0, m["detections"]
    assert set(r.exit_status) <= RAN


def test_the_thesis_filter_does_not_see_the_push(recovery_server):
    """The reference: with the thesis's filter the estimate lags by seconds, so the band is left for long."""
    r = _run(recovery_server, 0)
    d = r.metrics()["disturbances"][0]
    assert d["first_detection_s"] is None
    assert d["estimate_reflected_s"] is None or d["estimate_reflected_s"] > 0.5, d
    assert d["back_in_band_s"] is None or d["back_in_band_s"] > 1.0, d
