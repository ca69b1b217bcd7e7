"""Problem -> crate on disk -> `cargo build` -> `DIR/bin/NAME-server`.

The build is skipped when the crate's manifest hash equals the hash of the new inputs, the files
on disk are the generated ones, and the binary was built from them. cargo's progress is streamed
compactly; a failed build raises `BuildError` with cargo's own error lines.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from atrgen.casadi_codegen import generated_banner
from atrgen.errors import AtrgenError, BuildError, ConfigError
from atrgen.ocp import OptimalControlProblem
from atrgen.problem import Problem
from atrgen.render import RenderedCrate, read_manifest, render_crate, write_crate
from atrgen.settings import BuildSettings, SolverSettings

__all__ = ["BuildResult", "build_crate", "cargo_build", "cargo_vendor", "server_binary_path", "as_problem",
           "check_target_installed"]

Echo = Callable[[str], None]
# cargo status lines worth showing while it runs (the rest is noise or goes into the error report).
_PROGRESS = re.compile(r"^\s*(Compiling|Finished|Downloaded|Downloading|Updating|Locking|Vendoring|Checking)\b")
_VENDOR_CONFIG = """{banner}
# Offline builds: every dependency is read from vendor/ (written by `atrgen build --vendor`).
[source.crates-io]
replace-with = "vendored-sources"

[source.vendored-sources]
directory = "vendor"
"""


@dataclass(frozen=True)
class BuildResult:
    """What `build_crate` did."""

    crate_dir: Path
    binary: Path | None  # DIR/bin/NAME-server, None with --no-build
    skipped: bool  # True when nothing changed and the binary was already there
    changed_files: list[str] = field(default_factory=list)
    input_hash: str = ""
    extension: Path | None = None  # DIR/lib/<identity>/NAME.abi3.so with python=True


def as_problem(obj: Any, where: str = "problem") -> Problem:
    """Accept a Problem or an OptimalControlProblem (lowered here)."""
    if isinstance(obj, OptimalControlProblem):
        try:
            return obj.to_problem()
        except AtrgenError:
            raise
        except Exception as err:  # the dynamics and costs are user callbacks; they may raise anything
            raise ConfigError(f"{where}: lowering the optimal-control problem failed in a user function "
                              f"(dynamics, cost or constraint): {type(err).__name__}: {err}") from None
    if isinstance(obj, Problem):
        return obj
    raise ConfigError(f"{where}: got {type(obj).__name__}, expected an atrgen Problem or OptimalControlProblem")


def server_binary_path(crate_dir: Path, name: str) -> Path:
    """Where `atrgen build` puts the server executable (independent of CARGO_TARGET_DIR)."""
    return Path(crate_dir) / "bin" / f"{name}-server"


def build_crate(
    problem: Problem | OptimalControlProblem,
    build: BuildSettings,
    solver: SolverSettings | None = None,
    *,
    no_build: bool = False,
    description: str = "",
    extra_manifest: dict[str, Any] | None = None,
    notes: str = "",
    echo: Echo | None = None,
    python: bool = False,
) -> BuildResult:
    """Render the crate for `problem` into `build.out_dir` and (unless `no_build`) build its server;
    with `python`, also its CPython extension module (see `atrgen.extension`)."""
    say = echo or (lambda _line: None)
    if python and no_build:
        raise ConfigError("--python: builds the extension module, so it cannot go with --no-build")
    if python and build.target:
        raise ConfigError(f"--python: builds for this machine's Python, so it cannot go with --target {build.target}")
    prob = as_problem(problem)
    if build.target and not no_build:
        check_target_installed(build.target)
    rendered = render_crate(prob, build, solver, description=description, extra_manifest=extra_manifest, notes=notes)
    crate_dir = Path(build.out_dir)
    binary = server_binary_path(crate_dir, build.name)
    old = read_manifest(crate_dir)
    # ... and the files on disk are still the generated ones (not edited or deleted by hand)
    unchanged = old is not None and old.get("input_hash") == rendered.input_hash and _on_disk(rendered, crate_dir)
    # The binary is current only if it was built from exactly these inputs (a --no-build run in between
    # updates the manifest but not the binary), which the stamp next to it records.
    stamp = binary.with_name(binary.name + ".input-hash")
    binary_current = binary.is_file() and stamp.is_file() and stamp.read_text().strip() == rendered.input_hash
    if unchanged and (no_build or binary_current) and (not build.vendor or (crate_dir / "vendor").is_dir()):
        say(f"{crate_dir}: up to date (input hash {rendered.input_hash[:12]})")
        extension = _extension(rendered, crate_dir, build, say) if python else None
        return BuildResult(crate_dir, None if no_build else binary, True, [], rendered.input_hash, extension)

    changed = _write(rendered, crate_dir)
    say(f"generated {crate_dir} ({len(changed)} file(s) written)")
    if build.vendor:
        cargo_vendor(crate_dir, echo=say)
    if no_build:
        return BuildResult(crate_dir, None, False, changed, rendered.input_hash)
    built = cargo_build(crate_dir, build, echo=say)
    binary.parent.mkdir(parents=True, exist_ok=True)
    tmp = binary.with_name(binary.name + ".tmp")
    shutil.copy2(built, tmp)
    # rename over the old file: a server still running from it keeps its inode ("text file busy" otherwise)
    os.replace(tmp, binary)
    stamp.write_text(rendered.input_hash + "\n")
    extension = _extension(rendered, crate_dir, build, say) if python else None
    return BuildResult(crate_dir, binary, False, changed, rendered.input_hash, extension)


def _extension(rendered: RenderedCrate, crate_dir: Path, build: BuildSettings, say: Echo) -> Path:
    from atrgen.extension import build_extension

    return build_extension(crate_dir, build.name, rendered.manifest["crate_version"], debug=build.debug, echo=say)


def _on_disk(rendered: RenderedCrate, crate_dir: Path) -> bool:
    """Every file of `rendered` exists below `crate_dir` with exactly these bytes."""
    for rel, data in rendered.files.items():
        path = crate_dir / rel
        try:
            if path.stat().st_size != len(data) or path.read_bytes() != data:
                return False
        except OSError:
            return False
    return True


def _write(rendered: RenderedCrate, crate_dir: Path) -> list[str]:
    try:
        return write_crate(rendered, crate_dir)
    except OSError as err:
        raise ConfigError(f"--out: cannot write the crate to {str(crate_dir)!r} ({err.strerror})") from None


def check_target_installed(target: str) -> None:
    """Fail early, naming the fix, when the Rust standard library for `target` is not installed.

    (cargo would otherwise compile the dependencies before rustc says "can't find crate for `std`".)
    Without a usable rustc the check is left to cargo.
    """
    rustc = os.environ.get("RUSTC") or shutil.which("rustc")
    if not rustc:
        return
    try:
        sysroot = subprocess.run([rustc, "--print", "sysroot"], capture_output=True, text=True, check=True).stdout
        known = subprocess.run([rustc, "--print", "target-list"], capture_output=True, text=True,
                               check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return
    if target not in known:
        raise ConfigError(f"--target: got {target!r}, expected a Rust target triple (`rustc --print target-list`)")
    rustlib = Path(sysroot.strip()) / "lib" / "rustlib"
    if not (rustlib / target / "lib").is_dir():
        installed = sorted(d.name for d in rustlib.iterdir() if (d / "lib").is_dir()) if rustlib.is_dir() else []
        raise ConfigError(f"--target: got {target!r}, expected an installed target (installed: "
                          f"{', '.join(installed) or 'none'}); run `rustup target add {target}`")


def _cargo() -> str:
    cargo = shutil.which("cargo")
    if cargo is None:
        raise BuildError("cargo was not found on PATH; install Rust (https://rustup.rs) or use --no-build")
    return cargo


def _run_streaming(cmd: list[str], cwd: Path, echo: Echo,
                   extra_env: dict[str, str] | None = None) -> tuple[int, list[str], list[str]]:
    """Run `cmd`, echoing cargo's progress lines from stderr; returns (code, stdout lines, stderr lines)."""
    env = {**os.environ, **(extra_env or {})}
    env.setdefault("CARGO_TERM_COLOR", "never")
    env["CARGO_TERM_PROGRESS_WHEN"] = "never"
    try:
        proc = subprocess.Popen(
            cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, errors="replace"
        )
    except OSError as err:
        raise BuildError(f"could not start cargo ({err.strerror})", cmd) from None
    out_lines: list[str] = []

    def read_stdout() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            out_lines.append(line.rstrip("\n"))

    reader = threading.Thread(target=read_stdout, daemon=True)
    reader.start()
    err_lines: list[str] = []
    assert proc.stderr is not None
    for line in proc.stderr:
        line = line.rstrip("\n")
        err_lines.append(line)
        if _PROGRESS.match(line):
            echo("  " + line.strip())
    code = proc.wait()
    reader.join()
    return code, out_lines, err_lines


def _error_report(err_lines: list[str], limit: int = 80) -> str:
    """cargo's own error lines: from the first `error`/`warning: ` diagnostic on, progress lines dropped."""
    lines = [ln for ln in err_lines if not _PROGRESS.match(ln)]
    start = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("error")), 0)
    tail = lines[start:]
    if len(tail) > limit:
        tail = tail[:limit] + [f"... ({len(tail) - limit} more lines)"]
    return "\n".join(tail)


def cargo_build(crate_dir: Path, build: BuildSettings, echo: Echo | None = None) -> Path:
    """`cargo build` the crate; returns the path of the `NAME-server` executable cargo produced."""
    say = echo or (lambda _line: None)
    crate_dir = Path(crate_dir).resolve()
    cmd = [_cargo(), "build", "--manifest-path", str(crate_dir / "Cargo.toml"), "--bins",
           "--message-format=json-render-diagnostics"]
    if not build.debug:
        cmd.append("--release")
    if build.target:
        cmd += ["--target", build.target]
    if (crate_dir / ".cargo" / "config.toml").is_file() and (crate_dir / "vendor").is_dir():
        cmd.append("--offline")
    say(f"cargo build ({build.profile}{', ' + build.target if build.target else ''}) of {build.name} ...")
    code, out_lines, err_lines = _run_streaming(cmd, crate_dir, say)
    if code != 0:
        raise BuildError(f"cargo build of {build.name!r} failed (exit code {code})", cmd, _error_report(err_lines))
    wanted = build.server_binary_name
    exe = None
    for line in out_lines:
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if msg.get("reason") == "compiler-artifact" and msg.get("target", {}).get("name") == wanted:
            exe = msg.get("executable") or exe
    if not exe or not Path(exe).is_file():
        raise BuildError(f"cargo build of {build.name!r} succeeded but produced no {wanted} executable", cmd,
                         _error_report(err_lines))
    return Path(exe)


def cargo_vendor(crate_dir: Path, echo: Echo | None = None) -> None:
    """`cargo vendor` into `crate_dir/vendor` and point `.cargo/config.toml` at it, for offline builds."""
    say = echo or (lambda _line: None)
    crate_dir = Path(crate_dir).resolve()
    config = crate_dir / ".cargo" / "config.toml"
    # cargo vendor must see crates.io itself, not an earlier vendor config.
    if config.is_file():
        config.unlink()
    cmd = [_cargo(), "vendor", "--manifest-path", str(crate_dir / "Cargo.toml"), "--versioned-dirs", "vendor"]
    say("cargo vendor ...")
    code, _out, err_lines = _run_streaming(cmd, crate_dir, say)
    if code != 0:
        raise BuildError("cargo vendor failed", cmd, _error_report(err_lines))
    config.parent.mkdir(parents=True, exist_ok=True)
    config.write_text(_VENDOR_CONFIG.format(banner=generated_banner("#")), encoding="utf-8")
