"""Ctrl-C around native solver calls that would swallow it.

CasADi checks for signals inside IPOPT's iterations; the KeyboardInterrupt raised there is caught in
C++, printed as ``WARNING("KeyboardInterruptException")`` and the solve (and the Python loop around
it) carries on. Holding SIGINT back for the length of the call and raising it right after makes
Ctrl-C stop the program within one solve.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from types import FrameType

__all__ = ["sigint_after_call"]


@contextlib.contextmanager
def sigint_after_call() -> Iterator[None]:
    """Inside the block SIGINT is only recorded; on leaving it, the previous handler gets it (KeyboardInterrupt).

    Only the main thread may change signal handlers; elsewhere the block runs unchanged.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []

    def record(signum: int, frame: FrameType | None) -> None:
        caught.append(signum)

    previous = signal.signal(signal.SIGINT, record)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught and callable(previous):
        previous(signal.SIGINT, None)
