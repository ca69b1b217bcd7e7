"""The generated solver inside this Python process: `load_solver(crate_dir_or_module)`.

`atrgen build --python` builds a crate's CPython extension module (see `atrgen.extension`); `load_solver`
loads it and returns its `Solver`, whose `solve(parameter, initial_guess=None, initial_y=None,
initial_penalty=None)` is that of `atrgen.client.SolverClient` without the TCP round trip: the same
`SolveResult`, the same `SolverError(code, message)` with the server's codes and messages (the extension
runs the server's own session code), the same warm start (kept per `Solver` object, as the server keeps
it per connection; `reset()` forgets it, like a new connection).

A stale extension -- built from other sources than the crate's atrgen.json describes -- or a missing one
raises ConfigError saying to run `atrgen build --python`.
"""

from __future__ import annotations

import importlib
import importlib.machinery
import importlib.util
import json
import os
import threading
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from atrgen.client.protocol import _vector_array
from atrgen.errors import ConfigError
from atrgen.extension import ABI3_SUFFIX, LIB_DIR, extension_path

__all__ = ["load_solver", "load_module", "as_vector"]

_REBUILD = "run `atrgen build --python`"
#: Extension modules loaded by this process, by resolved path: a shared library is initialised once.
_LOADED: dict[Path, ModuleType] = {}
_LOCK = threading.Lock()


def as_vector(name: str, value: Any) -> NDArray[np.float64]:
    """`value` as a contiguous 1-D float64 array of finite numbers; ConfigError naming `name` otherwise.

    The extension reads contiguous float64 arrays itself and hands everything else here: the rules
    are the TCP client's (numbers and lists of numbers convert; booleans, strings, bytes and complex
    numbers do not, as the server would not take them either).
    """
    # The TCP client's own check (one set of rules and messages), made contiguous for the extension.
    return np.ascontiguousarray(_vector_array(name, value))


def read_manifest(crate_dir: Path) -> dict[str, Any] | None:
    """The crate's atrgen.json, or None (as `atrgen.render.read_manifest`, without importing CasADi)."""
    try:
        data = json.loads((Path(crate_dir) / "atrgen.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _load_file(name: str, path: Path) -> ModuleType:
    """The extension module `name` from the file `path`, loaded once per process and path.

    Not put in sys.modules: two builds of one crate (same module name, different paths) can be loaded
    side by side.
    """
    key = path.resolve()
    with _LOCK:
        module = _LOADED.get(key)
        if module is None:
            loader = importlib.machinery.ExtensionFileLoader(name, str(key))
            spec = importlib.util.spec_from_file_location(name, key, loader=loader)
            if spec is None:
                raise ConfigError(f"{path}: cannot load it as the Python extension module {name!r}")
            try:
                module = importlib.util.module_from_spec(spec)
                loader.exec_module(module)
            except ImportError as exc:
                raise ConfigError(f"{path}: not a loadable Python extension ({exc}); {_REBUILD}") from None
            _LOADED[key] = module
    return module


def _crate_extension(crate_dir: Path) -> tuple[ModuleType, str]:
    """The current extension of a crate directory and the crate version atrgen.json expects."""
    manifest = read_manifest(crate_dir)
    if manifest is None:
        raise ConfigError(
            f"{crate_dir}: no readable atrgen.json; expected a crate made by `atrgen build` (then {_REBUILD})"
        )
    name, version = manifest.get("name"), manifest.get("crate_version")
    if not isinstance(name, str) or not isinstance(version, str):
        raise ConfigError(
            f"{crate_dir / 'atrgen.json'}: no name or crate_version (written by an older atrgen?); {_REBUILD}"
        )
    path = extension_path(crate_dir, name, version)
    if not path.is_file():
        others = sorted((crate_dir / LIB_DIR).glob(f"*/{name}{ABI3_SUFFIX}"))
        if others:
            raise ConfigError(
                f"the Python extension of {crate_dir} is stale: {others[0]} was built from other "
                f"sources than atrgen.json describes (crate version {version}); {_REBUILD}"
            )
        raise ConfigError(f"{crate_dir} has no Python extension (expected {path}); {_REBUILD}")
    return _load_file(name, path), version


def load_module(crate_dir_or_module: str | os.PathLike[str] | ModuleType) -> ModuleType:
    """The extension module of a crate directory, of an extension file, or by module name (or itself)."""
    target = crate_dir_or_module
    version = None
    if isinstance(target, ModuleType):
        module = target
    elif isinstance(target, (str, os.PathLike)) and Path(target).is_dir():
        module, version = _crate_extension(Path(target))
    elif isinstance(target, (str, os.PathLike)) and Path(target).is_file():
        path = Path(target)
        module = _load_file(path.name.split(".", 1)[0], path)
        # DIR/lib/<identity>/NAME.abi3.so: compare with DIR's atrgen.json when it is there.
        crate = path.resolve().parent.parent.parent
        manifest = read_manifest(crate) if path.resolve().parent.parent.name == LIB_DIR else None
        if manifest is not None and isinstance(manifest.get("crate_version"), str):
            version = manifest["crate_version"]
    elif isinstance(target, str):
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise ConfigError(
                f"crate_dir_or_module = {target!r}: not a crate directory, an extension file or an "
                f"importable module ({exc})"
            ) from None
    else:
        raise ConfigError(
            f"crate_dir_or_module = {target!r}: expected a crate directory, an extension file, a "
            "module name or a module"
        )
    if not hasattr(module, "Solver") or not isinstance(getattr(module, "CRATE_VERSION", None), str):
        raise ConfigError(f"{module.__name__}: not an atrgen solver extension (no Solver / CRATE_VERSION)")
    if version is not None and module.CRATE_VERSION != version:
        raise ConfigError(
            f"the Python extension {getattr(module, '__file__', module.__name__)} is stale: built "
            f"from crate version {module.CRATE_VERSION}, atrgen.json says {version}; {_REBUILD}"
        )
    return module


def load_solver(crate_dir_or_module: str | os.PathLike[str] | ModuleType) -> Any:
    """A new `Solver` of the crate's extension module (its own warm start); see the module docstring."""
    return load_module(crate_dir_or_module).Solver()
