"""The wire protocol of a solver server: requests as bytes, replies as `SolveResult` or `SolverError`.

Nothing here opens a socket: `atrgen.client.connection` sends what is encoded here, and
`atrgen.client.process` reads the server's first stdout line with `parse_listening_line`. The
protocol itself is described in docs/PROTOCOL.md (one-shot and persistent line mode).
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from atrgen.errors import AtrgenError, ConfigError, SolverError

__all__ = [
    "LISTENING_PREFIX",
    "MAX_REPLY_BYTES",
    "REPLY_FIELDS",
    "ErrorCode",
    "SolveResult",
    "check_dimensions",
    "decode_reply",
    "encode_request",
    "error_code",
    "parse_listening_line",
    "run_fields",
    "run_line",
    "run_request",
]


class ErrorCode(enum.IntEnum):
    """The `code` of a server's `{"type":"Error"}` reply (Optimization Engine's numbers)."""

    #: Malformed JSON, an unknown request or field, a wrong type, a bad `initial_penalty`; also "too large",
    #: "timed out" and "server busy", which close the connection.
    INVALID_REQUEST = 1000
    #: `initial_guess` of the wrong length.
    INITIAL_GUESS_LENGTH = 1600
    #: `initial_lagrange_multipliers` of the wrong length.
    MULTIPLIERS_LENGTH = 1700
    #: The solver failed (e.g. a non-finite cost).
    SOLVER_FAILED = 2000
    #: `parameter` of the wrong length.
    PARAMETER_LENGTH = 3003


def error_code(value: Any) -> int:
    """The code of an error reply: an `ErrorCode` when known, the plain integer otherwise (0 if not one)."""
    try:
        code = int(value)
    except (TypeError, ValueError):
        return 0
    try:
        return ErrorCode(code)
    except ValueError:
        return code


#: The first stdout line of a server binary is this prefix followed by `HOST:PORT` (`[::1]:PORT` for IPv6).
LISTENING_PREFIX = "listening on "

#: Fields of a successful `Run` reply, in the order the server writes them.
REPLY_FIELDS = (
    "exit_status",
    "num_outer_iterations",
    "num_inner_iterations",
    "last_problem_norm_fpr",
    "delta_y_norm_over_c",
    "f2_norm",
    "solve_time_ms",
    "penalty",
    "solution",
    "lagrange_multipliers",
    "cost",
)

_REPLY_FIELD_SET = frozenset(REPLY_FIELDS)

MAX_REPLY_BYTES = 64 << 20


def _frozen_array(values: Any) -> NDArray[np.float64]:
    array = np.array(values, dtype=np.float64)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class SolveResult:
    """One successful `Run` reply; `round_trip_ms` is measured by the client around the request."""

    solution: NDArray[np.float64]
    exit_status: str
    num_outer_iterations: int
    num_inner_iterations: int
    last_problem_norm_fpr: float
    delta_y_norm_over_c: float
    f2_norm: float
    solve_time_ms: float
    penalty: float
    lagrange_multipliers: NDArray[np.float64]
    cost: float
    round_trip_ms: float

    @classmethod
    def from_reply(cls, reply: dict[str, Any], round_trip_ms: float) -> SolveResult:
        """Builds the result from a decoded reply; a reply lacking a field is a protocol error."""
        if not _REPLY_FIELD_SET <= reply.keys():
            missing = [name for name in REPLY_FIELDS if name not in reply]
            raise AtrgenError(f"malformed reply from the solver server: missing fields {missing} in {reply!r:.300}")
        try:
            return cls(
                solution=_frozen_array(reply["solution"]),
                exit_status=str(reply["exit_status"]),
                num_outer_iterations=int(reply["num_outer_iterations"]),
                num_inner_iterations=int(reply["num_inner_iterations"]),
                last_problem_norm_fpr=float(reply["last_problem_norm_fpr"]),
                delta_y_norm_over_c=float(reply["delta_y_norm_over_c"]),
                f2_norm=float(reply["f2_norm"]),
                solve_time_ms=float(reply["solve_time_ms"]),
                penalty=float(reply["penalty"]),
                lagrange_multipliers=_frozen_array(reply["lagrange_multipliers"]),
                cost=float(reply["cost"]),
                round_trip_ms=float(round_trip_ms),
            )
        except (TypeError, ValueError) as exc:
            raise AtrgenError(f"malformed reply from the solver server: {exc}: {reply!r:.300}") from exc


def _vector_array(name: str, value: ArrayLike) -> NDArray[np.float64]:
    """A 1-D sequence of finite numbers as a float64 array (ConfigError naming the first bad entry)."""
    if type(value) is np.ndarray and value.dtype == np.float64 and value.ndim == 1:
        # The closed loop's case: one vectorised finiteness check, no conversion.
        if np.isfinite(value).all():
            return value
    try:
        raw = np.asarray(value)
        # Booleans, strings and complex numbers would convert silently (True -> 1.0, "2" -> 2.0, 1+1j -> 1.0);
        # the server rejects the first two, so the client does too.
        if raw.dtype.kind not in "iufO":
            kind = {"b": "booleans", "U": "strings", "S": "bytes", "c": "complex numbers"}.get(
                raw.dtype.kind, raw.dtype
            )
            raise ConfigError(f"{name} = {value!r:.200}: expected a 1-D sequence of numbers, got {kind}")
        array = raw.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{name} = {value!r:.200}: expected a 1-D sequence of numbers ({exc})") from exc
    if array.ndim != 1:
        raise ConfigError(f"{name} has shape {array.shape}: expected a 1-D sequence of numbers")
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        i = int(bad[0])
        shown = raw[i] if raw.dtype.kind == "O" else array[i]  # None, not the nan it became
        raise ConfigError(f"{name}[{i}] = {shown}: expected a finite number")
    return array


#: The keys of a crate's `atrgen.json` "dimensions" that the lengths of a `Run` are checked against.
_LENGTHS = (("parameter", "n_p"), ("initial_guess", "n_u"), ("initial_y", "n_f1"))


def check_dimensions(dimensions: Mapping[str, int] | None) -> dict[str, int] | None:
    """`n_p`, `n_u`, `n_f1` of a crate's atrgen.json "dimensions", checked (ConfigError naming a bad one)."""
    if dimensions is None:
        return None
    dims = {}
    for _, key in _LENGTHS:
        value = dimensions.get(key) if isinstance(dimensions, Mapping) else None
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ConfigError(
                f"dimensions[{key!r}] = {value!r}: expected an integer >= 0 (as in the crate's atrgen.json)"
            )
        dims[key] = value
    return dims


def run_request(
    parameter: ArrayLike,
    initial_guess: ArrayLike | None = None,
    initial_y: ArrayLike | None = None,
    initial_penalty: float | None = None,
    dimensions: Mapping[str, int] | None = None,
) -> dict[str, Any]:
    """The `{"Run": {...}}` request, with the inputs validated (ConfigError on a bad one).

    With `dimensions` (`n_p`, `n_u`, `n_f1`, as in a crate's `atrgen.json`) the lengths are checked here too,
    so a wrong one is reported before anything is sent.
    """
    fields = run_fields(parameter, initial_guess, initial_y, initial_penalty, dimensions)
    body: dict[str, Any] = {key: value.tolist() if isinstance(value, np.ndarray) else value for key, value in fields}
    return {"Run": body}


def run_fields(
    parameter: ArrayLike,
    initial_guess: ArrayLike | None,
    initial_y: ArrayLike | None,
    initial_penalty: float | None,
    dimensions: Mapping[str, int] | None,
) -> list[tuple[str, NDArray[np.float64] | float]]:
    """The validated fields of a `Run` in wire order (vectors as float64 arrays); see `run_request`."""
    p = _vector_array("parameter", parameter)
    u0 = None if initial_guess is None else _vector_array("initial_guess", initial_guess)
    y0 = None if initial_y is None else _vector_array("initial_y", initial_y)
    fields: list[tuple[str, NDArray[np.float64] | float]] = [("parameter", p)]
    if u0 is not None:
        fields.append(("initial_guess", u0))
    if y0 is not None:
        fields.append(("initial_lagrange_multipliers", y0))
    dims = check_dimensions(dimensions)
    if dims is not None:
        given = {"parameter": p, "initial_guess": u0, "initial_y": y0}
        for name, key in _LENGTHS:
            values = given[name]
            if values is not None and len(values) != dims[key]:
                raise ConfigError(f"{name} has length {len(values)}: expected {dims[key]} ({key} of the solver)")
    if initial_penalty is not None:
        try:
            c = float(initial_penalty)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"initial_penalty = {initial_penalty!r}: expected a positive finite number") from exc
        if not (math.isfinite(c) and c > 0.0):
            raise ConfigError(f"initial_penalty = {initial_penalty!r}: expected a positive finite number")
        fields.append(("initial_penalty", c))
    return fields


def run_line(fields: list[tuple[str, NDArray[np.float64] | float]]) -> bytes:
    """The `Run` request as one line, written directly: repr of a float is the shortest text that reads
    back the same double (what json.dumps writes too), without building and walking a dict of lists."""
    parts = []
    for key, value in fields:
        if isinstance(value, np.ndarray):
            parts.append(f'"{key}":[{",".join(map(float.__repr__, value.tolist()))}]')
        else:
            parts.append(f'"{key}":{value!r}')
    return ('{"Run":{' + ",".join(parts) + "}}").encode("ascii")


def encode_request(request: dict[str, Any]) -> bytes:
    """One request as compact JSON (NaN and Infinity refused, as the server refuses them)."""
    return json.dumps(request, separators=(",", ":"), allow_nan=False).encode("utf-8")


def decode_reply(data: bytes) -> Any:
    """The decoded reply; error replies raise SolverError(code, message)."""
    try:
        reply = json.loads(data)  # bytes straight in: no decoded copy of the text
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AtrgenError(f"malformed reply from the solver server: {exc}: {data[:300]!r}") from exc
    if isinstance(reply, dict) and reply.get("type") == "Error":
        raise SolverError(error_code(reply.get("code", 0)), str(reply.get("message", "")))
    return reply


def parse_listening_line(line: str) -> tuple[str, int]:
    """`listening on 127.0.0.1:8333` -> ("127.0.0.1", 8333); `[::1]:PORT` gives "::1"."""
    text = line.strip()
    if not text.startswith(LISTENING_PREFIX):
        raise AtrgenError(f"expected the server's first stdout line to start with {LISTENING_PREFIX!r}, got {line!r}")
    address = text[len(LISTENING_PREFIX) :]
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise AtrgenError(f"cannot read HOST:PORT from the server's first stdout line {line!r}")
    return host.strip("[]"), int(port)
