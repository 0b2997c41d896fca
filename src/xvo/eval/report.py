"""Reports of an evaluation: text tables, Markdown and LaTeX tables, ``metrics.json`` and ``metrics.csv``.

A metrics dict is that of one method (:func:`xvo.eval.evaluate`) or of several
(:func:`xvo.eval.evaluate_methods`: ``{"methods": {name: metrics}}``); every function here
takes either. Column names say which statistic they show: the ATE column is the RMSE and
the RPE columns the means unless ``stat`` picks another of rmse, mean, median, std, min,
max, sse. Files are written atomically; ``None`` (undefined) is ``null`` in JSON, an empty
cell in CSV and ``-`` in the tables.

>>> row = {**dict.fromkeys(METRIC_KEYS, 1.0), "rpe_pairs": 1, **{k: dict.fromkeys(STAT_KEYS, 1.0) for k in STATS_METRICS}}
>>> m = {"protocol": "xvo", "align": "none", "sequences": {"00": row}, "mean": row}
>>> print(format_table(m).splitlines()[-1])
mean   1.000  1.000       1.000        1.0000         1.0000   1.0000       1       1.0
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..fileio import write_text_atomic
from .metrics import STAT_KEYS
from .pipeline import METRIC_KEYS, STATS_METRICS

TABLE_STATS: tuple[str, ...] = STAT_KEYS
_DEFAULT_STAT = {"ate": "rmse", "rpe_t": "mean", "rpe_r": "mean"}


def _methods(metrics: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """{name: one method's metrics} of a one- or several-method metrics dict."""
    if "methods" in metrics:
        return metrics["methods"]
    return {metrics.get("inputs", {}).get("name", "prediction"): metrics}


def _stat_of(key: str, stat: str | None) -> str:
    if stat is not None and stat not in STAT_KEYS:
        raise InputError(f"unknown statistic {stat!r} (expected one of: {', '.join(STAT_KEYS)})")
    return stat or _DEFAULT_STAT[key]


def _value(row: dict[str, Any], key: str, stat: str | None) -> Any:
    """A table value: scalar metrics as they are, ate / rpe_t / rpe_r as the chosen statistic."""
    if key in _DEFAULT_STAT:
        stats = row.get(f"{key}_stats")
        s = _stat_of(key, stat)
        if stats is None:  # a row without statistics: only the legacy scalar
            return row.get(key) if s == _DEFAULT_STAT[key] else None
        return stats.get(s)
    return row.get(key)


def _columns(stat: str | None) -> list[tuple[str, str, int, str]]:
    """(key, text header, width, format) of the table columns."""
    a, t, r = (_stat_of(k, stat) for k in ("ate", "rpe_t", "rpe_r"))
    return [
        ("t_rel", "t_rel%", 7, ".3f"),
        ("r_rel", "r_rel", 6, ".3f"),
        ("ate", f"ate_{a}_m", max(11, len(a) + 6), ".3f"),
        ("rpe_t", f"rpe_t_{t}_m", max(13, len(t) + 8), ".4f"),
        ("rpe_r", f"rpe_r_{r}_deg", max(14, len(r) + 10), ".4f"),
        ("scale_error", "se", 8, ".4f"),
        ("frames", "frames", 7, ".0f"),
        ("length_m", "length_m", 9, ".1f"),
    ]


def _cell(value: Any, width: int, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-".rjust(width)
    return format(value, fmt).rjust(width)


def _rpe_text(metrics: dict[str, Any]) -> str:
    rpe = metrics.get("settings", {}).get("rpe")
    if not rpe:
        return "RPE over consecutive frames"
    pairs = "all pairs" if rpe["all_pairs"] else "consecutive pairs"
    return f"RPE delta {rpe['delta']} {rpe['unit']}, {pairs}"


def format_table(metrics: dict[str, Any], stat: str | None = None) -> str:
    """The per-sequence table with a mean row of one method (of each, for several).

    Units: t_rel %, r_rel deg/100 m, ate m, rpe_t m, rpe_r deg, se unitless; '-' where undefined."""
    blocks = []
    for name, m in _methods(metrics).items():
        cols = _columns(stat)
        names = list(m["sequences"]) + ["mean"]
        w = max(4, *(len(n) for n in names))
        header = "seq".ljust(w) + " " + " ".join(h.rjust(width) for _, h, width, _ in cols)
        title = f"protocol: {m['protocol']}   align: {m['align']}   {_rpe_text(m)}"
        if "methods" in metrics:
            title = f"method: {name}   " + title
        lines = [title, header, "-" * len(header)]
        rows = list(m["sequences"].items()) + [("mean", m["mean"])]
        for i, (seq, row) in enumerate(rows):
            if i == len(rows) - 1:
                lines.append("-" * len(header))
            cells = [_cell(_value(row, k, stat), width, fmt) for k, _, width, fmt in cols]
            lines.append(seq.ljust(w) + " " + " ".join(cells))
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def format_stats(metrics: dict[str, Any]) -> str:
    """Every statistic of ATE and RPE per sequence (evo's rmse, mean, median, std, min, max, sse)."""
    what = (("ate_stats", "ATE [m]"), ("rpe_t_stats", "RPE t [m]"), ("rpe_r_stats", "RPE r [deg]"))
    out = []
    for name, m in _methods(metrics).items():
        seqs = list(m["sequences"].items())
        if len(seqs) > 1:
            seqs.append(("mean", m["mean"]))
        w = max(11, *(len(s) for s, _ in seqs)) + 12
        header = "".ljust(w) + "".join(k.rjust(11) for k in STAT_KEYS)
        lines = [f"{'method ' + name + ': ' if 'methods' in metrics else ''}statistics ({_rpe_text(m)})", header]
        for seq, row in seqs:
            for key, label in what:
                stats = row.get(key) or {}
                lines.append(f"{seq} {label}".ljust(w) + "".join(_cell(stats.get(s), 11, ".5g") for s in STAT_KEYS))
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _flat_keys() -> list[str]:
    return [*METRIC_KEYS, "rpe_pairs", *(f"{k[:-6]}_{s}" for k in STATS_METRICS for s in STAT_KEYS)]


def _flat_row(row: dict[str, Any]) -> list[str]:
    vals = [row.get(k) for k in (*METRIC_KEYS, "rpe_pairs")]
    vals += [(row.get(k) or {}).get(s) for k in STATS_METRICS for s in STAT_KEYS]
    return ["" if v is None else repr(v) for v in vals]


def format_csv(metrics: dict[str, Any]) -> str:
    """CSV text: a header ``[method,]seq,<METRIC_KEYS>,rpe_pairs,ate_rmse,...,rpe_r_sse``,
    one row per sequence and a ``mean`` row (per method, with a method column for several)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    several = "methods" in metrics
    writer.writerow([*(["method"] if several else []), "seq", *_flat_keys()])
    for name, m in _methods(metrics).items():
        for seq, row in [*m["sequences"].items(), ("mean", m["mean"])]:
            writer.writerow([*([name] if several else []), seq, *_flat_row(row)])
    return buf.getvalue()


def _grid(metrics: dict[str, Any], stat: str | None) -> tuple[list[str], list[list[str]]]:
    """Header and body of the Markdown / LaTeX tables: one row per (sequence, method)."""
    methods = _methods(metrics)
    several = "methods" in metrics
    a, t, r = (_stat_of(k, stat) for k in ("ate", "rpe_t", "rpe_r"))
    header = ["seq", *(["method"] if several else []), "t_rel [%]", "r_rel [deg/100 m]", f"ATE {a} [m]",
              f"RPE t {t} [m]", f"RPE r {r} [deg]", "scale error"]
    keys = (("t_rel", ".2f"), ("r_rel", ".2f"), ("ate", ".3f"), ("rpe_t", ".4f"), ("rpe_r", ".4f"),
            ("scale_error", ".4f"))
    seqs = list(dict.fromkeys(s for m in methods.values() for s in m["sequences"]))
    body = []
    for seq in [*seqs, "mean"]:
        for name, m in methods.items():
            row = m["mean"] if seq == "mean" else m["sequences"].get(seq)
            if row is None:
                continue
            cells = [_cell(_value(row, k, stat), 0, f).strip() for k, f in keys]
            body.append([seq, *([name] if several else []), *cells])
    return header, body


def format_markdown(metrics: dict[str, Any], stat: str | None = None) -> str:
    """A Markdown table of one or several methods (rows: sequence x method, then the means)."""
    header, body = _grid(metrics, stat)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    some = next(iter(_methods(metrics).values()))
    return f"Protocol {some['protocol']}, alignment {some['align']}, {_rpe_text(some)}.\n\n" + "\n".join(lines) + "\n"


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("_", r"\_"), ("%", r"\%"), ("&", r"\&"), ("#", r"\#"),
                 ("$", r"\$"), ("{", r"\{"), ("}", r"\}")):
        text = text.replace(a, b) if a != "\\" else text.replace(a, "\0")
    return text.replace("\0", r"\textbackslash{}")


def format_latex(metrics: dict[str, Any], stat: str | None = None) -> str:
    """A LaTeX ``tabular`` (booktabs rules) of one or several methods."""
    header, body = _grid(metrics, stat)
    n_text = 2 if "methods" in metrics else 1
    spec = "l" * n_text + "r" * (len(header) - n_text)
    lines = [r"\begin{tabular}{" + spec + "}", r"\toprule",
             " & ".join(_latex_escape(h) for h in header) + r" \\", r"\midrule"]
    for i, row in enumerate(body):
        if row[0] == "mean" and (i == 0 or body[i - 1][0] != "mean"):
            lines.append(r"\midrule")
        lines.append(" & ".join(_latex_escape(c) for c in row) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    some = next(iter(_methods(metrics).values()))
    return f"% protocol {some['protocol']}, alignment {some['align']}, {_rpe_text(some)}\n" + "\n".join(lines) + "\n"


def write_metrics(out_dir: str | Path, metrics: dict[str, Any], stat: str | None = None) -> list[Path]:
    """Write ``metrics.json``, ``metrics.csv``, ``metrics.md`` and ``metrics.tex`` into ``out_dir``
    atomically; returns the four paths."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError("output path exists and is not a directory", out)
    paths = [out / f"metrics.{ext}" for ext in ("json", "csv", "md", "tex")]
    try:  # NaN / Infinity are not JSON: undefined values are null, non-finite ones an error
        text = json.dumps(metrics, indent=2, allow_nan=False) + "\n"
    except ValueError:
        raise InputError("a metric is NaN or infinite: metrics.json would not be valid JSON", paths[0]) from None
    write_text_atomic(paths[0], text)
    write_text_atomic(paths[1], format_csv(metrics))
    write_text_atomic(paths[2], format_markdown(metrics, stat))
    write_text_atomic(paths[3], format_latex(metrics, stat))
    return paths
