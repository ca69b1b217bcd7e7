"""Run a built solver server binary as a child process: `SolverServer`, and `find_server_binary`.

`SolverServer` starts `crate_dir/bin/NAME-server` (never `cargo run`), reads the port it bound from
the first line of its stdout and stops it on exit.
"""

from __future__ import annotations

import collections
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from atrgen.client.connection import SolverClient, request_one_shot
from atrgen.client.protocol import check_dimensions, parse_listening_line
from atrgen.errors import AtrgenError, ConfigError

__all__ = ["SolverServer", "find_server_binary"]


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
        raise ConfigError(
            f"server binary {binary} is built for {ELF_MACHINES.get(theirs, theirs)}, this machine "
            f"is {ELF_MACHINES.get(mine, mine)}: copy it to the robot (`atrgen build --bundle`)"
        )


def _manifest_dimensions(crate_dir_or_binary: str | os.PathLike[str]) -> dict[str, int] | None:
    """`dimensions` of the crate's atrgen.json (for a binary, of the crate around `bin/`), or None."""
    path = Path(crate_dir_or_binary)
    crate = path if path.is_dir() else path.parent.parent
    try:
        dims = json.loads((crate / "atrgen.json").read_text(encoding="utf-8")).get("dimensions")
        return check_dimensions(dims)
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
