"""Screenshot a batch's ``report.html`` in headless Chromium, to look at it as a user's browser shows it.

    python benchmarks/screenshot_report.py RUNS/report.html [-o report.png] [--width 1400]
        [--height 900] [--all-columns] [--full]

Prints one table line per picture: the PNG, its size, its pixel spread (a blank page is 0) and,
from the laid-out page, whether the table fits the window's width (the columns a user decides
on first must be visible without scrolling) and the rightmost visible header. ``--all-columns``
opens the page with the "all columns" box ticked (``report.html#all-columns``); ``--full``
also takes a picture as tall as the whole page. Needs a ``chromium`` / ``chromium-browser``
binary (or ``$CHROMIUM``); says so and exits 2 when there is none.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relupipe.batch import browser  # noqa: E402

#: Measures the laid-out page (run at its end by ``browser.evaluate``).
PROBE = """var th=[].slice.call(document.querySelectorAll('table.runs thead th')).filter(function(h){return h.offsetWidth>0;});
var de=document.documentElement;
return {client:de.clientWidth, scroll:de.scrollWidth, height:de.scrollHeight,
  headers:th.map(function(h){return [h.textContent, Math.round(h.getBoundingClientRect().right)];}),
  last:th.length?th[th.length-1].textContent:null};"""


def pixel_spread(png: Path) -> tuple[tuple[int, int], float]:
    from PIL import Image, ImageStat

    with Image.open(png) as im:
        stat = ImageStat.Stat(im.convert("L"))
        return im.size, float(stat.stddev[0])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", type=Path, help="report.html of a batch")
    ap.add_argument("-o", "--out", type=Path, help="PNG to write (default: report.png beside the report)")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--all-columns", action="store_true", help="tick the 'all columns' box first")
    ap.add_argument("--full", action="store_true", help="also a picture of the whole page's height (*_full.png)")
    args = ap.parse_args(argv)
    if browser.find_chromium() is None:
        print("no chromium / chromium-browser binary found (set $CHROMIUM, or apt-get install chromium)",
              file=sys.stderr)
        return 2
    page = args.report.resolve()
    if not page.is_file():
        print(f"{page}: no such file", file=sys.stderr)
        return 2
    png = (args.out or page.with_name("report.png")).resolve()
    fragment = "all-columns" if args.all_columns else ""
    info = browser.evaluate(page, PROBE, args.width, args.height, fragment=fragment)
    shots = [(png, args.height)]
    if args.full:
        shots.append((png.with_name(png.stem + "_full.png"), max(args.height, int(info.get("height", 0)) + 20)))
    print(f"{'png':<60} {'size':>10} {'spread':>7} {'fits width':>10}  rightmost header")
    for path, h in shots:
        browser.screenshot(page, path, args.width, h, fragment=fragment)
        size, spread = pixel_spread(path)
        fits = info.get("scroll", 0) <= info.get("client", 0)
        print(f"{str(path):<60} {size[0]:>4}x{size[1]:<5} {spread:>7.1f} {'yes' if fits else 'no':>10}  "
              f"{info.get('last')!r} at {dict(info.get('headers', [])).get(info.get('last'), '?')} px "
              f"of {info.get('client')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
