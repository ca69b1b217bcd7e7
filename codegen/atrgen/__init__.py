"""atrgen: NMPC problems in Python -> standalone Rust PANOC solver crates with a TCP/JSON server.

The DSL is importable from the package itself (``from atrgen import Problem, constraints``); the
names are loaded on first use, so ``import atrgen`` (and the CLI start-up) does not import CasADi.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# public name -> module that defines it (a module itself when the name is the module's)
_EXPORTS = {
    "Problem": "atrgen.problem",
    "OptimalControlProblem": "atrgen.ocp",
    "SolverSettings": "atrgen.settings",
    "BuildSettings": "atrgen.settings",
    "FormationConfig": "atrgen.formation",
    "formation_problem": "atrgen.formation",
    "build_crate": "atrgen.build",
    "load_solver": "atrgen.inprocess",
    "AtrgenError": "atrgen.errors",
    "ConfigError": "atrgen.errors",
    "CodegenError": "atrgen.errors",
    "BuildError": "atrgen.errors",
    "constraints": "atrgen.constraints",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'atrgen' has no attribute {name!r}")
    mod = importlib.import_module(module)
    value = mod if module.rsplit(".", 1)[1] == name else getattr(mod, name)
    globals()[name] = value
    return value
