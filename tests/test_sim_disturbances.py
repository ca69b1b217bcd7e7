"""Disturbances and the robust estimator without cargo: spec parsing, the chi-square test, detection time
and false alarms (feed-forward closed loop, so no solver is needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from click.testing import CliRunner
from sim_helpers import ReferenceFollower

from atrgen.cli import atrgen
from atrgen.errors import ConfigError
from atrgen.sim.disturbances import Push, Slip, as_disturbances, parse_disturbance
from atrgen.sim.fleet import case3_config, case3_run_options, case3_trajectory
from atrgen.sim.kalman import P0, KalmanFilter
from atrgen.sim.robust import InnovationTestFilter, chi2_3_quantile, chi2_3_survival
from atrgen.sim.runner import simulate
from atrgen.sim.sensors import Q_ODOM, R_PHOTO, Odometry, Photogrammetry
from atrgen.sim.trajectories import straight_line

# -- spec parsing ----------------------------------------------------------------------------------


def test_parse_push_and_slip():
    assert parse_disturbance("push:robot=2,size=0.01,dir=-90,step=400") == Push(2, 0.01, 400, -90.0)
    assert parse_disturbance(" push: robot=1, size=0.02, step=5 ") == Push(1, 0.02, 5, 90.0)
    slip = parse_disturbance("slip:robot=1,wheel=left,size=0.01,duration=0.2,step=0,b=0.4")
    assert slip == Slip(1, "left", 0.01, 0.2, 0, 0.4)
    assert parse_disturbance(slip.describe()) == slip


@pytest.mark.parametrize(
    "spec, message",
    [
        ("kick:robot=1", "kind 'kick', expected push or slip"),
        ("push:robot=0,size=0.01,step=5", "robot='0', expected an integer >= 1"),
        ("push:robot=two,size=0.01,step=5", "robot='two', expected an integer >= 1"),
        ("push:robot=1,size=-0.01,step=5", "size='-0.01', expected a number > 0"),
        ("push:robot=1,size=0.01,step=0", "step='0', expected an integer >= 1"),
        ("push:robot=1,size=0.01", "missing step"),
        ("push:robot=1,size=0.01,step=5,wheel=left", "field 'wheel=left', expected key=value with key one of"),
        ("push:robot=1,size=0.01,step=5,step=6", "field 'step' given twice"),
        ("push:robot=1,size=abc,step=5", "size='abc', expected a number > 0"),
        ("slip:robot=1,wheel=front,size=0.01,duration=0.1,step=5", "wheel='front', expected left, right or both"),
        ("slip:robot=1,wheel=left,size=0.01,duration=-1,step=5", "duration='-1', expected a number >= 0"),
        ("slip:robot=1,wheel=left,size=0.01,duration=nan,step=5", "duration='nan'"),
    ],
)
def test_parse_rejects_with_field_value_and_expectation(spec, message):
    with pytest.raises(ConfigError, match=None) as err:
        parse_disturbance(spec)
    assert message in str(err.value) and repr(spec) in str(err.value)


def test_slip_phantom_motion_follows_the_wheel_equations():
    """(3.5)-(3.6): a left wheel counting s more means ds = s/2 and dphi = -s/b; the parts add up to the slip."""
    ts = 0.01
    slip = Slip(1, "left", 0.01, 0.2, 10, 0.3)
    assert slip.steps(ts) == 20
    total = sum(slip.phantom_increment(0.0, ts) for _ in range(slip.steps(ts)))
    assert total[2] == pytest.approx(-0.01 / 0.3, rel=1e-12)
    assert math.hypot(total[0], total[1]) == pytest.approx(0.005, rel=1e-4)
    both = Slip(1, "both", 0.01, 0.0, 10).phantom_increment(math.pi / 2, ts)
    np.testing.assert_allclose(both, [0.0, 0.01, 0.0], atol=1e-15)
    right = Slip(1, "right", 0.01, 0.0, 10, 0.5).phantom_increment(0.0, ts)
    assert right[2] == pytest.approx(0.02)


def test_push_moves_the_truth_and_not_the_odometry():
    traj = straight_line(n_steps=400)  # driving up the Y axis, robot 2 on the right
    push = "push:robot=2,size=0.01,dir=-90,step=200"
    # Feed-forward does not correct the push, so the pushed robot may miss its goal: fixed length runs.
    clean = simulate(traj, ReferenceFollower(), seed=1, max_steps=350, goal_tolerance=1e-9)
    pushed = simulate(traj, ReferenceFollower(), seed=1, disturbances=[push], max_steps=350, goal_tolerance=1e-9)
    # Robot 2 is 1 cm further right (+X) from step 200 on, robot 1 untouched; the distance error is the push.
    np.testing.assert_allclose(pushed.states[200:, 3] - clean.states[200:, 3], 0.01, atol=1e-12)
    np.testing.assert_array_equal(pushed.states[:200], clean.states[:200])
    np.testing.assert_array_equal(pushed.states[:, :3], clean.states[:, :3])
    assert pushed.metrics()["disturbances"][0]["max_distance_error_m"] == pytest.approx(0.01, abs=1e-9)
    # The thesis filter believes the odometry: one step after the push its estimate has moved ~1 % of it.
    step_gain = pushed.filtered[201, 3] - clean.filtered[201, 3]
    assert 0 < step_gain < 0.001


def test_slip_moves_the_odometry_and_not_the_truth():
    traj = straight_line(n_steps=400)
    clean = simulate(traj, ReferenceFollower(), seed=2)
    slipped = simulate(
        traj, ReferenceFollower(), seed=2, disturbances=["slip:robot=1,wheel=both,size=0.01,duration=0.1,step=200"]
    )
    np.testing.assert_array_equal(slipped.states, clean.states)
    # The estimate of robot 1 runs ~1 cm ahead (+Y) after the slip, less what the camera pulled back.
    ahead = slipped.filtered[211, 1] - clean.filtered[211, 1]
    assert 0.009 < ahead <= 0.0101


# -- the chi-square test ---------------------------------------------------------------------------


@pytest.mark.parametrize("p, quantile", [(0.05, 7.8147), (0.01, 11.3449), (0.001, 16.2662), (1e-4, 21.1075)])
def test_chi2_3_quantile_matches_the_tables(p, quantile):
    """Tabulated chi-square(3) upper quantiles (any statistics handbook) as the independent reference."""
    assert chi2_3_quantile(p) == pytest.approx(quantile, abs=2e-4)
    assert chi2_3_survival(quantile) == pytest.approx(p, rel=1e-3)


def test_chi2_3_survival_matches_monte_carlo():
    rng = np.random.default_rng(7)
    samples = np.sum(rng.standard_normal((200_000, 3)) ** 2, axis=1)
    for t in (1.0, 4.0, 9.0):
        assert chi2_3_survival(t) == pytest.approx(np.mean(samples > t), abs=3e-3)


#: Where `_noise_run`'s robots start (the filters start there too, as after localisation).
START = np.array([[0.0, 0.0, 0.3], [0.0, -0.5, 0.3]])


def _noise_run(filt: KalmanFilter, steps: int, seed: int, speed: float = 0.2, ts: float = 0.01) -> None:
    """Two robots driving straight at `speed`, with the thesis's odometry and camera noise."""
    rng = np.random.default_rng(seed)
    odometry, camera = Odometry(rng), Photogrammetry(rng)
    x = START.copy()
    for _ in range(steps):
        nxt = x.copy()
        nxt[:, 0] += speed * ts * np.cos(x[:, 2])
        nxt[:, 1] += speed * ts * np.sin(x[:, 2])
        filt.predict(odometry.measure(x, nxt, np.full(2, speed * ts)))
        filt.update(camera.measure(nxt))
        x = nxt


def test_single_innovation_test_fires_at_the_chi_square_rate():
    """Window 1: the test is the per-step NIS against chi-square(3); its rate must be alpha if S = P- + R is right."""
    filt = InnovationTestFilter(START, P0, window=1, alpha=0.01)
    _noise_run(filt, 5_000, seed=3)
    count = len(filt.detections)
    # 10000 robot-steps at p = 0.01: mean 100, standard deviation 10.
    assert 60 < count < 140, count


def test_no_false_alarms_at_the_default_rate_and_identical_to_the_thesis_filter():
    """Default alpha = 1e-7 per robot-step: 10000 robot-steps expect 0.001 false alarms. Without one, the
    robust filter must be the thesis's filter bit for bit."""
    robust = InnovationTestFilter(START, P0)
    thesis = KalmanFilter(START, P0)
    _noise_run(robust, 5_000, seed=4)
    _noise_run(thesis, 5_000, seed=4)
    assert robust.detections == []
    np.testing.assert_array_equal(robust.x, thesis.x)
    np.testing.assert_array_equal(robust.P, thesis.P)


def test_inputs_of_the_filter_are_checked():
    with pytest.raises(ConfigError, match=r"window: got 0, expected an integer >= 1"):
        InnovationTestFilter(np.zeros(3), window=0)
    with pytest.raises(ConfigError, match=r"alpha: got 1.5, expected a false-alarm probability in \(0, 1\)"):
        InnovationTestFilter(np.zeros(3), alpha=1.5)
    assert np.allclose(InnovationTestFilter(np.zeros(3)).R, R_PHOTO)
    assert np.allclose(InnovationTestFilter(np.zeros(3)).q_per_metre, Q_ODOM)


# -- detection time in closed loop -----------------------------------------------------------------


@pytest.mark.parametrize(
    "spec",
    [
        "push:robot=2,size=0.01,dir=-90,step=300",
        "push:robot=1,size=0.01,dir=0,step=300",
        "slip:robot=1,wheel=left,size=0.01,duration=0.1,step=300",
        "slip:robot=2,wheel=both,size=0.01,duration=0.0,step=300",
    ],
)
def test_robust_estimator_reflects_a_1cm_disturbance_within_0_2_s(spec):
    traj = straight_line(n_steps=700)
    for seed in range(4):
        robust = simulate(traj, ReferenceFollower(), seed=seed, disturbances=[spec], estimator="robust")
        thesis = simulate(traj, ReferenceFollower(), seed=seed, disturbances=[spec])
        d, t = robust.metrics()["disturbances"][0], thesis.metrics()["disturbances"][0]
        assert d["first_detection_s"] is not None and d["first_detection_s"] <= 0.2, d
        # The slip's duration counts: its effect is complete only at its end.
        assert d["estimate_reflected_s"] is not None and d["estimate_reflected_s"] <= 0.1 + 0.2, d
        assert robust.metrics()["false_detections"] == 0
        # The thesis filter takes far longer (or never within the run).
        assert t["estimate_reflected_s"] is None or t["estimate_reflected_s"] > 0.5, t


def test_robust_estimator_without_disturbance_changes_nothing():
    traj = straight_line(n_steps=600)
    for seed in range(3):
        robust = simulate(traj, ReferenceFollower(), seed=seed, estimator="robust")
        thesis = simulate(traj, ReferenceFollower(), seed=seed)
        assert robust.detections == []
        np.testing.assert_array_equal(robust.estimates, thesis.estimates)


def test_truth_to_controller_gives_the_truth_and_still_runs_the_filter():
    traj = straight_line(n_steps=300)
    r = simulate(
        traj, ReferenceFollower(), seed=0, truth_to_controller=True, disturbances=["push:robot=1,size=0.01,step=100"]
    )
    np.testing.assert_array_equal(r.estimates, r.states)
    assert r.filtered is not None and 0 < r.metrics()["max_estimate_error_m"][0] < 0.02
    assert r.metrics()["truth_to_controller"] is True


def test_simulate_rejects_a_disturbance_past_the_cap_and_a_bad_estimator():
    traj = straight_line(n_steps=300)
    with pytest.raises(ConfigError, match=r"step=5000, expected a step < 1300"):
        simulate(traj, ReferenceFollower(), disturbances=["push:robot=1,size=0.01,step=5000"])
    with pytest.raises(ConfigError, match=r"estimator: got 'ekf', expected one of \['thesis', 'robust'\]"):
        simulate(traj, ReferenceFollower(), estimator="ekf")


def test_a_robot_outside_the_configuration_is_named_before_the_run():
    traj = straight_line(n_steps=300)
    follower = ReferenceFollower()
    for bad in ("push:robot=3,size=0.01,step=5", Push(3, 0.01, 5)):
        with pytest.raises(ConfigError) as err:
            simulate(traj, follower, disturbances=[bad])
        assert "push:robot=3,size=0.01,dir=90,step=5': robot=3, expected 1 or 2 (robots = 2 in the" in str(err.value)
    with pytest.raises(ConfigError, match=r"robot=4, expected 1\.\.3 \(robots = 3 in the configuration simulated\)"):
        as_disturbances(["slip:robot=4,wheel=left,size=0.01,duration=0.1,step=5"], robots=3)
    assert follower.calls == 0  # refused before the first step


def test_a_push_on_robot_3_of_case_3_moves_robot_3_alone():
    # Case 3's config, person and waiting reference, feed-forward inputs and no noise: the push is the only
    # difference, and a unicycle driven by the same inputs keeps a displacement of its position for ever.
    cfg = case3_config()
    traj = case3_trajectory(cfg)
    options = {"noise": False, "max_steps": 120, "goal_tolerance": 1e-9, **case3_run_options(cfg)}
    push = "push:robot=3,size=0.02,dir=-90,step=50"
    clean = simulate(traj, ReferenceFollower(cfg.N), cfg, **options)
    pushed = simulate(traj, ReferenceFollower(cfg.N), cfg, disturbances=[push], **options)
    moved = pushed.states - clean.states
    np.testing.assert_array_equal(moved[:50], 0.0)
    np.testing.assert_array_equal(moved[:, :6], 0.0)  # robots 1 and 2 untouched
    # 2 cm to robot 3's right, its heading at the push being the one before it (a push turns nothing).
    right = clean.states[50, 8] - math.pi / 2
    expected = np.array([0.02 * math.cos(right), 0.02 * math.sin(right), 0.0])
    np.testing.assert_allclose(moved[50:, 6:9] - expected, 0.0, atol=1e-12)
    figures = pushed.metrics()["disturbances"][0]
    assert figures["robot"] == 3 and figures["step"] == 50
    assert figures["max_distance_error_m"] > 0.005  # the pairs with robot 3 leave their band


@pytest.mark.parametrize(
    "args, message",
    [
        (["--disturbance", "push:robot=2,size=0.01"], "--disturbance 'push:robot=2,size=0.01': missing step"),
        (
            ["--disturbance", "slip:robot=3,wheel=left,size=0.01,duration=0.1,step=5"],
            "robot=3, expected 1 or 2 (robots = 2 in the configuration simulated)",
        ),
        (["--disturbance", "push:robot=2,size=0.01,step=99999"], "expected a step < 1000"),
        (["--estimator", "ekf"], "'ekf' is not one of"),
    ],
)
def test_cli_rejects_bad_disturbances(tmp_path, args, message):
    res = CliRunner().invoke(atrgen, ["sim", "--case", "1", "--controller", "ipopt", *args, "--out", str(tmp_path)])
    assert res.exit_code == 2, res.output
    assert message in res.output


def test_cli_case_3_names_a_robot_it_does_not_have_before_building(tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(
        atrgen, ["sim", "--case", "3", "--disturbance", "push:robot=4,size=0.01,step=5", "--out", str(out)]
    )
    assert res.exit_code == 2 and isinstance(res.exception, SystemExit), res.output
    assert "robot=4, expected 1..3 (robots = 3 in the configuration simulated)" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_cli_sim_with_disturbances_writes_their_metrics_rows_and_plots(tmp_path):
    from atrgen.sim.trajectories import CSV_COLUMNS

    traj = straight_line(n_steps=300)
    rows = [",".join(CSV_COLUMNS)]
    for k in range(traj.n_steps):
        rows.append(
            ",".join(repr(float(getattr(traj, f)[k, j])) for j in (0, 1) for f in ("X", "Y", "phi", "v", "omega"))
        )
    path = tmp_path / "line.csv"
    path.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    args = ["sim", "--case", str(path), "--controller", "ipopt", "--out", str(out), "--estimator", "robust"]
    args += ["--disturbance", "push:robot=2,size=0.01,dir=-90,step=150"]
    args += ["--disturbance", "slip:robot=1,wheel=left,size=0.01,duration=0.1,step=100"]
    res = CliRunner().invoke(atrgen, args)
    assert res.exit_code == 0, res.output
    assert "push:robot=2,size=0.01,dir=-90,step=150" in res.output and "back inside l ± delta after [s]" in res.output
    import json

    doc = json.loads((out / "metrics.json").read_text())
    assert doc["estimator"] == "robust"
    kinds = [d["kind"] for d in doc["disturbances"]]
    assert kinds == ["slip", "push"]  # sorted by step
    for d in doc["per_run"][0]["disturbances"]:
        assert d["first_detection_s"] is not None and d["first_detection_s"] <= 0.2
    assert doc["false_detections"] == 0
    for i in (1, 2):
        assert (out / f"disturbance_{i}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
