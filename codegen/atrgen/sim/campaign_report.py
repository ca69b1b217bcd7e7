"""A campaign's tables and figures: every run (results.csv), every setting (summary.csv) and plots across them.

* ``results.csv``: one row per run of the campaign, in setting and seed order: the run key, the setting's
  columns, every metric of the run flattened (`atrgen.sim.table`), and the worker that ran it.
* ``summary.csv`` (also printed): per setting, the number of runs, how many reached the goal, the worst and the
  median of the largest distance error (for n robots: over all pairs), the worst trajectory and path errors
  (over all robots), the steps not converged and the solver's worst p99 time; where a setting's runs have
  obstacles (case 3), also the smallest obstacle clearance of any run (robot centre to the obstacle's edge).
* ``distance_error_vs_noise_scale.png``: the largest distance error of each run against the noise scale, one
  series per setting that differs in something else, with the worst run per point joined; drawn when the
  campaign has more than one noise scale.
* ``distance_error_boxplot.png``: box plots of each run's largest distance error and trajectory error (worst
  robot), one box per setting.

CSV only: Parquet would need pyarrow, which atrgen does not depend on.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from atrgen.sim.campaign import PlannedRun  # noqa: E402
from atrgen.sim.table import write_csv  # noqa: E402

__all__ = ["result_rows", "summary_rows", "format_summary", "write_campaign_report"]

_SETTING_COLUMNS = ("case", "config", "controller", "noise", "noise_scale", "localisation_steps", "disturbance")


def result_rows(planned: Sequence[PlannedRun], records: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per planned run that has a record, in plan order."""
    rows = []
    for p in planned:
        record = records.get(p.spec.key())
        if record is None:
            continue
        row: dict[str, Any] = {"key": record["key"], "setting": p.setting_name}
        row.update(dict(p.label))
        row.update({k: v for k, v in record["metrics"].items() if k not in row})
        row["worker"] = record.get("worker", "")
        rows.append(row)
    return rows


def _number(v: Any) -> float:
    return float("nan") if v is None else float(v)


def summary_rows(planned: Sequence[PlannedRun], records: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per setting over its recorded runs (see the module docstring)."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    labels: dict[str, dict[str, Any]] = {}
    planned_counts: dict[str, int] = {}
    for p in planned:
        name = p.setting_name
        labels.setdefault(name, dict(p.label))
        planned_counts[name] = planned_counts.get(name, 0) + 1
        record = records.get(p.spec.key())
        groups.setdefault(name, [])
        if record is not None:
            groups[name].append(record["metrics"])
    rows = []
    for name, runs in groups.items():
        d = np.array([_number(m["max_distance_error_m"]) for m in runs]) if runs else np.array([np.nan])
        row: dict[str, Any] = {"setting": name, **labels[name]}
        row.update(
            {
                "runs": len(runs),
                "runs_planned": planned_counts[name],
                "reached_goal": sum(bool(m["reached_goal"]) for m in runs),
                "max_distance_error_m_worst": float(np.nanmax(d)) if runs else None,
                "max_distance_error_m_median": float(np.nanmedian(d)) if runs else None,
                "max_traj_error_m_worst": max((max(m["max_traj_error_m"]) for m in runs), default=None),
                "max_path_error_m_worst": max((max(m["max_path_error_m"]) for m in runs), default=None),
                "not_converged": sum(int(m["not_converged"]) for m in runs),
                "solve_time_ms_p99_worst": max((_number(m["solve_time_ms"]["p99"]) for m in runs), default=None),
            }
        )
        clearances = [m["min_obstacle_clearance_m"] for m in runs if "min_obstacle_clearance_m" in m]
        if clearances:
            row["min_obstacle_clearance_m_worst"] = min(clearances)
        rows.append(row)
    return rows


def format_summary(rows: Sequence[Mapping[str, Any]]) -> str:
    """The summary as a plain-text table."""
    columns = [
        ("setting", "setting"),
        ("runs", "runs"),
        ("goal", "reached_goal"),
        ("dist err worst [mm]", "max_distance_error_m_worst"),
        ("dist err median [mm]", "max_distance_error_m_median"),
        ("traj err worst [mm]", "max_traj_error_m_worst"),
        ("not conv.", "not_converged"),
    ]
    if any("min_obstacle_clearance_m_worst" in r for r in rows):
        columns.insert(-1, ("clearance min [mm]", "min_obstacle_clearance_m_worst"))

    def cell(key: str, v: Any) -> str:
        if v is None:
            return "-"
        if key.endswith("_m_worst") or key.endswith("_m_median"):
            return f"{1e3 * v:.3f}"  # metres in the CSV, millimetres to read
        return str(v)

    body = [
        [cell(key, r.get(key)) if key != "runs" else f"{r['runs']}/{r['runs_planned']}" for _, key in columns]
        for r in rows
    ]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, (h, _) in enumerate(columns)]
    lines = [
        " | ".join(
            h.ljust(w) if i == 0 else h.rjust(w) for i, ((h, _), w) in enumerate(zip(columns, widths, strict=True))
        )
    ]
    lines.append("-+-".join("-" * w for w in widths))
    for b in body:
        lines.append(
            " | ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(b, widths, strict=True)))
        )
    return "\n".join(lines)


def _plot_vs_noise(rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> Path | None:
    scales = sorted({r["noise_scale"] for r in rows})
    if len(scales) < 2:
        return None
    # One series per combination of the other setting columns that vary.
    others = [c for c in _SETTING_COLUMNS if c != "noise_scale" and len({str(r[c]) for r in rows}) > 1]
    series: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        series.setdefault(", ".join(f"{c}={r[c]}" for c in others) or "all runs", []).append(r)
    fig, ax = plt.subplots(figsize=(8, 5))
    for n, (name, rs) in enumerate(series.items()):
        colour = f"C{n % 10}"
        x = np.array([r["noise_scale"] for r in rs], dtype=float)
        y = np.array([_number(r["max_distance_error_m"]) for r in rs]) * 1e3
        ax.plot(x, y, "o", color=colour, ms=3, alpha=0.5)
        xs = sorted(set(x))
        ax.plot(xs, [np.nanmax(y[x == s]) for s in xs], "-", color=colour, label=f"{name} (worst run)")
    ax.set_xlabel("noise scale (1 = the thesis's sensor noise)")
    ax.set_ylabel("largest distance error of a run [mm]")
    ax.set_title(f"{title}: distance error vs noise scale")
    ax.grid(True, lw=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _boxplot(rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> Path:
    names = list(dict.fromkeys(r["setting"] for r in rows))
    dist = [[_number(r["max_distance_error_m"]) * 1e3 for r in rows if r["setting"] == n] for n in names]
    traj = [[max(map(_number, r["max_traj_error_m"])) * 1e3 for r in rows if r["setting"] == n] for n in names]
    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.2 * len(names) + 4), 5))
    panels = ((axes[0], dist, "largest distance error [mm]"), (axes[1], traj, "largest trajectory error [mm]"))
    for ax, data, what in panels:
        ax.boxplot(data)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=30, ha="right", fontsize=7)
        ax.set_ylabel(what)
        ax.grid(True, axis="y", lw=0.3)
    fig.suptitle(f"{title}: one box per setting")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_campaign_report(
    planned: Sequence[PlannedRun], records: Mapping[str, Mapping[str, Any]], out_dir: Path, title: str
) -> tuple[list[dict[str, Any]], list[Path]]:
    """Write results.csv, summary.csv and the plots; returns the summary rows and the files written."""
    rows = result_rows(planned, records)
    summary = summary_rows(planned, records)
    files = [
        write_csv(out_dir / "results.csv", rows, first=("key", "setting", *_SETTING_COLUMNS, "seed")),
        write_csv(out_dir / "summary.csv", summary, first=("setting",)),
    ]
    if rows:
        noise_plot = _plot_vs_noise(rows, out_dir / "distance_error_vs_noise_scale.png", title)
        if noise_plot is not None:
            files.append(noise_plot)
        files.append(_boxplot(rows, out_dir / "distance_error_boxplot.png", title))
    return summary, files
