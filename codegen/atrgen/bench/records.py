"""The two binary files the harness shares with the Rust bench programs.

Both are little-endian, written and read without any dependency on the Rust side:

* workload: magic `ATRWKLD1`, u64 number of problems, u64 parameters per problem, then the f64 parameters
  row by row (problem k is `p_k`, 112 numbers for the two-ATR problem).
* results: magic `ATRRES01`, u64 number of problems, u64 decision variables, then per problem
  `RECORD_FIELDS` f64 followed by the solution u (n_u f64).

The exit codes match the runtime's `ExitStatus` (and OpEn's): 0 Converged, 1 NotConvergedIterations,
2 NotConvergedOutOfTime, 3 an error returned by the solver.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atrgen.errors import ConfigError

WORKLOAD_MAGIC = b"ATRWKLD1"
RESULTS_MAGIC = b"ATRRES01"
RECORD_FIELDS = (
    "wall_s",
    "solver_s",
    "exit_code",
    "outer_iterations",
    "inner_iterations",
    "cost",
    "f2_norm",
    "penalty",
)
EXIT_NAMES = {0: "Converged", 1: "NotConvergedIterations", 2: "NotConvergedOutOfTime", 3: "Error"}
EXIT_CODES = {name: code for code, name in EXIT_NAMES.items()}
_HEADER = struct.Struct("<8sQQ")


def write_workload(path: Path, params: np.ndarray) -> None:
    """Write the (n_problems, n_p) parameter matrix."""
    params = np.ascontiguousarray(params, dtype="<f8")
    if params.ndim != 2 or params.shape[0] == 0:
        raise ConfigError(f"workload: got an array of shape {params.shape}, expected (n_problems >= 1, n_p)")
    if not np.all(np.isfinite(params)):
        raise ConfigError("workload: the parameters contain NaN or infinity, expected finite numbers")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(_HEADER.pack(WORKLOAD_MAGIC, params.shape[0], params.shape[1]))
        fh.write(params.tobytes())


def _read(path: Path, magic: bytes, what: str) -> tuple[int, int, np.ndarray]:
    data = Path(path).read_bytes()
    if len(data) < _HEADER.size:
        raise ConfigError(f"{what} {path}: {len(data)} bytes, expected at least a {_HEADER.size}-byte header")
    got_magic, rows, cols = _HEADER.unpack_from(data)
    if got_magic != magic:
        raise ConfigError(f"{what} {path}: magic {got_magic!r}, expected {magic!r}")
    body = np.frombuffer(data, dtype="<f8", offset=_HEADER.size)
    return rows, cols, body


def read_workload(path: Path) -> np.ndarray:
    """The (n_problems, n_p) parameter matrix of a workload file."""
    rows, cols, body = _read(path, WORKLOAD_MAGIC, "workload")
    if body.size != rows * cols:
        raise ConfigError(f"workload {path}: {body.size} numbers, expected {rows} x {cols} = {rows * cols}")
    matrix: np.ndarray = body.reshape(rows, cols).copy()
    return matrix


@dataclass(frozen=True)
class Results:
    """Per-solve figures of one solver over one workload (arrays of length n_problems)."""

    wall_s: np.ndarray
    solver_s: np.ndarray
    exit_status: list[str]
    outer_iterations: np.ndarray
    inner_iterations: np.ndarray
    cost: np.ndarray
    solutions: np.ndarray  # (n_problems, n_u)

    def __len__(self) -> int:
        return len(self.wall_s)


def read_results(path: Path) -> Results:
    """Read a results file written by a Rust bench program."""
    rows, n_u, body = _read(path, RESULTS_MAGIC, "results")
    width = len(RECORD_FIELDS) + n_u
    if body.size != rows * width:
        raise ConfigError(f"results {path}: {body.size} numbers, expected {rows} x {width}")
    table = body.reshape(rows, width)
    codes = table[:, 2].astype(int)
    return Results(
        wall_s=table[:, 0].copy(),
        solver_s=table[:, 1].copy(),
        exit_status=[EXIT_NAMES.get(int(c), f"Unknown({c})") for c in codes],
        outer_iterations=table[:, 3].astype(int),
        inner_iterations=table[:, 4].astype(int),
        cost=table[:, 5].copy(),
        solutions=table[:, len(RECORD_FIELDS) :].copy(),
    )


def write_results(path: Path, results: Results) -> None:
    """Write a results file (used by tests and by the Python-side runs for a uniform archive)."""
    n, n_u = results.solutions.shape
    table = np.zeros((n, len(RECORD_FIELDS) + n_u), dtype="<f8")
    table[:, 0] = results.wall_s
    table[:, 1] = results.solver_s
    table[:, 2] = [EXIT_CODES.get(s, 3) for s in results.exit_status]
    table[:, 3] = results.outer_iterations
    table[:, 4] = results.inner_iterations
    table[:, 5] = results.cost
    table[:, len(RECORD_FIELDS) :] = results.solutions
    with open(path, "wb") as fh:
        fh.write(_HEADER.pack(RESULTS_MAGIC, n, n_u))
        fh.write(table.tobytes())
