"""The polycube map before and after: the plain deformation against the embedding construction.

For every mesh of a folder (default ``../shared/meshes``), takes the cut mesh of a run of
``pipelines/polycube.yaml`` (``--runs DIR``: ``DIR/<mesh>/cut.ply``; a mesh without one is run
first with ``relupipe run ... --out DIR --set polycube.method=deform``, so that its cut.ply is
the polycube stage's input, not a cut the embedding refined), then builds its polycube twice:

* **before**: ``polycube_deform`` alone (the stage's ``method: deform``);
* **after**: the ``polycube`` stage as configured by default (``method: embed``: the deformation
  when it is an embedding, else the map onto the LP target, whichever measures better);

and prints per mesh: faces, flipped, collapsed, self-intersecting pairs, area / angle /
isometric distortion over all faces (``relupipe.polycube.quality``: collapsed and flipped faces
counted at the cap, never dropped), seconds of the polycube construction (quality measures
excluded; on a loaded machine the process's CPU seconds beside them, which for
"after" include the stage's own measures), whether a target exists (``LP``) and which map was kept.

    python benchmarks/bench_polycube.py [--meshes DIR] [--runs DIR] [--only SUBSTRING] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
MESH_EXT = {".obj", ".off", ".stl", ".ply", ".mesh", ".vtk", ".vtu"}


def cut_of(mesh_path: Path, runs: Path, timeout: float) -> Path | None:
    cut = runs / mesh_path.stem / "cut.ply"
    if not cut.exists():
        cmd = [sys.executable, "-m", "relupipe.cli", "run", str(ROOT / "pipelines" / "polycube.yaml"),
               "--input", str(mesh_path), "--out", str(runs), "-q",
               # the deformation alone: the polycube stage then leaves cut.ply as it found it
               # (the embedding may split chords and rewrite it), so the cached cut is exactly
               # what the polycube stage of the default pipeline reads
               "--set", "polycube.method=deform"]
        try:
            subprocess.run(cmd, cwd=ROOT, timeout=timeout, capture_output=True)
        except subprocess.TimeoutExpired:
            return None
    return cut if cut.exists() else None


def measure(cut_path: Path) -> dict:
    import numpy as np

    from relupipe.polycube.deform import polycube_deform
    from relupipe_builtins.stages.polycube import Polycube
    from relupipe.polycube.charts import face_charts
    from relupipe.mesh.io import read_mesh
    from relupipe.polycube.quality import polycube_quality
    from relupipe.state import State

    cut = read_mesh(cut_path)
    labels = np.asarray(cut.face_attributes["label"], np.int64)
    charts = face_charts(cut, labels)[0]
    t, c = time.perf_counter(), time.process_time()
    V, _ = polycube_deform(cut, labels, charts)
    before = polycube_quality(cut.vertices, V, cut.faces, labels)
    before["seconds"] = time.perf_counter() - t
    before["cpu_seconds"] = time.process_time() - c
    import tempfile

    state = State(out_dir=Path(tempfile.mkdtemp(prefix="bench_polycube_")))
    state.cut_mesh = cut
    t, c = time.perf_counter(), time.process_time()
    Polycube(Polycube.Config(filename="")).run(state)
    after = dict(state.metrics["polycube"])
    after["seconds"] = after.get("solve_s", time.perf_counter() - t)
    after["cpu_seconds"] = time.process_time() - c  # the whole stage, its measures included
    return {"faces": cut.n_faces, "before": before, "after": after}


def fmt(q: dict) -> str:
    def d(x):
        return f"{x:9.4f}" if x < 1e3 else f"{x:9.2e}"
    return (f"{q['flipped']:5d} {q['collapsed']:4d} {q.get('self_intersections', -1):6d} "
            f"{d(q['area_distortion'])} {d(q['angle_distortion'])} {d(q['isometric_distortion'])} {q['seconds']:6.1f} "
            f"{q['cpu_seconds']:6.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "meshes")
    ap.add_argument("--runs", type=Path, default=Path("/tmp/bench_polycube_runs"))
    ap.add_argument("--only", default="")
    ap.add_argument("--timeout", type=float, default=600)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    meshes = sorted(p for p in args.meshes.iterdir() if p.suffix.lower() in MESH_EXT and args.only in p.name)
    head = "flip coll  cross      area     angle       iso      s    cpu"
    print(f"{'mesh':32s} {'faces':>6s} | before: {head} | after: {head} | LP   kept")
    results = {}
    for p in meshes:
        cut = cut_of(p, args.runs, args.timeout)
        if cut is None:
            print(f"{p.stem:32s} (no cut mesh: the run failed or timed out)", flush=True)
            continue
        r = measure(cut)
        results[p.stem] = r
        a = r["after"]
        lp = {True: "yes", False: "NO", None: "-"}[a.get("feasible")]
        print(f"{p.stem:32s} {r['faces']:6d} | before: {fmt(r['before'])} | after: {fmt(a)} | {lp:4s} {a.get('method')}",
              flush=True)
    if results:
        import numpy as np

        for key in ("before", "after"):
            emb = sum(1 for r in results.values() if r[key]["embedding"])
            iso = np.median([r[key]["isometric_distortion"] for r in results.values()])
            print(f"{key}: {emb}/{len(results)} embeddings, median isometric distortion {iso:.4f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
