"""`atrgen sim`: the closed-loop simulation from the command line (registered on the `atrgen` group)."""

from __future__ import annotations

import contextlib
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from atrgen.cli_options import out_dir_option
from atrgen.console import Console, quiet_option
from atrgen.errors import ConfigError
from atrgen.problems import DEFAULT_PROBLEM, formation_spec, read_config

if TYPE_CHECKING:  # imported where used: `atrgen --help` does not load CasADi
    from atrgen.client import SolverClient
    from atrgen.formation import FormationConfig
    from atrgen.sim.controllers import Controller
    from atrgen.sim.runner import RunResult

__all__ = ["sim_command", "parse_server", "DEFAULT_CRATE"]

#: Where `atrgen build` puts the default solver (relative to the working directory, like `atrgen build`).
DEFAULT_CRATE = Path("generated") / DEFAULT_PROBLEM


def parse_server(text: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); ConfigError naming the value otherwise."""
    match = re.fullmatch(r"\[?([^\[\]]+?)\]?:(\d{1,5})", text.strip())
    if not match or not 1 <= int(match.group(2)) <= 65535:
        raise ConfigError(f"--server: got {text!r}, expected HOST:PORT with a port in 1..65535, e.g. 127.0.0.1:8333")
    return match.group(1), int(match.group(2))


def _crate_config(crate_dir: Path) -> FormationConfig | None:
    """The formation an existing crate was built for (its atrgen.json), or None when there is no such crate."""
    from atrgen.formation import FormationConfig
    from atrgen.render import read_manifest

    manifest = read_manifest(crate_dir)
    problem = manifest.get("problem") if manifest else None
    formation = problem.get("formation") if isinstance(problem, dict) else None
    if manifest is None or not isinstance(formation, dict):
        return None
    try:
        return FormationConfig.from_dict({**formation, "solver": manifest.get("solver_settings", {})})
    except ConfigError:
        return None  # written by another atrgen version: rebuilt from the defaults below


def _differences(built: dict[str, Any], default: dict[str, Any], prefix: str = "") -> list[str]:
    """`key = value` for every setting of `built` that is not the default's (a [solver] one as solver.key)."""
    out = []
    for key, value in built.items():
        other = default.get(key)
        if isinstance(value, dict) and isinstance(other, dict):
            out += _differences(value, other, f"{prefix}{key}.")
        elif value != other:
            shown = str(value).lower() if isinstance(value, bool) else value
            out.append(f"{prefix}{key} = {shown}")
    return out


def _formation_config(config_path: Path | None, uses_default_crate: bool, console: Console) -> FormationConfig:
    """--config if given; else, when the default crate is used, the configuration it was built with."""
    from atrgen.formation import FormationConfig

    if config_path is not None:
        return FormationConfig.from_dict(read_config(config_path))
    if uses_default_crate:
        built = _crate_config(DEFAULT_CRATE)
        if built is not None:
            changed = _differences(built.to_dict(), FormationConfig().to_dict())
            if changed:
                console.echo(
                    f"using {DEFAULT_CRATE} as built ({', '.join(changed)}, from its atrgen.json); "
                    f"pass --config to simulate another configuration"
                )
            return built
    return FormationConfig()


def _check_server_dimensions(client: SolverClient, server: str, cfg: FormationConfig) -> None:
    """A server solving another problem size than `cfg` fails on every step: say so before the first one."""
    from atrgen.formation import NU, NX

    expected = client.expected_parameter_length()
    if expected is not None and expected != cfg.n_parameters:
        horizon, rest = divmod(expected - 2 * NX, NX + NU)  # n_p = 6 + 6 (N + 1) + 4 N
        hint = f" (a two-robot solver with N = {horizon})" if rest == 0 and horizon > 0 else ""
        raise ConfigError(
            f"--server: {server} expects {expected} parameters{hint}, but this simulation sends "
            f"{cfg.n_parameters} (N = {cfg.N}); pass --config with the file the server was built from"
        )


def build_default_solver(
    cfg: FormationConfig,
    console: Console,
    out_dir: Path = DEFAULT_CRATE,
    python: bool = False,
    name: str | None = None,
) -> Path:
    """What `atrgen build [--config] [--python] [--name]` does for `cfg`: the crate in `out_dir`, rebuilt only
    when out of date."""
    from atrgen.build import build_spec
    from atrgen.settings import BuildSettings

    spec = formation_spec(cfg)
    build_spec(
        spec,
        BuildSettings(name=name or spec.default_name, out_dir=out_dir),
        echo=console.echo,
        progress=console.progress,
        python=python,
    )
    return out_dir


@contextlib.contextmanager
def _tcp_controller(
    server: str | None,
    cfg: FormationConfig,
    console: Console,
    initial_penalty: float | None = None,
    crate: tuple[Path, str | None] = (DEFAULT_CRATE, None),
) -> Iterator[Controller]:
    """A TcpController on --server, or on the default solver built (if needed) for `cfg` and started here."""
    from atrgen.client import SolverClient, SolverServer
    from atrgen.sim.controllers import TcpController

    if server is not None:
        host, port = parse_server(server)
        with SolverClient(host, port, timeout=10.0) as client:
            _check_server_dimensions(client, server, cfg)
            yield TcpController(client, cfg, initial_penalty)
        return
    built = build_default_solver(cfg, console, crate[0], name=crate[1])
    with SolverServer(built) as srv, srv.client(timeout=10.0) as client:
        yield TcpController(client, cfg, initial_penalty)


@contextlib.contextmanager
def _inprocess_controller(
    cfg: FormationConfig,
    console: Console,
    initial_penalty: float | None,
    crate: tuple[Path, str | None] = (DEFAULT_CRATE, None),
) -> Iterator[Controller]:
    """An InProcessController on the default solver's Python extension, built (if needed) here."""
    from atrgen.inprocess import load_solver
    from atrgen.sim.controllers import InProcessController

    built = build_default_solver(cfg, console, crate[0], python=True, name=crate[1])
    yield InProcessController(load_solver(built), cfg, initial_penalty)


class _RunProgress:
    """The step of the current run as a progress line, and one status line per finished run."""

    def __init__(self, console: Console, label: str, runs: int, n_steps: int, seed: int) -> None:
        self.console, self.label, self.runs, self.n_steps, self.seed = console, label, runs, n_steps, seed
        self.run = 0
        self.done = 0

    def on_step(self, k: int) -> None:
        """Called before each controller step `k` of the current run (serial runs)."""
        if k % 20 == 0:
            self.console.progress(f"{self.label}: run {self.run + 1}/{self.runs}, step {k}/{self.n_steps}")

    def on_run(self, i: int, result: RunResult) -> None:
        """Called when run `i` has ended (in any order when the runs are parallel)."""
        self.run = i + 1
        self.done += 1
        metrics = result.metrics()
        goal = "" if result.reached_goal else ", goal NOT reached"
        self.console.echo(
            f"{self.label}: run {i + 1}/{self.runs} (seed {self.seed + i}, {self.done} done): {result.steps} steps, "
            f"max |d - l| {1e3 * metrics['max_distance_error_m']:.3f} mm, {result.total_time_s:.1f} s{goal}"
        )


def _parallel_runs(specs: list[Any], jobs: int, progress: _RunProgress) -> list[RunResult]:
    """The runs of `specs` in `jobs` worker processes (each with its own solver), in seed order."""
    from atrgen.sim.parallel import run_specs

    progress.console.echo(f"{progress.label}: {len(specs)} runs on {jobs} workers")
    results: list[Any] = [None] * len(specs)
    for i, result in run_specs(specs, jobs=jobs, full_results=True):
        results[i] = result
        progress.on_run(i, result)
    return results


def _serial_runs(
    name: str,
    server: str | None,
    cfg: FormationConfig,
    traj: Any,
    seed: int,
    runs: int,
    noise: bool,
    sim_options: dict[str, Any],
    solve_penalty: float | None,
    console: Console,
    progress: _RunProgress,
    crate: tuple[Path, str | None] = (DEFAULT_CRATE, None),
) -> list[RunResult]:
    """The runs one after another in this process."""
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.runner import simulate_runs

    with contextlib.ExitStack() as stack:
        if name == "tcp":
            controller = stack.enter_context(_tcp_controller(server, cfg, console, solve_penalty, crate))
        elif name == "inprocess":
            controller = stack.enter_context(_inprocess_controller(cfg, console, solve_penalty, crate))
        else:
            controller = IpoptController(cfg)
        return simulate_runs(
            traj,
            controller,
            cfg,
            seed=seed,
            runs=runs,
            noise=noise,
            on_step=progress.on_step,
            on_run=progress.on_run,
            **sim_options,
        )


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
    metavar="1|2|3|FILE",
    help="Thesis case 1 (straight line, 1000 steps), 2 (S-curve, 3200 steps), 3 (three robots carrying a "
    "triangle along the S-curve past a person; its own solver, codegen/atrgen/sim/case3.toml), or a trajectory "
    ".csv/.json file (columns X1,Y1,phi1,v1,omega1,X2,...,omegaN for N robots, one row per Ts).",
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
@click.option(
    "--localise-steps",
    "localisation_steps",
    default=100,
    show_default=True,
    type=click.IntRange(min=0),
    help="Camera frames the Kalman filter takes of the standing robots before they start; "
    "0 starts at once as in the thesis, from the pose the robots were placed at (see --initial-covariance).",
)
@click.option(
    "--initial-covariance",
    "initial_covariance",
    type=click.Choice(["thesis", "placed"]),
    default=None,
    help="The Kalman filter's P0: thesis = (5.42), a start known to ~3 cm that the camera frames replace; "
    "placed = a start pose known to 1 mm / 1 mrad [default: placed with --localise-steps 0, else thesis].",
)
@click.option(
    "--disturbance",
    "disturbance_specs",
    multiple=True,
    metavar="SPEC",
    help="Repeatable. push:robot=R,size=M,dir=DEG,step=K moves robot R (1..n, n the robots of the configuration "
    "simulated) M metres (DEG in its frame: 0 ahead, 90 left, -90 right) before step K, unseen by the odometry; "
    "slip:robot=R,wheel=left|right|both,size=M,duration=S,step=K[,b=0.3] makes the wheel's encoder count M "
    "metres the robot never drove, over S seconds.",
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
    help="tcp, inprocess: start every solve's penalty at C (a `initial_penalty` request field) instead of the "
    "server's warm start: the solver's initial penalty with ALM constraints, the previous solve's final penalty "
    "for a penalty-only problem.",
)
@out_dir_option(Path("out") / "sim", "Directory for metrics.json and the PNGs.")
@quiet_option
def sim_command(
    case: str,
    controllers: tuple[str, ...],
    server: str | None,
    config_path: Path | None,
    seed: int,
    runs: int,
    no_noise: bool,
    noise_scale: float,
    jobs: int | None,
    localisation_steps: int,
    initial_covariance: str | None,
    disturbance_specs: tuple[str, ...],
    estimator: str,
    truth_to_controller: bool,
    solve_penalty: float | None,
    out_dir: Path,
    quiet: bool,
) -> None:
    """Simulate both robots in closed loop and compare with the thesis.

    Each step: Kalman estimate -> controller -> exact motion of the robots -> odometry and camera noise
    (thesis covariances) -> Kalman filter. A run ends when both robots are within 1 cm of the end of their
    trajectories. Prints the thesis-style table, writes OUT/metrics.json and the plots. Without --server the
    solver in generated/atr_formation is used as built (built first if missing), or rebuilt for --config.

    \b
    Examples:
      atrgen sim --case 2 --out out/demo            # builds and starts the default solver
      atrgen sim --case 1 --controller tcp --controller ipopt
      atrgen sim --case 2 --controller inprocess   # no TCP: the solver runs in this process
      atrgen sim --case my_path.csv --server 127.0.0.1:8333 --runs 20 --seed 1
      atrgen sim --case 2 --disturbance push:robot=2,size=0.01,dir=-90,step=400 --estimator robust
      atrgen sim --case 2 --runs 100 --jobs 2 --noise-scale 2   # also writes OUT/runs.csv
      atrgen sim --case 3 --controller inprocess   # three robots, a triangle, a person in the way
    """
    from atrgen.sim.disturbances import as_disturbances
    from atrgen.sim.parallel import RunSpec, SolverSource, default_jobs
    from atrgen.sim.plots import write_plots
    from atrgen.sim.report import format_table, metrics_document, write_metrics
    from atrgen.sim.runner import aggregate
    from atrgen.sim.table import write_csv
    from atrgen.sim.trajectories import check_formation, load_trajectory, thesis_case

    console = Console(quiet)
    controllers = controllers or ("tcp",)
    if len(set(controllers)) != len(controllers):
        raise ConfigError(f"--controller: got {list(controllers)}, expected each controller at most once")
    if server is not None and "tcp" not in controllers:
        raise ConfigError("--server: given, but no --controller tcp would use it")
    uses_default_crate = ("tcp" in controllers and server is None) or "inprocess" in controllers
    case_number = int(case) if case.strip() in ("1", "2", "3") else None
    if case_number is None and case.strip().isdigit() and not Path(case).exists():
        raise ConfigError(f"--case: got {case!r}, expected 1, 2, 3 or a .csv/.json trajectory file")
    case_options: dict[str, Any] = {}
    crate: tuple[Path, str | None] = (DEFAULT_CRATE, None)
    if case_number == 3:
        from atrgen.formation import FormationConfig
        from atrgen.sim.fleet import CASE3_CRATE, CASE3_NAME, case3_config, case3_run_options, case3_trajectory

        cfg = FormationConfig.from_dict(read_config(config_path)) if config_path is not None else case3_config()
        crate = (CASE3_CRATE, CASE3_NAME)
        traj = case3_trajectory(cfg)
        # The person, and the planner that stops the reference short of them (sim/obstacles.py, WaitingPlanner).
        case_options = case3_run_options(cfg)
    else:
        cfg = _formation_config(config_path, uses_default_crate, console)
        if case_number:
            traj = thesis_case(case_number, cfg.Ts, cfg.l)
        else:
            traj = load_trajectory(Path(case), ts=cfg.Ts, robots=cfg.robots)
    two_robot_pair = cfg.robots == 2 and cfg.formation is None
    check_formation(traj, cfg.l, cfg.delta, cfg.v_max, cfg.w_max, None if two_robot_pair else cfg.formation_points)
    noise = not no_noise
    disturbances = as_disturbances(disturbance_specs, robots=cfg.robots)  # before any solver is built
    for d in disturbances:
        if d.step >= traj.n_steps:
            raise ConfigError(
                f"--disturbance {d.describe()!r}: step={d.step}, "
                f"expected a step < {traj.n_steps} (the trajectory's length)"
            )
    # The simulate() keywords of every run, serial or parallel (a new run option is added here once).
    sim_options: dict[str, Any] = {
        "localisation_steps": localisation_steps,
        "initial_covariance": initial_covariance,
        "noise_scale": noise_scale,
        "disturbances": tuple(disturbance_specs),
        "estimator": estimator,
        "truth_to_controller": truth_to_controller,
        **case_options,
    }
    jobs = min(jobs or default_jobs(), runs)
    # Before the runs, so a bad --out costs no simulation time.
    for name in controllers:
        _check_out_dir(out_dir if len(controllers) == 1 else out_dir / name)

    columns = []
    label = f"case {case_number}" if case_number else Path(case).name
    for name in controllers:
        progress = _RunProgress(console, f"{label}, {name}", runs, traj.n_steps, seed)
        if jobs > 1:
            source = None
            if name == "tcp":
                if server is not None:
                    source = SolverSource(server=parse_server(server))
                else:
                    source = SolverSource.for_crate(build_default_solver(cfg, console, crate[0], name=crate[1]))
            elif name == "inprocess":  # each worker loads the extension itself
                built = build_default_solver(cfg, console, crate[0], python=True, name=crate[1])
                source = SolverSource.for_crate(built)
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
            results = _parallel_runs(specs, jobs, progress)
        else:
            results = _serial_runs(
                name, server, cfg, traj, seed, runs, noise, sim_options, solve_penalty, console, progress, crate
            )
        target = out_dir if len(controllers) == 1 else out_dir / name
        meta = {
            "case": case_number if case_number else str(case),
            "controller": name,
            "seed": seed,
            "noise": noise,
            "noise_scale": noise_scale if noise else 0.0,
            "localisation_steps": localisation_steps if noise else 0,
            "initial_covariance": results[0].initial_covariance if noise else None,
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
        console.echo(f"{name}: wrote {target / 'metrics.json'}, runs.csv and {len(pngs)} plots in {target}")
    start = f"{localisation_steps} localisation frames" if noise else "true state to the controller"
    if noise and results:
        start += f", P0 {results[0].initial_covariance}"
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
