"""``graphcut``: per-face polycube labeling by alpha-expansion graph cut with Evocube's costs
(``relupipe.polycube.graphcut``)."""

from __future__ import annotations


import numpy as np
from pydantic import Field

from relupipe.polycube.graphcut import Backend, graphcut_labels
from relupipe.stage import Stage, StageConfig


class GraphcutConfig(StageConfig):
    fidelity: float = Field(3.0, ge=0, description="weight of the normal-fidelity data cost (Evocube: 3)")
    compactness: float = Field(1.0, ge=0, description="weight of the pairwise (compactness) cost (Evocube: 1)")
    data_sigma: float = Field(0.2, gt=0, description="width of the Gaussian data cost in n.axis - 1")
    pair_sigma: float = Field(0.25, gt=0, description="width of the Gaussian neighbour weight in n_p.n_q - 1")
    n_iter: int = Field(2, ge=-1, le=10_000, description="alpha-expansion sweeps (Evocube: 2; -1 until convergence)")
    count_pairs_twice: bool = Field(
        True, description="double pair weights as Evocube does (it sets each neighbour pair from both faces)")
    edge_length_weighting: bool = Field(
        False, description="multiply pair weights by edge length / mean edge length (Evocube: no)")
    scale: float = Field(100.0, gt=0, description="cost scale before integer truncation (Evocube: 100)")
    backend: Backend = Field(
        "maxflow", description="alpha-expansion's max-flow: maxflow (PyMaxflow, GPL) or gco (GCO v3, research-only "
                               "licence: pip install 'relupipe[gco]'); same energy, same labels")


class Graphcut(Stage):
    """Per-face polycube labeling by alpha-expansion graph cut with Evocube's costs."""

    Config = GraphcutConfig
    reads = ("mesh",)
    writes = ("labels",)

    def run(self, state) -> None:
        import time

        mesh = state.require("mesh")
        c = self.config
        t0 = time.perf_counter()
        labels = graphcut_labels(
            mesh, fidelity=c.fidelity, compactness=c.compactness, data_sigma=c.data_sigma,
            pair_sigma=c.pair_sigma, n_iter=c.n_iter, count_pairs_twice=c.count_pairs_twice,
            edge_length_weighting=c.edge_length_weighting, scale=c.scale, backend=c.backend)
        state.labels = labels
        state.extras["labels"] = labels  # for the labels initializer of the field
        state.metrics.setdefault("graphcut", {}).update(
            {"seconds": time.perf_counter() - t0, "faces": int(mesh.n_faces),
             "label_counts": np.bincount(labels, minlength=6).tolist(), "backend": c.backend})
