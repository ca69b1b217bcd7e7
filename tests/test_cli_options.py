"""The options several commands share (atrgen.cli_options): what each command's --help and parsing
make of them. No crate is built."""

from __future__ import annotations

from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from atrgen.cli import atrgen
from atrgen.cli_options import out_dir_option


@pytest.mark.parametrize(
    ("command", "default", "help_start"),
    [
        (["sim"], "out/sim", "Directory for metrics.json and the PNGs."),
        (["bench"], "out/bench", "Directory for bench.json, bench.md,"),
    ],
)
def test_out_is_a_directory_with_the_commands_default_and_help(
    command: list[str], default: str, help_start: str
) -> None:
    result = CliRunner().invoke(atrgen, [*command, "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    line = next(line for line in result.output.splitlines() if line.strip().startswith("--out"))
    assert line.split()[:2] == ["--out", "DIRECTORY"]
    assert help_start in line and f"[default: {default}]" in line


def test_out_dir_is_a_path_and_not_a_file(tmp_path: Path) -> None:
    seen: list[object] = []

    @click.command()
    @out_dir_option(Path("out") / "x", "Where it goes.")
    def command(out_dir: Path) -> None:
        seen.append(out_dir)

    assert CliRunner().invoke(command, []).exit_code == 0
    assert CliRunner().invoke(command, ["--out", str(tmp_path / "new")]).exit_code == 0
    assert seen == [Path("out") / "x", tmp_path / "new"]
    (tmp_path / "file").write_text("")
    refused = CliRunner().invoke(command, ["--out", str(tmp_path / "file")])
    assert refused.exit_code == 2 and "is a file" in refused.output
