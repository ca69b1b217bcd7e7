"""Case 3 (three robots, the person) in a campaign: the same figures as `atrgen sim --case 3`, and the fleet's
figures (every pair, the clearance, unconverged steps) in the campaign's record, tables and printed summary.
One seed, the case's own crate built once per session (conftest.py)."""

from __future__ import annotations

import csv
import json

import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen
from atrgen.sim.parallel import TIMING_METRICS

pytestmark = pytest.mark.cargo


def outcome(metrics: dict) -> dict:
    """A run's figures without the measured wall times (the only ones that may differ between two runs)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_METRICS}


def test_a_case_3_campaign_gives_the_figures_of_atrgen_sim(case3_workdir, monkeypatch):
    monkeypatch.chdir(case3_workdir)  # where both commands find generated/atr_fleet3 up to date
    push = "push:robot=3,size=0.005,dir=-90,step=100"
    sim = CliRunner().invoke(
        atrgen,
        ["sim", "--case", "3", "--seed", "4", "--disturbance", push, "--jobs", "1", "--quiet", "--out", "sim"],
    )
    assert sim.exit_code == 0, sim.output
    single = json.loads((case3_workdir / "sim" / "metrics.json").read_text())["per_run"][0]
    (case3_workdir / "fleet.toml").write_text(f'seeds = [4]\n[defaults]\ncase = "3"\ndisturbance = ["{push}"]\n')
    res = CliRunner().invoke(atrgen, ["campaign", "fleet.toml", "--jobs", "1", "--quiet", "--out", "campaign"])
    assert res.exit_code == 0, res.output
    out = case3_workdir / "campaign"
    (record,) = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    assert outcome(record["metrics"]) == outcome(single)
    # The fleet's figures are there, as the single run reports them.
    assert set(single["max_pair_distance_error_m"]) == {"1-2", "1-3", "2-3"}
    assert single["max_distance_error_m"] == max(single["max_pair_distance_error_m"].values())
    assert single["min_obstacle_clearance_m"] > 0 and single["disturbances"][0]["robot"] == 3
    with (out / "results.csv").open(encoding="utf-8") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["case"] == "3" and row["robots"] == "3"
    for pair, value in single["max_pair_distance_error_m"].items():
        assert float(row[f"max_pair_distance_error_m_{pair}"]) == value
    assert float(row["min_obstacle_clearance_m"]) == single["min_obstacle_clearance_m"]
    assert [float(row[f"max_traj_error_m_{j}"]) for j in (1, 2, 3)] == single["max_traj_error_m"]
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        (summary,) = list(csv.DictReader(fh))
    assert float(summary["max_distance_error_m_worst"]) == single["max_distance_error_m"]
    assert float(summary["min_obstacle_clearance_m_worst"]) == single["min_obstacle_clearance_m"]
    assert float(summary["max_traj_error_m_worst"]) == max(single["max_traj_error_m"])
    assert int(summary["not_converged"]) == single["not_converged"]
    assert "clearance min [mm]" in res.output and f"{1e3 * single['min_obstacle_clearance_m']:.3f}" in res.output
