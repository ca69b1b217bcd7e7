"""What a user sees from the long commands: progress and per-run lines, --quiet, Ctrl-C, and the sim's
choice of solver configuration (the crate as built, --config, or a --server of another size)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from atrgen.cli import EXIT_INTERRUPTED, atrgen

ROSEN = """
import casadi as ca
from atrgen import constraints as C
from atrgen.problem import Problem

def problem():
    u, p = ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    return Problem(u, p, (p[0] - u[0]) ** 2 + p[1] * (u[1] - u[0] ** 2) ** 2).with_constraints(
        C.Rectangle([-1.5, -0.5], [1.5, 1.5]))
"""


def _straight_csv(path: Path, rows: int = 60, ts: float = 0.01, speed: float = 0.2) -> Path:
    """Both robots side by side 0.5 m apart, driving along X: a short trajectory file."""
    s = speed * ts * np.arange(rows)
    lines = ["X1,Y1,phi1,v1,omega1,X2,Y2,phi2,v2,omega2"]
    lines += [f"{x},0,0,{speed},0,{x},-0.5,0,{speed},0" for x in s]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_build_shows_cargo_progress_and_is_silent_with_quiet(tmp_path: Path, require_cargo: str) -> None:
    (tmp_path / "rosen.py").write_text(ROSEN)
    runner = CliRunner()
    loud = runner.invoke(
        atrgen, ["build", str(tmp_path / "rosen.py"), "--name", "rosen_progress", "--out", str(tmp_path / "loud")]
    )
    assert loud.exit_code == 0, loud.output
    assert "cargo build (release) of rosen_progress" in loud.stderr
    assert "Compiling rosen_progress" in loud.stderr and "Finished" in loud.stderr, loud.stderr
    assert loud.stdout == f"server: {tmp_path / 'loud' / 'bin' / 'rosen_progress-server'}\n"
    quiet = runner.invoke(
        atrgen,
        ["build", str(tmp_path / "rosen.py"), "--name", "rosen_quiet", "--quiet", "--out", str(tmp_path / "quiet")],
    )
    assert quiet.exit_code == 0, quiet.output
    assert quiet.stderr == ""
    assert quiet.stdout == f"server: {tmp_path / 'quiet' / 'bin' / 'rosen_quiet-server'}\n"
    assert (tmp_path / "quiet" / "bin" / "rosen_quiet-server").is_file()


def test_sim_prints_a_line_per_run_and_nothing_with_quiet(tmp_path: Path) -> None:
    case = _straight_csv(tmp_path / "short.csv")
    args = ["sim", "--case", str(case), "--controller", "ipopt", "--runs", "2", "--no-noise", "--jobs", "1"]
    loud = CliRunner().invoke(atrgen, [*args, "--out", str(tmp_path / "loud")])
    assert loud.exit_code == 0, loud.output
    assert "short.csv, ipopt: run 1/2 (seed 0, 1 done):" in loud.stderr, loud.stderr
    assert "short.csv, ipopt: run 2/2 (seed 1, 2 done):" in loud.stderr
    assert "short.csv, ipopt: run 1/2, step 0/60" in loud.stderr  # the progress line, printed at once on a pipe
    assert "max distance error" in loud.stdout
    quiet = CliRunner().invoke(atrgen, [*args, "--quiet", "--out", str(tmp_path / "quiet")])
    assert quiet.exit_code == 0, quiet.output
    assert quiet.stderr == ""
    assert "max distance error" in quiet.stdout
    assert json.loads((tmp_path / "quiet" / "metrics.json").read_text())["per_run"]


@pytest.mark.parametrize(
    "jobs, started", [("1", "case 1, ipopt: run 1/5, step 0/"), ("2", "case 1, ipopt: 5 runs on 2 workers")]
)
def test_ctrl_c_ends_an_ipopt_simulation_with_exit_code_130(tmp_path: Path, jobs: str, started: str) -> None:
    # Case 1 with five runs takes far longer than this test waits: only Ctrl-C can end it early. With one job
    # IPOPT runs in this process (where CasADi would swallow the KeyboardInterrupt), with two in workers.
    cmd = [
        sys.executable,
        "-m",
        "atrgen",
        "sim",
        "--case",
        "1",
        "--controller",
        "ipopt",
        "--runs",
        "5",
        "--jobs",
        jobs,
        "--out",
        str(tmp_path / "out"),
    ]
    # Its own process group, signalled as a whole, as a terminal's Ctrl-C signals the command and its workers.
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        start_new_session=True,
    )
    try:
        assert proc.stderr is not None
        first = proc.stderr.readline()  # the first progress line: the closed loop (and IPOPT) is running
        assert started in first, first
        time.sleep(0.5 if jobs == "1" else 3.0)  # workers: let them start solving
        os.killpg(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=60)  # a generous bound: the point is that it ends, not how fast
        rest = proc.stderr.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert code == EXIT_INTERRUPTED, rest
    assert "interrupted" in rest
    assert "Traceback" not in rest  # neither this process nor a worker (they end quietly on SIGINT)
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_sim_uses_the_crate_as_built_and_rebuilds_only_for_config(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from atrgen.console import Console
    from atrgen.formation import FormationConfig
    from atrgen.sim.command import _formation_config

    monkeypatch.chdir(tmp_path)
    (tmp_path / "atr.toml").write_text("N = 15\n[solver]\nmax_outer_iterations = 20\n")
    built = CliRunner().invoke(atrgen, ["build", "--config", "atr.toml", "--no-build"])
    assert built.exit_code == 0, built.output
    lines: list[str] = []
    console = Console()
    console.echo = lines.append  # type: ignore[method-assign]
    cfg = _formation_config(None, True, console)
    assert cfg.N == 15 and cfg.solver.max_outer_iterations == 20
    assert lines == [
        "using generated/atr_formation as built (N = 15, solver.max_outer_iterations = 20, from its atrgen.json); "
        "pass --config to simulate another configuration"
    ]
    # A solver setting alone is named too (it was not, and a run looked like the built-in config's).
    (tmp_path / "gn.toml").write_text("[solver]\ngauss_newton = true\n")
    assert CliRunner().invoke(atrgen, ["build", "--config", "gn.toml", "--no-build"]).exit_code == 0
    lines.clear()
    assert _formation_config(None, True, console).solver.gauss_newton
    assert lines == [
        "using generated/atr_formation as built (solver.gauss_newton = true, from its atrgen.json); "
        "pass --config to simulate another configuration"
    ]
    (tmp_path / "n5.toml").write_text("N = 5\n")
    assert _formation_config(Path("n5.toml"), True, console).N == 5
    # no crate used (--server, or IPOPT only): the defaults
    assert _formation_config(None, False, console) == FormationConfig()


def test_sim_against_a_server_of_another_size_names_the_config(atr_formation_crate: Path, tmp_path: Path) -> None:
    from atrgen.client import SolverServer

    (tmp_path / "atr.toml").write_text("N = 15\n")
    with SolverServer(atr_formation_crate) as server:
        result = CliRunner().invoke(
            atrgen,
            [
                "sim",
                "--case",
                "1",
                "--config",
                str(tmp_path / "atr.toml"),
                "--server",
                f"127.0.0.1:{server.port}",
                "--out",
                str(tmp_path / "o"),
            ],
        )
    assert result.exit_code == 2, result.output
    assert (
        f"--server: 127.0.0.1:{server.port} expects 112 parameters (a two-robot solver with N = 10), but this "
        "simulation sends 162 (N = 15); pass --config with the file the server was built from"
    ) in result.output
