"""The recorded workload: the solver parameters of the thesis's case-2 closed loop with noise.

The closed loop is `atrgen.sim.runner.simulate` on `thesis_case(2)` (3200 steps, sensor noise, Kalman
filters) driven by the IPOPT controller of `atrgen.sim.controllers` (no build needed, deterministic for a
seed); a wrapper records the parameter vector p = [x_hat | xref | uref] of every step. Every benchmarked
solver then replays exactly these problems. The file is cached: it is recorded again only when the
recording settings change.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from atrgen.bench.records import read_workload, write_workload
from atrgen.errors import ConfigError

WORKLOAD_FILE = "workload.f64"
META_FILE = "workload.json"


class RecordingController:
    """Wraps a `Controller`, keeping the parameter vector of every solve it is asked for."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.name = inner.name
        self.horizon = inner.horizon
        self.params: list[NDArray[np.float64]] = []

    def reset(self) -> None:
        """Forward to the wrapped controller (the recording is kept)."""
        self.inner.reset()

    def solve(
        self, x_hat: NDArray[np.float64], xref: NDArray[np.float64], uref: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """Record p for this step, then let the wrapped controller solve."""
        from atrgen.formation import pack_parameters

        self.params.append(pack_parameters(x_hat, xref, uref))
        solved: tuple[NDArray[np.float64], dict[str, Any]] = self.inner.solve(x_hat, xref, uref)
        return solved


def record(case: int = 2, seed: int = 0, noise: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """Run the closed loop once and return the (steps, 112) parameter matrix with its description."""
    from atrgen.formation import FormationConfig
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.runner import simulate
    from atrgen.sim.trajectories import thesis_case

    cfg = FormationConfig()
    traj = thesis_case(case, ts=cfg.Ts, distance=cfg.l)
    rec = RecordingController(IpoptController(cfg))
    result = simulate(traj, rec, cfg, seed=seed, noise=noise, max_steps=traj.n_steps)
    params = np.array(rec.params)
    meta = {
        "source": "atrgen.sim.runner.simulate with atrgen.sim.controllers.IpoptController",
        "case": case,
        "seed": seed,
        "noise": noise,
        "steps": int(params.shape[0]),
        "n_parameters": int(params.shape[1]),
        "reached_goal": bool(result.reached_goal),
        "max_distance_error_m": float(np.max(result.errors["distance"])) if "distance" in result.errors else None,
    }
    return params, meta


def load_or_record(
    out_dir: Path, case: int = 2, seed: int = 0, noise: bool = True, log: Callable[[str], None] = print
) -> tuple[np.ndarray, dict[str, Any]]:
    """The workload of `out_dir` (recorded there first if missing or recorded with other settings)."""
    path = out_dir / WORKLOAD_FILE
    meta_path = out_dir / META_FILE
    want = {"case": case, "seed": seed, "noise": noise}
    if path.exists() and meta_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
        except ValueError:
            meta = {}
        if all(meta.get(k) == v for k, v in want.items()):
            params = read_workload(path)
            if params.shape[0] == meta.get("steps"):
                return params, meta
    log(f"recording the workload: case {case} closed loop, noise={noise}, seed {seed} (IPOPT controller) ...")
    params, meta = record(case, seed, noise)
    write_workload(path, params)
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return params, meta


def subset(params: np.ndarray, every: int) -> np.ndarray:
    """Every `every`-th problem (the `--quick` workload keeps the closed loop's order and spread)."""
    if every < 1:
        raise ConfigError(f"every: got {every!r}, expected an integer >= 1")
    return np.ascontiguousarray(params[::every])
