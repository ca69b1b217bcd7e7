"""What the command line prints while it works: status lines and progress on stderr, nothing under --quiet.

Results (the server's path, the tables) go to stdout through click.echo; everything here goes to
stderr, so `atrgen build -q` and `atrgen sim -q` print only their results.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

import click

__all__ = ["Console", "quiet_option"]

#: On a pipe or in a log, a progress line is repeated at most this often [s].
PIPE_PROGRESS_INTERVAL_S = 5.0
#: On a terminal, the progress line is redrawn at most this often [s].
TTY_PROGRESS_INTERVAL_S = 0.1


class Console:
    """Status lines and one redrawn progress line on stderr; silent when `quiet`."""

    def __init__(self, quiet: bool = False, stream: TextIO | None = None) -> None:
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self._is_tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._drawn = 0  # width of the progress line currently on the terminal
        self._last_progress = -PIPE_PROGRESS_INTERVAL_S

    def echo(self, line: str) -> None:
        """A status line (kept on screen)."""
        if self.quiet:
            return
        self._clear()
        click.echo(line, file=self.stream)

    def progress(self, line: str) -> None:
        """A progress line: redrawn in place on a terminal; on a pipe, printed every few seconds."""
        if self.quiet:
            return
        now = time.monotonic()
        if now - self._last_progress < (TTY_PROGRESS_INTERVAL_S if self._is_tty else PIPE_PROGRESS_INTERVAL_S):
            return
        self._last_progress = now
        if self._is_tty:
            self._clear()
            self.stream.write(line)
            self.stream.flush()
            self._drawn = len(line)
        else:
            click.echo(line, file=self.stream)

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r" + " " * self._drawn + "\r")
            self._drawn = 0


#: `--quiet` / `-q`, the same on every command that reports progress.
quiet_option = click.option(
    "--quiet", "-q", is_flag=True, help="Print only the results: no progress or status lines (errors still do)."
)
