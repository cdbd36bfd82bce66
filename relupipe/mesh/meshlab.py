"""Every pymeshlab call of relupipe: cleaning, isotropic remeshing, subdivision and quadric
simplification. pymeshlab is GPL-3.0; this module is where relupipe links it."""

from __future__ import annotations

import numpy as np

from relupipe.mesh.orient import orient_outward


def clean_mesh(mesh, *, merge_tolerance: float = 1e-6, repair_non_manifold: bool = True,
               orient: bool = True):
    """Return (cleaned Mesh, report dict); the ``clean`` stage's options, its docstring the steps."""
    import pymeshlab

    from relupipe.mesh import Mesh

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

    if merge_tolerance > 0:
        step("merge_close_vertices", "meshing_merge_close_vertices",
             threshold=pymeshlab.PercentageValue(merge_tolerance * 100.0))
    else:
        step("merge_duplicate_vertices", "meshing_remove_duplicate_vertices")
    step("remove_duplicate_faces", "meshing_remove_duplicate_faces")
    step("remove_null_faces", "meshing_remove_null_faces")
    step("remove_unreferenced_vertices", "meshing_remove_unreferenced_vertices")
    if repair_non_manifold:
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
    if orient and len(F):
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


def isotropic_remesh(mesh, *, edge_length: float | None = None, edge_percent: float = 1.0,
                     iterations: int = 10, feature_angle: float = 30.0, adaptive: bool = False,
                     max_surface_distance: float | None = None):
    """``mesh`` remeshed isotropically (pymeshlab ``meshing_isotropic_explicit_remeshing``) to the
    edge length ``edge_length`` (absolute) or ``edge_percent`` of the bbox diagonal, feature edges
    above ``feature_angle`` degrees kept; ``max_surface_distance`` (percent of the diagonal)
    rejects edits moving the surface more. A new Mesh."""
    import pymeshlab

    from relupipe.mesh import Mesh

    if edge_length is not None:
        target = pymeshlab.PureValue(edge_length)
    else:
        target = pymeshlab.PercentageValue(edge_percent)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh.to_pymeshlab())
    kwargs = dict(iterations=iterations, targetlen=target, featuredeg=feature_angle, adaptive=adaptive)
    if max_surface_distance is not None:
        kwargs.update(checksurfdist=True, maxsurfdist=pymeshlab.PercentageValue(max_surface_distance))
    else:
        kwargs.update(checksurfdist=False)
    ms.meshing_isotropic_explicit_remeshing(**kwargs)
    ms.meshing_remove_unreferenced_vertices()
    return Mesh.from_pymeshlab(ms.current_mesh(), name=mesh.name)


def subdivide(mesh, *, method: str = "loop", iterations: int = 1, threshold: float = 0.0,
              max_faces: int = 2_000_000):
    """``mesh`` subdivided (pymeshlab Loop or midpoint) up to ``iterations`` times, splitting only
    edges longer than ``threshold`` (0: all), stopping once no edge is longer or before the face
    count would pass ``max_faces`` (with a threshold). Returns (Mesh, iterations done, whether
    the budget stopped it)."""
    import pymeshlab

    from relupipe.mesh import Mesh

    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh.to_pymeshlab())
    thr = pymeshlab.PureValue(threshold)
    done, budget_reached = 0, False
    out = mesh
    for _ in range(iterations):
        if threshold > 0 and (len(out.edge_lengths) == 0 or out.edge_lengths.max() <= threshold):
            break
        if method == "loop":
            ms.meshing_surface_subdivision_loop(iterations=1, threshold=thr)
        else:
            ms.meshing_surface_subdivision_midpoint(iterations=1, threshold=thr)
        if threshold > 0 and ms.current_mesh().face_number() > max_faces:
            budget_reached = True  # keep the last mesh within the budget
            break
        done += 1
        out = Mesh.from_pymeshlab(ms.current_mesh(), name=mesh.name)
    return out, done, budget_reached


def subdivide_within(mesh, *, method: str = "midpoint", iterations: int = 12, threshold: float,
                     max_faces: int, steps: int = 6):
    """``subdivide`` until no edge is longer than ``threshold``, or, where that would make more
    than ``max_faces`` faces, than the lowest threshold found whose whole subdivision fits
    (bisection over ``steps`` subdivisions between ``threshold`` and one that fits). Stopping an
    iteration short of the threshold instead leaves edges up to twice as long and a quarter of
    the faces. Returns (Mesh, iterations done, whether the budget stopped it, threshold used)."""
    out, done, reached = subdivide(mesh, method=method, iterations=iterations, threshold=threshold,
                                   max_faces=max_faces)
    if not reached or mesh.n_faces > max_faces:  # done, or no subdivision can fit
        return out, done, reached, threshold
    lo, hi, best = threshold, None, None
    t = threshold
    for _ in range(steps):
        # the faces grow as the inverse square of the threshold: aim at the budget from the last try
        t = 2.0 * t if hi is None else float(np.sqrt(lo * hi))
        got = subdivide(mesh, method=method, iterations=iterations, threshold=t, max_faces=max_faces)
        if got[2] or (len(got[0].edge_lengths) and got[0].edge_lengths.max() > t):
            lo = t  # still over the budget (or not done within the iterations)
        else:
            hi, best = t, got
    if best is None:
        return out, done, True, threshold
    return best[0], best[1], False, hi


def simplify(mesh, target_faces: int, *, quality_threshold: float = 0.3, planar_weight: float = 1e-3,
             preserve_normals: bool = True, preserve_topology: bool = True, preserve_boundary: bool = True):
    """``mesh`` simplified by quadric edge collapse to about ``target_faces`` faces (a new Mesh)."""
    import pymeshlab

    from relupipe.mesh import Mesh

    ms = pymeshlab.MeshSet()
    ms.add_mesh(mesh.to_pymeshlab())
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), qualitythr=float(quality_threshold), preserveboundary=preserve_boundary,
        preservenormal=preserve_normals, preservetopology=preserve_topology, optimalplacement=True,
        planarquadric=True, planarweight=float(planar_weight), autoclean=True)
    ms.meshing_remove_unreferenced_vertices()
    return Mesh.from_pymeshlab(ms.current_mesh(), name=mesh.name)
