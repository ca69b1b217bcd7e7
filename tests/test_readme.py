"""README.md runs as written: its fenced Python, TOML and shell blocks, against a real built server.

Each `atrgen ...` line of a shell block must name a command and options that exist; the client snippet,
the server line, `atrgen bench latency` and the TOML example run for real in a directory laid out as
the README assumes (generated/atr_formation = the session's built crate).
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen

REPO = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def _blocks(language: str) -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return [body for lang, body in FENCE.findall(text) if lang == language]


def _shell_lines(prefix: str) -> list[str]:
    """Lines of the README's sh blocks that start with `prefix`, comments removed."""
    lines = []
    for block in _blocks("sh"):
        block = block.replace("\\\n", " ")  # a command continued on the next line
        for line in block.splitlines():
            command = re.split(r"\s#\s", line, maxsplit=1)[0].strip()
            if command.startswith(prefix):
                lines.append(command)
    return lines


def _block_with(language: str, marker: str) -> str:
    found = [b for b in _blocks(language) if marker in b]
    assert len(found) == 1, f"expected one ```{language} block containing {marker!r} in README.md, found {len(found)}"
    return found[0]


@pytest.fixture()
def readme_dir(tmp_path: Path, atr_formation_crate: Path) -> Path:
    """A working directory like a fresh clone's after `make demo`: generated/atr_formation is built."""
    (tmp_path / "generated").mkdir()
    (tmp_path / "generated" / "atr_formation").symlink_to(atr_formation_crate)
    return tmp_path


def test_every_atrgen_line_names_real_commands_and_options() -> None:
    lines = _shell_lines("atrgen ")
    assert len(lines) >= 10, lines  # build, serve, bench latency, sim, ... are all documented
    for line in lines:
        args = shlex.split(line)[1:]
        result = CliRunner().invoke(atrgen, [*args, "--help"])
        assert result.exit_code == 0, (line, result.output)
        assert result.output.startswith(f"Usage: atrgen {args[0]}"), (line, result.output)


def test_the_activate_line_exists_and_is_the_venvs() -> None:
    assert ". .venv/bin/activate" in _shell_lines(". ")


def test_client_snippet_runs_against_the_built_server(readme_dir: Path) -> None:
    snippet = _block_with("python", "SolverServer(")
    run = subprocess.run([sys.executable, "-c", snippet], cwd=readme_dir, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    status, rest = run.stdout.split(" ", 1)
    assert status == "Converged", run.stdout
    # On the reference with consistent reference inputs, the optimum is u = uref (zero cost), a closed form.
    first_input = np.array(rest[rest.index("[") + 1 : rest.index("]")].split(), dtype=float)
    np.testing.assert_allclose(first_input, [0.2, 0.0, 0.2, 0.0], atol=1e-3)
    assert rest.rstrip().endswith(" ms")


def test_server_line_and_latency_command_run_as_written(readme_dir: Path) -> None:
    from atrgen.client import request_one_shot

    (server_line,) = _shell_lines("generated/atr_formation/bin/")
    proc = subprocess.Popen(
        shlex.split(server_line), cwd=readme_dir, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        match = re.fullmatch(r"listening on 127\.0\.0\.1:(\d+)\n", first)
        assert match, first
        assert request_one_shot("127.0.0.1", int(match.group(1)), {"Kill": 1}) is None
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    (latency_line,) = _shell_lines("atrgen bench latency")
    run = subprocess.run(
        [sys.executable, "-m", "atrgen", *shlex.split(latency_line)[1:]],
        cwd=readme_dir,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr
    assert re.search(r"persistent line mode +2000 requests +median +\d+\.\d+ ms", run.stdout), run.stdout


def test_toml_example_is_a_valid_formation_config(tmp_path: Path) -> None:
    (tmp_path / "atr.toml").write_text(_block_with("toml", "[solver]"), encoding="utf-8")
    result = CliRunner().invoke(
        atrgen, ["build", "--config", str(tmp_path / "atr.toml"), "--no-build", "--out", str(tmp_path / "atr")]
    )
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "atr" / "atrgen.json").read_text())
    assert manifest["problem"]["formation"]["N"] == 15
    assert manifest["solver_settings"]["initial_penalty"] == 100


def test_rosen_example_lowers_and_renders(tmp_path: Path) -> None:
    source = _block_with("python", "def problem():")
    (tmp_path / "rosen.py").write_text(source, encoding="utf-8")
    result = CliRunner().invoke(
        atrgen, ["build", str(tmp_path / "rosen.py"), "--name", "rosen", "--no-build", "--out", str(tmp_path / "rosen")]
    )
    assert result.exit_code == 0, result.output
    manifest = json.loads((tmp_path / "rosen" / "atrgen.json").read_text())
    assert manifest["dimensions"] == {"n_u": 2, "n_p": 2, "n_f1": 1, "n_f2": 1}
    assert manifest["solver_settings"]["max_outer_iterations"] == 20
