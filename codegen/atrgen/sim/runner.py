"""The closed loop (thesis Figure 5.3): estimate -> controller -> plant -> sensors -> Kalman filter.

Each step k the controller gets the estimate and the reference window starting at step k, its first
input drives the true robots for one sampling period (exact arc step), the odometry reports the noisy
increment and the cameras the noisy pose, and the filters fuse both into the next estimate. With
``noise=False`` there are no sensors: the controller sees the true state.

The run stops when both robots are within `goal_tolerance` (1 cm) of the end of their trajectories,
or after `max_steps` (by default the trajectory's length plus 1000 steps), whichever comes first.
Run i of a batch draws its noise from ``numpy.random.default_rng(seed + i)``.

Before the robots move, the filter takes `localisation_steps` camera frames of the standing robots
(default 100, one second), as a real system localises its robots before a mission. The thesis starts
the controller at once (``localisation_steps=0``): its P0 then makes the first update take ~98 % of one
camera frame, whose ~4.5 mm noise on each robot shows the controller a formation up to a centimetre off,
which no input can correct within one sampling period. Those first problems are infeasible, so the
solver reports them as not converged and the robots jerk to correct a distance error that is not there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig, input_bounds
from atrgen.sim import metrics as m
from atrgen.sim.controllers import CONVERGED, Controller
from atrgen.sim.kalman import P0, KalmanFilter
from atrgen.sim.plant import unicycle_step
from atrgen.sim.sensors import Q_ODOM, R_PHOTO, Odometry, Photogrammetry
from atrgen.sim.trajectories import Trajectory, check_formation

__all__ = ["RunResult", "simulate", "simulate_runs", "aggregate", "EXTRA_STEPS", "GOAL_TOLERANCE", "LOCALISATION_STEPS"]

#: Default stop rule: both robots this close [m] to the end of their trajectories.
GOAL_TOLERANCE = 0.01
#: Camera frames the filter takes of the standing robots before they start (see `simulate`).
LOCALISATION_STEPS = 100
#: Steps allowed past the end of the reference before a run is stopped as not having reached the goal.
EXTRA_STEPS = 1000


def _goal_gaps(x: NDArray[np.float64], end: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance of each robot of formation state `x` ``(6,)`` from its goal `end` ``(2, 2)`` (the stop rule's test)."""
    return np.hypot(x[[0, 3]] - end[:, 0], x[[1, 4]] - end[:, 1])


@dataclass
class RunResult:
    """Everything one closed-loop run produced; arrays are per step (true states include the start)."""

    trajectory: Trajectory
    controller: str
    seed: int
    noise: bool
    distance: float
    delta: float
    ts: float
    states: NDArray[np.float64]  # (steps + 1, 6) true states
    estimates: NDArray[np.float64]  # (steps + 1, 6) what the controller saw
    inputs: NDArray[np.float64]  # (steps, 4) applied inputs
    exit_status: list[str]
    iterations: NDArray[np.int64]
    solve_time_ms: NDArray[np.float64]  # as the solver reports it
    step_time_ms: NDArray[np.float64]  # wall time of the controller call (round trip for TCP)
    total_time_s: float
    reached_goal: bool
    localisation_steps: int = 0
    noise_scale: float = 1.0
    errors: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        """Number of controller steps taken."""
        return int(self.inputs.shape[0])

    def compute_errors(self) -> None:
        """Fill `errors` with the per-step errors of the thesis (§5.4) from the true states."""
        traj = self.trajectory
        x = self.states
        e: dict[str, NDArray[np.float64]] = {}
        e["traj"] = np.column_stack([m.trajectory_errors(x[:, 3 * j : 3 * j + 2], traj.positions(j)) for j in (0, 1)])
        path, angle = [], []
        for j in (0, 1):
            d, a = m.path_errors(x[:, 3 * j : 3 * j + 2], x[:, 3 * j + 2], traj.positions(j), traj.phi[:, j])
            path.append(d)
            angle.append(a)
        e["path"] = np.column_stack(path)
        e["angle"] = np.column_stack(angle)
        e["distance"] = m.distance_errors(x, self.distance)
        e["estimate"] = np.column_stack(
            [np.hypot(*(self.estimates[:, 3 * j : 3 * j + 2] - x[:, 3 * j : 3 * j + 2]).T) for j in (0, 1)]
        )
        self.errors = e

    def metrics(self) -> dict[str, Any]:
        """The run's figures, with the keys of metrics.json."""
        if not self.errors:
            self.compute_errors()
        e = self.errors
        final = _goal_gaps(self.states[-1], self.trajectory.end_positions())
        status = m.status_counts(self.exit_status)
        return {
            "seed": self.seed,
            "noise": self.noise,
            "localisation_steps": self.localisation_steps,
            "noise_scale": self.noise_scale,
            "controller": self.controller,
            "trajectory": self.trajectory.name,
            "reached_goal": bool(self.reached_goal),
            "final_goal_error_m": [float(v) for v in final],
            "max_distance_error_m": float(np.max(e["distance"])),
            "max_traj_error_m": [float(v) for v in np.max(e["traj"], axis=0)],
            "max_path_error_m": [float(v) for v in np.max(e["path"], axis=0)],
            "max_angle_error_rad": [float(v) for v in np.max(np.abs(e["angle"]), axis=0)],
            "max_estimate_error_m": [float(v) for v in np.max(e["estimate"], axis=0)],
            "steps": self.steps,
            "simulated_time_s": self.steps * self.ts,
            "total_time_s": self.total_time_s,
            "solve_time_ms": m.time_stats(self.solve_time_ms),
            "step_time_ms": m.time_stats(self.step_time_ms),
            "iterations": {
                "mean": float(np.mean(self.iterations)) if self.steps else 0.0,
                "max": int(np.max(self.iterations)) if self.steps else 0,
            },
            "exit_status": status["exit_status"],
            "not_converged": status["not_converged"],
        }


def simulate(
    trajectory: Trajectory,
    controller: Controller,
    config: FormationConfig | None = None,
    *,
    seed: int = 0,
    noise: bool = True,
    goal_tolerance: float = GOAL_TOLERANCE,
    max_steps: int | None = None,
    localisation_steps: int = LOCALISATION_STEPS,
    noise_scale: float = 1.0,
    on_step: Callable[[int], None] | None = None,
) -> RunResult:
    """Run the closed loop once along `trajectory` from its first point; see the module docstring.

    `noise_scale` multiplies the standard deviations of both sensors' noise (1 = the thesis's); the Kalman
    filter keeps the thesis's covariances, as a filter tuned once would when the sensors turn out worse.
    """
    cfg = config or FormationConfig()
    if controller.horizon != cfg.N:
        raise ConfigError(
            f"controller {controller.name!r}: horizon {controller.horizon}, "
            f"expected N = {cfg.N} of the formation config"
        )
    check_formation(trajectory, cfg.l, cfg.delta, cfg.v_max, cfg.w_max)
    if not goal_tolerance > 0:
        raise ConfigError(f"goal_tolerance: got {goal_tolerance!r}, expected a number > 0 (metres)")
    cap = trajectory.n_steps + EXTRA_STEPS if max_steps is None else int(max_steps)
    if cap < 1:
        raise ConfigError(f"max_steps: got {max_steps!r}, expected an integer >= 1")
    if isinstance(localisation_steps, bool) or not isinstance(localisation_steps, int) or localisation_steps < 0:
        raise ConfigError(f"localisation_steps: got {localisation_steps!r}, expected an integer >= 0")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        # numpy's SeedSequence takes only non-negative integers.
        raise ConfigError(f"seed: got {seed!r}, expected an integer >= 0")
    if isinstance(noise_scale, bool) or not isinstance(noise_scale, (int, float)) or not 0 < noise_scale < 1e6:
        raise ConfigError(f"noise_scale: got {noise_scale!r}, expected a number > 0 (1 = the thesis's sensor noise)")

    rng = np.random.default_rng(seed)
    variance_scale = float(noise_scale) ** 2  # exactly 1.0 at scale 1: the thesis's matrices bit for bit
    odometry = Odometry(rng, Q_ODOM * variance_scale, noise=noise)
    camera = Photogrammetry(rng, R_PHOTO * variance_scale, noise=noise)
    x = trajectory.states()[0].copy()
    kf = KalmanFilter(x.reshape(2, 3), P0)
    if noise:
        # The robots stand still at the start while the cameras localise them: zero odometry increment
        # (no noise, as nothing moved), one photogrammetry update per period.
        for _ in range(localisation_steps):
            kf.predict(np.zeros((2, 3)), ds=np.zeros(2))
            kf.update(camera.measure(x.reshape(2, 3)))
        x_hat0 = kf.state
    else:
        x_hat0 = x.copy()
    end = trajectory.end_positions()
    box = input_bounds(cfg)
    lower, upper = np.array(box.xmin), np.array(box.xmax)

    states = [x.copy()]
    estimates = [x_hat0]
    inputs: list[NDArray[np.float64]] = []
    statuses: list[str] = []
    iterations: list[int] = []
    solve_ms: list[float] = []
    step_ms: list[float] = []
    reached = False
    controller.reset()
    t_start = time.perf_counter()
    for k in range(cap):
        x_hat = estimates[-1]  # the filter's estimate (the true state without noise), as recorded
        xref, uref = trajectory.window(k, cfg.N)
        t0 = time.perf_counter()
        u, info = controller.solve(x_hat, xref, uref)
        step_ms.append(1e3 * (time.perf_counter() - t0))
        # The motors cannot exceed their limits whatever a solver returns.
        u = np.clip(np.asarray(u, dtype=float).reshape(4), lower, upper)
        x_next = unicycle_step(x.reshape(2, 3), u.reshape(2, 2), cfg.Ts).reshape(6)
        if noise:
            ds = np.abs(u[[0, 2]]) * cfg.Ts
            dx = odometry.measure(x.reshape(2, 3), x_next.reshape(2, 3), ds)
            kf.predict(dx)
            kf.update(camera.measure(x_next.reshape(2, 3)))
        x = x_next
        states.append(x.copy())
        estimates.append(kf.state if noise else x.copy())
        inputs.append(u)
        statuses.append(str(info.get("exit_status", CONVERGED)))
        iterations.append(int(info.get("iterations", 0)))
        solve_ms.append(float(info.get("solve_time_ms", np.nan)))
        if on_step is not None:
            on_step(k)
        if np.all(_goal_gaps(x, end) <= goal_tolerance):
            reached = True
            break
    total = time.perf_counter() - t_start
    result = RunResult(
        trajectory=trajectory,
        controller=controller.name,
        seed=seed,
        noise=noise,
        distance=cfg.l,
        delta=cfg.delta,
        ts=cfg.Ts,
        states=np.array(states),
        estimates=np.array(estimates),
        inputs=np.array(inputs).reshape(-1, 4),
        exit_status=statuses,
        iterations=np.array(iterations, dtype=np.int64),
        solve_time_ms=np.array(solve_ms),
        step_time_ms=np.array(step_ms),
        total_time_s=total,
        reached_goal=reached,
        localisation_steps=localisation_steps if noise else 0,
        noise_scale=float(noise_scale) if noise else 0.0,
    )
    result.compute_errors()
    return result


def simulate_runs(
    trajectory: Trajectory,
    controller: Controller,
    config: FormationConfig | None = None,
    *,
    seed: int = 0,
    runs: int = 1,
    noise: bool = True,
    on_step: Callable[[int], None] | None = None,
    **kwargs: Any,
) -> list[RunResult]:
    """`runs` closed-loop runs; run i uses seed ``seed + i`` (so any one run can be repeated alone)."""
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigError(f"runs: got {runs!r}, expected an integer >= 1")
    return [
        simulate(trajectory, controller, config, seed=seed + i, noise=noise, on_step=on_step, **kwargs)
        for i in range(runs)
    ]


def aggregate(results: list[RunResult]) -> dict[str, Any]:
    """Worst case over runs for the errors, all steps pooled for the times, sums for counts."""
    per = [r.metrics() for r in results]
    solve = np.concatenate([r.solve_time_ms for r in results])
    step = np.concatenate([r.step_time_ms for r in results])
    statuses = [s for r in results for s in r.exit_status]
    counts = m.status_counts(statuses)
    iters = np.concatenate([r.iterations for r in results])
    return {
        "runs": len(results),
        "reached_goal": all(p["reached_goal"] for p in per),
        "max_distance_error_m": max(p["max_distance_error_m"] for p in per),
        "max_traj_error_m": [max(p["max_traj_error_m"][j] for p in per) for j in (0, 1)],
        "max_path_error_m": [max(p["max_path_error_m"][j] for p in per) for j in (0, 1)],
        "max_angle_error_rad": [max(p["max_angle_error_rad"][j] for p in per) for j in (0, 1)],
        "final_goal_error_m": [max(p["final_goal_error_m"][j] for p in per) for j in (0, 1)],
        "steps": int(sum(p["steps"] for p in per)),
        "steps_per_run": {"min": min(p["steps"] for p in per), "max": max(p["steps"] for p in per)},
        "total_time_s": float(sum(p["total_time_s"] for p in per)),
        "solve_time_ms": m.time_stats(solve),
        "step_time_ms": m.time_stats(step),
        "iterations": {
            "mean": float(np.mean(iters)) if iters.size else 0.0,
            "max": int(np.max(iters)) if iters.size else 0,
        },
        "exit_status": counts["exit_status"],
        "not_converged": counts["not_converged"],
    }
