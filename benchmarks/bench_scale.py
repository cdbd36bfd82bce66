"""How the default pipeline scales with the mesh: seconds per stage and peak memory on icospheres.

    python benchmarks/bench_scale.py [--subdivisions 5 6 7] [--pipeline pipelines/polycube.yaml]
        [--timeout 1500] [--set STAGE.OPTION=V ...] [--json out.json]

Each size is a trimesh icosphere (5: 20,480 faces, 6: 81,920, 7: 327,680 faces; issue 19 asks
the 327k one to finish in 5 min on 2 cores under 6 GB), written as PLY into a temporary folder
and run as a fresh ``relupipe run PIPELINE -i ICO --timeout T`` subprocess. A row per size:
each top-level stage's ``timing_s`` from metrics.json, best_of's (``surface``) split into its
candidates' stages summed by stage (a stage shared by two candidates counted once), the run's
wall seconds, its CPU seconds (user + system, the run's processes together) and its peak
resident memory (the largest of its processes, from ``wait4``). On a shared machine the wall
seconds follow the load (the 1-minute load average is printed with each row); the CPU seconds
much less. The last line is the exponent of each column between consecutive sizes (seconds
proportional to faces^k: 1 is linear).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_size(subdivisions: int, pipeline: Path, timeout: float, sets: list[str], tmp: Path) -> dict:
    import trimesh

    ico = tmp / f"ico{subdivisions}.ply"
    if not ico.exists():
        trimesh.creation.icosphere(subdivisions=subdivisions).export(ico)
    out = tmp / f"out{subdivisions}"
    cmd = [sys.executable, "-m", "relupipe.cli", "run", str(pipeline), "-i", str(ico), "--out", str(out),
           "--timeout", str(timeout), "-q"] + [a for s in sets for a in ("--set", s)]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read()
    proc.returncode = os.waitstatus_to_exitcode(status)
    row = {"subdivisions": subdivisions, "faces": 20 * 4 ** subdivisions, "rc": proc.returncode,
           "wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime, "peak_rss_gb": usage.ru_maxrss / 2**20,
           "load": os.getloadavg()[0], "stages": {}}
    metrics = out / ico.stem / "metrics.json"
    if proc.returncode != 0 or not metrics.exists():
        row["error"] = err.strip().splitlines()[-1] if err.strip() else f"exit {proc.returncode}"
        return row
    m = json.loads(metrics.read_text())
    for name, sec in m["timing_s"].items():
        if name == "total":
            continue
        if name == "surface" and "surface" in m:  # best_of: its candidates' stages
            for cand in m["surface"]["candidates"]:
                shared = cand.get("shared", {}).get("stages", 0)
                for i, (stage, s) in enumerate(cand["timing_s"].items()):
                    if i < shared:
                        continue  # ran once, in the candidate it shares with
                    key = f"surface.{stage}"
                    row["stages"][key] = row["stages"].get(key, 0.0) + s
            continue
        row["stages"][name] = row["stages"].get(name, 0.0) + sec
    row["run_s"] = m["timing_s"]["total"]
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subdivisions", type=int, nargs="+", default=[5, 6, 7])
    ap.add_argument("--pipeline", type=Path, default=ROOT / "pipelines" / "polycube.yaml")
    ap.add_argument("--timeout", type=float, default=1500.0)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for s in sorted(args.subdivisions):
            row = run_size(s, args.pipeline.resolve(), args.timeout, args.sets, Path(tmp))
            rows.append(row)
            print(f"# ico{s}: {row['faces']} faces, exit {row['rc']}, wall {row['wall_s']:.1f} s, "
                  f"load {row['load']:.1f}" + (f", {row['error']}" if "error" in row else ""), file=sys.stderr)
    stages = list(dict.fromkeys(k for r in rows for k in r["stages"]))
    cols = stages + ["wall_s", "cpu_s", "peak_rss_gb"]
    print("| stage | " + " | ".join(f"{r['faces']:,} faces" for r in rows)
          + (" | exponent |" if len(rows) > 1 else " |"))
    print("|---" * (len(rows) + 1 + (len(rows) > 1)) + "|")

    def value(r, c):
        return r["stages"].get(c) if c in r["stages"] else r.get(c) if c in cols[-3:] else None

    for c in cols:
        vals = [value(r, c) for r in rows]
        cells = ["—" if v is None else f"{v:.2f}" if c == "peak_rss_gb" else f"{v:.1f}" for v in vals]
        exps = []
        for (ra, a), (rb, b) in zip(zip(rows, vals), zip(rows[1:], vals[1:])):
            ok = a and b and a > 0.5 and b > 0  # below half a second the ratio is noise
            exps.append(f"{math.log(b / a) / math.log(rb['faces'] / ra['faces']):.2f}" if ok else "—")
        print(f"| {c} | " + " | ".join(cells) + (f" | {' / '.join(exps)} |" if len(rows) > 1 else " |"))
    print("| load (1 min) | " + " | ".join(f"{r['load']:.1f}" for r in rows) + (" | |" if len(rows) > 1 else " |"))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if all(r["rc"] == 0 for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
