"""A headless Chromium for looking at ``report.html`` as a browser lays it out (optional).

Chromium is not a dependency: :func:`find_chromium` returns None when no ``chromium``,
``chromium-browser``, ``google-chrome`` or ``$CHROMIUM`` binary is found, and callers (the
report's browser test, ``benchmarks/screenshot_report.py``) say so and stop. Each call gets a
throw-away profile folder, so it neither reads nor writes the user's Chromium profile and
two calls never share one. ``--no-sandbox`` is added only when running as root, where
Chromium refuses to start without it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from relupipe.errors import RelupipeError

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: Wait for the page to settle: virtual time runs 5 s of timers but stands still while files are
#: still loading (the lazy thumbnails), and every compositor stage runs before the picture is
#: taken (without it a virtual-time screenshot of a wide page stops drawing part-way down).
SETTLE = ("--virtual-time-budget=5000", "--run-all-compositor-stages-before-draw")


def find_chromium() -> str | None:
    """The Chromium binary to use: ``$CHROMIUM`` when set, else the first of ``CANDIDATES`` on PATH."""
    env = os.environ.get("CHROMIUM")
    if env:
        return shutil.which(env) or (env if Path(env).is_file() else None)
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    return None


def _run(binary: str | None, args: list[str], url: str, timeout: float) -> subprocess.CompletedProcess:
    binary = binary or find_chromium()
    if binary is None:
        raise RelupipeError("no Chromium found (chromium, chromium-browser, google-chrome or $CHROMIUM); "
                            "on Debian/Ubuntu: apt-get install chromium")
    with tempfile.TemporaryDirectory(prefix="relupipe-chromium-") as profile:
        cmd = [binary, "--headless", "--disable-gpu", "--no-first-run", "--no-default-browser-check",
               "--disable-extensions", "--disable-background-networking", f"--user-data-dir={profile}",
               *(["--no-sandbox"] if hasattr(os, "geteuid") and os.geteuid() == 0 else []), *args, url]
        try:
            return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            raise RelupipeError(f"Chromium did not finish within {timeout:g} s on {url}") from None


def file_url(path: str | os.PathLike, fragment: str = "") -> str:
    url = Path(path).resolve().as_uri()
    return url + (f"#{fragment}" if fragment else "")


def screenshot(page: str | os.PathLike, png: str | os.PathLike, width: int = 1400, height: int = 900, *,
               fragment: str = "", binary: str | None = None, timeout: float = 60.0) -> Path:
    """A PNG of the top ``width`` x ``height`` pixels of a local HTML page, as a window that size shows it."""
    png = Path(png).resolve()
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    proc = _run(binary, [f"--window-size={width},{height}", f"--screenshot={png}", *SETTLE],
                file_url(page, fragment), timeout)
    if not png.is_file() or png.stat().st_size == 0:
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        raise RelupipeError(f"Chromium wrote no screenshot of {page} (exit {proc.returncode}): {' | '.join(tail)}")
    return png


def dump_dom(page: str | os.PathLike, width: int = 1400, height: int = 900, *, fragment: str = "",
             binary: str | None = None, timeout: float = 60.0) -> str:
    """The page's DOM as HTML after its scripts ran, laid out in a ``width`` x ``height`` window."""
    proc = _run(binary, [f"--window-size={width},{height}", "--dump-dom", *SETTLE],
                file_url(page, fragment), timeout)
    if proc.returncode != 0 or not proc.stdout.strip():
        tail = (proc.stderr or "").strip().splitlines()[-3:]
        raise RelupipeError(f"Chromium could not load {page} (exit {proc.returncode}): {' | '.join(tail)}")
    return proc.stdout


_PROBE = ("<script>window.addEventListener('load',function(){"
          "function put(out){var pre=document.createElement('pre');pre.id='relupipe-probe';"
          "pre.textContent=JSON.stringify(out);document.body.appendChild(pre);}"
          "try{Promise.resolve((function(){%s})()).then(function(v){put({value:v});},"
          "function(e){put({error:String(e)});});}catch(e){put({error:String(e)});}});</script>")


def evaluate(page: str | os.PathLike, body: str, width: int = 1400, height: int = 900, *, fragment: str = "",
             binary: str | None = None, timeout: float = 60.0):
    """Run the JavaScript function body ``body`` once a local page laid out in a ``width`` x
    ``height`` window has loaded, and return its JSON result (it may return a Promise, resolved
    within the 5 s of virtual time). The page is copied beside itself
    (a hidden ``.NAME.probe.html``, removed afterwards) with the script appended, so its relative
    links resolve as the page's own."""
    import html
    import json
    import re

    page = Path(page).resolve()
    text = page.read_text(encoding="utf-8")
    probe = page.with_name(f".{page.stem}.probe.html")
    tail = text.rfind("</body>")
    script = _PROBE % body
    probe.write_text(text[:tail] + script + text[tail:] if tail >= 0 else text + script, encoding="utf-8")
    try:
        dom = dump_dom(probe, width, height, fragment=fragment, binary=binary, timeout=timeout)
    finally:
        probe.unlink(missing_ok=True)
    found = re.search(r'<pre id="relupipe-probe">(.*?)</pre>', dom, re.S)
    if not found:
        raise RelupipeError(f"the probe script did not run in {page}")
    out = json.loads(html.unescape(found.group(1)))
    if "error" in out:
        raise RelupipeError(f"the probe script failed in {page}: {out['error']}")
    return out["value"]
