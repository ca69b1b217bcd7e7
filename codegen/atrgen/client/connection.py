"""Connections to a running solver server: `SolverClient` (persistent line mode) and the one-shot form.

`SolverClient` keeps one connection (one JSON request per line, one reply per line), the fast path
for closed loops, which carries the server's per-connection warm start. `solve_one_shot` speaks the
Optimization Engine one-shot form (send, half-close, read to the end).
"""

from __future__ import annotations

import math
import re
import socket
import time
from collections.abc import Mapping
from types import TracebackType
from typing import Any

from numpy.typing import ArrayLike

from atrgen.client.protocol import (
    MAX_REPLY_BYTES,
    ErrorCode,
    SolveResult,
    check_dimensions,
    decode_reply,
    encode_request,
    run_fields,
    run_line,
)
from atrgen.errors import AtrgenError, ConfigError, SolverError

__all__ = ["SolverClient", "request_one_shot", "solve_one_shot"]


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
        raise TimeoutError("deadline passed")
    sock.settimeout(remaining)
    return sock.recv(1 << 16)


def request_one_shot(host: str, port: int, request: dict[str, Any], timeout: float = 5.0) -> Any:
    """Sends one request in the one-shot form and returns the decoded reply (None when there is none, as for Kill)."""
    _check_endpoint(host, port, timeout)
    return _one_shot(host, port, encode_request(request), timeout)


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
                if size > MAX_REPLY_BYTES:
                    raise AtrgenError(f"reply from {host}:{port} exceeds {MAX_REPLY_BYTES} bytes")
        except TimeoutError as exc:
            raise AtrgenError(f"no reply from the solver server at {host}:{port} within {timeout} s") from exc
        except OSError as exc:
            raise AtrgenError(f"connection to the solver server at {host}:{port} failed: {exc}") from exc
    data = b"".join(chunks)
    if not data.strip():
        return None
    return decode_reply(data)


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
    data = run_line(run_fields(parameter, initial_guess, initial_y, initial_penalty, None))
    _check_endpoint(host, port, timeout)
    start = time.perf_counter()
    reply = _one_shot(host, port, data, timeout)
    round_trip_ms = (time.perf_counter() - start) * 1000.0
    if not isinstance(reply, dict):
        raise AtrgenError(f"malformed reply from the solver server: {reply!r:.300}")
    return SolveResult.from_reply(reply, round_trip_ms)


class SolverClient:
    """One persistent line-mode connection to a solver server.

    The server keeps the previous solution and multipliers of this connection (and the penalty, for a
    problem without ALM constraints) as the warm start of the next `solve`; `reconnect()` starts
    afresh. Use as a context manager, or call `close()`.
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
        self.dimensions = check_dimensions(dimensions)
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
        self._send_line(encode_request(request) + b"\n")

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
                if len(self._buffer) > MAX_REPLY_BYTES:
                    raise self._fail(f"reply exceeds {MAX_REPLY_BYTES} bytes")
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
            except TimeoutError as exc:
                raise self._fail(f"no reply within {self.timeout} s", exc) from exc
            except OSError as exc:
                raise self._fail(f"receiving the reply failed: {exc}", exc) from exc
            if not chunk:
                pending = bytes(self._buffer)
                self.close()
                if pending.strip():
                    # The server's last word before closing (e.g. "request too large") has no newline.
                    decode_reply(pending)
                raise AtrgenError(f"the solver server {self.host}:{self.port} closed the connection")
            self._buffer += chunk
            if len(self._buffer) > MAX_REPLY_BYTES:
                raise self._fail(f"reply exceeds {MAX_REPLY_BYTES} bytes")

    def request(self, request: dict[str, Any]) -> Any:
        """Sends any request and returns the decoded reply (SolverError on an error reply)."""
        self._send(request)
        return decode_reply(self._receive_line())

    def solve(
        self,
        parameter: ArrayLike,
        initial_guess: ArrayLike | None = None,
        initial_y: ArrayLike | None = None,
        initial_penalty: float | None = None,
    ) -> SolveResult:
        """Solves for `parameter`; omitted initial values default to this connection's previous solve."""
        line = run_line(run_fields(parameter, initial_guess, initial_y, initial_penalty, self.dimensions)) + b"\n"
        start = time.perf_counter()
        self._send_line(line)
        reply = decode_reply(self._receive_line())
        round_trip_ms = (time.perf_counter() - start) * 1000.0
        if not isinstance(reply, dict):
            raise AtrgenError(f"malformed reply from the solver server: {reply!r:.300}")
        return SolveResult.from_reply(reply, round_trip_ms)

    def expected_parameter_length(self) -> int | None:
        """How many parameters the server's problem takes: its 3003 reply to an empty `parameter` says so.

        None when the reply does not tell (a server that is not atrgen's). Resets this connection's
        warm start, as any failed request leaves it.
        """
        try:
            self.request({"Run": {"parameter": []}})
        except SolverError as err:
            match = re.search(r"expected (\d+)", err.message)
            if err.code == ErrorCode.PARAMETER_LENGTH and match:
                return int(match.group(1))
            raise
        return None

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
