"""Seconds of the runs users make, next to a naive torch loop at the same size in the same run.

    python benchmarks/bench_runs.py [--runs 3] [--meshes org_spot.obj cad_fandisk.obj org_bunny.off]
        [--cases naive sphere_thesis sphere polycube] [--threads N] [--json out.json]

The naive loops run under the C allocator's settings of the ``relupipe`` CLI
(``relupipe.allocator``), so the ratios compare the loops, not malloc (``--plain-malloc``:
glibc's defaults for them, as a plain torch script gets). Each sample is a fresh
subprocess (imports included in ``wall s``):

* ``naive_edges``: the same loop without the triple points (the plain chapter-4 loss: softmax
  area balance at 4 samples, edge smoothness, per-pair edge crossings with a covariance plane
  fit, AdamW): the baseline the ratios are taken against when it runs;
* ``naive``: 100 AdamW steps of a plain vectorized torch version of the thesis's chapter-4
  objective (``bench_losses.NaiveThesisObjective``: per-pair edge crossings with raw weights, all
  C(C,3) triple points, weighted covariance plane fit by ``eigh``, softmax area balance at 4
  barycentric samples, edge smoothness) on the sphere of ``pipelines/sphere.yaml`` (icosphere of
  10,242 vertices, 20,480 faces, PCA pins, the thesis start), with sphere.yaml's schedule (beta
  5 -> 40, OneCycle at lr 0.02, gradient clip 5, pins re-imposed); ``loop s`` is the 100 steps;
* ``sphere_thesis``: ``relupipe run pipelines/sphere.yaml --set optimize.initializer=thesis``;
* ``sphere``: ``relupipe run pipelines/sphere.yaml`` (the pinned Laplace start);
* ``polycube:<mesh>``: ``relupipe run pipelines/polycube.yaml -i /work/shared/meshes/<mesh>``
  (``../shared/meshes`` beside the repository).

For the relupipe runs ``loop s`` is the optimize stage's own ``seconds`` (its iterations,
convergence checks included; for polycube the sum over best_of's candidates' optimize stages),
``ms/it`` its ``ms_per_iteration`` (for polycube the kept candidate's, when it optimized), ``cpu ms/it`` its
``cpu_ms_per_iteration`` (the process's CPU time: fairer on a shared machine), ``run s`` the
pipeline's ``timing_s.total``. The table gives medians of ``--runs`` samples, the cases
interleaved (naive, then each case, repeated) so that a changing load shifts them alike, and
ratios against the baseline's median (``naive_edges`` when it runs, else ``naive``): ``loop / naive100`` (the whole optimization against the
naive loop's 100 steps) and ``it / naive`` (cost per iteration). On a shared machine, quote
these ratios and say the load (the 1-minute load average is printed with each sample).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "meshes"
DEFAULT_MESHES = ["org_spot.obj", "cad_fandisk.obj", "org_bunny.off"]


def naive_loop(iterations: int, threads: int | None, triples: bool = True) -> dict:
    """The naive thesis loop on sphere.yaml's mesh, pins and thesis start; seconds of its steps."""
    import numpy as np
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_losses import NaiveThesisObjective

    from relupipe import registry
    from relupipe.loss import LossContext
    from relupipe.pipeline import read_spec, run_stages
    from relupipe.state import State
    from relupipe.optim.tensors import MeshTensors

    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    with tempfile.TemporaryDirectory() as tmp:
        pipe, problems = read_spec(ROOT / "pipelines" / "sphere.yaml")
        state = State(out_dir=Path(tmp), run_name="naive", seed=0)
        run_stages([e for e in pipe.stages if e.type in ("icosphere", "pins")], state)
        opt_entry = next(e for e in pipe.stages if e.type == "optimize")
        oc = opt_entry.build().config
        init_cls = registry.resolve("thesis", "initializer")
        mesh, pins = state.mesh, state.pins
        f0 = np.asarray(init_cls(init_cls.Config())(mesh, pins, rng=state.rng(4), extras=state.extras))
    torch.manual_seed(0)
    mt = MeshTensors(mesh, "cpu", torch.float32)
    ctx = LossContext(mesh=mt, beta=oc.beta_start, progress=0.0, step=0, pins=pins, extras={})
    loss = NaiveThesisObjective(triples=triples)
    loss.setup(ctx)
    field = torch.nn.Parameter(torch.tensor(f0, dtype=torch.float32))
    pin_idx = torch.as_tensor(pins.vertices)
    pin_val = torch.as_tensor(pins.values, dtype=torch.float32)
    opt = torch.optim.AdamW([field], lr=oc.lr, betas=tuple(oc.betas), weight_decay=oc.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=oc.lr, total_steps=iterations, pct_start=oc.warmup,
                                                div_factor=oc.div_factor, final_div_factor=oc.final_div_factor)
    with torch.no_grad():
        field[pin_idx] = pin_val
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(iterations):
        ctx.beta = oc.beta_start + (oc.beta_end - oc.beta_start) * k / max(iterations - 1, 1)
        opt.zero_grad(set_to_none=True)
        total = loss(field, ctx)
        total.backward()
        field.grad[pin_idx] = 0.0
        torch.nn.utils.clip_grad_norm_([field], oc.grad_clip)
        opt.step()
        sched.step()
        with torch.no_grad():
            field[pin_idx] = pin_val
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"loop_s": seconds, "iterations": iterations, "ms_it": 1000 * seconds / iterations,
            "cpu_ms_it": 1000 * cpu / iterations,
            "faces": mesh.n_faces, "vertices": mesh.n_vertices}


def relupipe_run(args: list[str], threads: int | None) -> dict:
    """One ``relupipe run`` in a fresh process; its metrics."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-c", "from relupipe.cli import main; main()", "run", *args, "--out", out, "-q"]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=_env(threads))
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            raise RuntimeError((res.stderr.strip().splitlines() or ["failed"])[-1])
        run_dir = Path(res.stdout.strip().splitlines()[-1].split("results:", 1)[1].strip())
        m = json.loads((run_dir / "metrics.json").read_text())
    opt = m.get("optimize") if isinstance(m.get("optimize"), dict) else None
    secs = opt["seconds"] if opt else 0.0
    iters = opt["iterations"] if opt else 0
    ms_it = opt["ms_per_iteration"] if opt else float("nan")
    cpu_ms_it = opt.get("cpu_ms_per_iteration", float("nan")) if opt else float("nan")
    cands = [c for v in m.values() if isinstance(v, dict) for c in v.get("candidates", []) if isinstance(c, dict)]
    if cands:  # best_of: every candidate's optimize stage (the winner's own metrics may have none)
        secs = sum(c.get("timing_s", {}).get("optimize", 0.0) for c in cands)
    out = {"wall_s": wall, "run_s": m["timing_s"]["total"], "loop_s": secs, "iterations": iters,
           "ms_it": ms_it, "cpu_ms_it": cpu_ms_it, "timing_s": m["timing_s"]}
    ev = (opt or {}).get("evaluation")
    if ev:
        out["max_area_deviation"] = ev["max_area_deviation"]
        out["connected"] = ev["all_regions_connected"]
    if opt and not cands:
        out["stop_reason"] = opt.get("stop_reason")
    return out


def _env(threads: int | None = None):
    env = dict(os.environ)
    if threads:  # every stage's torch and BLAS threads, not only optimize's
        env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = env["OPENBLAS_NUM_THREADS"] = str(threads)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def case_args(case: str) -> list[str]:
    if case == "sphere_thesis":
        return ["pipelines/sphere.yaml", "--set", "optimize.initializer=thesis"]
    if case == "sphere":
        return ["pipelines/sphere.yaml"]
    if case.startswith("polycube:"):
        return ["pipelines/polycube.yaml", "-i", str(MESHES / case.split(":", 1)[1])]
    raise ValueError(case)


def run_one(case: str, threads: int | None, plain_malloc: bool = False, iterations: int = 100) -> dict:
    if case in ("naive", "naive_edges"):
        cmd = [sys.executable, __file__, "--one", case] + (["--threads", str(threads)] if threads else [])
        cmd += ["--iterations", str(iterations)] + (["--plain-malloc"] if plain_malloc else [])
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=_env(threads))
        if res.returncode != 0:
            raise RuntimeError((res.stderr.strip().splitlines() or ["failed"])[-1])
        r = json.loads(res.stdout.strip().splitlines()[-1])
        r["wall_s"] = time.perf_counter() - t0
        r["run_s"] = r["loop_s"]
        return r
    return relupipe_run(case_args(case), threads)


def main() -> None:
    global MESHES
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="samples per case (medians)")
    ap.add_argument("--cases", nargs="+", default=["naive_edges", "naive", "sphere_thesis", "sphere", "polycube"],
                    help="naive_edges, naive, sphere_thesis, sphere, polycube (each of --meshes)")
    ap.add_argument("--meshes", nargs="+", default=DEFAULT_MESHES, help="shared meshes for polycube")
    ap.add_argument("--mesh-dir", default=None, help=f"folder of the shared meshes (default {MESHES})")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--iterations", type=int, default=100, help="steps of the naive loop")
    ap.add_argument("--json", default=None)
    ap.add_argument("--plain-malloc", action="store_true",
                    help="run the naive loops under glibc's default allocator settings, not the CLI's")
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.mesh_dir:
        MESHES = Path(args.mesh_dir)
    if args.one in ("naive", "naive_edges"):
        if not args.plain_malloc:
            from relupipe.allocator import keep_freed_memory

            keep_freed_memory()  # the allocator the CLI runs under: the ratios compare the loops, not malloc
        print(json.dumps(naive_loop(args.iterations, args.threads, triples=args.one == "naive")))
        return
    cases = []
    for c in args.cases:
        if c == "polycube":
            if not MESHES.is_dir():
                print(f"skipping polycube: no {MESHES}", file=sys.stderr)
                continue
            cases += [f"polycube:{m}" for m in args.meshes]
        else:
            cases.append(c)
    if "naive" not in cases and "naive_edges" not in cases:
        cases.insert(0, "naive_edges")
    base = "naive_edges" if "naive_edges" in cases else "naive"
    samples: dict[str, list[dict]] = {c: [] for c in cases}
    for k in range(args.runs):
        for c in cases:
            load = os.getloadavg()[0]
            try:
                r = run_one(c, args.threads, args.plain_malloc, args.iterations)
            except RuntimeError as exc:
                print(f"  run {k + 1} {c}: failed: {exc}", file=sys.stderr)
                continue
            r["load"] = load
            samples[c].append(r)
            extra = f" stop={r.get('stop_reason')} dev={r.get('max_area_deviation')}" if "stop_reason" in r else ""
            print(f"  run {k + 1} {c:34s} wall {r['wall_s']:7.1f} s  loop {r['loop_s']:7.2f} s  "
                  f"{r['iterations']:5d} it  {r['ms_it']:8.1f} ms/it  cpu {r['cpu_ms_it']:8.1f} ms/it  load {load:.1f}{extra}",
                  file=sys.stderr)
    med = lambda c, key: statistics.median(s[key] for s in samples[c]) if samples[c] else float("nan")  # noqa: E731
    naive_loop_s, naive_it, naive_cpu = med(base, "loop_s"), med(base, "ms_it"), med(base, "cpu_ms_it")
    print(f"\nratios against {base}")
    print(f"{'case':34s} {'n':>2s} {'wall s':>8s} {'run s':>8s} {'loop s':>8s} {'iters':>6s} {'ms/it':>8s} "
          f"{'loop/base100':>13s} {'it/base':>8s} {'cpu ms/it':>9s} {'cpu it/base':>11s}")
    rows = []
    for c in cases:
        if not samples[c]:
            print(f"{c:34s}  failed")
            continue
        row = {"case": c, "n": len(samples[c]),
               **{k: med(c, k) for k in ("wall_s", "run_s", "loop_s", "iterations", "ms_it", "cpu_ms_it")},
               "load": [s["load"] for s in samples[c]], "samples": samples[c]}
        row["loop_ratio"] = row["loop_s"] / naive_loop_s
        row["it_ratio"] = row["ms_it"] / naive_it  # nan where a polycube winner did not optimize
        row["cpu_it_ratio"] = row["cpu_ms_it"] / naive_cpu
        rows.append(row)
        print(f"{c:34s} {row['n']:>2d} {row['wall_s']:8.1f} {row['run_s']:8.2f} {row['loop_s']:8.2f} "
              f"{row['iterations']:6.0f} {row['ms_it']:8.1f} {row['loop_ratio']:13.2f} {row['it_ratio']:8.2f} "
              f"{row['cpu_ms_it']:9.1f} {row['cpu_it_ratio']:11.2f}")
    for c in cases:
        if c.startswith("polycube:") and samples[c]:
            keys = samples[c][0]["timing_s"].keys()
            top = sorted(((statistics.median(s["timing_s"][k] for s in samples[c]), k) for k in keys if k != "total"),
                         reverse=True)[:5]
            print(f"  {c} stages: " + ", ".join(f"{k} {v:.1f} s" for v, k in top))
    print(f"threads: {args.threads or 'torch default'}; naive loops' allocator: "
          f"{'glibc defaults' if args.plain_malloc else 'the CLI settings'}; 1-min load at the samples: "
          f"{min(s['load'] for c in cases for s in samples[c]):.1f}-{max(s['load'] for c in cases for s in samples[c]):.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
