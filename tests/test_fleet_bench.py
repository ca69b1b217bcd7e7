"""The fleet benchmark's figures (`atrgen.bench.fleet`), on small hand-computed examples: which solves are within
the targets, and the speed ratio to OpEn over all solves and over the solves both got within the targets."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from atrgen.bench import stats
from atrgen.bench.fleet import (
    LOOP_STEPS,
    FleetSolution,
    _judged,
    format_fleet_table,
    format_loop_phase_table,
    judge,
    loop_phase_columns,
    loop_phases,
    open_over_atrgen,
)
from atrgen.errors import ConfigError


def _sol(cost: float, band: float = 0.0, clearance: float = 0.0, success: bool = True) -> FleetSolution:
    return FleetSolution(np.zeros(1), cost, band, clearance, 0.0, 0.0, 1.0, success)


class _Evaluated:
    """Stands in for FleetIpopt.evaluate: solution k is `table[k]` (its u is [k])."""

    def __init__(self, table: list[FleetSolution]) -> None:
        self.table = table

    def evaluate(self, u: np.ndarray, p: np.ndarray) -> FleetSolution:
        return self.table[int(u[0])]


def _replay(wall_us: list[float], status: list[str]) -> SimpleNamespace:
    n = len(wall_us)
    return SimpleNamespace(
        wall_s=np.array(wall_us) * 1e-6,
        inner_iterations=np.arange(n),
        outer_iterations=np.ones(n, dtype=int),
        exit_status=status,
        solutions=np.arange(n, dtype=float).reshape(n, 1),
    )


def test_judged_marks_only_judged_solves_within_the_targets() -> None:
    # IPOPT's answers: solve 1 has none with every constraint held, so it is timed but not judged
    refs = [_sol(1.0), _sol(1.0, success=False), _sol(2.0), _sol(1.0), _sol(1.0)]
    mine = _Evaluated(
        [
            _sol(1.0005),  # cost gap 5e-4 <= 1e-3: ok
            _sol(1.0),  # not judged
            _sol(2.0, band=2e-5),  # band outside its 1e-5
            _sol(0.9, clearance=2e-5),  # cheaper, clearance within its 3e-5: ok
            _sol(1.0),  # not converged
        ]
    )
    status = ["Converged"] * 4 + ["NotConvergedIterations"]
    figures, within = _judged(_replay([10, 20, 30, 40, 50], status), np.zeros((5, 1)), refs, mine)
    assert within.tolist() == [True, False, False, True, False]
    assert (figures["solves"], figures["converged"], figures["within_targets"]) == (4, 3, 2)
    assert figures["max_violation"] == pytest.approx(2e-5)
    assert figures["wall"]["median_us"] == pytest.approx(30.0)


def test_ratio_over_the_solves_both_got_within_the_targets() -> None:
    atrgen_us, open_us = np.array([10, 20, 30, 40, 50]), np.array([100, 300, 90, 400, 60])
    atrgen_ok, open_ok = [True, True, False, True, True], [True, False, True, True, True]
    # both within at solves 0, 3, 4: OpEn's median of 100, 400, 60 is 100, atrgen's of 10, 40, 50 is 40
    assert stats.ratio_where_both_ok(open_us, atrgen_us, open_ok, atrgen_ok) == (2.5, 3)
    assert stats.ratio_where_both_ok(open_us, atrgen_us, [False] * 5, atrgen_ok) == (None, 0)
    with pytest.raises(ConfigError, match="expected one of each per solve"):
        stats.ratio_where_both_ok(open_us, atrgen_us[:4], open_ok, atrgen_ok)
    o = open_over_atrgen(atrgen_us * 1e-6, open_us * 1e-6, np.array(atrgen_ok), np.array(open_ok))
    # over all solves: OpEn's median 100 against atrgen's 30
    assert o["all"] == pytest.approx(100 / 30)
    assert o["both_within_targets"] == pytest.approx(2.5) and o["both_within_targets_solves"] == 3


def test_table_shows_both_ratios_on_the_opens_rows() -> None:
    run = {
        "wall": {"n": 5, "median_us": 30.0, "p90_us": 46.0, "max_us": 50.0},
        "inner_iterations": {"median": 2.0, "max": 4.0},
        "converged": 3,
        "within_targets": 2,
        "solves": 4,
        "max_violation": 2e-5,
        "max_cost_gap": 5e-4,
    }
    ratios = {"all": 100 / 30, "both_within_targets": 2.5, "both_within_targets_solves": 3}
    none_both = {"all": 0.5, "both_within_targets": None, "both_within_targets_solves": 0}
    summary = {
        "runs": {
            "atrgen n=3 closed loop, warm": run,
            "OpEn n=3 closed loop, warm": run,
            "atrgen n=3 random instances, cold": run,
            "OpEn n=3 random instances, cold": run,
        },
        "open_over_atrgen_median": {"closed loop, warm": ratios, "random instances, cold": none_both},
    }
    lines = format_fleet_table([summary]).splitlines()
    assert lines[0].endswith("| OpEn / atrgen, median (all; both within targets) |")
    assert lines[2] == (
        "| atrgen n=3 closed loop, warm | 5 | 30.0 | 46.0 | 50.0 | 2 / 4 | 3/4 | 2/4 | 2.0e-05 | +5.0e-04 | — |"
    )
    assert lines[3].endswith("| 3.33; 2.50 on 3 |")
    assert lines[5].endswith("| 0.50; none both within |")


def test_loop_phases_split_the_closed_loop_as_the_docs_do() -> None:
    steps = np.arange(LOOP_STEPS)
    status = ["NotConvergedIterations" if 40 <= k < 48 else "Converged" for k in steps]
    res = _replay(list(steps * 1.0), status)
    res.inner_iterations = 2 * steps
    phases = loop_phases(res)
    # steps 0-39, 40-59, 60-199, 200-239, 240-299: the medians of k and 2k over each
    assert [ph["steps"] for ph in phases] == [[0, 39], [40, 59], [60, 199], [200, 239], [240, 299]]
    assert [ph["median_us"] for ph in phases] == pytest.approx([19.5, 49.5, 129.5, 219.5, 269.5])
    assert [ph["inner_median"] for ph in phases] == [39, 99, 259, 439, 539]
    assert [(ph["converged"], ph["solves"]) for ph in phases] == [(40, 40), (12, 20), (140, 140), (40, 40), (60, 60)]
    with pytest.raises(ConfigError, match="expected the closed loop's 300"):
        loop_phases(_replay([1.0, 2.0], ["Converged"] * 2))

    slow = _replay(list(steps * 1.2e4), status)  # 594 ms median braking, 1.554 s waiting
    slow.inner_iterations = 2 * steps
    summary = {
        "runs": {
            "atrgen n=3 closed loop, warm": {"loop_phases": phases},
            "atrgen n=3 random instances, cold": {},
            "OpEn n=3 closed loop, warm": {"loop_phases": loop_phases(slow)},
        }
    }
    lines = format_loop_phase_table(loop_phase_columns([summary])).splitlines()
    assert lines[0] == "| phase (steps) | atrgen n=3 | OpEn n=3 |"
    assert lines[3] == "| braking (40–59) | 49.5 µs, 99, 12/20 | 594 ms, 99, 12/20 |"
    assert lines[4] == "| waiting at the circle (60–199) | 130 µs, 259, 140/140 | 1.55 s, 259, 140/140 |"


def test_a_near_zero_cost_is_judged_against_the_cost_floor() -> None:
    # the loop's driving steps: IPOPT's cost ~1e-20; 5e-10 more is a gap of 5e-4 of stats.COST_FLOOR = 1e-6
    tracked = judge(_sol(1e-20), "Converged", _sol(5e-10))
    assert tracked.ok and tracked.cost_gap == pytest.approx(5e-4)
    assert not judge(_sol(1e-20), "Converged", _sol(2e-9)).ok  # 2e-3 of the floor
    # above the floor the gap is relative to the reference's cost
    assert judge(_sol(0.1), "Converged", _sol(0.10009)).ok
    assert not judge(_sol(0.1), "Converged", _sol(0.1002)).ok
