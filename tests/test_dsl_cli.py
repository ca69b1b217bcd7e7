"""`atrgen build` without cargo (--no-build): problem files, --config, names, errors and exit codes."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from atrgen.cli import atrgen

GOOD_FILE = """
import casadi as ca
from atrgen import constraints as C
from atrgen.ocp import OptimalControlProblem
from atrgen.settings import SolverSettings


def problem():
    ocp = OptimalControlProblem(1, 1, 3, 0.1, lambda x, u: -x + u, "euler")
    return ocp.with_stage_cost(lambda x, u, p, i: x[0] ** 2 + u[0] ** 2).with_input_bounds([-1], [1])


def solver_settings():
    return SolverSettings(lbfgs_memory=3)
"""


def _run(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(atrgen, list(args))
    return result.exit_code, result.output


def test_default_build_generates_the_formation_crate(tmp_path: Path) -> None:
    code, out = _run("build", "--no-build", "--out", str(tmp_path / "atr"))
    assert code == 0, out
    assert "not built" in out
    manifest = json.loads((tmp_path / "atr" / "atrgen.json").read_text())
    assert manifest["name"] == "atr_formation" and manifest["dimensions"]["n_p"] == 112
    assert manifest["problem"]["formation"]["N"] == 10
    # unchanged -> up to date, nothing written
    code, out = _run("build", "--no-build", "--out", str(tmp_path / "atr"))
    assert code == 0 and "up to date" in out
    # a generated file edited (or deleted) by hand is not "up to date": it is written again
    lib = tmp_path / "atr" / "src" / "lib.rs"
    original = lib.read_bytes()
    lib.write_bytes(original + b"fn edited() {}\n")
    (tmp_path / "atr" / "build.rs").unlink()
    code, out = _run("build", "--no-build", "--out", str(tmp_path / "atr"))
    assert code == 0 and "up to date" not in out and "(2 file(s) written)" in out, out
    assert lib.read_bytes() == original and (tmp_path / "atr" / "build.rs").is_file()


def test_config_file_overrides_the_formation(tmp_path: Path) -> None:
    cfg = tmp_path / "atr.toml"
    cfg.write_text('N = 4\ndiscretisation = "exact"\n[solver]\nmax_outer_iterations = 20\n')
    code, out = _run("build", "--no-build", "--config", str(cfg), "--out", str(tmp_path / "c"))
    assert code == 0, out
    manifest = json.loads((tmp_path / "c" / "atrgen.json").read_text())
    assert manifest["dimensions"] == {"n_u": 16, "n_p": 6 + 30 + 16, "n_f1": 4, "n_f2": 0}
    assert manifest["solver_settings"]["max_outer_iterations"] == 20
    cfg.write_text("N = 4\nhorizon = 3\n")
    code, out = _run("build", "--no-build", "--config", str(cfg), "--out", str(tmp_path / "c"))
    assert code == 2 and "formation config: unknown key(s) 'horizon'" in out


def test_problem_file_with_ocp_and_settings(tmp_path: Path) -> None:
    path = tmp_path / "My-Problem.py"
    path.write_text(GOOD_FILE)
    code, out = _run("build", str(path), "--no-build", "--out", str(tmp_path / "c"))
    assert code == 0, out
    manifest = json.loads((tmp_path / "c" / "atrgen.json").read_text())
    assert manifest["name"] == "my_problem"  # derived from the file name
    assert manifest["dimensions"] == {"n_u": 3, "n_p": 1, "n_f1": 0, "n_f2": 0}
    assert manifest["solver_settings"]["lbfgs_memory"] == 3
    assert (tmp_path / "c" / "c" / "my_problem_functions.c").is_file()


def test_problem_file_errors_exit_2_naming_the_problem(tmp_path: Path) -> None:
    cases = {
        "no_fn.py": ("x = 1\n", "has no function problem()"),
        # the user's own file and line, not just the exception
        "raises.py": ("def problem():\n    raise RuntimeError('boom')\n", "problem() in"),
        "raises_deeper.py": (
            "import math\n\ndef helper():\n    return math.sqrt(-1)\n\ndef problem():\n    return helper()\n",
            "ValueError: math domain error (at raises_deeper.py:4, in helper: return math.sqrt(-1))",
        ),
        "wrong.py": ("def problem():\n    return 42\n", "problem: got int, expected an atrgen Problem"),
        "syntax.py": ("def problem(:\n", "(at syntax.py:1)"),
        "import_raise.py": ("x = 1\ny = {}['missing']\n", "KeyError: 'missing' (at import_raise.py:2, in <module>"),
        "ocp_raise.py": (
            GOOD_FILE.replace("x[0] ** 2 + u[0] ** 2", "1 / 0"),
            "lowering the optimal-control problem failed in a user function (dynamics, cost or "
            "constraint): ZeroDivisionError: division by zero (at ocp_raise.py:10, in <lambda>: ",
        ),
        "settings_raise.py": (
            GOOD_FILE.replace("return SolverSettings(lbfgs_memory=3)", "raise ValueError('nope')"),
            "solver_settings() in",
        ),
    }
    for name, (text, expected) in cases.items():
        path = tmp_path / name
        path.write_text(text)
        code, out = _run("build", str(path), "--no-build", "--out", str(tmp_path / "o"))
        assert code == 2, (name, out)
        assert expected in out, (name, out)
    good = tmp_path / "good.py"
    good.write_text(GOOD_FILE)
    cfg = tmp_path / "c.toml"
    cfg.write_text("N = 3\n")
    code, out = _run("build", str(good), "--config", str(cfg), "--no-build", "--out", str(tmp_path / "o"))
    assert code == 2 and "unknown key(s) ['N'] for a PROBLEM file" in out


def test_bad_options_exit_2(tmp_path: Path) -> None:
    code, out = _run("build", "--no-build", "--name", "fn", "--out", str(tmp_path / "o"))
    assert code == 2 and "BuildSettings.name: got 'fn'" in out
    code, out = _run("build", "--no-build", "--target", "not a triple")
    assert code == 2 and "BuildSettings.target: got 'not a triple'" in out
    code, out = _run("build", str(tmp_path / "missing.py"))
    assert code == 2 and "does not exist" in out
    code, out = _run("build", "no_such_problem")
    assert code == 2 and "PROBLEM: got 'no_such_problem', expected a built-in problem (atr_formation)" in out
    code, out = _run("build", "--no-build", "--name", "", "--out", str(tmp_path / "o"))
    assert code == 2 and "BuildSettings.name: got ''" in out
    # a crate named like one of its dependencies: rustc finds two `serde` crates in the bins
    for name in ("serde", "serde_json", "cc", "libc"):
        code, out = _run("build", "--no-build", "--name", name, "--out", str(tmp_path / "o"))
        assert code == 2 and f"BuildSettings.name: got '{name}', expected a name that does not clash" in out


def test_a_config_error_shows_the_usage_of_the_failing_subcommand(tmp_path: Path) -> None:
    code, out = _run("build", "--no-build", "--name", "Bad Name", "--out", str(tmp_path / "o"))
    assert code == 2 and out.startswith("Usage: atrgen build [OPTIONS] [PROBLEM]")
    code, out = _run("sim", "--case", "4")
    assert code == 2 and out.startswith("Usage: atrgen sim [OPTIONS]") and "--case: got '4'" in out


def test_help_has_examples() -> None:
    code, out = _run("--help")
    assert code == 0 and "Examples:" in out and "atrgen build --config atr.toml" in out
    code, out = _run("build", "--help")
    assert code == 0 and "Examples:" in out and "--vendor" in out and "--target" in out


def test_a_non_editable_install_renders_the_same_crate(tmp_path: Path, repo_root: Path) -> None:
    """`pip install .` (a real copy, not the editable finder) ships templates and runtime: the
    installed `atrgen build`, run from an unrelated directory, writes the same files."""
    import os
    import shutil
    import subprocess
    import sys

    # From a copy without build output: setuptools reuses a checkout's build/lib, which can hold files a
    # later commit removed (a stale src/server.rs template once).
    source = tmp_path / "source"
    shutil.copytree(
        repo_root,
        source,
        ignore=shutil.ignore_patterns(
            ".git", ".venv", "build", "target", "generated", "out", "*.egg-info", "__pycache__", ".pytest_cache"
        ),
    )
    site = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(site),
            str(source),
        ],
        check=True,
        capture_output=True,
    )
    assert (site / "atrgen" / "templates" / "crate" / "src" / "lib.rs.jinja").is_file()
    assert (site / "atrgen" / "runtime" / "Cargo.toml").is_file()
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    env = dict(os.environ, PYTHONPATH=str(site))
    probe = subprocess.run(
        [sys.executable, "-c", "import atrgen; print(atrgen.__file__)"],
        cwd=cwd,
        env=env,
        check=True,
        capture_output=True,
        text=True,
    )
    assert probe.stdout.strip().startswith(str(site))  # the installed copy, not the checkout
    subprocess.run(
        [sys.executable, "-m", "atrgen.cli", "build", "--no-build"], cwd=cwd, env=env, check=True, capture_output=True
    )
    installed = cwd / "generated" / "atr_formation"
    code, out = _run("build", "--no-build", "--out", str(tmp_path / "editable"))
    assert code == 0, out
    names = sorted(p.relative_to(installed).as_posix() for p in installed.rglob("*") if p.is_file())
    assert names == sorted(
        p.relative_to(tmp_path / "editable").as_posix() for p in (tmp_path / "editable").rglob("*") if p.is_file()
    )
    for rel in names:
        assert (installed / rel).read_bytes() == (tmp_path / "editable" / rel).read_bytes(), rel
