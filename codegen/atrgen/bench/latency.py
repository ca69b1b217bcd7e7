"""Round-trip latency of a solver server: median and 99th percentile, persistent line mode vs one-shot.

`atrgen bench latency [CRATE_DIR | --port PORT]`. The requests replay a closed loop of the two-ATR
problem: the robots drive side by side along a straight line and each request is the next MPC step,
so the persistent connection benefits from the server's warm start exactly as the simulation does.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from atrgen.client import SolverClient, solve_one_shot
from atrgen.errors import AtrgenError, ConfigError
from atrgen.formation import NU, NX, pack_parameters, parameter_length

__all__ = ["formation_parameters", "measure", "measure_server", "summarise"]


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
