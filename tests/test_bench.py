"""The benchmark harness: its statistics on synthetic data, its files, its formulation, and one tiny run.

No test asserts a time: the figures are checked for presence and consistency, the numbers against
closed forms (statistics) or an independent construction (the problem of REFERENCE §2).
"""

from __future__ import annotations

import json
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from click.testing import CliRunner

from atrgen.bench import casadi_peers, harness, opengen_peer, stats
from atrgen.bench.formulation import BenchProblem, bench_problem
from atrgen.bench.records import Results, read_results, read_workload, write_results, write_workload
from atrgen.bench.workload import RecordingController, subset
from atrgen.errors import ConfigError


def tiny_workload(n: int, seed: int = 3) -> np.ndarray:
    """Parameters of `n` consecutive case-2 steps, the state estimate perturbed by a few millimetres."""
    from atrgen.formation import pack_parameters
    from atrgen.sim.trajectories import thesis_case

    traj = thesis_case(2)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(200, 200 + n):
        xref, uref = traj.window(k, 10)
        x0 = xref[0] + rng.normal(scale=[2e-3, 2e-3, 5e-3, 2e-3, 2e-3, 5e-3])
        rows.append(pack_parameters(x0, xref, uref))
    return np.array(rows)


# -- statistics ---------------------------------------------------------------------------------------


def _unicycle_pair(x: ca.SX, u: ca.SX) -> ca.SX:
    return ca.vertcat(u[0] * ca.cos(x[2]), u[0] * ca.sin(x[2]), u[1], u[2] * ca.cos(x[5]), u[2] * ca.sin(x[5]), u[3])


def _rk4(x: ca.SX, u: ca.SX, ts: float) -> ca.SX:
    k1 = _unicycle_pair(x, u)
    k2 = _unicycle_pair(x + ts / 2 * k1, u)
    k3 = _unicycle_pair(x + ts / 2 * k2, u)
    k4 = _unicycle_pair(x + ts * k3, u)
    return x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def reference_problem(
    horizon: int = 10,
    ts: float = 0.01,
    q: float = 100.0,
    qf: float = 2000.0,
    r: float = 0.1,
    length: float = 0.5,
    delta: float = 0.005,
    v_max: float = 1.0,
    w_max: float = 10.0,
) -> BenchProblem:
    """The two-ATR problem of REFERENCE §2 written out independently of atrgen.formation, as a reference."""
    n = horizon
    u = ca.SX.sym("u", 4 * n)
    p = ca.SX.sym("p", 6 + 6 * (n + 1) + 4 * n)
    off_uref = 6 + 6 * (n + 1)
    x = p[0:6]
    cost = 0
    dist_sq = []
    for i in range(n):
        ui = u[4 * i : 4 * i + 4]
        xt = x - p[6 + 6 * i : 12 + 6 * i]
        ut = ui - p[off_uref + 4 * i : off_uref + 4 * i + 4]
        cost += 0.5 * (q * ca.dot(xt, xt) + r * ca.dot(ut, ut))
        x = _rk4(x, ui, ts)
        dist_sq.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
    xt = x - p[6 + 6 * n : 12 + 6 * n]
    cost += 0.5 * qf * ca.dot(xt, xt)
    d2 = ca.vertcat(*dist_sq)
    f2 = ca.vertcat(ca.fmax(0, d2 - (length + delta) ** 2), ca.fmax(0, (length - delta) ** 2 - d2))
    umax = np.tile([v_max, w_max, v_max, w_max], n).astype(float)
    return BenchProblem(u, p, cost, f2, d2, -umax, umax, length, delta, n, "tests.test_bench reference")


def test_time_summary_of_a_known_sample() -> None:
    # 1..100 µs: median 50.5, linear percentiles p90 = 90.1, p99 = 99.01 (closed form for an arithmetic sequence)
    s = stats.time_summary(np.arange(1, 101) * 1e-6)
    assert s["n"] == 100
    assert s["median_us"] == pytest.approx(50.5, abs=1e-9)
    assert s["p90_us"] == pytest.approx(90.1, abs=1e-9)
    assert s["p99_us"] == pytest.approx(99.01, abs=1e-9)
    assert s["max_us"] == pytest.approx(100.0, abs=1e-9)
    assert s["mean_us"] == pytest.approx(50.5, abs=1e-9)


@pytest.mark.parametrize("bad", [[], [1e-6, float("nan")], [-1e-6]])
def test_time_summary_rejects_bad_samples(bad: list[float]) -> None:
    with pytest.raises(ConfigError, match="times"):
        stats.time_summary(bad)


def test_ratios_to_a_baseline() -> None:
    summaries = {"a": {"median_us": 20.0}, "b": {"median_us": 500.0}, "c": {"median_us": 10.0}}
    assert stats.ratios(summaries, "a") == {"a": 1.0, "b": 25.0, "c": 0.5}
    assert stats.ratio(3.0, 0.0) == float("inf")
    with pytest.raises(ConfigError, match="baseline: got 'z'"):
        stats.ratios(summaries, "z")
    with pytest.raises(ConfigError, match="ratio"):
        stats.ratio(-1.0, 2.0)


def test_cost_gap_and_distance_violation() -> None:
    gap = stats.relative_cost_gap(np.array([1.01, 0.5, 2e-7]), np.array([1.0, 1.0, 1e-7]))
    # the third reference is below the 1e-6 floor, so its gap is divided by the floor
    np.testing.assert_allclose(gap, [0.01, -0.5, 0.1], rtol=1e-12)
    d = np.array([[0.5, 0.503, 0.497], [0.5, 0.5061, 0.5]])
    np.testing.assert_allclose(stats.distance_violation(d, 0.5, 0.005), [-0.002, 0.0011], atol=1e-12)
    with pytest.raises(ConfigError, match="distances: got shape"):
        stats.distance_violation(np.zeros(3), 0.5, 0.005)
    with pytest.raises(ConfigError, match="cost: got shape"):
        stats.relative_cost_gap(np.zeros(2), np.zeros(3))


def test_accuracy_summary_counts_the_solves_within_tolerance() -> None:
    ref = np.array([1.0, 1.0, 1.0, 1.0])
    cost = np.array([1.0005, 1.01, 0.9, 1.0])  # within, too costly, cheaper (ok), exact
    dist = np.array([[0.5], [0.5], [0.5], [0.5062]])  # the last violates the band by 1.2 mm
    a = stats.accuracy_summary(cost, ref, dist, 0.5, 0.005, cost_tolerance=1e-3, distance_tolerance=1e-4)
    assert a["solves"] == 4
    assert a["solves_within_tolerance"] == 2
    assert a["max_abs_rel_cost_gap"] == pytest.approx(0.1)
    assert a["max_distance_violation_m"] == pytest.approx(0.0012, abs=1e-12)


def test_table_shows_ratios_and_skipped_solvers() -> None:
    def summary(median: float, baseline: str) -> dict:
        t = {"median_us": median, "p90_us": median, "p99_us": median, "max_us": median}
        return {
            "wall": t,
            "baseline": baseline,
            "ratio_to_baseline_median": median / 20.0,
            "iterations": {"median": 4, "max": 7},
            "exit_status": {"Converged": 9, "NotConvergedIterations": 1},
            "accuracy": {
                "max_abs_rel_cost_gap": 1e-4,
                "p99_abs_rel_cost_gap": 5e-5,
                "max_distance_violation_m": -1e-3,
                "solves_within_tolerance": 10,
                "solves": 10,
            },
        }

    table = harness.format_table(
        {"atrgen": summary(20.0, "atrgen"), "ipopt": summary(5000.0, "atrgen")}, {"OpEn": "opengen not installed"}
    )
    lines = table.strip().splitlines()
    assert lines[2].startswith("| atrgen | 20.0 |") and "| — |" in lines[2]
    assert "| 250.0 (vs atrgen) | 4 / 7 | 5.0e-05 / 1.0e-04 | -1.0000 |" in lines[3]
    assert "\\|rel. cost gap\\|" in lines[0]
    assert lines[3].endswith("| 10/10 | 1 |")
    assert lines[4].startswith("| OpEn | skipped: opengen not installed")


# -- files --------------------------------------------------------------------------------------------


def test_workload_and_results_round_trip(tmp_path: Path) -> None:
    params = np.arange(12.0).reshape(3, 4)
    write_workload(tmp_path / "w.f64", params)
    np.testing.assert_array_equal(read_workload(tmp_path / "w.f64"), params)
    res = Results(
        np.array([1e-5, 2e-5]),
        np.array([9e-6, 1.9e-5]),
        ["Converged", "NotConvergedIterations"],
        np.array([1, 2]),
        np.array([4, 500]),
        np.array([0.1, 0.2]),
        np.arange(6.0).reshape(2, 3),
    )
    write_results(tmp_path / "r.res", res)
    back = read_results(tmp_path / "r.res")
    assert back.exit_status == res.exit_status
    np.testing.assert_array_equal(back.solutions, res.solutions)
    np.testing.assert_array_equal(back.inner_iterations, [4, 500])
    np.testing.assert_array_equal(back.wall_s, res.wall_s)


def test_bad_files_are_reported(tmp_path: Path) -> None:
    (tmp_path / "x").write_bytes(b"NOTMAGIC" + bytes(16))
    with pytest.raises(ConfigError, match="magic b'NOTMAGIC', expected b'ATRWKLD1'"):
        read_workload(tmp_path / "x")
    (tmp_path / "y").write_bytes(b"ATRWKLD1")
    with pytest.raises(ConfigError, match="expected at least a 24-byte header"):
        read_workload(tmp_path / "y")
    with pytest.raises(ConfigError, match="NaN or infinity"):
        write_workload(tmp_path / "z", np.array([[1.0, np.nan]]))
    with pytest.raises(ConfigError, match=r"shape \(3,\)"):
        write_workload(tmp_path / "z", np.zeros(3))


def test_subset_keeps_order() -> None:
    p = np.arange(25.0).reshape(25, 1)
    np.testing.assert_array_equal(subset(p, 10)[:, 0], [0.0, 10.0, 20.0])
    with pytest.raises(ConfigError, match="every: got 0"):
        subset(p, 0)


def test_recording_controller_keeps_every_parameter_vector() -> None:
    class Fixed:
        name, horizon = "fixed", 10

        def reset(self) -> None:
            pass

        def solve(self, x_hat, xref, uref):
            return np.zeros(4), {}

    rec = RecordingController(Fixed())
    p = tiny_workload(2)
    for row in p:
        rec.solve(row[:6], row[6:72].reshape(11, 6), row[72:].reshape(10, 4))
    np.testing.assert_array_equal(np.array(rec.params), p)


def test_interleaved_replays_keep_each_solves_median(tmp_path: Path) -> None:
    """A stand-in bench program whose k-th invocation reports k µs for solve 0 and 10 k µs for solve 1."""
    import stat
    import sys

    counter = tmp_path / "count"
    prog = tmp_path / "fake-bench"
    prog.write_text(
        f"#!{sys.executable}\n"
        "import sys, numpy as np\n"
        "from pathlib import Path\n"
        "from atrgen.bench.records import Results, write_results\n"
        f"c = Path({str(counter)!r}); k = int(c.read_text()) + 1 if c.exists() else 1; c.write_text(str(k))\n"
        "wall = np.array([k, 10 * k]) * 1e-6\n"
        "write_results(Path(sys.argv[2]), Results(wall, wall, ['Converged'] * 2, np.ones(2, int),\n"
        "              np.array([3, 4]), np.zeros(2), np.zeros((2, 40))))\n"
        "print('{\"cache_size_floats\": 7}')\n"
    )
    prog.chmod(prog.stat().st_mode | stat.S_IEXEC)
    write_workload(tmp_path / "w.f64", np.zeros((2, 112)))
    run = harness.Run("fake", "fake", "in-process", "warm", None, "fake")
    summaries = harness.replay_interleaved([(run, prog, "warm", ())], tmp_path / "w.f64", tmp_path, repeats=5)
    assert summaries == {"fake": {"cache_size_floats": 7}}
    np.testing.assert_allclose(run.results.wall_s, [3e-6, 30e-6])  # medians of 1..5 and 10..50
    np.testing.assert_array_equal(run.results.inner_iterations, [3, 4])
    with pytest.raises(ConfigError, match="repeats: got 0"):
        harness.replay_interleaved([(run, prog, "warm", ())], tmp_path / "w.f64", tmp_path, repeats=0)


# -- the formulation and the CasADi peers -------------------------------------------------------------


def test_bench_problem_is_the_formation_problem_of_the_reference() -> None:
    """atrgen's formation problem (what every solver gets) equals REFERENCE §2 built independently."""
    ours, ref = bench_problem(), reference_problem()
    assert (ours.n_u, ours.n_p, ours.f2.numel(), ours.dist_sq.numel()) == (40, 112, 20, 10)
    np.testing.assert_array_equal(ours.umax, np.tile([1.0, 10.0, 1.0, 10.0], 10))
    f_ours = ca.Function("a", [ours.u, ours.p], [ours.cost, ours.dist_sq, ca.sumsqr(ours.f2)])
    f_ref = ca.Function("b", [ref.u, ref.p], [ref.cost, ref.dist_sq, ca.sumsqr(ref.f2)])
    rng = np.random.default_rng(0)
    for _ in range(5):
        u, p = rng.normal(size=40), rng.normal(size=112)
        for a, b in zip(f_ours(u, p), f_ref(u, p), strict=True):
            np.testing.assert_allclose(np.array(a), np.array(b), rtol=1e-12, atol=1e-12)


def test_casadi_peers_agree_with_ipopt_on_real_instances() -> None:
    prob = bench_problem()
    params = tiny_workload(3)
    ref = casadi_peers.replay(prob, casadi_peers.PEERS[0], params, warm=True)
    assert ref.exit_status == ["Converged"] * 3
    for peer in casadi_peers.PEERS[1:]:
        res = casadi_peers.replay(prob, peer, params, warm=False)
        assert res.exit_status == ["Converged"] * 3, peer.name
        gap = stats.relative_cost_gap(res.cost, ref.cost)
        assert np.max(np.abs(gap)) < 1e-2, peer.name
        assert np.all(res.solver_s > 0) and np.all(res.wall_s >= res.solver_s * 0.5)


def test_cli_bench_help_lists_its_options() -> None:
    from atrgen.cli import atrgen

    out = CliRunner().invoke(atrgen, ["bench", "--help"])
    assert out.exit_code == 0
    for opt in ("--out", "--quick", "--no-open", "--workload"):
        assert opt in out.output


# -- one tiny end-to-end run --------------------------------------------------------------------------


@pytest.mark.cargo
def test_bench_json_has_every_solver(
    tmp_path: Path, atr_formation_python: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Optimization Engine's build is too slow for the test suite: the harness must skip it, saying why.
    monkeypatch.setattr(opengen_peer, "available", lambda: False)
    # The crate with its Python extension already built (the harness's build then skips it).
    doc = harness.run_bench(
        tmp_path / "out",
        crate_dir=atr_formation_python,
        params=tiny_workload(6),
        measure_builds=False,
        log=lambda line: None,
    )
    data = json.loads((tmp_path / "out" / "bench.json").read_text())
    assert data["runs"] == json.loads(json.dumps(doc["runs"]))
    expected = {
        "atrgen in-process warm",
        "atrgen in-process cold",
        f"atrgen in-process warm tol {harness.TIGHT_TOLERANCE:g}",
        "atrgen TCP persistent",
        "atrgen TCP one-shot",
        "atrgen from Python, in-process",
        "casadi ipopt warm",
        "casadi ipopt cold",
        "casadi sqpmethod warm",
        "casadi sqpmethod cold",
        "casadi alpaqa warm",
        "casadi alpaqa cold",
    }
    assert set(data["runs"]) == expected
    assert data["skipped"] == {"OpEn": "opengen not installed (pip install 'atrgen[bench]')"}
    for name, run in data["runs"].items():
        assert run["wall"]["n"] == 6, name
        assert 0 < run["wall"]["median_us"] <= run["wall"]["p99_us"] <= run["wall"]["max_us"], name
        assert run["accuracy"]["solves"] == 6, name
        assert run["ratio_to_baseline_median"] > 0, name
    # The generated solver at the tight tolerance is as accurate as IPOPT on these instances.
    tight = data["runs"][f"atrgen in-process warm tol {harness.TIGHT_TOLERANCE:g}"]["accuracy"]
    assert tight["solves_within_tolerance"] == 6, tight
    assert data["cache_size_bytes"] == 8 * data["cache_size_floats"] > 0
    assert data["server_memory_bytes"]["VmRSS"] > 0
    assert (tmp_path / "out" / "bench_times.png").stat().st_size > 0
    assert "skipped: opengen not installed" in (tmp_path / "out" / "bench.md").read_text()


def test_accuracy_count_is_exactly_cost_gap_at_most_the_tolerance_and_band_held_to_its_tolerance() -> None:
    """Each solve below sits on one side of one of the two limits; the count must take exactly the passing ones."""
    ref = np.ones(8)
    length, delta, dist_tol = 0.5, 0.005, 1e-4
    held, over = length + delta + 0.9e-4, length + delta + 1.1e-4  # violation 0.09 mm / 0.11 mm
    cases = [  # (cost, distance, passes)
        (1.0 + 0.9e-3, held, True),  # 0.09 % above IPOPT, band within 0.1 mm
        (1.0 + 1.1e-3, held, False),  # 0.11 % above IPOPT
        (0.95, held, True),  # cheaper by 5 %, band within 0.1 mm
        (0.95, over, False),  # cheaper, but 0.11 mm outside the band: not counted
        (1.0, over, False),  # IPOPT's cost, 0.11 mm outside the band
        (1.0, length - delta - 0.9e-4, True),  # the inner edge of the band, 0.09 mm inside the limit
        (1.0, length - delta - 1.1e-4, False),
        (1.0 + 0.9e-3, length, True),
    ]
    cost = np.array([c for c, _, _ in cases])
    dist = np.array([[length, d] for _, d, _ in cases])  # the worst of the horizon's stages counts
    a = stats.accuracy_summary(cost, ref, dist, length, delta, cost_tolerance=1e-3, distance_tolerance=dist_tol)
    assert a["solves_within_tolerance"] == sum(p for _, _, p in cases) == 4
    for i, (c, d, passes) in enumerate(cases):
        one = stats.accuracy_summary(cost[i : i + 1], ref[:1], dist[i : i + 1], length, delta, 1e-3, dist_tol)
        assert one["solves_within_tolerance"] == int(passes), (i, c, d)
