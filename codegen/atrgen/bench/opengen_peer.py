"""Optimization Engine as a peer: its own code generator (`opengen`), its own crate, its own TCP server.

The OpEn solver is generated for the same `BenchProblem` and the same solver settings as atrgen's,
built in release mode (sharing `CARGO_TARGET_DIR`), then timed two ways:

* in-process: a small Rust program linking the generated OpEn crate replays the workload (written
  next to the crate, outside git);
* over TCP: its `tcp_iface_NAME` server, one-shot requests (the only form OpEn's server speaks).

`opengen` is a benchmark-only dependency; `available()` says whether it is installed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from atrgen.bench.cargo_env import cargo_target_dir
from atrgen.bench.formulation import BenchProblem
from atrgen.build import default_cargo_target_dir
from atrgen.errors import BuildError

OPEN_NAME = "open_atr_formation"

# The in-process replay program; it reads and writes the files of `atrgen.bench.records`.
_BENCH_MAIN = r"""//! Replays a recorded workload through the generated OpEn solver (in-process).
use std::io::{Read, Write};
use std::time::Instant;

fn fail(msg: String) -> ! {
    eprintln!("open-bench: {msg}");
    std::process::exit(2)
}

fn read_workload(path: &str) -> (usize, usize, Vec<f64>) {
    let mut data = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut data))
        .unwrap_or_else(|e| fail(format!("cannot read workload {path}: {e}")));
    if data.len() < 24 || &data[0..8] != b"ATRWKLD1" {
        fail(format!("workload {path}: not an ATRWKLD1 file"));
    }
    let word = |i: usize| u64::from_le_bytes(data[i..i + 8].try_into().unwrap_or([0; 8])) as usize;
    let (rows, cols) = (word(8), word(16));
    if data.len() != 24 + 8 * rows * cols {
        fail(format!("workload {path}: {} bytes, expected {}", data.len(), 24 + 8 * rows * cols));
    }
    let values = data[24..]
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
        .collect();
    (rows, cols, values)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 5 || args[3] != "--mode" || (args[4] != "warm" && args[4] != "cold") {
        fail("usage: open-bench WORKLOAD RESULTS --mode warm|cold".to_string());
    }
    let (rows, cols, params) = read_workload(&args[1]);
    let n_u = NAME::NAME_UPPER_NUM_DECISION_VARIABLES;
    if cols != NAME::NAME_UPPER_NUM_PARAMETERS {
        fail(format!("workload has {cols} parameters per problem, expected {}", NAME::NAME_UPPER_NUM_PARAMETERS));
    }
    let warm = args[4] == "warm";
    let mut cache = NAME::initialize_solver();
    let mut u = vec![0.0; n_u];
    let mut out: Vec<u8> = Vec::with_capacity(24 + rows * (8 + n_u) * 8);
    out.extend_from_slice(b"ATRRES01");
    out.extend_from_slice(&(rows as u64).to_le_bytes());
    out.extend_from_slice(&(n_u as u64).to_le_bytes());
    for k in 0..rows {
        let p = &params[k * cols..(k + 1) * cols];
        if !warm {
            u.iter_mut().for_each(|x| *x = 0.0);
        }
        let t0 = Instant::now();
        let result = NAME::solve(p, &mut cache, &mut u, &None, &None);
        let wall = t0.elapsed().as_secs_f64();
        let mut rec = [0.0f64; 8];
        rec[0] = wall;
        match result {
            Ok(s) => {
                rec[1] = s.solve_time().as_secs_f64();
                rec[2] = match s.exit_status() {
                    optimization_engine::core::ExitStatus::Converged => 0.0,
                    optimization_engine::core::ExitStatus::NotConvergedIterations => 1.0,
                    optimization_engine::core::ExitStatus::NotConvergedOutOfTime => 2.0,
                };
                rec[3] = s.num_outer_iterations() as f64;
                rec[4] = s.num_inner_iterations() as f64;
                rec[5] = s.cost();
                rec[6] = s.f2_norm();
                rec[7] = s.penalty();
            }
            Err(_) => {
                rec[2] = 3.0;
                u.iter_mut().for_each(|x| *x = 0.0);
            }
        }
        for v in rec.iter().chain(u.iter()) {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    std::fs::File::create(&args[2])
        .and_then(|mut f| f.write_all(&out))
        .unwrap_or_else(|e| fail(format!("cannot write {}: {e}", args[2])));
}
"""

_BENCH_CARGO = """[package]
name = "BENCH_PACKAGE"
version = "0.0.0"
edition = "2021"
publish = false

[dependencies]
NAME = { path = "../NAME" }
optimization_engine = "OPEN_VERSION"

[[bin]]
name = "BENCH_BIN"
path = "main.rs"

[profile.release]
opt-level = 3
"""


def available() -> bool:
    """Whether `opengen` (the `bench` extra) is installed."""
    try:
        import opengen  # noqa: F401
    except ImportError:
        return False
    return True


def _target_dir() -> Path:
    return default_cargo_target_dir().resolve()


def _fingerprint(problem: BenchProblem, settings: dict[str, Any]) -> str:
    h = hashlib.sha256()
    h.update(str(problem.cost).encode())
    h.update(str(problem.f2).encode())
    h.update(problem.umin.tobytes() + problem.umax.tobytes())
    h.update(json.dumps(settings, sort_keys=True).encode())
    h.update(_BENCH_MAIN.encode() + _BENCH_CARGO.encode())
    return h.hexdigest()


def build(
    problem: BenchProblem,
    settings: dict[str, Any],
    build_dir: Path,
    name: str = OPEN_NAME,
    log: Callable[[str], None] = print,
    og_problem: Any = None,
    fingerprint: str = "",
) -> dict[str, Any]:
    """Generate and build the OpEn solver, its TCP server and the in-process replay program.

    `settings` uses atrgen's `SolverSettings` field names. Skipped when the inputs' hash has not
    changed and the binaries exist. Returns the paths of the two binaries and the build time. `name`
    (the OpEn optimizer's name) keeps differently-configured builds apart in the shared target dir.
    `og_problem` (an `opengen.builder.Problem`, with `fingerprint` a digest of what it holds) replaces the
    penalty-form problem made from `problem` (the fleet benchmark gives OpEn its ALM form this way).
    """
    import opengen as og

    build_dir = build_dir.resolve()
    target = _target_dir()
    bench_bin = target / "release" / f"{name}-bench"
    tcp_bin = target / "release" / f"tcp_iface_{name}"
    stamp = build_dir / f"{name}.atrgen-bench.hash"
    digest = _fingerprint(problem, settings) + name + fingerprint
    if stamp.exists() and stamp.read_text() == digest and bench_bin.exists() and tcp_bin.exists():
        return {"bench_binary": bench_bin, "tcp_binary": tcp_bin, "build_s": 0.0, "cached": True}

    t0 = time.perf_counter()
    with cargo_target_dir(target):
        if og_problem is None:
            og_problem = (
                og.builder.Problem(problem.u, problem.p, problem.cost)
                .with_penalty_constraints(problem.f2)
                .with_constraints(og.constraints.Rectangle(problem.umin.tolist(), problem.umax.tolist()))
            )
        meta = og.config.OptimizerMeta().with_optimizer_name(name)
        tcp = og.config.TcpServerConfiguration(bind_port=8334)
        build_config = (
            og.config.BuildConfiguration()
            .with_build_directory(str(build_dir))
            .with_build_mode("release")
            .with_tcp_interface_config(tcp)
        )
        solver_config = _solver_config(og, settings)
        builder = og.builder.OpEnOptimizerBuilder(og_problem, meta, build_config, solver_config)
        builder.with_verbosity_level(0)
        try:
            builder.build()
        except Exception as exc:  # opengen raises bare Exception on cargo failure
            raise BuildError(f"opengen could not build the OpEn solver: {exc}") from exc

        open_version = _open_version(build_dir / name)
        bench_src = build_dir / f"{name}_bench"
        bench_src.mkdir(parents=True, exist_ok=True)
        main_rs = _BENCH_MAIN.replace("NAME_UPPER", name.upper()).replace("NAME", name)
        (bench_src / "main.rs").write_text(main_rs)
        cargo = (
            _BENCH_CARGO.replace("BENCH_PACKAGE", f"{name}_bench")
            .replace("BENCH_BIN", f"{name}-bench")
            .replace("NAME", name)
            .replace("OPEN_VERSION", open_version)
        )
        (bench_src / "Cargo.toml").write_text(cargo)
        cmd = ["cargo", "build", "--release", "--quiet"]
        proc = subprocess.run(cmd, cwd=bench_src, capture_output=True, text=True)
        if proc.returncode != 0:
            raise BuildError("the OpEn in-process bench program did not build", cmd, proc.stderr[-3000:])
    stamp.write_text(digest)
    return {"bench_binary": bench_bin, "tcp_binary": tcp_bin, "build_s": time.perf_counter() - t0, "cached": False}


def build_python(
    problem: BenchProblem,
    settings: dict[str, Any],
    build_dir: Path,
    name: str = OPEN_NAME + "_py",
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """OpEn's own Python bindings of the same solver (`with_build_python_bindings()`, PyO3 0.12, no TCP).

    Returns the path of the module file `build_dir/name/name.so` and the build time; skipped when the
    inputs' hash is unchanged. opengen copies the module from the bindings' own target/ folder, so the
    build runs without CARGO_TARGET_DIR (it compiles OpEn's dependencies once more, there).
    """
    import opengen as og

    build_dir = build_dir.resolve()
    module = build_dir / name / f"{name}.so"
    stamp = build_dir / f"{name}.atrgen-bench.hash"
    digest = _fingerprint(problem, settings) + name + "python"
    if stamp.exists() and stamp.read_text() == digest and module.exists():
        return {"module": module, "build_s": 0.0, "cached": True}
    t0 = time.perf_counter()
    saved = {key: os.environ.pop(key, None) for key in ("CARGO_TARGET_DIR",)}
    # PyO3 0.12 finds its Python through PYTHON_SYS_EXECUTABLE: this interpreter.
    os.environ["PYTHON_SYS_EXECUTABLE"] = sys.executable
    try:
        og_problem = (
            og.builder.Problem(problem.u, problem.p, problem.cost)
            .with_penalty_constraints(problem.f2)
            .with_constraints(og.constraints.Rectangle(problem.umin.tolist(), problem.umax.tolist()))
        )
        meta = og.config.OptimizerMeta().with_optimizer_name(name)
        build_config = (
            og.config.BuildConfiguration()
            .with_build_directory(str(build_dir))
            .with_build_mode("release")
            .with_build_python_bindings()
        )
        builder = og.builder.OpEnOptimizerBuilder(og_problem, meta, build_config, _solver_config(og, settings))
        builder.with_verbosity_level(0)
        try:
            builder.build()
        except Exception as exc:  # opengen raises bare Exception on cargo failure
            raise BuildError(f"opengen could not build its Python bindings: {exc}") from exc
    finally:
        os.environ.pop("PYTHON_SYS_EXECUTABLE", None)
        for key, value in saved.items():
            if value is not None:
                os.environ[key] = value
    if not module.is_file():
        raise BuildError(f"opengen built no Python module {module}")
    stamp.write_text(digest)
    return {"module": module, "build_s": time.perf_counter() - t0, "cached": False}


def load_python(module_path: Path):  # type: ignore[no-untyped-def]
    """`NAME.solver()` of the module built by `build_python`."""
    import importlib.machinery
    import importlib.util

    name = module_path.name.split(".", 1)[0]
    loader = importlib.machinery.ExtensionFileLoader(name, str(module_path))
    spec = importlib.util.spec_from_file_location(name, module_path, loader=loader)
    if spec is None:
        raise BuildError(f"cannot load OpEn's Python module {module_path}")
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module.solver()


def _solver_config(og, settings: dict[str, Any]):  # type: ignore[no-untyped-def]
    """OpEn's SolverConfiguration with atrgen's `SolverSettings` field names."""
    return (
        og.config.SolverConfiguration()
        .with_tolerance(settings["tolerance"])
        .with_delta_tolerance(settings["delta_tolerance"])
        .with_initial_tolerance(settings["initial_tolerance"])
        .with_inner_tolerance_update_factor(settings["tolerance_update_factor"])
        .with_initial_penalty(settings["initial_penalty"])
        .with_penalty_weight_update_factor(settings["penalty_update_factor"])
        .with_sufficient_decrease_coefficient(settings["sufficient_decrease_coefficient"])
        .with_max_outer_iterations(settings["max_outer_iterations"])
        .with_max_inner_iterations(settings["max_inner_iterations"])
        .with_max_duration_micros(int(settings["max_duration"] * 1e6))
        .with_lbfgs_memory(settings["lbfgs_memory"])
    )


def _open_version(crate_dir: Path) -> str:
    """The `optimization_engine` version cargo resolved for the generated crate (pinned for the bench program)."""
    lock = crate_dir / "Cargo.lock"
    if lock.exists():
        text = lock.read_text()
        marker = 'name = "optimization_engine"\nversion = "'
        i = text.find(marker)
        if i >= 0:
            return "=" + text[i + len(marker) :].split('"', 1)[0]
    return "*"


def free_port() -> int:
    """A TCP port nobody listens on right now (the OpEn server cannot bind port 0 and report it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@contextlib.contextmanager
def tcp_server(binary: Path, timeout: float = 10.0) -> Iterator[tuple[int, int]]:
    """Run OpEn's TCP server; yields (port, pid) once it answers a ping, kills it afterwards."""
    port = free_port()
    proc = subprocess.Popen(
        [str(binary), "--ip", "127.0.0.1", "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + timeout
        while True:
            try:
                if json.loads(one_shot(port, b'{"Ping": 1}')).get("Pong") == 1:
                    break
            except (OSError, ValueError):
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise BuildError(f"OpEn TCP server {binary} did not answer a ping on port {port} within {timeout} s")
            time.sleep(0.05)
        yield port, proc.pid
    finally:
        with contextlib.suppress(OSError):
            one_shot(port, b'{"Kill": 1}', expect_reply=False)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def one_shot(port: int, request: bytes, expect_reply: bool = True, host: str = "127.0.0.1") -> bytes:
    """OpEn's one-shot exchange: connect, send, half-close, read the reply until the server closes."""
    with socket.create_connection((host, port), timeout=10.0) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s.sendall(request)
        s.shutdown(socket.SHUT_WR)
        if not expect_reply:
            return b""
        chunks = []
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            chunks.append(chunk)
    return b"".join(chunks)
