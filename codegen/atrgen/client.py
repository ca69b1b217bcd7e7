"""Talk to a generated solver server over TCP/JSON, and launch a built server binary.

`SolverClient` keeps one persistent connection in line mode (one JSON request per line, one reply per
line), which is the fast path for closed loops and carries the server's per-connection warm start.
`solve_one_shot` speaks the Optimization Engine one-shot form (send, half-close, read to the end).
`SolverServer` starts `crate_dir/bin/NAME-server` (never `cargo run`), reads the port it bound from the
first line of its stdout and stops it on exit. The protocol itself is described in docs/PROTOCOL.md.
"""

from __future__ import annotations

import collections
import json
import math
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.errors import AtrgenError, ConfigError, SolverError

__all__ = [
    "LISTENING_PREFIX",
    "SolveResult",
    "SolverClient",
    "SolverServer",
    "find_server_binary",
    "parse_listening_line",
    "request_one_shot",
    "run_request",
    "solve_one_shot",
]

#: The first stdout line of a server binary is this prefix followed by `HOST:PORT` (`[::1]:PORT` for IPv6).
LISTENING_PREFIX = "listening on "

#: Fields of a successful `Run` reply, in the order the server writes them.
REPLY_FIELDS = (
    "exit_status",
    "num_outer_iterations",
    "num_inner_iterations",
    "last_problem_norm_fpr",
    "delta_y_norm_over_c",
    "f2_norm",
    "solve_time_ms",
    "penalty",
    "solution",
    "lagrange_multipliers",
    "cost",
)

_REPLY_FIELD_SET = frozenset(REPLY_FIELDS)

_MAX_REPLY_BYTES = 64 << 20


def _frozen_array(values: Any) -> NDArray[np.float64]:
    array = np.array(values, dtype=np.float64)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class SolveResult:
    """One successful `Run` reply; `round_trip_ms` is measured by the client around the request."""

    solution: NDArray[np.float64]
    exit_status: str
    num_outer_iterations: int
    num_inner_iterations: int
    last_problem_norm_fpr: float
    delta_y_norm_over_c: float
    f2_norm: float
    solve_time_ms: float
    penalty: float
    lagrange_multipliers: NDArray[np.float64]
    cost: float
    round_trip_ms: float

    @classmethod
    def from_reply(cls, reply: dict[str, Any], round_trip_ms: float) -> SolveResult:
        """Builds the result from a decoded reply; a reply lacking a field is a protocol error."""
        if not _REPLY_FIELD_SET <= reply.keys():
            missing = [name for name in REPLY_FIELDS if name not in reply]
            raise AtrgenError(f"malformed reply from the solver server: missing fields {missing} in {reply!r:.300}")
        try:
            return cls(
                solution=_frozen_array(reply["solution"]),
                exit_status=str(reply["exit_status"]),
                num_outer_iterations=int(reply["num_outer_iterations"]),
                num_inner_iterations=int(reply["num_inner_iterations"]),
                last_problem_norm_fpr=float(reply["last_problem_norm_fpr"]),
                delta_y_norm_over_c=float(reply["delta_y_norm_over_c"]),
                f2_norm=float(reply["f2_norm"]),
                solve_time_ms=float(reply["solve_time_ms"]),
                penalty=float(reply["penalty"]),
                lagrange_multipliers=_frozen_array(reply["lagrange_multipliers"]),
                cost=float(reply["cost"]),
                round_trip_ms=float(round_trip_ms),
            )
        except (TypeError, ValueError) as exc:
            raise AtrgenError(f"malformed reply from the solver server: {exc}: {reply!r:.300}") from exc


def _vector_array(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """A 1-D sequence of finite numbers as a float64 array (ConfigError naming the first bad entry)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1:
        # The closed loop's case: one vectorised finiteness check, no conversion.
        if np.isfinite(value).all():
            return value
    try:
        raw = np.asarray(value)
        # Booleans, strings and complex numbers would convert silently (True -> 1.0, "2" -> 2.0, 1+1j -> 1.0);
        # the server rejects the first two, so the client does too.
        if raw.dtype.kind not in "iufO":
            kind = {"b": "booleans", "U": "strings", "S": "bytes", "c": "complex numbers"}.get(raw.dtype.kind, raw.dtype)
            raise ConfigError(f"{name} = {value!r:.200}: expected a 1-D sequence of numbers, got {kind}")
        array = raw.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{name} = {value!r:.200}: expected a 1-D sequence of numbers ({exc})") from exc
    if array.ndim != 1:
        raise ConfigError(f"{name} has shape {array.shape}: expected a 1-D sequence of numbers")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        i = int(bad[0])
        shown = raw[i] if raw.dtype.kind == "O" else array[i]  # None, not the nan it became
        raise ConfigError(f"{name}[{i}] = {shown}: expected a finite number")
    return array


#: The keys of a crate's `atrgen.json` "dimensions" that the lengths of a `Run` are checked against.
_LENGTHS = (("parameter", "n_p"), ("initial_guess", "n_u"), ("initial_y", "n_f1"))


def _check_dimensions(dimensions: Mapping[str, int] | None) -> dict[str, int] | None:
    if dimensions is None:
        return None
    dims = {}
    for _, key in _LENGTHS:
        value = dimensions.get(key) if isinstance(dimensions, Mapping) else None
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(
                f"dimensions[{key!r}] = {value!r}: expected an integer >= 0 (as in the crate's atrgen.json)"
            )
        dims[key] = value
    return dims


def run_request(
    parameter: ArrayLike,
    initial_guess: ArrayLike | None = None,
    initial_y: ArrayLike | None = None,
    initial_penalty: float | None = None,
    dimensions: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The `{"Run": {...}}` request, with the inputs validated (ConfigError on a bad one).

    With `dimensions` (`n_p`, `n_u`, `n_f1`, as in a crate's `atrgen.json`) the lengths are checked here too,
    so a wrong one is reported before anything is sent.
    """
    fields = _run_fields(parameter, initial_guess, initial_y, initial_penalty, dimensions)
    body: dict[str, Any] = {key: value.tolist() if isinstance(value, np.ndarray) else value for key, value in fields}
    return {"Run": body}


def _run_fields(
    parameter: ArrayLike,
    initial_guess: ArrayLike | None,
    initial_y: ArrayLike | None,
    initial_penalty: float | None,
    dimensions: Mapping[str, int] | None,
) -> list[tuple[str, NDArray[np.float64] | float]]:
    """The validated fields of a `Run` in wire order (vectors as float64 arrays); see `run_request`."""
    p = _vector_array("parameter", parameter)
    u0 = None if initial_guess is None else _vector_array("initial_guess", initial_guess)
    y0 = None if initial_y is None else _vector_array("initial_y", initial_y)
    fields: list[tuple[str, NDArray[np.float64] | float]] = [("parameter", p)]
    if u0 is not None:
        fields.append(("initial_guess", u0))
    if y0 is not None:
        fields.append(("initial_lagrange_multipliers", y0))
    dims = _check_dimensions(dimensions)
    if dims is not None:
        given = {"parameter": p, "initial_guess": u0, "initial_y": y0}
        for name, key in _LENGTHS:
            values = given[name]
            if values is not None and len(values) != dims[key]:
                raise ConfigError(f"{name} has length {len(values)}: expected {dims[key]} ({key} of the solver)")
    if initial_penalty is not None:
        try:
            c = float(initial_penalty)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"initial_penalty = {initial_penalty!r}: expected a positive finite number") from exc
        if not (math.isfinite(c) and c > 0.0):
            raise ConfigError(f"initial_penalty = {initial_penalty!r}: expected a positive finite number")
        fields.append(("initial_penalty", c))
    return fields


def _run_line(fields: list[tuple[str, NDArray[np.float64] | float]]) -> bytes:
    """The `Run` request as one line, written directly: repr of a float is the shortest text that reads
    back the same double (what json.dumps writes too), without building and walking a dict of lists."""
    parts = []
    for key, value in fields:
        if isinstance(value, np.ndarray):
            parts.append(f'"{key}":[{",".join(map(float.__repr__, value.tolist()))}]')
        else:
            parts.append(f'"{key}":{value!r}')
    return ('{"Run":{' + ",".join(parts) + "}}").encode("ascii")


def _encode(request: dict[str, Any]) -> bytes:
    return json.dumps(request, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _decode(data: bytes) -> Any:
    """The decoded reply; error replies raise SolverError(code, message)."""
    try:
        reply = json.loads(data)  # bytes straight in: no decoded copy of the text
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AtrgenError(f"malformed reply from the solver server: {exc}: {data[:300]!r}") from exc
    if isinstance(reply, dict) and reply.get("type") == "Error":
        raise SolverError(int(reply.get("code", 0)), str(reply.get("message", "")))
    return reply


def _check_endpoint(host: str, port: int, timeout: float) -> None:
    if not isinstance(host, str) or not host:
        raise ConfigError(f"host = {host!r}: expected a host name or address")
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ConfigError(f"port = {port!r}: expected an integer in 1..65535")
    if not (isinstance(timeout, (int, float)) and math.isfinite(timeout) and timeout > 0):
        raise ConfigError(f"timeout = {timeout!r}: expected a positive number of seconds")


def _connect(host: str, port: int, timeout: float) -> socket.socket:
    try:
        sock = socket.create_connection((host, port), timeout=timeout)
    except OSError as exc:
        raise AtrgenError(f"cannot connect to the solver server at {host}:{port}: {exc}") from exc
    # Requests are small and latency-bound: never wait for Nagle.
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _recv_before(sock: socket.socket, deadline: float) -> bytes:
    """One recv that gives up (socket.timeout) at `deadline` (time.monotonic()); leaves the timeout changed."""
    remaining = deadline - time.monotonic()
    if remaining <= 0:
        raise socket.timeout("deadline passed")
    sock.settimeout(remaining)
    return sock.recv(1 << 16)


def request_one_shot(host: str, port: int, request: dict[str, Any], timeout: float = 5.0) -> Any:
    """Sends one request in the one-shot form and returns the decoded reply (None when there is none, as for Kill)."""
    _check_endpoint(host, port, timeout)
    return _one_shot(host, port, _encode(request), timeout)


def _one_shot(host: str, port: int, data: bytes, timeout: float) -> Any:
    with _connect(host, port, timeout) as sock:
        try:
            sock.sendall(data)
            sock.shutdown(socket.SHUT_WR)
            chunks: list[bytes] = []
            size = 0
            deadline = time.monotonic() + timeout
            while True:
                chunk = _recv_before(sock, deadline)
                if not chunk:
                    break
                chunks.append(chunk)
                size += len(chunk)
                if size > _MAX_REPLY_BYTES:
                    raise AtrgenError(f"reply from {host}:{port} exceeds {_MAX_REPLY_BYTES} bytes")
        except socket.timeout as exc:
            raise AtrgenError(f"no reply from the solver server at {host}:{port} within {timeout} s") from exc
        except OSError as exc:
            raise AtrgenError(f"connection to the solver server at {host}:{port} failed: {exc}") from exc
    data = b"".join(chunks)
    if not data.strip():
        return None
    return _decode(data)


def solve_one_shot(
    host: str,
    port: int,
    parameter: ArrayLike,
    initial_guess: ArrayLike | None = None,
    initial_y: ArrayLike | None = None,
    initial_penalty: float | None = None,
    timeout: float = 5.0,
) -> SolveResult:
    """One `Run` in the Optimization Engine one-shot form (a fresh connection, so no warm start)."""
    data = _run_line(_run_fields(parameter, initial_guess, initial_y, initial_penalty, None))
    _check_endpoint(host, port, timeout)
    start = time.perf_counter()
    reply = _one_shot(host, port, data, timeout)
    round_trip_ms = (time.perf_counter() - start) * 1000.0
    if not isinstance(reply, dict):
        raise AtrgenError(f"malformed reply from the solver server: {reply!r:.300}")
    return SolveResult.from_reply(reply, round_trip_ms)


class SolverClient:
    """One persistent line-mode connection to a solver server.

    The server keeps the previous solution, multipliers and penalty of this connection as the warm start
    of the next `solve`; `reconnect()` starts afresh. Use as a context manager, or call `close()`.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8333,
        timeout: float = 5.0,
        *,
        dimensions: Mapping[str, int] | None = None,
        poll_s: float = 0.0005,
    ) -> None:
        _check_endpoint(host, port, timeout)
        if not (isinstance(poll_s, (int, float)) and math.isfinite(poll_s) and 0 <= poll_s <= 1):
            raise ConfigError(f"poll_s = {poll_s!r}: expected seconds in [0, 1] (0 never busy-polls)")
        #: How long a reply is busy-polled for before the client blocks in recv (see `_poll_line`).
        self.poll_s = float(poll_s)
        self.host = host
        self.port = port
        self.timeout = float(timeout)
        #: `n_p`, `n_u`, `n_f1` when known (`SolverServer.client()` sets them): lengths are then checked before sending.
        self.dimensions = _check_dimensions(dimensions)
        self._sock: socket.socket | None = None
        self._buffer = bytearray()
        self._connect()

    def _connect(self) -> None:
        self._sock = _connect(self.host, self.port, self.timeout)
        self._buffer.clear()

    def __enter__(self) -> SolverClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Closes the connection (idempotent)."""
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def reconnect(self) -> None:
        """A new connection: the server forgets this client's warm start."""
        self.close()
        self._connect()

    def _fail(self, message: str, cause: BaseException | None = None) -> AtrgenError:
        # After a timeout or a broken stream the reply order is unknown: drop the connection.
        self.close()
        error = AtrgenError(f"{message} (solver server {self.host}:{self.port}; the connection was closed)")
        error.__cause__ = cause
        return error

    def _send(self, request: dict[str, Any]) -> None:
        self._send_line(_encode(request) + b"\n")

    def _send_line(self, line: bytes) -> None:
        if self._sock is None:
            raise AtrgenError(f"the connection to {self.host}:{self.port} is closed")
        try:
            self._sock.sendall(line)
        except OSError as exc:
            raise self._fail(f"sending the request failed: {exc}", exc) from exc

    def _take_line(self) -> bytes | None:
        end = self._buffer.find(b"\n")
        if end < 0:
            return None
        line = bytes(self._buffer[:end])
        del self._buffer[: end + 1]
        return line

    def _poll_line(self) -> bytes | None:
        """The reply if it arrives within `poll_s`, read without blocking; None to go on with blocking reads.

        A solve takes tens of microseconds. Blocking in recv lets this CPU idle, and waking it again when
        the reply lands costs about as much again on a virtual machine (50-100 us measured here), so a
        short busy-poll cuts the round trip; past `poll_s` the client blocks as usual.
        """
        sock = self._sock
        if self.poll_s <= 0 or sock is None:
            return None
        until = time.perf_counter() + self.poll_s
        sock.setblocking(False)
        try:
            while True:
                try:
                    chunk = sock.recv(1 << 16)
                except (BlockingIOError, InterruptedError):
                    if time.perf_counter() >= until:
                        return None
                    continue
                except OSError as exc:
                    raise self._fail(f"receiving the reply failed: {exc}", exc) from exc
                if not chunk:
                    return None  # the blocking path reports the close (and any last error reply)
                self._buffer += chunk
                line = self._take_line()
                if line is not None:
                    return line
                if len(self._buffer) > _MAX_REPLY_BYTES:
                    raise self._fail(f"reply exceeds {_MAX_REPLY_BYTES} bytes")
        finally:
            if self._sock is not None:
                self._sock.settimeout(self.timeout)

    def _receive_line(self) -> bytes:
        # One deadline for the whole reply: a server trickling bytes must not reset the timeout forever.
        deadline = time.monotonic() + self.timeout
        line = self._take_line()
        if line is None:
            line = self._poll_line()
        if line is not None:
            return line
        while True:
            line = self._take_line()
            if line is not None:
                return line
            if self._sock is None:
                raise AtrgenError(f"the connection to {self.host}:{self.port} is closed")
            try:
                chunk = _recv_before(self._sock, deadline)
                self._sock.settimeout(self.timeout)
            except socket.timeout as exc:
                raise self._fail(f"no reply within {self.timeout} s", exc) from exc
            except OSError as exc:
                raise self._fail(f"receiving the reply failed: {exc}", exc) from exc
            if not chunk:
                pending = bytes(self._buffer)
                self.close()
                if pending.strip():
                    # The server's last word before closing (e.g. "request too large") has no newline.
                    _decode(pending)
                raise AtrgenError(f"the solver server {self.host}:{self.port} closed the connection")
            self._buffer += chunk
            if len(self._buffer) > _MAX_REPLY_BYTES:
                raise self._fail(f"reply exceeds {_MAX_REPLY_BYTES} bytes")

    def request(self, request: dict[str, Any]) -> Any:
        """Sends any request and returns the decoded reply (SolverError on an error reply)."""
        self._send(request)
        return _decode(self._receive_line())

    def solve(
        self,
        parameter: ArrayLike,
        initial_guess: ArrayLike | None = None,
        initial_y: ArrayLike | None = None,
        initial_penalty: float | None = None,
    ) -> SolveResult:
        """Solves for `parameter`; omitted initial values default to this connection's previous solve."""
        line = _run_line(_run_fields(parameter, initial_guess, initial_y, initial_penalty, self.dimensions)) + b"\n"
        start = time.perf_counter()
        self._send_line(line)
        reply = _decode(self._receive_line())
        round_trip_ms = (time.perf_counter() - start) * 1000.0
        if not isinstance(reply, dict):
            raise AtrgenError(f"malformed reply from the solver server: {reply!r:.300}")
        return SolveResult.from_reply(reply, round_trip_ms)

    def ping(self) -> bool:
        """True when the server answers `{"Pong": 1}`."""
        reply = self.request({"Ping": 1})
        if reply != {"Pong": 1}:
            raise AtrgenError(f"unexpected reply to Ping: {reply!r:.300}")
        return True

    def kill(self) -> None:
        """Stops the server; returns once it closed this connection."""
        self._send({"Kill": 1})
        sock = self._sock
        try:
            while sock is not None and sock.recv(1 << 16):
                pass
        except OSError:
            pass
        self.close()


def parse_listening_line(line: str) -> tuple[str, int]:
    """`listening on 127.0.0.1:8333` -> ("127.0.0.1", 8333); `[::1]:PORT` gives "::1"."""
    text = line.strip()
    if not text.startswith(LISTENING_PREFIX):
        raise AtrgenError(f"expected the server's first stdout line to start with {LISTENING_PREFIX!r}, got {line!r}")
    address = text[len(LISTENING_PREFIX) :]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise AtrgenError(f"cannot read HOST:PORT from the server's first stdout line {line!r}")
    return host.strip("[]"), int(port)


def find_server_binary(crate_dir_or_binary: str | os.PathLike[str]) -> Path:
    """The built server of a crate (`DIR/bin/NAME-server`), or the given binary itself."""
    path = Path(crate_dir_or_binary)
    if path.is_dir():
        manifest = path / "atrgen.json"
        if manifest.is_file():
            try:
                name = json.loads(manifest.read_text(encoding="utf-8")).get("name")
            except (OSError, ValueError):
                name = None
            if isinstance(name, str) and (path / "bin" / f"{name}-server").is_file():
                return path / "bin" / f"{name}-server"
        candidates = sorted((path / "bin").glob("*-server")) if (path / "bin").is_dir() else []
        if len(candidates) == 1:
            return candidates[0]
        if not candidates:
            raise ConfigError(f"no built server in {path / 'bin'}: expected bin/NAME-server (run `atrgen build` first)")
        raise ConfigError(f"several servers in {path / 'bin'}: {[c.name for c in candidates]}; pass the binary itself")
    if path.is_file():
        if not os.access(path, os.X_OK):
            raise ConfigError(f"server binary {path} is not executable")
        _check_runs_here(path)
        return path
    raise ConfigError(f"{path}: expected a built crate directory or a server binary; it does not exist")


def _check_runs_here(binary: Path) -> None:
    """A cross-built server (bin/TRIPLE/) is for the robot: say so instead of `Exec format error`."""
    from atrgen.cross import ELF_MACHINES, elf_machine

    mine, theirs = elf_machine(Path(sys.executable).resolve()), elf_machine(binary)
    if mine is not None and theirs is not None and mine != theirs:
        raise ConfigError(f"server binary {binary} is built for {ELF_MACHINES.get(theirs, theirs)}, this machine "
                          f"is {ELF_MACHINES.get(mine, mine)}: copy it to the robot (`atrgen build --bundle`)")


def _manifest_dimensions(crate_dir_or_binary: str | os.PathLike[str]) -> dict[str, int] | None:
    """`dimensions` of the crate's atrgen.json (for a binary, of the crate around `bin/`), or None."""
    path = Path(crate_dir_or_binary)
    crate = path if path.is_dir() else path.parent.parent
    try:
        dims = json.loads((crate / "atrgen.json").read_text(encoding="utf-8")).get("dimensions")
        return _check_dimensions(dims)
    except (OSError, ValueError, AttributeError):
        return None  # no manifest or an odd one: the server still checks every length


class SolverServer:
    """Runs a built server binary for the duration of a `with` block.

    Port 0 (the default) lets the server pick a free port; `server.port` tells which. The server's stderr
    is drained continuously (its last lines are in `stderr_tail()`), so it never blocks on a full pipe.
    """

    def __init__(
        self,
        crate_dir_or_binary: str | os.PathLike[str],
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        log_level: str = "warn",
        max_request_bytes: int | None = None,
        idle_timeout_s: float | None = None,
        request_timeout_s: float | None = None,
        max_connections: int | None = None,
        startup_timeout: float = 10.0,
        extra_args: Sequence[str] = (),
    ) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ConfigError(f"port = {port!r}: expected an integer in 0..65535 (0 picks a free port)")
        if log_level not in ("error", "warn", "info", "debug"):
            raise ConfigError(f"log_level = {log_level!r}: expected error, warn, info or debug")
        if not (math.isfinite(startup_timeout) and startup_timeout > 0):
            raise ConfigError(f"startup_timeout = {startup_timeout!r}: expected a positive number of seconds")
        self.binary = find_server_binary(crate_dir_or_binary)
        #: The crate's `dimensions` from its atrgen.json (None for a bare binary): `client()` checks lengths with them.
        self.dimensions = _manifest_dimensions(crate_dir_or_binary)
        self.host = host
        self.port = port
        self.startup_timeout = float(startup_timeout)
        args = [str(self.binary), "--host", host, "--port", str(port), "--log-level", log_level]
        for flag, value in (
            ("--max-request-bytes", max_request_bytes),
            ("--idle-timeout-s", idle_timeout_s),
            ("--request-timeout-s", request_timeout_s),
            ("--max-connections", max_connections),
        ):
            if value is not None:
                args += [flag, str(value)]
        self.args = args + list(extra_args)
        self.process: subprocess.Popen[bytes] | None = None
        self._stderr: collections.deque[str] = collections.deque(maxlen=200)
        self._stdout_lines: queue.Queue[str | None] = queue.Queue()
        self._threads: list[threading.Thread] = []
        self._listening = False  # only then may stop() send Kill to host:port

    # -- lifecycle ------------------------------------------------------------------------------------
    def __enter__(self) -> SolverServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def _drain(self, stream: Any, sink: Any, at_end: Any) -> None:
        for raw in iter(stream.readline, b""):
            sink(raw.decode("utf-8", errors="replace").rstrip("\n"))
        stream.close()
        at_end()

    def start(self) -> SolverServer:
        """Launches the binary and returns once it answers Ping (AtrgenError with its stderr otherwise)."""
        if self.process is not None:
            raise AtrgenError(f"server {self.binary} is already started")
        try:
            self.process = subprocess.Popen(
                self.args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE
            )
        except OSError as exc:
            raise AtrgenError(f"cannot start the server {self.binary}: {exc}") from exc
        assert self.process.stdout is not None and self.process.stderr is not None
        drains = (
            (self.process.stdout, self._stdout_lines.put, lambda: self._stdout_lines.put(None)),
            (self.process.stderr, self._stderr.append, lambda: None),
        )
        for stream, sink, at_end in drains:
            thread = threading.Thread(target=self._drain, args=(stream, sink, at_end), daemon=True)
            thread.start()
            self._threads.append(thread)
        deadline = time.monotonic() + self.startup_timeout
        try:
            line = self._first_line(deadline)
            self.host, self.port = parse_listening_line(line)
            self._listening = True
            self._wait_for_pong(deadline)
        except BaseException:
            self.stop()
            raise
        return self

    def _died(self, what: str) -> AtrgenError:
        time.sleep(0.05)  # let the drain thread catch the last stderr lines
        assert self.process is not None
        return AtrgenError(
            f"server {self.binary} {what} (exit code {self.process.poll()}); its stderr:\n{self.stderr_tail()}"
        )

    def _first_line(self, deadline: float) -> str:
        assert self.process is not None
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._died(f"did not print its address within {self.startup_timeout} s")
            try:
                line = self._stdout_lines.get(timeout=min(remaining, 0.1))
            except queue.Empty:
                if self.process.poll() is not None:
                    raise self._died("exited before listening") from None
                continue
            if line is None:
                try:  # stdout ends when the process does: tell which happened
                    self.process.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    raise self._died("closed stdout before listening") from None
                raise self._died("exited before listening")
            return line

    def _wait_for_pong(self, deadline: float) -> None:
        assert self.process is not None
        while True:
            if self.process.poll() is not None:
                raise self._died("exited during startup")
            try:
                if request_one_shot(self.host, self.port, {"Ping": 1}, timeout=1.0) == {"Pong": 1}:
                    return
            except AtrgenError:
                pass
            if time.monotonic() > deadline:
                raise self._died(f"did not answer Ping within {self.startup_timeout} s")
            time.sleep(0.02)

    def stop(self, timeout: float = 5.0) -> int | None:
        """Stops the server: Kill, then SIGTERM, then SIGKILL. Returns its exit code."""
        process = self.process
        if process is None:
            return None
        if process.poll() is None and self._listening:
            try:
                request_one_shot(self.host, self.port, {"Kill": 1}, timeout=1.0)
            except AtrgenError:
                pass
        # Without a Kill sent there is nothing to wait for: go straight to SIGTERM.
        steps = (None, process.terminate, process.kill) if self._listening else (process.terminate, process.kill)
        for escalate in steps:
            if escalate is not None and process.poll() is None:
                escalate()
            try:
                process.wait(timeout=timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        for thread in self._threads:
            thread.join(timeout=1.0)
        return process.returncode

    # -- information ----------------------------------------------------------------------------------
    @property
    def returncode(self) -> int | None:
        """The exit code once the server has ended, else None."""
        return None if self.process is None else self.process.poll()

    def stderr_tail(self, lines: int = 50) -> str:
        """The last `lines` lines the server wrote to stderr."""
        return "\n".join(list(self._stderr)[-lines:])

    def client(self, timeout: float = 5.0, *, poll_s: float = 0.0005) -> SolverClient:
        """A new persistent connection to this server (input lengths checked against the crate's dimensions)."""
        return SolverClient(self.host, self.port, timeout, dimensions=self.dimensions, poll_s=poll_s)
