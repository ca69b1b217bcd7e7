"""`atrgen bench --workload binding`: the judging of solves against IPOPT and the table (no cargo build)."""

from __future__ import annotations

import numpy as np

from atrgen.bench.binding import IpoptReference, generate_instances
from atrgen.bench.binding_run import best_per_part, format_binding_table, verdicts
from atrgen.bench.records import Results
from atrgen.formation import FormationConfig


def _results(solutions: np.ndarray, status: str = "Converged") -> Results:
    n = solutions.shape[0]
    return Results(
        np.full(n, 1e-4), np.full(n, 1e-4), [status] * n, np.ones(n, int), np.ones(n, int), np.zeros(n), solutions
    )


def test_verdicts_accept_ipopts_answers_and_reject_a_plan_that_ignores_the_band() -> None:
    cfg = FormationConfig()
    insts = generate_instances(cfg, 6, seed=11)
    params = np.array([i.p for i in insts])
    ipopt = IpoptReference(cfg)
    refs = [ipopt.solve(p, u0=np.zeros(ipopt.problem.n_u)) for p in params]
    ok, ok_basin, worst = verdicts(ipopt, params, refs, _results(np.array([r.u for r in refs])))
    assert ok.all() and ok_basin.all()
    assert worst["max_violation_feasible_m"] <= 1e-9
    # The same answers with a status that is not Converged fail, and so does standing still (u = 0: the
    # reference motion is not followed, and a start outside the band stays outside).
    ok, _, _ = verdicts(ipopt, params, refs, _results(np.array([r.u for r in refs]), "NotConvergedIterations"))
    assert not ok.any()
    ok, ok_basin, _ = verdicts(ipopt, params, refs, _results(np.zeros((6, ipopt.problem.n_u))))
    assert not ok_basin.any()


def _summary(ok: int, median_us: float) -> dict:
    return {"ok_in_own_basin": ok, "wall": {"median_us": median_us}}


def test_opens_best_is_the_most_accurate_then_the_fastest() -> None:
    summary = {
        "A": {"x": _summary(50, 10.0), "y": _summary(9, 5.0)},
        "B": {"x": _summary(50, 8.0), "y": _summary(10, 50.0)},
        "C": {"x": _summary(49, 1.0), "y": _summary(10, 60.0)},
    }
    assert best_per_part(summary, ["A", "B", "C"], ["x", "y"]) == {"x": "B", "y": "B"}
    assert best_per_part(summary, [], ["x"]) == {"x": None}


def test_table_shows_times_in_ms_counts_and_the_ratio_to_opens_best() -> None:
    wall = {"median_us": 50.0, "p99_us": 6000.0, "max_us": 25000.0}
    row = {
        "wall": wall,
        "wall_feasible": {"median_us": 40.0},
        "wall_infeasible": None,
        "solves": 10,
        "feasible": 8,
        "ok": 9,
        "ok_feasible": 8,
        "ok_infeasible": 1,
        "ok_in_own_basin": 10,
        "not_converged": 0,
        "max_violation_feasible_m": 4.2e-6,
        "max_excess_infeasible_m": 1e-5,
    }
    summary = {
        "atrgen": {
            "x": {
                **row,
                "best_open": False,
                "ratio_open_over_this_median": 3.04,
                "ratio_open_over_this_median_both_ok": 2.5,
                "both_ok": 7,
            }
        },
        "OpEn": {"x": {**row, "best_open": True, "ratio_open_over_this_median": None}},
    }
    table = format_binding_table(summary, {"OpEn other": "disabled"})
    lines = table.splitlines()
    assert lines[2].startswith("| x | atrgen | 0.050 | 6.000 | 25.0 | 0.040/— | 9/10 (10) | 8/8 | 1/2 | 0 | 0.0042 |")
    assert lines[2].endswith("| 3.0×; 2.5× on 7 |")
    assert lines[3].endswith("| OpEn's best here |")
    assert "skipped: disabled" in lines[4]
