"""What atrgen prints and draws, without cargo: console lines, the bench's terminal table, the plots,
and where cargo builds by default."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest

from atrgen.console import Console


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_console_is_silent_when_quiet_and_throttles_progress_on_a_pipe() -> None:
    quiet = io.StringIO()
    Console(quiet=True, stream=quiet).echo("status")
    Console(quiet=True, stream=quiet).progress("progress")
    assert quiet.getvalue() == ""
    pipe = io.StringIO()
    console = Console(stream=pipe)
    for i in range(100):  # within a few milliseconds: only the first is printed
        console.progress(f"step {i}")
    console.echo("done")
    assert pipe.getvalue() == "step 0\ndone\n"


def test_console_redraws_progress_in_place_on_a_terminal() -> None:
    tty = _Tty()
    console = Console(stream=tty)
    console.progress("Building [==>   ] 1/3")
    console.echo("Compiling x")
    # the bar is wiped before the status line, which stays
    assert tty.getvalue() == "Building [==>   ] 1/3\r" + " " * 21 + "\rCompiling x\n"


def test_default_cargo_target_dir_is_a_user_cache_unless_set(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from atrgen.build import default_cargo_target_dir

    monkeypatch.delenv("CARGO_TARGET_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert default_cargo_target_dir() == tmp_path / "cache" / "atrgen" / "target"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cargo_target_dir() == tmp_path / "home" / ".cache" / "atrgen" / "target"
    monkeypatch.setenv("CARGO_TARGET_DIR", str(tmp_path / "mine"))
    assert default_cargo_target_dir() == tmp_path / "mine"


def test_bench_terminal_table_is_aligned_text_that_explains_the_sign() -> None:
    from atrgen.bench.harness import TABLE_COLUMNS, format_text_table

    def summary(median: float) -> dict[str, Any]:
        t = {"median_us": median, "p90_us": median, "p99_us": median, "max_us": median}
        return {
            "wall": t,
            "baseline": "atrgen",
            "ratio_to_baseline_median": median / 20.0,
            "iterations": {"median": 4, "max": 7},
            "exit_status": {"Converged": 10},
            "accuracy": {
                "max_abs_rel_cost_gap": 1e-4,
                "p99_abs_rel_cost_gap": 5e-5,
                "max_distance_violation_m": -2.5e-3,
                "solves_within_tolerance": 10,
                "solves": 10,
            },
        }

    text = format_text_table({"atrgen": summary(20.0), "ipopt": summary(5000.0)}, {"OpEn": "not installed"})
    lines = text.splitlines()
    assert "\\|" not in text and not lines[0].startswith("|")
    assert "(< 0: inside the band by)" in lines[0] and "(< 0: inside the band by)" in TABLE_COLUMNS[8]
    assert set(lines[1]) <= {"-", " "}
    assert lines[2].split()[:2] == ["atrgen", "20.0"] and "-2.5000" in lines[2]
    assert len(lines[2]) == len(lines[3])  # the columns line up
    assert lines[4].split() == ["OpEn", "skipped:", "not", "installed"]


@pytest.fixture()
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figures the plot functions would save, kept open for inspection."""
    from atrgen.sim import plots

    kept: list[Any] = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: kept.append(fig) or path)
    yield kept
    for fig in kept:
        plt.close(fig)


def _short_run() -> Any:
    from atrgen.formation import FormationConfig
    from atrgen.sim.controllers import IpoptController
    from atrgen.sim.runner import simulate
    from atrgen.sim.trajectories import thesis_case

    cfg = FormationConfig()
    traj = thesis_case(1, cfg.Ts, cfg.l)
    return simulate(traj, IpoptController(cfg), cfg, noise=False, max_steps=30)


def test_plots_put_references_on_top_and_errors_in_millimetres(figures: list[Any], tmp_path: Path) -> None:
    from atrgen.sim.plots import plot_errors, plot_paths

    result = _short_run()
    plot_paths(result, tmp_path / "paths.png")
    (paths,) = figures
    ax = paths.axes[0]
    by_label = {line.get_label(): line for line in ax.get_lines()}
    for j in (1, 2):
        assert by_label[f"reference T{j}"].get_zorder() > by_label[f"ATR{j}"].get_zorder()
        assert by_label[f"reference T{j}"].get_linestyle() == "--"
    rings = [line for line in ax.get_lines() if line.get_linestyle() == ":"]
    assert len(rings) == 7  # one circle at l per snapshot, not a double ring per snapshot
    ring = rings[0].get_xydata()
    radius = np.hypot(ring[:, 0] - result.states[0, 0], ring[:, 1] - result.states[0, 1])
    np.testing.assert_allclose(radius, result.distance, rtol=1e-12)
    assert "ipopt" in ax.get_title()

    figures.clear()
    plot_errors(result, tmp_path)
    titles = [fig.axes[0].get_title() for fig in figures]
    assert len(titles) == 4 and all("ipopt, no noise, seed 0" in t for t in titles), titles
    distance = figures[1].axes[0]
    assert distance.get_ylabel() == "distance error |d - l| [mm]"
    plotted = distance.get_lines()[0].get_ydata()
    np.testing.assert_allclose(plotted, 1e3 * result.errors["distance"], rtol=1e-12)
    assert distance.get_lines()[1].get_ydata()[0] == pytest.approx(1e3 * result.delta)  # the δ line, in mm
