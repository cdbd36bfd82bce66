"""Contour alignment with fixed axis normals and learnable plane offsets (thesis 4.7.1).

``L = sum_pairs sum_e w_e (n . p_e + o)^2 / sum_e w_e`` over the soft edge crossings, with the
normals fixed from the pins' channel axes (``extras["channel_axes"]``, else the label axes) and
the offsets ``o`` an ``nn.Parameter`` returned by ``parameters()``, so the optimize stage steps
them with the field. Normals:

* ``bisector`` (default): one plane per channel pair, normal ``normalize(a_i - a_j)``; a
  boundary between the +X and +Y charts of a box (the line x = a, y = b) and of a sphere (the
  arc x = y) both lie in such a plane;
* ``channel``: the thesis's literal form, one plane per channel (normal ``a_c``, offset
  ``o_c``); a crossing of pair (i, j) is measured against the planes of i and j.

The offsets start at the weighted means of the first call. Options as for ``contour``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from relupipe.errors import StageError
from relupipe.state import LABEL_AXES

from relupipe.optim.contour_base import ContourLoss, ContourOptions


class PlaneOffsetsConfig(ContourOptions):
    normals: Literal["bisector", "channel"] = Field("bisector", description="bisector (per pair) | channel (per channel)")


class PlaneOffsets(ContourLoss):
    """Fixed axis normals, learnable plane offsets (an nn.Parameter optimized with the field)."""

    Config = PlaneOffsetsConfig

    def setup(self, ctx) -> None:
        import torch

        from relupipe.optim import contour as K

        mt = ctx.mesh
        c = ctx.pins.n_channels if ctx.pins is not None else len(LABEL_AXES)
        axes = ctx.extras.get("channel_axes") if ctx.extras else None
        if axes is None:
            if c != len(LABEL_AXES):
                raise StageError("plane_offsets needs extras['channel_axes'] (run the pins stage) for C != 6",
                                 field="losses")
            axes = LABEL_AXES
        axes = torch.as_tensor(np.asarray(axes, dtype=np.float32), device=mt.device)
        self.n_channels = c
        self.pairs = K.pair_index(c, mt.device)
        if self.config.normals == "bisector":
            n = axes[self.pairs[:, 0]] - axes[self.pairs[:, 1]]
            n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-12)
        else:
            n = axes / axes.norm(dim=1, keepdim=True).clamp_min(1e-12)
        self.n = n
        self.offsets = torch.nn.Parameter(torch.zeros(len(n), device=mt.device))
        self._initialized = False
        super().setup(ctx)

    def parameters(self) -> list:
        return [self.offsets]

    def report(self) -> dict:
        return {"normals": self.config.normals, "offsets": [round(float(x), 6) for x in self.offsets.detach().cpu()]}

    def contour_loss(self, f, pairs, ctx):
        import torch

        from relupipe.optim import contour as K

        cfg = self.config
        if f.shape[1] != self.n_channels:
            raise StageError(f"plane_offsets was set up for {self.n_channels} channels but the field has "
                             f"{f.shape[1]} (its axes come from the pins or extras['channel_axes'])",
                             field="losses")
        cr = K.Crossings.of(f, ctx, self.pairs, self.active, cfg)
        w = cr.w
        W = cr.per_pair(w)
        if cfg.normals == "bisector":
            proj = cr.project(self.n)  # n_p . p
            if not self._initialized:
                with torch.no_grad():
                    self.offsets.copy_(-cr.per_pair(w * proj) / (W + K.EPS))
                self._initialized = True
            r = proj + cr.pair_values(self.offsets)
            per_pair = cr.per_pair(w * r * r) / K.denominator(W, cfg)
        else:
            i, j = self.pairs[:, 0], self.pairs[:, 1]
            pi = cr.project(self.n[i])  # axis_i . p
            pj = cr.project(self.n[j])
            if not self._initialized:
                with torch.no_grad():
                    c = len(self.n)
                    num = torch.zeros(c, device=f.device).index_add(0, i, cr.per_pair(w * pi))
                    num = num.index_add(0, j, cr.per_pair(w * pj))
                    den = torch.zeros(c, device=f.device).index_add(0, i, W).index_add(0, j, W)
                    self.offsets.copy_(-num / (den + K.EPS))
                self._initialized = True
            ri = pi + cr.pair_values(self.offsets[i])
            rj = pj + cr.pair_values(self.offsets[j])
            per_pair = cr.per_pair(w * 0.5 * (ri * ri + rj * rj)) / K.denominator(W, cfg)
        return K.reduce_pairs(per_pair, cfg.reduction)
