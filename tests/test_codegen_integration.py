"""Integration tests: real crates built with cargo, solvers compared with IPOPT through CasADi.

Each crate is built once per session (shared CARGO_TARGET_DIR, distinct crate names so the
binaries of different crates never overwrite each other in the target dir). Solvers are called
through their server binaries with the Optimization Engine one-shot protocol over a raw socket,
so these tests depend on nothing but the binary itself.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import textwrap
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
from click.testing import CliRunner

from atrgen import constraints as C
from atrgen.build import build_crate, cargo_build
from atrgen.cli import atrgen
from atrgen.errors import BuildError
from atrgen.formation import FormationConfig, formation_problem, pack_parameters, rk4_step, unicycle_rhs
from atrgen.problem import Problem
from atrgen.render import render_crate, write_crate
from atrgen.settings import BuildSettings, SolverSettings

pytestmark = pytest.mark.cargo

ROSEN_FILE = '''
"""Rosenbrock with a box and the penalty constraint u0 + u1 <= 1 (as max(0, u0 + u1 - 1) = 0)."""
import casadi as ca
from atrgen import constraints as C
from atrgen.problem import Problem
from atrgen.settings import SolverSettings


def problem():
    u, p = ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    cost = (p[0] - u[0]) ** 2 + p[1] * (u[1] - u[0] ** 2) ** 2
    return (
        Problem(u, p, cost)
        .with_constraints(C.Rectangle([-1.5, -0.5], [1.5, 1.5]))
        .with_penalty_constraints(ca.fmax(0.0, u[0] + u[1] - 1.0))
    )


def solver_settings():
    return SolverSettings(tolerance=1e-6, initial_tolerance=1e-4, delta_tolerance=1e-6, initial_penalty=10.0,
                          penalty_update_factor=5.0, max_outer_iterations=30, max_inner_iterations=20000)
'''

ALM_SETTINGS = SolverSettings(
    tolerance=1e-8,
    initial_tolerance=1e-4,
    delta_tolerance=1e-8,
    initial_penalty=10.0,
    penalty_update_factor=5.0,
    max_outer_iterations=60,
    max_inner_iterations=20000,
)


def alm_problem() -> Problem:
    """min ‖u − p‖² + 0.1 u2⁴ s.t. u ∈ [−2, 2]³, u0² + u1² ≤ 1, u0 + u1 + u2 ≥ 0.5 (ALM).

    Written with MX symbols: unlike SX code, MX code needs the `w` work buffer, so this crate
    exercises the buffers each Solver owns.
    """
    u, p = ca.MX.sym("u", 3), ca.MX.sym("p", 3)
    cost = ca.sumsqr(u - p) + 0.1 * u[2] ** 4
    f1 = ca.vertcat(u[0] ** 2 + u[1] ** 2, u[0] + u[1] + u[2])
    return (
        Problem(u, p, cost)
        .with_constraints(C.Rectangle([-2.0] * 3, [2.0] * 3))
        .with_aug_lagrangian_constraints(f1, C.Rectangle([-np.inf, 0.5], [1.0, np.inf]))
    )


# -- helpers --------------------------------------------------------------------------------------


@contextmanager
def running(binary: Path) -> Iterator[int]:
    """Start a server on a free port; yields the port."""
    proc = subprocess.Popen([str(binary), "--port", "0", "--log-level", "error"], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        assert line.startswith("listening on "), line
        yield int(line.rsplit(":", 1)[1])
    finally:
        proc.kill()
        proc.wait(timeout=10)


def one_shot(port: int, request: dict[str, Any]) -> dict[str, Any]:
    """Optimization Engine's one-shot exchange: send, half-close, read until the server closes."""
    with socket.create_connection(("127.0.0.1", port), timeout=30) as sock:
        sock.sendall(json.dumps(request).encode())
        sock.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    return json.loads(data)


def ipopt(
    problem: Problem, p: np.ndarray, g: Any = None, lbg: Any = None, ubg: Any = None, x0: np.ndarray | None = None
) -> tuple[np.ndarray, float, np.ndarray]:
    """Solve with IPOPT (tight tolerance); returns (u, cost, lam_g)."""
    nlp = {"x": problem.u, "p": problem.p, "f": problem.cost}
    if g is not None:
        nlp["g"] = g
    solver = ca.nlpsol(
        "ref", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-12, "ipopt.sb": "yes"}
    )
    u_set = problem.u_set
    args: dict[str, Any] = {
        "x0": np.zeros(problem.n_u) if x0 is None else x0,
        "p": p,
        "lbx": u_set.xmin,
        "ubx": u_set.xmax,
    }
    if g is not None:
        args.update(lbg=lbg, ubg=ubg)
    r = solver(**args)
    assert solver.stats()["success"], solver.stats()["return_status"]
    return np.array(r["x"]).ravel(), float(r["f"]), np.array(r["lam_g"]).ravel()


# -- session crates ----------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def rosen_crate(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    """Built through the CLI from a problem file (exercises `atrgen build PROBLEM`)."""
    root = tmp_path_factory.mktemp("rosen")
    (root / "rosen_problem.py").write_text(ROSEN_FILE)
    out = root / "crate"
    result = CliRunner().invoke(
        atrgen, ["build", str(root / "rosen_problem.py"), "--name", "itest_rosen", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert f"server: {out / 'bin' / 'itest_rosen-server'}" in result.output
    assert "Compiling itest_rosen" in result.output or "Finished" in result.output  # progress was shown
    return out


@pytest.fixture(scope="session")
def alm_crate(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    out = tmp_path_factory.mktemp("alm") / "crate"
    result = build_crate(alm_problem(), BuildSettings(name="itest_alm", out_dir=out), ALM_SETTINGS)
    assert result.binary is not None
    return out


# -- solutions vs IPOPT -----------------------------------------------------------------------------------


def _formation_cases() -> list[tuple[str, np.ndarray]]:
    n = 10
    uref = np.tile([0.2, 0.0, 0.2, 0.0], (n, 1))
    straight = np.array([[0.002 * i, 0, 0, 0.002 * i, 0.5, 0] for i in range(n + 1)])
    cases = [("on the reference", pack_parameters(straight[0], straight, uref))]
    x0 = np.array([0.01, -0.002, 0.05, 0.0, 0.5, -0.03])
    cases.append(("perturbed start", pack_parameters(x0, straight, uref)))
    wide = straight.copy()
    wide[:, 4] = 0.51  # the reference distance leaves the band: tracking and distance conflict
    cases.append(("reference outside the band", pack_parameters(np.array([0, 0, 0, 0, 0.504, 0.0]), wide, uref)))
    curve = np.array([[0.0019 * i, 0.0001 * i, 0.02 * i, 0.0021 * i, 0.5 - 0.0001 * i, 0.02 * i] for i in range(n + 1)])
    cases.append(("turning", pack_parameters(curve[0], curve, np.tile([0.2, 0.2, 0.21, 0.2], (n, 1)))))
    return cases


@pytest.mark.parametrize("label, p", _formation_cases(), ids=[c[0] for c in _formation_cases()])
def test_formation_solver_matches_ipopt(atr_formation_crate: Path, label: str, p: np.ndarray) -> None:
    """Two-ATR problem: IPOPT solves the distance band as the inequality (l−δ)² ≤ d_i² ≤ (l+δ)².

    Tolerances: PANOC stops at ‖residual‖∞ ≤ 1e-4 (default settings), the input Hessian's smallest
    eigenvalue is about R = 0.1, so inputs agree to ~1e-3; the cost to 1e-4 relative (+1e-7).
    """
    prob = formation_problem()
    u_ref, cost_ref, _ = ipopt(prob, p, ca.vertcat(*_distances_sq(prob.u, prob.p)), 0.495**2, 0.505**2)
    with running(atr_formation_crate / "bin" / "atr_formation-server") as port:
        reply = one_shot(port, {"Run": {"parameter": p.tolist()}})
    assert reply["exit_status"] == "Converged", reply
    u = np.array(reply["solution"])
    np.testing.assert_allclose(u, u_ref, atol=2e-3, rtol=0)
    assert reply["cost"] == pytest.approx(cost_ref, rel=1e-4, abs=1e-7)
    assert reply["f2_norm"] <= 1e-4


@pytest.fixture(scope="session")
def strong_formation_crate(tmp_path_factory: pytest.TempPathFactory, require_cargo: str) -> Path:
    """The thesis's penalty form of the two-ATR solver with a steeper penalty schedule, for cases where the
    distance band binds (the default ALM form is checked against IPOPT in test_band.py)."""
    cfg = FormationConfig(
        distance_constraint="penalty",
        solver=SolverSettings(
            initial_penalty=100.0, penalty_update_factor=5.0, max_outer_iterations=20, max_inner_iterations=2000
        ),
    )
    out = tmp_path_factory.mktemp("strong") / "crate"
    build_crate(formation_problem(cfg), BuildSettings(name="itest_atr_strong", out_dir=out), cfg.solver)
    return out


def _binding_cases() -> list[tuple[str, np.ndarray]]:
    n = 10
    # robot 2 is asked to drive away sideways at 1 m/s while robot 1 creeps: the band must hold it back
    x0 = np.array([0, 0, 0, 0, 0.504, np.pi / 2])
    xref = np.array([[0.002 * i, 0, 0, 0, 0.504 + 0.01 * i, np.pi / 2] for i in range(n + 1)])
    cases = [("pulled apart", pack_parameters(x0, xref, np.tile([0.2, 0, 1.0, 0], (n, 1))))]
    x0 = np.array([0, 0, 0.3, 0.1, 0.49, -0.2])
    xref = np.array([[0.01 * i, 0.003 * i, 0.3, 0.1 + 0.01 * i, 0.49, -0.2] for i in range(n + 1)])
    cases.append(("diverging headings", pack_parameters(x0, xref, np.tile([1.0, 0, 1.0, 0], (n, 1)))))
    return cases


@pytest.mark.parametrize("label, p", _binding_cases(), ids=[c[0] for c in _binding_cases()])
def test_formation_with_binding_distance_matches_ipopt(strong_formation_crate: Path, label: str, p: np.ndarray) -> None:
    """The distance band is active: the penalty solution may violate it by ‖F2‖ ≤ delta_tolerance = 1e-4
    (in d², i.e. ~1e-4 m in d), so the cost may sit up to 0.2 % below IPOPT's and inputs differ by < 1e-2."""
    prob = formation_problem(distance_constraint="penalty")
    gs = _distances_sq(prob.u, prob.p)
    u_ref, cost_ref, _ = ipopt(prob, p, ca.vertcat(*gs), 0.495**2, 0.505**2)
    with running(strong_formation_crate / "bin" / "itest_atr_strong-server") as port:
        reply = one_shot(port, {"Run": {"parameter": p.tolist()}})
    assert reply["exit_status"] == "Converged", reply
    assert reply["f2_norm"] <= 1e-4
    u = np.array(reply["solution"])
    np.testing.assert_allclose(u, u_ref, atol=1e-2, rtol=0)
    assert reply["cost"] == pytest.approx(cost_ref, rel=2e-3)
    d = np.sqrt(np.array(ca.Function("d", [prob.u, prob.p], [ca.vertcat(*gs)])(u, p)).ravel())
    assert np.all(d <= 0.505 + 2e-4) and np.all(d >= 0.495 - 2e-4), d
    assert np.max(d) > 0.5049 or np.min(d) < 0.4951  # the band really binds in these cases


def _distances_sq(u: ca.SX, p: ca.SX) -> list[ca.SX]:
    x, gs = p[:6], []
    for i in range(10):
        x = rk4_step(unicycle_rhs, x, u[4 * i : 4 * i + 4], 0.01)
        gs.append((x[0] - x[3]) ** 2 + (x[1] - x[4]) ** 2)
    return gs


@pytest.mark.parametrize("p", [[1.0, 100.0], [1.0, 10.0], [0.2, 50.0], [-1.0, 100.0]])
def test_rosenbrock_penalty_matches_ipopt(rosen_crate: Path, p: list[float]) -> None:
    """Penalty method for u0 + u1 ≤ 1 vs IPOPT on the inequality itself; with ‖F2‖ ≤ 1e-6 the
    solutions agree to 1e-4 (the constraint is active for p0 = 1, inactive for the others)."""
    u, pp = ca.SX.sym("u", 2), ca.SX.sym("p", 2)
    prob = Problem(u, pp, (pp[0] - u[0]) ** 2 + pp[1] * (u[1] - u[0] ** 2) ** 2).with_constraints(
        C.Rectangle([-1.5, -0.5], [1.5, 1.5])
    )
    u_ref, cost_ref, _ = ipopt(prob, np.array(p), u[0] + u[1], -np.inf, 1.0, x0=np.array([0.5, 0.25]))
    with running(rosen_crate / "bin" / "itest_rosen-server") as port:
        reply = one_shot(port, {"Run": {"parameter": p, "initial_guess": [0.5, 0.25]}})
    assert reply["exit_status"] == "Converged", reply
    np.testing.assert_allclose(reply["solution"], u_ref, atol=1e-4, rtol=0)
    assert reply["cost"] == pytest.approx(cost_ref, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("p", [[1.5, 1.0, -0.5], [-1.0, -1.0, -1.0], [0.3, 0.2, 0.4]])
def test_alm_matches_ipopt_including_multipliers(alm_crate: Path, p: list[float]) -> None:
    """ALM vs IPOPT: solution to 1e-5, cost to 1e-6 relative, multipliers y ≈ IPOPT's lam_g to 1e-3."""
    prob = alm_problem()
    u_ref, cost_ref, lam = ipopt(prob, np.array(p), prob.f1, [-np.inf, 0.5], [1.0, np.inf])
    with running(alm_crate / "bin" / "itest_alm-server") as port:
        reply = one_shot(port, {"Run": {"parameter": p}})
    assert reply["exit_status"] == "Converged", reply
    np.testing.assert_allclose(reply["solution"], u_ref, atol=1e-5, rtol=0)
    assert reply["cost"] == pytest.approx(cost_ref, rel=1e-6, abs=1e-8)
    np.testing.assert_allclose(reply["lagrange_multipliers"], lam, atol=1e-3, rtol=1e-3)


# -- build behaviour ----------------------------------------------------------------------------------------


def test_unchanged_problem_is_not_rebuilt(rosen_crate: Path) -> None:
    runner = CliRunner()
    args = ["build", str(rosen_crate.parent / "rosen_problem.py"), "--name", "itest_rosen", "--out", str(rosen_crate)]
    # the first call catches up with anything that changed since the fixture built the crate
    assert runner.invoke(atrgen, args).exit_code == 0
    result = runner.invoke(atrgen, args)
    assert result.exit_code == 0, result.output
    assert "up to date" in result.output and "cargo build" not in result.output


def test_cargo_failure_shows_cargos_error_lines(tmp_path: Path, require_cargo: str) -> None:
    build = BuildSettings(name="itest_broken", out_dir=tmp_path / "broken")
    write_crate(render_crate(alm_problem(), build), build.out_dir)
    lib = build.out_dir / "src" / "lib.rs"
    lib.write_text(lib.read_text() + '\nfn broken() -> u32 { "not a number" }\n')
    with pytest.raises(BuildError) as info:
        cargo_build(build.out_dir, build)
    text = str(info.value)
    assert "cargo build of 'itest_broken' failed" in text
    assert "error[E0308]: mismatched types" in text and "src/lib.rs" in text
    # the CLI turns the same kind of failure into a non-zero exit with cargo's lines
    result = CliRunner().invoke(atrgen, ["build", "--no-build", "--out", str(tmp_path / "x"), "--name", "Bad"])
    assert result.exit_code == 2 and "BuildSettings.name: got 'Bad'" in result.output
    # a target whose standard library is missing is named before cargo compiles anything
    result = CliRunner().invoke(atrgen, ["build", "--out", str(tmp_path / "t"), "--target", "nonexistent-unknown-none"])
    assert result.exit_code == 2
    assert "--target: got 'nonexistent-unknown-none', expected a Rust target triple" in result.output
    installed = subprocess.run(["rustc", "--print", "sysroot"], capture_output=True, text=True, check=True).stdout
    missing = next(
        t
        for t in ("riscv32imc-unknown-none-elf", "mips64-openwrt-linux-musl", "aarch64-unknown-linux-gnu")
        if not (Path(installed.strip()) / "lib" / "rustlib" / t).is_dir()
    )
    result = CliRunner().invoke(atrgen, ["build", "--out", str(tmp_path / "t"), "--target", missing])
    assert result.exit_code == 2, result.output
    assert f"--target: got '{missing}', expected an installed target" in result.output
    assert f"rustup target add {missing}" in result.output and "cargo build" not in result.output
    # with --no-build the crate is generated all the same (it may be built where the target is installed)
    result = CliRunner().invoke(atrgen, ["build", "--no-build", "--out", str(tmp_path / "t"), "--target", missing])
    assert result.exit_code == 0, result.output


def test_generated_c_has_no_mutable_state(alm_crate: Path) -> None:
    """Reentrancy: the compiled C object has no writable data (no .data/.bss symbols)."""
    obj = alm_crate.parent / "functions.o"
    subprocess.run(["cc", "-O3", "-c", str(alm_crate / "c" / "itest_alm_functions.c"), "-o", str(obj)], check=True)
    symbols = [
        ln.split()
        for ln in subprocess.run(["nm", str(obj)], check=True, capture_output=True, text=True).stdout.splitlines()
    ]
    kinds = {fields[-2] for fields in symbols if len(fields) >= 2}
    assert not kinds & {"D", "d", "B", "b", "C"}, symbols
    # every global symbol it defines carries the solver's prefix, so two solvers cannot clash
    globals_ = [fields[2] for fields in symbols if len(fields) == 3 and fields[1] in "TR"]
    assert globals_ and all(name.startswith("itest_alm_") for name in globals_), globals_


def scratch_binary(root: Path, name: str, deps: dict[str, Path], main_rs: str, *, release: bool = True) -> Path:
    """Build a binary crate at `root` (its own workspace) depending on the given crates by path;
    returns the executable. Shared by the tests that drive a runtime or a generated crate from Rust."""
    (root / "src").mkdir(parents=True)
    dep_lines = "\n".join(f'{dep} = {{ path = "{path}" }}' for dep, path in deps.items())
    (root / "Cargo.toml").write_text(
        f'[package]\nname = "{name}"\nversion = "0.1.0"\nedition = "2021"\n\n[dependencies]\n{dep_lines}\n\n'
        "[profile.release]\nopt-level = 3\nlto = true\ncodegen-units = 1\n\n[workspace]\n"
    )
    (root / "src" / "main.rs").write_text(main_rs)
    cmd = ["cargo", "build", "--message-format=json-render-diagnostics", *(["--release"] if release else [])]
    out = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    exe = [json.loads(ln).get("executable") for ln in out.stdout.splitlines() if '"executable"' in ln]
    exe = [e for e in exe if e and e.endswith(name)]
    assert exe, out.stdout[-2000:]
    return Path(exe[0])


def test_two_solvers_link_into_one_binary(rosen_crate: Path, alm_crate: Path, tmp_path: Path) -> None:
    """A scratch crate depending on both by path: one binary, both solvers, no symbol clash, and
    solvers running in four threads at once agree bit for bit with one thread (reentrant C)."""
    main_rs = textwrap.dedent("""\
        fn main() {
            let mut a = itest_rosen::new_solver().expect("rosenbrock solver");
            let mut b = itest_alm::new_solver().expect("alm solver");
            let mut ua = vec![0.5, 0.25];
            let sa = a.solve(&[1.0, 100.0], &mut ua, None, None).expect("rosenbrock solve");
            let mut ub = vec![0.0; itest_alm::NUM_DECISION_VARIABLES];
            let sb = b.solve(&[1.5, 1.0, -0.5], &mut ub, None, None).expect("alm solve");
            let show = |v: &[f64]| v.iter().map(|x| format!("{x}")).collect::<Vec<_>>().join(" ");
            println!("{} {} {}", sa.exit_status, sa.cost, show(&ua));
            println!("{} {} {}", sb.exit_status, sb.cost, show(&ub));
            // Reentrancy: solvers in four threads at once give bit-identical results to one thread.
            let run = || {
                let mut s = itest_alm::new_solver().expect("alm solver");
                let mut r = itest_rosen::new_solver().expect("rosenbrock solver");
                let mut out = Vec::new();
                for i in 0..200 {
                    let mut u = vec![0.0; 3];
                    let p = [1.5 - 0.01 * i as f64, 1.0, -0.5];
                    s.solve(&p, &mut u, None, None).expect("alm solve");
                    let mut v = vec![0.5, 0.25];
                    r.solve(&[1.0, 1.0 + i as f64], &mut v, None, None).expect("rosenbrock solve");
                    out.push((u, v));
                }
                out
            };
            let reference = run();
            let threads: Vec<_> = (0..4).map(|_| std::thread::spawn(run)).collect();
            let same = threads
                .into_iter()
                .all(|t| t.join().expect("thread") == reference);
            println!("threads agree: {same}");
        }
        """)
    exe = str(
        scratch_binary(tmp_path / "both", "itest_both", {"itest_rosen": rosen_crate, "itest_alm": alm_crate}, main_rs)
    )
    lines = subprocess.run([exe], check=True, capture_output=True, text=True).stdout.splitlines()
    assert lines[0].startswith("Converged") and lines[1].startswith("Converged"), lines
    assert lines[2] == "threads agree: true"
    # same numbers as the separate servers give
    with running(rosen_crate / "bin" / "itest_rosen-server") as port:
        ra = one_shot(port, {"Run": {"parameter": [1.0, 100.0], "initial_guess": [0.5, 0.25]}})
    with running(alm_crate / "bin" / "itest_alm-server") as port:
        rb = one_shot(port, {"Run": {"parameter": [1.5, 1.0, -0.5]}})
    for line, reply in zip(lines[:2], (ra, rb), strict=True):
        got = [float(v) for v in line.split()[1:]]
        np.testing.assert_allclose(got, [reply["cost"], *reply["solution"]], rtol=1e-12, atol=1e-15)
    syms = subprocess.run(["nm", exe], check=True, capture_output=True, text=True).stdout
    # Each solver's evaluation kernel is linked, under its own prefix: rosen is penalty-only (the fused
    # NAME_psi_grad), itest_alm has F1 in a box C (the fused NAME_alm_psi_grad); both call NAME_constraints
    # after an inner solve that did not end on its last point. An unused NAME_cost_grad may be dropped by the linker.
    for name in ("itest_rosen_psi_grad", "itest_alm_alm_psi_grad", "itest_rosen_constraints", "itest_alm_constraints"):
        assert f" T {name}\n" in syms, name


def test_crate_copied_elsewhere_builds_offline_with_vendored_deps(rosen_crate: Path, tmp_path: Path) -> None:
    """--vendor, then the folder alone (no atrgen tree, empty CARGO_HOME, --offline) still builds."""
    problem_file = rosen_crate.parent / "rosen_problem.py"
    src = tmp_path / "vendored"
    result = CliRunner().invoke(
        atrgen, ["build", str(problem_file), "--name", "itest_rosen", "--out", str(src), "--no-build", "--vendor"]
    )
    assert result.exit_code == 0, result.output
    assert (src / ".cargo" / "config.toml").is_file()
    assert any(d.name.startswith("serde_json-") for d in (src / "vendor").iterdir())
    moved = tmp_path / "elsewhere" / "robot"
    shutil.copytree(src, moved)
    shutil.rmtree(src)
    env = dict(os.environ)
    env["CARGO_HOME"] = str(tmp_path / "empty_cargo_home")  # no registry cache: only vendor/ can serve
    env["CARGO_TARGET_DIR"] = str(tmp_path / "target")  # a robot has its own target dir too
    rustup_home = Path(os.environ.get("RUSTUP_HOME", Path.home() / ".rustup"))
    env["RUSTUP_HOME"] = str(rustup_home)
    cargo = shutil.which("cargo")
    assert cargo is not None
    out = subprocess.run([cargo, "build", "--offline", "--bins"], cwd=moved, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    binary = tmp_path / "target" / "debug" / "itest_rosen-server"
    help_text = subprocess.run([str(binary), "--help"], capture_output=True, text=True)
    assert help_text.returncode == 0 and "--port" in help_text.stdout


HOSTILE_MAIN = """\
// Hostile inputs into the generated Solver::solve: every line is the case and Ok/Err, never a panic.
fn show(r: Result<itest_alm::runtime::SolverStatus, itest_alm::runtime::SolverError>) -> String {
    match r {
        Ok(s) => format!("ok {} {}", s.exit_status, s.cost.is_finite()),
        Err(e) => format!("err {e}"),
    }
}

fn main() {
    let mut s = itest_alm::new_solver().expect("alm solver");
    let n = itest_alm::NUM_DECISION_VARIABLES;
    let good = [1.5, 1.0, -0.5];
    let cases: Vec<(&str, Vec<f64>, Vec<f64>, Option<Vec<f64>>, Option<f64>)> = vec![
        ("nan p", vec![f64::NAN, 1.0, 0.0], vec![0.0; n], None, None),
        ("inf p", vec![f64::INFINITY, 1.0, 0.0], vec![0.0; n], None, None),
        ("-inf p", vec![0.0, f64::NEG_INFINITY, 0.0], vec![0.0; n], None, None),
        ("huge p", vec![1e300, -1e300, 1e300], vec![0.0; n], None, None),
        ("max p", vec![f64::MAX; 3], vec![0.0; n], None, None),
        ("tiny p", vec![5e-324, -5e-324, 0.0], vec![0.0; n], None, None),
        ("nan u", good.to_vec(), vec![f64::NAN; n], None, None),
        ("huge u", good.to_vec(), vec![1e300; n], None, None),
        ("short p", vec![1.0], vec![0.0; n], None, None),
        ("long u", good.to_vec(), vec![0.0; n + 1], None, None),
        ("empty u", good.to_vec(), vec![], None, None),
        ("nan y0", good.to_vec(), vec![0.0; n], Some(vec![f64::NAN, 0.0]), None),
        ("huge y0", good.to_vec(), vec![0.0; n], Some(vec![1e300, -1e300]), None),
        ("short y0", good.to_vec(), vec![0.0; n], Some(vec![0.0]), None),
        ("nan c0", good.to_vec(), vec![0.0; n], None, Some(f64::NAN)),
        ("zero c0", good.to_vec(), vec![0.0; n], None, Some(0.0)),
        ("negative c0", good.to_vec(), vec![0.0; n], None, Some(-1.0)),
        ("inf c0", good.to_vec(), vec![0.0; n], None, Some(f64::INFINITY)),
        ("huge c0", good.to_vec(), vec![0.0; n], None, Some(1e300)),
        ("good again", good.to_vec(), vec![0.0; n], None, None),
    ];
    for (label, p, mut u, y0, c0) in cases {
        println!("{label}: {}", show(s.solve(&p, &mut u, y0.as_deref(), c0)));
    }
}
"""


def test_hostile_numbers_into_the_generated_solver_are_errors_not_panics(alm_crate: Path, tmp_path: Path) -> None:
    """NaN/inf/huge parameters, guesses, multipliers and penalties, wrong lengths: each solve returns
    (an error for the non-finite and mis-sized ones), the process never panics, and the solver still
    solves the good problem afterwards."""
    exe = scratch_binary(tmp_path / "hostile", "itest_hostile", {"itest_alm": alm_crate}, HOSTILE_MAIN)
    run = subprocess.run([str(exe)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and "panicked" not in run.stderr, run.stderr
    got = dict(line.split(": ", 1) for line in run.stdout.splitlines())
    expected_errors = {
        "nan p": "err non-finite value (NaN or infinity) in the parameter",
        "inf p": "err non-finite value (NaN or infinity) in the parameter",
        "-inf p": "err non-finite value (NaN or infinity) in the parameter",
        "nan u": "err non-finite value (NaN or infinity) in the initial guess",
        "short p": "err parameter: got length 1, expected 3",
        "long u": "err initial guess: got length 4, expected 3",
        "empty u": "err initial guess: got length 0, expected 3",
        "nan y0": "err non-finite value (NaN or infinity) in the initial multipliers",
        "short y0": "err initial multipliers: got length 1, expected 2",
    }
    for label, text in expected_errors.items():
        assert got[label] == text, (label, got[label])
    for label in ("nan c0", "zero c0", "negative c0", "inf c0"):
        assert got[label].startswith("err ") and "penalty" in got[label], (label, got[label])
    # finite but absurd inputs: an outcome or a non-finite error, whichever the arithmetic gives
    for label in ("huge p", "max p", "huge u", "huge y0", "huge c0"):
        assert got[label].startswith(("ok ", "err non-finite", "err projection")), (label, got[label])
    assert got["tiny p"].startswith("ok Converged true")
    assert got["good again"] == "ok Converged true"


def test_generated_crate_is_clippy_clean(alm_crate: Path) -> None:
    out = subprocess.run(
        ["cargo", "clippy", "--release", "--all-targets", "--", "-D", "warnings"],
        cwd=alm_crate,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    # rustfmt-clean as generated, every file (the runtime and server copies included)
    fmt = subprocess.run(["cargo", "fmt", "--all", "--check"], cwd=alm_crate, capture_output=True, text=True)
    assert fmt.returncode == 0, fmt.stdout[-4000:] + fmt.stderr[-2000:]


def test_no_build_in_between_does_not_leave_a_stale_binary(rosen_crate: Path, tmp_path: Path) -> None:
    """Generate a changed crate with --no-build, then build: cargo must run (the binary is stale)."""
    src = (rosen_crate.parent / "rosen_problem.py").read_text()
    changed = tmp_path / "rosen_problem.py"
    changed.write_text(src.replace("max_outer_iterations=30", "max_outer_iterations=31"))
    out = tmp_path / "crate"
    shutil.copytree(rosen_crate, out, ignore=shutil.ignore_patterns("target"))
    args = ["build", str(changed), "--name", "itest_rosen", "--out", str(out)]
    generated = CliRunner().invoke(atrgen, [*args, "--no-build"])
    assert generated.exit_code == 0, generated.output
    result = CliRunner().invoke(atrgen, args)
    assert result.exit_code == 0, result.output
    assert "cargo build" in result.output and "up to date" not in result.output
    assert json.loads((out / "atrgen.json").read_text())["solver_settings"]["max_outer_iterations"] == 31
