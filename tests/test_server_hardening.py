"""Server hardening (#18): framing by the JSON value, whitespace cannot hold a connection, duplicate keys,
bounded memory under a malformed flood. The reproductions of the issue, as tests, on a real server."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from atrgen.bench.latency import formation_parameters
from atrgen.client import SolverServer

pytestmark = pytest.mark.cargo


def _one_shot(port: int, data: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=15.0) as sock:
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def _replies(raw: bytes) -> list[Any]:
    return [json.loads(line) for line in raw.splitlines() if line.strip()]


@pytest.fixture(scope="module")
def server(atr_formation_crate: Path):
    with SolverServer(atr_formation_crate, log_level="error") as running:
        yield running
    assert running.returncode == 0, running.stderr_tail()


@pytest.fixture(scope="module")
def p() -> list[float]:
    return formation_parameters(1, seed=3)[0].tolist()


def test_pretty_printed_one_shot_requests_get_one_answer(server: SolverServer, p: list[float]) -> None:
    assert _one_shot(server.port, b'{\n  "Ping": 1\n}') == b'{"Pong":1}'
    reply = _one_shot(server.port, json.dumps({"Run": {"parameter": p}}, indent=2).encode())
    assert json.loads(reply)["exit_status"] == "Converged"  # one document, not 118 errors


def test_documents_spanning_lines_and_several_per_line_are_answered_in_order(
    server: SolverServer, p: list[float]
) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=15.0) as sock:
        sock.sendall(
            b'{\n "Ping": 1\n}\n'
            + json.dumps({"Run": {"parameter": p}}, indent=1).encode()
            + b'\n{"Ping":1} {"Jump":1}\n{"Ping":1}\n'
        )
        got, buffer = [], b""
        while len(got) < 5:
            buffer += sock.recv(65536)
            *lines, buffer = buffer.split(b"\n")
            got += [json.loads(line) for line in lines]
    assert got[0] == {"Pong": 1} and got[1]["exit_status"] == "Converged" and got[2] == {"Pong": 1}
    assert got[3]["code"] == 1000 and "unknown request 'Jump'" in got[3]["message"]
    assert got[4] == {"Pong": 1}


def test_a_broken_line_is_answered_at_once_and_the_next_line_still_served(server: SolverServer) -> None:
    with socket.create_connection(("127.0.0.1", server.port), timeout=15.0) as sock:
        sock.sendall(b'{oops\n{"Ping":1}\n')
        raw = b""
        while raw.count(b"\n") < 2:
            raw += sock.recv(65536)
    first, second = _replies(raw)
    assert first["code"] == 1000 and first["message"].startswith("malformed JSON: key must be a string")
    assert second == {"Pong": 1}


@pytest.mark.parametrize(
    "body, message",
    [
        ('{"Run":{"parameter":[1,2,3,4,5],"parameter":%s}}', "duplicate key 'parameter' in Run"),
        ('{"Run":{"parameter":%s,"initial_penalty":5,"initial_penalty":-1}}', "duplicate key 'initial_penalty' in Run"),
        ('{"Run":{"parameter":%s},"Run":{"parameter":%s}}', "duplicate key 'Run' in the request"),
    ],
)
def test_duplicate_keys_are_a_1000_naming_the_key(
    server: SolverServer, p: list[float], body: str, message: str
) -> None:
    text = body.replace("%s", json.dumps(p))
    reply = json.loads(_one_shot(server.port, text.encode()))
    assert reply == {"type": "Error", "code": 1000, "message": message}


def test_a_trickle_of_whitespace_is_closed_within_the_request_timeout(atr_formation_crate: Path) -> None:
    with SolverServer(atr_formation_crate, log_level="error", request_timeout_s=0.5, idle_timeout_s=300) as srv:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=15.0) as sock:
            started = time.monotonic()
            reply = b""
            for _ in range(200):  # a space every 20 ms: each byte used to restart the idle timer
                try:
                    sock.sendall(b" ")
                except OSError:
                    break
                time.sleep(0.02)
                sock.setblocking(False)
                try:
                    chunk = sock.recv(65536)
                    reply += chunk
                    if not chunk or reply.endswith(b"\n"):
                        break
                except BlockingIOError:
                    pass
                finally:
                    sock.setblocking(True)
            elapsed = time.monotonic() - started
            try:  # the rest of the reply, if the close came between two probes
                while not reply.endswith(b"\n") and (chunk := sock.recv(65536)):
                    reply += chunk
            except OSError:
                pass
        # Bounded, not timed: closed long before the 4 s of trickle (and the 300 s idle timeout).
        assert elapsed < 4.0, elapsed
        assert json.loads(reply.splitlines()[0])["message"].startswith("request timed out")


def _peak_rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM in /proc/PID/status")


@pytest.mark.parametrize("kind, bound_mib", [("malformed", 64), ("wrong-type", 64), ("valid", 32)])
def test_peak_memory_under_a_flood_of_64_clients(
    atr_formation_crate: Path, p: list[float], kind: str, bound_mib: int
) -> None:
    """64 clients at once: ~1 MiB of malformed JSON each (a syntax fault somewhere, or a wrong type at the end),
    or a stream of valid Runs each; the server's VmHWM bounded."""
    rng = np.random.default_rng(5)
    if kind == "malformed":
        numbers = ",".join(["0.5"] * 250_000)
        payloads = []
        for i in range(64):
            text = bytearray(f'{{"Run":{{"parameter":[{numbers}]}}}}'.encode())
            at = int(rng.integers(100, len(text) - 100))
            text[at] = ord("x") if i % 2 else ord("{")  # a syntax fault somewhere in the megabyte
            payloads.append(bytes(text))
    elif kind == "wrong-type":  # well-formed JSON, the fault at the very end: all of it must be read
        numbers = ",".join(["0.5"] * 250_000)
        payloads = [f'{{"Run":{{"parameter":[{numbers},"x"]}}}}'.encode() for _ in range(64)]
    else:
        line = json.dumps({"Run": {"parameter": p}}).encode() + b"\n"
        payloads = [line * 20 for _ in range(64)]
    args = ["--max-connections-per-peer", "64"]  # all 64 clients are 127.0.0.1
    with SolverServer(atr_formation_crate, log_level="error", extra_args=args) as srv:
        assert srv.process is not None
        errors: list[BaseException] = []

        def client(data: bytes) -> None:
            try:
                reply = _one_shot(srv.port, data)
                assert reply and all("code" in r or "solution" in r for r in _replies(reply)), reply[:200]
            except BaseException as err:  # noqa: BLE001 - reported below
                errors.append(err)

        threads = [threading.Thread(target=client, args=(d,)) for d in payloads]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        peak = _peak_rss_kib(srv.process.pid)
    assert not errors, errors[:3]
    assert peak <= bound_mib * 1024, f"peak resident {peak / 1024:.1f} MiB > {bound_mib} MiB"


def test_no_kill_refuses_kill_and_keeps_serving(atr_formation_crate: Path) -> None:
    srv = SolverServer(atr_formation_crate, log_level="error", extra_args=["--no-kill"]).start()
    try:
        reply = json.loads(_one_shot(srv.port, b'{"Kill":1}'))
        assert reply == {"type": "Error", "code": 1000, "message": "Kill is disabled on this server (--no-kill)"}
        assert _one_shot(srv.port, b'{"Ping":1}') == b'{"Pong":1}'
        assert srv.process is not None and srv.process.poll() is None
        srv.process.terminate()  # SIGTERM still stops it, with exit code 0
        assert srv.process.wait(timeout=10) == 0
    finally:
        srv.stop()


def test_one_peer_cannot_hold_every_slot(atr_formation_crate: Path) -> None:
    args = ["--max-connections-per-peer", "2"]
    with SolverServer(atr_formation_crate, log_level="error", max_connections=8, extra_args=args) as srv:
        held = [socket.create_connection(("127.0.0.1", srv.port), timeout=15.0) for _ in range(2)]
        try:
            for sock in held:
                sock.sendall(b'{"Ping":1}\n')
                assert sock.recv(100) == b'{"Pong":1}\n'
            refused = json.loads(_one_shot(srv.port, b'{"Ping":1}'))
            assert refused == {
                "type": "Error",
                "code": 1000,
                "message": "server busy: 2 connections open from 127.0.0.1, the limit per peer is 2",
            }
        finally:
            for sock in held:
                sock.close()
