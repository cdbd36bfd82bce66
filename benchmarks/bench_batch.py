"""Batch throughput: meshes per minute with 1 and 2 local workers and with Ray on 2 CPUs.

Copies the mesh folder (default ``../shared/meshes``) into a temporary folder first (nothing
is written into the shared folder), then runs ``relupipe.batch.run_batch`` over the copy once
per configuration, each into its own output folder, and prints a table.

    python benchmarks/bench_batch.py [--pipeline pipelines/polycube.yaml | prep] [--meshes DIR]
        [--configs local1 local2 ray2] [--pattern GLOB] [--timeout S] [--set STAGE.OPTION=V]
        [--json results.json]

Wall time counts everything a user waits for inside the batch: worker start-up and
``--preload`` imports, every mesh, summaries. Ray's own start-up (``ray.init``) is timed
apart, in the ``startup s`` column, since a cluster would already be running. The last column
is the rate between the first and the last mesh to finish (worker start-up excluded), the
steady-state throughput of a long batch.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from relupipe.batch import DEFAULT_PRELOAD, run_batch, supported_extensions  # noqa: E402

PREP = "name: prep\nstages:\n  - type: load\n  - type: clean\n  - type: export\n"

CONFIGS = {"local1": ("local", 1), "local2": ("local", 2), "ray2": ("ray", 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pipeline", default=str(ROOT / "pipelines" / "polycube.yaml"),
                    help="pipeline YAML; 'prep' = load -> clean -> export only (measures the batch's own cost)")
    ap.add_argument("--meshes", default=str(ROOT.parent / "shared" / "meshes"))
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--pattern", default=None, help="only meshes matching this glob")
    ap.add_argument("--timeout", type=float, default=None, help="per-mesh time limit (s)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="STAGE.OPTION=VALUE",
                    help="stage option override, as relupipe batch --set (repeatable)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder and print it")
    ap.add_argument("--json", default=None, help="also write the table as JSON here")
    args = ap.parse_args(argv)

    from relupipe.pipeline import parse_assignment

    sets = [parse_assignment(v, "--set") for v in args.sets]
    src = Path(args.meshes)
    if not src.is_dir():
        print(f"no mesh folder at {src}", file=sys.stderr)
        return 1
    tmp = Path(tempfile.mkdtemp(prefix="relupipe-bench-batch-"))
    results = []
    try:
        inp = tmp / "meshes"
        inp.mkdir()
        if args.pipeline == "prep":
            args.pipeline = str(tmp / "prep.yaml")
            Path(args.pipeline).write_text(PREP)
        exts = set(supported_extensions())
        for p in sorted(src.iterdir()):
            if p.is_file() and p.suffix.lower() in exts:
                shutil.copy(p, inp / p.name)
        for cfg in args.configs:
            engine, workers = CONFIGS[cfg]
            startup = 0.0
            if engine == "ray":
                import ray

                t0 = time.perf_counter()
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                         logging_level=logging.ERROR, object_store_memory=200 * 1024 ** 2)
                startup = time.perf_counter() - t0
            try:
                t0 = time.perf_counter()
                res = run_batch(inp, args.pipeline, tmp / f"out_{cfg}", workers=workers, engine=engine,
                                timeout=args.timeout, pattern=args.pattern, progress=False, sets=sets,
                                preload=DEFAULT_PRELOAD)
                wall = time.perf_counter() - t0
            finally:
                if engine == "ray":
                    ray.shutdown()
            n = len(res.rows)
            ends = sorted(r["finished_at"] for r in res.rows if r.get("finished_at"))
            steady = 60.0 * (len(ends) - 1) / (ends[-1] - ends[0]) if len(ends) > 2 and ends[-1] > ends[0] else 0.0
            busy = sum(float(r["seconds"] or 0) for r in res.rows)
            results.append({"config": cfg, "engine": engine, "workers": workers, "meshes": n,
                            "ok": res.counts["ok"], "failed": res.counts["failed"], "wall_s": round(wall, 2),
                            "startup_s": round(startup, 2), "mesh_s_sum": round(busy, 2),
                            "meshes_per_min": round(60.0 * n / wall, 1), "steady_per_min": round(steady, 1)})
            print(f"{cfg}: {n} meshes in {wall:.1f} s", file=sys.stderr)
            for r in res.rows:
                if r["status"] != "ok":
                    print(f"  {cfg}: {r['input']}: {r['status']}: {r['error']}", file=sys.stderr)
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)

    shown = "prep (load, clean, export)" if args.pipeline.endswith("prep.yaml") else os.path.relpath(args.pipeline, ROOT)
    print(f"\npipeline: {shown}   meshes: {src}   cores: {os.cpu_count()}\n")
    head = ["config", "meshes", "ok", "failed", "wall s", "startup s", "sum of mesh s", "meshes/min",
            "first->last meshes/min"]
    keys = ["config", "meshes", "ok", "failed", "wall_s", "startup_s", "mesh_s_sum", "meshes_per_min",
            "steady_per_min"]
    widths = [max(len(h), *(len(str(r[k])) for r in results)) for h, k in zip(head, keys)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(head, widths)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in results:
        print("| " + " | ".join(str(r[k]).ljust(w) for k, w in zip(keys, widths)) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
