"""`atrgen bench` (the benchmark against the peers) and `atrgen bench latency` (the server's round trip)."""

from __future__ import annotations

from pathlib import Path

import click

from atrgen.cli_options import out_dir_option
from atrgen.errors import ConfigError

__all__ = ["bench_group"]


@click.group("bench", invoke_without_command=True)
@out_dir_option(Path("out/bench"), "Directory for bench.json, bench.md, bench_times.png and the workload.")
@click.option(
    "--crates",
    "crates_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("generated"),
    show_default=True,
    help="Where the benchmarked crates are generated (CRATES/bench/, CRATES/bench_open/).",
)
@click.option("--quick", is_flag=True, help="Every 10th problem of the workload, no cold-cache build timing.")
@click.option("--no-open", is_flag=True, help="Leave Optimization Engine out (it needs opengen and a cargo build).")
@click.option(
    "--workload",
    type=click.Choice(["case2", "binding"]),
    default="case2",
    show_default=True,
    help="case2: the recorded case-2 closed loop; binding: starts a few mm off the formation and the "
    "thesis-start closed loop, where the distance band is active (atrgen ALM, ALM with Gauss–Newton and "
    "penalty against OpEn, in-process, judged against IPOPT with the issue-14 targets; --quick: every 5th "
    "instance, 100 steps).",
)
@click.pass_context
def bench_group(ctx: click.Context, out_dir: Path, crates_dir: Path, quick: bool, no_open: bool, workload: str) -> None:
    """Benchmark the generated two-robot solver against IPOPT, sqpmethod, alpaqa and Optimization Engine.

    Every solver replays the same recorded workload (the case-2 closed loop with noise), warm- and
    cold-started; the table gives median / p90 / p99 / max solve times, the ratio to atrgen and the
    accuracy against IPOPT on each instance. The crates it builds go to CRATES/bench/ and
    CRATES/bench_open/. `atrgen bench latency` measures a server's round trip alone.

    \b
    Examples:
      atrgen bench --quick
      atrgen bench --out out/bench
      atrgen bench latency
    """
    if ctx.invoked_subcommand is not None:
        return
    from atrgen.bench.harness import CRATE_NAME, run_bench

    if workload == "binding":
        from atrgen.bench.binding_run import run_binding_bench

        run_binding_bench(
            out_dir,
            crates_dir=crates_dir,
            include_open=not no_open,
            quick=quick,
            log=lambda line: click.echo(line, err=True),
            table_out=click.echo,
        )
        return
    run_bench(
        out_dir,
        quick=quick,
        include_open=not no_open,
        log=lambda line: click.echo(line, err=True),
        crate_dir=crates_dir / "bench" / CRATE_NAME,
        open_dir=crates_dir / "bench_open",
        table_out=click.echo,
    )


@bench_group.command("latency")
@click.argument("crate", required=False, type=click.Path(path_type=Path), default=Path("generated/atr_formation"))
@click.option("--host", default="127.0.0.1", show_default=True, help="Host of a running server (with --port).")
@click.option("--port", type=click.IntRange(1, 65535), help="Measure the server already listening on this port.")
@click.option(
    "--requests", type=click.IntRange(min=1), default=2000, show_default=True, help="Measured requests per form."
)
@click.option("--warmup", type=click.IntRange(min=0), default=100, show_default=True, help="Unmeasured requests first.")
@click.option(
    "--poll-s",
    type=click.FloatRange(0, 1),
    default=0.0005,
    show_default=True,
    help="Client busy-poll per reply, seconds; 0 blocks at once.",
)
@click.option(
    "--server-poll-us",
    type=click.IntRange(min=0),
    help="--poll-us of the server started here [default: the server's own, 200].",
)
@click.option(
    "--open",
    "with_open",
    is_flag=True,
    help="Also measure the one-shot form (Ping, cold Run, connect + close) interleaved request by request "
    "with Optimization Engine's own server, built by opengen for the default problem, and print the ratio.",
)
@click.option(
    "--open-dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=Path("generated/bench_open"),
    show_default=True,
    help="Where --open generates Optimization Engine's crate (kept; rebuilt only when it changed).",
)
def latency_command(
    crate: Path,
    host: str,
    port: int | None,
    requests: int,
    warmup: int,
    poll_s: float,
    server_poll_us: int | None,
    with_open: bool,
    open_dir: Path,
) -> None:
    """Round trip of a two-robot solver server: median and p99, persistent line mode and one-shot.

    With CRATE (a built crate directory or server binary) [default: generated/atr_formation] the
    server is started on a free port; with --port an already running server is measured.

    \b
    Examples:
      atrgen bench latency
      atrgen bench latency --port 8333 --requests 500
      atrgen bench latency --open      # one-shot rows interleaved with Optimization Engine's server
    """
    from atrgen.bench.latency import measure_against_open, measure_server
    from atrgen.client import SolverServer

    def log(line: str) -> None:
        click.echo(line, err=True)

    if port is not None and server_poll_us is not None:
        raise ConfigError("--server-poll-us: applies to a server started here, not to one given by --port")
    if port is not None:
        lines = measure_server(host, port, requests, warmup, poll_s)
        if with_open:
            lines += measure_against_open(host, port, requests, warmup, open_dir, log)
    else:
        extra = [] if server_poll_us is None else ["--poll-us", str(server_poll_us)]
        with SolverServer(crate, log_level="error", extra_args=extra) as server:
            lines = measure_server(server.host, server.port, requests, warmup, poll_s)
            if with_open:
                lines += measure_against_open(server.host, server.port, requests, warmup, open_dir, log)
    click.echo("\n".join(lines))
