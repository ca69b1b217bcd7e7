"""Closed loop through the generated two-ATR solver over TCP (builds the crate once per session)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen
from atrgen.client import SolverClient, SolverServer
from atrgen.formation import FormationConfig
from atrgen.sim.controllers import IpoptController, TcpController
from atrgen.sim.report import format_table
from atrgen.sim.runner import aggregate, simulate
from atrgen.sim.trajectories import thesis_case

pytestmark = pytest.mark.cargo


@pytest.fixture(scope="module")
def server(atr_formation_crate):
    with SolverServer(atr_formation_crate) as srv:
        yield srv


@pytest.fixture
def tcp(server):
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        yield TcpController(client, FormationConfig())


@pytest.fixture(scope="module")
def case1_tcp(server):
    with SolverClient(server.host, server.port, timeout=10.0) as client:
        return simulate(thesis_case(1), TcpController(client), seed=0, noise=True)


def check_thesis_goal(result, distance_limit: float) -> None:
    m = result.metrics()
    assert m["reached_goal"], m
    assert max(m["final_goal_error_m"]) <= 0.01
    assert m["max_distance_error_m"] < distance_limit, m
    assert m["not_converged"] == 0, m["exit_status"]
    assert m["exit_status"] == {"Converged": m["steps"]}


# Bounds are the figures measured with seed 0 (2026-12-15) times about 3, so a several-fold regression fails.


def test_case_1_with_noise_keeps_the_object(case1_tcp):
    check_thesis_goal(case1_tcp, 2e-4)  # measured 6.7e-5 m (the thesis's PANOC: 1.4e-3 m)


def test_case_2_with_noise_keeps_the_object(tcp):
    check_thesis_goal(simulate(thesis_case(2), tcp, seed=0, noise=True), 4.5e-3)  # measured 1.5e-3 m


@pytest.mark.parametrize("case", [1, 2])
def test_without_noise_the_distance_error_is_at_rounding_level(tcp, case):
    # Measured 1.1e-16 m (case 1) and 3.8e-15 m (case 2): both robots get the same inputs; 1e-9 is far
    # above rounding and far below any real error.
    check_thesis_goal(simulate(thesis_case(case), tcp, seed=0, noise=False), 1e-9)


def test_ipopt_baseline_runs_case_1_into_the_same_table(case1_tcp):
    ipopt = simulate(thesis_case(1), IpoptController(), seed=0, noise=True)
    m = ipopt.metrics()
    assert m["reached_goal"] and max(m["final_goal_error_m"]) <= 0.01
    # Same noise (same seed) and the same cost: both controllers keep the robots on their paths
    # (measured 7.06e-4 m for IPOPT, 7.13e-4 m for atrgen; the thesis's PANOC 1.0e-3 m).
    assert max(m["max_path_error_m"]) < 2e-3 and max(case1_tcp.metrics()["max_path_error_m"]) < 2e-3
    assert m["max_distance_error_m"] < 2e-4  # measured 6.6e-5 m
    table = format_table([("atrgen tcp", aggregate([case1_tcp])), ("atrgen ipopt", aggregate([ipopt]))], 1)
    header = table.splitlines()[0]
    for column in ("atrgen tcp", "atrgen ipopt", "thesis C (PANOC) c1", "thesis B (IPOPT) c1"):
        assert column in header
    row = next(line for line in table.splitlines() if line.startswith("max distance error"))
    assert len(row.split("|")) == 5


def test_cli_sim_over_a_running_server(server, tmp_path):
    out = tmp_path / "demo"
    res = CliRunner().invoke(
        atrgen, ["sim", "--case", "1", "--server", f"{server.host}:{server.port}", "--runs", "2", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "thesis C (PANOC) c1" in res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["runs"] == 2 and [r["seed"] for r in doc["per_run"]] == [0, 1]
    assert doc["max_distance_error_m"] == max(r["max_distance_error_m"] for r in doc["per_run"])
    assert doc["not_converged"] == 0 and doc["max_distance_error_m"] < 3e-4  # measured 8.7e-5 m (seeds 0, 1)
    assert (out / "paths.png").is_file() and (out / "solve_time_hist.png").is_file()


@pytest.mark.parametrize("seed", [0, 3, 9, 11])
def test_thesis_start_without_localisation_stays_within_a_centimetre(tcp, seed):
    """The thesis's start (issues 14, 15): no camera frames before the robots move; the filter starts from the
    pose the robots were placed at (P0_PLACED, the default without frames). Every solve converges, the object
    is held and no robot leaves its trajectory by more than 1 cm (the issue's target; the bound has a margin of
    2x over the worst of 20 seeds, 1.6 mm), and the inputs change smoothly from the first step. Measured on seeds
    0, 3, 9, 11: 1.14 / 1.07 / 0.76 / 1.01 mm from the trajectory, 1.42 / 0.54 / 0.87 / 1.68 mm distance error,
    largest input change 0.019 rad/s per step."""
    result = simulate(thesis_case(2), tcp, seed=seed, noise=True, localisation_steps=0, max_steps=600)
    m = result.metrics()
    assert m["initial_covariance"] == "placed"
    assert m["not_converged"] == 0, m["exit_status"]
    assert m["max_distance_error_m"] < 0.0035, m
    assert max(m["max_traj_error_m"]) < 0.005, m["max_traj_error_m"]
    assert max(m["max_angle_error_rad"]) < 0.01, m["max_angle_error_rad"]
    assert max(m["max_input_change"][0::2]) < 0.1 and max(m["max_input_change"][1::2]) < 0.5, m["max_input_change"]


@pytest.mark.parametrize("seed", [0, 9])
def test_thesis_start_with_the_thesis_p0_holds_the_band_but_jerks(tcp, seed):
    """The same start with the thesis's P0 (5.42): the first update takes ~98 % of one camera frame, the band
    looks out of reach by up to ~4 mm, and the solver answers that phantom violation with its least violation,
    full-speed, full-turn steps. Every solve still converges and the object is held; the reaction settles below
    3 mm within 2 s. Seeds 0, 9 measured 1.34 / 2.04 cm, 0.095 / 0.2 rad, 1.45 / 3.99 mm (the worst of 20 seeds is
    seed 9)."""
    result = simulate(
        thesis_case(2), tcp, seed=seed, noise=True, localisation_steps=0, max_steps=600, initial_covariance="thesis"
    )
    m = result.metrics()
    assert m["not_converged"] == 0, m["exit_status"]
    assert m["max_distance_error_m"] < 0.005, m
    traj = result.errors["traj"].max(axis=1)
    angle = np.abs(result.errors["angle"]).max(axis=1)
    assert m["initial_covariance"] == "thesis"
    # the first estimate is (almost) the first camera frame: seed 9 puts robot 2 8.5 mm off
    assert result.errors["estimate"][1].max() > (0.005 if seed == 9 else 0.001), result.errors["estimate"][1]
    assert traj.max() < 0.03 and traj[200:].max() < 0.003, (traj.max(), traj[200:].max())
    assert angle.max() < 0.3 and angle[200:].max() < 0.01, (angle.max(), angle[200:].max())
