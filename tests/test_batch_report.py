"""report.html: the columns a user decides on first, the rest behind a toggle, thumbnails,
escaping, failed rows, sorting and the batch chart; then the page in a real headless Chromium
(skipped when none is installed)."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import textwrap
from html.parser import HTMLParser

import pytest

from conftest import ROOT
from relupipe.batch import browser, report, report_html

PRIMARY_HEADERS = ["labels", "polycube", "input", "status", "valid", "fidelity", "charts", "flips", "collapsed",
                   "embedding", "isometric distortion", "area distortion", "seconds"]
NASTY = "a <b> & \"c\" 'd'.obj"


class Table(HTMLParser):
    """The runs table's headers (text, attributes) and rows (cells: text, attributes), plus every
    link / image URL and the text of <script> elements, from the page."""

    def __init__(self):
        super().__init__()
        self.heads, self.rows, self.urls, self.scripts, self.svg_texts = [], [], [], [], []
        self._cell = self._where = None
        self._in_runs = self._in_script = self._in_svg_text = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        for k in ("src", "href"):
            if k in a and tag in ("a", "img", "link", "script"):
                self.urls.append(a[k])
        if tag == "table" and "runs" in (a.get("class") or ""):
            self._in_runs = True
        elif self._in_runs and tag == "tr":
            self._where = "body" if self.heads else "head"
            if self._where == "body":
                self.rows.append([])
        elif self._in_runs and tag in ("th", "td"):
            self._cell = ["", a]
        elif tag == "script":
            self._in_script = True
            self.scripts.append("")
        elif tag == "text":
            self._in_svg_text = True
            self.svg_texts.append("")

    def handle_endtag(self, tag):
        if tag == "table":
            self._in_runs = False
        elif self._in_runs and tag in ("th", "td") and self._cell is not None:
            (self.heads if tag == "th" else self.rows[-1]).append(tuple(self._cell))
            self._cell = None
        elif tag == "script":
            self._in_script = False
        elif tag == "text":
            self._in_svg_text = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell[0] += data
        if self._in_script:
            self.scripts[-1] += data
        if self._in_svg_text:
            self.svg_texts[-1] += data


def _rows():
    ok_metrics = {"input.faces": 112, "charts.fidelity": 0.93, "charts.n_charts": 8, "charts.valid": True,
                  "valid": True, "polycube.isometric_distortion": 1.25, "polycube.area_distortion": 1.1,
                  "polycube.flipped": 0, "polycube.collapsed": 0, "polycube.embedding": True}
    bad_metrics = {**ok_metrics, "charts.fidelity": 0.71, "valid": True, "charts.valid": True,
                   "export.input_valid": False,
                   "polycube.flipped": 12, "polycube.collapsed": 3, "polycube.embedding": False,
                   "polycube.isometric_distortion": 3.3e7, "polycube.area_distortion": float("inf")}
    return [
        {"input": "good.obj", "run": "good", "status": "ok", "error": "", "seconds": 4.5, "complete": True,
         "metrics": ok_metrics, "thumbnail": "render_labels.png",
         "renders": {"labels": "render_labels.png", "polycube": "render_polycube.png"}},
        {"input": "crash <script>alert('x')</script>.stl", "run": "crash <script>", "status": "failed",
         "error": "worker crashed (exit code 3) & <b>bold</b>", "seconds": 0.2, "complete": False,
         "metrics": {}, "thumbnail": None, "log": "batch_logs/crash <script>.log"},
        {"input": NASTY, "run": "a <b> & \"c\" 'd'", "status": "ok", "error": "", "seconds": 12.0,
         "complete": True, "metrics": bad_metrics, "thumbnail": None, "renders": {"labels": None, "polycube": None}},
        {"input": "old.obj", "run": "old", "status": "ok", "reused": True, "error": "", "seconds": 30.0, "complete": True,
         "metrics": {"graphcut.fidelity": 0.5, "repair.fidelity": 0.8}, "thumbnail": "render.png"},
        {"input": "later.obj", "run": "later", "status": "pending", "error": "", "seconds": "", "complete": False,
         "metrics": {}, "thumbnail": None},
    ]


def _page(rows=None):
    rows = _rows() if rows is None else rows
    cols = []
    for r in rows:
        cols += [c for c in r["metrics"] if c not in cols]
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "failed", "pending")}
    counts["reused"] = sum(bool(r.get("reused")) for r in rows)
    return report.render_report(rows, cols, {"pipeline": "p <1>.yaml", "engine": "local"}, counts), cols


def test_report_first_columns_then_the_rest_behind_a_toggle():
    page, cols = _page()
    t = Table()
    t.feed(page)
    heads = [h for h, _ in t.heads]
    first = [h for h, a in t.heads if "x" not in (a.get("class") or "").split()]
    assert first == PRIMARY_HEADERS
    assert heads[len(first):] == ["run", "reused", "error", *cols]  # every other column, hidden until toggled
    assert all(a.get("class") == "x" for _, a in t.heads[len(first):])
    assert '.x{display:none}#all-cols:checked~.wrap .x{display:table-cell}' in page
    assert '<input type="checkbox" id="all-cols">' in page
    # one row per input, failed and pending included, each as wide as the header
    assert len(t.rows) == 5 and all(len(r) == len(heads) for r in t.rows)
    good, crash, nasty, old, later = t.rows
    col = {h: i for i, h in reversed(list(enumerate(heads)))}  # the first column of a name (metrics repeat "valid")
    assert [good[col[h]][0] for h in ("valid", "fidelity", "charts", "flips", "collapsed", "embedding",
                                      "isometric distortion", "area distortion", "seconds")] == \
        ["yes", "0.93", "8", "0", "0", "yes", "1.25", "1.1", "4.5"]
    assert [nasty[col[h]][0] for h in ("valid", "fidelity", "flips", "embedding", "isometric distortion",
                                       "area distortion")] == ["no", "0.71", "12", "no", "3.3e+07", "inf"]
    assert nasty[col["fidelity"]][1]["title"] == "charts.fidelity"  # which metric the column shows
    # valid on the remeshed surface, not on the input mesh: not valid, and the tooltip says why
    assert nasty[col["valid"]][1]["title"] == "valid: True, export.input_valid: False"
    assert good[col["valid"]][1]["title"] == "valid"
    # a pipeline without charts: the last stage's fidelity, and where it came from
    assert old[col["fidelity"]][0] == "0.8" and old[col["fidelity"]][1]["title"] == "repair.fidelity"
    assert old[col["reused"]][0] == "yes" and good[col["reused"]][0] == "no"  # --resume's rows say so
    # the failed row: its one-line error and its log under the input name, placeholders for renders
    assert "worker crashed (exit code 3) & <b>bold</b>" in crash[col["input"]][0]
    assert crash[col["labels"]][0] == crash[col["polycube"]][0] == "failed"
    assert later[col["labels"]][0] == "pending" and nasty[col["polycube"]][0] == "no render"
    assert crash[col["status"]][0] == "failed" and crash[col["fidelity"]] == ("", {})
    # the summary counts validity over every input, not only the successes
    assert "valid: 1 of 5 inputs" in page


def test_report_escapes_names_and_quotes_links():
    page, _ = _page()
    assert "<script>alert" not in page and "<b>" not in page
    assert "crash &lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt;.stl" in page
    assert "a &lt;b&gt; &amp; &quot;c&quot; &#x27;d&#x27;.obj" in page
    assert "<title>relupipe batch: p &lt;1&gt;.yaml</title>" in page
    t = Table()
    t.feed(page)
    # relative, quoted links only: the report folder can move as a whole, nothing is fetched
    assert t.urls and all(not re.match(r"^([a-z]+:|/)", u) for u in t.urls), t.urls
    assert "good/render_labels.png" in t.urls and "good/render_polycube.png" in t.urls
    assert "old/render.png" in t.urls  # an older run's single render stands in for the labels
    assert "batch_logs/crash%20%3Cscript%3E.log" in t.urls
    assert "a%20%3Cb%3E%20%26%20%22c%22%20%27d%27/" in t.urls
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "") and "https://" not in page
    # the chart names every input, the failed one with its error
    assert any(s.endswith(NASTY) for s in t.svg_texts)  # <title> full name, then the (short) label
    assert any(s.startswith("failed: worker crashed (exit code 3) & <b>bold</b>") for s in t.svg_texts)


def test_report_sort_keys_and_script():
    page, _ = _page()
    t = Table()
    t.feed(page)
    kinds = {h: a.get("data-sort") for h, a in t.heads}
    assert kinds["labels"] is None and kinds["polycube"] is None  # pictures do not sort
    assert kinds["input"] == kinds["status"] == "text"
    assert all(kinds[h] == "num" for h in PRIMARY_HEADERS[4:])
    col = [h for h, _ in t.heads].index("fidelity")
    assert [r[col][1].get("data-v") for r in t.rows] == ["0.93", None, "0.71", "0.8", None]
    area = [h for h, _ in t.heads].index("area distortion")
    assert t.rows[2][area][1]["data-v"] == "Infinity"  # JS's parseFloat reads it
    valid = [h for h, _ in t.heads].index("valid")
    assert [r[valid][1].get("data-v") for r in t.rows] == ["1", None, "0", None, None]
    script = t.scripts[-1]
    assert "sortBy" in script and "parseFloat" in script and "a.k===null?1:-1" in script
    # the inline script is valid JavaScript (node checks it when it is installed)
    node = shutil.which("node")
    if node:
        subprocess.run([node, "--check", "-"], input=script, text=True, check=True, capture_output=True)


def test_chart_marks_beyond_the_axis_and_empty_batch():
    page, _ = _page()
    svg = page[page.index("<svg"): page.index("</svg>")]
    assert svg.count('class="dot"') + svg.count('class="dot over"') == 2  # good + nasty isometric
    assert svg.count('class="sq over"') == 1 and svg.count('class="dot over"') == 1  # 3.3e7 and inf: at the end
    assert svg.count("<rect") == 3 + 1  # three fidelity bars (good, nasty, old) + one area square
    assert 'fill="#2e8b57"' in svg and 'fill="#e07b00"' in svg and 'fill="#9a9a9a"' in svg
    assert '<details open class="chart">' in page
    many = [dict(_rows()[0], input=f"m{i}.obj", run=f"m{i}") for i in range(report_html.CHART_OPEN_MAX + 1)]
    assert '<details class="chart">' in _page(many)[0]  # folded: the table stays near the top
    empty = report.render_report([], [], {}, {})
    assert "<table" in empty and "<svg" not in empty
    prep = report.render_report([dict(_rows()[0], metrics={"input.faces": 12})], ["input.faces"], {}, {"ok": 1})
    assert "<svg" not in prep and "<th" in prep  # nothing to plot: no chart


def test_find_renders(tmp_path):
    run = tmp_path / "run"
    (run / "sub").mkdir(parents=True)
    for name in ("render_labels.png", "sub/render_labels.png", "sub/render_polycube_x.png", "render.png"):
        (run / name).write_bytes(b"png")
    assert report.find_renders(run) == {"labels": "render_labels.png", "polycube": "sub/render_polycube_x.png"}
    assert report.find_renders(tmp_path / "missing") == {"labels": None, "polycube": None}
    assert report_html.source_key({"metrics": {"a.valid": True, "b.valid": False}}, "valid") == "b.valid"


# ---------------------------------------------------------------------------------------
# In a real browser


TINY_PIPELINE = textwrap.dedent("""\
    name: tiny
    stages:
      - type: load
      - type: clean
      - type: graphcut
      - type: boundaries
      - type: charts
      - type: polycube
      - type: render
        width: 180
        height: 180
    """)

#: Lays the page out, waits for the (lazy) thumbnails, sorts by input and fidelity both ways (clicks).
PROBE = """
function loaded(){return [].every.call(document.images, function(i){return i.complete;});}
return new Promise(function(done){var t0=Date.now();
  (function wait(){ if(loaded()||Date.now()-t0>4000) done(); else setTimeout(wait, 50); })();
}).then(function(){
var de=document.documentElement, th=[].slice.call(document.querySelectorAll('table.runs thead th'));
var shown=th.filter(function(h){return h.offsetWidth>0;});
function order(){return [].map.call(document.querySelectorAll('table.runs tbody tr'),
  function(tr){return tr.cells[2].getAttribute('data-v');});}
function head(t){return th.filter(function(h){return h.textContent===t;})[0];}
var fid=head('fidelity'), name=head('input');
var out={client:de.clientWidth, scroll:de.scrollWidth,
  shown:shown.map(function(h){var r=h.getBoundingClientRect();return [h.textContent, r.left, r.right];}),
  images:[].map.call(document.images, function(i){return [i.getAttribute('src'), i.complete && i.naturalWidth];}),
  svg:document.querySelectorAll('svg.chart').length};
name.click(); out.names_up=order(); name.click(); out.names_down=order();
fid.click(); out.up=order(); fid.click(); out.down=order(); out.aria=fid.getAttribute('aria-sort');
return out;
});
"""


@pytest.fixture(scope="module")
def tiny_batch(tmp_path_factory):
    """A real batch: two tiny generated meshes (one with a name to escape) and a broken file, in one
    worker (on 2 busy cores one worker's single start-up beats two: 13 s against 22 s)."""
    if browser.find_chromium() is None:
        pytest.skip("no chromium / chromium-browser binary found (Debian/Ubuntu: apt-get install chromium)")
    from relupipe.mesh.generators import lblock, stepblock
    from relupipe.mesh.io import write_mesh

    root = tmp_path_factory.mktemp("report_batch")
    src = root / "in"
    src.mkdir()
    write_mesh(lblock(n=2), src / "lblock.obj")
    write_mesh(stepblock(n=1), src / "step <&'\">.obj")
    (src / "broken.obj").write_text("not a mesh\n")
    (root / "p.yaml").write_text(TINY_PIPELINE)
    out = root / "out"
    proc = subprocess.run([sys.executable, "-m", "relupipe.cli", "batch", str(src), "-p", str(root / "p.yaml"),
                           "-o", str(out), "-j", "1", "-q", "--preload", "numpy,trimesh"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 1, proc.stderr  # the broken file fails, the rest succeed
    return out


def test_report_in_headless_chromium(tiny_batch, tmp_path):
    page = tiny_batch / "report.html"
    got = browser.evaluate(page, PROBE, 1400, 900)
    # the columns a user decides on first are all on screen at 1,400 px, with no sideways scrolling
    assert got["scroll"] <= got["client"], got
    assert [h for h, _, _ in got["shown"]] == PRIMARY_HEADERS
    assert all(0 <= left and right <= got["client"] for _, left, right in got["shown"]), got["shown"]
    # both renders of both meshes load from the run folders (names with < & ' " included)
    assert len(got["images"]) == 4 and all(w > 0 for _, w in got["images"]), got["images"]
    assert got["svg"] == 1
    # sorting: numerically, both ways, the failed row kept, last either way
    assert got["names_up"] == ["broken.obj", "lblock.obj", "step <&'\">.obj"] == got["names_down"][::-1]
    assert got["up"][-1] == got["down"][-1] == "broken.obj" and got["aria"] == "descending"
    assert sorted(got["up"][:2]) == ["lblock.obj", "step <&'\">.obj"]

    png = browser.screenshot(page, tmp_path / "report.png", 1400, 900)
    from PIL import Image, ImageStat

    with Image.open(png) as im:
        assert im.size == (1400, 900)
        rgb = im.convert("RGB")
        assert ImageStat.Stat(rgb.convert("L")).stddev[0] > 10  # not blank
        colours = rgb.getcolors(maxcolors=1 << 20)
        assert len(colours) > 200  # text, chart and shaded thumbnails, not a flat page
        counts = {c: n for n, c in colours}
        assert counts.get((46, 139, 87), 0) > 500  # the chart's green bars (valid, fidelity 1)
