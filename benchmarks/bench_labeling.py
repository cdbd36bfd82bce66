"""Polycube labelings side by side: field pipelines vs the graph-cut baseline.

Runs each pipeline (default ``pipelines/polycube.yaml``, ``pipelines/graphcut.yaml`` and
``pipelines/graphcut_repair.yaml``) over every mesh of a folder (default
``../shared/meshes``) with the ``relupipe run`` CLI, one subprocess per run, and prints per
mesh and pipeline: valid, fidelity (area-weighted n . axis), charts, planarity (mean RMS per
boundary over the bbox diagonal; ``plan>=4``: the same mean over the boundaries of at least
4 points, since one of 2 or 3 points is planar whatever the labeling), area distortion of
the polycube map over its non-degenerate triangles with the number of collapsed ones
(``dist/deg``), seconds (total of the run's stages, renders excluded) and the run's CPU
seconds (renders included). Then, per pipeline with a ``straighten`` stage, what it changed
(the labels-only cut against the field's), and each pipeline against ``graphcut_repair``.

Metrics come from each run's ``metrics.json`` (the ``charts`` stage's numbers when the
pipeline has one); when a pipeline has no charts stage, they are computed here from the
run's ``surface.ply`` + ``labels.txt`` with ``relupipe.polycube.charts.labeling_metrics`` (marked
``*``: face-labeling planarity, along mesh edges).

    python benchmarks/bench_labeling.py [--meshes DIR] [--pipelines a.yaml b.yaml] [--out DIR]
        [--timeout 300] [--only NAME_SUBSTRING] [--json results.json]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MESH_EXT = {".obj", ".off", ".stl", ".ply", ".mesh", ".vtk", ".vtu"}


def _find(metrics: dict, *paths, default=None):
    for path in paths:
        cur = metrics
        ok = True
        for key in path.split("."):
            if isinstance(cur, dict) and key in cur:
                cur = cur[key]
            else:
                ok = False
                break
        if ok and cur is not None:
            return cur
    return default


def _chosen(metrics: dict) -> str | None:
    """'k: stages [set]' of the candidate a best_of stage kept, if the run has one."""
    for value in metrics.values():
        if isinstance(value, dict) and "chosen" in value and "candidates" in value:
            cand = value["candidates"][value["chosen"] - 1]
            extra = f" {cand['set']}" if cand.get("set") else ""
            return f"{value['chosen']}: {'+'.join(cand.get('stages', []))}{extra}"
    return None


def summarize(run_dir: Path) -> dict:
    """valid, fidelity, charts, planarity, distortion, seconds of one finished run."""
    m = json.loads((run_dir / "metrics.json").read_text())
    timing = m.get("timing_s", {})
    seconds = sum(v for k, v in timing.items() if k != "total" and not k.startswith("render"))
    row = {
        "valid": _find(m, "charts.valid", "metrics.valid", "valid"),
        "fidelity": _find(m, "charts.fidelity", "metrics.fidelity", "fidelity"),
        "charts": _find(m, "charts.n_charts", "metrics.n_charts", "n_charts"),
        "planarity": _find(m, "charts.planarity_rms_mean", "metrics.planarity_rms_mean", "planarity_rms_mean"),
        "planarity_nontrivial": _find(m, "charts.planarity_rms_mean_nontrivial"),
        # area distortion over the non-degenerate triangles, and how many collapsed (their
        # distortion is unbounded and would hide the rest)
        "distortion": _find(m, "polycube.nondegenerate_distortion.area", "polycube.area_distortion",
                            "polycube.distortion.area"),
        "degenerate": _find(m, "polycube.degenerate"),
        "seconds": seconds,
        "computed_here": False,
        "chosen": _chosen(m),
        "straighten": m.get("straighten"),
        "map": m.get("map"),
    }
    if row["valid"] is None and (run_dir / "labels.txt").exists() and (run_dir / "surface.ply").exists():
        import numpy as np

        from relupipe.polycube.charts import labeling_metrics
        from relupipe.mesh.io import read_mesh

        mesh = read_mesh(run_dir / "surface.ply")
        labels = np.loadtxt(run_dir / "labels.txt", dtype=np.int64).reshape(-1)
        lm = labeling_metrics(mesh, labels)
        row.update(valid=lm["valid"], fidelity=lm["fidelity"], charts=lm["n_charts"],
                   planarity=lm["planarity_rms_mean"], planarity_nontrivial=lm["planarity_rms_mean_nontrivial"],
                   computed_here=True)
    return row


#: Per-pipeline --set overrides the benchmark applies (none: every pipeline runs on its defaults).
OVERRIDES: dict[str, list[str]] = {}


def run_one(pipeline: Path, mesh: Path, out: Path, timeout: float) -> tuple[dict | None, str]:
    cmd = [sys.executable, "-m", "relupipe.cli", "run", str(pipeline), "--input", str(mesh),
           "--out", str(out), "--quiet"]
    for item in OVERRIDES.get(pipeline.stem, []):
        cmd += ["--set", item]
    t0 = time.perf_counter()
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, f"timeout after {timeout:.0f} s"
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    run_dir = out / mesh.stem
    if proc.returncode != 0 or not (run_dir / "metrics.json").exists():
        msg = (proc.stderr or proc.stdout).strip().splitlines()
        return None, msg[-1] if msg else f"exit {proc.returncode}"
    row = summarize(run_dir)
    row["wall"] = wall
    # the whole run's CPU seconds (renders included): on a loaded machine the fair figure
    row["cpu"] = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    return row, ""


def fmt(row: dict | None, err: str) -> str:
    if row is None:
        return f"FAILED: {err[:60]}"
    def f(x, spec):
        return format(x, spec) if isinstance(x, (int, float)) and not isinstance(x, bool) else "-"
    star = "*" if row.get("computed_here") else " "
    valid = "yes" if row["valid"] else ("no" if row["valid"] is not None else "-")
    dist = f(row['distortion'], '.3f') + (f"/{row['degenerate']}" if row.get("degenerate") else "")
    return (f"{valid:>3} {f(row['fidelity'], '.3f'):>6} {f(row['charts'], 'd'):>4} "
            f"{f(row['planarity'], '.2e'):>9}{star} {f(row.get('planarity_nontrivial'), '.2e'):>9} {dist:>10} "
            f"{f(row['seconds'], '.1f'):>5} {f(row.get('cpu'), '.1f'):>5}")


def field_report(results: dict, names: list[str], baseline: str = "graphcut_repair") -> None:
    """What straighten (the field's cut) changed per mesh, and each pipeline against the baseline:
    boundary planarity over the boundaries of >= 4 points, fidelity."""
    for pipe in names:
        rows = [(mesh, r[pipe]) for mesh, r in results.items()
                if r[pipe].get("straighten") or (r[pipe].get("map") or {}).get("candidates")]
        if not rows:
            continue
        print(f"{pipe}: straighten, the labels-only cut -> the field's (planarity over the diagonal, fidelity)")
        for mesh, r in rows:
            s = r.get("straighten")
            if not s:  # best_of 'map' kept the labeling as it was: the straightened one's polycube folded
                first = r["map"]["candidates"][0].get("score", {})
                print(f"  {mesh[:30]:30s} not kept: the straightened labeling (planarity "
                      f"{first.get('charts.planarity_rms_mean', float('nan')):.2e}) gave no embedding")
                continue
            if "planarity_after" in s:
                print(f"  {mesh[:30]:30s} planarity {s['planarity_before']:.2e} -> {s['planarity_after']:.2e} "
                      f"({s['planarity_after'] / max(s['planarity_before'], 1e-300):.2f}x), fidelity "
                      f"{s['fidelity_before']:.4f} -> {s['fidelity_after']:.4f}, {s.get('straightened', 0)} boundaries")
            else:
                print(f"  {mesh[:30]:30s} unchanged ({s.get('reason') or 'no boundary gained enough'})")
    if baseline not in names:
        return
    for pipe in names:
        if pipe == baseline:
            continue
        print(f"{pipe} against {baseline}: plan>=4 ratio, fidelity difference")
        for mesh, r in results.items():
            a, b = r[pipe], r[baseline]
            if "error" in a or "error" in b or a.get("planarity_nontrivial") is None or b.get("planarity_nontrivial") is None:
                continue
            pa, pb = a["planarity_nontrivial"], b["planarity_nontrivial"]
            ratio = f"{pa / pb:.2f}x" if pb > 1e-12 else ("both planar" if pa <= 1e-12 else f"{pa:.1e} vs planar")
            print(f"  {mesh[:30]:30s} {ratio}, {a['fidelity'] - b['fidelity']:+.4f}, "
                  f"valid {bool(a['valid'])}/{bool(b['valid'])}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "meshes")
    ap.add_argument("--pipelines", nargs="*", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "out")
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--only", default=None, help="run only meshes whose name contains this")
    ap.add_argument("--json", type=Path, default=None, help="also write all rows here")
    args = ap.parse_args(argv)

    pipelines = args.pipelines or [p for p in (ROOT / "pipelines" / "polycube.yaml", ROOT / "pipelines" / "graphcut.yaml",
                                               ROOT / "pipelines" / "graphcut_repair.yaml") if p.exists()]
    meshes = sorted(p for p in args.meshes.iterdir() if p.suffix.lower() in MESH_EXT)
    if args.only:
        meshes = [p for p in meshes if args.only in p.name]
    names = [p.stem for p in pipelines]
    head = "valid   fid  cha  planarity   plan>=4   dist/deg     s   cpu"
    print(f"{'mesh':30s} " + " | ".join(f"{n:^60s}" for n in names))
    print(f"{'':30s} " + " | ".join(f"{head:60s}" for _ in names))
    results: dict = {}
    for mesh in meshes:
        cells = []
        for pipe in pipelines:
            row, err = run_one(pipe, mesh, args.out / pipe.stem, args.timeout)
            results.setdefault(mesh.name, {})[pipe.stem] = row if row is not None else {"error": err}
            cells.append(f"{fmt(row, err):60s}")
        print(f"{mesh.name[:30]:30s} " + " | ".join(cells), flush=True)
    for pipe in names:
        rows = [r[pipe] for r in results.values() if "error" not in r[pipe]]
        n_valid = sum(bool(r["valid"]) for r in rows)
        print(f"{pipe}: valid on {n_valid} of {len(results)}")
        chosen: dict[str, list[str]] = {}
        for mesh, r in results.items():
            if r[pipe].get("chosen"):
                chosen.setdefault(r[pipe]["chosen"], []).append(Path(mesh).stem)
        for what, which in sorted(chosen.items()):
            print(f"  best_of kept {what} on {len(which)}: {', '.join(which)}")
    field_report(results, names)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
