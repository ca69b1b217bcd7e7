"""Every constraint set Python accepts is one the Rust runtime can construct.

Edge cases of each class (tiny, huge and infinite numbers, nearly dependent rows, ...) are built in
Python; those it accepts are rendered with `render_rust()` into a scratch program linked against
`solver_runtime`, which constructs each one. A set Python accepts but Rust rejects would fail at
`Solver::new` on the robot instead of at `atrgen build`.
"""

from __future__ import annotations

import math
import subprocess
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest
from test_codegen_integration import scratch_binary

from atrgen import constraints as C
from atrgen.errors import ConfigError

pytestmark = pytest.mark.cargo

INF = math.inf
CASES: list[tuple[str, Callable[[], C.Constraint]]] = [
    ("rect finite", lambda: C.Rectangle([-1.0, 0.0], [1.0, 0.0])),
    ("rect infinite bounds", lambda: C.Rectangle([-INF, 1e308], [INF, INF])),
    ("rect lower only", lambda: C.Rectangle([-INF, -1.0], None)),
    ("rect upper only", lambda: C.Rectangle(None, [2.0, INF])),
    ("rect xmin +inf", lambda: C.Rectangle([INF], None)),
    ("rect xmax -inf", lambda: C.Rectangle(None, [-INF])),
    ("rect both -inf", lambda: C.Rectangle([-INF], [-INF])),
    ("ball2 tiny radius", lambda: C.Ball2(5e-324)),
    ("ball2 huge radius", lambda: C.Ball2(1e308, [1e308, -1e308])),
    ("ball1", lambda: C.Ball1(1e-300, [0.0, 1.0])),
    ("ballinf", lambda: C.BallInf(1e300)),
    ("sphere2", lambda: C.Sphere2(1e-300, [1e300])),
    ("halfspace", lambda: C.Halfspace([1.0, -2.0], -3.0)),
    ("halfspace tiny normal", lambda: C.Halfspace([1e-300, 0.0], 1.0)),
    ("halfspace subnormal normal", lambda: C.Halfspace([5e-324], 0.0)),
    ("halfspace small normal", lambda: C.Halfspace([1e-160, 1e-160], 0.0)),
    ("halfspace huge normal", lambda: C.Halfspace([1e200, 1.0], 0.0)),
    ("halfspace large normal", lambda: C.Halfspace([1e154, 1e154], 0.0)),
    ("simplex", lambda: C.Simplex(1e-300)),
    ("finite set", lambda: C.FiniteSet([[1.0, 2.0], [1e308, -1e308]])),
    ("soc", lambda: C.SecondOrderCone(1e300)),
    ("affine", lambda: C.AffineSpace([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0]], [1.0, 2.0])),
    ("affine square", lambda: C.AffineSpace([[2.0, 0.0], [0.0, 3.0]], [1.0, 1.0])),
    ("affine nearly dependent 1e-11", lambda: C.AffineSpace([[1.0, 0.0], [1.0, 1e-11]], [0.0, 0.0])),
    ("affine nearly dependent 1e-9", lambda: C.AffineSpace([[1.0, 0.0], [1.0, 1e-9]], [0.0, 0.0])),
    ("affine nearly dependent 1e-10", lambda: C.AffineSpace([[1.0, 0.0], [1.0, 1e-10]], [0.0, 0.0])),
    ("affine scaled rows", lambda: C.AffineSpace([[1e-8, 0.0], [0.0, 1e8]], [0.0, 0.0])),
    ("affine tiny row", lambda: C.AffineSpace([[1e-300, 0.0]], [0.0])),
    ("affine huge row", lambda: C.AffineSpace([[1e200, 1e200]], [0.0])),
    ("affine three rows", lambda: C.AffineSpace([[1.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], [0.0] * 3)),
    ("affine dependent in GS", lambda: C.AffineSpace([[1.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, -1.0]], [0.0] * 3)),
    ("product", lambda: C.CartesianProduct([2, 3, 6], [C.Ball2(1.0), C.Zero(), C.Simplex(2.0)])),
    ("product of any-length", lambda: C.CartesianProduct([1, 2], [C.NoConstraints(), C.BallInf(1.0)])),
    ("rate box", lambda: C.RateLimitedBox(3, [-1.0, 0.0], [1.0, 0.0], [0.1, INF], 4)),
    ("rate box no prev, zero rate", lambda: C.RateLimitedBox(1, [-1e300], [1e300], [0.0])),
    ("rate box lo > hi", lambda: C.RateLimitedBox(2, [1.0], [0.0], [0.1])),
    ("no constraints", lambda: C.NoConstraints()),
    ("zero", lambda: C.Zero()),
]


def test_every_set_python_accepts_rust_constructs(tmp_path: Path, repo_root: Path, require_cargo: str) -> None:
    accepted: list[tuple[str, str]] = []
    for label, make in CASES:
        try:
            accepted.append((label, make().render_rust()))
        except ConfigError:
            continue  # Python may be stricter; what it accepts must build in Rust
    assert len(accepted) > len(CASES) // 2
    fns = "\n".join(
        f"fn case_{i}() -> Result<Box<dyn Constraint>, SolverError> {{\n    Ok({expr})\n}}\n"
        for i, (_, expr) in enumerate(accepted)
    )
    calls = "\n".join(f'    report("{label}", case_{i}());' for i, (label, _) in enumerate(accepted))
    main = (
        textwrap.dedent("""\
        #![allow(clippy::approx_constant)]
        use atrgen_runtime::constraints::Constraint;
        use atrgen_runtime::SolverError;

        fn report(label: &str, r: Result<Box<dyn Constraint>, SolverError>) {
            match r {
                Ok(_) => println!("{label}: ok"),
                Err(e) => println!("{label}: err {e}"),
            }
        }
        """)
        + fns
        + "\nfn main() {\n"
        + calls
        + "\n}\n"
    )
    exe = scratch_binary(
        tmp_path / "sets", "itest_sets_parity", {"atrgen_runtime": repo_root / "solver_runtime"}, main, release=False
    )
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.splitlines()
    assert len(out) == len(accepted)
    rejected = [line for line in out if not line.endswith(": ok")]
    assert not rejected, "Python accepted, Rust rejected:\n" + "\n".join(rejected)
