"""Evaluate a two-region partition of a planar mesh (thesis 3.6), exactly.

Metrics (``state.metrics[<stage name>]``):

* ``positive_area_fraction``: area where the interpolated field is >= 0, over the total,
  from the exact pieces of every triangle (``relupipe.field.split_faces``);
* ``zero_set``: the zero set chained from its exact per-triangle segments
  (``relupipe.field.zero_set_components``): number of connected components, segments,
  length, ends on the domain boundary per component, closed or open;
* ``positive_components`` / ``negative_components``: connected pieces of {f >= 0} and
  {f < 0} (each piece inside a triangle contains a corner of its sign, so these are the
  components of the vertex graph restricted to one sign);
* ``single_curve``: the zero set is one open curve with both ends on the boundary, and
  ``separates_a_b``: moreover {f >= 0} is one piece containing A and {f < 0} one containing B;
* ``gradient_alignment``: the thesis's loss (hard crossing test, sum over adjacent crossing
  pairs, and its mean per pair) for the initial and the final field, and their ratio;
* ``pins``: the field at A, B, C, and whether they equal the pinned values exactly.

The initial field is ``state.extras["initial_field"]`` when a stage put it there; otherwise
it is recomputed the way ``optimize`` makes it (same registered initializer and options,
``state.rng(4)``), so set ``initializer``/``init_options`` here to match the optimize stage.

Files: ``surface.ply`` (the mesh with the field as vertex attribute ``field``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, field_validator

from relupipe.errors import StageError
from relupipe.stage import Stage, StageConfig, check_component


class Evaluate2DConfig(StageConfig):
    initializer: str | None = Field("thesis", description="initializer optimize used, to recompute the initial field (null: skip 'before')")
    init_options: dict[str, Any] = Field(default_factory=dict, description="its options, as given to optimize")
    init_salt: int = Field(4, description="rng salt optimize draws its initial field with (state.rng(salt))")

    @field_validator("initializer")
    @classmethod
    def _check_initializer(cls, value):
        check_component("initializer", value, None, type_loc=())
        return value

    @field_validator("init_options")
    @classmethod
    def _check_init_options(cls, value, info):
        if info.data.get("initializer"):  # absent: its own error is reported
            check_component("initializer", info.data["initializer"], value, options_loc=())
        return value
    write_mesh: bool = Field(True, description="write surface.ply with the field as a vertex attribute")


def gradient_alignment_value(mesh, f: np.ndarray) -> dict:
    """The thesis's gradient alignment (hard crossing test) of a scalar field: sum, pairs, mean."""
    from relupipe.field import face_crossings, face_gradients

    f = np.asarray(f, dtype=np.float64).reshape(-1)
    g = face_gradients(mesh.vertices[:, :2], mesh.faces, f)
    n = np.linalg.norm(g, axis=1, keepdims=True)
    ghat = g / np.sqrt(n * n + 1e-12)
    adj = mesh.face_adjacency
    c = face_crossings(mesh.faces, f)
    both = c[adj[:, 0]] & c[adj[:, 1]]
    d2 = ((ghat[adj[:, 0]] - ghat[adj[:, 1]]) ** 2).sum(1)
    total = float(d2[both].sum())
    pairs = int(both.sum())
    return {"sum": total, "pairs": pairs, "mean": total / pairs if pairs else 0.0,
            "crossing_faces": int(c.sum())}


def sign_components(mesh, f: np.ndarray) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Components of {f >= 0} and {f < 0}: counts and a component id per vertex (-1: other sign)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    E = mesh.edges
    n = mesh.n_vertices
    out = []
    for sign in (f >= 0, f < 0):  # the two sides, not mesh elements
        keep = sign[E[:, 0]] & sign[E[:, 1]]
        e = E[keep]
        g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        _, lab = connected_components(g, directed=False)
        comp = np.full(n, -1, dtype=np.int64)
        _, comp[sign] = np.unique(lab[sign], return_inverse=True)
        out.append((int(comp.max() + 1) if sign.any() else 0, comp))
    return out[0][0], out[1][0], out[0][1], out[1][1]


def evaluate_partition(mesh, f: np.ndarray, pins=None, named: dict | None = None) -> dict:
    """All metrics of the module docstring for the final field ``f`` (N,) (no 'before')."""
    from relupipe.field import positive_area_fraction, zero_set_components

    f = np.asarray(f, dtype=np.float64).reshape(-1)
    V2 = mesh.vertices[:, :2]
    frac = float(positive_area_fraction(V2, mesh.faces, f))
    zs = zero_set_components(V2, mesh.faces, f, mesh.edges, mesh.edge_faces)
    npos, nneg, cpos, cneg = sign_components(mesh, f)
    single = bool(zs["n_components"] == 1 and zs["boundary_ends"] == [2] and zs["max_degree"] <= 2)
    out: dict[str, Any] = {
        "positive_area_fraction": frac,
        "zero_set": {k: zs[k] for k in ("n_components", "n_segments", "length", "component_lengths",
                                         "boundary_ends", "is_closed", "max_degree")},
        "positive_components": npos,
        "negative_components": nneg,
        "single_curve": single,
        "gradient_alignment": gradient_alignment_value(mesh, f),
    }
    if pins is not None:
        vals = f[pins.vertices]
        want = pins.values[:, 0]
        names = list(named) if named else [f"pin{i}" for i in range(len(vals))]
        out["pins"] = {n: {"vertex": int(i), "value": float(v), "target": float(w)}
                       for n, i, v, w in zip(names, pins.vertices, vals, want)}
        out["pins_exact"] = bool(np.array_equal(vals, want))
        if named and {"A", "B"} <= set(named):
            a, b = named["A"], named["B"]
            out["separates_a_b"] = bool(single and npos == 1 and nneg == 1 and f[a] >= 0 and f[b] < 0)
    return out


class Evaluate2D(Stage):
    """Exact metrics of a 2D two-region partition: area fraction, zero-set components, alignment, pins."""

    Config = Evaluate2DConfig
    reads = ("mesh", "field")
    reads_optional = ("pins", "extras", "seed")
    writes = ("metrics", "files")

    def run(self, state) -> None:
        from relupipe import registry

        cfg = self.config
        mesh, field = state.require("mesh", "field")
        field = np.asarray(field, dtype=np.float64)
        if field.ndim == 2 and field.shape[1] != 1:
            raise StageError(f"needs a one-channel field, got {field.shape[1]} channels", field="field")
        f = field.reshape(-1)
        if len(f) != mesh.n_vertices:
            raise StageError(f"field has {len(f)} values for {mesh.n_vertices} vertices", field="field")
        pins = state.pins
        named = state.extras.get("pins2d")
        m = evaluate_partition(mesh, f, pins, named)
        f0 = state.extras.get("initial_field")
        source = "extras"
        if f0 is None and cfg.initializer and pins is not None:
            init_cls = registry.resolve(cfg.initializer, "initializer")
            init = init_cls(init_cls.Config.model_validate(cfg.init_options))
            f0 = init(mesh, pins, rng=state.rng(cfg.init_salt), extras=state.extras)
            source = f"recomputed ({cfg.initializer}, rng salt {cfg.init_salt})"
        if f0 is not None:
            f0 = np.asarray(f0, dtype=np.float64).reshape(-1)
            before = gradient_alignment_value(mesh, f0)
            after = m["gradient_alignment"]
            m["gradient_alignment"] = {
                "before": before, "after": after, "initial_field": source,
                "ratio_sum": before["sum"] / after["sum"] if after["sum"] > 0 else float("inf"),
                "ratio_mean": before["mean"] / after["mean"] if after["mean"] > 0 else float("inf"),
            }
            m["initial_positive_area_fraction"] = evaluate_partition(mesh, f0)["positive_area_fraction"]
            m["initial_zero_set_components"] = evaluate_partition(mesh, f0)["zero_set"]["n_components"]
        state.metrics[self.name] = m
        if cfg.write_mesh:
            from relupipe.io import write_mesh

            out = mesh.copy()
            out.vertex_attributes["field"] = f
            write_mesh(out, state.path("surface.ply"))
