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
from typing import TYPE_CHECKING, Any

from atrgen.bundle import BundleSettings, write_bundle
from atrgen.cross import (
    KNOWN_TARGETS,
    RustToolchain,
    check_c_toolchain,
    find_rust_toolchain,
    host_triple,
    linker_env_var,
)
from atrgen.errors import AtrgenError, BuildError, ConfigError
from atrgen.ocp import OptimalControlProblem
from atrgen.problem import Problem
from atrgen.render import RenderedCrate, read_manifest, render_crate, write_crate
from atrgen.settings import BuildSettings, SolverSettings

if TYPE_CHECKING:
    from atrgen.problems import ProblemSpec

__all__ = [
    "BuildResult",
    "build_crate",
    "cargo_build",
    "cargo_vendor",
    "server_binary_path",
    "as_problem",
    "check_target_installed",
    "cargo_target",
    "prepare_toolchain",
    "default_cargo_target_dir",
]

Echo = Callable[[str], None]
# cargo status lines worth showing while it runs (the rest is noise or goes into the error report).
_STATIC_FLAGS = "-C target-feature=+crt-static"
_PROGRESS = re.compile(r"^\s*(Compiling|Finished|Downloaded|Downloading|Updating|Locking|Vendoring|Checking)\b")
# cargo's own progress bar ("Building [=====>    ] 12/46: serde, ..."), redrawn with \r, read here as lines.
_PROGRESS_BAR = re.compile(r"^\s*Building \[")


@dataclass(frozen=True)
class BuildResult:
    """What `build_crate` did."""

    crate_dir: Path
    binary: Path | None  # DIR/bin/NAME-server, None with --no-build
    skipped: bool  # True when nothing changed and the binary was already there
    changed_files: list[str] = field(default_factory=list)
    input_hash: str = ""
    extension: Path | None = None  # DIR/lib/<identity>/NAME.abi3.so with python=True
    bundle: Path | None = None  # the deployment archive, with --bundle


def as_problem(obj: Any, where: str = "problem") -> Problem:
    """Accept a Problem or an OptimalControlProblem (lowered here)."""
    if isinstance(obj, OptimalControlProblem):
        try:
            return obj.to_problem()
        except AtrgenError:
            raise
        except Exception as err:  # the dynamics and costs are user callbacks; they may raise anything
            from atrgen.problems import describe_user_error

            raise ConfigError(
                f"{where}: lowering the optimal-control problem failed in a user function "
                f"(dynamics, cost or constraint): {describe_user_error(err)}"
            ) from None
    if isinstance(obj, Problem):
        return obj
    raise ConfigError(f"{where}: got {type(obj).__name__}, expected an atrgen Problem or OptimalControlProblem")


def default_cargo_target_dir() -> Path:
    """Where cargo builds every crate: `$CARGO_TARGET_DIR`, else `$XDG_CACHE_HOME/atrgen/target` (~/.cache/...).

    One directory for all crates, outside any clone or crate, so serde & co. compile once per machine.
    """
    given = os.environ.get("CARGO_TARGET_DIR")
    if given:
        return Path(given)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "atrgen" / "target"


def server_binary_path(crate_dir: Path, name: str, target: str | None = None) -> Path:
    """Where `atrgen build` puts the server executable (independent of CARGO_TARGET_DIR).

    DIR/bin/NAME-server is this machine's (what `atrgen serve` and `sim` run); a binary for another
    target goes to DIR/bin/TRIPLE/NAME-server, so a cross build never replaces the host's.
    """
    if target is not None and target != host_triple():
        return Path(crate_dir) / "bin" / target / f"{name}-server"
    return Path(crate_dir) / "bin" / f"{name}-server"


def cargo_target(build: BuildSettings) -> str | None:
    """The --target cargo is given: the requested one; with --static the host's if none was requested
    (crt-static needs an explicit --target, or the build scripts and serde's proc-macro would be static too)."""
    if build.target is None and build.static:
        host = host_triple()
        if host is None:
            raise BuildError("--static: cannot tell this machine's target triple (`rustc -vV` failed)")
        return host
    return build.target


def prepare_toolchain(build: BuildSettings) -> RustToolchain | None:
    """Check everything a (cross) build of `build` needs before cargo runs; returns the toolchain to use."""
    target = cargo_target(build)
    toolchain = find_rust_toolchain(target)
    if target is not None and (target in KNOWN_TARGETS or target != host_triple()):
        check_c_toolchain(target, static=build.static)
    return toolchain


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
    progress: Echo | None = None,
    bundle: BundleSettings | None = None,
    python: bool = False,
) -> BuildResult:
    """Render the crate for `problem` into `build.out_dir` and (unless `no_build`) build its server.

    `echo` gets the status lines (what was generated, cargo's Compiling/Finished lines), `progress`
    cargo's progress bar as it redraws (for a terminal; dropped when None). With `bundle`, also write the
    deployment archive (binary, systemd unit, manifest, README); with
    `python`, also build the crate's CPython extension module (see `atrgen.extension`).
    """
    say = echo or (lambda _line: None)
    if python and no_build:
        raise ConfigError("--python: builds the extension module, so it cannot go with --no-build")
    if python and build.target:
        raise ConfigError(f"--python: builds for this machine's Python, so it cannot go with --target {build.target}")
    prob = as_problem(problem)
    if bundle and no_build:
        raise ConfigError("--bundle: needs the built server; drop --no-build")
    toolchain = None if no_build else prepare_toolchain(build)
    rendered = render_crate(prob, build, solver, description=description, extra_manifest=extra_manifest, notes=notes)
    crate_dir = Path(build.out_dir)
    binary = server_binary_path(crate_dir, build.name, build.target)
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
        archive = _bundle(crate_dir, binary, build, bundle, say)
        return BuildResult(
            crate_dir, None if no_build else binary, True, [], rendered.input_hash, extension=extension, bundle=archive
        )

    changed = _write(rendered, crate_dir)
    say(f"generated {crate_dir} ({len(changed)} file(s) written)")
    if build.vendor:
        cargo_vendor(crate_dir, echo=say, progress=progress)
    if no_build:
        return BuildResult(crate_dir, None, False, changed, rendered.input_hash)
    built = cargo_build(crate_dir, build, echo=say, toolchain=toolchain, progress=progress)
    binary.parent.mkdir(parents=True, exist_ok=True)
    tmp = binary.with_name(binary.name + ".tmp")
    shutil.copy2(built, tmp)
    # rename over the old file: a server still running from it keeps its inode ("text file busy" otherwise)
    os.replace(tmp, binary)
    stamp.write_text(rendered.input_hash + "\n")
    extension = _extension(rendered, crate_dir, build, say) if python else None
    archive = _bundle(crate_dir, binary, build, bundle, say)
    return BuildResult(crate_dir, binary, False, changed, rendered.input_hash, extension=extension, bundle=archive)


def build_spec(
    spec: ProblemSpec,
    build: BuildSettings,
    *,
    no_build: bool = False,
    echo: Echo | None = None,
    progress: Echo | None = None,
    bundle: BundleSettings | None = None,
    python: bool = False,
) -> BuildResult:
    """`build_crate` for a problem from the registry: its problem, solver settings, description, manifest
    extras and notes, as `atrgen build` passes them."""
    return build_crate(
        spec.problem,
        build,
        spec.solver,
        no_build=no_build,
        description=spec.description,
        extra_manifest=spec.extra_manifest,
        notes=spec.notes,
        echo=echo,
        progress=progress,
        bundle=bundle,
        python=python,
    )


def _extension(rendered: RenderedCrate, crate_dir: Path, build: BuildSettings, say: Echo) -> Path:
    from atrgen.extension import build_extension

    return build_extension(crate_dir, build.name, rendered.manifest["crate_version"], debug=build.debug, echo=say)


def _bundle(
    crate_dir: Path, binary: Path, build: BuildSettings, bundle: BundleSettings | None, say: Echo
) -> Path | None:
    if bundle is None:
        return None
    archive = write_bundle(crate_dir, binary, build, bundle)
    say(f"bundle: {archive}")
    return archive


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
    """Fail early, naming the fix, when `target`'s Rust standard library or C cross toolchain is missing."""
    prepare_toolchain(BuildSettings(target=target))


def _cargo() -> str:
    cargo = shutil.which("cargo")
    if cargo is None:
        raise BuildError("cargo was not found on PATH; install Rust (https://rustup.rs) or use --no-build")
    return cargo


def _run_streaming(
    cmd: list[str], cwd: Path, echo: Echo, extra_env: dict[str, str] | None = None, progress: Echo | None = None
) -> tuple[int, list[str], list[str]]:
    """Run `cmd`, echoing cargo's status lines from stderr and handing its progress bar to `progress`.

    Returns (code, stdout lines, stderr lines without the progress bar).
    """
    env = {**os.environ, **(extra_env or {})}
    env.setdefault("CARGO_TERM_COLOR", "never")
    env["CARGO_TARGET_DIR"] = str(default_cargo_target_dir())
    # cargo draws its bar only on a terminal unless told; on a pipe each redraw ends in \r, which the
    # text-mode reader below (universal newlines) turns into one line per redraw.
    env["CARGO_TERM_PROGRESS_WHEN"] = "always" if progress is not None else "never"
    env.setdefault("CARGO_TERM_PROGRESS_WIDTH", "100")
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
        if _PROGRESS_BAR.match(line):
            if progress is not None:
                progress(line.strip())
            continue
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


def cargo_build(
    crate_dir: Path,
    build: BuildSettings,
    echo: Echo | None = None,
    toolchain: RustToolchain | None = None,
    progress: Echo | None = None,
) -> Path:
    """`cargo build` the crate; returns the path of the `NAME-server` executable cargo produced.

    The build runs in `default_cargo_target_dir()`, shared by every crate (each crate's version carries
    a hash of its files, so two crates of one name do not take each other's artifacts there).
    """
    say = echo or (lambda _line: None)
    crate_dir = Path(crate_dir).resolve()
    target = cargo_target(build)
    env = dict(toolchain.env) if toolchain else {}
    if build.static:
        assert target is not None  # cargo_target gives the host's triple for a static native build
        # RUSTFLAGS, when set, overrides the per-target flags: add to it instead
        if os.environ.get("RUSTFLAGS"):
            env["RUSTFLAGS"] = os.environ["RUSTFLAGS"] + " " + _STATIC_FLAGS
        else:
            env[linker_env_var(target).replace("_LINKER", "_RUSTFLAGS")] = _STATIC_FLAGS
    cmd = [
        toolchain.cargo if toolchain else _cargo(),
        "build",
        "--manifest-path",
        str(crate_dir / "Cargo.toml"),
        "--bins",
        "--message-format=json-render-diagnostics",
    ]
    if not build.debug:
        cmd.append("--release")
    if target:
        cmd += ["--target", target]
    if _vendored(crate_dir):
        cmd.append("--offline")
    what = ", ".join(
        [build.profile]
        + ([target] if target else [])
        + (["static"] if build.static else [])
        + ([f"rustc {toolchain.version} {toolchain.rustc}"] if toolchain and toolchain.env else [])
    )
    say(f"cargo build ({what}) of {build.name} ...")
    code, out_lines, err_lines = _run_streaming(cmd, crate_dir, say, env, progress)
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
        raise BuildError(
            f"cargo build of {build.name!r} succeeded but produced no {wanted} executable",
            cmd,
            _error_report(err_lines),
        )
    return Path(exe)


def _vendored(crate_dir: Path) -> bool:
    """The crate reads its dependencies from vendor/ (so cargo runs --offline)."""
    config = crate_dir / ".cargo" / "config.toml"
    return (crate_dir / "vendor").is_dir() and config.is_file() and "vendored-sources" in config.read_text("utf-8")


def cargo_vendor(crate_dir: Path, echo: Echo | None = None, progress: Echo | None = None) -> None:
    """`cargo vendor` into `crate_dir/vendor`, for offline builds (the crate's config points there with --vendor)."""
    say = echo or (lambda _line: None)
    crate_dir = Path(crate_dir).resolve()
    config = crate_dir / ".cargo" / "config.toml"
    aside = config.with_name("config.toml.vendoring")
    # cargo vendor must see crates.io itself, not the vendor/ source the config names
    if config.is_file():
        os.replace(config, aside)
    cmd = [_cargo(), "vendor", "--manifest-path", str(crate_dir / "Cargo.toml"), "--versioned-dirs", "vendor"]
    say("cargo vendor ...")
    try:
        code, _out, err_lines = _run_streaming(cmd, crate_dir, say, progress=progress)
    finally:
        if aside.is_file():
            os.replace(aside, config)
    if code != 0:
        raise BuildError("cargo vendor failed", cmd, _error_report(err_lines))
