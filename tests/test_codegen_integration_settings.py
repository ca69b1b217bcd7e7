"""`SolverSettings` (Python) accepts exactly the settings `Settings::validate` (Rust) accepts.

A scratch program linked against `solver_runtime` validates a grid of settings -- every field
taken one at a time through values around its bounds (and non-finite ones), plus tolerance pairs
-- and the verdicts are compared with Python's. A value Python accepts but Rust rejects would
become an error at `Solver::new` on the robot, which is what the Python check exists to prevent.
"""

from __future__ import annotations

import math
import subprocess
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest
from test_codegen_integration import scratch_binary

from atrgen.errors import ConfigError
from atrgen.settings import SolverSettings

pytestmark = pytest.mark.cargo

FLOATS = [
    -1.0,
    -0.0,
    0.0,
    5e-324,
    1e-300,
    1e-12,
    4e-10,
    5e-10,
    6e-10,
    1e-9,
    1.5e-9,
    1e-6,
    1e-4,
    0.1,
    0.5,
    1 - 1e-16,
    1.0,
    1 + 2.3e-16,
    1.75,
    10.0,
    1e9 - 1e-6,
    1e9,
    1e9 + 1e-6,
    1e300,
    math.inf,
    -math.inf,
    math.nan,
]
INTS = [0, 1, 2, 10, 1000, 1001, 1_000_000, 1_000_001, 100_000_000, 100_000_001]

PROGRAM = """\
use atrgen_runtime::Settings;
use std::io::BufRead;
use std::time::Duration;

// One JSON-free line per case: 13 values in SolverSettings field order (ints as integers, bools as words).
fn main() {
    for line in std::io::stdin().lock().lines() {
        let line = line.expect("stdin");
        let v: Vec<&str> = line.split_whitespace().collect();
        let f = |i: usize| v[i].parse::<f64>().expect("float");
        let n = |i: usize| v[i].parse::<usize>().expect("int");
        // the generated crate builds max_duration with Duration::from_secs_f64; a value it cannot
        // convert would panic there, so it counts as rejected
        let verdict = match Duration::try_from_secs_f64(f(9)) {
            Err(_) => "reject".to_string(),
            Ok(d) => {
                let s = Settings {
                    tolerance: f(0),
                    delta_tolerance: f(1),
                    initial_tolerance: f(2),
                    tolerance_update_factor: f(3),
                    initial_penalty: f(4),
                    penalty_update_factor: f(5),
                    sufficient_decrease_coefficient: f(6),
                    max_outer_iterations: n(7),
                    max_inner_iterations: n(8),
                    max_duration: d,
                    lbfgs_memory: n(10),
                    exact_penalty: v[11].parse::<bool>().expect("bool"),
                    gauss_newton: v[12].parse::<bool>().expect("bool"),
                };
                match s.validate() {
                    Ok(()) => "ok".to_string(),
                    Err(e) => format!("reject {e}"),
                }
            }
        };
        println!("{verdict}");
    }
}
"""


def _cases() -> list[dict[str, Any]]:
    base = SolverSettings().to_dict()
    cases = []
    for f in fields(SolverSettings):
        if f.type == "bool":
            cases += [{**base, f.name: True}, {**base, f.name: False}]
            continue
        for v in INTS if f.type == "int" else FLOATS:
            cases.append({**base, f.name: v})
    for tol in (1e-6, 1e-4, 1e-2):
        for init in (1e-6, 1e-4 * (1 - 1e-16), 1e-4, 1e-2):
            cases.append({**base, "tolerance": tol, "initial_tolerance": init})
    return cases


def _rust_text(v: float | int | bool) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def _python_accepts(case: dict[str, Any]) -> bool:
    try:
        SolverSettings(**case)
    except ConfigError:
        return False
    return True


def test_python_and_rust_accept_the_same_settings(tmp_path: Path, repo_root: Path, require_cargo: str) -> None:
    exe = scratch_binary(
        tmp_path / "parity",
        "itest_settings_parity",
        {"atrgen_runtime": repo_root / "solver_runtime"},
        PROGRAM,
        release=False,
    )

    cases = _cases()
    stdin = "".join(" ".join(_rust_text(c[f.name]) for f in fields(SolverSettings)) + "\n" for c in cases)
    run = subprocess.run([str(exe)], input=stdin, capture_output=True, text=True, check=True)
    verdicts = run.stdout.splitlines()
    assert len(verdicts) == len(cases)
    # Python is stricter in one documented place only: a max_duration under 1 ns (Rust rounds it to
    # 0 or 1 ns, depending on how close it is to 0.5 ns), which Python rejects outright.
    sub_ns = [0.0 < c["max_duration"] < 1e-9 for c in cases]
    disagree = [
        (c, v)
        for c, v, s in zip(cases, verdicts, sub_ns, strict=True)
        if _python_accepts(c) != (v == "ok") and not (s and not _python_accepts(c))
    ]
    assert not disagree, "\n".join(
        f"python {'accepts' if _python_accepts(c) else 'rejects'}, rust {v}: {c}" for c, v in disagree[:10]
    )
    # the grid really probes both sides of every bound
    assert 0 < sum(v == "ok" for v in verdicts) < len(verdicts)
