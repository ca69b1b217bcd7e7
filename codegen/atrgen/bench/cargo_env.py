"""CARGO_TARGET_DIR set for the length of one build, as the benchmark's builders need it."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["cargo_target_dir"]


@contextlib.contextmanager
def cargo_target_dir(target: Path | str) -> Iterator[None]:
    """Set CARGO_TARGET_DIR to `target` inside the block; afterwards restore it, or unset it if it was unset."""
    before = os.environ.get("CARGO_TARGET_DIR")
    os.environ["CARGO_TARGET_DIR"] = str(target)
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("CARGO_TARGET_DIR", None)
        else:
            os.environ["CARGO_TARGET_DIR"] = before
