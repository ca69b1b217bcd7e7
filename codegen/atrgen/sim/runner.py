"""The closed loop (thesis Figure 5.3): estimate -> controller -> plant -> sensors -> Kalman filter.

Each step k the controller gets the estimate and the reference window starting at step k, its first
input drives the true robots for one sampling period (exact arc step), the odometry reports the noisy
increment and the cameras the noisy pose, and the filters fuse both into the next estimate. With
``noise=False`` there are no sensors: the controller sees the true state.

The run stops when all robots are within `goal_tolerance` (1 cm) of the end of their trajectories,
or after `max_steps` (by default the trajectory's length plus 1000 steps), whichever comes first.
Run i of a batch draws its noise from ``numpy.random.default_rng(seed + i)``.

Before the robots move, the filter takes `localisation_steps` camera frames of the standing robots
(default 100, one second), as a real system localises its robots before a mission; the filter then starts
from the thesis's P0 (5.42), a start pose known only to ~3 cm, which the frames replace. The thesis starts
the controller at once (``localisation_steps=0``). With (5.42) the first update then takes ~98 % of one
camera frame, whose ~4.5 mm noise on each robot shows the controller a formation up to a centimetre off,
which no input can correct within one sampling period: the solver answers that phantom violation with
full-speed, full-turn steps (the least violation, issue 14) and the robots leave their trajectories by up to
2 cm. A start without frames only makes sense from a start pose that is known, the one the robots were
placed at; the filter is given exactly that pose, so by default (``initial_covariance=None``) it starts with
`P0_PLACED` (1 mm, 1 mrad) when there are no frames and with (5.42) when there are. ``"thesis"`` or
``"placed"`` choose one explicitly (``"thesis"`` with no frames is the thesis's own start).

Disturbances (`atrgen.sim.disturbances`): a push displaces the true robot after the plant step into its
`step` (the odometry of that step sees only the driven motion, the camera the new pose); a slip adds its
phantom motion to the odometry of steps ``step .. step + n - 1``. `estimator` picks the filter: ``"thesis"``
(`KalmanFilter`, the default and reference) or ``"robust"`` (`InnovationTestFilter`). With
``truth_to_controller`` the sensors and the filter run and are recorded as usual, but the controller is given
the true state (to measure the controller's own recovery apart from the estimator's).

n robots (`FormationConfig.robots`, the trajectory's robots): the same loop with one filter per robot; every
pair's distance error is measured against its nominal distance in the formation. Obstacles
(`atrgen.sim.obstacles.ObstacleSchedule`, as many as the config's `obstacles`): each step the controller gets
where they are at that moment, and the clearance of every robot is recorded; ``reference="planner"`` takes the
reference windows from a `WaitingPlanner`, which stops the reference short of an obstacle and waits (the trajectory
error is then measured from the reference point the planner gave at each step). With input-rate limits
(`a_max`/`alpha_max`) the controller also gets the input applied in the previous step (zero at the start).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from atrgen.errors import ConfigError
from atrgen.formation import FormationConfig, input_bounds
from atrgen.sim import metrics as m
from atrgen.sim.controllers import CONVERGED, Controller
from atrgen.sim.disturbances import Disturbance, Push, Slip, as_disturbances
from atrgen.sim.kalman import P0, P0_PLACED, KalmanFilter
from atrgen.sim.obstacles import ObstacleSchedule, WaitingPlanner, clearances
from atrgen.sim.plant import unicycle_step
from atrgen.sim.robust import InnovationTestFilter
from atrgen.sim.sensors import Q_ODOM, R_PHOTO, Odometry, Photogrammetry, wrap_angle
from atrgen.sim.trajectories import Trajectory, check_formation

__all__ = [
    "RunResult",
    "simulate",
    "simulate_runs",
    "aggregate",
    "EXTRA_STEPS",
    "GOAL_TOLERANCE",
    "LOCALISATION_STEPS",
    "ESTIMATORS",
    "REFERENCES",
    "INITIAL_COVARIANCES",
]

#: Default stop rule: all robots this close [m] to the end of their trajectories.
GOAL_TOLERANCE = 0.01
#: Camera frames the filter takes of the standing robots before they start (see `simulate`).
LOCALISATION_STEPS = 100
#: Steps allowed past the end of the reference before a run is stopped as not having reached the goal.
EXTRA_STEPS = 1000
#: The state estimators a run can use (see the module docstring).
ESTIMATORS = ("thesis", "robust")
#: Where the reference windows come from: the trajectory by time, or a planner that waits for obstacles.
REFERENCES = ("time", "planner")

#: The filter's initial covariance: the thesis's (5.42) or that of a placed start pose (see the module docstring).
INITIAL_COVARIANCES = {"thesis": P0, "placed": P0_PLACED}


def _goal_gaps(x: NDArray[np.float64], end: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance of each robot of formation state `x` ``(3n,)`` from its goal `end` ``(n, 2)`` (the stop rule's test)."""
    return np.hypot(x[0::3] - end[:, 0], x[1::3] - end[:, 1])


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
    states: NDArray[np.float64]  # (steps + 1, 3n) true states
    estimates: NDArray[np.float64]  # (steps + 1, 3n) what the controller saw
    inputs: NDArray[np.float64]  # (steps, 2n) applied inputs
    exit_status: list[str]
    iterations: NDArray[np.int64]
    solve_time_ms: NDArray[np.float64]  # as the solver reports it
    step_time_ms: NDArray[np.float64]  # wall time of the controller call (round trip for TCP)
    total_time_s: float
    reached_goal: bool
    localisation_steps: int = 0
    noise_scale: float = 1.0
    errors: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    estimator: str = "thesis"
    truth_to_controller: bool = False
    filtered: NDArray[np.float64] | None = None  # (steps + 1, 3n) the filter's estimate (None without sensors)
    disturbances: list[Disturbance] = field(default_factory=list)
    detections: list[tuple[int, int]] = field(default_factory=list)  # (state index, robot 1..n)
    # n robots: the pairs (i < j, 0-based) and their nominal distances; None for the thesis's pair (l apart).
    pairs: tuple[tuple[int, int], ...] | None = None
    pair_distances: tuple[float, ...] | None = None
    formation: tuple[tuple[float, float], ...] | None = None  # positions in the object's frame (for the plots)
    obstacle_track: NDArray[np.float64] | None = None  # (steps + 1, K, 3) obstacle cx, cy, r at each state
    obstacle_schedule: ObstacleSchedule | None = None
    obstacle_margin: float | None = None  # the clearance the solver keeps from each obstacle's edge [m]
    planned: NDArray[np.float64] | None = None  # (steps + 1, 3n) the planner's reference at each state
    reference_held_s: float = 0.0  # time the planner's reference stood still before the end

    @property
    def n_robots(self) -> int:
        """Number of robots."""
        return int(self.states.shape[1] // 3)

    @property
    def fleet(self) -> bool:
        """More than two robots or obstacles: the figures of issue 13 (pairs, clearance) are reported."""
        return self.pairs is not None or self.obstacle_track is not None

    initial_covariance: str = "thesis"  # a key of INITIAL_COVARIANCES

    @property
    def steps(self) -> int:
        """Number of controller steps taken."""
        return int(self.inputs.shape[0])

    def compute_errors(self) -> None:
        """Fill `errors` with the per-step errors of the thesis (§5.4) from the true states."""
        traj = self.trajectory
        x = self.states
        robots = range(self.n_robots)
        e: dict[str, NDArray[np.float64]] = {}
        if self.planned is None:
            e["traj"] = np.column_stack(
                [m.trajectory_errors(x[:, 3 * j : 3 * j + 2], traj.positions(j)) for j in robots]
            )
        else:
            ref = self.planned
            e["traj"] = np.column_stack(
                [np.hypot(x[:, 3 * j] - ref[:, 3 * j], x[:, 3 * j + 1] - ref[:, 3 * j + 1]) for j in robots]
            )
        path, angle = [], []
        for j in robots:
            d, a = m.path_errors(x[:, 3 * j : 3 * j + 2], x[:, 3 * j + 2], traj.positions(j), traj.phi[:, j])
            path.append(d)
            angle.append(a)
        e["path"] = np.column_stack(path)
        e["angle"] = np.column_stack(angle)
        if self.pairs is None:
            e["distance"] = m.distance_errors(x, self.distance)
        else:
            assert self.pair_distances is not None
            e["pairs"] = m.pair_distance_errors(x, self.pairs, self.pair_distances)
            e["distance"] = np.max(e["pairs"], axis=1)  # the worst pair at each step
        if self.obstacle_track is not None:
            e["clearance"] = clearances(x, self.obstacle_track)
        # The filter's error (what the controller saw, unless it was given the truth).
        est = self.filtered if self.filtered is not None else self.estimates
        e["estimate"] = np.column_stack(
            [np.hypot(*(est[:, 3 * j : 3 * j + 2] - x[:, 3 * j : 3 * j + 2]).T) for j in robots]
        )
        self.errors = e

    def metrics(self) -> dict[str, Any]:
        """The run's figures, with the keys of metrics.json."""
        if not self.errors:
            self.compute_errors()
        e = self.errors
        final = _goal_gaps(self.states[-1], self.trajectory.end_positions())
        status = m.status_counts(self.exit_status)
        fleet: dict[str, Any] = {}
        if self.fleet:
            fleet["robots"] = self.n_robots
            if "pairs" in e:
                assert self.pairs is not None
                worst = np.max(e["pairs"], axis=0)
                fleet["max_pair_distance_error_m"] = {
                    f"{i + 1}-{j + 1}": float(v) for (i, j), v in zip(self.pairs, worst, strict=True)
                }
            if "clearance" in e:
                fleet["min_obstacle_clearance_m"] = float(np.min(e["clearance"]))
            if self.planned is not None:
                fleet["reference_held_s"] = self.reference_held_s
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
            "estimator": self.estimator,
            "initial_covariance": self.initial_covariance,
            "truth_to_controller": self.truth_to_controller,
            "max_input_change": _max_input_change(self.inputs, 0, self.steps),
            "detections": [{"step": k, "robot": j} for k, j in self.detections],
            "false_detections": len(self.false_detections()),
            "disturbances": [self.disturbance_metrics(i) for i in range(len(self.disturbances))],
            **fleet,
        }

    def _window(self, i: int) -> tuple[int, int, int]:
        """State indices (start, end of the disturbance, start of the next one or the run's end) of disturbance i."""
        d = self.disturbances[i]
        last = self.states.shape[0]
        start = min(d.step, last - 1)
        end = min(d.step + (d.steps(self.ts) if isinstance(d, Slip) else 0), last - 1)
        following = [e.step for e in self.disturbances[i + 1 :] if e.step > d.step]
        return start, end, min([last] + following)

    def false_detections(self) -> list[tuple[int, int]]:
        """Detections not within 1 s after the start..end of a disturbance of the same robot."""
        grace = int(round(1.0 / self.ts))
        spans = [(self._window(i)[0], self._window(i)[1] + grace, d.robot) for i, d in enumerate(self.disturbances)]
        return [(k, j) for k, j in self.detections if not any(a <= k <= b and j == r for a, b, r in spans)]

    def disturbance_metrics(self, i: int) -> dict[str, Any]:
        """Figures of disturbance i, from its step to the next disturbance (or the run's end)."""
        if not self.errors:
            self.compute_errors()
        d = self.disturbances[i]
        start, end, stop = self._window(i)
        e = self.errors
        j = d.robot - 1
        out: dict[str, Any] = {
            "disturbance": d.describe(),
            "kind": d.kind,
            "robot": d.robot,
            "step": d.step,
            "max_distance_error_m": float(np.max(e["distance"][start:stop])),
            "back_in_band_s": _back_within(e["distance"][start:stop], self.delta, self.ts),
            "max_traj_error_m": [float(v) for v in np.max(e["traj"][start:stop], axis=0)],
            "traj_back_under_1cm_s": _back_within(np.max(e["traj"][start:stop], axis=1), 0.01, self.ts),
            "max_input_change": _max_input_change(self.inputs, start, stop),
            "max_abs_input": [float(v) for v in np.max(np.abs(self.inputs[start:stop]), axis=0)]
            if stop > start and start < self.steps
            else [0.0] * self.inputs.shape[1],
            "not_converged": int(sum(s != CONVERGED for s in self.exit_status[start:stop])),
        }
        first = [k for k, r in self.detections if r == d.robot and start <= k < stop]
        out["first_detection_s"] = (first[0] - start) * self.ts if first else None
        out["estimate_reflected_s"] = None
        if self.filtered is not None:
            pos, turn = d.effect()
            xs, xf = self.states[end:stop, 3 * j : 3 * j + 3], self.filtered[end:stop, 3 * j : 3 * j + 3]
            err_pos = np.hypot(xf[:, 0] - xs[:, 0], xf[:, 1] - xs[:, 1])
            err_phi = np.abs(wrap_angle(xf[:, 2] - xs[:, 2]))
            # Reflected once the disturbance's effect on the estimate has halved and stays so.
            bad = (err_pos > 0.5 * pos) | ((err_phi > 0.5 * turn) if turn > 0 else False)
            t = _back_within(bad.astype(float), 0.5, self.ts)
            out["estimate_reflected_s"] = None if t is None else t + (end - start) * self.ts
        return out


#: A figure is "back" under its limit once it stays there this long [s] (or to the end of the window).
HOLD_S = 1.0


def _back_within(values: NDArray[np.float64], limit: float, ts: float) -> float | None:
    """Time from the first sample until `values`, once above `limit`, are back under it for `HOLD_S` (or to the
    end of the window); 0 if they never went above, None if they never came back."""
    ok = np.asarray(values) <= limit
    if ok.all():
        return 0.0
    first_above = int(np.argmin(ok))
    hold = max(1, int(round(HOLD_S / ts)))
    n = ok.shape[0]
    # run[k] = how many samples from k on are within the limit in a row.
    run = np.zeros(n + 1, dtype=np.int64)
    for k in range(n - 1, -1, -1):
        run[k] = run[k + 1] + 1 if ok[k] else 0
    steps = np.arange(n)
    good = np.flatnonzero(((run[:n] >= hold) | ((run[:n] > 0) & (steps + run[:n] == n))) & (steps > first_above))
    return float(good[0] * ts) if good.size else None


def _max_input_change(inputs: NDArray[np.float64], start: int, stop: int) -> list[float]:
    """Largest |u_k - u_(k-1)| per input [v1 w1 v2 w2 ..] for k in [max(start, 1), stop)."""
    lo, hi = max(start, 1), min(stop, inputs.shape[0])
    if hi <= lo:
        return [0.0] * inputs.shape[1]
    du = np.abs(np.diff(inputs[lo - 1 : hi], axis=0))
    return [float(v) for v in np.max(du, axis=0)]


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
    disturbances: Any = (),
    estimator: str = "thesis",
    truth_to_controller: bool = False,
    obstacles: ObstacleSchedule | None = None,
    reference: str = "time",
    initial_covariance: str | None = None,
) -> RunResult:
    """Run the closed loop once along `trajectory` from its first point; see the module docstring.

    `noise_scale` multiplies the standard deviations of both sensors' noise (1 = the thesis's); the Kalman
    filter keeps the thesis's covariances, as a filter tuned once would when the sensors turn out worse.
    `obstacles` (as many as ``config.obstacles``) move by their schedule; the controller sees them each step.
    """
    cfg = config or FormationConfig()
    if controller.horizon != cfg.N:
        raise ConfigError(
            f"controller {controller.name!r}: horizon {controller.horizon}, "
            f"expected N = {cfg.N} of the formation config"
        )
    n_robots, nu = cfg.robots, cfg.nu
    two_robot_pair = n_robots == 2 and cfg.formation is None  # the thesis's pair, measured as before
    if trajectory.n_robots != n_robots:
        raise ConfigError(
            f"{trajectory.name}: got {trajectory.n_robots} robots, expected robots = {n_robots} of the formation config"
        )
    check_formation(
        trajectory, cfg.l, cfg.delta, cfg.v_max, cfg.w_max, None if two_robot_pair else cfg.formation_points
    )
    if obstacles is not None and not isinstance(obstacles, ObstacleSchedule):
        raise ConfigError(f"obstacles: got {obstacles!r}, expected an ObstacleSchedule or None")
    if (len(obstacles) if obstacles is not None else 0) != cfg.obstacles:
        raise ConfigError(
            f"obstacles: got {len(obstacles) if obstacles is not None else 0} obstacle(s) to simulate, expected "
            f"{cfg.obstacles} (FormationConfig.obstacles: the solver takes that many as parameters)"
        )
    if reference not in REFERENCES:
        raise ConfigError(f"reference: got {reference!r}, expected one of {list(REFERENCES)}")
    if reference == "planner" and obstacles is None:
        raise ConfigError("reference: got 'planner', which waits for obstacles, but the run has none")
    planner = WaitingPlanner(trajectory, cfg.obstacle_margin, cfg.Ts) if reference == "planner" else None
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
    if estimator not in ESTIMATORS:
        raise ConfigError(f"estimator: got {estimator!r}, expected one of {list(ESTIMATORS)}")
    if initial_covariance is None:
        initial_covariance = "placed" if localisation_steps == 0 else "thesis"
    if initial_covariance not in INITIAL_COVARIANCES:
        raise ConfigError(
            f"initial_covariance: got {initial_covariance!r}, expected one of {list(INITIAL_COVARIANCES)} or None"
        )
    events = as_disturbances(disturbances, robots=n_robots)
    for d in events:
        if d.step >= cap:
            raise ConfigError(f"--disturbance {d.describe()!r}: step={d.step}, expected a step < {cap} (the run's cap)")
    pushes: dict[int, list[Push]] = {d.step: [] for d in events if isinstance(d, Push)}
    for d in events:
        if isinstance(d, Push):
            pushes[d.step].append(d)
    slips = [d for d in events if isinstance(d, Slip)]
    if isinstance(noise_scale, bool) or not isinstance(noise_scale, (int, float)) or not 0 < noise_scale < 1e6:
        raise ConfigError(f"noise_scale: got {noise_scale!r}, expected a number > 0 (1 = the thesis's sensor noise)")

    rng = np.random.default_rng(seed)
    variance_scale = float(noise_scale) ** 2  # exactly 1.0 at scale 1: the thesis's matrices bit for bit
    odometry = Odometry(rng, Q_ODOM * variance_scale, noise=noise)
    camera = Photogrammetry(rng, R_PHOTO * variance_scale, noise=noise)
    x = trajectory.states()[0].copy()
    kf = (InnovationTestFilter if estimator == "robust" else KalmanFilter)(
        x.reshape(n_robots, 3), INITIAL_COVARIANCES[initial_covariance]
    )
    if noise:
        # The robots stand still at the start while the cameras localise them: zero odometry increment
        # (no noise, as nothing moved), one photogrammetry update per period.
        for _ in range(localisation_steps):
            kf.predict(np.zeros((n_robots, 3)), ds=np.zeros(n_robots))
            kf.update(camera.measure(x.reshape(n_robots, 3)))
        x_hat0 = kf.state
    else:
        x_hat0 = x.copy()
    end = trajectory.end_positions()
    box = input_bounds(cfg)
    lower, upper = np.array(box.xmin), np.array(box.xmax)

    states = [x.copy()]
    estimates = [x.copy() if truth_to_controller else x_hat0]
    filtered = [x_hat0]
    inputs: list[NDArray[np.float64]] = []
    statuses: list[str] = []
    iterations: list[int] = []
    solve_ms: list[float] = []
    step_ms: list[float] = []
    track = [obstacles.at(0.0)] if obstacles is not None else []
    u_prev = np.zeros(nu)  # the robots stand still before the first step
    planned = [trajectory.states()[0]]  # the planner's reference at each state
    held_steps = 0
    reached = False
    controller.reset()
    t_start = time.perf_counter()
    for k in range(cap):
        x_hat = estimates[-1]  # the filter's estimate (the true state without noise), as recorded
        if planner is None:
            xref, uref = trajectory.window(k, cfg.N)
        else:
            before = planner.sigma
            xref, uref = planner.window(cfg.N, track[-1])
            planned.append(planner.reference_state())
            held_steps += planner.sigma == before and before < trajectory.n_steps - 1
        extras: dict[str, Any] = {}  # only what the config's problem takes: two-robot controllers see 3 arguments
        if obstacles is not None:
            extras["obstacles"] = track[-1]
        if cfg.input_rate:
            extras["u_prev"] = u_prev
        t0 = time.perf_counter()
        u, info = controller.solve(x_hat, xref, uref, **extras)
        step_ms.append(1e3 * (time.perf_counter() - t0))
        # The motors cannot exceed their limits whatever a solver returns.
        u = np.clip(np.asarray(u, dtype=float).reshape(nu), lower, upper)
        u_prev = u
        x_next = unicycle_step(x.reshape(n_robots, 3), u.reshape(n_robots, 2), cfg.Ts).reshape(3 * n_robots)
        if obstacles is not None:
            track.append(obstacles.at((k + 1) * cfg.Ts))
        if noise:
            ds = np.abs(u[0::2]) * cfg.Ts
            dx = odometry.measure(x.reshape(n_robots, 3), x_next.reshape(n_robots, 3), ds)
            for slip in slips:
                if slip.step <= k < slip.step + slip.steps(cfg.Ts):
                    dx[slip.robot - 1] += slip.phantom_increment(x[3 * slip.robot - 1], cfg.Ts)
        for push in pushes.get(k + 1, ()):
            x_next[3 * push.robot - 3 : 3 * push.robot] += push.displacement(x_next[3 * push.robot - 1])
        if noise:
            kf.predict(dx)
            kf.update(camera.measure(x_next.reshape(n_robots, 3)))
        x = x_next
        states.append(x.copy())
        filtered.append(kf.state if noise else x.copy())
        estimates.append(x.copy() if truth_to_controller or not noise else filtered[-1])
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
        inputs=np.array(inputs).reshape(-1, nu),
        exit_status=statuses,
        iterations=np.array(iterations, dtype=np.int64),
        solve_time_ms=np.array(solve_ms),
        step_time_ms=np.array(step_ms),
        total_time_s=total,
        reached_goal=reached,
        localisation_steps=localisation_steps if noise else 0,
        estimator=estimator,
        initial_covariance=initial_covariance,
        truth_to_controller=bool(truth_to_controller or not noise),
        filtered=np.array(filtered) if noise else None,
        disturbances=events,
        noise_scale=float(noise_scale) if noise else 0.0,
        pairs=None if two_robot_pair else tuple(cfg.pairs),
        pair_distances=None if two_robot_pair else tuple(cfg.pair_distances),
        formation=None if two_robot_pair else tuple(cfg.formation_points),
        obstacle_track=np.array(track) if obstacles is not None else None,
        obstacle_schedule=obstacles,
        obstacle_margin=cfg.obstacle_margin if obstacles is not None else None,
        planned=np.array(planned[: len(states)]) if planner is not None else None,
        reference_held_s=held_steps * cfg.Ts,
    )
    if noise and isinstance(kf, InnovationTestFilter):
        # Update u >= localisation_steps corrected the state of index u - localisation_steps + 1.
        result.detections = [(max(0, u - localisation_steps + 1), j + 1) for u, j, _, _ in kf.detections]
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
    on_run: Callable[[int, RunResult], None] | None = None,
    **kwargs: Any,
) -> list[RunResult]:
    """`runs` closed-loop runs; run i uses seed ``seed + i`` (so any one run can be repeated alone).

    `on_run(i, result)` is called as each run ends (the command line's per-run lines).
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ConfigError(f"runs: got {runs!r}, expected an integer >= 1")
    results = []
    for i in range(runs):
        result = simulate(trajectory, controller, config, seed=seed + i, noise=noise, on_step=on_step, **kwargs)
        results.append(result)
        if on_run is not None:
            on_run(i, result)
    return results


def aggregate(results: list[RunResult]) -> dict[str, Any]:
    """Worst case over runs for the errors, all steps pooled for the times, sums for counts."""
    per = [r.metrics() for r in results]
    solve = np.concatenate([r.solve_time_ms for r in results])
    step = np.concatenate([r.step_time_ms for r in results])
    statuses = [s for r in results for s in r.exit_status]
    counts = m.status_counts(statuses)
    iters = np.concatenate([r.iterations for r in results])
    robots = range(results[0].n_robots)
    fleet: dict[str, Any] = {}
    if results[0].fleet:
        fleet["robots"] = results[0].n_robots
        if "max_pair_distance_error_m" in per[0]:
            fleet["max_pair_distance_error_m"] = {
                k: max(p["max_pair_distance_error_m"][k] for p in per) for k in per[0]["max_pair_distance_error_m"]
            }
        if "min_obstacle_clearance_m" in per[0]:
            fleet["min_obstacle_clearance_m"] = min(p["min_obstacle_clearance_m"] for p in per)
        if "reference_held_s" in per[0]:
            fleet["reference_held_s"] = max(p["reference_held_s"] for p in per)
    return {
        "runs": len(results),
        "reached_goal": all(p["reached_goal"] for p in per),
        "max_distance_error_m": max(p["max_distance_error_m"] for p in per),
        "max_traj_error_m": [max(p["max_traj_error_m"][j] for p in per) for j in robots],
        "max_path_error_m": [max(p["max_path_error_m"][j] for p in per) for j in robots],
        "max_angle_error_rad": [max(p["max_angle_error_rad"][j] for p in per) for j in robots],
        "final_goal_error_m": [max(p["final_goal_error_m"][j] for p in per) for j in robots],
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
        "max_input_change": [max(p["max_input_change"][j] for p in per) for j in range(2 * len(robots))],
        "detections": int(sum(len(p["detections"]) for p in per)),
        "false_detections": int(sum(p["false_detections"] for p in per)),
        "disturbances": [
            _worst_disturbance([p["disturbances"][i] for p in per]) for i in range(len(per[0]["disturbances"]))
        ],
        **fleet,
    }


def _worst_disturbance(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Worst case over runs of one disturbance's figures (a time is None if any run did not get back)."""

    def worst_time(key: str) -> float | None:
        times = [r[key] for r in runs]
        return None if any(t is None for t in times) else max(times)

    first = runs[0]
    return {
        "disturbance": first["disturbance"],
        "kind": first["kind"],
        "robot": first["robot"],
        "step": first["step"],
        "max_distance_error_m": max(r["max_distance_error_m"] for r in runs),
        "back_in_band_s": worst_time("back_in_band_s"),
        "max_traj_error_m": [
            max(r["max_traj_error_m"][j] for r in runs) for j in range(len(first["max_traj_error_m"]))
        ],
        "traj_back_under_1cm_s": worst_time("traj_back_under_1cm_s"),
        "max_input_change": [
            max(r["max_input_change"][j] for r in runs) for j in range(len(first["max_input_change"]))
        ],
        "max_abs_input": [max(r["max_abs_input"][j] for r in runs) for j in range(len(first["max_abs_input"]))],
        "not_converged": int(sum(r["not_converged"] for r in runs)),
        "first_detection_s": worst_time("first_detection_s"),
        "estimate_reflected_s": worst_time("estimate_reflected_s"),
    }
