"""Command-line options that several commands share: each defined once (name, parameter, type), with
the default and help of the command it is given to."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import click

__all__ = ["out_dir_option"]

_Command = TypeVar("_Command", bound=Callable[..., Any])


def out_dir_option(default: Path, help: str) -> Callable[[_Command], _Command]:
    """`--out DIRECTORY`, the command's `out_dir`: where it writes its results (`default` shown in --help)."""
    return click.option(
        "--out",
        "out_dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=default,
        show_default=True,
        help=help,
    )
