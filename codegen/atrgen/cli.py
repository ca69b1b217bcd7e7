"""The `atrgen` command line: a click group; each step of the pipeline registers a subcommand here.

Commands raise `AtrgenError` subclasses; the group turns them into a clean message and a
non-zero exit code (1 for errors, 2 for bad usage as click does, 130 after Ctrl-C).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from atrgen import __version__
from atrgen.console import Console, quiet_option
from atrgen.errors import AtrgenError, ConfigError

__all__ = ["atrgen", "main", "EXIT_INTERRUPTED"]

#: Exit code after Ctrl-C, as a shell reports a process ended by SIGINT (128 + 2).
EXIT_INTERRUPTED = 130


class AtrgenGroup(click.Group):
    """A group whose commands report `AtrgenError`s as click errors instead of tracebacks."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except ConfigError as err:
            raise click.UsageError(str(err), self._subcommand_context(ctx)) from None
        except AtrgenError as err:
            raise click.ClickException(str(err)) from None
        except KeyboardInterrupt:
            click.echo("\ninterrupted", err=True)
            raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
        except SystemError as err:
            # Ctrl-C landing inside a C callback into Python (numpy's __array__ on a CasADi matrix) comes out
            # as "returned a result with an exception set", the KeyboardInterrupt as its cause.
            if isinstance(err.__cause__, KeyboardInterrupt):
                click.echo("\ninterrupted", err=True)
                raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
            raise

    def _subcommand_context(self, ctx: click.Context) -> click.Context:
        """A context for the failing subcommand, so the usage line printed is its own, not the group's."""
        name = ctx.invoked_subcommand
        command = self.get_command(ctx, name) if name else None
        return click.Context(command, info_name=name, parent=ctx) if command else ctx


@click.group(cls=AtrgenGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="atrgen")
def atrgen() -> None:
    """Generate standalone Rust PANOC solvers with a TCP/JSON server from NMPC problems.

    \b
    Examples:
      atrgen build                         # the two-ATR formation solver -> generated/atr_formation/
      atrgen build --config atr.toml       # same, with N, Ts, weights ... from a TOML file
      atrgen build my_problem.py --name rosen --out generated/rosen
      atrgen build --help                  # every option of one command
    """


@atrgen.command("build")
@click.argument("problem", required=False, metavar="[PROBLEM]")
@click.option(
    "--config",
    "config_path",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    help="TOML file: for atr_formation its fields (N, Ts, q, qf, r, l, delta, v_max, w_max, "
    "discretisation, Q, Qf, R) and a [solver] table; for a PROBLEM file only [solver].",
)
@click.option("--name", help="Crate / binary name, lowercase snake_case [default: the problem's or the file's name].")
@click.option(
    "--out",
    "out_dir",
    type=click.Path(file_okay=False, path_type=Path),
    help="Crate directory [default: generated/NAME].",
)
@click.option("--debug", is_flag=True, help="Build the debug profile instead of release.")
@click.option("--no-build", is_flag=True, help="Only generate the crate; do not run cargo.")
@click.option(
    "--vendor", is_flag=True, help="Run `cargo vendor` so the crate builds offline (`cargo build --offline`)."
)
@click.option(
    "--target",
    help="Rust target triple to cross-compile for, e.g. aarch64-unknown-linux-gnu or "
    "armv7-unknown-linux-gnueabihf; the server goes to OUT/bin/TRIPLE/.",
)
@click.option(
    "--static",
    "static",
    is_flag=True,
    help="Link the C library in (+crt-static): the server runs on any Linux of its architecture.",
)
@click.option(
    "--bundle",
    is_flag=True,
    help="Also write OUT/dist/NAME-server-TRIPLE.tar.gz: server, hardened systemd unit, manifest, README.",
)
@click.option("--host", default=None, help="Address the bundled service binds [default: 127.0.0.1, the robot only].")
@click.option(
    "--port", type=click.IntRange(1, 65535), default=None, help="Port of the bundled service [default: 8333]."
)
@click.option(
    "--python",
    "python",
    is_flag=True,
    help="Also build the crate as a Python extension module (OUT/lib/HASH/NAME.abi3.so) for "
    "atrgen.load_solver(OUT): the solver in this Python process, no TCP.",
)
@quiet_option
def build_command(
    problem: str | None,
    config_path: Path | None,
    name: str | None,
    out_dir: Path | None,
    debug: bool,
    no_build: bool,
    vendor: bool,
    target: str | None,
    static: bool,
    bundle: bool,
    host: str | None,
    port: int | None,
    quiet: bool,
    python: bool = False,
) -> None:
    """Generate a solver crate and build its server binary.

    PROBLEM is a built-in problem [default: atr_formation, the two-robot formation] or a Python
    file whose problem() returns an atrgen Problem or OptimalControlProblem (an optional
    solver_settings() returns SolverSettings). The server ends up in OUT/bin/NAME-server; an
    unchanged problem is not rebuilt. cargo builds in $CARGO_TARGET_DIR, by default
    $XDG_CACHE_HOME/atrgen/target (~/.cache/atrgen/target), shared by every crate.

    \b
    Examples:
      atrgen build
      atrgen build --config atr.toml --out /tmp/atr
      atrgen build rosenbrock.py --name rosenbrock --debug
      atrgen build --no-build --vendor --out robot/atr_formation   # copy to the robot, build offline
      atrgen build --python        # then atrgen.load_solver("generated/atr_formation") in Python
      atrgen build --target aarch64-unknown-linux-gnu --bundle      # -> generated/atr_formation/dist/
    """
    from atrgen.build import build_spec
    from atrgen.problems import problem_source, read_config
    from atrgen.settings import BuildSettings

    console = Console(quiet)
    spec = problem_source(problem).load(read_config(config_path) if config_path else None)
    name = spec.default_name if name is None else name
    settings = BuildSettings(
        name=name, out_dir=out_dir or Path("generated") / name, debug=debug, target=target, vendor=vendor, static=static
    )
    for flag, value in (("--host", host), ("--port", port)):
        if value is not None and not bundle:
            raise ConfigError(
                f"{flag}: got {value!r}, but it is only used with --bundle (`atrgen serve --host` runs a server here)"
            )
    from atrgen.bundle import BundleSettings

    bundle_settings = BundleSettings(host=host or "127.0.0.1", port=port or 8333) if bundle else None
    result = build_spec(
        spec,
        settings,
        no_build=no_build,
        echo=console.echo,
        progress=console.progress,
        bundle=bundle_settings,
        python=python,
    )
    if result.binary is not None:
        click.echo(f"server: {result.binary}")
    else:
        click.echo(f"crate: {result.crate_dir} (not built; run `cargo build --release` there)")
    if result.extension is not None:
        click.echo(f"python: atrgen.load_solver({str(result.crate_dir)!r}) loads {result.extension}")


from atrgen.bench.command import bench_group  # noqa: E402 - registered after the group exists
from atrgen.sim.command import sim_command  # noqa: E402

atrgen.add_command(sim_command)
atrgen.add_command(bench_group)

from atrgen.sim.campaign_command import campaign_command  # noqa: E402

atrgen.add_command(campaign_command)


@atrgen.command("serve")
@click.argument("crate", required=False, type=click.Path(path_type=Path), default=Path("generated/atr_formation"))
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind.")
@click.option(
    "--port",
    type=click.IntRange(0, 65535),
    default=8333,
    show_default=True,
    help="Port to bind; 0 picks a free one (the first stdout line says which).",
)
@click.option(
    "--log-level",
    type=click.Choice(["error", "warn", "info", "debug"]),
    default="info",
    show_default=True,
    help="Verbosity of the server's stderr log.",
)
@click.option("--max-request-bytes", type=click.IntRange(min=64), help="Largest request [default: 1048576].")
def serve_command(crate: Path, host: str, port: int, log_level: str, max_request_bytes: int | None) -> None:
    """Run a built solver server in the foreground until Kill, Ctrl-C or SIGTERM.

    CRATE is a crate directory made by `atrgen build` (its bin/NAME-server is run) or a server
    binary [default: generated/atr_formation]; `NAME-server --help` lists every server option.

    \b
    Protocol (one JSON request per line, or one per connection closed for writing):
      {"Ping":1} -> {"Pong":1}      {"Kill":1} stops the server (exit code 0)
      {"Run":{"parameter":[...], "initial_guess":[...],
              "initial_lagrange_multipliers":[...], "initial_penalty":c}}
        -> {"exit_status":..., "solution":[...], "cost":..., ...}
      errors: {"type":"Error","code":N,"message":"..."}, N = 1000 invalid request,
        1600 / 1700 / 3003 wrong length of initial_guess / multipliers / parameter,
        2000 solver failed. The full reference is docs/PROTOCOL.md in the source tree.

    \b
    Examples:
      atrgen serve
      atrgen serve generated/atr_formation --port 0 --log-level debug
    """
    import os

    from atrgen.client import find_server_binary

    binary = find_server_binary(crate)
    args = [str(binary), "--host", host, "--port", str(port), "--log-level", log_level]
    if max_request_bytes is not None:
        args += ["--max-request-bytes", str(max_request_bytes)]
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        # Replace this process: signals reach the server directly and its exit code is ours.
        os.execv(binary, args)
    except OSError as err:
        raise AtrgenError(f"cannot run the server {binary}: {err}") from None


def main() -> None:
    """Entry point of the `atrgen` console script."""
    atrgen(prog_name="atrgen")


if __name__ == "__main__":
    main()
