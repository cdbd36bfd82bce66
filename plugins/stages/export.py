"""The ``export`` stage."""

from __future__ import annotations

from pydantic import Field

from relupipe.stage import MESH_SUFFIXES, OutputName, Stage, StageConfig


class ExportConfig(StageConfig):
    filename: OutputName(*MESH_SUFFIXES, allow_empty=False) = Field("surface.ply", description="Mesh file written in the run folder "
                                                    "(.ply keeps attributes and colours; .obj/.off/.stl geometry only).")
    labels_file: OutputName() = Field("labels.txt", description="One label per face of the mesh, one integer per "
                                                       "line (written when labels exist; '' to skip).")
    input_labels_file: OutputName() = Field(
        "input_labels.txt", description="Labels transferred to the faces of the input mesh by closest point, "
                                        "written when the mesh was cleaned or remeshed and labels exist ('' to skip).")
    input_filename: OutputName(*MESH_SUFFIXES) = Field("", description="Also write the input mesh (coloured by the transferred labels) "
                                                "under this name, e.g. input.ply ('' to skip).")
    vertex_colors: bool = Field(True, description="Also colour vertices (by the label with the largest incident "
                                                  "area), for viewers such as open3d that ignore face colours.")
    samples_per_face: int = Field(4, ge=1, le=16, description="Points per input face voted over when "
                                                              "transferring labels (1: the centroid only).")


class Export(Stage):
    """Write the mesh with its attributes, coloured by face label when labels exist.

    ``surface.ply`` holds ``state.mesh`` with every vertex / face attribute, plus per-face
    properties ``label`` and ``red green blue alpha`` (palette ``relupipe.colors.LABEL_COLORS``)
    when ``state.labels`` is set, and vertex colours by the dominant label around each vertex
    (open3d and other viewers read vertex colours only). ``labels.txt`` has one label per
    face. When the mesh differs from the input mesh (cleaned, remeshed), each input face gets
    the label of the closest face of the labelled mesh (exact closest point), voted over a few
    points of the face: ``input_labels.txt``.
    """

    Config = ExportConfig
    reads = ("mesh",)
    reads_optional = ("labels", "input_mesh")
    writes = ("files", "metrics")

    def run(self, state) -> None:
        import numpy as np

        from relupipe.atomic import write_lines
        from relupipe.colors import label_colors_u8
        from relupipe.errors import StageError
        from relupipe.io import write_mesh

        mesh = state.require("mesh")
        cfg = self.config
        labels = state.labels
        out = mesh.copy()
        face_colors = None
        info = {"mesh_file": cfg.filename, "vertices": mesh.n_vertices, "faces": mesh.n_faces}
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int64).reshape(-1)
            if len(labels) != mesh.n_faces:
                raise StageError(f"labels has {len(labels)} entries for {mesh.n_faces} faces", field="labels")
            out.face_attributes["label"] = labels
            face_colors = label_colors_u8(labels)
            if cfg.vertex_colors:
                out.vertex_attributes["color"] = label_colors_u8(vertex_labels(mesh, labels))
            info["label_counts"] = np.bincount(labels[labels >= 0], minlength=6).tolist()
        write_mesh(out, state.path(cfg.filename), face_colors=face_colors)
        if labels is not None and cfg.labels_file:
            write_lines(state.path(cfg.labels_file), labels)
            info["labels_file"] = cfg.labels_file
        inp = state.input_mesh
        if inp is not None and _differs(inp, mesh):
            in_labels = None
            if labels is not None and (cfg.input_labels_file or cfg.input_filename):
                in_labels = transfer_face_labels(mesh, labels, inp, cfg.samples_per_face)
                if cfg.input_labels_file:
                    write_lines(state.path(cfg.input_labels_file), in_labels)
                    info["input_labels_file"] = cfg.input_labels_file
                    info.update(input_labeling_report(inp, in_labels))
            if cfg.input_filename:
                im = inp.copy()
                colors = None
                if in_labels is not None:
                    im.face_attributes["label"] = in_labels
                    colors = label_colors_u8(in_labels)
                write_mesh(im, state.path(cfg.input_filename), face_colors=colors)
                info["input_file"] = cfg.input_filename
        state.metrics["export"] = info


def input_labeling_report(mesh, labels) -> dict:
    """Validity of the labels transferred to the input mesh (the labeling the user gets on their
    own mesh: a transfer can break what was valid on the remeshed one), as ``input_*`` keys."""
    from relupipe.charts import chart_graph, label_fidelity
    from relupipe.cut import cut_by_labels

    cut = cut_by_labels(mesh, labels).mesh
    graph = chart_graph(cut, cut.face_attributes["label"])
    v = graph.validity
    return {"input_valid": bool(graph.valid), "input_fidelity": float(label_fidelity(cut, cut.face_attributes["label"])),
            "input_n_charts": int(graph.n_charts), "input_n_corners": int(graph.n_corners),
            **{f"input_{k}": int(v[k]) for k in ("invalid_boundaries", "invalid_charts", "invalid_corners") if k in v}}


def vertex_labels(mesh, labels):
    """Per-vertex label: the label covering the largest area of the faces around the vertex."""
    import numpy as np

    labels = np.asarray(labels, dtype=np.int64)
    k = max(int(labels.max()) + 1, 1) if len(labels) else 1
    acc = np.zeros((mesh.n_vertices, k + 1))
    lab = np.where(labels >= 0, labels, k)
    for c in range(3):
        np.add.at(acc, (mesh.faces[:, c], lab), mesh.face_areas + 1e-300)
    out = acc.argmax(axis=1)
    return np.where(out == k, -1, out)


def _differs(a, b) -> bool:
    import numpy as np

    if a is b:
        return False
    return not (a.vertices.shape == b.vertices.shape and a.faces.shape == b.faces.shape
                and np.array_equal(a.faces, b.faces) and np.allclose(a.vertices, b.vertices))


def transfer_face_labels(source, labels, target, samples_per_face: int = 4):
    """Label of each face of ``target``: majority over points of the face of the label of the
    closest face of ``source`` (exact closest point, see ``closest_faces``). Ties go to the
    centroid's label.
    """
    import numpy as np

    labels = np.asarray(labels, dtype=np.int64)
    bary = [np.array([1 / 3, 1 / 3, 1 / 3])]
    if samples_per_face > 1:
        k = samples_per_face - 1
        rng = np.random.default_rng(0)
        fixed = [np.array([2 / 3, 1 / 6, 1 / 6]), np.array([1 / 6, 2 / 3, 1 / 6]), np.array([1 / 6, 1 / 6, 2 / 3])]
        extra = fixed[:k] + [w / w.sum() for w in rng.random((max(0, k - 3), 3)) + 0.05]
        bary += extra
    B = np.stack(bary)  # (S, 3)
    tri = target.vertices[target.faces]  # (M, 3, 3)
    pts = np.einsum("sk,mkd->msd", B, tri).reshape(-1, 3)
    fid = closest_faces(source.vertices, source.faces, pts)
    votes = labels[fid].reshape(len(target.faces), len(B))
    nl = max(int(labels.max()) + 1, 1)
    counts = np.zeros((len(votes), nl + 1))
    rows = np.repeat(np.arange(len(votes)), len(B))
    np.add.at(counts, (rows, np.where(votes.ravel() >= 0, votes.ravel(), nl)), 1.0)
    counts[np.arange(len(votes)), np.where(votes[:, 0] >= 0, votes[:, 0], nl)] += 0.5  # centroid breaks ties
    out = counts.argmax(axis=1)
    return np.where(out == nl, -1, out)


def closest_faces(vertices, faces, points, k: int = 16):
    """Index of the face of (vertices, faces) closest to each point, exactly.

    Candidates are the ``k`` faces with the nearest centroids (scipy KD-tree), measured
    exactly. A face outside the candidates is at least (k-th centroid distance - R) away,
    R the largest centroid-to-corner radius; where that bound does not rule them out, the
    point is retried with 4k candidates, and failing that against every face whose centroid
    lies within (best distance + R). trimesh's closest-point query is not used: it misses
    the closest face in near ties.
    """
    import numpy as np
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    tri = vertices[faces]
    cent = tri.mean(axis=1)
    radius = float(np.linalg.norm(tri - cent[:, None], axis=2).max()) if len(faces) else 0.0
    tree = cKDTree(cent)
    out = np.zeros(len(points), dtype=np.int64)
    best_d = np.zeros(len(points))
    todo = np.arange(len(points))
    for kk in (k, 4 * k):
        kk = min(kk, len(faces))
        dist_c, cand = tree.query(points[todo], k=kk)
        cand = np.asarray(cand).reshape(len(todo), kk)
        dist_c = np.asarray(dist_c).reshape(len(todo), kk)
        d2 = point_triangle_distance2(points[todo, None, :], tri[cand])  # (P, kk)
        rows = np.arange(len(todo))
        best = d2.argmin(axis=1)
        out[todo] = cand[rows, best]
        best_d[todo] = np.sqrt(d2[rows, best])
        if kk == len(faces):
            return out
        todo = todo[dist_c[:, -1] < best_d[todo] + radius]
        if len(todo) == 0:
            return out
    # every face that could still be closer, by the centroid bound
    lists = tree.query_ball_point(points[todo], best_d[todo] + radius * (1 + 1e-9))
    sizes = np.array([len(x) for x in lists])
    flat = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(sizes.sum()))
    pid = np.repeat(np.arange(len(todo)), sizes)
    d2 = point_triangle_distance2(points[todo][pid], tri[flat])
    order = np.lexsort((d2, pid))
    first = np.ones(len(order), dtype=bool)
    first[1:] = pid[order][1:] != pid[order][:-1]
    hit = order[first]
    better = d2[hit] < best_d[todo][pid[hit]] ** 2
    out[todo[pid[hit][better]]] = flat[hit][better]
    return out


def point_triangle_distance2(p, tri, chunk: int = 4096):
    """Squared distance from points ``p`` (P, 1 | k, 3) to triangles ``tri`` (P, k, 3, 3).

    Inside the triangle's prism: the distance to its plane; outside: the nearest of its three
    edges (clamped segment distance). Degenerate triangles reduce to their edges. Chunked
    over points to keep temporaries small.
    """
    import numpy as np

    p = np.asarray(p, dtype=np.float64)
    tri = np.asarray(tri, dtype=np.float64)
    if p.ndim == 2:  # one triangle per point
        return point_triangle_distance2(p[:, None], tri[:, None], chunk)[:, 0]
    out = np.empty(tri.shape[:2])
    for s in range(0, len(tri), chunk):
        pp, tt = p[s:s + chunk], tri[s:s + chunk]
        a, b, c = tt[:, :, 0], tt[:, :, 1], tt[:, :, 2]
        ab, ac, ap = b - a, c - a, pp - a
        n = np.cross(ab, ac)
        nn = (n * n).sum(-1)
        # barycentric coordinates of the projection
        d00 = (ab * ab).sum(-1)
        d01 = (ab * ac).sum(-1)
        d11 = (ac * ac).sum(-1)
        d20 = (ap * ab).sum(-1)
        d21 = (ap * ac).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            v = (d11 * d20 - d01 * d21) / nn
            w = (d00 * d21 - d01 * d20) / nn
            plane = (ap * n).sum(-1) ** 2 / nn
        inside = (nn > 0) & (v >= 0) & (w >= 0) & (v + w <= 1)
        best = np.full(out[s:s + chunk].shape, np.inf)
        for e0, e1 in ((a, b), (b, c), (c, a)):
            e = e1 - e0
            q = pp - e0
            ee = (e * e).sum(-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.clip(np.where(ee > 0, (q * e).sum(-1) / ee, 0.0), 0.0, 1.0)
            r = q - e * t[..., None]
            np.minimum(best, (r * r).sum(-1), out=best)
        out[s:s + chunk] = np.where(inside, plane, best)
    return out
