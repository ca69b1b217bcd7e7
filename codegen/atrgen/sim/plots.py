"""PNG figures of a run, in the style of the thesis's Figures 6.21-6.30 (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on servers and in CI

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from atrgen.sim.runner import RunResult  # noqa: E402

__all__ = [
    "plot_paths",
    "plot_fleet",
    "error_figures",
    "plot_errors",
    "plot_solve_times",
    "plot_disturbance",
    "write_plots",
]

_ROBOT_COLOURS = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:grey")
_REF_COLOURS = ("navy", "goldenrod", "indigo", "saddlebrown", "mediumvioletred", "darkolivegreen", "teal", "black")


def _run_title(result: RunResult) -> str:
    """`S-curve: tcp, noise, seed 0`: which run a figure shows."""
    noise = "noise" if result.noise else "no noise"
    return f"{result.trajectory.name}: {result.controller}, {noise}, seed {result.seed}"


def plot_paths(result: RunResult, path: Path, n_snapshots: int = 7) -> Path:
    """Both robots' paths with their references on top, and circles of radius l around robot 1.

    The band l ± delta (± 5 mm at metres of path) would be two indistinguishable circles here, so one
    circle at l is drawn and the band itself is in error_distance.png. n robots and obstacles: `plot_fleet`.
    """
    if result.fleet:
        return plot_fleet(result, path)
    traj = result.trajectory
    x = result.states
    fig, ax = plt.subplots(figsize=(8, 7))
    for j in (0, 1):
        ax.plot(
            x[:, 3 * j], x[:, 3 * j + 1], "-", color=_ROBOT_COLOURS[j], lw=2.5, alpha=0.6, zorder=2, label=f"ATR{j + 1}"
        )
    # The references last and thin, so the paths that follow them closely do not hide them.
    for j in (0, 1):
        ax.plot(traj.X[:, j], traj.Y[:, j], "--", color=_REF_COLOURS[j], lw=1.0, zorder=4, label=f"reference T{j + 1}")
    theta = np.linspace(0.0, 2.0 * np.pi, 200)
    snaps = np.unique(np.linspace(0, x.shape[0] - 1, n_snapshots).astype(int))
    for n, k in enumerate(snaps):
        ax.plot(
            x[k, 0] + result.distance * np.cos(theta),
            x[k, 1] + result.distance * np.sin(theta),
            ":",
            color="grey",
            lw=0.8,
            zorder=1,
            label=f"distance l = {result.distance} m from ATR1 (± {1e3 * result.delta:g} mm: error_distance.png)"
            if n == 0
            else None,
        )
        for j in (0, 1):
            ax.plot(*_triangle(x[k, 3 * j : 3 * j + 3], 0.06), color=_ROBOT_COLOURS[j], lw=1.0, zorder=3)
            r = min(k, traj.n_steps - 1)
            ax.plot(
                traj.X[r, j],
                traj.Y[r, j],
                "o",
                color="tab:green",
                ms=3,
                zorder=5,
                label="trajectory point" if n == 0 and j == 0 else None,
            )
    _finish_plan(ax, result, legend_fontsize=8)
    return _save(fig, path)


def plot_fleet(result: RunResult, path: Path, interval_s: float = 2.0) -> Path:
    """All robots' paths and references, the object's outline (the polygon through the robots) every
    `interval_s` seconds, and each obstacle at those moments, shaded darker while it stands in one place."""
    traj = result.trajectory
    x = result.states
    n = result.n_robots
    fig, ax = plt.subplots(figsize=(9, 7))
    for j in range(n):
        ax.plot(
            x[:, 3 * j], x[:, 3 * j + 1], "-", color=_ROBOT_COLOURS[j], lw=2.0, alpha=0.6, zorder=2, label=f"ATR{j + 1}"
        )
    for j in range(n):
        ax.plot(traj.X[:, j], traj.Y[:, j], "--", color=_REF_COLOURS[j], lw=0.8, zorder=4, label=f"reference T{j + 1}")
    every = max(1, int(round(interval_s / result.ts)))
    snaps = list(range(0, x.shape[0], every)) + [x.shape[0] - 1]
    theta = np.linspace(0.0, 2.0 * np.pi, 100)
    for count, k in enumerate(snaps):
        corners = x[k].reshape(n, 3)[:, :2]
        outline = np.vstack([corners, corners[:1]])
        ax.fill(outline[:, 0], outline[:, 1], color="grey", alpha=0.15, zorder=1)
        ax.plot(
            outline[:, 0],
            outline[:, 1],
            "-",
            color="dimgrey",
            lw=0.8,
            zorder=3,
            label=f"object outline every {interval_s:g} s" if count == 0 else None,
        )
        for j in range(n):
            ax.plot(*_triangle(x[k, 3 * j : 3 * j + 3], 0.06), color=_ROBOT_COLOURS[j], lw=1.0, zorder=3)
        if result.obstacle_track is not None:
            for i, (cx, cy, r) in enumerate(result.obstacle_track[k]):
                ax.plot(
                    cx + r * np.cos(theta),
                    cy + r * np.sin(theta),
                    "-",
                    color="tab:red",
                    lw=0.7,
                    alpha=0.5,
                    zorder=3,
                    label="obstacle at the outline's time" if count == 0 and i == 0 else None,
                )
                ax.annotate(f"{k * result.ts:.0f} s", (cx, cy), fontsize=6, color="tab:red", ha="center", va="center")
    if result.obstacle_schedule is not None:
        for i, person in enumerate(result.obstacle_schedule.obstacles):
            cx, cy = person.stand
            ax.fill(
                cx + person.radius * np.cos(theta),
                cy + person.radius * np.sin(theta),
                color="tab:red",
                alpha=0.25,
                zorder=1,
                label=f"standing {person.stand_s:g} s from {person.arrive_s:g} s" if i == 0 else None,
            )
            track = result.obstacle_track
            if track is not None:
                ax.plot(track[:, i, 0], track[:, i, 1], ":", color="tab:red", lw=0.8, zorder=1)
    _finish_plan(ax, result, legend_fontsize=7)
    return _save(fig, path)


def _finish_plan(ax: Axes, result: RunResult, legend_fontsize: float) -> None:
    """The plan view's axes: equal scale in metres, the run's title, a light grid and the legend."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [m]")
    ax.set_title(_run_title(result))
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=legend_fontsize)


def _triangle(pose: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """A closed triangle pointing along the robot's heading."""
    X, Y, phi = pose
    pts = np.array([[size, 0.0], [-0.5 * size, 0.4 * size], [-0.5 * size, -0.4 * size], [size, 0.0]])
    c, s = np.cos(phi), np.sin(phi)
    return X + c * pts[:, 0] - s * pts[:, 1], Y + s * pts[:, 0] + c * pts[:, 1]


def error_figures(result: RunResult) -> dict[str, Figure]:
    """The error-versus-time figures by file name: trajectory point, distance (with the band δ), path angle, path
    (lengths in mm) and, with obstacles, the clearance (with the required clearance, `obstacle_margin`). The
    caller saves and closes them (`plot_errors`)."""
    e = result.errors
    t = np.arange(result.states.shape[0]) * result.ts
    distance = e["pairs"] if "pairs" in e else e["distance"][:, None]
    band = (1e3 * result.delta, f"δ = {1e3 * result.delta:g} mm")
    specs = [
        ("error_trajectory.png", "error from the trajectory point", "[mm]", 1e3 * e["traj"], None),
        ("error_distance.png", "distance error |d - l|", "[mm]", 1e3 * distance, band),
        ("error_angle.png", "angle error from the reference path", "[rad]", e["angle"], None),
        ("error_path.png", "error from the reference path", "[mm]", 1e3 * e["path"], None),
    ]
    if "clearance" in e:
        # The clearance is measured from the obstacle's edge, so the solver's r + margin from the centre is the
        # margin here: the curve stays above this line while the clearance is held.
        margin = result.obstacle_margin
        required = None if margin is None else (margin, f"required: obstacle_margin = {margin:g} m")
        specs.append(("clearance.png", "clearance from the obstacle's edge", "[m]", e["clearance"][:, None], required))
    figures = {}
    for name, what, unit, data, limit in specs:
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for j in range(data.shape[1]):
            ax.plot(t, data[:, j], lw=0.8, color=_ROBOT_COLOURS[j], label=_series_label(result, name, j, data.shape[1]))
        if limit is not None:
            ax.axhline(limit[0], color="red", ls="--", lw=0.8, label=limit[1])
        ax.set_title(f"{what}; {_run_title(result)}", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{what} {unit}", fontsize=8)
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8)
        figures[name] = fig
    return figures


def plot_errors(result: RunResult, out_dir: Path) -> list[Path]:
    """`error_figures` written into `out_dir`."""
    return [_save(fig, out_dir / name) for name, fig in error_figures(result).items()]


def _series_label(result: RunResult, name: str, j: int, columns: int) -> str:
    """Legend of column j of an error plot: a robot, a pair of robots, or the one series."""
    if name == "error_distance.png" and result.pairs is not None:
        a, b = result.pairs[j]
        return f"|d{a + 1}{b + 1} - l{a + 1}{b + 1}|"
    if columns == 1:
        return "min over robots" if name == "clearance.png" else "|d - l|"
    return f"ATR{j + 1}"


def plot_solve_times(results: list[RunResult], path: Path) -> Path:
    """Histogram of the solver's time per step, and the controller round trip, over all runs."""
    solve = np.concatenate([r.solve_time_ms for r in results])
    step = np.concatenate([r.step_time_ms for r in results])
    fig, ax = plt.subplots(figsize=(7, 4))
    finite = solve[np.isfinite(solve)]
    bins = _time_bins(finite, step).tolist()
    ax.hist(finite, bins=bins, alpha=0.7, label="solver time")
    ax.hist(step, bins=bins, alpha=0.5, label="controller call (round trip)")
    # The solver takes tens of microseconds and a round trip a fraction of a millisecond, with rare
    # millisecond outliers: only a log axis shows all three.
    ax.set_xscale("log")
    ax.set_xlabel("time per step [ms] (log scale)")
    ax.set_ylabel("steps")
    ax.set_title(f"{results[0].controller}: {step.size} steps, max round trip {step.max():.3g} ms")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _time_bins(*samples: np.ndarray) -> np.ndarray:
    """60 log-spaced bins covering every positive finite time in `samples` (1 us .. 1 ms without data)."""
    values = np.concatenate([x[np.isfinite(x) & (x > 0)] for x in samples])
    lo, hi = (values.min(), values.max()) if values.size else (1e-3, 1.0)
    if hi <= lo:
        lo, hi = lo / 2, hi * 2
    return np.geomspace(lo / 1.05, hi * 1.05, 61)


def plot_disturbance(result: RunResult, index: int, path: Path, before_s: float = 0.5, after_s: float = 3.0) -> Path:
    """Distance error, speeds and turning rates from `before_s` before disturbance `index` to `after_s` after it."""
    d = result.disturbances[index]
    n_states = result.states.shape[0]
    lo = max(0, d.step - int(round(before_s / result.ts)))
    hi = min(n_states, d.step + int(round(after_s / result.ts)) + 1)
    t = (np.arange(lo, hi) - d.step) * result.ts
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    worst = "|d - l|" if result.pairs is None else "|d - l| (worst pair)"
    axes[0].plot(t, 1e3 * result.errors["distance"][lo:hi], lw=0.9, color="k", label=worst)
    axes[0].axhline(1e3 * result.delta, color="red", ls="--", lw=0.8, label=f"δ = {result.delta} m")
    axes[0].set_ylabel("distance error [mm]")
    k_hi = min(hi, result.steps)
    tu = (np.arange(lo, k_hi) - d.step) * result.ts
    for j in range(result.n_robots):
        axes[1].step(
            tu, result.inputs[lo:k_hi, 2 * j], where="post", lw=0.9, color=_ROBOT_COLOURS[j], label=f"v{j + 1}"
        )
        axes[2].step(
            tu, result.inputs[lo:k_hi, 2 * j + 1], where="post", lw=0.9, color=_ROBOT_COLOURS[j], label=f"ω{j + 1}"
        )
    axes[1].set_ylabel("v [m/s]")
    axes[2].set_ylabel("ω [rad/s]")
    detected = [(k - d.step) * result.ts for k, r in result.detections if lo <= k < hi]
    for ax in axes:
        ax.axvline(0.0, color="grey", lw=0.8)
        for td in detected:
            ax.axvline(td, color="tab:green", lw=0.6, ls=":")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[2].set_xlabel("time after the disturbance [s] (green dotted: estimator detections)")
    who = "true state" if result.truth_to_controller else f"{result.estimator} estimator"
    axes[0].set_title(f"{d.describe()} — {result.controller}, {who}, seed {result.seed}", fontsize=9)
    return _save(fig, path)


def write_plots(results: list[RunResult], out_dir: Path) -> list[Path]:
    """All PNGs of a batch (paths and errors of the first run, times of all runs) into `out_dir`."""
    out_dir.mkdir(parents=True, exist_ok=True)
    first = results[0]
    files = [plot_paths(first, out_dir / "paths.png")]
    files += plot_errors(first, out_dir)
    files.append(plot_solve_times(results, out_dir / "solve_time_hist.png"))
    for i in range(len(first.disturbances)):
        files.append(plot_disturbance(first, i, out_dir / f"disturbance_{i + 1}.png"))
    return files


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
