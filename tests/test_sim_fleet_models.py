"""The simulation's models for n robots (issue 13) against the two-robot ones, trajectory files of n robots, and
the moving obstacle; no solver."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from sim_helpers import ReferenceFollower

from atrgen.errors import ConfigError
from atrgen.sim.kalman import KalmanFilter
from atrgen.sim.obstacles import ObstacleSchedule, WalkingPerson, clearances
from atrgen.sim.plant import formation_step, unicycle_step
from atrgen.sim.sensors import Odometry, Photogrammetry
from atrgen.sim.trajectories import (
    CSV_COLUMNS,
    check_formation,
    csv_columns,
    fleet_case,
    load_trajectory,
    s_curve,
    thesis_case,
)

TRIANGLE = [[0.0, 0.0], [0.5, 0.0], [0.25, 0.433]]


def random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.uniform(-2, 2, (n, 3))
    u = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-3, 3, n)])
    return x, u


@pytest.mark.parametrize("n", [3, 4, 8])
def test_formation_step_of_n_robots_is_each_robot_stepped_alone(n):
    rng = np.random.default_rng(n)
    x, u = random_poses(rng, n)
    stacked = formation_step(x.reshape(-1), u.reshape(-1), 0.05)
    for j in range(n):
        np.testing.assert_allclose(stacked[3 * j : 3 * j + 3], unicycle_step(x[j], u[j], 0.05), rtol=0, atol=1e-15)


def test_formation_step_of_two_robots_is_the_first_two_of_three():
    rng = np.random.default_rng(7)
    x, u = random_poses(rng, 3)
    two = formation_step(x[:2].reshape(-1), u[:2].reshape(-1), 0.01)
    three = formation_step(x.reshape(-1), u.reshape(-1), 0.01)
    np.testing.assert_array_equal(two, three[:6])


@pytest.mark.parametrize("x, u", [(np.zeros(9), np.zeros(4)), (np.zeros(8), np.zeros(6)), (np.zeros((3, 3)), 0)])
def test_formation_step_rejects_mismatched_sizes(x, u):
    with pytest.raises(ValueError, match=r"expected a state of shape \(3n,\) and an input of shape \(2n,\)"):
        formation_step(x, u, 0.01)


def test_kalman_filter_of_n_robots_is_n_independent_filters():
    # Per-robot filters, as the thesis has them: filtering three robots at once must equal three one-robot filters.
    rng = np.random.default_rng(1)
    x0 = rng.uniform(-1, 1, (3, 3))
    together = KalmanFilter(x0)
    alone = [KalmanFilter(x0[j]) for j in range(3)]
    for _ in range(50):
        dx = rng.normal(0, 0.002, (3, 3))
        z = together.x + rng.normal(0, 0.004, (3, 3))
        together.predict(dx)
        together.update(z)
        for j, kf in enumerate(alone):
            kf.predict(dx[j])
            kf.update(z[j])
    for j, kf in enumerate(alone):
        np.testing.assert_allclose(together.x[j], kf.x[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(together.P[j], kf.P[0], rtol=0, atol=1e-18)


def test_sensors_give_the_first_robots_of_a_fleet_the_noise_of_the_pair():
    # Robot j's noise is row j of one standard-normal draw, so a fleet's first two robots see what the thesis's
    # pair sees with the same seed: the two-robot simulation's random stream is that of the n-robot code.
    pair = Photogrammetry(np.random.default_rng(5)).measure(np.zeros((2, 3)))
    fleet = Photogrammetry(np.random.default_rng(5)).measure(np.zeros((3, 3)))
    np.testing.assert_array_equal(fleet[:2], pair)
    assert np.all(fleet[2] != 0.0)
    ones = np.ones((3, 3))
    pair = Odometry(np.random.default_rng(9)).measure(np.zeros((2, 3)), ones[:2], np.ones(2))
    fleet = Odometry(np.random.default_rng(9)).measure(np.zeros((3, 3)), ones, np.ones(3))
    np.testing.assert_array_equal(fleet[:2], pair)


# -- trajectories ------------------------------------------------------------------------------------------------


def test_fleet_case_holds_every_pair_and_matches_case_2_for_the_first_pair():
    t = fleet_case(TRIANGLE, 0.01)
    two = thesis_case(2)
    assert t.n_robots == 3 and t.n_steps == two.n_steps == 3200
    np.testing.assert_array_equal(t.X[:, :2], two.X)
    np.testing.assert_array_equal(t.Y[:, :2], two.Y)
    check_formation(t, 0.5, 1e-9, 1.0, 10.0, TRIANGLE)
    nominal = math.hypot(0.25, 0.433)
    np.testing.assert_allclose(t.reference_distance(0, 2), nominal, atol=1e-12)
    # Robot 3 starts ahead of the pair (object y = ahead of the start heading, x to its right).
    assert t.X[0, 2] == pytest.approx(0.433) and t.Y[0, 2] == pytest.approx(-0.25)
    coarse = fleet_case(TRIANGLE, 0.05)
    assert coarse.n_steps == 640
    # The same path in seconds: the end points agree to the discretisation of the speed ramps.
    np.testing.assert_allclose(coarse.end_positions(), t.end_positions(), atol=0.01)


def test_states_and_inputs_stack_per_robot():
    t = fleet_case(TRIANGLE, 0.05)
    x, u = t.states(), t.inputs()
    assert x.shape == (640, 9) and u.shape == (640, 6)
    np.testing.assert_array_equal(x[:, 6:9], np.column_stack([t.X[:, 2], t.Y[:, 2], t.phi[:, 2]]))
    np.testing.assert_array_equal(u[:, 4:6], np.column_stack([t.v[:, 2], t.omega[:, 2]]))
    xr, ur = t.window(638, 5)
    assert xr.shape == (6, 9) and ur.shape == (5, 6)


def test_check_formation_names_the_pair_and_the_robot_count():
    t = fleet_case(TRIANGLE, 0.05)
    with pytest.raises(ConfigError, match=r"robots 1 and 3 are 0.499989 m apart, expected 0.6 ± 0.005"):
        check_formation(t, 0.5, 0.005, 1.0, 10.0, [[0.0, 0.0], [0.5, 0.0], [0.0, 0.6]])
    with pytest.raises(ConfigError, match=r"got 3 robots, expected 2 \(the two-robot formation\)"):
        check_formation(t, 0.5, 0.005, 1.0, 10.0)
    with pytest.raises(ConfigError, match=r"got 3 robots, expected 4"):
        check_formation(t, 0.5, 0.005, 1.0, 10.0, TRIANGLE + [[0.0, 1.0]])


def write_fleet_csv(path, traj, columns) -> None:
    cells = {
        f"{f}{j + 1}": getattr(traj, f)[:, j] for j in range(traj.n_robots) for f in ("X", "Y", "phi", "v", "omega")
    }
    rows = [",".join(columns)] + [",".join(repr(float(cells[c][k])) for c in columns) for k in range(traj.n_steps)]
    path.write_text("\n".join(rows) + "\n")


@pytest.mark.parametrize("n", [3, 4])
def test_csv_and_json_of_n_robots_round_trip(tmp_path, n):
    formation = [[0.0, 0.0], [0.5, 0.0], [0.25, 0.433], [0.25, -0.433]][:n]
    t = s_curve(n_steps=400, s_length=0.5, formation=formation)
    columns = list(csv_columns(n))
    np.random.default_rng(n).shuffle(columns)  # any order
    write_fleet_csv(tmp_path / "t.csv", t, columns)
    (tmp_path / "t.json").write_text(
        json.dumps(
            {"robots": [{f: getattr(t, f)[:, j].tolist() for f in ("X", "Y", "phi", "v", "omega")} for j in range(n)]}
        )
    )
    for name in ("t.csv", "t.json"):
        got = load_trajectory(tmp_path / name, ts=0.01)
        assert got.n_robots == n
        np.testing.assert_array_equal(got.states(), t.states())
        np.testing.assert_array_equal(got.inputs(), t.inputs())
        got = load_trajectory(tmp_path / name, ts=0.01, robots=n)
        assert got.n_robots == n


def test_csv_columns_of_two_robots_are_the_thesis_header():
    assert csv_columns(2) == CSV_COLUMNS


@pytest.mark.parametrize(
    "header, robots, message",
    [
        (",".join(csv_columns(3)[:-1]), None, r"header has missing omega3; expected the columns X1,.*\(2 to 8 robots"),
        (",".join(csv_columns(3)), 2, r"header has unknown 'X3', 'Y3', 'phi3', 'v3', 'omega3'.*\(2 robots"),
        (",".join(csv_columns(2)), 3, r"missing X3, Y3, phi3, v3, omega3.*\(3 robots"),
        (",".join(csv_columns(8)) + ",X9", None, r"header has unknown 'X9'"),
        (",".join(csv_columns(3)) + ",X2", None, r"header has repeated X2"),
    ],
)
def test_csv_header_errors_name_the_columns_and_the_robots(tmp_path, header, robots, message):
    path = tmp_path / "bad.csv"
    path.write_text(header + "\n" + "\n".join([",".join(["0"] * len(header.split(",")))] * 2) + "\n")
    with pytest.raises(ConfigError, match=message) as err:
        load_trajectory(path, robots=robots)
    assert str(path) in str(err.value)


ROBOT = {"X": [0, 1], "Y": [0, 0], "phi": [0, 0], "v": [0, 0], "omega": [0, 0]}


@pytest.mark.parametrize(
    "doc, robots, message",
    [
        ({"robots": [ROBOT]}, None, r"robots: got .*, expected a list of 2 to 8 objects"),
        ({"robots": [ROBOT] * 9}, None, r"expected a list of 2 to 8 objects"),
        ({"robots": [ROBOT] * 3}, 2, r"expected a list of 2 objects"),
        ({"robots": [ROBOT, ROBOT, {**ROBOT, "omega": [0, "x"]}]}, None, r"robots\[2\]\.omega\[1\]: got 'x'"),
        ({"robots": [ROBOT, ROBOT, {**ROBOT, "X": [0]}]}, 3, r"robots\[2\]\.X: got 1 values, expected 2"),
    ],
)
def test_json_errors_of_n_robots_name_the_field(tmp_path, doc, robots, message):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=message) as err:
        load_trajectory(path, ts=0.01, robots=robots)
    assert str(path) in str(err.value)


# -- the person ---------------------------------------------------------------------------------------------------


def test_walking_person_walks_in_stands_and_walks_away():
    p = WalkingPerson(start=(4.0, 0.0), stand=(1.0, 0.0), leave_to=(1.0, 2.0), arrive_s=5.0, stand_s=3.0, speed=1.5)
    assert p.centre(0.0) == (4.0, 0.0)  # waits: sets off at 5 - 3 / 1.5 = 3 s
    assert p.centre(3.0) == (4.0, 0.0)
    assert p.centre(4.0) == pytest.approx((2.5, 0.0))
    assert p.centre(5.0) == (1.0, 0.0) and p.centre(8.0) == (1.0, 0.0)
    assert p.centre(8.0 + 2.0 / 3.0) == pytest.approx((1.0, 1.0))
    assert p.centre(100.0) == (1.0, 2.0)
    schedule = ObstacleSchedule((p, WalkingPerson((0, 0), (0, 0), (0, 0), 0.0, radius=0.5)))
    np.testing.assert_array_equal(schedule.at(6.0), [[1.0, 0.0, 0.3], [0.0, 0.0, 0.5]])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"speed": 0.0}, r"WalkingPerson.speed: got 0.0, expected a finite number > 0"),
        ({"radius": -1.0}, r"WalkingPerson.radius: got -1.0"),
        ({"stand_s": float("nan")}, r"WalkingPerson.stand_s: got nan, expected a finite number >= 0"),
        ({"stand": (1.0,)}, r"WalkingPerson.stand: got \(1.0,\), expected a point \[x, y\]"),
        ({"start": (0.0, math.inf)}, r"WalkingPerson.start: got .*, expected finite coordinates"),
    ],
)
def test_walking_person_rejects_bad_fields(kwargs, message):
    fields = {"start": (0.0, 0.0), "stand": (1.0, 0.0), "leave_to": (0.0, 0.0), "arrive_s": 1.0, **kwargs}
    with pytest.raises(ConfigError, match=message):
        WalkingPerson(**fields)


def test_clearance_is_the_nearest_robot_to_the_nearest_edge():
    states = np.array([[0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 5.0, 5.0, 0.0]])
    obstacles = np.array([[[1.0, 0.0, 0.3], [2.0, 1.0, 0.5]]])
    # robot 1: 1 - 0.3 = 0.7 from the first; robot 2: 1 - 0.3 = 0.7 from the first, 1 - 0.5 = 0.5 from the second.
    np.testing.assert_allclose(clearances(states, obstacles), [0.5])


# -- the planner and the n-robot loop (no solver) ----------------------------------------------------------------


def test_planner_stops_short_of_the_circle_within_its_deceleration_and_goes_on():
    from atrgen.sim.obstacles import WaitingPlanner

    traj = s_curve(n_steps=1500, s_length=0.8, straight_before=1.5, formation=TRIANGLE)  # 2.7 m along X first
    ts, margin = 0.01, 0.15
    planner = WaitingPlanner(traj, margin, ts)
    person = np.array([[1.5, -0.25, 0.3]])  # on the path ahead of the triangle
    away = np.array([[50.0, 50.0, 0.3]])
    paces, held = [], 0
    for k in range(1400):
        obstacles = person if k < 900 else away
        before = planner.sigma
        xref, uref = planner.window(20, obstacles)
        assert xref.shape == (21, 9) and uref.shape == (20, 6)
        paces.append(planner.pace)
        held += planner.sigma == before
        if k == 899:
            waited_at = planner.sigma
        # No reference point of the window is ever inside the circle.
        gaps = np.hypot(xref[:, 0::3] - obstacles[0, 0], xref[:, 1::3] - obstacles[0, 1])
        assert gaps.min() >= obstacles[0, 2] + margin - 1e-12
    assert np.max(np.abs(np.diff(paces))) <= planner.pace_step + 1e-12
    assert held > 300  # it waited for the person
    assert planner.sigma > waited_at + 400  # and went on at the trajectory's pace once they had gone (500 steps)
    # The windows' reference inputs are the trajectory's at the planner's pace: standing while it waits.
    planner.reset()
    for _ in range(800):
        xref, uref = planner.window(20, person)
    np.testing.assert_allclose(uref, 0.0, atol=1e-12)


def fleet_config(**overrides):
    from atrgen.formation import FormationConfig

    fields = {"robots": 3, "formation": TRIANGLE, "obstacles": 1, "a_max": 0.5, "alpha_max": 4.0, **overrides}
    return FormationConfig(**fields)


def test_n_robot_loop_without_noise_reproduces_the_reference_and_passes_obstacles_and_u_prev():
    from atrgen.sim.runner import simulate

    cfg = fleet_config()
    traj = s_curve(n_steps=600, s_length=0.8, straight_before=0.2, formation=TRIANGLE)
    person = ObstacleSchedule((WalkingPerson((5.0, 5.0), (4.0, 5.0), (5.0, 5.0), arrive_s=2.0),))
    ctrl = ReferenceFollower(cfg.N)
    r = simulate(traj, ctrl, cfg, noise=False, obstacles=person)
    assert r.reached_goal
    np.testing.assert_allclose(r.states[: traj.n_steps], traj.states()[: r.states.shape[0]], atol=1e-12)
    m = r.metrics()
    assert m["robots"] == 3 and set(m["max_pair_distance_error_m"]) == {"1-2", "1-3", "2-3"}
    assert m["max_distance_error_m"] < 1e-12
    expected = np.hypot(r.states[:, 0::3, None] - 4.0, r.states[:, 1::3, None] - 5.0).min() - 0.3
    assert m["min_obstacle_clearance_m"] == pytest.approx(min(expected, m["min_obstacle_clearance_m"]), abs=0.05)
    # The controller got the person where they were at each step, and the input applied just before.
    np.testing.assert_array_equal(ctrl.seen[0][0], person.at(0.0))
    np.testing.assert_array_equal(ctrl.seen[250][0], person.at(250 * cfg.Ts))
    np.testing.assert_array_equal(ctrl.seen[0][1], np.zeros(6))
    np.testing.assert_array_equal(ctrl.seen[10][1], r.inputs[9])


def test_clearance_plot_draws_the_required_clearance():
    import matplotlib.pyplot as plt

    from atrgen.sim.plots import error_figures
    from atrgen.sim.runner import simulate

    cfg = fleet_config(obstacle_margin=0.12)
    traj = s_curve(n_steps=300, s_length=0.5, formation=TRIANGLE)
    person = ObstacleSchedule((WalkingPerson((3.0, 3.0), (2.0, 3.0), (3.0, 3.0), arrive_s=1.0),))
    r = simulate(traj, ReferenceFollower(cfg.N), cfg, noise=False, obstacles=person, max_steps=100)
    figures = error_figures(r)
    try:
        (ax,) = figures["clearance.png"].axes
        clearance, required = ax.get_lines()
        np.testing.assert_array_equal(clearance.get_ydata(), r.errors["clearance"])
        # A horizontal line across the plot at the solver's margin (the clearance is from the edge), in the legend.
        assert required.get_label() == "required: obstacle_margin = 0.12 m"
        assert list(required.get_ydata()) == [0.12, 0.12] and list(required.get_xdata()) == [0, 1]
        low, high = ax.get_ylim()
        assert low < 0.12 < high  # within the axes, so it is seen
        assert "required: obstacle_margin = 0.12 m" in [t.get_text() for t in ax.get_legend().get_texts()]
        assert "clearance.png" not in error_figures(
            simulate(traj, ReferenceFollower(cfg.N), fleet_config(obstacles=0), noise=False, max_steps=5)
        )
    finally:
        plt.close("all")


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"obstacles": None}, r"obstacles: got 0 obstacle\(s\) to simulate, expected 1"),
        ({"reference": "clock"}, r"reference: got 'clock', expected one of \['time', 'planner'\]"),
    ],
)
def test_n_robot_loop_rejects_a_run_that_does_not_fit_the_config(kwargs, message):
    from atrgen.sim.runner import simulate

    traj = s_curve(n_steps=400, s_length=0.5, formation=TRIANGLE)
    person = ObstacleSchedule((WalkingPerson((5.0, 5.0), (4.0, 5.0), (5.0, 5.0), arrive_s=2.0),))
    options = {"obstacles": person, **kwargs}
    with pytest.raises(ConfigError, match=message):
        simulate(traj, ReferenceFollower(10), fleet_config(), noise=False, **options)


def test_n_robot_loop_rejects_a_trajectory_of_other_robots():
    from atrgen.sim.runner import simulate

    with pytest.raises(ConfigError, match=r"got 2 robots, expected robots = 3 of the formation config"):
        simulate(s_curve(n_steps=400, s_length=0.5), ReferenceFollower(10), fleet_config(), noise=False)
    with pytest.raises(ConfigError, match=r"reference: got 'planner', which waits for obstacles, but the run has none"):
        simulate(
            s_curve(n_steps=400, s_length=0.5, formation=TRIANGLE),
            ReferenceFollower(10),
            fleet_config(obstacles=0),
            noise=False,
            reference="planner",
        )


def test_cli_case_3_rejects_a_config_without_the_obstacle_before_building(tmp_path):
    from click.testing import CliRunner

    from atrgen.cli import atrgen

    config = tmp_path / "two.toml"
    config.write_text("N = 10\n")
    result = CliRunner().invoke(atrgen, ["sim", "--case", "3", "--config", str(config), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "--config: obstacles = 0, expected 1 for case 3 (the person)" in result.output
    assert not (tmp_path / "o").exists()


def test_ipopt_baseline_of_n_robots_holds_every_constraint_hard():
    from atrgen.formation import rk4_step, unicycle_rhs
    from atrgen.sim.controllers import IpoptController

    cfg = fleet_config(N=10, Ts=0.05)
    traj = s_curve(n_steps=300, ts=0.05, n_accel=5, n_decel=10, formation=TRIANGLE)
    xref, uref = traj.window(40, cfg.N)
    x0 = xref[0].copy()
    # A person whose circle robot 3's reference enters at the end of the window, and an applied input slower than
    # the reference's: the clearance and the rate limits both bind.
    person = np.array([[xref[-1, 6] + 0.3 + cfg.obstacle_margin - 0.05, xref[-1, 7], 0.3]])
    u_prev = uref[0] * 0.8
    ctrl = IpoptController(cfg)
    u0, info = ctrl.solve(x0, xref, uref, obstacles=person, u_prev=u_prev)
    assert info["exit_status"] == "Converged"
    u = np.asarray(ctrl._previous).reshape(cfg.N, cfg.nu)
    np.testing.assert_array_equal(u0, u[0])
    x, previous = x0, u_prev
    for k in range(cfg.N):
        du = u[k] - previous
        assert np.all(np.abs(du[0::2]) <= cfg.a_max * cfg.Ts + 1e-6)
        assert np.all(np.abs(du[1::2]) <= cfg.alpha_max * cfg.Ts + 1e-6)
        previous = u[k]
        x = np.asarray(rk4_step(unicycle_rhs, x, u[k], cfg.Ts), dtype=float).reshape(-1)
        for (i, j), d in zip(cfg.pairs, cfg.pair_distances, strict=True):
            assert abs(math.hypot(x[3 * i] - x[3 * j], x[3 * i + 1] - x[3 * j + 1]) - d) <= cfg.delta + 1e-6
        gaps = np.hypot(x[0::3] - person[0, 0], x[1::3] - person[0, 1]) - person[0, 2]
        assert gaps.min() >= cfg.obstacle_margin - 1e-6  # IPOPT meets its constraints to ~1e-8
    assert gaps.min() < cfg.obstacle_margin + 0.01  # the clearance binds at the end of the horizon
    # The rate limit binds at the first stage: the robots cannot speed up to the reference at once.
    assert np.max(np.abs(u[0, 0::2] - u_prev[0::2])) == pytest.approx(cfg.a_max * cfg.Ts, abs=1e-6)
