"""Unit tests of the reference trajectories, the file loaders and the error metrics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from atrgen.errors import ConfigError
from atrgen.sim import metrics as m
from atrgen.sim.plant import unicycle_step
from atrgen.sim.trajectories import (
    CSV_COLUMNS,
    Trajectory,
    check_formation,
    load_trajectory,
    s_curve,
    speed_profile,
    straight_line,
    thesis_case,
)

# -- speed profile and the thesis cases --------------------------------------------------------------


def test_speed_profile_ramps_up_in_100_steps_and_down_in_the_last_200():
    v = speed_profile(1000)
    assert v.shape == (1000,)
    assert v[0] == 0.0 and v[50] == pytest.approx(0.1) and v[100] == pytest.approx(0.2)
    np.testing.assert_allclose(v[100:800], 0.2)
    assert v[800] == pytest.approx(0.2) and v[-1] == 0.0
    assert v[899] == pytest.approx(0.2 * 100 / 199)
    assert np.all(np.diff(v[:101]) == pytest.approx(0.002))
    assert np.all(np.diff(v[800:]) == pytest.approx(-0.2 / 199))
    with pytest.raises(ConfigError, match="n_steps=250"):
        speed_profile(250)


@pytest.mark.parametrize("case, steps", [(1, 1000), (2, 3200)])
def test_thesis_cases_keep_the_references_exactly_l_apart(case, steps):
    t = thesis_case(case)
    assert t.n_steps == steps
    np.testing.assert_allclose(t.reference_distance(), 0.5, atol=1e-12)
    np.testing.assert_allclose(t.v[:, 0], speed_profile(steps))
    np.testing.assert_array_equal(t.v[:, 0], t.v[:, 1])
    np.testing.assert_array_equal(t.omega[:, 0], t.omega[:, 1])
    np.testing.assert_array_equal(t.phi[:, 0], t.phi[:, 1])
    # Robot 2 starts beside robot 1, on its right, perpendicular to the direction of travel.
    heading = np.array([math.cos(t.phi[0, 0]), math.sin(t.phi[0, 0])])
    offset = np.array([t.X[0, 1] - t.X[0, 0], t.Y[0, 1] - t.Y[0, 0]])
    assert float(offset @ heading) == pytest.approx(0.0, abs=1e-12)
    assert float(heading[0] * offset[1] - heading[1] * offset[0]) == pytest.approx(-0.5)


@pytest.mark.parametrize("case", [1, 2])
def test_reference_inputs_drive_the_plant_along_the_reference_states(case):
    t = thesis_case(case)
    x = t.states()[:-1].reshape(-1, 2, 3)
    u = t.inputs()[:-1].reshape(-1, 2, 2)
    nxt = unicycle_step(x, u, 0.01).reshape(-1, 6)
    np.testing.assert_allclose(nxt, t.states()[1:], atol=1e-12)


def test_straight_line_goes_up_the_y_axis():
    t = straight_line()
    np.testing.assert_allclose(t.X[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(t.X[:, 1], 0.5, atol=1e-12)
    np.testing.assert_allclose(t.phi, math.pi / 2)
    # Distance driven = sum of v ts over the 999 moving intervals.
    assert t.Y[-1, 0] == pytest.approx(np.sum(speed_profile(1000)[:-1]) * 0.01)


def test_s_curve_turns_left_to_90_degrees_and_back():
    t = s_curve()
    phi = t.phi[:, 0]
    assert phi[0] == 0.0 and phi[-1] == pytest.approx(0.0, abs=1e-12)
    assert phi.max() == pytest.approx(math.pi / 2, abs=1e-4)
    assert np.abs(t.omega).max() == pytest.approx(0.2 * math.pi**2 / 8, rel=1e-3)  # v * kappa_max
    assert t.Y[-1, 0] > 2.0  # the S moved the robots sideways


def test_window_repeats_the_last_point_past_the_end():
    t = straight_line()
    xref, uref = t.window(995, 10)
    assert xref.shape == (11, 6) and uref.shape == (10, 4)
    np.testing.assert_array_equal(xref[4:], np.tile(t.states()[-1], (7, 1)))
    np.testing.assert_array_equal(uref[5:], np.tile(t.inputs()[-1], (5, 1)))
    xref, uref = t.window(10, 10)
    np.testing.assert_array_equal(xref, t.states()[10:21])
    np.testing.assert_array_equal(uref, t.inputs()[10:20])


def test_check_formation_names_the_bad_step():
    t = straight_line()
    check_formation(t, 0.5, 0.005, 1.0, 10.0)
    with pytest.raises(ConfigError, match=r"step 0: the two reference positions are 0.5 m apart, expected 0.4 ± 0.005"):
        check_formation(t, 0.4, 0.005, 1.0, 10.0)
    with pytest.raises(ConfigError, match=r"step 51, v1: got 0.102, expected a value in \[-0.1, 0.1\]"):
        check_formation(t, 0.5, 0.005, 0.1, 10.0)


# -- user files -----------------------------------------------------------------------------------


def write_csv(path, traj: Trajectory) -> None:
    rows = [",".join(CSV_COLUMNS)]
    for k in range(traj.n_steps):
        rows.append(
            ",".join(repr(float(getattr(traj, f)[k, j])) for j in (0, 1) for f in ("X", "Y", "phi", "v", "omega"))
        )
    path.write_text("# two robots\n" + "\n".join(rows) + "\n")


def test_csv_and_json_round_trip(tmp_path):
    t = s_curve(n_steps=400, s_length=0.5)
    csv_path = tmp_path / "t.csv"
    write_csv(csv_path, t)
    json_path = tmp_path / "t.json"
    json_path.write_text(
        json.dumps(
            {
                "ts": 0.01,
                "robots": [{f: getattr(t, f)[:, j].tolist() for f in ("X", "Y", "phi", "v", "omega")} for j in (0, 1)],
            }
        )
    )
    for path in (csv_path, json_path):
        got = load_trajectory(path, ts=0.01)
        np.testing.assert_array_equal(got.states(), t.states())
        np.testing.assert_array_equal(got.inputs(), t.inputs())
        assert got.name == str(path)


def test_csv_columns_in_any_order(tmp_path):
    cols = list(reversed(CSV_COLUMNS))
    path = tmp_path / "r.csv"
    path.write_text(
        ",".join(cols) + "\n" + ",".join(str(i) for i in range(10)) + "\n" + ",".join(str(i) for i in range(10)) + "\n"
    )
    t = load_trajectory(path)
    assert t.X[0, 0] == CSV_COLUMNS[::-1].index("X1") and t.omega[1, 1] == CSV_COLUMNS[::-1].index("omega2")


@pytest.mark.parametrize(
    "text, message",
    [
        ("", r"empty file, expected a header line X1,Y1"),
        ("X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2\n", r"line 1: header has missing omega2"),
        ("X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2,t\n", r"line 1: header has unknown 't'"),
        (
            "X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2\n" + "0,0,0,0,0,0,0,0,0,0\n" * 2 + "0,0,0,0,0,0,0,0,abc,0\n",
            r"line 4, column v2: got 'abc', expected a finite number",
        ),
        (
            "X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2\n0,0,0,0,0,0,0,nan,0,0\n0,0,0,0,0,0,0,0,0,0\n",
            r"line 2, column phi2: got 'nan'",
        ),
        (
            "X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2\n0,0,0,0,0,0,0,0,0,0\n0,0,0\n",
            r"line 3: got 3 values, expected 10",
        ),
        (
            "X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2\n0,0,0,0,0,0,0,0,0,0\n",
            r"got 1 row\(s\) of data, expected at least 2",
        ),
    ],
)
def test_csv_errors_name_file_line_and_column(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as err:
        load_trajectory(path)
    assert str(path) in str(err.value)


GOOD_ROBOT = {"X": [0, 1], "Y": [0, 0], "phi": [0, 0], "v": [0, 0], "omega": [0, 0]}


@pytest.mark.parametrize(
    "doc, message",
    [
        ("[1, 2]", r"got a JSON list, expected an object with keys 'robots'"),
        ('{"robots": [], "dt": 1}', r"unknown key\(s\) 'dt'"),
        ('{"robots": [{}]}', r"robots: got .*, expected a list of 2 to 8 objects"),
        (
            json.dumps({"robots": [GOOD_ROBOT, {**GOOD_ROBOT, "v": [0, "fast"]}]}),
            r"robots\[1\]\.v\[1\]: got 'fast', expected a finite number",
        ),
        (json.dumps({"robots": [GOOD_ROBOT, {**GOOD_ROBOT, "v": [0, True]}]}), r"robots\[1\]\.v\[1\]: got True"),
        (
            json.dumps({"robots": [GOOD_ROBOT, {**GOOD_ROBOT, "Y": [0, 0, 0]}]}),
            r"robots\[1\]\.Y: got 3 values, expected 2",
        ),
        (
            json.dumps({"robots": [GOOD_ROBOT, {k: v for k, v in GOOD_ROBOT.items() if k != "phi"}]}),
            r"robots\[1\]: missing phi",
        ),
        (json.dumps({"robots": [GOOD_ROBOT, {**GOOD_ROBOT, "w": [0, 0]}]}), r"robots\[1\]: unknown 'w'"),
        (
            json.dumps({"ts": 0.1, "robots": [GOOD_ROBOT, GOOD_ROBOT]}),
            r"ts: got 0.1, expected the controller's sampling time 0.01",
        ),
        (
            json.dumps({"robots": [{f: [0] for f in GOOD_ROBOT}, {f: [0] for f in GOOD_ROBOT}]}),
            r"got 1 step\(s\), expected at least 2",
        ),
        ('{"robots": [1,', r"line 1, column 15: invalid JSON"),
    ],
)
def test_json_errors_name_file_and_field(tmp_path, doc, message):
    path = tmp_path / "bad.json"
    path.write_text(doc)
    with pytest.raises(ConfigError, match=message) as err:
        load_trajectory(path, ts=0.01)
    assert str(path) in str(err.value)


def test_loader_rejects_missing_files_and_other_formats(tmp_path):
    with pytest.raises(ConfigError, match=r"does not exist"):
        load_trajectory(tmp_path / "nope.csv")
    other = tmp_path / "t.txt"
    other.write_text("x")
    with pytest.raises(ConfigError, match=r"suffix '.txt', expected .csv or .json"):
        load_trajectory(other)


# -- metrics ---------------------------------------------------------------------------------------


def test_path_error_of_a_point_beside_a_known_path():
    # An L-shaped path: (0,0) -> (2,0) -> (2,2), heading 0 then pi/2.
    path = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [2.0, 1.0], [2.0, 2.0]])
    heading = np.array([0.0, 0.0, 0.0, math.pi / 2, math.pi / 2])
    points = np.array([[0.5, 0.3], [1.5, -0.2], [2.4, 1.5], [-1.0, 0.0], [2.5, 3.0], [1.9, 0.05]])
    headings = np.array([0.1, -0.2, math.pi / 2 + 0.05, 0.0, math.pi / 2, 0.0])
    dist, angle = m.path_errors(points, headings, path, heading)
    np.testing.assert_allclose(dist, [0.3, 0.2, 0.4, 1.0, math.hypot(0.5, 1.0), 0.05], atol=1e-12)
    np.testing.assert_allclose(angle[[0, 1, 2, 3, 4]], [0.1, -0.2, 0.05, 0.0, 0.0], atol=1e-12)
    # (1.9, 0.05) is nearest (1.9, 0) on the first leg, where the path heads 0.
    assert angle[5] == pytest.approx(0.0, abs=1e-12)


def test_path_error_interpolates_the_path_angle_and_ignores_time():
    path = np.array([[0.0, 0.0], [1.0, 0.0]])
    heading = np.array([0.0, 0.2])
    dist, angle = m.path_errors([[0.25, 0.1]], [0.0], path, heading)
    assert dist[0] == pytest.approx(0.1) and angle[0] == pytest.approx(-0.05)
    # Repeated points (a robot standing still) are zero-length segments and change nothing.
    dist2, _ = m.path_errors([[0.25, 0.1]], [0.0], np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), [0.0, 0.0, 0.2])
    assert dist2[0] == pytest.approx(0.1)


def _nearest_by_brute_force(point: np.ndarray, path: np.ndarray) -> float:
    """Every segment of the path, for one point: the reference for the pruned search."""
    a, ab = path[:-1], np.diff(path, axis=0)
    len2 = (ab**2).sum(axis=1)
    t = np.clip(((point - a) * ab).sum(axis=1) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    return float(np.hypot(*(point - (a + t[:, None] * ab)).T).min())


@pytest.mark.parametrize("pairs", [1 << 20, 7])
def test_nearest_on_path_pruned_search_equals_brute_force(monkeypatch, pairs):
    """Loops that cross themselves, standing points, points far from their time-matched vertex, n != m."""
    monkeypatch.setattr(m, "_PAIRS", pairs)  # 7: many small batches
    rng = np.random.default_rng(11)
    s = np.linspace(0.0, 4 * math.pi, 300)
    loops = np.column_stack([np.cos(s) + 0.2 * s, np.sin(2 * s)])  # a figure-eight drifting right
    loops[100:110] = loops[100]  # the robot stands still: zero-length segments
    vertical = np.column_stack([np.zeros(50), np.linspace(0.0, 1.0, 50)])  # no spread in X
    for path in (loops, vertical):
        for n in (40, len(path), 2 * len(path)):
            points = path[rng.integers(0, len(path), n)] + rng.normal(0.0, 0.3, (n, 2))
            dist, index, frac = m.nearest_on_path(points, path)
            for k in range(n):
                d = _nearest_by_brute_force(points[k], path)
                assert dist[k] == pytest.approx(d, abs=1e-12), k
                got = path[index[k]] + frac[k] * (path[index[k] + 1] - path[index[k]])
                assert float(np.hypot(*(points[k] - got))) == pytest.approx(d, abs=1e-12)


def test_trajectory_error_holds_the_last_point_and_distance_error():
    ref = np.array([[0.0, 0.0], [1.0, 0.0]])
    pos = np.array([[0.0, 0.1], [1.0, 0.0], [1.3, 0.4]])
    np.testing.assert_allclose(m.trajectory_errors(pos, ref), [0.1, 0.0, 0.5])
    states = np.array([[0, 0, 0, 0.5, 0, 0], [0, 0, 0, 0.3, 0.4, 0.0], [0, 0, 0, 0.0, 0.498, 0]])
    np.testing.assert_allclose(m.distance_errors(states, 0.5), [0.0, 0.0, 0.002], atol=1e-12)


def test_time_stats_and_status_counts():
    s = m.time_stats([1.0, 2.0, 3.0, 4.0, 100.0])
    assert s == {"mean": 22.0, "p50": 3.0, "p99": pytest.approx(96.16), "max": 100.0}
    c = m.status_counts(["Converged", "Converged", "NotConvergedIterations", "NotConvergedOutOfTime"])
    assert c == {
        "exit_status": {"Converged": 2, "NotConvergedIterations": 1, "NotConvergedOutOfTime": 1},
        "not_converged": 2,
    }
