"""The thesis-style results table and `metrics.json`.

The table puts atrgen's figures next to the thesis's (REFERENCE §4, Tables 6.2-6.5: approach C, the
OpEn/PANOC controller atrgen generates, and approach B, IPOPT) for the same case.
`metrics.json` holds the aggregate over runs at the top level (``"runs"`` = how many) and every run under ``"per_run"``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from atrgen.sim.runner import RunResult, aggregate

__all__ = ["THESIS", "format_table", "metrics_document", "write_metrics"]

#: Thesis Tables 6.4-6.5 (with noise): (case, approach) -> figures.
THESIS: dict[tuple[int, str], dict[str, float]] = {
    (1, "B"): {"t1": 0.0178, "t2": 0.0118, "p1": 0.0004, "p2": 0.0008, "d": 0.0016, "total": 965.0, "step": 1017.0},
    (2, "B"): {"t1": 0.0161, "t2": 0.0490, "p1": 0.0020, "p2": 0.0139, "d": 0.0108, "total": 2914.0, "step": 925.0},
    (1, "C"): {"t1": 0.0176, "t2": 0.0465, "p1": 0.0010, "p2": 0.0011, "d": 0.0014, "total": 6.51, "step": 3.77},
    (2, "C"): {"t1": 0.0815, "t2": 0.0566, "p1": 0.0036, "p2": 0.0026, "d": 0.0035, "total": 16.35, "step": 3.73},
}

_ROWS: list[tuple[str, str, Any]] = [
    ("max error ATR1 from T1 [m]", "t1", lambda a: a["max_traj_error_m"][0]),
    ("max error ATR2 from T2 [m]", "t2", lambda a: a["max_traj_error_m"][1]),
    ("max error ATR1 from P1 [m]", "p1", lambda a: a["max_path_error_m"][0]),
    ("max error ATR2 from P2 [m]", "p2", lambda a: a["max_path_error_m"][1]),
    ("max distance error [m]", "d", lambda a: a["max_distance_error_m"]),
    ("max angle error ATR1 [rad]", "", lambda a: a["max_angle_error_rad"][0]),
    ("max angle error ATR2 [rad]", "", lambda a: a["max_angle_error_rad"][1]),
    ("total simulation time [s]", "total", lambda a: a["total_time_s"] / a["runs"]),
    ("average time per step [ms]", "step", lambda a: a["step_time_ms"]["mean"]),
    (
        "solver time p50 / p99 / max [ms]",
        "",
        lambda a: "/".join(_fmt(a["solve_time_ms"][k]) for k in ("p50", "p99", "max")),
    ),
    (
        "steps (per run)",
        "",
        lambda a: (
            a["steps"] // a["runs"] if a["runs"] == 1 else f"{a['steps_per_run']['min']}-{a['steps_per_run']['max']}"
        ),
    ),
    ("steps not converged", "", lambda a: a["not_converged"]),
    ("largest input change per step v / w [m/s, rad/s]", "", lambda a: _fmt_change(a["max_input_change"])),
    ("estimator detections (false)", "", lambda a: f"{a['detections']} ({a['false_detections']})"),
    ("reached the goal (1 cm)", "", lambda a: "yes" if a["reached_goal"] else "NO"),
]


def _fmt_change(du: list[float]) -> str:
    """Largest step change of the speeds and of the turning rates, over all robots."""
    return f"{_fmt(max(du[0::2]))} / {_fmt(max(du[1::2]))}"


def _rows(n_robots: int, fleet: bool) -> list[tuple[str, str, Any]]:
    """The table's rows: `_ROWS` for the thesis's pair; per robot and with the fleet's figures for n robots."""
    if not fleet:
        return _ROWS
    per_robot: list[tuple[str, str, Any]] = []
    for what, key, unit in (("T", "max_traj_error_m", "m"), ("P", "max_path_error_m", "m")):
        for j in range(n_robots):
            per_robot.append((f"max error ATR{j + 1} from {what}{j + 1} [{unit}]", "", _item(key, j)))
    angles = [(f"max angle error ATR{j + 1} [rad]", "", _item("max_angle_error_rad", j)) for j in range(n_robots)]
    figures: list[tuple[str, str, Any]] = [
        ("max formation error, all pairs [m]", "", lambda a: a["max_distance_error_m"]),
        ("min obstacle clearance [m]", "", lambda a: a.get("min_obstacle_clearance_m", math.nan)),
        ("reference held for obstacles [s]", "", lambda a: a.get("reference_held_s", math.nan)),
    ]
    return per_robot + figures + angles + _ROWS[7:]


def _item(key: str, j: int) -> Any:
    return lambda a: a[key][j]


def _fmt_time(t: Any) -> str:
    return "never" if t is None else f"{t:.2f}"


#: Rows per disturbance, below the run's rows.
_DISTURBANCE_ROWS: list[tuple[str, Any]] = [
    ("  max distance error after it [m]", lambda d: _fmt(d["max_distance_error_m"])),
    ("  back inside l ± delta after [s]", lambda d: _fmt_time(d["back_in_band_s"])),
    ("  trajectory errors under 1 cm after [s]", lambda d: _fmt_time(d["traj_back_under_1cm_s"])),
    ("  largest input change v / w", lambda d: _fmt_change(d["max_input_change"])),
    (
        "  first detection / estimate halved [s]",
        lambda d: f"{_fmt_time(d['first_detection_s'])} / {_fmt_time(d['estimate_reflected_s'])}",
    ),
    ("  steps not converged", lambda d: str(d["not_converged"])),
]


def _fmt(v: Any) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (int,)) and not isinstance(v, bool):
        return str(v)
    f = float(v)
    if math.isnan(f):
        return "-"
    if f == 0 or abs(f) >= 100:
        return f"{f:.4g}" if abs(f) < 1e5 else f"{f:.3e}"
    if abs(f) < 0.01:
        return f"{f:.5f}" if abs(f) >= 1e-5 else f"{f:.2e}"
    return f"{f:.4f}" if abs(f) < 1 else f"{f:.3f}"


def format_table(columns: list[tuple[str, dict[str, Any]]], case: int | None) -> str:
    """A plain-text table: one column per (label, aggregate metrics), then the thesis's C and B for `case`."""
    headers = [label for label, _ in columns]
    thesis: list[dict[str, float]] = []
    if case in (1, 2):
        headers += [f"thesis C (PANOC) c{case}", f"thesis B (IPOPT) c{case}"]
        thesis = [THESIS[(case, "C")], THESIS[(case, "B")]]
    body = []
    first = columns[0][1] if columns else {}
    for name, key, get in _rows(int(first.get("robots", 2)), "robots" in first):
        row = [name] + [_fmt(get(agg)) for _, agg in columns]
        row += [_fmt(t[key]) if key else "-" for t in thesis]
        body.append(row)
    for i, first in enumerate(columns[0][1].get("disturbances", []) if columns else []):
        body.append([first["disturbance"]] + [""] * len(columns) + ["-" for _ in thesis])
        for name, get in _DISTURBANCE_ROWS:
            body.append([name] + [get(agg["disturbances"][i]) for _, agg in columns] + ["-" for _ in thesis])
    widths = [max(len(r[i]) for r in body + [["", *headers]]) for i in range(len(headers) + 1)]
    line = "-+-".join("-" * w for w in widths)
    out = [
        " | ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(["", *headers], widths, strict=True)))
    ]
    out.append(line)
    for r in body:
        out.append(" | ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))))
    return "\n".join(out)


def metrics_document(results: list[RunResult], meta: dict[str, Any]) -> dict[str, Any]:
    """The metrics.json content: `meta`, the aggregate's keys at top level, and each run under ``"per_run"``."""
    doc: dict[str, Any] = dict(meta)
    doc.update(aggregate(results))
    doc["per_run"] = [r.metrics() for r in results]
    return doc


def write_metrics(path: Path, doc: dict[str, Any]) -> Path:
    """Write the document as JSON (NaN written as null, as JSON has no NaN)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(without_nan(doc), indent=2, sort_keys=False) + "\n", encoding="utf-8")
    return path


def without_nan(v: Any) -> Any:
    """`v` with every non-finite float replaced by None, through dicts, lists and tuples (JSON has no NaN)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: without_nan(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [without_nan(x) for x in v]
    return v
