"""Batch results: flattened metrics, summary.csv / summary.json, report.html."""

from __future__ import annotations


import csv
import html
import io
import json
from pathlib import Path
from typing import Any
from urllib.parse import quote


SUMMARY_FIELDS = ("input", "run", "status", "reused", "error", "seconds")
#: Leaf names (or parts of them) of metrics worth a summary column.
METRIC_TOKENS = ("valid", "fidelity", "n_charts", "planarity", "distortion", "isometric",
                 "flipped", "n_faces", "n_vertices", "genus")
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


def write_summary(out: Path, rows: list[dict], meta: dict) -> None:
    """``summary.json``, ``summary.csv`` and ``report.html`` in ``out``, each atomically."""
    from relupipe.atomic import write_json, write_text

    metric_cols: list[str] = []
    for r in rows:
        for k in r.get("metrics", {}):
            if k not in metric_cols:
                metric_cols.append(k)
    counts = {s: sum(1 for r in rows if r["status"] == s) for s in ("ok", "failed", "pending", "interrupted")}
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


_CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222}
table{border-collapse:collapse}th,td{border:1px solid #ccc;padding:4px 8px;vertical-align:middle;text-align:left}
th{background:#f3f3f3;position:sticky;top:0}tr:nth-child(even){background:#fafafa}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.ok{color:#17703a;font-weight:600}.failed{color:#b3261e;font-weight:600}
.pending,.interrupted{color:#a66300}
img{max-width:300px;max-height:100px;display:block}.err{max-width:40em;font-family:monospace;font-size:90%}
"""


def render_report(rows: list[dict], metric_cols: list[str], meta: dict, counts: dict) -> str:
    esc = html.escape

    def cell(v) -> str:
        if isinstance(v, bool):
            return f"<td>{'yes' if v else 'no'}</td>"
        if isinstance(v, float):
            return f'<td class="num">{v:.4g}</td>'
        if isinstance(v, int):
            return f'<td class="num">{v}</td>'
        return f"<td>{esc(str(v))}</td>"

    head = "".join(f"<th>{esc(c)}</th>" for c in ["render", "input", "status", "reused", "seconds", "error"] + metric_cols)
    body = []
    for r in rows:
        run = r.get("run", "")
        href = quote(run) + "/"
        thumb = r.get("thumbnail")
        if thumb:
            src = href + quote(thumb)
            img = f'<a href="{esc(src)}"><img src="{esc(src)}" alt="{esc(run)}" loading="lazy"></a>'
        else:
            img = ""
        link = (f'<a href="{esc(href)}">{esc(r.get("input", ""))}</a>' if r.get("complete")
                else esc(r.get("input", "")))
        status = esc(r.get("status", ""))
        log = f' <a href="{esc(quote(r["log"]))}">log</a>' if r.get("log") else ""
        m = r.get("metrics", {})
        body.append("<tr>" + f"<td>{img}</td><td>{link}</td><td class=\"{status}\">{status}</td>"
                    + cell(bool(r.get("reused"))) + cell(r.get("seconds", "")) + f'<td class="err">{esc(r.get("error", ""))}{log}</td>'
                    + "".join(cell(m[c]) if c in m else "<td></td>" for c in metric_cols) + "</tr>")
    summary = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    info = " &middot; ".join(esc(f"{k}: {meta[k]}") for k in ("pipeline", "input_dir", "engine", "workers",
                                                            "started", "finished") if meta.get(k) is not None)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>relupipe batch: {esc(str(meta.get('pipeline', '')))}</title><style>{_CSS}</style></head><body>\n"
            f"<h1>relupipe batch</h1>\n<p>{esc(summary)}</p>\n<p>{info}</p>\n"
            f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body)
            + "\n</tbody></table>\n</body></html>\n")
