"""The ``clean`` stage."""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import Stage, StageConfig


class CleanConfig(StageConfig):
    merge_tolerance: float = Field(
        1e-6, ge=0, description="Merge vertices closer than this fraction of the bounding-box "
                                "diagonal (0: merge only identical positions).")
    repair_non_manifold: bool = Field(
        True, description="Remove faces on non-manifold edges and split non-manifold vertices.")
    orient: bool = Field(
        True, description="Orient faces coherently, then outward: positive signed volume per closed "
                          "component, negative for a cavity shell nested inside another.")


class Clean(Stage):
    """Repair the mesh with pymeshlab: merge close vertices, drop bad faces, orient outward.

    In order: merge duplicate / close vertices, remove duplicate faces, remove null (zero-area)
    faces, remove unreferenced vertices, remove faces that hang off a non-manifold edge with a
    boundary edge of their own (fins), repair remaining non-manifold edges (removing faces) and
    vertices (splitting them), orient faces coherently, then orient every closed component
    outward: positive signed volume, or negative for a shell nested inside another (a cavity,
    whose normals point into it). ``metrics["clean"]`` lists the vertex and face counts before and
    after each operation and what changed. When nothing changed the mesh (and its attributes)
    is kept as is; otherwise attributes are dropped, since vertex and face ids change.
    """

    Config = CleanConfig
    reads = ("mesh",)
    writes = ("mesh", "metrics")

    def run(self, state) -> None:
        from relupipe.errors import StageError

        mesh = state.require("mesh")
        cleaned, report = clean_mesh(mesh, self.config)
        if cleaned.n_faces == 0:
            raise StageError(f"no faces left after clean: all {mesh.n_faces} faces were degenerate (zero area), "
                             "duplicate or dangling", field="mesh")
        state.mesh = cleaned
        state.metrics["clean"] = report


def clean_mesh(mesh, config: CleanConfig | None = None):
    """Return (cleaned Mesh, report dict)."""
    import numpy as np
    import pymeshlab

    from relupipe.mesh import Mesh

    config = config or CleanConfig()
    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh.to_pymeshlab())
    steps = []

    def counts():
        m = ms.current_mesh()
        return m.vertex_number(), m.face_number()

    def step(name, filt, **kwargs):
        before = counts()
        getattr(ms, filt)(**kwargs)
        after = counts()
        steps.append({"operation": name, "vertices": [before[0], after[0]], "faces": [before[1], after[1]]})

    if config.merge_tolerance > 0:
        step("merge_close_vertices", "meshing_merge_close_vertices",
             threshold=pymeshlab.PercentageValue(config.merge_tolerance * 100.0))
    else:
        step("merge_duplicate_vertices", "meshing_remove_duplicate_vertices")
    step("remove_duplicate_faces", "meshing_remove_duplicate_faces")
    step("remove_null_faces", "meshing_remove_null_faces")
    step("remove_unreferenced_vertices", "meshing_remove_unreferenced_vertices")
    if config.repair_non_manifold:
        before = counts()
        cur = Mesh.from_pymeshlab(ms.current_mesh())
        keep = _not_dangling(cur)
        if not keep.all():
            ms.clear()
            ms.add_mesh(pymeshlab.Mesh(vertex_matrix=cur.vertices, face_matrix=cur.faces[keep].astype(np.int32)))
        steps.append({"operation": "remove_dangling_faces", "vertices": [before[0], before[0]],
                      "faces": [before[1], int(keep.sum())]})
        step("repair_non_manifold_edges", "meshing_repair_non_manifold_edges", method="Remove Faces")
        step("repair_non_manifold_vertices", "meshing_repair_non_manifold_vertices", vertdispratio=0)
        step("remove_unreferenced_vertices_after_repair", "meshing_remove_unreferenced_vertices")
    m = ms.current_mesh()
    V = np.asarray(m.vertex_matrix(), dtype=np.float64)
    F = np.asarray(m.face_matrix(), dtype=np.int64)
    flipped_coherent = 0
    flipped_outward = 0
    if config.orient and len(F):
        F0 = F.copy()
        ms.meshing_re_orient_faces_coherently()
        F = np.asarray(ms.current_mesh().face_matrix(), dtype=np.int64)
        V2 = np.asarray(ms.current_mesh().vertex_matrix(), dtype=np.float64)
        if V2.shape == V.shape and np.array_equal(V2, V) and F.shape == F0.shape:
            flipped_coherent = int(np.count_nonzero(np.any(F != F0, axis=1)))
        else:  # pymeshlab re-indexed: count by geometry is not meaningful
            V = V2
            flipped_coherent = -1
        F, flipped_outward = orient_outward(V, F)
        steps.append({"operation": "orient_coherently", "faces_flipped": flipped_coherent})
        steps.append({"operation": "orient_outward", "faces_flipped": flipped_outward})

    out = Mesh(V, F, name=mesh.name)
    unchanged = (out.n_vertices == mesh.n_vertices and out.n_faces == mesh.n_faces
                 and np.array_equal(out.vertices, mesh.vertices) and np.array_equal(out.faces, mesh.faces))
    if unchanged:
        out = mesh.copy()
    report = {
        "vertices": [mesh.n_vertices, out.n_vertices],
        "faces": [mesh.n_faces, out.n_faces],
        "changed": not unchanged,
        "closed": out.is_closed,
        "non_manifold_edges": int(np.count_nonzero(out.edge_counts > 2)) if out.n_faces else 0,
        "signed_volume": [mesh.signed_volume, out.signed_volume],
        "steps": steps,
        "changes": _changes(steps),
    }
    return out, report


def _not_dangling(mesh):
    """Mask of faces to keep: drops faces on a non-manifold edge that also have a boundary
    edge (fins and flaps hanging off a closed surface), which pymeshlab's 'Remove Faces'
    repair does not prefer over faces of the surface itself."""
    import numpy as np

    if mesh.n_faces == 0:
        return np.ones(0, dtype=bool)
    counts = mesh.edge_counts[mesh.face_edges]  # (M, 3)
    dangling = np.any(counts > 2, axis=1) & np.any(counts == 1, axis=1)
    return ~dangling


def _changes(steps) -> dict:
    """What each operation changed, leaving out those that changed nothing."""
    out = {}
    for s in steps:
        if "faces_flipped" in s:
            if s["faces_flipped"]:
                out[s["operation"]] = {"faces_flipped": s["faces_flipped"]}
            continue
        if s["vertices"][0] != s["vertices"][1] or s["faces"][0] != s["faces"][1]:
            out[s["operation"]] = {"vertices": list(s["vertices"]), "faces": list(s["faces"])}
    return out


def orient_outward(vertices, faces, max_nested: int = 64):
    """Orient each closed connected component outward; return (faces, number flipped).

    A closed component nested inside an odd number of other closed components bounds a
    cavity, so its normals must point into the cavity (negative signed volume); every other
    closed component gets a positive signed volume. Nesting is decided by the generalized
    winding number of one point of the component with respect to each other one (skipped,
    all taken as outer shells, when there are more than ``max_nested`` closed components).
    Open components are left as they are.
    """
    import numpy as np
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from relupipe.mesh import Mesh

    m = Mesh(vertices, faces)
    adj = m.face_adjacency
    n = m.n_faces
    g = coo_matrix((np.ones(len(adj)), (adj[:, 0], adj[:, 1])), shape=(n, n))
    ncomp, comp = connected_components(g, directed=False)
    v = vertices[faces]
    vol = np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])) / 6.0
    comp_vol = np.bincount(comp, weights=vol, minlength=ncomp)
    # a component is closed when every edge of its faces is used exactly twice
    counts = m.edge_counts[m.face_edges]  # (M, 3)
    open_face = np.any(counts != 2, axis=1)
    comp_open = np.bincount(comp, weights=open_face, minlength=ncomp) > 0
    closed = np.flatnonzero(~comp_open)
    want_positive = np.ones(ncomp, dtype=bool)
    if 1 < len(closed) <= max_nested:
        first_face = np.full(ncomp, -1)
        first_face[comp[::-1]] = np.arange(n)[::-1]
        probe = v[first_face[closed]].mean(axis=1)  # a point on each closed component
        depth = np.zeros(len(closed), dtype=int)
        for j, c in enumerate(closed):
            w = np.abs(winding_number(v[comp == c], probe))
            inside = w > 0.5
            inside[j] = False
            depth += inside
        want_positive[closed] = depth % 2 == 0
    flip_comp = np.zeros(ncomp, dtype=bool)
    flip_comp[closed] = (comp_vol[closed] > 0) != want_positive[closed]
    flip = flip_comp[comp]
    faces = faces.copy()
    faces[flip] = faces[flip][:, ::-1]
    return faces, int(np.count_nonzero(flip))


def winding_number(tri, points):
    """Generalized winding number of closed triangles ``tri`` (F, 3, 3) at ``points`` (P, 3).

    Sum of signed solid angles / 4 pi (Van Oosterom and Strackee): +-1 inside, 0 outside.
    """
    import numpy as np

    out = np.zeros(len(points))
    for s in range(0, len(points), 16):
        for t in range(0, len(tri), 20000):
            r = tri[None, t:t + 20000] - points[s:s + 16, None, None, :]  # (P, F, 3, 3)
            a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
            la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
            det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
            den = (la * lb * lc + np.einsum("pfi,pfi->pf", a, b) * lc
                   + np.einsum("pfi,pfi->pf", b, c) * la + np.einsum("pfi,pfi->pf", c, a) * lb)
            out[s:s + 16] += 2 * np.arctan2(det, den).sum(axis=1) / (4 * np.pi)
    return out
