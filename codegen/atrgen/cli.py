"""The `atrgen` command line: a click group; each step of the pipeline registers a subcommand here.

Commands raise `AtrgenError` subclasses; the group turns them into a clean message and a
non-zero exit code (1 for errors, 2 for bad usage as click does).
"""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from typing import Any

import click

from atrgen import __version__
from atrgen.errors import AtrgenError, ConfigError

__all__ = ["atrgen", "main"]


class AtrgenGroup(click.Group):
    """A group whose commands report `AtrgenError`s as click errors instead of tracebacks."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except ConfigError as err:
            raise click.UsageError(str(err), self._subcommand_context(ctx)) from None
        except AtrgenError as err:
            raise click.ClickException(str(err)) from None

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


def _load_problem_file(path: Path) -> tuple[Any, Any]:
    """Import a Python file and return (problem(), solver_settings() or None)."""
    spec = importlib.util.spec_from_file_location(f"atrgen_user_problem_{abs(hash(str(path)))}", path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"PROBLEM: got {str(path)!r}, expected a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(path.parent.resolve()))
    try:
        spec.loader.exec_module(module)
    except AtrgenError:
        raise
    except Exception as err:  # the user's file may raise anything; report it as a config error
        raise ConfigError(f"PROBLEM: importing {str(path)!r} failed: {type(err).__name__}: {err}") from None
    finally:
        sys.path.pop(0)
    fn = getattr(module, "problem", None)
    if not callable(fn):
        raise ConfigError(f"PROBLEM: {str(path)!r} has no function problem(), expected one returning a Problem")
    try:
        prob = fn()
    except AtrgenError:
        raise
    except Exception as err:  # same: user code
        raise ConfigError(f"PROBLEM: problem() in {str(path)!r} failed: {type(err).__name__}: {err}") from None
    settings_fn = getattr(module, "solver_settings", None)
    if not callable(settings_fn):
        return prob, None
    try:
        return prob, settings_fn()
    except AtrgenError:
        raise
    except Exception as err:  # user code, as above
        raise ConfigError(f"PROBLEM: solver_settings() in {str(path)!r} failed: {type(err).__name__}: {err}") from None


def _default_name(path: Path) -> str:
    name = re.sub(r"[^a-z0-9_]", "_", path.stem.lower())
    return name if re.match(r"^[a-z]", name) else f"p_{name}"


@atrgen.command("build")
@click.argument("problem", required=False, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--config", "config_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TOML file: formation fields (N, Ts, q, qf, r, l, delta, v_max, w_max, discretisation, "
                   "Q, Qf, R) and a [solver] table; with PROBLEM only [solver].")
@click.option("--name", help="Crate / binary name, lowercase snake_case [default: atr_formation or the file name].")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              help="Crate directory [default: generated/NAME].")
@click.option("--debug", is_flag=True, help="Build the debug profile instead of release.")
@click.option("--no-build", is_flag=True, help="Only generate the crate; do not run cargo.")
@click.option("--vendor", is_flag=True, help="Run `cargo vendor` so the crate builds offline (`cargo build --offline`).")
@click.option("--target", help="Rust target triple to cross-compile for, e.g. aarch64-unknown-linux-gnu or "
                                "armv7-unknown-linux-gnueabihf; the server goes to OUT/bin/TRIPLE/.")
@click.option("--static", "static", is_flag=True,
              help="Link the C library in (+crt-static): the server runs on any Linux of its architecture.")
@click.option("--bundle", is_flag=True,
              help="Also write OUT/dist/NAME-server-TRIPLE.tar.gz: server, hardened systemd unit, manifest, README.")
@click.option("--host", default=None, help="Address the bundled service binds [default: 127.0.0.1, the robot only].")
@click.option("--port", type=click.IntRange(1, 65535), default=None, help="Port of the bundled service [default: 8333].")
@click.option("--python", "python", is_flag=True,
              help="Also build the crate as a Python extension module (OUT/lib/HASH/NAME.abi3.so) for "
                   "atrgen.load_solver(OUT): the solver in this Python process, no TCP.")
def build_command(problem: Path | None, config_path: Path | None, name: str | None, out_dir: Path | None,
                  debug: bool, no_build: bool, vendor: bool, target: str | None, static: bool = False,
                  bundle: bool = False, host: str | None = None, port: int | None = None,
                  python: bool = False) -> None:
    """Generate a solver crate and build its server binary.

    Without PROBLEM: the built-in two-robot formation problem. PROBLEM may be a Python file
    whose problem() returns an atrgen Problem or OptimalControlProblem (an optional
    solver_settings() returns SolverSettings). The server ends up in OUT/bin/NAME-server;
    an unchanged problem is not rebuilt.

    \b
    Examples:
      atrgen build
      atrgen build --config atr.toml --out /tmp/atr
      atrgen build rosenbrock.py --name rosenbrock --debug
      atrgen build --no-build --vendor --out robot/atr_formation   # copy to the robot, build offline
      atrgen build --python        # then atrgen.load_solver("generated/atr_formation") in Python
      atrgen build --target aarch64-unknown-linux-gnu --bundle      # -> generated/atr_formation/dist/
    """
    from atrgen.build import build_crate
    from atrgen.settings import BuildSettings, SolverSettings

    extra: dict[str, Any] = {}
    if problem is None:
        from atrgen.formation import FormationConfig, formation_notes, formation_problem

        cfg = FormationConfig.from_toml(config_path) if config_path else FormationConfig()
        prob: Any = formation_problem(cfg)
        solver = cfg.solver
        name = "atr_formation" if name is None else name
        description = "Two-ATR constant-distance NMPC (thesis approach C)"
        extra = {"formation": {k: v for k, v in cfg.to_dict().items() if k != "solver"}}
        notes = formation_notes(cfg)
    else:
        prob, solver = _load_problem_file(problem)
        if config_path:
            import toml

            try:
                data = toml.loads(config_path.read_text(encoding="utf-8"))
            except (toml.TomlDecodeError, UnicodeDecodeError) as err:
                raise ConfigError(f"--config: {str(config_path)!r} is not valid TOML ({err})") from None
            unknown = sorted(set(data) - {"solver"})
            if unknown:
                raise ConfigError(f"--config: unknown key(s) {unknown} for a PROBLEM file, expected only [solver]")
            solver = SolverSettings.from_dict(data.get("solver", {}))
        if solver is not None and not isinstance(solver, SolverSettings):
            raise ConfigError(f"solver_settings(): got {type(solver).__name__}, expected SolverSettings")
        name = _default_name(problem) if name is None else name
        description = f"atrgen solver for {problem.name}"
        notes = ""
    settings = BuildSettings(name=name, out_dir=out_dir or Path("generated") / name, debug=debug, target=target,
                             vendor=vendor, static=static)
    for flag, value in (("--host", host), ("--port", port)):
        if value is not None and not bundle:
            raise ConfigError(f"{flag}: got {value!r}, but it is only used with --bundle (`atrgen serve --host` "
                              "runs a server here)")
    from atrgen.bundle import BundleSettings

    bundle_settings = BundleSettings(host=host or "127.0.0.1", port=port or 8333) if bundle else None
    result = build_crate(prob, settings, solver, no_build=no_build, description=description, extra_manifest=extra,
                         notes=notes, echo=click.echo, bundle=bundle_settings, python=python)
    if result.binary is not None:
        click.echo(f"server: {result.binary}")
    else:
        click.echo(f"crate: {result.crate_dir} (not built; run `cargo build --release` there)")
    if result.extension is not None:
        click.echo(f"python: atrgen.load_solver({str(result.crate_dir)!r}) loads {result.extension}")


from atrgen.sim.command import sim_command  # noqa: E402 - registered after the group exists

atrgen.add_command(sim_command)

from atrgen.sim.campaign_command import campaign_command  # noqa: E402

atrgen.add_command(campaign_command)


@atrgen.command("bench")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("out/bench"),
              show_default=True, help="Directory for bench.json, bench.md, bench_times.png and the workload.")
@click.option("--quick", is_flag=True, help="Every 10th problem of the workload, no cold-cache build timing.")
@click.option("--no-open", is_flag=True, help="Leave Optimization Engine out (it needs opengen and a cargo build).")
def bench_command(out_dir: Path, quick: bool, no_open: bool) -> None:
    """Benchmark the generated two-robot solver against IPOPT, sqpmethod, alpaqa and Optimization Engine.

    Every solver replays the same recorded workload (the case-2 closed loop with noise), warm- and
    cold-started; the table gives median / p90 / p99 / max solve times, the ratio to atrgen and the
    accuracy against IPOPT on each instance.

    \b
    Examples:
      atrgen bench --quick
      atrgen bench --out out/bench
    """
    from atrgen.bench.harness import run_bench

    run_bench(out_dir, quick=quick, include_open=not no_open, log=click.echo)


@atrgen.command("serve")
@click.argument("crate", required=False, type=click.Path(path_type=Path), default=Path("generated/atr_formation"))
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to bind.")
@click.option("--port", type=click.IntRange(0, 65535), default=8333, show_default=True,
              help="Port to bind; 0 picks a free one (the first stdout line says which).")
@click.option("--log-level", type=click.Choice(["error", "warn", "info", "debug"]), default="info",
              show_default=True, help="Verbosity of the server's stderr log.")
@click.option("--max-request-bytes", type=click.IntRange(min=64), help="Largest request [default: 1048576].")
def serve_command(crate: Path, host: str, port: int, log_level: str, max_request_bytes: int | None) -> None:
    """Run a built solver server in the foreground until Kill, Ctrl-C or SIGTERM.

    CRATE is a crate directory made by `atrgen build` (its bin/NAME-server is run) or a server
    binary [default: generated/atr_formation]. The protocol is in docs/PROTOCOL.md.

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
