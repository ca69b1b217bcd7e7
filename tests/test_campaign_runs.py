"""Runs in worker processes and on a Dask LocalCluster (loopback): the same figures as serial runs, resumable
campaigns, and a worker killed mid-campaign neither loses nor repeats a run. Short trajectories, few runs."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import time

import numpy as np
import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen
from atrgen.client import SolverClient, SolverServer
from atrgen.formation import FormationConfig
from atrgen.sim.campaign import ResultLog, config_key, load_campaign, plan_runs, run_campaign
from atrgen.sim.controllers import TcpController
from atrgen.sim.parallel import TIMING_METRICS, RunSpec, SolverSource, run_specs, solver_pids
from atrgen.sim.runner import simulate_runs
from atrgen.sim.trajectories import CSV_COLUMNS, formation_from_leader, leader_trajectory, speed_profile

pytestmark = pytest.mark.cargo


def outcome(metrics: dict) -> dict:
    """A run's figures without the measured wall times (the only ones that may differ between two runs)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_METRICS}


@pytest.fixture(scope="module")
def short_csv(tmp_path_factory):
    """150 steps (1.5 s) straight up, the two robots l apart: a run takes a fraction of a second."""
    v = speed_profile(150, 0.2, n_accel=40, n_decel=60)
    traj = formation_from_leader(
        leader_trajectory(v, 0.01, lambda s: np.full_like(s, math.pi / 2), (0.0, 0.0)), 0.5, "short line"
    )
    rows = [",".join(CSV_COLUMNS)]
    for k in range(traj.n_steps):
        cells = {f"{f}{j + 1}": getattr(traj, f)[k, j] for f in ("X", "Y", "phi", "v", "omega") for j in (0, 1)}
        rows.append(",".join(repr(float(cells[c])) for c in CSV_COLUMNS))
    path = tmp_path_factory.mktemp("traj") / "short.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture(scope="module")
def sweep(short_csv):
    path = short_csv.parent / "sweep.toml"
    path.write_text(
        'name = "test sweep"\nruns = 2\n[defaults]\ncase = "short.csv"\nlocalisation_steps = 20\n'
        "[grid]\nnoise_scale = [0.5, 1.0, 3.0]\n"
    )
    return path


@pytest.fixture(scope="module")
def planned(sweep, atr_formation_crate):
    solvers = {config_key(FormationConfig()): SolverSource.for_crate(atr_formation_crate)}
    return plan_runs(load_campaign(sweep), solvers)


@pytest.fixture(scope="module")
def local_records(planned, tmp_path_factory):
    """The sweep run locally in two worker processes, interrupted after 2 runs and resumed."""
    log = ResultLog(tmp_path_factory.mktemp("campaign") / "runs.jsonl")
    seen = []

    def stop_after_two(record):
        seen.append(record["key"])
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_campaign(planned, log, jobs=2, on_record=stop_after_two)
    first = set(log.records)
    assert len(first) >= 2 and len(first) < len(planned)
    resumed = []
    ran = run_campaign(planned, ResultLog(log.path), jobs=2, on_record=lambda r: resumed.append(r["key"]))
    # The rerun ran exactly the runs the first one had not recorded.
    assert ran == len(resumed) == len(planned) - len(first) and not first & set(resumed)
    final = ResultLog(log.path).records
    lines = log.path.read_text().splitlines()
    assert len(lines) == len(planned) and set(final) == {p.spec.key() for p in planned}
    return final


def test_jobs_give_the_serial_figures_with_a_server_per_worker(atr_formation_crate, short_csv):
    from atrgen.sim.trajectories import load_trajectory

    cfg = FormationConfig()
    source = SolverSource.for_crate(atr_formation_crate)
    specs = [
        RunSpec(case=str(short_csv), seed=s, solver=source, sim_options=(("localisation_steps", 20),)) for s in range(3)
    ]
    parallel = dict(run_specs(specs, jobs=2))
    with SolverServer(atr_formation_crate) as srv, SolverClient(srv.host, srv.port, timeout=10.0) as client:
        serial = simulate_runs(
            load_trajectory(short_csv), TcpController(client, cfg), cfg, seed=0, runs=3, localisation_steps=20
        )
    assert [outcome(parallel[i]["metrics"]) for i in range(3)] == [outcome(r.metrics()) for r in serial]
    # Ran in worker processes, at most `jobs` of them. How many of the two a run reaches is the scheduler's
    # choice: under load one worker can take all three runs before the second has started (seen once).
    workers = {parallel[i]["worker"] for i in range(3)}
    assert 1 <= len(workers) <= 2
    assert f"{socket.gethostname()}:{os.getpid()}" not in workers


def test_ipopt_runs_in_workers_give_the_serial_figures(short_csv):
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.trajectories import load_trajectory

    specs = [
        RunSpec(case=str(short_csv), seed=s, controller="ipopt", sim_options=(("localisation_steps", 0),))
        for s in (3, 4)
    ]
    parallel = dict(run_specs(specs, jobs=2))
    serial = simulate_runs(load_trajectory(short_csv), IpoptController(), seed=3, runs=2, localisation_steps=0)
    assert [outcome(parallel[i]["metrics"]) for i in range(2)] == [outcome(r.metrics()) for r in serial]
    assert all(parallel[i]["metrics"]["controller"] == "ipopt" for i in range(2))


def test_cli_sim_jobs_2_writes_the_serial_metrics_and_a_per_run_csv(atr_formation_crate, short_csv, tmp_path):
    with SolverServer(atr_formation_crate) as srv:
        docs = []
        for jobs in ("1", "2"):
            out = tmp_path / f"jobs{jobs}"
            res = CliRunner().invoke(
                atrgen,
                [
                    "sim",
                    "--case",
                    str(short_csv),
                    "--server",
                    f"{srv.host}:{srv.port}",
                    "--runs",
                    "3",
                    "--seed",
                    "5",
                    "--jobs",
                    jobs,
                    "--noise-scale",
                    "2",
                    "--quiet",
                    "--out",
                    str(out),
                ],
            )
            assert res.exit_code == 0, res.output
            docs.append(json.loads((out / "metrics.json").read_text()))
    serial, parallel = docs
    assert [r["seed"] for r in parallel["per_run"]] == [5, 6, 7]
    assert [outcome(r) for r in parallel["per_run"]] == [outcome(r) for r in serial["per_run"]]
    assert (
        parallel["max_distance_error_m"]
        == serial["max_distance_error_m"]
        == max(r["max_distance_error_m"] for r in serial["per_run"])
    )
    assert parallel["noise_scale"] == 2.0 and all(r["noise_scale"] == 2.0 for r in parallel["per_run"])
    table = np.genfromtxt(tmp_path / "jobs2" / "runs.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert list(table["seed"]) == [5, 6, 7]
    assert list(table["max_distance_error_m"]) == [r["max_distance_error_m"] for r in parallel["per_run"]]
    assert list(table["steps"]) == [r["steps"] for r in parallel["per_run"]]


def test_cli_campaign_resumes_and_writes_tables_and_plots(sweep, atr_formation_crate, local_records, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    # Start from the local campaign's record: nothing is left to run, the tables come from the record alone.
    (out / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in local_records.values()))
    res = CliRunner().invoke(
        atrgen, ["campaign", str(sweep), "--crate", str(atr_formation_crate), "--jobs", "2", "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "6 of 6 runs already in" in res.output and "noise_scale=3.0" in res.output
    assert len((out / "runs.jsonl").read_text().splitlines()) == 6
    results = np.genfromtxt(out / "results.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(results) == 6 and list(results["noise_scale"]) == [0.5, 0.5, 1.0, 1.0, 3.0, 3.0]
    assert list(results["seed"]) == [0, 1] * 3 and all(results["reached_goal"] == 1)
    summary = np.genfromtxt(out / "summary.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert list(summary["runs"]) == [2, 2, 2]
    worst = [max(r["max_distance_error_m"] for r in results[results["noise_scale"] == s]) for s in (0.5, 1.0, 3.0)]
    assert list(summary["max_distance_error_m_worst"]) == worst
    assert worst[0] < worst[1] < worst[2]  # the same seeds, more noise: a larger distance error
    for png in ("distance_error_vs_noise_scale.png", "distance_error_boxplot.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def test_dask_cluster_gives_the_local_figures_and_survives_a_killed_worker(
    planned, local_records, sweep, atr_formation_crate, tmp_path
):
    import distributed  # in the test extra: a missing one fails here, it is never skipped

    with (
        distributed.LocalCluster(
            n_workers=3, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None, silence_logs=50
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        log = ResultLog(tmp_path / "runs.jsonl")
        killed: dict[str, object] = {}

        def kill_a_worker(record):
            if killed:
                return
            host, pid = record["worker"].rsplit(":", 1)
            servers = client.run(solver_pids)  # per worker address: the servers its process holds
            pids = client.run(os.getpid)
            address = next(a for a, p in pids.items() if p == int(pid))
            killed.update(pid=int(pid), servers=servers[address])
            os.kill(int(pid), signal.SIGKILL)  # no clean exit: the nanny starts a new worker process

        ran = run_campaign(planned, log, cluster=client, on_record=kill_a_worker)
        assert killed and ran == len(planned)
        # The command line, given the scheduler's address, runs the same campaign there.
        out = tmp_path / "cli"
        res = CliRunner().invoke(
            atrgen,
            [
                "campaign",
                str(sweep),
                "--crate",
                str(atr_formation_crate),
                "--cluster",
                cluster.scheduler_address,
                "--quiet",
                "--out",
                str(out),
            ],
        )
        assert res.exit_code == 0, res.output
        assert f"on Dask cluster {cluster.scheduler_address}" not in res.output  # --quiet: no bar
        cli_records = ResultLog(out / "runs.jsonl").records
    lines = log.path.read_text().splitlines()
    keys = [json.loads(line)["key"] for line in lines]
    assert len(keys) == len(set(keys)) == len(planned)  # none lost, none twice
    local = {k: outcome(r["metrics"]) for k, r in local_records.items()}
    assert {k: outcome(r["metrics"]) for k, r in log.records.items()} == local
    assert {k: outcome(r["metrics"]) for k, r in cli_records.items()} == local
    # The killed worker's server went with it (parent-death signal), no orphan left listening.
    deadline = time.monotonic() + 5.0
    while any(_alive(p) for p in killed["servers"]) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert killed["servers"] and not any(_alive(p) for p in killed["servers"])
