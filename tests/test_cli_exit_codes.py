"""The CLI's exit-1 paths (an error that is not a usage error): each gives exit code 1 and a message
saying what failed, never a traceback. All are cheap: no crate is built.

* `atrgen build` when cargo itself fails: a real cargo, offline with an empty CARGO_HOME, so it cannot
  resolve the generated crate's dependencies and fails within a second.
* `atrgen serve` on a file that is executable but not a program: the exec fails.
* `atrgen sim` against a solver server that answers every Run with zero inputs: the robots stand still
  and the run stops at the step cap without reaching the goal.

A bad `solver_settings()` return is a usage error (exit code 2, click's convention for bad input), tested
here next to them for the message.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen
from atrgen.client import REPLY_FIELDS

PROBLEM_FILE = """
from atrgen.ocp import OptimalControlProblem


def problem():
    ocp = OptimalControlProblem(1, 1, 3, 0.1, lambda x, u: -x + u, "euler")
    return ocp.with_stage_cost(lambda x, u, p, i: x[0] ** 2 + u[0] ** 2).with_input_bounds([-1], [1])
"""


def _cli(*args: str, env: dict[str, str] | None = None):
    return CliRunner().invoke(atrgen, list(args), env=env)


def test_a_failing_cargo_build_exits_1_with_cargos_error(tmp_path: Path) -> None:
    if shutil.which("cargo") is None:
        pytest.fail("cargo is not on PATH")
    problem = tmp_path / "tiny.py"
    problem.write_text(PROBLEM_FILE)
    cargo_home = tmp_path / "cargo_home"  # no registry index, no cached crates
    cargo_home.mkdir()
    env = {
        "CARGO_HOME": str(cargo_home),
        "CARGO_NET_OFFLINE": "true",
        "CARGO_TARGET_DIR": str(tmp_path / "target"),
    }
    result = _cli("build", str(problem), "--out", str(tmp_path / "tiny"), env=env)
    assert result.exit_code == 1, result.output
    assert "Error: cargo build of 'tiny' failed (exit code 101)" in result.output, result.output
    assert "Traceback" not in result.output


def test_serve_exits_1_when_the_server_cannot_be_run(tmp_path: Path) -> None:
    fake = tmp_path / "not-a-program-server"
    fake.write_bytes(b"\x00\x01\x02 not an executable format\n")
    fake.chmod(0o755)
    # A subprocess: a successful exec would replace the test process itself.
    done = subprocess.run(
        [sys.executable, "-m", "atrgen.cli", "serve", str(fake)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 1, done.stderr
    assert f"Error: cannot run the server {fake}: [Errno 8] Exec format error" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


class StandStillServer:
    """A solver server (newline-delimited JSON, one connection at a time) whose every solution is zero."""

    def __init__(self, n_u: int) -> None:
        self.n_u = n_u
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.runs = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # no 40 ms delayed-ACK stall per reply
            with conn, conn.makefile("rwb") as stream:
                for line in stream:
                    request = json.loads(line)
                    if "Ping" in request:
                        reply = {"Pong": 1}
                    else:
                        self.runs += 1
                        reply = {name: 0 for name in REPLY_FIELDS}
                        reply.update(exit_status="Converged", solution=[0.0] * self.n_u, lagrange_multipliers=[])
                    stream.write(json.dumps(reply).encode() + b"\n")
                    stream.flush()

    def close(self) -> None:
        self.listener.close()


def test_a_simulation_that_does_not_reach_its_goal_exits_1(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The plots are not under test here, and drawing them would take most of the time.
    monkeypatch.setattr("atrgen.sim.plots.write_plots", lambda results, target: [])
    # A 60-step straight-line reference (two robots 0.5 m apart, driving at 0.1 m/s).
    rows = ["X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2"]
    for k in range(60):
        x = 0.001 * k
        rows.append(f"{x},0.0,0.0,0.1,0.0,{x},0.5,0.0,0.1,0.0")
    case = tmp_path / "line.csv"
    case.write_text("\n".join(rows) + "\n")
    server = StandStillServer(n_u=40)
    try:
        result = _cli(
            "sim",
            "--case",
            str(case),
            "--server",
            f"127.0.0.1:{server.port}",
            "--no-noise",
            "--out",
            str(tmp_path / "sim"),
        )
    finally:
        server.close()
    assert result.exit_code == 1, result.output
    assert "Error: atrgen tcp: did not reach the goal within the step cap" in result.output, result.output
    assert server.runs > 60  # it kept asking past the end of the reference, up to the cap
    metrics = json.loads((tmp_path / "sim" / "metrics.json").read_text())
    assert metrics["reached_goal"] is False


def test_a_bad_solver_settings_return_names_what_it_got(tmp_path: Path) -> None:
    problem = tmp_path / "bad_settings.py"
    problem.write_text(PROBLEM_FILE + "\n\ndef solver_settings():\n    return {'lbfgs_memory': 3}\n")
    result = _cli("build", str(problem), "--no-build", "--out", str(tmp_path / "bad"))
    assert result.exit_code == 2, result.output
    assert "Error: solver_settings(): got dict, expected SolverSettings" in result.output, result.output
    raising = tmp_path / "raising.py"
    raising.write_text(PROBLEM_FILE + "\n\ndef solver_settings():\n    raise RuntimeError('no settings today')\n")
    result = _cli("build", str(raising), "--no-build", "--out", str(tmp_path / "raising"))
    assert result.exit_code == 2, result.output
    assert "solver_settings() in" in result.output and "failed: RuntimeError: no settings today" in result.output
    assert "Traceback" not in result.output


def test_ctrl_c_inside_a_native_callback_exits_130_and_other_system_errors_propagate() -> None:
    """A KeyboardInterrupt raised inside a C callback into Python (numpy's __array__ on a CasADi DM) reaches the
    CLI as a SystemError caused by it: still Ctrl-C (exit 130, "interrupted"). A SystemError of its own is not."""
    from atrgen.cli import EXIT_INTERRUPTED, AtrgenGroup

    group = AtrgenGroup()

    @group.command()
    def converting() -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise SystemError("<function DM.__array__> returned a result with an exception set") from err

    @group.command()
    def broken() -> None:
        raise SystemError("something else")

    interrupted = CliRunner().invoke(group, ["converting"])
    assert interrupted.exit_code == EXIT_INTERRUPTED, interrupted.output
    assert "interrupted" in interrupted.output
    other = CliRunner().invoke(group, ["broken"])
    assert isinstance(other.exception, SystemError) and other.exit_code == 1
