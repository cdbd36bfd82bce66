"""``feature_smoothness``: field smoothness that is cheap to cut across sharp edges.

    L = sum_e w_e ||F_i - F_j||^2 / sum_e w_e,   w_e = max(floor, exp(-0.5 ((n_p . n_q - 1) / sigma)^2))

over mesh edges (i, j) with faces p and q on their two sides: the PolyCut / Evocube
neighbour weight (sigma 0.25), 1 on flat regions and about exp(-8) across a right-angle
edge, so the field may change there and boundaries settle on sharp features. Boundary edges
get weight 1. Dividing by the weight sum keeps the value independent of the resolution's
edge count; the field's own scale (values of order 1) makes it independent of the mesh size.
"""

from __future__ import annotations

from pydantic import Field

from relupipe.loss import Loss
from relupipe.stage import StageConfig


class FeatureSmoothnessConfig(StageConfig):
    sigma: float = Field(0.25, gt=0, description="width of the Gaussian weight in n_p.n_q - 1")
    floor: float = Field(0.0, ge=0, le=1, description="smallest edge weight")


def edge_weights(mt, sigma: float = 0.25, floor: float = 0.0):
    """(E,) PolyCut/Evocube weight of every mesh edge from its two faces' normals."""
    import torch

    from relupipe.polycube.graphcut import neighbour_weight

    w = neighbour_weight(mt.mesh.edge_normal_cos, sigma)  # edge_normal_cos is 1 on boundary edges
    return torch.clamp(torch.as_tensor(w, dtype=mt.dtype, device=mt.device), min=floor)


class FeatureSmoothness(Loss):
    """Edge-weighted ||F_i - F_j||^2 with weights that vanish across sharp dihedral edges."""

    Config = FeatureSmoothnessConfig

    def __call__(self, field, ctx):
        import torch

        from relupipe.field.ops import edge_difference_operator, edge_energy

        mt = ctx.mesh
        f = field if field.ndim == 2 else field[:, None]
        with torch.autocast(device_type=f.device.type, enabled=False):
            f = f.float() if f.dtype in (torch.float16, torch.bfloat16) else f
            key = ("edge_B", "feature_smoothness", self.config.sigma, self.config.floor, f.dtype)
            if key not in mt.cache:
                w = edge_weights(mt, self.config.sigma, self.config.floor)
                mt.cache[key] = edge_difference_operator(mt.n_vertices, mt.edges, w / w.sum().clamp_min(1e-30),
                                                         dtype=f.dtype)
            return edge_energy(f, *mt.cache[key])
