"""Reports of an evaluation: a text table with a mean row, ``metrics.json`` and ``metrics.csv``.

Both files are written atomically; ``None`` (undefined) is ``null`` in JSON and an
empty cell in CSV.

>>> m = {"protocol": "xvo", "align": "none", "sequences": {"00": dict.fromkeys(METRIC_KEYS, 1.0)},
...      "mean": dict.fromkeys(METRIC_KEYS, 1.0)}
>>> print(format_table(m).splitlines()[-1])
mean   1.000  1.000   1.000   1.0000    1.0000   1.0000       1       1.0
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..fileio import write_json_atomic, write_text_atomic
from .pipeline import METRIC_KEYS

# column header, width, format of each metric in the table
_COLUMNS: dict[str, tuple[str, int, str]] = {
    "t_rel": ("t_rel%", 7, ".3f"),
    "r_rel": ("r_rel", 6, ".3f"),
    "ate": ("ate_m", 7, ".3f"),
    "rpe_t": ("rpe_t_m", 8, ".4f"),
    "rpe_r": ("rpe_r_deg", 9, ".4f"),
    "scale_error": ("se", 8, ".4f"),
    "frames": ("frames", 7, ".0f"),
    "length_m": ("length_m", 9, ".1f"),
}


def _cell(value: Any, width: int, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-".rjust(width)
    return format(value, fmt).rjust(width)


def format_table(metrics: dict[str, Any]) -> str:
    """The per-sequence table with a mean row (r_rel in deg/100 m; '-' where undefined)."""
    names = list(metrics["sequences"]) + ["mean"]
    w = max(4, *(len(n) for n in names))
    header = "seq".ljust(w) + " " + " ".join(h.rjust(width) for h, width, _ in _COLUMNS.values())
    lines = [
        f"protocol: {metrics['protocol']}   align: {metrics['align']}   "
        "(t_rel %, r_rel deg/100 m, ate m, rpe m / deg, se unitless)",
        header,
        "-" * len(header),
    ]
    rows = list(metrics["sequences"].items()) + [("mean", metrics["mean"])]
    for i, (name, row) in enumerate(rows):
        if i == len(rows) - 1:
            lines.append("-" * len(header))
        cells = [_cell(row.get(k), width, fmt) for k, (_, width, fmt) in _COLUMNS.items()]
        lines.append(name.ljust(w) + " " + " ".join(cells))
    return "\n".join(lines)


def format_csv(metrics: dict[str, Any]) -> str:
    """CSV text: a header ``seq,<METRIC_KEYS>``, one row per sequence, then ``mean``."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["seq", *METRIC_KEYS])
    rows = list(metrics["sequences"].items()) + [("mean", metrics["mean"])]
    for name, row in rows:
        writer.writerow([name, *("" if row.get(k) is None else repr(row[k]) for k in METRIC_KEYS)])
    return buf.getvalue()


def write_metrics(out_dir: str | Path, metrics: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``out_dir/metrics.json`` and ``out_dir/metrics.csv`` atomically; returns both paths."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a directory", out)
    json_path, csv_path = out / "metrics.json", out / "metrics.csv"
    write_json_atomic(json_path, metrics)
    write_text_atomic(csv_path, format_csv(metrics))
    return json_path, csv_path
