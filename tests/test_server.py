"""End-to-end tests of the generated TCP/JSON server (the built two-ATR crate, real binary, port 0).

The reference for every solution is the same crate's `Solver` called in process by a small Rust program
(built once per session next to the crate); replies must equal it bit for bit, warm starts included.
"""

from __future__ import annotations

import json
import re
import signal
import socket
import struct
import subprocess
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from atrgen.bench.latency import formation_parameters
from atrgen.client import SolverClient, SolveResult, SolverServer, request_one_shot, solve_one_shot
from atrgen.errors import SolverError

pytestmark = pytest.mark.cargo

REFERENCE_MAIN = textwrap.dedent(
    """\
    //! Reads `cold|warm HEX..` lines (parameter as f64 bit patterns) and solves each in process,
    //! cold = a fresh Solver from zeros, warm = the previous solution and multipliers (and the previous
    //! penalty for a problem without F1) through `solve_continued`, exactly as the server does per
    //! connection; prints
    //! `ITERS EXIT HEX..` (solution bit patterns).
    use std::io::{self, BufRead, Write};

    fn main() {
        let stdin = io::stdin();
        let stdout = io::stdout();
        let mut out = io::BufWriter::new(stdout.lock());
        let mut solver = {crate}::new_solver().expect("solver");
        let mut u = vec![0.0; {crate}::NUM_DECISION_VARIABLES];
        let mut y: Vec<f64> = Vec::new();
        let mut c: Option<f64> = None;
        for line in stdin.lock().lines() {
            let line = line.expect("stdin");
            let mut words = line.split_whitespace();
            let warm = match words.next() {
                Some("cold") => false,
                Some("warm") => true,
                other => panic!("bad mode {other:?}"),
            };
            let p: Vec<f64> = words
                .map(|w| f64::from_bits(u64::from_str_radix(w, 16).expect("hex")))
                .collect();
            if !warm {
                solver = {crate}::new_solver().expect("solver");
                u.iter_mut().for_each(|x| *x = 0.0);
            }
            let y0 = if warm { Some(&y[..]) } else { None };
            let c0 = if warm && {crate}::NUM_F1 == 0 { c } else { None };
            let status = if warm {
                solver.solve_continued(&p, &mut u, y0, c0)
            } else {
                solver.solve(&p, &mut u, y0, c0)
            }
            .expect("solve");
            y = solver.multipliers().to_vec();
            c = Some(status.penalty);
            write!(out, "{} {}", status.num_inner_iterations, status.exit_status).expect("out");
            for x in &u {
                write!(out, " {:016x}", x.to_bits()).expect("out");
            }
            writeln!(out).expect("out");
        }
    }
    """
)


def _bits(a: Any) -> list[int]:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64).tolist()


# -- fixtures ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def crate(atr_formation_crate: Path) -> Path:
    return atr_formation_crate


@pytest.fixture(scope="session")
def dims(crate: Path) -> dict[str, int]:
    return json.loads((crate / "atrgen.json").read_text())["dimensions"]


@pytest.fixture(scope="session")
def reference(
    crate: Path, tmp_path_factory: pytest.TempPathFactory, require_cargo: str, cargo_target_dir: Path
) -> Callable:
    """`reference(chains)` -> per chain, [(iterations, exit_status, solution)] of the in-process solves."""
    manifest = json.loads((crate / "atrgen.json").read_text())
    name = manifest["name"]
    root = tmp_path_factory.mktemp("reference")
    (root / "src").mkdir()
    cargo_toml = (crate / "Cargo.toml").read_text()
    profile = cargo_toml[cargo_toml.index("[profile.release]") :].split("\n\n")[0]
    (root / "Cargo.toml").write_text(
        f'[package]\nname = "reference"\nversion = "0.1.0"\nedition = "2021"\n\n'
        f'[dependencies]\n{name} = {{ path = "{crate}" }}\n\n{profile}\n\n[workspace]\n'
    )
    (root / "src" / "main.rs").write_text(REFERENCE_MAIN.replace("{crate}", name))
    subprocess.run([require_cargo, "build", "--release", "--quiet"], cwd=root, check=True)
    binary = cargo_target_dir / "release" / "reference"

    def run(chains: list[np.ndarray]) -> list[list[tuple[int, str, list[int]]]]:
        lines = []
        for chain in chains:
            for i, p in enumerate(chain):
                lines.append(("warm " if i else "cold ") + " ".join(f"{b:016x}" for b in _bits(p)))
        out = subprocess.run(
            [str(binary)], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True, timeout=300
        ).stdout.splitlines()
        results, k = [], 0
        for chain in chains:
            rows = []
            for _ in chain:
                iters, status, *hexes = out[k].split()
                rows.append((int(iters), status, [int(h, 16) for h in hexes]))
                k += 1
            results.append(rows)
        return results

    return run


@pytest.fixture(scope="module")
def server(crate: Path) -> Iterator[SolverServer]:
    with SolverServer(crate, log_level="warn") as running:
        yield running
    assert running.returncode == 0, running.stderr_tail()


@pytest.fixture(scope="module")
def params() -> np.ndarray:
    return formation_parameters(40, seed=7)


@pytest.fixture(scope="module")
def cold(reference: Callable, params: np.ndarray) -> tuple[int, str, list[int]]:
    """The cold in-process solve of params[0]: what a fresh connection's first Run must return."""
    return reference([params[:1]])[0][0]


def _same(result: SolveResult, expected: tuple[int, str, list[int]]) -> bool:
    return (result.num_inner_iterations, result.exit_status, _bits(result.solution)) == expected


class Line:
    """A raw line-mode connection for sending arbitrary bytes."""

    def __init__(self, port: int, timeout: float = 10.0) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.buffer = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> bytes:
        while b"\n" not in self.buffer:
            chunk = self.sock.recv(65536)
            if not chunk:
                rest, self.buffer = self.buffer, b""
                return rest
            self.buffer += chunk
        line, _, self.buffer = self.buffer.partition(b"\n")
        return line

    def ask(self, data: bytes) -> Any:
        self.send(data)
        return json.loads(self.line())

    def closed(self) -> bool:
        """True once the server closed its side (reads end of stream)."""
        return self.line() == b"" and self.sock.recv(1) == b""

    def close(self) -> None:
        self.sock.close()


def _run_line(p: np.ndarray, **extra: Any) -> bytes:
    return json.dumps({"Run": {"parameter": p.tolist(), **extra}}).encode() + b"\n"


def _one_shot_raw(port: int, data: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", port), timeout=10.0) as sock:
        sock.sendall(data)
        sock.shutdown(socket.SHUT_WR)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


# -- the protocol ------------------------------------------------------------------------------------------
def test_ping_in_both_forms(server: SolverServer) -> None:
    with SolverClient("127.0.0.1", server.port) as client:
        assert client.ping()
        assert client.ping()
    assert _one_shot_raw(server.port, b'{"Ping":1}') == b'{"Pong":1}'
    assert request_one_shot("127.0.0.1", server.port, {"Ping": 1}) == {"Pong": 1}


def test_reply_has_exactly_the_optimization_engine_fields(server: SolverServer, params: np.ndarray) -> None:
    reply = json.loads(_one_shot_raw(server.port, json.dumps({"Run": {"parameter": params[0].tolist()}}).encode()))
    assert list(reply) == [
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
    ]
    assert reply["exit_status"] in ("Converged", "NotConvergedIterations", "NotConvergedOutOfTime")


def test_run_equals_the_in_process_solve_bit_for_bit(
    server: SolverServer, reference: Callable, params: np.ndarray, cold: tuple
) -> None:
    expected = reference([params[:20]])[0]
    with SolverClient("127.0.0.1", server.port) as client:
        got = [client.solve(p) for p in params[:20]]  # one connection: a warm-started chain
    for i, (result, exp) in enumerate(zip(got, expected, strict=True)):
        assert _same(result, exp), f"request {i}: server and in-process solve differ"
    assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold)
    assert got[0].exit_status == "Converged"


def test_warm_start_lowers_the_iteration_count_and_explicit_fields_override(
    server: SolverServer, dims: dict, params: np.ndarray, cold: tuple, crate: Path
) -> None:
    initial_penalty = json.loads((crate / "atrgen.json").read_text())["solver_settings"]["initial_penalty"]
    with SolverClient("127.0.0.1", server.port) as client:
        first = client.solve(params[0])
        second = client.solve(params[0])
        assert second.num_inner_iterations < first.num_inner_iterations
        # Explicit initial values replace the warm start: back to the cold solve, bit for bit.
        again = client.solve(
            params[0],
            initial_guess=np.zeros(dims["n_u"]),
            initial_y=np.zeros(dims["n_f1"]),
            initial_penalty=initial_penalty,
        )
    assert _same(first, cold) and _same(again, cold)
    with SolverClient("127.0.0.1", server.port) as fresh:  # a new connection starts cold
        assert _same(fresh.solve(params[0]), cold)


# -- every error, and the server keeps serving afterwards -----------------------------------------------
def _error(code: int, message: str) -> dict[str, Any]:
    return {"type": "Error", "code": code, "message": message}


def _bad_requests(dims: dict, p: np.ndarray) -> list[tuple[bytes, int, str]]:
    """(request bytes without newline, code, exact message or message prefix ending in '...')."""
    n_p, n_u, n_y = dims["n_p"], dims["n_u"], dims["n_f1"]
    run = lambda **body: json.dumps({"Run": body}).encode()  # noqa: E731
    return [
        (run(parameter=[0.0] * 5), 3003, f"wrong length of parameter: provided 5, expected {n_p}"),
        (
            run(parameter=p.tolist(), initial_guess=[0.0] * 3),
            1600,
            f"wrong length of initial_guess: provided 3, expected {n_u}",
        ),
        (
            run(parameter=p.tolist(), initial_lagrange_multipliers=[0.0] * (n_y + 2)),
            1700,
            f"wrong length of initial_lagrange_multipliers: provided {n_y + 2}, expected {n_y}",
        ),
        # A huge parameter overflows the cost (a huge initial guess no longer does: it is projected onto U).
        (run(parameter=[1e300] * n_p), 2000, "solver failed: non-finite ..."),
        (b'{"Run":{"parameter":[1,2', 1000, "malformed JSON: the request ended before the document was complete ..."),
        (b'{"Run" "parameter"}', 1000, "malformed JSON: expected `:` at line 1 column 8"),
        (b'{"Run":{"parameter":[0.5\xff]}}', 1000, "request is not valid UTF-8: invalid byte at offset 24"),
        (
            b'{"Run":{"parameter":[NaN]}}',
            1000,
            "non-finite number literal at line 1 column 22: "
            "JSON numbers must be finite (NaN and Infinity are not JSON)",
        ),
        (b'{"Run":{"parameter":[1,-Infinity]}}', 1000, "non-finite number literal at line 1 column ..."),
        (b'{"Run":{"parameter":[1e999]}}', 1000, "non-finite number in the request (number out of range ..."),
        (
            b'{"Run":{"parameter":"abc"}}',
            1000,
            "wrong type of 'parameter': expected an array of numbers, found a string",
        ),
        (b'{"Run":{"parameter":[1,true]}}', 1000, "wrong type of 'parameter[1]': expected a number, found a boolean"),
        (
            run(parameter=p.tolist(), initial_penalty="high"),
            1000,
            "wrong type of 'initial_penalty': expected a number, found a string",
        ),
        (
            run(parameter=p.tolist(), initial_penalty=-1.0),
            1000,
            "invalid 'initial_penalty': provided -1, expected a positive finite number",
        ),
        (
            run(parameter=p.tolist(), initial_y=[]),
            1000,
            "unknown field 'initial_y' in Run: "
            "expected parameter, initial_guess, initial_lagrange_multipliers or initial_penalty",
        ),
        (b'{"Run":{}}', 1000, "missing field 'parameter' in Run"),
        (b'{"Run":[1,2]}', 1000, "wrong type of 'Run': expected an object with a 'parameter' array, found an array"),
        (b'{"Solve":1}', 1000, "unknown request 'Solve': expected Run, Ping or Kill"),
        (
            b'{"Ping":1,"Run":{}}',
            1000,
            'a request is an object with exactly one key (Run, Ping or Kill), found 2 keys ["Ping", "Run"]',
        ),
        (
            b"[1,2,3]",
            1000,
            "wrong type of request: expected an object with one key (Run, Ping or Kill), found an array",
        ),
        (b"42", 1000, "wrong type of request: expected an object with one key (Run, Ping or Kill), found a number"),
    ]


def _check_error(reply: Any, code: int, message: str) -> None:
    assert set(reply) == {"type", "code", "message"} and reply["type"] == "Error"
    assert reply["code"] == code, reply
    if message.endswith("..."):
        assert reply["message"].startswith(message[:-3]), reply["message"]
    else:
        assert reply["message"] == message


def test_every_error_in_line_mode_then_a_valid_run(
    server: SolverServer, dims: dict, params: np.ndarray, cold: tuple
) -> None:
    for data, code, message in _bad_requests(dims, params[0]):
        if data == b'{"Run":{"parameter":[1,2':
            continue  # in line mode a document may span lines: this one waits for its next line (#18)
        conn = Line(server.port)
        try:
            _check_error(conn.ask(data + b"\n"), code, message)
            # Same connection, no successful Run yet: the next Run is the cold solve.
            reply = conn.ask(_run_line(params[0]))
            assert (reply["num_inner_iterations"], reply["exit_status"], _bits(reply["solution"])) == cold, data
        finally:
            conn.close()


def test_every_error_in_one_shot_form_then_a_valid_run(
    server: SolverServer, dims: dict, params: np.ndarray, cold: tuple
) -> None:
    for data, code, message in _bad_requests(dims, params[0]):
        _check_error(json.loads(_one_shot_raw(server.port, data)), code, message)
        assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold), data


def test_client_raises_solver_error_with_code_and_message(server: SolverServer, dims: dict) -> None:
    with SolverClient("127.0.0.1", server.port) as client:
        with pytest.raises(SolverError) as err:
            client.solve(np.zeros(dims["n_p"] + 1))
        assert (err.value.code, err.value.message) == (
            3003,
            f"wrong length of parameter: provided {dims['n_p'] + 1}, expected {dims['n_p']}",
        )
        assert client.ping()  # the connection stays usable after an error reply


def test_truncated_requests_then_disconnect_do_not_hurt_the_server(
    server: SolverServer, params: np.ndarray, cold: tuple
) -> None:
    keeper = Line(server.port)  # a connection open across the abuse must keep working
    try:
        assert keeper.ask(b'{"Ping":1}\n') == {"Pong": 1}
        half = _run_line(params[0])[:200]
        for reset in (False, True):
            sock = socket.create_connection(("127.0.0.1", server.port), timeout=10.0)
            if reset:  # close with RST instead of FIN
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            sock.sendall(half)
            sock.close()
        sock = socket.create_connection(("127.0.0.1", server.port), timeout=10.0)
        sock.sendall(_run_line(params[0]) + half)  # a full request, then half of the next one
        sock.close()
        reply = keeper.ask(_run_line(params[0]))
        assert (reply["num_inner_iterations"], reply["exit_status"], _bits(reply["solution"])) == cold
    finally:
        keeper.close()
    assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold)


def test_oversized_request_gets_1000_and_the_connection_closes(
    server: SolverServer, params: np.ndarray, cold: tuple
) -> None:
    big = b'{"Run":{"parameter":[' + b"0.0," * 400_000 + b"0.0]}}"  # 1.6 MB > 1 MiB
    for tail in (b"\n", b""):
        conn = Line(server.port)
        try:
            conn.send(big + tail)
            reply = json.loads(conn.line())
            assert reply["code"] == 1000 and reply["message"].startswith("request too large: ")
            assert reply["message"].endswith("the limit is 1048576 bytes")
            assert conn.closed()
        finally:
            conn.close()
    assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold)


def test_hostile_framing_and_nesting_then_a_valid_run(server: SolverServer, params: np.ndarray, cold: tuple) -> None:
    """A byte-order mark, 100 000 nested brackets, binary garbage, CRLF, and a request in 7-byte packets."""
    bom = b"\xef\xbb\xbf"
    assert _one_shot_raw(server.port, bom + b'{"Ping":1}') == b'{"Pong":1}'
    deep = json.loads(_one_shot_raw(server.port, b"[" * 100_000))
    assert deep["code"] == 1000 and deep["message"].endswith("arrays and objects may be nested at most 128 deep")
    garbage = np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes().replace(b"\n", b" ")
    assert json.loads(_one_shot_raw(server.port, garbage))["code"] == 1000
    conn = Line(server.port)
    try:
        assert conn.ask(bom + b'{"Ping":1}\r\n') == {"Pong": 1}
        conn.send(b'{"Ping":1}\r\n{"Ping":1}\r\n')  # two requests in one packet
        assert [conn.line(), conn.line()] == [b'{"Pong":1}', b'{"Pong":1}']
        data = _run_line(params[0])
        for i in range(0, len(data), 7):
            conn.send(data[i : i + 7])
        reply = json.loads(conn.line())
        assert (reply["num_inner_iterations"], reply["exit_status"], _bits(reply["solution"])) == cold
    finally:
        conn.close()
    assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold)


def test_latency_command_prints_median_and_p99_of_both_forms(server: SolverServer) -> None:
    from click.testing import CliRunner

    from atrgen.cli import atrgen

    result = CliRunner().invoke(
        atrgen, ["bench", "latency", "--port", str(server.port), "--requests", "20", "--warmup", "2"]
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    for form in ("persistent line mode", "one-shot (OpEn form)"):
        line = next(line for line in lines if line.startswith(form))
        assert re.search(r"20 requests +median +\d+\.\d+ ms +p99 +\d+\.\d+ ms", line), line
    result = CliRunner().invoke(atrgen, ["bench", "latency", "--port", "70000"])
    assert result.exit_code == 2 and "70000 is not in the range 1<=x<=65535" in result.output


def test_interleaved_one_shot_rows_take_turns_and_refuse_a_server_that_does_not_solve(
    server: SolverServer, params: np.ndarray
) -> None:
    from atrgen.bench.latency import format_interleaved, interleaved_one_shot
    from atrgen.errors import AtrgenError

    # The same server under two names: every row has both, with the kept turns only.
    pair = [("a", "127.0.0.1", server.port), ("b", "127.0.0.1", server.port)]
    rows = interleaved_one_shot(pair, params[:12], warmup=4)
    assert [row.request for row in rows] == ["Ping", "Run (cold)", "Run (initial_guess)", "connect + close only"]
    for row in rows:
        assert sorted(row.times_us) == ["a", "b"]
        assert all(len(t) == 8 and np.all(np.isfinite(t)) and np.all(t > 0) for t in row.times_us.values())
    lines = format_interleaved(rows, baseline="b")
    assert len(lines) == 4 and all(re.search(r"a median +\d+\.\d us p90 .* \(\d+\.\d\d x b\)", line) for line in lines)
    # A Run the server refuses (wrong parameter length) is an error naming it, not a time.
    with pytest.raises(AtrgenError, match=r"^b at 127\.0\.0\.1:\d+ did not solve the Run: .*3003"):
        interleaved_one_shot([pair[1]], params[:12, :-1], warmup=4)


def test_pipelined_requests_are_answered_in_order(server: SolverServer, params: np.ndarray, cold: tuple) -> None:
    conn = Line(server.port)
    try:
        conn.send(b'{"Ping":1}\n\n' + _run_line(params[0]) + b'{"Nope":1}\n{"Ping":1}\r\n')
        assert json.loads(conn.line()) == {"Pong": 1}
        reply = json.loads(conn.line())
        assert (reply["num_inner_iterations"], _bits(reply["solution"])) == (cold[0], cold[2])
        assert json.loads(conn.line())["code"] == 1000
        assert json.loads(conn.line()) == {"Pong": 1}
    finally:
        conn.close()


# -- concurrency ---------------------------------------------------------------------------------------------
def test_16_clients_x_500_requests_without_state_crossing(server: SolverServer, reference: Callable) -> None:
    clients, requests = 16, 500
    chains = [formation_parameters(requests, seed=100 + k) for k in range(clients)]
    expected = reference(chains)
    failures: list[str] = []
    results: dict[int, list[SolveResult]] = {}

    def work(k: int) -> None:
        try:
            with SolverClient("127.0.0.1", server.port, timeout=30.0) as client:
                results[k] = [client.solve(p) for p in chains[k]]
        except Exception as exc:  # reported below, with the client number
            failures.append(f"client {k}: {exc!r}")

    threads = [threading.Thread(target=work, args=(k,)) for k in range(clients)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=600)
    assert not failures, failures
    for k in range(clients):
        assert len(results[k]) == requests
        wrong = [i for i, (r, e) in enumerate(zip(results[k], expected[k], strict=True)) if not _same(r, e)]
        assert not wrong, f"client {k}: replies {wrong[:5]}.. differ from its own in-process chain"


def test_a_silent_client_does_not_block_the_others(server: SolverServer, params: np.ndarray, cold: tuple) -> None:
    silent = Line(server.port)
    half = Line(server.port)
    half.send(b'{"Run":{"parameter":[0.1,')
    try:
        for _ in range(3):
            assert _same(solve_one_shot("127.0.0.1", server.port, params[0], timeout=5.0), cold)
        with SolverClient("127.0.0.1", server.port, timeout=5.0) as client:
            for p in params[:10]:
                client.solve(p)
    finally:
        silent.close()
        half.close()


def test_timeouts_and_the_connection_limit(crate: Path, params: np.ndarray, cold: tuple) -> None:
    with SolverServer(crate, request_timeout_s=0.3, idle_timeout_s=0.6, max_connections=2) as srv:
        partial = Line(srv.port)
        partial.send(b'{"Ping":')
        _check_error(
            json.loads(partial.line()),
            1000,
            "request timed out: 8 bytes received without a newline or end of stream within 0.3 s; "
            "end a request with a newline (line mode) or half-close after it (one-shot)",
        )
        assert partial.closed()
        partial.close()

        idle = Line(srv.port)
        assert idle.closed()  # nothing sent: closed after the idle timeout, without a reply
        idle.close()

        first, second = Line(srv.port), Line(srv.port)
        assert first.ask(b'{"Ping":1}\n') == {"Pong": 1} and second.ask(b'{"Ping":1}\n') == {"Pong": 1}
        third = Line(srv.port)
        _check_error(json.loads(third.line()), 1000, "server busy: 2 connections open, the limit is 2")
        third.close()
        first.close()
        reply: dict[str, Any] = {}
        for _ in range(250):  # the slot frees once the server has seen the close
            reply = json.loads(_one_shot_raw(srv.port, _run_line(params[0]).rstrip()))
            if reply.get("type") != "Error":
                break
            assert reply["message"] == "server busy: 2 connections open, the limit is 2"
            time.sleep(0.02)
        assert (reply["num_inner_iterations"], _bits(reply["solution"])) == (cold[0], cold[2])
        second.close()
    assert srv.returncode == 0


# -- stopping --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["kill-line", "kill-one-shot", "SIGTERM", "SIGINT"])
def test_kill_and_signals_end_the_server_with_exit_code_0(crate: Path, how: str) -> None:
    srv = SolverServer(crate).start()
    try:
        idle = Line(srv.port)  # an idle connection must not keep the server alive
        assert srv.process is not None
        if how == "kill-line":
            with SolverClient("127.0.0.1", srv.port) as client:
                client.kill()
        elif how == "kill-one-shot":
            assert request_one_shot("127.0.0.1", srv.port, {"Kill": 1}) is None
        else:
            srv.process.send_signal(getattr(signal, how))
        assert srv.process.wait(timeout=10) == 0, srv.stderr_tail()
        idle.close()
    finally:
        srv.stop()


def test_command_line_errors_exit_2_with_a_message(crate: Path) -> None:
    binary = crate / "bin" / f"{json.loads((crate / 'atrgen.json').read_text())['name']}-server"
    for args, message in [
        (["--port", "abc"], "invalid value 'abc' for --port: expected an integer in 0..=65535"),
        (["--log-level", "loud"], "invalid value 'loud' for --log-level: expected error, warn, info or debug"),
        (["--max-request-bytes", "1"], "invalid value '1' for --max-request-bytes: expected an integer >= 64"),
        (["--idle-timeout-s", "-1"], "invalid value '-1' for --idle-timeout-s"),
        (["--poll-us", "0.5"], "invalid value '0.5' for --poll-us: expected an integer in 0..=100000"),
        (["--bogus"], "unknown argument '--bogus'"),
        (["--port"], "missing value for --port"),
        (["--host", "no-such-host.invalid"], "invalid value 'no-such-host.invalid' for --host: cannot resolve it"),
    ]:
        done = subprocess.run([str(binary), *args], capture_output=True, text=True, timeout=10)
        assert done.returncode == 2, (args, done.stderr)
        assert message in done.stderr and done.stdout == ""
    done = subprocess.run([str(binary), "--help"], capture_output=True, text=True, timeout=10)
    assert done.returncode == 0 and done.stdout.startswith("usage: ")


def test_port_in_use_is_a_clear_startup_error(crate: Path, server: SolverServer) -> None:
    from atrgen.errors import AtrgenError

    with pytest.raises(AtrgenError) as err:
        SolverServer(crate, port=server.port, startup_timeout=5.0).start()
    assert f"cannot listen on 127.0.0.1:{server.port}" in str(err.value)
    with SolverClient("127.0.0.1", server.port) as client:  # the running server was not touched
        assert client.ping()


def test_server_module_unit_tests_pass(crate: Path, require_cargo: str) -> None:
    # The copy of atrgen_server inside the generated crate, with its own unit tests.
    name = json.loads((crate / "atrgen.json").read_text())["name"]
    done = subprocess.run(
        [require_cargo, "test", "--release", "--quiet", "-p", f"{name}_server"],
        cwd=crate,
        capture_output=True,
        text=True,
        timeout=590,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "test result: ok" in done.stdout


def test_atrgen_serve_runs_the_built_server_in_the_foreground(crate: Path) -> None:
    import shutil
    import sys

    atrgen = shutil.which("atrgen", path=str(Path(sys.executable).parent))
    assert atrgen is not None, "the atrgen console script is not installed next to this Python"
    process = subprocess.Popen(
        [atrgen, "serve", str(crate), "--port", "0", "--log-level", "error"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout is not None
        first = process.stdout.readline()
        assert first.startswith("listening on 127.0.0.1:"), first
        port = int(first.rsplit(":", 1)[1])
        assert request_one_shot("127.0.0.1", port, {"Ping": 1}) == {"Pong": 1}
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    done = subprocess.run([atrgen, "serve", str(crate / "missing")], capture_output=True, text=True, timeout=30)
    assert done.returncode == 2 and "expected a built crate directory or a server binary" in done.stderr


def test_optimization_engine_python_client_works_unchanged(
    crate: Path, server: SolverServer, dims: dict, params: np.ndarray, cold: tuple
) -> None:
    """opengen's own TCP client (one-shot form) against an atrgen server (opengen is a test dependency)."""
    from opengen.tcp import optimizer_tcp_manager as tcp

    manager = tcp.OptimizerTcpManager(ip="127.0.0.1", port=server.port)
    assert manager.ping() == {"Pong": 1}
    response = manager.call(params[0].tolist())
    assert response.is_ok()
    status = response.get()
    assert (status.num_inner_iterations, status.exit_status, _bits(status.solution)) == cold
    assert len(status.lagrange_multipliers) == dims["n_f1"] and status.cost >= 0.0
    bad = manager.call([0.0] * 3)
    assert not bad.is_ok()
    assert (bad.get().code, bad.get().message) == (
        3003,
        f"wrong length of parameter: provided 3, expected {dims['n_p']}",
    )
    guess = manager.call(params[0].tolist(), initial_guess=[0.0] * 2)
    assert not guess.is_ok() and guess.get().code == 1600
    with SolverServer(crate) as own:  # Kill through opengen stops the server with exit code 0
        tcp.OptimizerTcpManager(ip="127.0.0.1", port=own.port).kill()
        assert own.process is not None and own.process.wait(timeout=10) == 0


def test_mutated_requests_always_get_a_json_reply(server: SolverServer, params: np.ndarray, cold: tuple) -> None:
    """Random byte mutations of a valid Run (seeded): every one is answered, with a known code or a solution.

    One-shot, since a mutation that leaves a document open (an extra `[`) would, in line mode, wait for
    the lines that complete it."""
    rng = np.random.default_rng(2024)
    valid = _run_line(params[0]).rstrip(b"\n")
    conn = Line(server.port)
    try:
        for i in range(300):
            data = bytearray(valid)
            for _ in range(int(rng.integers(1, 6))):
                at = int(rng.integers(0, len(data)))
                choice = int(rng.integers(0, 3))
                if choice == 0:
                    data[at] = int(rng.integers(0, 256))
                elif choice == 1:
                    del data[at]
                else:
                    data.insert(at, int(rng.choice(list(b'{}[],:"0-.eE\\ \xff\xc3'))))
            data = data.replace(b"\n", b" ")
            # One reply per document: a stray bracket after a complete one is a second (erroneous) document.
            replies = [json.loads(line) for line in _one_shot_raw(server.port, bytes(data)).splitlines()]
            assert replies, (i, bytes(data))
            for reply in replies:
                if reply.get("type") == "Error":
                    assert reply["code"] in (1000, 1600, 1700, 2000, 3003) and reply["message"], (i, bytes(data))
                else:
                    assert len(reply["solution"]) == len(_bits(cold[2])), (i, bytes(data))
        assert conn.ask(b'{"Ping":1}\n') == {"Pong": 1}
    finally:
        conn.close()
    assert _same(solve_one_shot("127.0.0.1", server.port, params[0]), cold)
