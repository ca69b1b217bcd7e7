"""Per-run metrics as a flat table: one row per run, one column per number, written as CSV.

The nested metrics of a run (``max_traj_error_m`` per robot, ``solve_time_ms`` statistics, exit-status counts)
become columns ``max_traj_error_m_1``, ``max_traj_error_m_2``, ``solve_time_ms_p99``, ``exit_status_Converged``,
so the file loads with ``pandas.read_csv`` or ``numpy.genfromtxt(path, delimiter=",", names=True, dtype=None,
encoding="utf-8")`` without parsing anything inside a cell (numpy reads no quoted commas: atrgen's own text
cells have none). A count missing from a run (an exit status it never
had) is 0, other missing values are empty cells.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["flatten", "table_columns", "write_csv"]


def flatten(record: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dicts -> ``a_b`` keys, lists -> ``a_1, a_2, ...`` (robots are numbered from 1 as in the thesis)."""
    flat: dict[str, Any] = {}
    for key, value in record.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, f"{name}_"))
        elif isinstance(value, (list, tuple)):
            flat.update(flatten({str(i + 1): v for i, v in enumerate(value)}, f"{name}_"))
        else:
            flat[name] = value
    return flat


def table_columns(rows: Sequence[Mapping[str, Any]], first: Sequence[str] = ()) -> list[str]:
    """`first` (those present), then every other column in the order it first appears."""
    seen: dict[str, None] = {}
    for row in rows:
        for key in row:
            seen.setdefault(key, None)
    return [c for c in first if c in seen] + [c for c in seen if c not in first]


def _cell(value: Any) -> Any:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, bool):
        return int(value)  # 1/0 read back as numbers by numpy and pandas alike
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back as the same double
    return value


def write_csv(path: Path, records: Iterable[Mapping[str, Any]], first: Sequence[str] = ()) -> Path:
    """Write nested `records` as one flat CSV row each; returns `path`."""
    rows = [flatten(r) for r in records]
    columns = table_columns(rows, first)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_cell(row.get(c, 0 if c.startswith("exit_status_") else None)) for c in columns])
    tmp.replace(path)  # readers never see a half-written table
    return path
