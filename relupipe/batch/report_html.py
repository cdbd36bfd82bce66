"""``report.html``: one self-contained page a user reads a batch on (no network, no library).

* The columns a user decides on first (``PRIMARY``: validity, fidelity, charts, the
  polycube's flips, collapsed faces, embedding and distortion, seconds) beside the input, its
  status and thumbnails of ``render_labels.png`` and ``render_polycube.png``; every other
  column (run folder, full error, every metric) is in the same table, hidden until the
  "all columns" box is ticked (pure CSS, so it works with scripts off).
  ``report.html#all-columns`` opens the page with the box ticked.
* Click a header to sort (numbers numerically; a second click reverses). Cells without a value
  (failed runs, metrics a run has not) sort last either way: rows are never dropped or hidden.
* Failed rows show their one-line error under the input name, and a link to their log.
* An inline SVG chart of fidelity and distortion per mesh (:mod:`relupipe.batch.chart`),
  folded for batches of more than ``CHART_OPEN_MAX`` inputs.
* Thumbnails are relative links into the run folders, not embedded: each render is
  1800 x 600 px, 20-120 kB, so embedding would make a 100-mesh report 10+ MB to rewrite after
  every result; the report lives in the batch folder, so links survive moving the folder as
  a whole. Every text is HTML-escaped and every link URL-quoted.
"""

from __future__ import annotations

import html
import math
from typing import Any
from urllib.parse import quote

from relupipe.batch.chart import CHART_CSS, batch_chart

#: (header, what it is, candidate metric keys, first present wins; ``*.x``: the last key ending in ``.x``).
PRIMARY: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("valid", "labeling valid (charts, boundaries, corners), on the mesh worked on and on the input mesh",
     ("valid", "charts.valid", "export.input_valid", "*.valid")),
    ("fidelity", "normal fidelity of the labeling (1: every face's normal on its label's axis)",
     ("charts.fidelity", "export.input_fidelity", "*.fidelity")),
    ("charts", "number of charts", ("charts.n_charts", "export.input_n_charts", "*.n_charts")),
    ("flips", "polycube: flipped faces", ("polycube.flipped",)),
    ("collapsed", "polycube: collapsed (degenerate) faces", ("polycube.collapsed",)),
    ("embedding", "polycube: an embedding (no flipped, collapsed or self-intersecting face)",
     ("polycube.embedding",)),
    ("isometric distortion", "polycube: isometric distortion (1: none)", ("polycube.isometric_distortion",)),
    ("area distortion", "polycube: area distortion (1: none)", ("polycube.area_distortion",)),
    # hex batches (pipelines/hex.yaml) only: a column shows where some row has its metric
    ("hexes", "hex mesh: hexahedra", ("hexmesh.hexes",)),
    ("inverted hexes", "hex mesh: hexahedra with a corner Jacobian <= 0", ("hexmesh.inverted",)),
    ("SJ min", "hex mesh: smallest scaled Jacobian (1: a cube)", ("hexmesh.scaled_jacobian_min",)),
)
#: A labeling counts as valid only when its labels carried back to the input mesh are valid too
#: (``export.input_valid``), as ``relupipe batch``'s closing warning counts it.
ALSO_REQUIRED: dict[str, tuple[str, ...]] = {"valid": ("export.input_valid",)}
#: The two renders shown as thumbnails: (column, key in ``row['renders']``).
RENDERS = (("labels", "labels"), ("polycube", "polycube"))
X_CLASS = ' class="x"'  # the columns behind the "all columns" toggle
#: The chart (18 px a mesh) starts folded above this many inputs, so the table stays near the top.
CHART_OPEN_MAX = 30


def _esc(v: Any) -> str:
    return html.escape(str(v), quote=True)


def pick(row: dict, column: str) -> Any:
    """A row's value of a ``PRIMARY`` column (None when none of its keys is in the metrics); for
    'valid', the conjunction with ``ALSO_REQUIRED``'s metrics the run has."""
    keys = source_keys(row, column)
    if not keys:
        return None
    m = row.get("metrics") or {}
    value = m.get(keys[0])
    for k in keys[1:]:
        if isinstance(value, bool) and isinstance(m.get(k), bool):
            value = value and m[k]
    return value


def source_key(row: dict, column: str) -> str | None:
    """Which metric key a row's ``PRIMARY`` column shows (first present candidate)."""
    m = row.get("metrics") or {}
    for header, _, keys in PRIMARY:
        if header != column:
            continue
        for k in keys:
            if k.startswith("*."):
                hits = [name for name in m if name.endswith(k[1:])]
                if hits:
                    return hits[-1]
            elif k in m:
                return k
    return None


def source_keys(row: dict, column: str) -> list[str]:
    """Every metric key a row's ``PRIMARY`` column is made of: :func:`source_key`, then the
    ``ALSO_REQUIRED`` keys the row has."""
    first = source_key(row, column)
    if first is None:
        return []
    m = row.get("metrics") or {}
    return [first] + [k for k in ALSO_REQUIRED.get(column, ()) if k in m and k != first]


def _source_text(row: dict, column: str) -> str:
    """The cell's tooltip: the metric key, or each key with its value when several make it."""
    keys = source_keys(row, column)
    m = row.get("metrics") or {}
    if len(keys) <= 1:
        return keys[0] if keys else ""
    return ", ".join(f"{k}: {m.get(k)}" for k in keys)


def _sort_value(v: Any) -> str | None:
    """The ``data-v`` a cell sorts on: numbers as text JS's parseFloat reads, None when empty."""
    if v is None or v == "":
        return None
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and math.isnan(v):
            return None
        if isinstance(v, float) and math.isinf(v):
            return "Infinity" if v > 0 else "-Infinity"
        return repr(v)
    return str(v)


def _cell(v: Any, *, cls: str = "", title: str = "") -> str:
    """A table cell for a value: yes/no for booleans, 4 significant digits for floats."""
    classes = [cls] if cls else []
    if isinstance(v, bool):
        text = "yes" if v else "no"
        classes.append("yes" if v else "no")
    elif isinstance(v, float):
        text = f"{v:.4g}"
        classes.append("num")
    elif isinstance(v, int):
        text = str(v)
        classes.append("num")
    else:
        text = "" if v is None else str(v)
    sv = _sort_value(v)
    attrs = (f' class="{" ".join(classes)}"' if classes else "") + (f' title="{_esc(title)}"' if title else "")
    attrs += f' data-v="{_esc(sv)}"' if sv is not None else ""
    return f"<td{attrs}>{_esc(text)}</td>"


def _numeric(rows: list[dict], get) -> bool:
    """A column sorts numerically when every value it has is a number (booleans count)."""
    vals = [get(r) for r in rows]
    vals = [v for v in vals if v is not None and v != ""]
    return all(isinstance(v, (bool, int, float)) for v in vals)


def _renders(row: dict) -> dict:
    renders = dict(row.get("renders") or {})
    if not renders.get("labels") and row.get("thumbnail") and row.get("thumbnail") != renders.get("polycube"):
        renders["labels"] = row["thumbnail"]  # a run of an older batch, or a render.png
    return renders


def _thumb(row: dict, key: str) -> str:
    rel = _renders(row).get(key)
    if rel:
        src = quote(str(row.get("run", ""))) + "/" + quote(rel)
        alt = f"{key} of {row.get('input', '')}"
        return (f'<td class="thumb"><a href="{_esc(src)}"><img src="{_esc(src)}" alt="{_esc(alt)}" '
                f'loading="lazy"></a></td>')
    status = str(row.get("status", ""))
    why = {"failed": "failed", "pending": "pending", "running": "running", "interrupted": "interrupted"}
    return f'<td class="thumb none"><span>{_esc(why.get(status, "no render"))}</span></td>'


def render_report(rows: list[dict], metric_cols: list[str], meta: dict, counts: dict) -> str:
    """The page's HTML text."""
    primary = [(h, tip) for h, tip, _ in PRIMARY if any(pick(r, h) is not None for r in rows)]
    # header: (text, tooltip, sort kind or None, extra column?)
    heads: list[tuple[str, str, str | None, bool]] = [
        *((c, f"render_{k}.png", None, False) for c, k in RENDERS),
        ("input", "input file (link: its run folder)", "text", False),
        ("status", "ok, failed, pending, running, interrupted", "text", False),
        *((h, tip, "num" if _numeric(rows, lambda r, h=h: pick(r, h)) else "text", False) for h, tip in primary),
        ("seconds", "wall time of the run", "num" if _numeric(rows, lambda r: r.get("seconds")) else "text", False),
        ("run", "run folder", "text", True),
        ("reused", "ok from an earlier batch (--resume)", "text", True),
        ("error", "one-line error", "text", True),
        *((c, c, "num" if _numeric(rows, lambda r, c=c: (r.get("metrics") or {}).get(c)) else "text", True)
          for c in metric_cols),
    ]
    head = "".join(f'<th{X_CLASS if extra else ""} title="{_esc(tip)}"'
                   + (f' data-sort="{kind}" tabindex="0"' if kind else "") + f">{_esc(text)}</th>"
                   for text, tip, kind, extra in heads)
    body = []
    for i, r in enumerate(rows):
        run = str(r.get("run", ""))
        status = str(r.get("status", ""))
        name = str(r.get("input", ""))
        m = r.get("metrics") or {}
        link = f'<a href="{_esc(quote(run) + "/")}">{_esc(name)}</a>' if r.get("complete") else _esc(name)
        err = ""
        if r.get("error") or r.get("log"):
            log = f' <a href="{_esc(quote(str(r["log"])))}">log</a>' if r.get("log") else ""
            err = f'<div class="err">{_esc(r.get("error", ""))}{log}</div>'
        cells = [_thumb(r, k) for _, k in RENDERS]
        cells.append(f'<td class="input" data-v="{_esc(name)}">{link}{err}</td>')
        cells.append(f'<td class="{_esc(status)}" data-v="{_esc(status)}">{_esc(status)}</td>')
        cells += [_cell(pick(r, h), title=_source_text(r, h)) for h, _ in primary]
        cells.append(_cell(r.get("seconds")))
        cells.append(_cell(run, cls="x"))
        cells.append(_cell(bool(r.get("reused")), cls="x"))
        cells.append(_cell(r.get("error", ""), cls="x err"))
        cells += [_cell(m.get(c), cls="x") for c in metric_cols]
        body.append(f'<tr data-i="{i}" class="{_esc(status)}">' + "".join(cells) + "</tr>")

    done = [r for r in rows if r.get("status") == "ok"]
    n_valid = sum(1 for r in done if pick(r, "valid") is True)
    summary = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    if done and any(pick(r, "valid") is not None for r in done):
        summary += f"; valid: {n_valid} of {len(rows)} inputs"
    info = " &middot; ".join(_esc(f"{k}: {meta[k]}") for k in ("pipeline", "input_dir", "engine", "workers",
                                                             "started", "finished") if meta.get(k) is not None)
    n_extra = sum(1 for h in heads if h[3])
    plotted = ("fidelity", "isometric distortion", "area distortion")
    chart = batch_chart(rows, pick) if any(pick(r, c) is not None for r in rows for c in plotted) else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>relupipe batch: {_esc(meta.get('pipeline', ''))}</title>"
            f"<style>{_CSS}{CHART_CSS}</style></head><body>\n"
            f"<h1>relupipe batch</h1>\n<p class=\"summary\">{_esc(summary)}</p>\n<p class=\"meta\">{info}</p>\n"
            + (f"<details{' open' if len(rows) <= CHART_OPEN_MAX else ''} class=\"chart\"><summary>chart: fidelity "
               f"and distortion per mesh</summary>\n{chart}\n</details>\n" if chart else "")
            + f'<input type="checkbox" id="all-cols"><label for="all-cols"> show all columns ({n_extra} more: run '
            "folder, full error, every metric)</label>\n"
            f'<p class="hint">Click a column header to sort; empty cells stay last.</p>\n'
            f'<div class="wrap"><table class="runs">\n<thead><tr>{head}</tr></thead>\n<tbody>\n'
            + "\n".join(body) + f"\n</tbody></table></div>\n<script>{_JS}</script>\n</body></html>\n")


_CSS = """
body{font-family:system-ui,sans-serif;margin:1.2em;color:#222;font-size:14px}
h1{font-size:1.5em;margin:.2em 0}.summary{font-weight:600}.meta{color:#555;font-size:90%}
table{border-collapse:collapse}th,td{border:1px solid #ccc;padding:3px 6px;vertical-align:middle;text-align:left}
th{background:#f3f3f3;position:sticky;top:0;z-index:1}th[data-sort]{cursor:pointer;user-select:none}
th[data-sort]:hover{background:#e4e4e4}th[aria-sort=ascending]::after{content:" \\25B2"}
th[aria-sort=descending]::after{content:" \\25BC"}tbody tr:nth-child(even){background:#fafafa}
td.num{text-align:right;font-variant-numeric:tabular-nums}
td.ok{color:#17703a;font-weight:600}td.failed{color:#b3261e;font-weight:600}
td.pending,td.running,td.interrupted{color:#a66300}td.yes{color:#17703a}td.no{color:#b3261e;font-weight:600}
td.input{min-width:10em;max-width:17em;overflow-wrap:anywhere}td.err{min-width:16em}
.err{font-family:monospace;font-size:85%;color:#8a1c15;max-width:40em;overflow-wrap:anywhere}
td.thumb{padding:2px;width:186px;height:62px}td.thumb img{width:186px;height:auto;display:block}
td.thumb.none span{display:flex;align-items:center;justify-content:center;width:184px;height:58px;
 border:1px dashed #bbb;color:#888;font-size:85%;background:#f6f6f6}
.x{display:none}#all-cols:checked~.wrap .x{display:table-cell}
details.chart summary{cursor:pointer;color:#555;margin:.4em 0}.hint{color:#777;font-size:85%;margin:.3em 0}
"""

# Sort the runs table on a header click (Enter or Space too): numbers numerically when the header
# says data-sort="num", cells without data-v last in both directions, ties in the batch's order.
_JS = """
(function(){
  if(location.hash==='#all-columns'){document.getElementById('all-cols').checked=true;}
  function sortBy(th){
    var table=th.closest('table'), body=table.tBodies[0];
    var idx=Array.prototype.indexOf.call(th.parentNode.children, th);
    var num=th.getAttribute('data-sort')==='num';
    var dir=th.getAttribute('aria-sort')==='ascending'?-1:1;
    Array.prototype.forEach.call(th.parentNode.children, function(h){h.removeAttribute('aria-sort');});
    th.setAttribute('aria-sort', dir===1?'ascending':'descending');
    function key(tr){
      var v=tr.cells[idx].getAttribute('data-v');
      if(v===null||v==='') return null;
      if(num){var f=parseFloat(v); return isNaN(f)?null:f;}
      return v.toLowerCase();
    }
    var rows=Array.prototype.map.call(body.rows, function(tr){
      return {tr:tr, k:key(tr), i:parseInt(tr.getAttribute('data-i'),10)};});
    rows.sort(function(a,b){
      if(a.k===null||b.k===null){ if(a.k===b.k) return a.i-b.i; return a.k===null?1:-1; }
      var c=num?(a.k<b.k?-1:a.k>b.k?1:0):a.k.localeCompare(b.k);
      return c*dir||a.i-b.i;
    });
    rows.forEach(function(r){body.appendChild(r.tr);});
  }
  document.querySelectorAll('table.runs th[data-sort]').forEach(function(th){
    th.addEventListener('click', function(){sortBy(th);});
    th.addEventListener('keydown', function(e){if(e.key==='Enter'||e.key===' '){e.preventDefault();sortBy(th);}});
  });
})();
"""
