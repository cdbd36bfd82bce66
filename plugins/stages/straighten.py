"""``straighten``: move each boundary onto its least-squares plane where that costs little fidelity.

A valid labeling's boundaries follow where the normal turns from one axis to the next, or
the mesh edges of a per-face labeling: on an organic shape they wander. For each boundary
component between charts A and B (of the per-face labels' chart graph), the field in a band
of ``rings`` vertex rings on both sides is set to the signed distance to a plane (channel A
minus channel B = 2 h, h the distance over the band's width, clipped to [-1, 1]; the other
channels -1), so the field's cut there is the plane's section, straight inside the
triangles. Two planes are tried: the least-squares plane of the boundary's points and, for a
boundary between two corners, the plane through both corners that fits the rest best (the
band stops short of the corners, so only that one keeps the whole boundary planar); the
cheaper one is used. The band holds only vertices of A and B (not those
at a corner); a boundary already planar (RMS under 0.1% of the mean edge) is left alone;
where the plane leaves the band, the band is widened by ``rings`` rings up to three
times, and a boundary whose plane leaves even that is not tried.

Each boundary is tried alone on the faces its band touches: the fidelity it costs (area
weighted n . axis of the cut, over the mesh area) against the planarity it gains (RMS
distance of its points there to their plane, over the bbox diagonal). The ones that cost at
most ``max_cost`` fidelity per unit of RMS gained are applied together and the mesh is cut
again (the boundaries stage's cut options, ``snap`` at least ``snap``: the polycube squashes
sliver sub-faces). The result is kept only if it is a valid, conforming labeling with the
same charts and boundaries; if it is not, each half is tried in turn (then each quarter...),
in order of fidelity per planarity, so every boundary that does not break the labeling is kept
at a few cuts per one that does. With none left, the input stays.

With a field, the whole mesh is cut again (the field is unchanged away from the bands; the
larger ``snap`` there only moves boundary points that were within it of a vertex). Without
one (a labeling cut along its edges) the bands start from the labels' tie field, and only the
faces they touch are cut (``cut_where``): the other faces keep their labels exactly, since a
tie field loses one-face-wide strips; ``field`` stays unset, as no field's cut is the result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from relupipe.stage import Stage, StageConfig


class StraightenConfig(StageConfig):
    rings: int = Field(2, ge=1, le=6, description="band half-width in vertex rings (widened by as many up to 3 "
                                                  "times when the plane leaves the band); the plane's distance "
                                                  "is scaled by the band's rings times the mean edge length")
    max_cost: float = Field(0.15, ge=0, description="fidelity given up per unit of boundary RMS (over the bbox "
                                                    "diagonal) gained, at most, for a boundary to be straightened")
    snap: float = Field(0.05, ge=0, le=0.2, description="edge points closer than this fraction of their edge to a "
                                                        "vertex become that vertex (at least the cut options' snap): "
                                                        "no sliver sub-faces for the polycube to squash")


def _plane_rms(points: np.ndarray) -> float:
    if len(points) < 3:
        return 0.0
    x = points - points.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(x.T @ x / len(x))[0], 0.0)))


def _fidelity_and_rms(res, normals: np.ndarray, la: int, lb: int) -> tuple[float, float]:
    """Area-weighted sum of n . axis over a cut (``normals`` of its input faces), and the RMS
    of its A/B boundary points."""
    from relupipe.state import LABEL_AXES

    fid = float(np.sum(res.region_area[:, :6] * (normals @ LABEL_AXES.T)))
    cut = res.mesh
    lab = np.asarray(cut.face_attributes["label"], dtype=np.int64)
    ef = cut.edge_faces
    inner = (ef >= 0).all(axis=1)
    f0, f1 = ef[inner, 0], ef[inner, 1]
    pair = np.zeros(len(ef), dtype=bool)
    pair[inner] = (lab[f0] == la) & (lab[f1] == lb) | (lab[f0] == lb) & (lab[f1] == la)
    return fid, _plane_rms(cut.vertices[np.unique(cut.edges[pair])])


def cut_part(mesh, field: np.ndarray, where: np.ndarray, options: dict, grow: bool = True):
    """The cut of the faces ``where`` alone, as a mesh of their own: (``CutResult``, that mesh,
    ``where``, its faces' ids, its vertices' ids). With ``grow``, ``where`` first grows over
    every edge to the other faces that the field's cut puts a point on."""
    from relupipe.cut import cut_by_field
    from relupipe.mesh import Mesh

    n = mesh.n_vertices
    e, ef = mesh.edges, mesh.edge_faces
    where = where.copy()
    while True:
        idx = np.flatnonzero(where)
        used, local = np.unique(mesh.faces[idx], return_inverse=True)
        part = Mesh(mesh.vertices[used], local.reshape(-1, 3))
        res = cut_by_field(part, field[used], **options)
        if not grow:
            break
        inside = np.where(ef >= 0, where[np.maximum(ef, 0)], False)
        rim = np.flatnonzero((inside[:, 0] != inside[:, 1]) & (ef >= 0).all(axis=1))
        pts = res.vertex_key[res.vertex_kind == 1, 1]
        hit = np.sort(used[part.edges[pts]], axis=1)
        crossed = rim[np.isin(e[rim, 0] * n + e[rim, 1], hit[:, 0] * n + hit[:, 1])]
        if not len(crossed):
            break
        where[ef[crossed].ravel()] = True
    return res, part, where, idx, used


def cut_where(mesh, field: np.ndarray, labels: np.ndarray, where: np.ndarray, options: dict):
    """A cut by the field on the faces ``where``, the other faces whole with their ``labels``:
    a ``relupipe.cut.CutResult`` of the whole mesh, and the faces cut. ``where`` grows over
    every edge to the other faces that the field's cut puts a point on, so the parts meet.
    The keys of the new points (``vertex_key``) name the cut part's edges and faces."""
    from relupipe.cut import CutResult, count_nonconforming, cut_by_labels
    from relupipe.mesh import Mesh

    n = mesh.n_vertices
    res, _, where, idx, used = cut_part(mesh, field, where, options)
    whole = cut_by_labels(mesh, labels)  # the faces left whole, and the mesh vertices' keys
    sub = res.mesh
    kind = np.asarray(res.vertex_kind)
    new = np.flatnonzero(kind != 0)
    to_global = np.empty(sub.n_vertices, dtype=np.int64)
    to_global[kind == 0] = used[res.vertex_key[kind == 0, 1]]
    to_global[new] = n + np.arange(len(new))
    rest = np.flatnonzero(~where)
    faces = np.concatenate([mesh.faces[rest], to_global[sub.faces]])
    label = np.concatenate([labels[rest], sub.face_attributes["label"]])
    parent = np.concatenate([rest, idx[sub.face_attributes["parent"]]])
    cut = Mesh(np.concatenate([mesh.vertices, sub.vertices[new]]), faces,
               vertex_attributes={"kind": np.concatenate([np.zeros(n, np.int64), kind[new]])},
               face_attributes={"label": label, "parent": parent}, name=f"{mesh.name}_cut")
    face_labels = whole.face_labels
    face_labels[idx] = res.face_labels
    region_area = whole.region_area
    region_area[idx] = res.region_area
    key = np.concatenate([whole.vertex_key, res.vertex_key[new]])
    return CutResult(mesh=cut, vertex_kind=key[:, 0], vertex_key=key, face_labels=face_labels,
                     region_area=region_area, nonconforming_edges=count_nonconforming(mesh, cut)), where

@dataclass
class Band:
    """The band of one boundary: its vertices, their plane values h in [-1, 1], the two labels."""

    index: int  # the boundary, in the per-face labels' chart graph
    vertices: np.ndarray
    h: np.ndarray
    la: int
    lb: int


def boundary_bands(mesh, labels: np.ndarray, graph, rings: int, widen: int = 3) -> list[Band]:
    """One band per boundary whose plane stays inside it (see the module docstring); a band
    the plane leaves is widened by ``rings`` rings at a time, up to ``widen`` times as wide."""
    from plugins.stages.repair import ring_grow

    V = mesh.n_vertices
    fc = graph.face_chart
    # charts each vertex touches: count of distinct (vertex, chart) pairs
    keys = np.unique(mesh.faces.ravel().astype(np.int64) * (fc.max() + 1) + np.repeat(fc, 3))
    n_touch = np.bincount(keys // (fc.max() + 1), minlength=V)
    B = graph.boundaries

    def band_of(b, vb, normal, centre, r, touch_a, touch_b, seeds, allowed) -> Band | None:
        near = np.zeros(mesh.n_faces, dtype=bool)
        near[ring_grow(mesh, seeds, allowed, r)] = True
        mark = np.zeros(V, dtype=bool)
        mark[mesh.faces[near].ravel()] = True
        mark &= (touch_a.astype(np.int64) + touch_b) == n_touch
        band = np.flatnonzero(mark)
        if not len(band):
            return None
        side = touch_a[band].astype(np.float64) - touch_b[band]
        d = (mesh.vertices[band] - centre) @ normal
        if np.sum(d * side) < 0:
            d = -d
        h = np.clip(d / (r * mesh.mean_edge_length), -1.0, 1.0)
        # the band's rim (vertices also on faces outside it) must stay on its own side
        rim = np.zeros(V, dtype=bool)
        rim[mesh.faces[mark[mesh.faces].any(axis=1) & ~near].ravel()] = True
        on_rim = rim[band] & (side != 0)
        if np.any(np.sign(h[on_rim]) != side[on_rim]):
            return None
        la, lb = (int(l) for l in B.labels[b])
        return Band(b, band, h, la, lb)

    bands = []
    for b in range(len(B)):
        vb = B.vertices[B.offsets[b]:B.offsets[b + 1]]
        if B.axis[b] < 0 or len(vb) < 3:
            continue
        p = mesh.vertices[vb]
        centre = p.mean(axis=0)
        lam, vec = np.linalg.eigh((p - centre).T @ (p - centre) / len(p))
        if lam[0] <= (1e-3 * mesh.mean_edge_length) ** 2:  # planar already
            continue
        if lam[1] < (0.1 * mesh.mean_edge_length) ** 2:  # a straight line: the plane holds the normals too
            normal = np.cross(vec[:, 2], mesh.vertex_normals[vb].sum(axis=0))
            normal /= max(np.linalg.norm(normal), 1e-300)
        else:
            normal = vec[:, 0]
        planes = [(normal, centre)]
        if not B.closed[b]:  # also the plane through both ends (corners) that fits the rest best
            t = p[-1] - p[0]
            t /= max(np.linalg.norm(t), 1e-300)
            q = (p - p[0]) - np.outer((p - p[0]) @ t, t)
            w, u = np.linalg.eigh(q.T @ q)
            u = u[:, np.argsort(np.abs(u.T @ t))[:2]]  # the two directions across the chord
            n2 = u[:, np.argmin(np.einsum("ij,jk,ik->i", u.T, q.T @ q, u.T))]
            planes.append((n2, p[0]))
        ca, cb = B.charts[b]
        touch_a = np.zeros(V, dtype=bool)
        touch_a[mesh.faces[fc == ca].ravel()] = True
        touch_b = np.zeros(V, dtype=bool)
        touch_b[mesh.faces[fc == cb].ravel()] = True
        at = np.zeros(V, dtype=bool)
        at[vb] = True
        seeds = np.flatnonzero(at[mesh.faces].any(axis=1))
        allowed = (fc == ca) | (fc == cb)
        for n_, c_ in planes:
            for r in range(rings, widen * rings + 1, rings):
                band = band_of(b, vb, n_, c_, r, touch_a, touch_b, seeds, allowed)
                if band is not None:
                    bands.append(band)
                    break
    return bands


def apply_bands(field: np.ndarray, bands: list[Band]) -> np.ndarray:
    """The field with every band's plane values (where bands overlap, the lowest value wins)."""
    if not bands:
        return field.copy()
    cand = np.full(field.shape, np.inf)
    for band in bands:
        np.minimum.at(cand, (band.vertices, np.full(len(band.vertices), band.la)), band.h + 1 - np.abs(band.h))
        np.minimum.at(cand, (band.vertices, np.full(len(band.vertices), band.lb)), -band.h + 1 - np.abs(band.h))
    touched = np.isfinite(cand).any(axis=1)
    out = field.copy()
    out[touched] = np.where(np.isfinite(cand[touched]), cand[touched], -1.0)
    return out


def score_bands(mesh, field: np.ndarray, labels: np.ndarray, bands: list[Band], options: dict,
                has_field: bool) -> np.ndarray:
    """(K, 2) fidelity change and RMS change (over the diagonal) of each band applied alone, on
    the faces its band touches (cut as a part: the cut of a face depends on its own corners)."""
    from relupipe.cut import cut_by_labels

    out = np.zeros((len(bands), 2))
    normals = mesh.face_normals
    for k, band in enumerate(bands):
        at = np.zeros(mesh.n_vertices, dtype=bool)
        at[band.vertices] = True
        after, part, where, idx, _ = cut_part(mesh, apply_bands(field, [band]), at[mesh.faces].any(axis=1), options)
        if has_field:  # the input's own cut of those faces
            before = cut_part(mesh, field, where, options, grow=False)[0]
        else:  # the labels, whole faces
            before = cut_by_labels(part, labels[idx])
        fb = _fidelity_and_rms(before, normals[idx], band.la, band.lb)
        fa = _fidelity_and_rms(after, normals[idx], band.la, band.lb)
        out[k] = [(fa[0] - fb[0]) / mesh.area, (fa[1] - fb[1]) / mesh.bbox_diagonal]
    return out


class Straighten(Stage):
    """Set the field to each boundary's plane distance near it, where that costs little fidelity."""

    Config = StraightenConfig
    reads = ("mesh", "labels")
    reads_optional = ("field", "cut_mesh", "extras")
    writes = ("field", "cut_mesh", "boundaries", "labels", "extras", "metrics", "files")

    def run(self, state) -> None:
        from plugins.initializers.labels import field_from_labels
        from plugins.stages.boundaries import adopt_cut
        from relupipe.charts import chart_graph, labeling_metrics
        from relupipe.cut import cut_by_field
        from relupipe.errors import StageError

        cfg = self.config
        mesh, labels = state.require("mesh", "labels")
        labels = np.asarray(labels, dtype=np.int64)
        if len(labels) != mesh.n_faces:
            raise StageError(f"labels has {len(labels)} entries for {mesh.n_faces} faces",
                             stage=state.current_stage, field="labels")
        cut = state.cut_mesh
        if cut is None or "label" not in cut.face_attributes:
            raise StageError("needs a cut (run the boundaries stage first)", stage=state.current_stage,
                             field="cut_mesh")
        has_field = state.field is not None
        if has_field:
            field = np.asarray(state.field, dtype=np.float64)
        else:
            field = field_from_labels(mesh, labels, C=6, smooth=0, ties=True)
        options = dict(state.extras.get("cut_options", {}))
        options["snap"] = max(options.get("snap", 0.0), cfg.snap)
        graph0 = chart_graph(cut, cut.face_attributes["label"])
        m0 = labeling_metrics(cut, cut.face_attributes["label"], graph0)
        report = {"fidelity_before": m0["fidelity"], "planarity_before": m0["planarity_rms_mean"]}
        if not graph0.valid:
            report.update(tried=0, straightened=0, reason="the input cut is not a valid labeling")
            state.metrics[self.name] = report
            return

        bands = boundary_bands(mesh, labels, chart_graph(mesh, labels), cfg.rings)
        score = score_bands(mesh, field, labels, bands, options, has_field)
        dfid, drms = score[:, 0], score[:, 1]
        good = (drms < 0) & (-dfid <= cfg.max_cost * -drms)
        order = np.argsort(dfid / np.minimum(drms, -1e-300))  # least fidelity per planarity first
        seen: set[int] = set()  # one plane per boundary: the first (cheapest) one
        chosen = []
        for k in order:
            if good[k] and bands[k].index not in seen:
                seen.add(bands[k].index)
                chosen.append(bands[k])
        report.update(tried=len(bands), accepted=len(chosen))

        n_cuts = 0
        last = None  # the cut of the last set found valid: the set grow returns

        def attempt(bands):
            nonlocal n_cuts
            n_cuts += 1
            f = apply_bands(field, bands)
            if has_field:  # the field is unchanged away from the bands
                res = cut_by_field(mesh, f, **options)
            else:  # away from the bands the labels stay exact (a tie field loses one-face strips)
                at = np.zeros(mesh.n_vertices, dtype=bool)
                at[np.concatenate([band.vertices for band in bands])] = True
                res = cut_where(mesh, f, labels, at[mesh.faces].any(axis=1), options)[0]
            graph = chart_graph(res.mesh, res.mesh.face_attributes["label"])
            same = (len(graph.chart_label) == len(graph0.chart_label)
                    and len(graph.boundaries) == len(graph0.boundaries))
            return (f, res, graph) if graph.valid and same and res.nonconforming_edges == 0 else None

        def grow(kept: list, more: list) -> list:
            """``kept`` and as many of ``more`` as keep the cut valid, in order: all at once, or
            each half in turn (a few cuts per band that breaks it)."""
            nonlocal last
            if not more:
                return kept
            res = attempt(kept + more)
            if res is not None:
                last = res
                return kept + more
            if len(more) == 1:
                return kept
            kept = grow(kept, more[:len(more) // 2])
            return grow(kept, more[len(more) // 2:])

        chosen = grow([], chosen)
        report.update(cuts=n_cuts, straightened=len(chosen))
        if last is not None:
            f, res, graph = last
            m1 = labeling_metrics(res.mesh, res.mesh.face_attributes["label"], graph)
            report.update(fidelity_after=m1["fidelity"], planarity_after=m1["planarity_rms_mean"])
            if has_field:  # without one, the cut is no field's: the labels' away from the bands
                state.field = f.astype(np.float32)
            adopt_cut(state, res, graph)
        state.metrics[self.name] = report
