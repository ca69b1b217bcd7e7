"""Crate on disk -> `cargo rustc --features python --crate-type cdylib` -> `DIR/lib/<identity>/NAME.abi3.so`.

The CPython extension module of a generated crate (PyO3, stable ABI for CPython >= 3.10), built for the
Python running atrgen. It lands in a directory named after the crate's identity -- the build metadata of
its package version, a hash of all its sources -- so a rebuilt crate's module has a new path: a process
that loaded the old one can load the new one beside it (a loaded shared library cannot be replaced).
`atrgen.inprocess.load_solver` finds it there and checks the version the module reports.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

from atrgen.errors import BuildError, ConfigError

__all__ = ["LIB_DIR", "extension_path", "crate_identity", "build_extension"]

#: The crate's folder for built extension modules: `lib/<identity>/NAME.abi3.so`.
LIB_DIR = "lib"
#: The file name suffix of a stable-ABI (abi3) extension module on Linux and macOS.
ABI3_SUFFIX = ".abi3.so"


def crate_identity(crate_version: str) -> str:
    """`0.1.0+1a2b3c4d5e6f` -> `1a2b3c4d5e6f` (ConfigError for a version without build metadata)."""
    _, sep, identity = str(crate_version).partition("+")
    if not sep or not identity.isalnum():
        raise ConfigError(f"crate_version = {crate_version!r}: expected X.Y.Z+HASH (as atrgen writes in atrgen.json)")
    return identity


def extension_path(crate_dir: Path, name: str, crate_version: str) -> Path:
    """Where `atrgen build --python` puts the extension module of the crate at `crate_version`."""
    return Path(crate_dir) / LIB_DIR / crate_identity(crate_version) / f"{name}{ABI3_SUFFIX}"


def build_extension(crate_dir: Path, name: str, crate_version: str, debug: bool = False, echo=None) -> Path:  # type: ignore[no-untyped-def]
    """Build the extension of the crate in `crate_dir` (skipped when the one for `crate_version` exists)."""
    from atrgen.build import _cargo, _error_report, _run_streaming

    say = echo or (lambda _line: None)
    crate_dir = Path(crate_dir).resolve()
    target = extension_path(crate_dir, name, crate_version)
    if target.is_file():
        say(f"python extension: {target} is up to date")
        return target
    cmd = [
        _cargo(),
        "rustc",
        "--manifest-path",
        str(crate_dir / "Cargo.toml"),
        "--lib",
        "--features",
        "python",
        "--crate-type",
        "cdylib",
        "--message-format=json-render-diagnostics",
    ]
    if not debug:
        cmd.append("--release")
    if (crate_dir / ".cargo" / "config.toml").is_file() and (crate_dir / "vendor").is_dir():
        cmd.append("--offline")
    # PyO3 builds for the Python running atrgen, as an extension module (libpython is not linked).
    env = {"PYO3_PYTHON": sys.executable, "PYO3_BUILD_EXTENSION_MODULE": "1"}
    say(f"cargo rustc --features python ({'debug' if debug else 'release'}) of {name} ...")
    code, out_lines, err_lines = _run_streaming(cmd, crate_dir, say, extra_env=env)
    if code != 0:
        raise BuildError(
            f"cargo build of the Python extension of {name!r} failed (exit code {code})", cmd, _error_report(err_lines)
        )
    built = None
    for line in out_lines:
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if msg.get("reason") == "compiler-artifact" and msg.get("target", {}).get("name") == name:
            built = next((f for f in msg.get("filenames", []) if f.endswith((".so", ".dylib"))), built)
    if not built or not Path(built).is_file():
        raise BuildError(
            f"cargo built no shared library for the Python extension of {name!r}", cmd, _error_report(err_lines)
        )
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".tmp")
    shutil.copy2(built, tmp)  # a copy, never a link: the module must be a file of its own (new inode)
    os.replace(tmp, target)
    # Modules of older sources are stale; a process that loaded one keeps its mapping.
    for old in (crate_dir / LIB_DIR).iterdir():
        if old.is_dir() and old != target.parent and (old / target.name).is_file():
            shutil.rmtree(old, ignore_errors=True)
    say(f"python extension: {target}")
    return target
