"""The graph cut's two max-flow backends side by side: GCO v3 (``backend: gco``, the optional
extra relupipe[gco]) against relupipe's alpha-expansion on PyMaxflow (``backend: maxflow``, the
default).

For every mesh of a folder (default ``../shared/meshes``) on two surfaces:

* ``clean``: the mesh as the ``load`` and ``clean`` stages leave it;
* ``subdiv``: that mesh midpoint-subdivided as the default pipeline's first candidate does
  (``subdivide``: edges at most 2% of the bbox diagonal, at most 40,000 faces),

it runs ``relupipe.polycube.graphcut.graphcut_labels`` (Evocube's costs, two sweeps) with each
backend and prints the energy each reaches (the same integer energy), the fraction of faces
with the same label, and seconds (median of ``--repeat`` runs, graph building included). With
``--recut`` it also runs the repair's penalized re-cut (``penalized_graphcut``, about a hundred
solves from the last labels) once per backend: its iterations, the fraction of faces with the
same label and seconds. Seconds are CPU seconds of this process (``time.process_time``; both
backends are single-threaded), which a machine shared with other jobs disturbs far less than
wall-clock time; ``--wall`` reports wall-clock seconds instead. ``scipy mf``: seconds of scipy.sparse.csgraph.maximum_flow (Dinic) on
the same six expansion graphs as one maxflow sweep, max-flow only (no graph building, no cut
extraction), against PyMaxflow's whole sweep (``pymf sweep``), for ``--scipy``.

    python benchmarks/bench_graphcut.py [--meshes DIR] [--only SUBSTRING] [--repeat 3]
        [--surfaces clean subdiv] [--recut] [--scipy] [--wall]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MESH_EXT = {".obj", ".off", ".stl", ".ply", ".mesh", ".vtk", ".vtu"}


def surfaces(path: Path, which) -> dict:
    """The surfaces the default pipeline labels: load + clean, then the 2% midpoint subdivision."""
    from relupipe.state import State
    from relupipe_builtins.stages.clean import Clean
    from relupipe_builtins.stages.load import Load, LoadConfig
    from relupipe_builtins.stages.subdivide import Subdivide, SubdivideConfig

    state = State(out_dir=None)
    Load(LoadConfig(path=str(path))).run(state)
    Clean().run(state)
    out = {"clean": state.mesh}
    if "subdiv" in which:
        Subdivide(SubdivideConfig(method="midpoint", edge_percent=2.0, iterations=12, max_faces=40000)).run(state)
        out["subdiv"] = state.mesh
    return {k: v for k, v in out.items() if k in which}


CLOCK = time.process_time


def timed(fn, repeat: int):
    times, result = [], None
    for _ in range(repeat):
        t0 = CLOCK()
        result = fn()
        times.append(CLOCK() - t0)
    return result, statistics.median(times)


def graphcut_run(mesh, backend: str):
    from relupipe.polycube.graphcut import GraphCut

    with GraphCut(mesh, backend=backend) as problem:
        labels = problem.solve()
        return labels, problem.energy(labels)


def scipy_sweep(mesh) -> tuple[float, float]:
    """(scipy max-flow seconds, PyMaxflow whole-sweep seconds) for the six expansion moves of
    the first sweep from all-0 labels, on the same graphs."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import maximum_flow

    from relupipe.polycube.graphcut import GraphCut

    with GraphCut(mesh) as problem:
        ae = problem.gc
        unary = np.ascontiguousarray(problem._data_cost(None), dtype=np.float64)
    labels = np.zeros(mesh.n_faces, dtype=np.int64)
    t_scipy = t_pymf = 0.0
    n = mesh.n_faces
    for alpha in range(6):
        # the move's graph as expand() builds it, handed to scipy (int32 capacities)
        lp, lq = labels[ae._p], labels[ae._q]
        ap, aq = lp != alpha, lq != alpha
        both, same = ap & aq, lp == lq
        fwd = ae._w * both
        bwd = fwd * same
        keep = unary[np.arange(n), labels] + np.bincount(ae._p, weights=ae._w * (ap & ~(both & same)), minlength=n)
        keep += np.bincount(ae._q, weights=ae._w * (aq & ~ap), minlength=n)
        s, t = n, n + 1
        rows = np.concatenate([ae._p, ae._q, np.full(n, s), np.arange(n)])
        cols = np.concatenate([ae._q, ae._p, np.arange(n), np.full(n, t)])
        caps = np.concatenate([fwd, bwd, keep, unary[:, alpha]]).astype(np.int32)
        graph = coo_matrix((caps, (rows, cols)), shape=(n + 2, n + 2)).tocsr()
        t0 = CLOCK()
        maximum_flow(graph, s, t, method="dinic")
        t_scipy += CLOCK() - t0
        t0 = CLOCK()
        ae.expand(unary, labels, alpha)
        t_pymf += CLOCK() - t0
    return t_scipy, t_pymf


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=Path, default=ROOT.parent / "shared" / "meshes")
    ap.add_argument("--only", default=None, help="only meshes whose file name contains this")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--surfaces", nargs="+", default=["clean", "subdiv"], choices=["clean", "subdiv"])
    ap.add_argument("--recut", action="store_true", help="also the repair's penalized re-cut (once per backend)")
    ap.add_argument("--scipy", action="store_true", help="also time scipy's maximum_flow on one sweep's graphs")
    ap.add_argument("--wall", action="store_true", help="wall-clock seconds instead of CPU seconds")
    args = ap.parse_args(argv)
    global CLOCK
    if args.wall:
        CLOCK = time.perf_counter
    try:
        import gco  # noqa: F401
    except ImportError:
        print("gco-wrapper is not installed (pip install 'relupipe[gco]'): nothing to compare", file=sys.stderr)
        return 1
    from relupipe.polycube.repair import penalized_graphcut

    paths = sorted(p for p in args.meshes.iterdir() if p.suffix.lower() in MESH_EXT)
    if args.only:
        paths = [p for p in paths if args.only in p.name]
    head = f"{'mesh':<34} {'surface':<7} {'faces':>6} {'E gco':>9} {'E maxflow':>9} {'same':>6} {'gco s':>7} {'maxflow s':>9}"
    if args.recut:
        head += f" | {'recut it':>9} {'same':>6} {'gco s':>7} {'maxflow s':>9}"
    if args.scipy:
        head += f" | {'scipy mf':>8} {'pymf sweep':>10}"
    print(head)
    print("-" * len(head))
    totals = {"gco": 0.0, "maxflow": 0.0}
    for path in paths:
        try:
            meshes = surfaces(path, args.surfaces)
        except Exception as exc:  # an unreadable mesh is reported, not dropped
            print(f"{path.name:<34} failed to load: {exc}")
            continue
        for name, mesh in meshes.items():
            (lg, eg), tg = timed(lambda: graphcut_run(mesh, "gco"), args.repeat)
            (lm, em), tm = timed(lambda: graphcut_run(mesh, "maxflow"), args.repeat)
            totals["gco"] += tg
            totals["maxflow"] += tm
            row = (f"{path.name:<34} {name:<7} {mesh.n_faces:>6} {eg:>9} {em:>9} {np.mean(lg == lm):>6.1%} "
                   f"{tg:>7.3f} {tm:>9.3f}")
            if args.recut:
                (rg, repg), trg = timed(lambda: penalized_graphcut(mesh, lg, backend="gco"), 1)
                (rm, repm), trm = timed(lambda: penalized_graphcut(mesh, lm, backend="maxflow"), 1)
                its = f"{repg['iterations']}/{repm['iterations']}"
                row += f" | {its:>9} {np.mean(rg == rm):>6.1%} {trg:>7.2f} {trm:>9.2f}"
            if args.scipy:
                ts, tp = scipy_sweep(mesh)
                row += f" | {ts:>8.3f} {tp:>10.3f}"
            print(row, flush=True)
    print(f"graph cut {'wall' if args.wall else 'CPU'} seconds in all (medians): gco {totals['gco']:.2f}, maxflow {totals['maxflow']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
