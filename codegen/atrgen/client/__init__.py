"""Talk to a generated solver server over TCP/JSON, and launch a built server binary.

Three modules, one role each: `protocol` (requests and replies as bytes, `SolveResult`, `ErrorCode`),
`connection` (`SolverClient`, the one-shot form) and `process` (`SolverServer`, which runs a built
binary). The names below are re-exported so that ``from atrgen.client import SolverServer`` works.
"""

from __future__ import annotations

from atrgen.client.connection import SolverClient, request_one_shot, solve_one_shot
from atrgen.client.process import SolverServer, find_server_binary
from atrgen.client.protocol import (
    LISTENING_PREFIX,
    REPLY_FIELDS,
    ErrorCode,
    SolveResult,
    parse_listening_line,
    run_request,
)

__all__ = [
    "LISTENING_PREFIX",
    "REPLY_FIELDS",
    "ErrorCode",
    "SolveResult",
    "SolverClient",
    "SolverServer",
    "find_server_binary",
    "parse_listening_line",
    "request_one_shot",
    "run_request",
    "solve_one_shot",
]
