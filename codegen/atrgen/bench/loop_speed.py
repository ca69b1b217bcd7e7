"""`python -m atrgen.bench.loop_speed`: the whole case-2 closed loop with the in-process and the TCP controller.

Runs the same seeded loop (3155 steps, Python plant, sensors and Kalman filters) alternately through both
controllers, `--repeats` times each, and prints each run's loop time -- wall clock and this process's CPU
time (on a shared machine the wall clock also counts the time other work had the CPU; the CPU time does
not) -- the median of each, and the time spent in the solver calls. The crate must have been built with
`atrgen build --python` (the default: generated/atr_formation).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["measure", "main"]


def _one(controller: Any, case: int, seed: int) -> dict[str, float]:
    from atrgen.formation import FormationConfig
    from atrgen.sim.runner import simulate
    from atrgen.sim.trajectories import thesis_case

    cfg = FormationConfig()
    cpu = time.process_time()
    run = simulate(thesis_case(case), controller, cfg, seed=seed, noise=True)
    cpu = time.process_time() - cpu
    errors = time.process_time()
    run.compute_errors()  # simulate computed them once after the loop: take that share off
    cpu -= time.process_time() - errors
    return {
        "steps": run.steps,
        "wall_s": run.total_time_s,
        "cpu_s": cpu,
        "solve_calls_wall_s": float(np.sum(run.step_time_ms) / 1e3),
    }


def measure(crate_dir: Path, case: int = 2, seed: int = 0, repeats: int = 3) -> dict[str, Any]:
    """{controller: [per-run figures]} for "inprocess" and "tcp", interleaved."""
    from atrgen.client import SolverServer
    from atrgen.formation import FormationConfig
    from atrgen.inprocess import load_solver
    from atrgen.sim.controllers import InProcessController, TcpController

    cfg = FormationConfig()
    out: dict[str, list[dict[str, float]]] = {"inprocess": [], "tcp": []}
    inprocess = InProcessController(load_solver(crate_dir), cfg)
    with SolverServer(crate_dir) as server, server.client(timeout=10.0) as client:
        tcp = TcpController(client, cfg)
        for _ in range(repeats):
            out["inprocess"].append(_one(inprocess, case, seed))
            out["tcp"].append(_one(tcp, case, seed))
    return {"case": case, "seed": seed, "repeats": repeats, "runs": out}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--crate", type=Path, default=Path("generated") / "atr_formation")
    parser.add_argument("--case", type=int, choices=(1, 2), default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="print the figures as JSON too")
    args = parser.parse_args(argv)
    doc = measure(args.crate, args.case, args.seed, args.repeats)
    for name, runs in doc["runs"].items():
        for r in runs:
            print(
                f"{name:9s} case {args.case}: {r['steps']} steps, loop {r['wall_s']:.3f} s wall, "
                f"{r['cpu_s']:.3f} s CPU, solver calls {r['solve_calls_wall_s']:.3f} s wall"
            )
    for name, runs in doc["runs"].items():
        wall = np.median([r["wall_s"] for r in runs])
        cpu = np.median([r["cpu_s"] for r in runs])
        print(f"median {name}: loop {wall:.3f} s wall, {cpu:.3f} s CPU")
    if args.json:
        print(json.dumps(doc))


if __name__ == "__main__":
    main()
