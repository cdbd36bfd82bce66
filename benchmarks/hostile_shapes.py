"""Shapes unlike the shared meshes, for the polycube's robustness: writes them into a folder that
``bench_polycube.py --meshes DIR`` (or ``relupipe batch``) then runs.

* ``helix.obj``: a capped tube along a 1.25-turn helix (its top and bottom charts are spirals
  that overlap themselves in their planes; its turns lie above one another);
* ``torus_knot.obj``: a closed tube along a (2, 3) torus knot (strands that pass over and
  under each other);
* ``genus2.obj``: a smooth double torus (a voxelized implicit surface, Taubin-smoothed and
  isotropically remeshed at 1.5% by pymeshlab).

    python benchmarks/hostile_shapes.py [--out /tmp/hostile_shapes]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def tube(curve: np.ndarray, radius: float, around: int, closed: bool):
    """A tube of ``around`` vertices per ring along the (K, 3) ``curve`` (an open curve: frames
    by parallel transport, capped by a fan at each end; a closed one: frames from the radial
    direction, its last ring joined to its first). Returns a trimesh.Trimesh, normals outward."""
    import trimesh

    K = len(curve)
    T = (np.roll(curve, -1, 0) - np.roll(curve, 1, 0)) if closed else np.gradient(curve, axis=0)
    T = T / np.linalg.norm(T, axis=1)[:, None]
    if closed:  # the direction from the origin, made normal to the curve: no seam where the tube closes
        N = curve - T * np.sum(curve * T, 1)[:, None]
    else:  # parallel transport, ring by ring (K rings, not per vertex)
        N = np.empty_like(T)
        N[0] = np.cross(T[0], [0.3, 0.5, 0.8])
        for k in range(1, K):
            N[k] = N[k - 1] - T[k] * (N[k - 1] @ T[k])
            N[k] /= np.linalg.norm(N[k])
    N = N / np.linalg.norm(N, axis=1)[:, None]
    B = np.cross(T, N)
    th = np.linspace(0, 2 * np.pi, around, endpoint=False)
    V = curve[:, None] + radius * (np.cos(th)[None, :, None] * N[:, None] + np.sin(th)[None, :, None] * B[:, None])
    V = V.reshape(-1, 3)
    rings = K if closed else K - 1
    k, j = np.meshgrid(np.arange(rings), np.arange(around), indexing="ij")
    a0, a1 = k * around + j, k * around + (j + 1) % around
    b0, b1 = ((k + 1) % K) * around + j, ((k + 1) % K) * around + (j + 1) % around
    F = [np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)]
    if not closed:
        c0, c1 = len(V), len(V) + 1
        V = np.vstack([V, curve[0], curve[-1]])
        j = np.arange(around)
        F += [np.stack([np.full(around, c0), (j + 1) % around, j], 1),
              np.stack([np.full(around, c1), (K - 1) * around + j, (K - 1) * around + (j + 1) % around], 1)]
    m = trimesh.Trimesh(V, np.concatenate(F), process=True)
    m.fix_normals()
    return m


def voxel_surface(occ: np.ndarray):
    """The boundary of the occupied voxels of a 3D bool array as a closed triangle mesh (two
    triangles per exposed voxel face, outward), in voxel units."""
    import trimesh

    n = np.array(occ.shape) + 1
    pad = np.pad(occ, 1)
    quads = []
    for ax in range(3):
        u, w = np.eye(3, dtype=np.int64)[(ax + 1) % 3], np.eye(3, dtype=np.int64)[(ax + 2) % 3]
        for sgn in (1, -1):
            c = np.argwhere(pad & ~np.roll(pad, -sgn, axis=ax)) - 1  # occupied, its neighbour empty
            o = c + (np.eye(3, dtype=np.int64)[ax] if sgn > 0 else 0)
            q = np.stack([o, o + u, o + u + w, o + w], 1)  # (Q, 4, 3) lattice corners
            q = q[:, ::-1] if sgn < 0 else q
            quads.append(q)
    q = np.concatenate(quads)
    ids = np.ravel_multi_index(q.reshape(-1, 3).T, n).reshape(-1, 4)
    uniq, inv = np.unique(ids, return_inverse=True)
    V = np.stack(np.unravel_index(uniq, n), 1).astype(float)
    Q = inv.reshape(-1, 4)
    return trimesh.Trimesh(V, np.r_[Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]], process=True)


def double_torus(n: int = 72):
    import trimesh

    g = np.linspace(-1.6, 1.6, n)
    X, Y, Z = np.meshgrid(g, g * 0.7, g * 0.45, indexing="ij")
    occ = ((X ** 2 + Y ** 2) ** 2 - X ** 2 + Y ** 2) ** 2 + Z ** 2 < 0.015
    m = voxel_surface(occ)
    trimesh.smoothing.filter_taubin(m, iterations=60)
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/hostile_shapes"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t = np.linspace(0, 2.5 * np.pi, 120)
    tube(np.stack([np.cos(t), np.sin(t), 0.25 * t], 1), 0.25, 16, closed=False).export(args.out / "helix.obj")
    s = np.linspace(0, 2 * np.pi, 240, endpoint=False)
    knot = np.stack([(2 + np.cos(3 * s)) * np.cos(2 * s), (2 + np.cos(3 * s)) * np.sin(2 * s), np.sin(3 * s)], 1)
    tube(knot, 0.35, 12, closed=True).export(args.out / "torus_knot.obj")
    import pymeshlab

    raw = args.out / "genus2_voxels.obj"
    double_torus().export(raw)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(raw))
    ms.meshing_isotropic_explicit_remeshing(targetlen=pymeshlab.PercentageValue(1.5))
    ms.save_current_mesh(str(args.out / "genus2.obj"))
    raw.unlink()
    for p in sorted(args.out.glob("*.obj")):
        import trimesh

        m = trimesh.load(p, process=False)
        print(f"{p.name}: {len(m.faces)} faces, watertight {m.is_watertight}, genus {(2 - m.euler_number) // 2}")


if __name__ == "__main__":
    main()
