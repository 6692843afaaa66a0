"""Writing evaluation results: per-example CSV, summary JSON and a Markdown table.

Every file is written through :func:`vega_hf.utils.io.atomic_write_text`, so an interrupted run never leaves a
half-written table. PDMS, EPDMS and their sub-metrics are stored as
fractions in CSV / JSON and shown x 100 in Markdown (as NAVSIM tables are).
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from ..utils.io import atomic_write_text

PDM_SHOWN = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "c", "lk", "hc", "ec", "pdms", "epdms")
OPEN_LOOP_SHOWN = ("l2_1s", "l2_2s", "l2_3s", "l2_4s", "ade", "fde")


def rows_to_csv(rows: list[dict]) -> str:
    """Rows (dicts with the same keys, in order of the first row; later new keys appended) -> CSV text."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _csv_value(row.get(k, "")) for k in columns})
    return buf.getvalue()


def _csv_value(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    return v


def _json_clean(x):
    if isinstance(x, dict):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item"):
        return _json_clean(x.item())
    return x


def summary_to_json(summary: dict, meta: dict | None = None) -> str:
    """Summary (method -> metrics) plus run metadata -> pretty JSON (NaN -> null)."""
    return json.dumps(_json_clean({"meta": meta or {}, "methods": summary}), indent=2) + "\n"


def _fmt(v, scale=1.0, digits=1):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{digits}f}"


def summary_to_markdown(summary: dict, meta: dict | None = None) -> str:
    """Markdown: one PDM table (x 100), one instruction-following / open-loop table."""
    meta = meta or {}
    lines = []
    if meta:
        lines.append(" · ".join(f"{k}: {v}" for k, v in meta.items() if v not in (None, "")))
        lines.append("")
    lines.append("| method | selection | n | " + " | ".join(c.upper() for c in PDM_SHOWN) + " |")
    lines.append("|---|---|---|" + "---|" * len(PDM_SHOWN))
    for name, s in summary.items():
        sel = s["selection"]
        if s.get("num_trajectories", 1) > 1:
            sel = f"{sel} (N={s['num_trajectories']})"
        cells = [_fmt(s["pdm"].get(c), 100.0) for c in PDM_SHOWN]
        lines.append(f"| {name} | {sel} | {s['n_scored']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("| method | instr. followed (n) | all axes | speed | turn | lane change | pairwise ADE (m) | "
                 + " | ".join(c.replace("_", " ") for c in OPEN_LOOP_SHOWN) + " |")
    lines.append("|---|---|---|---|---|---|---|" + "---|" * len(OPEN_LOOP_SHOWN))
    for name, s in summary.items():
        ins = s["instruction"]
        cells = [f"{_fmt(ins.get('followed'), 100.0)} ({ins.get('n_followed', '–')})"]
        cells += [_fmt(ins.get(k), 100.0) for k in ("all", "speed", "turn", "lane_change")]
        cells.append(_fmt(s["diversity"].get("pairwise_ade"), 1.0, 2))
        cells += [_fmt(s["open_loop"].get(c), 1.0, 2) for c in OPEN_LOOP_SHOWN]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    notes = [f"- {name}: {s['description']}" for name, s in summary.items() if s.get("description")]
    notes.append("- instr. followed: the plan's rule-based labels (speed, turn, lane change over its 4 s) agree with "
                 "the ground-truth future's over the same 4 s on the axes the example's instruction asks for (all "
                 "three for a rule-based sentence, the intent's for a sim phrase), over the n examples whose "
                 "instruction asks for any (not the default instruction); on InstructScene-Sim >= 1.1.0 those "
                 "labels are the ones the instruction states, so this is \"does what was asked\". all axes / "
                 "speed / turn / lane change: agreement with the ground truth over every example.")
    if any(s["selection"].startswith("best_of_n") for s in summary.values()):
        notes.append("- best_of_n_*: the best of N plans by the PDM scorer, which reads the scene's "
                     "ground-truth geometry (an oracle selection, reported as such).")
    if notes:
        lines += ["", *notes]
    return "\n".join(lines) + "\n"


def write_results(out_dir, rows: list[dict], summary: dict, meta: dict | None = None) -> dict[str, Path]:
    """Write ``per_example.csv``, ``summary.json`` and ``summary.md`` into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    return {
        "csv": atomic_write_text(out_dir / "per_example.csv", rows_to_csv(rows)),
        "json": atomic_write_text(out_dir / "summary.json", summary_to_json(summary, meta)),
        "markdown": atomic_write_text(out_dir / "summary.md", summary_to_markdown(summary, meta)),
    }
