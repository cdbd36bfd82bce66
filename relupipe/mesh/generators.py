"""Meshes relupipe makes itself: icospheres and CAD-like blocks.

* ``icosphere``: a subdivided icosahedron. Subdivision level k has exactly 10 * 4**k + 2
  vertices (12, 42, 162, 642, 2562, 10242, ...), and counts between levels are not made:
  every vertex of a subdivided icosahedron has valence 5 or 6 and the triangles are nearly
  equal, which a decimated or remeshed sphere would lose. ``target_vertices`` picks a level:
  by default (``round="up"``) the coarsest level with at least the target, which is what the
  thesis's generator does (it subdivides until the target is reached); ``round="nearest"``
  takes the level with the closest count, ``round="down"`` the finest one not above it. The
  thesis's "5,000-vertex" sphere is thus level 5, 10,242 vertices (the sphere MISSION.md's
  reference figures use); by closeness it would be level 4, 2,562 vertices
  (|5000 - 2562| = 2438 < 5242), though on a log scale the two are equally far (x1.95 and
  x2.05). Say ``subdivisions=`` to choose a level explicitly.
* ``block_from_cells``: the closed, outward surface of a union of unit cubes on a grid, every
  cube face split into n x n squares of two triangles each (uniform triangles, exactly welded
  integer lattice vertices). ``lblock`` and ``stepblock`` are two such CAD-like samples.
"""

from __future__ import annotations

import numpy as np

from relupipe.mesh.core import Mesh


def icosphere_vertex_count(subdivisions: int) -> int:
    return 10 * 4 ** int(subdivisions) + 2


def icosphere_level(target_vertices: int, round: str = "up") -> int:
    """Subdivision level for ``target_vertices`` (levels 0..10).

    ``round``: "up" (coarsest level with at least the target; the default), "nearest"
    (closest count, ties to the finer level) or "down" (finest level with at most the
    target, at least 0).
    """
    if target_vertices < 1:
        raise ValueError("target_vertices must be positive")
    levels = np.arange(0, 11)
    counts = 10 * 4 ** levels + 2
    if round == "up":
        return int(levels[np.argmax(counts >= target_vertices)]) if counts[-1] >= target_vertices else 10
    if round == "down":
        below = levels[counts <= target_vertices]
        return int(below[-1]) if len(below) else 0
    if round != "nearest":
        raise ValueError(f"round must be nearest, up or down, got {round!r}")
    err = np.abs(counts - target_vertices)
    return int(levels[np.flatnonzero(err == err.min())[-1]])


def icosphere(target_vertices: int | None = None, subdivisions: int | None = None,
              radius: float = 1.0, round: str = "up") -> Mesh:
    """Subdivided icosahedron, outward, by level or by target vertex count (see module doc)."""
    import trimesh

    if subdivisions is None:
        subdivisions = icosphere_level(target_vertices if target_vertices is not None else 5000, round)
    if not 0 <= subdivisions <= 8:
        raise ValueError(f"subdivisions must be in 0..8, got {subdivisions}")
    tm = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=float(radius))
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name=f"icosphere{subdivisions}")


# ---------------------------------------------------------------------------------------
# blocks made of unit cubes


def block_from_cells(cells, n: int = 4, size: float = 1.0, name: str = "block") -> Mesh:
    """Closed outward surface of the filled cells of a boolean (X, Y, Z) grid.

    Each exposed unit square is split into ``n`` x ``n`` squares, each into two triangles
    (alternating diagonals so no direction is preferred). ``size`` is the cube edge length.
    Cells touching only along an edge or a corner would make the surface non-manifold; the
    blocks made here have none.
    """
    cells = np.asarray(cells, dtype=bool)
    padded = np.pad(cells, 1)
    quads = []  # (Q, 4, 3) integer lattice corners (in units of 1/n)
    g = np.arange(n)
    gu, gv = np.meshgrid(g, g, indexing="ij")
    gu, gv = gu.ravel(), gv.ravel()
    for axis in range(3):
        u, v = (axis + 1) % 3, (axis + 2) % 3
        for sign in (1, -1):
            nb = np.roll(padded, -sign, axis=axis)
            exposed = padded & ~nb
            idx = np.argwhere(exposed) - 1  # cell coordinates
            if len(idx) == 0:
                continue
            base = idx * n
            if sign > 0:
                base[:, axis] += n
            # sub-square corners in lattice units
            du = np.zeros(3, dtype=np.int64)
            dv = np.zeros(3, dtype=np.int64)
            du[u], dv[v] = 1, 1
            p0 = base[:, None, :] + gu[None, :, None] * du + gv[None, :, None] * dv  # (C, n*n, 3)
            corners = np.stack([p0, p0 + du, p0 + du + dv, p0 + dv], axis=2)  # CCW about +axis
            if sign < 0:
                corners = corners[:, :, ::-1]
            quads.append(corners.reshape(-1, 4, 3))
    q = np.concatenate(quads)
    lattice, inverse = np.unique(q.reshape(-1, 3), axis=0, return_inverse=True)
    qi = inverse.reshape(-1, 4)
    # alternate the diagonal in a checkerboard over the lattice
    parity = (q[:, 0].sum(axis=1) // 1) % 2 == 0
    t_a = np.where(parity[:, None], qi[:, [0, 1, 2]], qi[:, [0, 1, 3]])
    t_b = np.where(parity[:, None], qi[:, [0, 2, 3]], qi[:, [1, 2, 3]])
    faces = np.stack([t_a, t_b], axis=1).reshape(-1, 3)
    vertices = lattice.astype(np.float64) * (size / n)
    return Mesh(vertices, faces, name=name)


def lblock(n: int = 8, size: float = 1.0) -> Mesh:
    """A 3D L-shaped extrusion: 2 x 2 x 1 cubes with one corner cube missing.

    The L's arms are 2 cubes long and 1 thick, extruded 1 cube deep: 14 exposed unit squares,
    so ``28 * n**2`` triangles (n=8: 1,792 triangles, 898 vertices).
    """
    cells = np.ones((2, 2, 1), dtype=bool)
    cells[1, 1, 0] = False
    return block_from_cells(cells, n=n, size=size, name="lblock")


def stepblock(n: int = 5, size: float = 1.0) -> Mesh:
    """A box with a step: 3 x 2 x 2 cubes with the top layer's last column removed.

    A CAD-like block with one concave edge and two convex steps (n=5: 30 exposed unit squares, 1,500 triangles, 752 vertices).
    """
    cells = np.ones((3, 2, 2), dtype=bool)
    cells[2, :, 1] = False
    return block_from_cells(cells, n=n, size=size, name="stepblock")


SAMPLES = {"lblock": lblock, "stepblock": stepblock}
