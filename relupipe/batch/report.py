"""Batch results: flattened metrics, summary.csv / summary.json, report.html."""

from __future__ import annotations


import csv
import io
import json
from pathlib import Path
from typing import Any
from relupipe.batch.report_html import render_report  # the page: columns, thumbnails, sorting, chart


SUMMARY_FIELDS = ("input", "run", "status", "reused", "error", "seconds")
#: Leaf names (or parts of them) of metrics worth a summary column.
METRIC_TOKENS = ("valid", "fidelity", "n_charts", "planarity", "distortion", "isometric",
                 "flipped", "n_faces", "n_vertices", "genus", "collapsed", "embedding", "self_intersections",
                 "hexes", "inverted", "scaled_jacobian_min", "scaled_jacobian_mean", "volume_ratio", "distance")
#: Columns always kept when present (the load stage's input size).
METRIC_ALWAYS = ("input.vertices", "input.faces")
#: Top-level metrics sections that are bookkeeping, not results.
METRIC_SKIP = ("run", "timing_s", "files")



# ---------------------------------------------------------------------------------------
# Summary


def flatten_metrics(metrics: dict) -> dict[str, Any]:
    """The main scalar metrics of a run, as ``section.key`` columns.

    Other stages define the metrics, so this is defensive: top-level scalars and the scalars
    one level inside each top-level section are kept when their name mentions one of
    ``METRIC_TOKENS`` (valid, fidelity, n_charts, planarity, distortion ...).
    """
    out: dict[str, Any] = {}

    def scalar(v):
        return isinstance(v, (bool, int, float)) or (isinstance(v, str) and len(v) <= 40)

    def wanted(name: str) -> bool:
        low = name.lower()
        return any(tok in low for tok in METRIC_TOKENS)

    if not isinstance(metrics, dict):
        return out
    for key, value in metrics.items():
        if key in METRIC_SKIP:
            continue
        if scalar(value) and wanted(str(key)):
            out[str(key)] = value
        elif isinstance(value, dict):
            for sub, v in value.items():
                name = f"{key}.{sub}"
                if scalar(v) and (name in METRIC_ALWAYS or wanted(str(sub))
                                  or wanted(str(key)) and isinstance(v, (bool, int, float))):
                    out[name] = v
    return out


def read_metrics(run_dir: Path) -> dict:
    try:
        data = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def find_thumbnail(run_dir: Path) -> str | None:
    """The run's render, relative to the run folder: ``render.png`` first, else ``render*.png``."""
    if not run_dir.is_dir():
        return None
    renders = sorted(p for p in run_dir.rglob("render*.png") if p.is_file())
    if not renders:
        return None
    renders.sort(key=lambda p: (p.name != "render.png", len(p.relative_to(run_dir).parts), str(p)))
    return renders[0].relative_to(run_dir).as_posix()


def find_renders(run_dir: Path) -> dict[str, str | None]:
    """The run's labels and polycube renders (``render_labels*.png``, ``render_polycube*.png``, the
    shallowest first), relative to the run folder; None for one it does not have."""
    found: dict[str, str | None] = {"labels": None, "polycube": None}
    if not run_dir.is_dir():
        return found
    for key in found:
        hits = sorted((p for p in run_dir.rglob(f"render_{key}*.png") if p.is_file()),
                      key=lambda p: (len(p.relative_to(run_dir).parts), str(p)))
        found[key] = hits[0].relative_to(run_dir).as_posix() if hits else None
    return found


def write_summary(out: Path, rows: list[dict], meta: dict) -> None:
    """``summary.json``, ``summary.csv`` and ``report.html`` in ``out``, each atomically."""
    from relupipe.atomic import write_json, write_text

    metric_cols: list[str] = []
    for r in rows:
        for k in r.get("metrics", {}):
            if k not in metric_cols:
                metric_cols.append(k)
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "failed", "running", "pending",
                                                                       "interrupted")}
    counts["reused"] = sum(1 for r in rows if r.get("reused"))  # ok, from the earlier batch (--resume)
    write_json(out / "summary.json", {**meta, "counts": counts, "metric_columns": metric_cols, "rows": rows})

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(SUMMARY_FIELDS) + metric_cols)
    for r in rows:
        m = r.get("metrics", {})
        writer.writerow([r.get(f, "") for f in SUMMARY_FIELDS] + [_csv_value(m.get(c, "")) for c in metric_cols])
    write_text(out / "summary.csv", buf.getvalue())
    write_text(out / "report.html", render_report(rows, metric_cols, meta, counts))


def _csv_value(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return v
