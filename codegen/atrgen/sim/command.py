"""`atrgen sim`: the closed-loop simulation from the command line (registered on the `atrgen` group)."""

from __future__ import annotations

import contextlib
import re
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterator

import click

from atrgen.errors import ConfigError

__all__ = ["sim_command", "parse_server", "DEFAULT_CRATE"]

#: Where `atrgen build` puts the default solver (relative to the working directory, like `atrgen build`).
DEFAULT_CRATE = Path("generated") / "atr_formation"


def parse_server(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ConfigError naming the value otherwise."""
    match = re.fullmatch(r"\[?([^\[\]]+?)\]?:(\d{1,5})", text.strip())
    if not match or not 1 <= int(match.group(2)) <= 65535:
        raise ConfigError(f"--server: got {text!r}, expected HOST:PORT with a port in 1..65535, e.g. 127.0.0.1:8333")
    return match.group(1), int(match.group(2))


def _build_default_solver(ctx: click.Context, config_path: Path | None, python: bool = False) -> Path:
    """Exactly what `atrgen build [--config] [--python]` does, so an up-to-date crate is not rebuilt; the crate
    directory."""
    from atrgen.cli import build_command

    ctx.invoke(
        build_command,
        problem=None,
        config_path=config_path,
        name=None,
        out_dir=None,
        debug=False,
        no_build=False,
        vendor=False,
        target=None,
        python=python,
    )
    return DEFAULT_CRATE


@contextlib.contextmanager
def _tcp_controller(ctx: click.Context, server: str | None, config_path: Path | None, cfg: Any) -> Iterator[Any]:
    """A TcpController on --server, or on the default solver built (if needed) and started here."""
    from atrgen.client import SolverClient, SolverServer
    from atrgen.sim.controllers import TcpController

    if server is not None:
        host, port = parse_server(server)
        with SolverClient(host, port, timeout=10.0) as client:
            yield TcpController(client, cfg)
        return
    crate = _build_default_solver(ctx, config_path)
    with SolverServer(crate) as srv, srv.client(timeout=10.0) as client:
        yield TcpController(client, cfg)


@contextlib.contextmanager
def _inprocess_controller(ctx: click.Context, config_path: Path | None, cfg: Any) -> Iterator[Any]:
    """An InProcessController on the default solver's Python extension, built (if needed) here."""
    from atrgen.inprocess import load_solver
    from atrgen.sim.controllers import InProcessController

    crate = _build_default_solver(ctx, config_path, python=True)
    yield InProcessController(load_solver(crate), cfg)


def _parallel_runs(name: str, specs: list[Any], jobs: int, quiet: bool, label: str) -> list[Any]:
    """The runs of `specs` in `jobs` worker processes (each with its own solver), in seed order."""
    from atrgen.sim.parallel import run_specs

    results: list[Any] = [None] * len(specs)
    with click.progressbar(
        length=len(specs), label=f"{label}, {name}, {len(specs)} runs on {jobs} workers", file=_bar_file(quiet)
    ) as bar:
        for i, result in run_specs(specs, jobs=jobs, full_results=True):
            results[i] = result
            bar.update(1)
    return results


def _bar_file(quiet: bool) -> Any:
    """Where progress bars go: stderr, or nowhere under --quiet."""
    import io

    return io.StringIO() if quiet else sys.stderr


def _check_out_dir(path: Path) -> None:
    """Create `path` and make sure a file can be written in it (ConfigError naming --out otherwise)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as err:
        reason = err.strerror or str(err)
        raise ConfigError(f"--out: cannot write in {str(path)!r} ({reason}), expected a writable directory") from None


@click.command("sim")
@click.option(
    "--case",
    "case",
    default="2",
    show_default=True,
    metavar="1|2|FILE",
    help="Thesis case 1 (straight line, 1000 steps), 2 (S-curve, 3200 steps), or a trajectory "
    ".csv/.json file (columns X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2, one row per Ts).",
)
@click.option(
    "--controller",
    "controllers",
    type=click.Choice(["tcp", "inprocess", "ipopt"]),
    multiple=True,
    help="tcp: the generated PANOC solver over TCP [default]; inprocess: the same solver as a Python "
    "extension in this process (built with `atrgen build --python` if needed); ipopt: CasADi/IPOPT with hard "
    "distance constraints. Repeat to compare them in one table (each then writes OUT/NAME/).",
)
@click.option(
    "--server",
    metavar="HOST:PORT",
    help="A running solver server; without it the default solver is built (if out of date) and started.",
)
@click.option(
    "--config",
    "config_path",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="Formation TOML (N, Ts, weights, l, delta, ...), the same file given to `atrgen build`.",
)
@click.option(
    "--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Noise seed; run i uses seed + i."
)
@click.option("--runs", default=1, show_default=True, type=click.IntRange(min=1), help="Number of runs.")
@click.option("--no-noise", is_flag=True, help="No sensor noise: the controller sees the true state.")
@click.option(
    "--noise-scale",
    default=1.0,
    show_default=True,
    type=click.FloatRange(min=0, min_open=True),
    help="Multiplies the sensors' noise standard deviations (1 = the thesis's); the Kalman filter keeps its tuning.",
)
@click.option(
    "--jobs",
    type=click.IntRange(min=1),
    help="Worker processes for the runs, each with its own solver server [default: the number of cores].",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@click.option(
    "--localise-steps",
    "localisation_steps",
    default=100,
    show_default=True,
    type=click.IntRange(min=0),
    help="Camera frames the Kalman filter takes of the standing robots before they start; "
    "0 starts at once as in the thesis (the first solves are then often infeasible).",
)
@click.option(
    "--disturbance",
    "disturbance_specs",
    multiple=True,
    metavar="SPEC",
    help="Repeatable. push:robot=1|2,size=M,dir=DEG,step=K moves the robot M metres (DEG in its frame: 0 ahead, "
    "90 left, -90 right) before step K, unseen by the odometry; slip:robot=1|2,wheel=left|right|both,size=M,"
    "duration=S,step=K[,b=0.3] makes the wheel's encoder count M metres the robot never drove, over S seconds.",
)
@click.option(
    "--estimator",
    type=click.Choice(["thesis", "robust"]),
    default="thesis",
    show_default=True,
    help="thesis: one linear Kalman filter per robot (the reference); robust: the same with a windowed "
    "chi-square (GLR) test on the camera residuals that re-estimates a pose jump (push, slip).",
)
@click.option(
    "--truth-to-controller",
    is_flag=True,
    help="Give the controller the true state (sensors and filter still run and are reported).",
)
@click.option(
    "--solve-penalty",
    "solve_penalty",
    type=click.FloatRange(min=0.0, min_open=True),
    default=None,
    metavar="C",
    help="tcp, inprocess: start every solve's penalty at C (a `initial_penalty` request field) instead of the previous "
    "solve's final penalty, which the server carries over and which ratchets up while the band cannot be met.",
)
@click.option(
    "--out",
    "out_dir",
    default=Path("out") / "sim",
    show_default=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Directory for metrics.json and the PNGs.",
)
@click.pass_context
def sim_command(
    ctx: click.Context,
    case: str,
    controllers: tuple[str, ...],
    server: str | None,
    config_path: Path | None,
    seed: int,
    runs: int,
    no_noise: bool,
    noise_scale: float,
    jobs: int | None,
    quiet: bool,
    localisation_steps: int,
    disturbance_specs: tuple[str, ...],
    estimator: str,
    truth_to_controller: bool,
    solve_penalty: float | None,
    out_dir: Path,
) -> None:
    """Simulate both robots in closed loop and compare with the thesis.

    Each step: Kalman estimate -> controller -> exact motion of the robots -> odometry and camera noise
    (thesis covariances) -> Kalman filter. A run ends when both robots are within 1 cm of the end of their
    trajectories. Prints the thesis-style table, writes OUT/metrics.json and the plots.

    \b
    Examples:
      atrgen sim --case 2 --out out/demo            # builds and starts the default solver
      atrgen sim --case 1 --controller tcp --controller ipopt
      atrgen sim --case 2 --controller inprocess   # no TCP: the solver runs in this process
      atrgen sim --case my_path.csv --server 127.0.0.1:8333 --runs 20 --seed 1
      atrgen sim --case 2 --disturbance push:robot=2,size=0.01,dir=-90,step=400 --estimator robust
      atrgen sim --case 2 --runs 100 --jobs 2 --noise-scale 2   # also writes OUT/runs.csv
    """
    from atrgen.formation import FormationConfig
    from atrgen.sim.disturbances import as_disturbances
    from atrgen.sim.parallel import RunSpec, SolverSource, default_jobs
    from atrgen.sim.plots import write_plots
    from atrgen.sim.report import format_table, metrics_document, write_metrics
    from atrgen.sim.runner import aggregate
    from atrgen.sim.table import write_csv
    from atrgen.sim.trajectories import check_formation, load_trajectory, thesis_case

    cfg = FormationConfig.from_toml(config_path) if config_path else FormationConfig()
    controllers = controllers or ("tcp",)
    if len(set(controllers)) != len(controllers):
        raise ConfigError(f"--controller: got {list(controllers)}, expected each controller at most once")
    if server is not None and "tcp" not in controllers:
        raise ConfigError("--server: given, but no --controller tcp would use it")
    case_number = int(case) if case.strip() in ("1", "2") else None
    if case_number is None and case.strip().isdigit() and not Path(case).exists():
        raise ConfigError(f"--case: got {case!r}, expected 1, 2 or a .csv/.json trajectory file")
    traj = thesis_case(case_number, cfg.Ts, cfg.l) if case_number else load_trajectory(Path(case), ts=cfg.Ts)
    check_formation(traj, cfg.l, cfg.delta, cfg.v_max, cfg.w_max)
    noise = not no_noise
    disturbances = as_disturbances(disturbance_specs)
    for d in disturbances:
        if d.step >= traj.n_steps:
            raise ConfigError(
                f"--disturbance {d.describe()!r}: step={d.step}, expected a step < {traj.n_steps} (the trajectory's length)"
            )
    # The simulate() keywords of every run, serial or parallel (a new run option is added here once).
    sim_options = {
        "localisation_steps": localisation_steps,
        "noise_scale": noise_scale,
        "disturbances": tuple(disturbance_specs),
        "estimator": estimator,
        "truth_to_controller": truth_to_controller,
    }
    jobs = min(jobs or default_jobs(), runs)
    # Before the runs, so a bad --out costs no simulation time.
    for name in controllers:
        _check_out_dir(out_dir if len(controllers) == 1 else out_dir / name)

    columns = []
    for name in controllers:
        label = f"case {case_number} ({traj.name})" if case_number else traj.name
        if jobs > 1:
            source = None
            if name == "tcp":
                crate = None if server is not None else _build_default_solver(ctx, config_path)
                source = SolverSource(server=parse_server(server)) if server else SolverSource.for_crate(crate)
            elif name == "inprocess":  # each worker loads the extension itself
                source = SolverSource.for_crate(_build_default_solver(ctx, config_path, python=True))
            specs = [
                RunSpec(
                    case=str(case_number) if case_number else str(Path(case).resolve()),
                    seed=seed + i,
                    controller=name,
                    config=cfg,
                    noise=noise,
                    sim_options=tuple(sim_options.items()),
                    solver=source,
                    initial_penalty=solve_penalty if name in ("tcp", "inprocess") else None,
                )
                for i in range(runs)
            ]
            results = _parallel_runs(name, specs, jobs, quiet, label)
        else:
            results = _serial_runs(
                ctx, name, server, config_path, cfg, traj, label, seed, runs, noise, quiet, sim_options, solve_penalty
            )
        target = out_dir if len(controllers) == 1 else out_dir / name
        meta = {
            "case": case_number if case_number else str(case),
            "controller": name,
            "seed": seed,
            "noise": noise,
            "noise_scale": noise_scale if noise else 0.0,
            "localisation_steps": localisation_steps if noise else 0,
            "estimator": estimator,
            "truth_to_controller": truth_to_controller or not noise,
            "solve_penalty": solve_penalty,
            "formation": {k: v for k, v in cfg.to_dict().items() if k != "solver"},
        }
        doc = metrics_document(results, meta)
        write_metrics(target / "metrics.json", doc)
        write_csv(target / "runs.csv", doc["per_run"], first=("seed",))
        pngs = write_plots(results, target)
        columns.append((f"atrgen {name}", aggregate(results)))
        click.echo(f"{name}: wrote {target / 'metrics.json'}, runs.csv and {len(pngs)} plots in {target}", err=True)
    start = f"{localisation_steps} localisation frames" if noise else "true state to the controller"
    if noise:
        start += ", true state to the controller" if truth_to_controller else f", {estimator} estimator"
    click.echo(
        f"\n{traj.name}, {'with' if noise else 'without'} noise ({start}), seed {seed}, {runs} run(s)"
        f"{' (worst over runs)' if runs > 1 else ''}:"
    )
    click.echo(format_table(columns, case_number))
    failed = [label for label, agg in columns if not agg["reached_goal"]]
    if failed:
        raise click.ClickException(f"{', '.join(failed)}: did not reach the goal within the step cap")


def _serial_runs(
    ctx: click.Context,
    name: str,
    server: str | None,
    config_path: Path | None,
    cfg: Any,
    traj: Any,
    label: str,
    seed: int,
    runs: int,
    noise: bool,
    quiet: bool,
    sim_options: dict[str, Any],
    solve_penalty: float | None,
) -> list[Any]:
    """The runs one after another in this process, with a progress bar over their steps."""
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.runner import simulate_runs

    with contextlib.ExitStack() as stack:
        if name == "tcp":
            controller = stack.enter_context(_tcp_controller(ctx, server, config_path, cfg))
            controller.initial_penalty = solve_penalty
        elif name == "inprocess":
            controller = stack.enter_context(_inprocess_controller(ctx, config_path, cfg))
            controller.initial_penalty = solve_penalty
        else:
            controller = IpoptController(cfg)
        with click.progressbar(
            length=runs * traj.n_steps, label=f"{label}, {name}, {runs} run(s)", file=_bar_file(quiet), show_eta=True
        ) as bar:
            seen = {"in_run": 0}  # steps of the current run already on the bar

            def on_step(k: int) -> None:
                if k == 0 and seen["in_run"]:  # a new run: the previous one's share is complete
                    bar.update(traj.n_steps - seen["in_run"])
                    seen["in_run"] = 0
                if seen["in_run"] < traj.n_steps:
                    bar.update(1)
                    seen["in_run"] += 1

            results = simulate_runs(
                traj, controller, cfg, seed=seed, runs=runs, noise=noise, on_step=on_step, **sim_options
            )
            bar.update(traj.n_steps - seen["in_run"])
    return results
