"""Round-trip latency of a solver server: median and 99th percentile, persistent line mode vs one-shot.

    python -m atrgen.latency [CRATE_DIR | --port PORT] [--requests N]

With a crate directory (default `generated/atr_formation`) the built server is started on a free port;
with `--port` an already running server is measured. The requests replay a closed loop of the two-ATR
problem: the robots drive side by side along a straight line and each request is the next MPC step, so
the persistent connection benefits from the server's warm start exactly as the simulation does.
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from atrgen.client import SolverClient, SolverServer, request_one_shot, solve_one_shot
from atrgen.errors import AtrgenError, ConfigError, SolverError
from atrgen.formation import NU, NX, pack_parameters, parameter_length

__all__ = ["formation_parameters", "measure", "summarise", "main"]


def formation_parameters(
    count: int, horizon: int = 10, ts: float = 0.01, speed: float = 0.2, length: float = 0.5, seed: int = 0
) -> NDArray[np.float64]:
    """`count` consecutive parameter vectors p = [x0 | xref_0..N | uref_0..N-1] of a straight drive.

    Robot 2 drives `length` to the right of robot 1; x0 is the reference plus millimetre noise, as an
    observer's estimate would be.
    """
    if count < 1 or horizon < 1:
        raise ConfigError(f"count = {count}, horizon = {horizon}: expected both >= 1")
    rng = np.random.default_rng(seed)
    out = np.empty((count, parameter_length(horizon)))
    uref = np.tile([speed, 0.0, speed, 0.0], (horizon, 1))
    for k in range(count):
        s = speed * ts * (k + np.arange(horizon + 1))
        xref = np.column_stack([s, 0 * s, 0 * s, s, 0 * s - length, 0 * s])
        x0 = xref[0] + rng.normal(0.0, [1e-3, 1e-3, 2e-3, 1e-3, 1e-3, 2e-3])
        out[k] = pack_parameters(x0, xref, uref)
    return out


def _probe_parameter_length(host: str, port: int) -> int:
    """Asks the server how many parameters it expects (its 3003 message says so)."""
    try:
        request_one_shot(host, port, {"Run": {"parameter": []}})
    except SolverError as err:
        match = re.search(r"expected (\d+)", err.message)
        if err.code == 3003 and match:
            return int(match.group(1))
        raise
    raise AtrgenError("the server accepted an empty parameter vector; cannot tell its problem size")


def measure(call: Callable[[NDArray[np.float64]], object], parameters: NDArray[np.float64]) -> NDArray[np.float64]:
    """Wall-clock milliseconds of `call(p)` for every row of `parameters`."""
    times = np.empty(len(parameters))
    for i, p in enumerate(parameters):
        start = time.perf_counter()
        call(p)
        times[i] = (time.perf_counter() - start) * 1000.0
    return times


def summarise(label: str, times_ms: NDArray[np.float64]) -> str:
    """One line: count, median, p99 and max of the round trips."""
    median, p99 = np.percentile(times_ms, [50, 99])
    return (
        f"{label:<22} {len(times_ms):6d} requests   median {median:8.4f} ms   p99 {p99:8.4f} ms   "
        f"max {times_ms.max():8.4f} ms"
    )


def _run(host: str, port: int, requests: int, warmup: int, poll_s: float = 0.0005) -> list[str]:
    n_p = _probe_parameter_length(host, port)
    # n_p = 6 (x0) + 6 (N + 1) (xref) + 4 N (uref) = 12 + 10 N
    if n_p <= 2 * NX or (n_p - 2 * NX) % (NX + NU) != 0:
        raise ConfigError(f"the server expects {n_p} parameters, which is not a two-ATR problem (12 + 10 N)")
    horizon = (n_p - 2 * NX) // (NX + NU)
    params = formation_parameters(requests + warmup, horizon=horizon)
    lines = [f"server {host}:{port}, two-ATR problem with N = {horizon} ({n_p} parameters)"]
    with SolverClient(host, port, timeout=10.0, poll_s=poll_s) as client:
        solve_times: list[float] = []

        def persistent(p: NDArray[np.float64]) -> None:
            solve_times.append(client.solve(p).solve_time_ms)

        measure(persistent, params[:warmup])
        solve_times.clear()
        lines.append(summarise("persistent line mode", measure(persistent, params[warmup:])))
        lines.append(f"{'  (server solve time)':<22} {'':6} {'':9}   median {np.median(solve_times):8.4f} ms")
    one_shot = measure(lambda p: solve_one_shot(host, port, p, timeout=10.0), params[warmup:])
    lines.append(summarise("one-shot (OpEn form)", one_shot))
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `python -m atrgen.latency`; prints the figures, returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m atrgen.latency", description=__doc__.splitlines()[0])
    parser.add_argument("crate", nargs="?", type=Path, default=Path("generated/atr_formation"),
                        help="built crate directory or server binary [default: generated/atr_formation]")
    parser.add_argument("--host", default="127.0.0.1", help="host of a running server (with --port)")
    parser.add_argument("--port", type=int, help="measure the server already listening on this port")
    parser.add_argument("--requests", type=int, default=2000, help="measured requests per form [default: 2000]")
    parser.add_argument("--warmup", type=int, default=100, help="unmeasured requests first [default: 100]")
    parser.add_argument("--poll-s", type=float, default=0.0005,
                        help="client busy-poll per reply, seconds; 0 blocks at once [default: 0.0005]")
    parser.add_argument("--server-poll-us", type=int,
                        help="--poll-us of the server started here [default: the server's own, 200]")
    args = parser.parse_args(argv)
    if args.requests < 1 or args.warmup < 0:
        parser.error(f"--requests {args.requests} / --warmup {args.warmup}: expected >= 1 and >= 0")
    if args.port is not None and args.server_poll_us is not None:
        parser.error("--server-poll-us applies to a server started here, not to one given by --port")
    try:
        if args.port is not None:
            lines = _run(args.host, args.port, args.requests, args.warmup, args.poll_s)
        else:
            extra = [] if args.server_poll_us is None else ["--poll-us", str(args.server_poll_us)]
            with SolverServer(args.crate, log_level="error", extra_args=extra) as server:
                lines = _run(server.host, server.port, args.requests, args.warmup, args.poll_s)
    except AtrgenError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
