"""An inline SVG chart of a batch: fidelity and polycube distortion per mesh (no JS library).

One line per input, in the report's order, failed and unfinished inputs included (their line
says so instead of a bar, so the chart never looks better than the batch):

* left panel: the labeling's fidelity as a bar on [0, 1], green when the labeling is valid,
  orange when it is not, grey when the run reports no validity;
* right panel: the polycube's isometric (filled dot) and area (hollow square) distortion on a
  log axis from 1 (no distortion) to the largest finite value, at most ``DISTORTION_CAP``;
  a value beyond the axis is drawn as a triangle at its right end. Every mark carries the
  exact value as an SVG ``<title>`` (the browser's tooltip).
"""

from __future__ import annotations

import html
import math
from typing import Any, Callable

#: The distortion axis ends here at most; larger values (collapsed faces reach 1e8) sit at the end.
DISTORTION_CAP = 1000.0
_ROW = 18
_LABEL_W = 230
_PANEL_W = 360
_GAP = 50
_TOP = 48
_COLOURS = {True: "#2e8b57", False: "#e07b00", None: "#9a9a9a"}


def _esc(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _number(v: Any) -> float | None:
    """A plotted value: ints and floats, infinities included (drawn beyond the axis), not NaN."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
        return None
    return float(v)


def _short(text: str, n: int = 34) -> str:
    return text if len(text) <= n else text[: n - 1] + "\u2026"


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _distortion_ticks(hi: float) -> list[float]:
    ticks, decade = [], 1.0
    while decade <= hi * 1.0001:
        ticks += [t for t in (decade, 2 * decade, 5 * decade) if t <= hi * 1.0001]
        decade *= 10
    if len(ticks) > 7:  # long axes: decades only
        ticks = [t for t in ticks if math.log10(t) == int(math.log10(t))]
    return ticks


def batch_chart(rows: list[dict], pick: Callable[[dict, str], Any]) -> str:
    """The SVG text. ``pick(row, name)`` returns a row's value of the report's column ``name``
    ('valid', 'fidelity', 'isometric distortion', 'area distortion') or None."""
    n = len(rows)
    dist = [_number(pick(r, c)) for r in rows for c in ("isometric distortion", "area distortion")]
    finite = [d for d in dist if d is not None and math.isfinite(d)]
    hi = min(max(finite + [2.0]), DISTORTION_CAP)
    log_hi = math.log10(hi)
    x_fid = _LABEL_W
    x_dist = _LABEL_W + _PANEL_W + _GAP
    width = x_dist + _PANEL_W + 60
    height = _TOP + n * _ROW + 26

    def xd(v: float) -> float:
        return x_dist + _PANEL_W * min(max(math.log10(max(v, 1.0)) / log_hi, 0.0), 1.0)

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" width="{width}" height="{height}" '
           f'viewBox="0 0 {width} {height}" role="img" aria-label="fidelity and distortion per mesh">',
           f'<text x="{x_fid}" y="14" class="h">fidelity</text>'
           f'<text x="{x_fid}" y="30" class="k">bar; green: valid, orange: invalid, grey: no validity</text>',
           f'<text x="{x_dist}" y="14" class="h">polycube distortion (log axis)</text>'
           f'<text x="{x_dist}" y="30" class="k">\u25cf isometric, \u25a1 area, \u25b6 beyond {_fmt(hi)}</text>']
    y_axis = _TOP + n * _ROW
    # axes and grid
    for t in (0.0, 0.25, 0.5, 0.75, 1.0):
        x = x_fid + _PANEL_W * t
        out.append(f'<line x1="{x:.1f}" y1="{_TOP - 4}" x2="{x:.1f}" y2="{y_axis}" class="grid"/>'
                   f'<text x="{x:.1f}" y="{y_axis + 14}" class="tick">{t:g}</text>')
    for t in _distortion_ticks(hi):
        x = xd(t)
        out.append(f'<line x1="{x:.1f}" y1="{_TOP - 4}" x2="{x:.1f}" y2="{y_axis}" class="grid"/>'
                   f'<text x="{x:.1f}" y="{y_axis + 14}" class="tick">{t:g}</text>')
    for i, r in enumerate(rows):
        y = _TOP + i * _ROW
        mid = y + _ROW / 2
        name = str(r.get("input", ""))
        out.append(f'<text x="{_LABEL_W - 8}" y="{mid + 4:.1f}" class="name"><title>{_esc(name)}</title>'
                   f'{_esc(_short(name))}</text>')
        status = str(r.get("status", ""))
        if status != "ok":
            out.append(f'<text x="{x_fid + 4}" y="{mid + 4:.1f}" class="st {_esc(status)}">{_esc(status)}'
                       f'{": " + _esc(_short(str(r.get("error", "")), 90)) if r.get("error") else ""}</text>')
            continue
        fid = _number(pick(r, "fidelity"))
        valid = pick(r, "valid")
        colour = _COLOURS.get(valid if isinstance(valid, bool) else None)
        if fid is None:
            out.append(f'<text x="{x_fid + 4}" y="{mid + 4:.1f}" class="st">no fidelity</text>')
        else:
            w = _PANEL_W * min(max(fid, 0.0), 1.0)
            vtxt = "valid" if valid is True else "invalid" if valid is False else "validity unknown"
            out.append(f'<rect x="{x_fid}" y="{y + 3}" width="{w:.1f}" height="{_ROW - 6}" fill="{colour}">'
                       f'<title>{_esc(name)}: fidelity {_fmt(fid)}, {vtxt}</title></rect>'
                       + (f'<text x="{x_fid + w - 4:.1f}" y="{mid + 4:.1f}" class="val in">{_fmt(fid)}</text>'
                          if w > 50 else
                          f'<text x="{x_fid + w + 4:.1f}" y="{mid + 4:.1f}" class="val">{_fmt(fid)}</text>'))
        for col, shape in (("isometric distortion", "dot"), ("area distortion", "sq")):
            v = _number(pick(r, col))
            if v is None:
                continue
            x = xd(v)
            tip = f"<title>{_esc(name)}: {col} {_fmt(v)}</title>"
            if v > hi:
                out.append(f'<path d="M{x - 7:.1f},{mid - 5:.1f} L{x + 3:.1f},{mid:.1f} L{x - 7:.1f},{mid + 5:.1f} Z" '
                           f'class="{shape} over">{tip}</path>')
            elif shape == "dot":
                out.append(f'<circle cx="{x:.1f}" cy="{mid:.1f}" r="4.5" class="dot">{tip}</circle>')
            else:
                out.append(f'<rect x="{x - 4:.1f}" y="{mid - 4:.1f}" width="8" height="8" class="sq">{tip}</rect>')
    out.append("</svg>")
    return "\n".join(out)


CHART_CSS = """
svg.chart text{font-size:12px;fill:#222}svg.chart .h{font-weight:600}
svg.chart .name{text-anchor:end}svg.chart .tick{text-anchor:middle;fill:#666;font-size:11px}
svg.chart .grid{stroke:#ddd;stroke-width:1}svg.chart .val{fill:#444;font-size:11px}
svg.chart .val.in{fill:#fff;text-anchor:end}svg.chart .k{fill:#666;font-size:11px}
svg.chart .dot{fill:#1f5fa8}svg.chart .sq{fill:none;stroke:#b3261e;stroke-width:1.6}
svg.chart .over.dot{fill:#1f5fa8}svg.chart .over.sq{fill:#fff;stroke:#b3261e}
svg.chart .st{fill:#666;font-style:italic}svg.chart .st.failed{fill:#b3261e;font-style:normal}
"""
