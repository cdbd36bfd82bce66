"""Milliseconds per optimizer iteration of each 3D field loss, and of optimize's default objective.

    python benchmarks/bench_losses.py [--faces 5120 50000] [--large] [--device cpu cuda]
        [--losses ...] [--beta 40] [--runs 3] [--block 8] [--threads N] [--dense-max 60000] [--json out.json]

For geodesic spheres of about 5k and 50k faces (``--large`` adds 500k; the defaults take about two
minutes on 2 quiet cores) (class-I subdivision of the icosahedron,
20 n^2 faces; n = 16 gives relupipe's level-4 icosphere), one iteration = forward + backward +
AdamW step on a 6-channel field; a sample is the mean over ``--block`` consecutive steps (so the
active set's refreshes, at most every 8 steps, are included), the table the median of ``--runs``
samples after 2 warm-up iterations. The field is
the normal-driven start (n . axis) plus N(0, 0.05^2) noise, at ``--beta`` (default 40, the thesis's
final sharpness; the table says it): a field with boundaries where they will be, so the active set
is what it is in the late phase of a run (a low beta, e.g. 5, measures the early, dense regime). ``contour (dense)`` is the thesis loss without the active set (skipped
above ``--dense-max`` faces). Peak memory: CUDA ``max_memory_allocated``; on CPU the growth of
the process's peak RSS (``ru_maxrss``) from the end of setup through the iterations (the
working memory of an iteration on top of mesh and field), each case in a fresh subprocess
so peaks do not hide each other. CPU and CUDA run in the same invocation when CUDA exists.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = {
    "area_balance": [{"type": "area_balance"}],
    "smoothness": [{"type": "smoothness"}],
    "contour": [{"type": "contour"}],
    "contour (dense)": [{"type": "contour", "options": {"active_set": False}}],
    "contour_compact": [{"type": "contour_compact"}],
    "plane_offsets": [{"type": "plane_offsets"}],
    "adjacency_direction": [{"type": "adjacency_direction"}],
    "default objective": None,  # optimize's default losses
    "reference (naive thesis)": "reference",
}


class NaiveThesisObjective:
    """A straightforward vectorized torch version of the thesis's 3D objective, for comparison on
    the same machine at the same time: explicit (E, P, 3) crossing points with raw weights, all
    C(C,3) triples on every face (``triples``; without them the edge crossings alone, the plain
    chapter-4 loss), einsum moments, eigh normals; 4-sample area balance; smoothness."""

    def __init__(self, triples: bool = True):
        self.triples = triples

    def setup(self, ctx):
        import torch

        from relupipe.optim import contour as K

        mt = ctx.mesh
        self.V = mt.V.float()
        self.pairs = K.pair_index(6, mt.device)
        self.trip, self.tp = K.triple_index(6, mt.device)
        self.B = torch.tensor([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]], device=mt.device)

    def parameters(self):
        return []

    def __call__(self, f, ctx):
        import torch

        mt, beta, V = ctx.mesh, ctx.beta, self.V
        E, F = mt.edges, mt.F
        i, j = self.pairs[:, 0], self.pairs[:, 1]
        d = f[:, i] - f[:, j]
        da, db = d[E[:, 0]], d[E[:, 1]]
        w = torch.sigmoid(-beta * da * db)
        al = da.abs() / (da.abs() + db.abs() + 1e-8)
        p = V[E[:, 0]][:, None] + al[..., None] * (V[E[:, 1]] - V[E[:, 0]])[:, None]  # (E, P, 3)
        fv = f[F]
        W = w.sum(0)
        S1 = torch.einsum("ep,epk->pk", w, p)
        if self.triples:
            c0, c1, c2 = self.trip.T
            h1, h2 = fv[:, :, c0] - fv[:, :, c1], fv[:, :, c0] - fv[:, :, c2]
            A1, B1, X1 = h1[:, 0] - h1[:, 2], h1[:, 1] - h1[:, 2], -h1[:, 2]
            A2, B2, X2 = h2[:, 0] - h2[:, 2], h2[:, 1] - h2[:, 2], -h2[:, 2]
            det = A1 * B2 - B1 * A2 + 1e-8
            a, b = (X1 * B2 - B1 * X2) / det, (A1 * X2 - X1 * A2) / det
            g = 1 - a - b
            pi = torch.softmax(fv, dim=-1)
            wt = pi[:, 0, c0] * pi[:, 1, c1] * pi[:, 2, c2] * torch.sigmoid(20 * a) * torch.sigmoid(20 * b) * torch.sigmoid(20 * g)
            vf = V[F]
            q = a.clamp(-1, 2)[..., None] * vf[:, None, 0] + b.clamp(-1, 2)[..., None] * vf[:, None, 1] + (1 - a.clamp(-1, 2) - b.clamp(-1, 2))[..., None] * vf[:, None, 2]
            tp = self.tp.reshape(-1)
            W = W.index_add(0, tp, wt.sum(0).repeat_interleave(3))
            S1 = S1.index_add(0, tp, torch.einsum("mt,mtk->tk", wt, q).repeat_interleave(3, 0))
        mu = S1 / (W[:, None] + 1e-8)
        S2 = torch.einsum("ep,epk,epl->pkl", w, p - mu[None], p - mu[None])
        if self.triples:
            qq = q[:, :, None, :] - mu[self.tp][None]  # (M, T, 3, 3)
            S2 = S2.index_add(0, tp, torch.einsum("mt,mtsk,mtsl->tskl", wt, qq, qq).reshape(-1, 3, 3))
        cov = S2 / (W[:, None, None] + 1e-8)
        n = torch.linalg.eigh(cov.detach())[1][..., 0]
        r = ((p - mu[None]) * n[None]).sum(-1)
        num = (w * r * r).sum(0)
        if self.triples:
            rt = (qq * n[self.tp][None]).sum(-1)
            num = num.index_add(0, tp, (wt[..., None] * rt * rt).sum(0).reshape(-1))
        total = (num / (W + 1e-8)).sum()
        fs = torch.einsum("sk,mkc->msc", self.B, fv)
        pr = (torch.softmax(beta * fs, -1).mean(1) * mt.face_areas[:, None]).sum(0) / mt.face_areas.sum()
        total = total + (pr - 1 / 6).abs().sum()
        dd = f[E[:, 0]] - f[E[:, 1]]
        return total + 0.01 * (dd * dd).sum()


def geodesic_sphere(n: int):
    """Class-I geodesic sphere: each icosahedron face split into n^2 triangles (20 n^2 faces)."""
    import numpy as np

    from relupipe.mesh.generators import icosphere
    from relupipe.mesh import Mesh

    base = icosphere(subdivisions=0)
    V0, F0 = base.vertices, base.faces
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = ii + jj <= n
    i, j = ii[keep], jj[keep]  # grid points (i, j), k = n - i - j
    idx = -np.ones((n + 1, n + 1), dtype=np.int64)
    idx[i, j] = np.arange(len(i))
    a, b = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up = (a + b) <= n - 1
    t1 = np.stack([idx[a[up], b[up]], idx[a[up] + 1, b[up]], idx[a[up], b[up] + 1]], axis=1)
    dn = (a + b) <= n - 2
    t2 = np.stack([idx[a[dn] + 1, b[dn]], idx[a[dn] + 1, b[dn] + 1], idx[a[dn], b[dn] + 1]], axis=1)
    tri = np.concatenate([t1, t2])
    w = np.stack([i, j, n - i - j], axis=1) / n  # barycentric weights of corners 1, 2, 0
    P = (w[None, :, 0:1] * V0[F0[:, 1]][:, None] + w[None, :, 1:2] * V0[F0[:, 2]][:, None]
         + w[None, :, 2:3] * V0[F0[:, 0]][:, None]).reshape(-1, 3)
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    faces = (tri[None] + (np.arange(len(F0)) * len(i))[:, None, None]).reshape(-1, 3)
    key = np.round(P * 1e9).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    # number the merged vertices in generation order (patch by patch, row by row), as a mesh
    # file would be, not in np.unique's lexicographic order: neighbours keep nearby ids
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    faces = rank[inv.reshape(-1)][faces]
    mesh = Mesh(P[first[order]], faces, name=f"geodesic{n}")
    # orient outward
    c = mesh.vertices[mesh.faces].mean(axis=1)
    flip = np.einsum("ij,ij->i", np.cross(mesh.vertices[faces[:, 1]] - mesh.vertices[faces[:, 0]],
                                          mesh.vertices[faces[:, 2]] - mesh.vertices[faces[:, 0]]), c) < 0
    f = mesh.faces.copy()
    f[flip] = f[flip][:, [0, 2, 1]]
    return Mesh(mesh.vertices, f, name=mesh.name)


def run_case(faces: int, loss: str, device: str, runs: int, threads: int | None, block: int = 8,
             beta: float = 40.0) -> dict:
    import resource

    import numpy as np
    import torch

    from relupipe_builtins.stages.optimize import OptimizeConfig
    from relupipe.loss import LossContext, LossSpec
    from relupipe.state import LABEL_AXES, Pins
    from relupipe.optim.tensors import MeshTensors

    if threads:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)
    n = max(1, round((faces / 20) ** 0.5))
    mesh = geodesic_sphere(n)
    specs = CASES[loss]
    if specs == "reference":
        specs, ref = [LossSpec(type="smoothness", weight=1.0)], NaiveThesisObjective()
    else:
        ref = None
        specs = [LossSpec(**s) for s in specs] if specs is not None else OptimizeConfig().losses
    rng = np.random.default_rng(0)
    f0 = mesh.vertex_normals @ LABEL_AXES.T + rng.normal(0, 0.05, (mesh.n_vertices, 6))
    proj = mesh.vertices @ LABEL_AXES.T
    pins = Pins(np.argmax(proj, axis=0), -np.ones((6, 6)) + 2 * np.eye(6))
    mt = MeshTensors(mesh, device)
    ctx = LossContext(mesh=mt, beta=beta, progress=1.0, pins=pins, extras={"channel_axes": LABEL_AXES})
    losses = [s.build() for s in specs] if ref is None else [ref]
    for l_ in losses:
        l_.setup(ctx)
    field = torch.nn.Parameter(torch.tensor(f0, dtype=torch.float32, device=device))
    params = [field] + [p for l_ in losses for p in l_.parameters()]
    opt = torch.optim.AdamW(params, lr=2e-3, betas=(0.9, 0.99), weight_decay=1e-4)
    pin_idx = torch.as_tensor(pins.vertices, device=device)
    pin_val = torch.as_tensor(pins.values, dtype=torch.float32, device=device)
    cuda = device.startswith("cuda")

    def step(k):
        ctx.step = k
        opt.zero_grad(set_to_none=True)
        total = sum(s.weight * l_(field, ctx) for s, l_ in zip(specs, losses))
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        with torch.no_grad():
            field[pin_idx] = pin_val
        if cuda:
            torch.cuda.synchronize()

    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    step(0)
    step(1)
    times = []
    k = 2
    for _ in range(runs):  # a sample is the mean over `block` steps: includes the active set's refreshes
        t0 = time.perf_counter()
        for _ in range(block):
            step(k)
            k += 1
        times.append((time.perf_counter() - t0) / block)
    peak = ((torch.cuda.max_memory_allocated() - base) / 2**20 if cuda
            else (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024)
    active = None
    for l_ in losses:
        a = getattr(l_, "active", None)
        if a is not None and a.edges is not None:
            active = round(len(a.edges) / len(mesh.edges), 3)
    return {"faces": mesh.n_faces, "loss": loss, "device": device, "ms": 1000 * statistics.median(times),
            "peak_mib": peak, "active_edges": active, "threads": torch.get_num_threads(), "beta": beta}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faces", type=int, nargs="+", default=[5120, 50000])
    ap.add_argument("--large", action="store_true", help="also 500k faces (minutes per case on CPU)")
    ap.add_argument("--beta", type=float, default=40.0, help="softmax sharpness of the measured steps")
    ap.add_argument("--device", nargs="+", default=None, help="cpu and/or cuda (default: cpu, plus cuda if present)")
    ap.add_argument("--losses", nargs="+", default=list(CASES), choices=list(CASES))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--block", type=int, default=8, help="steps per timed sample (their mean)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--dense-max", type=int, default=60000,
                    help="skip 'contour (dense)' and the naive reference above this many faces")
    ap.add_argument("--json", default=None)
    ap.add_argument("--case", nargs=3, metavar=("FACES", "LOSS", "DEVICE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.case:
        print(json.dumps(run_case(int(args.case[0]), args.case[1], args.case[2], args.runs, args.threads, args.block,
                                  args.beta)))
        return
    if args.large and 500000 not in args.faces:
        args.faces = [*args.faces, 500000]
    devices = args.device
    if devices is None:
        import torch

        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    rows = []
    for dev in devices:
        for faces in args.faces:
            for loss in args.losses:
                if loss in ("contour (dense)", "reference (naive thesis)") and faces > args.dense_max:
                    continue
                cmd = [sys.executable, __file__, "--case", str(faces), loss, dev, "--runs", str(args.runs),
                       "--block", str(args.block), "--beta", str(args.beta)]
                if args.threads:
                    cmd += ["--threads", str(args.threads)]
                out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=dict(os.environ))
                if out.returncode != 0:
                    print(f"{dev} {faces} {loss}: failed: {out.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                    continue
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(r)
                print(f"  {dev:5s} {r['faces']:>8d} {loss:22s} {r['ms']:10.1f} ms {r['peak_mib']:9.1f} MiB", file=sys.stderr)
    print(f"\nbeta = {args.beta:g} (softmax sharpness of every measured step), runs = {args.runs}, block = {args.block}")
    print(f"{'device':6s} {'faces':>8s}  {'loss':22s} {'ms/iter':>9s} {'peak MiB':>9s} {'active':>7s}")
    for r in rows:
        act = "" if r["active_edges"] is None else f"{r['active_edges']:.2f}"
        print(f"{r['device']:6s} {r['faces']:>8d}  {r['loss']:22s} {r['ms']:9.1f} {r['peak_mib']:9.1f} {act:>7s}")
    by = {(r["device"], r["faces"], r["loss"]): r["ms"] for r in rows}
    for dev in devices:
        f = sorted({r["faces"] for r in rows if r["device"] == dev})
        if len(f) >= 2:
            for loss in args.losses:
                a, b = by.get((dev, f[-2], loss)), by.get((dev, f[-1], loss))
                if a and b:
                    print(f"{dev} {loss}: {b / a:.1f}x from {f[-2]} to {f[-1]} faces")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
