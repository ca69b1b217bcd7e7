"""Round-trip latency of a solver server: median and 99th percentile, persistent line mode vs one-shot.

`atrgen bench latency [CRATE_DIR | --port PORT] [--open]`. The requests replay a closed loop of the
two-ATR problem: the robots drive side by side along a straight line and each request is the next MPC
step, so the persistent connection benefits from the server's warm start exactly as the simulation does.

With `--open` the one-shot form is also measured against Optimization Engine's own server, the two
taking turns request by request with one raw-socket client (`interleaved_one_shot`), so both see the
same load on a shared machine and the ratio means something even when the absolute times do not.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from atrgen.client import SolverClient, solve_one_shot
from atrgen.errors import AtrgenError, ConfigError
from atrgen.formation import NU, NX, pack_parameters, parameter_length

__all__ = [
    "OneShotRow",
    "formation_parameters",
    "format_interleaved",
    "interleaved_one_shot",
    "measure",
    "measure_against_open",
    "measure_server",
    "raw_one_shot",
    "summarise",
]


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


def measure_server(host: str, port: int, requests: int, warmup: int, poll_s: float = 0.0005) -> list[str]:
    """The figures of the server at host:port, as lines: persistent line mode, its solve time, one-shot."""
    with SolverClient(host, port, timeout=10.0) as probe:
        n_p = probe.expected_parameter_length()
    if n_p is None:
        raise AtrgenError(f"the server at {host}:{port} did not say how many parameters it expects")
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


def raw_one_shot(host: str, port: int, request: bytes, timeout: float = 10.0) -> bytes:
    """Optimization Engine's one-shot exchange over a bare socket, as its own clients do it: connect,
    send, half-close, read until the server closes. Nothing is parsed, so the client's cost is the same
    whichever server answers."""
    with socket.create_connection((host, port), timeout=timeout) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.sendall(request)
        sock.shutdown(socket.SHUT_WR)
        chunks = []
        while True:
            chunk = sock.recv(1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
    return b"".join(chunks)


def _connect_close(host: str, port: int, timeout: float = 10.0) -> bytes:
    """Connect and close at once: what every one-shot round trip costs the client before any request."""
    with socket.create_connection((host, port), timeout=timeout) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return b""


@dataclass(frozen=True)
class OneShotRow:
    """One request kind measured against every server in turn: microseconds per round trip."""

    request: str
    times_us: dict[str, np.ndarray]
    load_before: float
    load_after: float


def _run_request(p: np.ndarray, initial_guess: list[float] | None = None) -> bytes:
    body: dict[str, list[float]] = {"parameter": [float(x) for x in p]}
    if initial_guess is not None:
        body["initial_guess"] = initial_guess
    return json.dumps({"Run": body}, separators=(",", ":")).encode()


def interleaved_one_shot(
    servers: Sequence[tuple[str, str, int]], params: NDArray[np.float64], warmup: int = 20
) -> list[OneShotRow]:
    """One-shot round trips of `{"Ping":1}`, a cold `Run` per row of `params`, the same `Run` with the
    server's previous solution as `initial_guess` (as a closed-loop OpEn client sends it) and a bare
    connect + close, against every (name, host, port) of `servers`, taking turns request by request (the
    first server of each turn alternates, so neither always follows the other). The first `warmup`
    turns are not kept.

    Every `Run` reply must carry a solution: a server that refuses the workload is an error, not a time.
    """
    if len(params) <= warmup:
        raise ConfigError(f"{len(params)} parameter vectors for {warmup} warm-up turns: expected more")
    runs = [_run_request(p) for p in params]
    previous: dict[int, list[float]] = {}

    def remember(port: int, reply: bytes) -> None:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            previous[port] = [float(x) for x in json.loads(reply)["solution"]]

    # (row, the request of turn i to a port or None for connect + close only, what to keep of a reply);
    # only the exchange itself is timed, not building the request or reading the reply.
    kinds: list[tuple[str, Callable[[int, int], bytes | None], Callable[[int, bytes], None] | None]] = [
        ("Ping", lambda i, port: b'{"Ping":1}', None),
        ("Run (cold)", lambda i, port: runs[i], None),
        ("Run (initial_guess)", lambda i, port: _run_request(params[i], previous.get(port)), remember),
        ("connect + close only", lambda i, port: None, None),
    ]
    rows = []
    for label, make, keep in kinds:
        times: dict[str, list[float]] = {name: [] for name, _, _ in servers}
        load_before = os.getloadavg()[0]
        for i in range(len(params)):
            turn = list(servers[i % len(servers) :]) + list(servers[: i % len(servers)])
            for name, host, port in turn:
                request = make(i, port)
                start = time.perf_counter()
                reply = _connect_close(host, port) if request is None else raw_one_shot(host, port, request)
                elapsed = (time.perf_counter() - start) * 1e6
                if label.startswith("Run") and b'"solution"' not in reply:
                    raise AtrgenError(f"{name} at {host}:{port} did not solve the Run: {reply!r:.300}")
                if keep is not None:
                    keep(port, reply)
                if i >= warmup:
                    times[name].append(elapsed)
        rows.append(OneShotRow(label, {k: np.asarray(v) for k, v in times.items()}, load_before, os.getloadavg()[0]))
    return rows


def format_interleaved(rows: Sequence[OneShotRow], baseline: str) -> list[str]:
    """The rows as lines: median and p90 per server, and each median over `baseline`'s."""
    lines = []
    for row in rows:
        base = float(np.median(row.times_us[baseline]))
        cells = []
        for name, t in row.times_us.items():
            median, p90 = np.percentile(t, [50, 90])
            ratio = "" if name == baseline else f" ({median / base:.2f} x {baseline})"
            cells.append(f"{name} median {median:7.1f} us p90 {p90:7.1f} us{ratio}")
        n = len(next(iter(row.times_us.values())))
        lines.append(
            f"  {row.request:<21} {n:5d} each   "
            + "   ".join(cells)
            + f"   load {row.load_before:.2f}-{row.load_after:.2f}"
        )
    return lines


def measure_against_open(
    host: str,
    port: int,
    requests: int,
    warmup: int,
    open_dir: Path,
    log: Callable[[str], None] = print,
) -> list[str]:
    """The one-shot rows of the server at host:port interleaved with Optimization Engine's own server,
    built by opengen for the same two-robot problem (`atrgen.bench.opengen_peer`, skipped when up to
    date), as lines ending with the ratio atrgen / OpEn."""
    from atrgen.bench import opengen_peer
    from atrgen.bench.formulation import bench_problem
    from atrgen.settings import SolverSettings

    if not opengen_peer.available():
        raise ConfigError("--open: opengen is not installed (pip install 'atrgen[bench]')")
    problem = bench_problem()
    with SolverClient(host, port, timeout=10.0) as probe:
        n_p = probe.expected_parameter_length()
    if n_p != problem.n_p:
        raise ConfigError(
            f"--open: the server expects {n_p} parameters, Optimization Engine's peer is built for the "
            f"default two-robot problem ({problem.n_p}); measure the default crate"
        )
    log(f"building Optimization Engine's server in {open_dir} (opengen; skipped when up to date) ...")
    built = opengen_peer.build(problem, SolverSettings().to_dict(), Path(open_dir), log=log)
    params = formation_parameters(requests + warmup, horizon=problem.horizon)
    with opengen_peer.tcp_server(built["tcp_binary"]) as (open_port, _pid):
        rows = interleaved_one_shot([("atrgen", host, port), ("OpEn", "127.0.0.1", open_port)], params, warmup)
    return [
        "one-shot, interleaved request by request with Optimization Engine's server (same raw-socket client):",
        *format_interleaved(rows, baseline="OpEn"),
    ]
