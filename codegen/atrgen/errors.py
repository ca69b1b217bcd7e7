"""The one error hierarchy of atrgen: every failure a user can cause is one of these."""

from __future__ import annotations


class AtrgenError(Exception):
    """Base class of every error atrgen raises on purpose."""


class ConfigError(AtrgenError, ValueError):
    """A problem description, setting or command-line value is invalid.

    The message names the field, the value given and what was expected.
    """


class CodegenError(AtrgenError):
    """CasADi or the template renderer could not produce the crate."""


class BuildError(AtrgenError):
    """`cargo` failed; carries the command and the tail of its output."""

    def __init__(self, message: str, command: list[str] | None = None, stderr_tail: str = "") -> None:
        self.command = command or []
        self.stderr_tail = stderr_tail
        detail = f"\n$ {' '.join(self.command)}\n{stderr_tail}" if self.command else ""
        super().__init__(message + detail)


class SolverError(AtrgenError):
    """A solver server answered with an error reply (`code`, `message`)."""

    def __init__(self, code: int, message: str) -> None:
        self.code = code
        self.message = message
        super().__init__(f"[{code}] {message}")
