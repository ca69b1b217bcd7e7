"""The closed loop and `atrgen sim` without cargo: IPOPT controller, short trajectories, error paths."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from sim_helpers import ReferenceFollower

from atrgen.cli import atrgen
from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig
from atrgen.sim.command import parse_server
from atrgen.sim.controllers import Controller, IpoptController
from atrgen.sim.report import format_table
from atrgen.sim.runner import aggregate, simulate, simulate_runs
from atrgen.sim.trajectories import CSV_COLUMNS, s_curve, straight_line

METRIC_KEYS = {
    "max_distance_error_m",
    "max_traj_error_m",
    "max_path_error_m",
    "max_angle_error_rad",
    "steps",
    "total_time_s",
    "solve_time_ms",
    "not_converged",
}


@pytest.fixture(scope="module")
def ipopt() -> IpoptController:
    return IpoptController(FormationConfig())


def test_controllers_satisfy_the_protocol(ipopt):
    assert isinstance(ipopt, Controller)
    assert isinstance(ReferenceFollower(), Controller)


def test_without_noise_feed_forward_reproduces_the_reference_exactly():
    # The references are generated with the plant's own step: the loop must add no error of its own.
    traj = s_curve(n_steps=800, s_length=0.8, straight_before=0.2)
    ctrl = ReferenceFollower()
    r = simulate(traj, ctrl, noise=False)
    assert r.reached_goal
    np.testing.assert_allclose(r.states[: traj.n_steps], traj.states()[: r.states.shape[0]], atol=1e-12)
    assert max(r.metrics()["max_traj_error_m"]) < 1e-12
    assert r.metrics()["max_distance_error_m"] < 1e-12


def test_stop_rule_and_step_cap():
    traj = straight_line(n_steps=400)
    r = simulate(traj, ReferenceFollower(), noise=False)
    # Along the reference the robots are within 1 cm of the end once fewer than 1 cm of path remain.
    remaining = np.hypot(traj.X[:, 0] - traj.X[-1, 0], traj.Y[:, 0] - traj.Y[-1, 0])
    assert r.steps == int(np.argmax(remaining <= 0.01))
    capped = simulate(traj, ReferenceFollower(), noise=False, max_steps=50)
    assert capped.steps == 50 and not capped.reached_goal
    assert not capped.metrics()["reached_goal"]


def test_noise_is_seeded():
    traj = straight_line(n_steps=300)
    a = simulate(traj, ReferenceFollower(), seed=5)
    b = simulate(traj, ReferenceFollower(), seed=5)
    c = simulate(traj, ReferenceFollower(), seed=6)
    np.testing.assert_array_equal(a.estimates, b.estimates)
    assert not np.array_equal(a.estimates, c.estimates)
    # Feed-forward ignores the estimate, so the true paths agree; only the estimate carries noise.
    np.testing.assert_array_equal(a.states, c.states)
    assert 0 < a.metrics()["max_estimate_error_m"][0] < 2.5e-3  # measured 8.4e-4 m (seed 5)


def test_initial_covariance_of_a_start_without_localisation_frames():
    """Without frames the filter starts from the placed start pose (P0_PLACED), with frames from (5.42); the
    thesis's own start (P0 (5.42), no frames) makes the first estimate ~98 % of one camera frame."""
    from atrgen.sim.kalman import P0, P0_PLACED
    from atrgen.sim.sensors import R_PHOTO

    traj = straight_line(n_steps=300)
    placed = simulate(traj, ReferenceFollower(), seed=9, localisation_steps=0, max_steps=50)
    thesis = simulate(
        traj, ReferenceFollower(), seed=9, localisation_steps=0, max_steps=50, initial_covariance="thesis"
    )
    framed = simulate(traj, ReferenceFollower(), seed=9, localisation_steps=5, max_steps=50)
    assert (placed.initial_covariance, thesis.initial_covariance, framed.initial_covariance) == (
        "placed",
        "thesis",
        "thesis",
    )
    assert placed.metrics()["initial_covariance"] == "placed"
    # the same noise, so the same first camera frame: the thesis's gain takes ~98 % of it, the placed one ~5 %
    gain_thesis = P0[0, 0] / (P0[0, 0] + R_PHOTO[0, 0])
    gain_placed = P0_PLACED[0, 0] / (P0_PLACED[0, 0] + R_PHOTO[0, 0])
    assert gain_thesis > 0.97 and gain_placed < 0.06
    step1_thesis = thesis.errors["estimate"][1]
    step1_placed = placed.errors["estimate"][1]
    assert np.all(step1_placed < 0.1 * step1_thesis), (step1_placed, step1_thesis)
    assert max(placed.metrics()["max_estimate_error_m"]) < max(thesis.metrics()["max_estimate_error_m"])
    with pytest.raises(ConfigError, match=r"^initial_covariance: got 'exact', expected one of \['thesis', 'placed'\]"):
        simulate(traj, ReferenceFollower(), initial_covariance="exact")


def test_ipopt_keeps_the_distance_on_a_short_s_curve(ipopt):
    traj = s_curve(n_steps=600, s_length=0.6, straight_before=0.1)
    results = simulate_runs(traj, ipopt, runs=2, seed=0)
    agg = aggregate(results)
    assert agg["runs"] == 2 and agg["reached_goal"]
    assert agg["max_distance_error_m"] < 2.5e-3  # measured 8.5e-4 m (seeds 0, 1)
    assert [r.seed for r in results] == [0, 1]
    assert agg["steps"] == sum(r.steps for r in results)
    assert set(METRIC_KEYS) <= set(agg)
    assert {"mean", "p50", "p99", "max"} == set(agg["solve_time_ms"])
    table = format_table([("atrgen ipopt", agg)], None)
    assert "max distance error [m]" in table and "thesis" not in table


def test_simulate_rejects_a_mismatched_controller_and_trajectory():
    traj = straight_line(n_steps=300)
    with pytest.raises(ConfigError, match=r"horizon 10, expected N = 5"):
        simulate(traj, ReferenceFollower(), FormationConfig(N=5))
    with pytest.raises(ConfigError, match=r"expected 0.6 ± 0.005"):
        simulate(traj, ReferenceFollower(), FormationConfig(l=0.6))
    with pytest.raises(ConfigError, match=r"runs: got 0"):
        simulate_runs(traj, ReferenceFollower(), runs=0)
    # numpy's generator takes only non-negative seeds; say so instead of its ValueError.
    with pytest.raises(ConfigError, match=r"seed: got -1, expected an integer >= 0"):
        simulate(traj, ReferenceFollower(), seed=-1)


@pytest.mark.parametrize(
    "text, expected",
    [("127.0.0.1:8333", ("127.0.0.1", 8333)), ("[::1]:9", ("::1", 9)), ("localhost:1", ("localhost", 1))],
)
def test_parse_server(text, expected):
    assert parse_server(text) == expected


@pytest.mark.parametrize("text", ["127.0.0.1", "host:0", "host:70000", ":80", "a:b"])
def test_parse_server_rejects(text):
    with pytest.raises(ConfigError, match=r"--server: got .*expected HOST:PORT"):
        parse_server(text)


def test_cli_sim_with_ipopt_on_a_trajectory_file(tmp_path):
    traj = straight_line(n_steps=400)
    rows = [",".join(CSV_COLUMNS)]
    for k in range(traj.n_steps):
        rows.append(
            ",".join(repr(float(getattr(traj, f)[k, j])) for j in (0, 1) for f in ("X", "Y", "phi", "v", "omega"))
        )
    path = tmp_path / "line.csv"
    path.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    res = CliRunner().invoke(
        atrgen, ["sim", "--case", str(path), "--controller", "ipopt", "--out", str(out), "--seed", "3", "--no-noise"]
    )
    assert res.exit_code == 0, res.output
    assert "max distance error [m]" in res.output and "atrgen ipopt" in res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert METRIC_KEYS <= set(doc) and doc["seed"] == 3 and doc["controller"] == "ipopt" and doc["noise"] is False
    assert len(doc["per_run"]) == 1 and METRIC_KEYS <= set(doc["per_run"][0])
    # Measured 5.4e-13 m: without noise both robots get the same inputs up to IPOPT's rounding.
    assert doc["max_distance_error_m"] < 1e-9 and doc["not_converged"] == 0
    for png in (
        "paths.png",
        "error_trajectory.png",
        "error_distance.png",
        "error_angle.png",
        "error_path.png",
        "solve_time_hist.png",
    ):
        assert (out / png).stat().st_size > 1000
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--case", "4"], "--case: got '4', expected 1, 2, 3 or a .csv/.json trajectory file"),
        (["--case", "missing.csv"], "does not exist"),
        (["--case", "1", "--seed", "-1"], "x>=0"),
        (["--case", "1", "--server", "nohost"], "--server: got 'nohost'"),
        (["--case", "1", "--controller", "ipopt", "--server", "127.0.0.1:1"], "no --controller tcp would use it"),
        (["--case", "1", "--controller", "ipopt", "--controller", "ipopt"], "at most once"),
        (["--case", "1", "--runs", "0"], "x>=1"),
        (["--case", "1", "--initial-covariance", "exact"], "Invalid value for '--initial-covariance'"),
    ],
)
def test_cli_sim_rejects_bad_options(tmp_path, args, message):
    res = CliRunner().invoke(atrgen, ["sim", *args, "--out", str(tmp_path)])
    assert res.exit_code == 2
    assert message in res.output


@pytest.mark.parametrize("sub", ["", "sub"])
def test_cli_sim_rejects_an_unusable_out_before_simulating(tmp_path, sub):
    """--out at a file, or below one, is a usage error up front, not a traceback after the runs."""
    blocker = tmp_path / "afile"
    blocker.write_text("")
    out = blocker / sub if sub else blocker
    res = CliRunner().invoke(atrgen, ["sim", "--case", "1", "--controller", "ipopt", "--out", str(out)])
    assert res.exit_code == 2, res.output
    assert "--out" in res.output and str(out) in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)


def test_solve_time_histogram_bins_are_log_spaced_over_every_sample():
    """Solver times (~0.03 ms) and round trips (~0.2 ms, outliers at 5 ms) need log bins to both show."""
    from atrgen.sim.plots import _time_bins

    solve = np.array([0.01, 0.03, np.nan])
    step = np.array([0.0, 0.2, 5.0])
    bins = _time_bins(solve, step)
    assert bins[0] < 0.01 and bins[-1] > 5.0
    ratios = bins[1:] / bins[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-12)
    assert 20 <= np.count_nonzero(bins < 0.2) <= 40  # the decades around the two clusters get their share
    assert np.all(np.diff(_time_bins(np.array([np.nan]), np.array([0.0]))) > 0)  # no data: still valid bins
