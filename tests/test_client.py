"""Unit tests of atrgen.client that need no cargo: input validation, framing against a scripted fake
server, the launcher's error paths, and the server template's Jinja hygiene."""

from __future__ import annotations

import json
import socket
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from atrgen.client import (
    SolverClient,
    SolverServer,
    find_server_binary,
    parse_listening_line,
    request_one_shot,
    run_request,
    solve_one_shot,
)
from atrgen.errors import AtrgenError, ConfigError, SolverError

REPO = Path(__file__).resolve().parents[1]

REPLY = {
    "exit_status": "Converged",
    "num_outer_iterations": 2,
    "num_inner_iterations": 17,
    "last_problem_norm_fpr": 1.5e-6,
    "delta_y_norm_over_c": 0.0,
    "f2_norm": 3.0e-5,
    "solve_time_ms": 0.042,
    "penalty": 150.0,
    "solution": [0.1, -0.2, 0.30000000000000004],
    "lagrange_multipliers": [],
    "cost": 1.25,
}


# -- request building ------------------------------------------------------------------------------
def test_run_request_carries_exact_floats_and_only_given_fields() -> None:
    p = np.array([0.1, 1 / 3, -2.5e-300, 7.0])
    request = run_request(p)
    assert list(request) == ["Run"] and list(request["Run"]) == ["parameter"]
    decoded = json.loads(json.dumps(request))["Run"]["parameter"]
    assert np.array_equal(np.array(decoded), p)  # repr round-trips every double exactly
    full = run_request([1, 2], initial_guess=[0.5], initial_y=(1.0,), initial_penalty=15)
    assert full["Run"] == {
        "parameter": [1.0, 2.0],
        "initial_guess": [0.5],
        "initial_lagrange_multipliers": [1.0],
        "initial_penalty": 15.0,
    }


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"parameter": [1.0, float("nan")]}, "parameter[1] = nan: expected a finite number"),
        ({"parameter": [float("inf")]}, "parameter[0] = inf: expected a finite number"),
        ({"parameter": [[1.0, 2.0]]}, "parameter has shape (1, 2): expected a 1-D sequence"),
        ({"parameter": 3.0}, "parameter has shape (): expected a 1-D sequence"),
        ({"parameter": ["a"]}, "parameter = ['a']: expected a 1-D sequence of numbers"),
        ({"parameter": ["1", "2"]}, "parameter = ['1', '2']: expected a 1-D sequence of numbers, got strings"),
        ({"parameter": [1 + 1j]}, "got complex numbers"),
        ({"parameter": [1.0, None]}, "parameter[1] = None: expected a finite number"),
        ({"parameter": [True, False]}, "parameter = [True, False]: expected a 1-D sequence of numbers, got booleans"),
        ({"parameter": [1.0], "initial_guess": np.zeros(2, dtype=bool)}, "initial_guess = array([False, False])"),
        ({"parameter": [1.0], "initial_guess": [-np.inf]}, "initial_guess[0] = -inf"),
        ({"parameter": [1.0], "initial_y": [[1.0]]}, "initial_y has shape (1, 1)"),
        ({"parameter": [1.0], "initial_penalty": 0.0}, "initial_penalty = 0.0: expected a positive finite number"),
        ({"parameter": [1.0], "initial_penalty": float("nan")}, "initial_penalty = nan"),
        ({"parameter": [1.0], "initial_penalty": "x"}, "initial_penalty = 'x'"),
    ],
)
def test_run_request_rejects_bad_input_naming_the_field(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        run_request(**kwargs)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"port": 0}, "port = 0: expected an integer in 1..65535"),
        ({"port": 70000}, "port = 70000"),
        ({"port": True}, "port = True"),
        ({"host": ""}, "host = ''"),
        ({"timeout": 0}, "timeout = 0: expected a positive number"),
    ],
)
def test_client_rejects_bad_endpoints(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError) as err:
        SolverClient(**{"host": "127.0.0.1", "port": 8333, "timeout": 1.0, **kwargs})
    assert message in str(err.value)


def test_parse_listening_line() -> None:
    assert parse_listening_line("listening on 127.0.0.1:8333\n") == ("127.0.0.1", 8333)
    assert parse_listening_line("listening on [::1]:40000") == ("::1", 40000)
    for bad in ["Listening on 127.0.0.1:1", "listening on 127.0.0.1", "listening on host:port"]:
        with pytest.raises(AtrgenError):
            parse_listening_line(bad)


def test_run_request_checks_lengths_against_known_dimensions() -> None:
    dims = {"n_p": 3, "n_u": 2, "n_f1": 0}
    assert run_request([1, 2, 3], initial_guess=[0, 0], initial_y=[], dimensions=dims)["Run"]["parameter"] == [1, 2, 3]
    for kwargs, message in [
        ({"parameter": [1.0]}, "parameter has length 1: expected 3 (n_p of the solver)"),
        ({"parameter": [1, 2, 3], "initial_guess": [0.0]}, "initial_guess has length 1: expected 2 (n_u"),
        ({"parameter": [1, 2, 3], "initial_y": [1.0]}, "initial_y has length 1: expected 0 (n_f1"),
    ]:
        with pytest.raises(ConfigError) as err:
            run_request(**kwargs, dimensions=dims)
        assert message in str(err.value)
    with pytest.raises(ConfigError, match=r"dimensions\['n_u'\] = None: expected an integer >= 0"):
        run_request([1.0], dimensions={"n_p": 1})


def test_a_client_with_dimensions_rejects_a_wrong_length_before_sending(fake_server) -> None:
    seen: list[bytes] = []

    def script(conn: socket.socket) -> None:
        seen.append(_read_line(conn))
        conn.sendall(b'{"Pong":1}\n')

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0, dimensions={"n_p": 3, "n_u": 2, "n_f1": 0}) as client:
        with pytest.raises(ConfigError, match="parameter has length 4: expected 3"):
            client.solve([0.0] * 4)
        assert client.ping()  # nothing was sent for the bad solve: the next line is the Ping
    assert seen == [b'{"Ping":1}\n']


def test_launcher_reads_the_dimensions_of_its_crate(tmp_path: Path) -> None:
    (tmp_path / "bin").mkdir()
    binary = _script(tmp_path / "bin" / "demo-server", "")
    assert SolverServer(tmp_path).dimensions is None  # no manifest: the server alone checks lengths
    dims = {"n_u": 40, "n_p": 112, "n_f1": 0, "n_f2": 20}
    (tmp_path / "atrgen.json").write_text(json.dumps({"name": "demo", "dimensions": dims}))
    assert SolverServer(tmp_path).dimensions == {"n_p": 112, "n_u": 40, "n_f1": 0}
    assert SolverServer(binary).dimensions == {"n_p": 112, "n_u": 40, "n_f1": 0}


# -- framing against a scripted fake server ----------------------------------------------------------
@pytest.fixture
def fake_server() -> Iterator[Callable[[Callable[[socket.socket], None]], int]]:
    """Starts a one-connection server running `script(conn)` and returns its port."""
    listeners: list[socket.socket] = []
    threads: list[threading.Thread] = []

    def start(script: Callable[[socket.socket], None]) -> int:
        listener = socket.create_server(("127.0.0.1", 0))
        listeners.append(listener)

        def run() -> None:
            conn, _ = listener.accept()
            with conn:
                script(conn)

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        threads.append(thread)
        return listener.getsockname()[1]

    yield start
    for thread in threads:
        thread.join(timeout=5)
    for listener in listeners:
        listener.close()


def _read_line(conn: socket.socket) -> bytes:
    data = b""
    while not data.endswith(b"\n"):
        chunk = conn.recv(1)
        if not chunk:
            break
        data += chunk
    return data


def test_client_line_mode_framing(fake_server) -> None:
    seen: list[bytes] = []

    def script(conn: socket.socket) -> None:
        seen.append(_read_line(conn))
        conn.sendall(b'{"Pong":1}\n')
        seen.append(_read_line(conn))
        # A reply split in two segments, followed at once by the next reply.
        text = json.dumps(REPLY).encode()
        conn.sendall(text[:10])
        conn.sendall(
            text[10:]
            + b"\n"
            + b'{"type":"Error","code":3003,"message":"wrong length of parameter: provided 1, expected 3"}\n'
        )
        seen.append(_read_line(conn))

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0) as client:
        assert client.ping()
        result = client.solve([1.0, 2.0, 3.0])
        with pytest.raises(SolverError) as err:
            client.solve([1.0])
    assert seen[0] == b'{"Ping":1}\n'
    assert json.loads(seen[1]) == {"Run": {"parameter": [1.0, 2.0, 3.0]}}
    assert err.value.code == 3003
    assert err.value.message == "wrong length of parameter: provided 1, expected 3"
    assert result.exit_status == "Converged" and result.num_inner_iterations == 17
    assert result.solution.tolist() == REPLY["solution"] and result.lagrange_multipliers.shape == (0,)
    assert result.penalty == 150.0 and result.round_trip_ms > 0
    with pytest.raises(ValueError):
        result.solution[0] = 1.0  # results are read-only


def test_client_reports_a_closed_connection_and_a_missing_field(fake_server) -> None:
    def script(conn: socket.socket) -> None:
        _read_line(conn)
        conn.sendall(json.dumps({k: v for k, v in REPLY.items() if k != "cost"}).encode() + b"\n")
        _read_line(conn)

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0) as client:
        with pytest.raises(AtrgenError, match=r"missing fields \['cost'\]"):
            client.solve([1.0])
        with pytest.raises(AtrgenError, match="closed the connection"):
            client.solve([1.0])


def test_client_surfaces_the_last_error_before_a_close(fake_server) -> None:
    def script(conn: socket.socket) -> None:
        _read_line(conn)
        conn.sendall(b'{"type":"Error","code":1000,"message":"request too large: 9 bytes, the limit is 8 bytes"}')

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0) as client:
        with pytest.raises(SolverError) as err:
            client.solve([1.0])
    assert err.value.code == 1000 and "request too large" in err.value.message


def test_client_times_out_and_drops_the_connection(fake_server) -> None:
    release = threading.Event()

    def script(conn: socket.socket) -> None:
        _read_line(conn)
        release.wait(5)

    port = fake_server(script)
    client = SolverClient("127.0.0.1", port, timeout=0.2)
    with pytest.raises(AtrgenError, match="no reply within 0.2 s"):
        client.ping()
    release.set()
    with pytest.raises(AtrgenError, match="is closed"):
        client.ping()


@pytest.mark.parametrize("form", ["line", "one-shot"])
def test_a_server_trickling_bytes_cannot_stretch_the_timeout(fake_server, form: str) -> None:
    """A space every 0.05 s for 1.5 s, then a Pong: the 0.3 s timeout is for the whole reply, not per recv."""

    def script(conn: socket.socket) -> None:
        conn.recv(100)
        try:
            for _ in range(30):
                conn.sendall(b" ")
                time.sleep(0.05)
            conn.sendall(b'{"Pong":1}\n')
        except OSError:
            pass  # the client gave up and closed

    port = fake_server(script)
    with pytest.raises(AtrgenError, match=r"no reply (from the solver server at \S+ )?within 0.3 s"):
        if form == "line":
            SolverClient("127.0.0.1", port, timeout=0.3).ping()
        else:
            request_one_shot("127.0.0.1", port, {"Ping": 1}, timeout=0.3)


def test_one_shot_form_half_closes_and_reads_to_the_end(fake_server) -> None:
    seen: list[bytes] = []

    def script(conn: socket.socket) -> None:
        data = b""
        while chunk := conn.recv(4096):
            data += chunk
        seen.append(data)
        conn.sendall(json.dumps(REPLY).encode())

    port = fake_server(script)
    result = solve_one_shot("127.0.0.1", port, [1.0, 2.0], initial_penalty=10.0)
    assert json.loads(seen[0]) == {"Run": {"parameter": [1.0, 2.0], "initial_penalty": 10.0}}
    assert not seen[0].endswith(b"\n")  # the OpEn form: no newline, end of stream instead
    assert result.cost == 1.25


def test_connection_refused_is_a_clear_error() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]
    with pytest.raises(AtrgenError, match=f"cannot connect to the solver server at 127.0.0.1:{port}"):
        request_one_shot("127.0.0.1", port, {"Ping": 1}, timeout=1.0)


# -- launcher ----------------------------------------------------------------------------------------
def _script(path: Path, body: str) -> Path:
    path.write_text(f"#!{sys.executable}\n{body}")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


def test_find_server_binary(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        find_server_binary(tmp_path / "nope")
    with pytest.raises(ConfigError, match="no built server in .*run `atrgen build` first"):
        find_server_binary(tmp_path)
    (tmp_path / "bin").mkdir()
    binary = _script(tmp_path / "bin" / "demo-server", "")
    assert find_server_binary(tmp_path) == binary
    assert find_server_binary(binary) == binary
    (tmp_path / "atrgen.json").write_text(json.dumps({"name": "demo"}))
    _script(tmp_path / "bin" / "other-server", "")
    assert find_server_binary(tmp_path) == binary
    plain = tmp_path / "plain"
    plain.write_text("")
    with pytest.raises(ConfigError, match="not executable"):
        find_server_binary(plain)


def test_server_that_dies_at_startup_reports_its_stderr(tmp_path: Path) -> None:
    binary = _script(
        tmp_path / "dies-server",
        "import sys\nsys.stderr.write('cannot listen on 127.0.0.1:1: denied\\n')\nsys.exit(1)\n",
    )
    with pytest.raises(AtrgenError) as err:
        SolverServer(binary, startup_timeout=5.0).start()
    assert "exited before listening (exit code 1)" in str(err.value)
    assert "cannot listen on 127.0.0.1:1: denied" in str(err.value)


def test_server_with_a_bad_first_line_is_stopped(tmp_path: Path) -> None:
    binary = _script(tmp_path / "odd-server", "import time\nprint('hello', flush=True)\ntime.sleep(30)\n")
    server = SolverServer(binary, startup_timeout=5.0)
    with pytest.raises(AtrgenError, match="to start with 'listening on '"):
        server.start()
    assert server.returncode is not None  # terminated, not left running


def test_launcher_validates_its_arguments(tmp_path: Path) -> None:
    binary = _script(tmp_path / "x-server", "")
    with pytest.raises(ConfigError, match="port = -1"):
        SolverServer(binary, port=-1)
    with pytest.raises(ConfigError, match="log_level = 'loud'"):
        SolverServer(binary, log_level="loud")


# -- the server crate ----------------------------------------------------------------------------------
def test_server_crate_never_unwraps_outside_its_tests() -> None:
    sources = sorted((REPO / "solver_runtime" / "server" / "src").glob("*.rs"))
    assert sources
    for path in sources:
        code = path.read_text(encoding="utf-8").split("#[cfg(test)]")[0]
        assert "unwrap()" not in code and ".expect(" not in code, path.name


def test_server_that_closes_stdout_is_reported_at_once(tmp_path: Path) -> None:
    binary = _script(tmp_path / "mute-server", "import os, time\nos.close(1)\ntime.sleep(30)\n")
    with pytest.raises(AtrgenError, match="closed stdout before listening"):
        SolverServer(binary, startup_timeout=20.0).start()


def test_solve_sends_what_json_dumps_would_and_every_double_reads_back_bit_for_bit(fake_server) -> None:
    rng = np.random.default_rng(7)
    p = rng.normal(size=40) * 10.0 ** rng.integers(-300, 300, 40)
    p[:4] = [-0.0, 5e-324, 1.7976931348623157e308, 0.1]
    u0, y0 = rng.normal(size=3), [1, 2]  # ints are sent as doubles
    seen: list[bytes] = []

    def script(conn: socket.socket) -> None:
        seen.append(_read_line(conn))
        conn.sendall(json.dumps(REPLY).encode() + b"\n")

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0) as client:
        client.solve(p, initial_guess=u0, initial_y=y0, initial_penalty=3)
    expected = json.dumps(run_request(p, u0, y0, 3), separators=(",", ":"), allow_nan=False).encode() + b"\n"
    assert seen == [expected]
    sent = json.loads(seen[0])["Run"]
    assert np.array(sent["parameter"]).tobytes() == p.tobytes()  # -0.0 and the subnormal included
    assert np.array(sent["initial_guess"]).tobytes() == u0.tobytes()


@pytest.mark.parametrize("poll_s", [0.0, 0.001])
def test_a_reply_later_than_the_poll_and_in_pieces_is_still_read(fake_server, poll_s: float) -> None:
    text = json.dumps(REPLY).encode()

    def script(conn: socket.socket) -> None:
        _read_line(conn)
        time.sleep(0.05)  # well past poll_s: the client has gone over to blocking reads
        conn.sendall(text[:7])
        time.sleep(0.01)
        conn.sendall(text[7:] + b"\n")
        _read_line(conn)
        conn.sendall(text + b"\n")  # at once: read within the poll

    port = fake_server(script)
    with SolverClient("127.0.0.1", port, timeout=5.0, poll_s=poll_s) as client:
        assert client.solve([1.0]).solution.tolist() == REPLY["solution"]
        assert client.solve([1.0]).cost == REPLY["cost"]


@pytest.mark.parametrize("poll_s", [-1.0, 2.0, float("nan"), "0.1"])
def test_a_bad_poll_time_is_a_config_error(poll_s: Any) -> None:
    with pytest.raises(ConfigError, match=r"poll_s = .*: expected seconds in \[0, 1\]"):
        SolverClient("127.0.0.1", 8333, timeout=1.0, poll_s=poll_s)


def test_error_replies_carry_an_error_code() -> None:
    from atrgen.client import ErrorCode
    from atrgen.client.protocol import decode_reply

    with pytest.raises(SolverError) as caught:
        decode_reply(b'{"type":"Error","code":3003,"message":"wrong number of parameters: provided 1, expected 112"}')
    assert caught.value.code is ErrorCode.PARAMETER_LENGTH and caught.value.code == 3003
    assert str(caught.value) == "[3003] wrong number of parameters: provided 1, expected 112"
    assert [int(c) for c in ErrorCode] == [1000, 1600, 1700, 2000, 3003]
    with pytest.raises(SolverError) as caught:  # a code this client does not know stays a plain number
        decode_reply(b'{"type":"Error","code":4242,"message":"new"}')
    assert caught.value.code == 4242 and not isinstance(caught.value.code, ErrorCode)
