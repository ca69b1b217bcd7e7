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
    from atrgen.cli import build_command

    # Exactly what `atrgen build [--config]` does, so an up-to-date crate is not rebuilt.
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
    )
    with SolverServer(DEFAULT_CRATE) as srv, srv.client(timeout=10.0) as client:
        yield TcpController(client, cfg)


@contextlib.contextmanager
def _inprocess_controller(ctx: click.Context, config_path: Path | None, cfg: Any) -> Iterator[Any]:
    """An InProcessController on the default solver's Python extension, built (if needed) here."""
    from atrgen.cli import build_command
    from atrgen.inprocess import load_solver
    from atrgen.sim.controllers import InProcessController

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
        python=True,
    )
    yield InProcessController(load_solver(DEFAULT_CRATE), cfg)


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
    localisation_steps: int,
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
    """
    from atrgen.formation import FormationConfig
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.plots import write_plots
    from atrgen.sim.report import format_table, metrics_document, write_metrics
    from atrgen.sim.runner import aggregate, simulate_runs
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
    # Before the runs, so a bad --out costs no simulation time.
    for name in controllers:
        _check_out_dir(out_dir if len(controllers) == 1 else out_dir / name)

    columns = []
    for name in controllers:
        with contextlib.ExitStack() as stack:
            if name == "tcp":
                controller = stack.enter_context(_tcp_controller(ctx, server, config_path, cfg))
            elif name == "inprocess":
                controller = stack.enter_context(_inprocess_controller(ctx, config_path, cfg))
            else:
                controller = IpoptController(cfg)
            label = f"case {case_number}" if case_number else traj.name
            with click.progressbar(
                length=runs * traj.n_steps, label=f"{label}, {name}, {runs} run(s)", file=sys.stderr, show_eta=True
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
                    traj,
                    controller,
                    cfg,
                    seed=seed,
                    runs=runs,
                    noise=noise,
                    on_step=on_step,
                    localisation_steps=localisation_steps,
                )
                bar.update(traj.n_steps - seen["in_run"])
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
        click.echo(f"{name}: wrote {target / 'metrics.json'} and {len(pngs)} plots in {target}", err=True)
    start = f"{localisation_steps} localisation frames" if noise else "true state to the controller"
    click.echo(
        f"\n{traj.name}, {'with' if noise else 'without'} noise ({start}), seed {seed}, {runs} run(s)"
        f"{' (worst over runs)' if runs > 1 else ''}:"
    )
    click.echo(format_table(columns, case_number))
    failed = [label for label, agg in columns if not agg["reached_goal"]]
    if failed:
        raise click.ClickException(f"{', '.join(failed)}: did not reach the goal within the step cap")
