"""`atrgen sim`: the closed-loop simulation from the command line (registered on the `atrgen` group)."""

from __future__ import annotations

import contextlib
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import click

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


def _formation_config(config_path: Path | None, uses_default_crate: bool, console: Console) -> FormationConfig:
    """--config if given; else, when the default crate is used, the configuration it was built with."""
    from atrgen.formation import FormationConfig

    if config_path is not None:
        return FormationConfig.from_dict(read_config(config_path))
    if uses_default_crate:
        built = _crate_config(DEFAULT_CRATE)
        if built is not None:
            if built != FormationConfig():
                console.echo(
                    f"using {DEFAULT_CRATE} as built (N = {built.N}, Ts = {built.Ts}, from its atrgen.json); "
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


@contextlib.contextmanager
def _tcp_controller(server: str | None, cfg: FormationConfig, console: Console) -> Iterator[Controller]:
    """A TcpController on --server, or on the default solver built (if needed) for `cfg` and started here."""
    from atrgen.build import build_crate
    from atrgen.client import SolverClient, SolverServer
    from atrgen.settings import BuildSettings
    from atrgen.sim.controllers import TcpController

    if server is not None:
        host, port = parse_server(server)
        with SolverClient(host, port, timeout=10.0) as client:
            _check_server_dimensions(client, server, cfg)
            yield TcpController(client, cfg)
        return
    # What `atrgen build [--config]` does, so an up-to-date crate is not rebuilt.
    spec = formation_spec(cfg)
    build_crate(
        spec.problem,
        BuildSettings(name=spec.default_name, out_dir=DEFAULT_CRATE),
        spec.solver,
        description=spec.description,
        extra_manifest=spec.extra_manifest,
        notes=spec.notes,
        echo=console.echo,
        progress=console.progress,
    )
    with SolverServer(DEFAULT_CRATE) as srv, srv.client(timeout=10.0) as client:
        yield TcpController(client, cfg)


class _RunProgress:
    """The step of the current run as a progress line, and one status line per finished run."""

    def __init__(self, console: Console, label: str, runs: int, n_steps: int, seed: int) -> None:
        self.console, self.label, self.runs, self.n_steps, self.seed = console, label, runs, n_steps, seed
        self.run = 0

    def on_step(self, k: int) -> None:
        """Called before each controller step `k` of the current run."""
        if k % 20 == 0:
            self.console.progress(f"{self.label}: run {self.run + 1}/{self.runs}, step {k}/{self.n_steps}")

    def on_run(self, i: int, result: RunResult) -> None:
        """Called when run `i` has ended."""
        self.run = i + 1
        metrics = result.metrics()
        goal = "" if result.reached_goal else ", goal NOT reached"
        self.console.echo(
            f"{self.label}: run {i + 1}/{self.runs} (seed {self.seed + i}): {result.steps} steps, "
            f"max |d - l| {1e3 * metrics['max_distance_error_m']:.3f} mm, {result.total_time_s:.1f} s{goal}"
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
    metavar="1|2|FILE",
    help="Thesis case 1 (straight line, 1000 steps), 2 (S-curve, 3200 steps), or a trajectory "
    ".csv/.json file (columns X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2, one row per Ts).",
)
@click.option(
    "--controller",
    "controllers",
    type=click.Choice(["tcp", "ipopt"]),
    multiple=True,
    help="tcp: the generated PANOC solver over TCP [default]; ipopt: CasADi/IPOPT with hard distance "
    "constraints. Repeat to compare both in one table (each then writes OUT/NAME/).",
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
    "--localise-steps",
    "localisation_steps",
    default=100,
    show_default=True,
    type=click.IntRange(min=0),
    help="Camera frames the Kalman filter takes of the standing robots before they start; "
    "0 starts at once as in the thesis (the first solves are then often infeasible).",
)
@click.option(
    "--out",
    "out_dir",
    default=Path("out") / "sim",
    show_default=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="Directory for metrics.json and the PNGs.",
)
@quiet_option
def sim_command(
    case: str,
    controllers: tuple[str, ...],
    server: str | None,
    config_path: Path | None,
    seed: int,
    runs: int,
    no_noise: bool,
    localisation_steps: int,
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
      atrgen sim --case my_path.csv --server 127.0.0.1:8333 --runs 20 --seed 1
    """
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.plots import write_plots
    from atrgen.sim.report import format_table, metrics_document, write_metrics
    from atrgen.sim.runner import aggregate, simulate_runs
    from atrgen.sim.trajectories import check_formation, load_trajectory, thesis_case

    console = Console(quiet)
    controllers = controllers or ("tcp",)
    if len(set(controllers)) != len(controllers):
        raise ConfigError(f"--controller: got {list(controllers)}, expected each controller at most once")
    if server is not None and "tcp" not in controllers:
        raise ConfigError("--server: given, but no --controller tcp would use it")
    cfg = _formation_config(config_path, "tcp" in controllers and server is None, console)
    case_number = int(case) if case.strip() in ("1", "2") else None
    if case_number is None and case.strip().isdigit() and not Path(case).exists():
        raise ConfigError(f"--case: got {case!r}, expected 1, 2 or a .csv/.json trajectory file")
    traj = thesis_case(case_number, cfg.Ts, cfg.l) if case_number else load_trajectory(Path(case), ts=cfg.Ts)
    check_formation(traj, cfg.l, cfg.delta, cfg.v_max, cfg.w_max)
    noise = not no_noise
    # Before the runs, so a bad --out costs no simulation time.
    for name in controllers:
        _check_out_dir(out_dir if len(controllers) == 1 else out_dir / name)

    columns = []
    label = f"case {case_number}" if case_number else Path(case).name
    for name in controllers:
        with contextlib.ExitStack() as stack:
            if name == "tcp":
                controller = stack.enter_context(_tcp_controller(server, cfg, console))
            else:
                controller = IpoptController(cfg)
            progress = _RunProgress(console, f"{label}, {name}", runs, traj.n_steps, seed)
            results = simulate_runs(
                traj,
                controller,
                cfg,
                seed=seed,
                runs=runs,
                noise=noise,
                on_step=progress.on_step,
                on_run=progress.on_run,
                localisation_steps=localisation_steps,
            )
        target = out_dir if len(controllers) == 1 else out_dir / name
        meta = {
            "case": case_number if case_number else str(case),
            "controller": name,
            "seed": seed,
            "noise": noise,
            "localisation_steps": localisation_steps if noise else 0,
            "formation": {k: v for k, v in cfg.to_dict().items() if k != "solver"},
        }
        write_metrics(target / "metrics.json", metrics_document(results, meta))
        pngs = write_plots(results, target)
        columns.append((f"atrgen {name}", aggregate(results)))
        console.echo(f"{name}: wrote {target / 'metrics.json'} and {len(pngs)} plots in {target}")
    start = f"{localisation_steps} localisation frames" if noise else "true state to the controller"
    click.echo(
        f"\n{traj.name}, {'with' if noise else 'without'} noise ({start}), seed {seed}, {runs} run(s)"
        f"{' (worst over runs)' if runs > 1 else ''}:"
    )
    click.echo(format_table(columns, case_number))
    failed = [label for label, agg in columns if not agg["reached_goal"]]
    if failed:
        raise click.ClickException(f"{', '.join(failed)}: did not reach the goal within the step cap")
