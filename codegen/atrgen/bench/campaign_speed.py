"""Runs per second of closed-loop simulations: one process, a pool of worker processes, a local Dask cluster.

    python -m atrgen.bench.campaign_speed --crate generated/atr_formation --case 1 --runs 8 --rounds 3

Each way of running is set up once (worker processes spawned, each worker's solver server started by a first
run) and its start-up time printed; then `rounds` rounds time a batch of `runs` runs in each way in turn, so
all ways see the same load on a shared machine. The rate is the median over rounds; the ratio is to one
process. CPU s/run is the CPU time this process and all its descendants (workers, servers, Dask nannies) spent
per run, which a loaded machine changes little. The worker function is the one `atrgen sim --jobs` and
`atrgen campaign` use.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import multiprocessing
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from atrgen.sim.parallel import RunSpec, SolverSource, close_solvers, default_jobs, execute_run_metrics

#: As `run_specs` runs them: workers that fill the cores block for their replies instead of busy-polling.
_worker_run = functools.partial(execute_run_metrics, poll_s=0.0)

__all__ = ["main"]


def _specs(case: str, source: SolverSource, first_seed: int, runs: int) -> list[RunSpec]:
    return [RunSpec(case=case, seed=first_seed + i, solver=source) for i in range(runs)]


def _tree_cpu_seconds() -> float:
    """CPU time (user + system) of this process and every living descendant: workers, servers, Dask nannies.

    Unlike wall time this barely depends on what else the machine runs, so runs per CPU-second compare the ways
    of running even on a loaded machine, and tell what a dedicated core per worker would give.
    """
    parent: dict[int, int] = {}
    ticks: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:  # ended meanwhile
            continue
        parent[int(entry)] = int(fields[1])
        ticks[int(entry)] = int(fields[11]) + int(fields[12])  # utime, stime
    me = os.getpid()
    mine = {me}
    grew = True
    while grew:
        new = {pid for pid, ppid in parent.items() if ppid in mine and pid not in mine}
        mine |= new
        grew = bool(new)
    return sum(ticks.get(pid, 0) for pid in mine) / os.sysconf("SC_CLK_TCK")


def _in_process(specs: list[RunSpec]) -> None:
    for spec in specs:
        execute_run_metrics(spec)


def main(argv: list[str] | None = None) -> None:
    """Print runs per second for each way of running, side by side."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--crate", type=Path, default=Path("generated/atr_formation"), help="built solver crate")
    parser.add_argument("--case", default="1", help="1, 2 or a trajectory file")
    parser.add_argument("--runs", type=int, default=8, help="runs per batch")
    parser.add_argument("--rounds", type=int, default=3, help="batches per way of running")
    parser.add_argument("--workers", type=int, default=default_jobs(), help="pool processes and Dask workers")
    args = parser.parse_args(argv)
    case = args.case if args.case in ("1", "2") else str(Path(args.case).resolve())
    source = SolverSource.for_crate(args.crate)

    import distributed

    ways: dict[str, tuple[int, Callable[[list[RunSpec]], Any]]] = {}
    startup: dict[str, float] = {}
    t0 = time.perf_counter()
    _in_process(_specs(case, source, 10_000, 1))
    startup["jobs 1 (one process)"] = time.perf_counter() - t0
    ways["jobs 1 (one process)"] = (1, _in_process)

    t0 = time.perf_counter()
    pool = cf.ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn"))
    list(pool.map(_worker_run, _specs(case, source, 10_000, args.workers)))  # each worker: its server
    startup[f"jobs {args.workers} (process pool)"] = time.perf_counter() - t0
    ways[f"jobs {args.workers} (process pool)"] = (args.workers, lambda s: list(pool.map(_worker_run, s)))

    t0 = time.perf_counter()
    cluster = distributed.LocalCluster(
        n_workers=args.workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    )
    client = distributed.Client(cluster)
    warm = _specs(case, source, 10_000, args.workers)
    client.gather(client.map(_worker_run, warm, pure=False))
    startup[f"Dask LocalCluster, {args.workers} workers"] = time.perf_counter() - t0
    ways[f"Dask LocalCluster, {args.workers} workers"] = (
        args.workers,
        lambda s: client.gather(client.map(_worker_run, s, pure=False)),
    )

    rates: dict[str, list[float]] = {name: [] for name in ways}
    cpu: dict[str, float] = {name: 0.0 for name in ways}
    try:
        for r in range(args.rounds):
            for name, (_, run) in ways.items():
                specs = _specs(case, source, 1000 * r, args.runs)
                c0, t0 = _tree_cpu_seconds(), time.perf_counter()
                run(specs)
                rates[name].append(args.runs / (time.perf_counter() - t0))
                cpu[name] += _tree_cpu_seconds() - c0
    finally:
        client.close()
        cluster.close()
        pool.shutdown()
        close_solvers()

    load = os.getloadavg()
    print(
        f"case {args.case}, {args.runs} runs per batch, {args.rounds} rounds, {os.cpu_count()} cores, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )
    base = statistics.median(rates["jobs 1 (one process)"])
    total = args.runs * args.rounds
    print(
        f"{'way':34} | {'workers':>7} | {'runs/s':>7} | {'per worker':>10} | {'vs jobs 1':>9} | {'start-up s':>10}"
        f" | {'CPU s/run':>9} | runs/s of each round"
    )
    for name, (workers, _) in ways.items():
        rate = statistics.median(rates[name])
        print(
            f"{name:34} | {workers:7d} | {rate:7.3f} | {rate / workers:10.3f} | {rate / base:9.2f} | "
            f"{startup[name]:10.2f} | {cpu[name] / total:9.3f} | {' '.join(f'{x:.3f}' for x in rates[name])}"
        )


if __name__ == "__main__":
    main()
