"""Adam / AdamW steps written out (the arithmetic of ``torch.optim``'s single-tensor path).

``torch.optim``'s optimizers import ``torch._dynamo`` on first use (their methods are wrapped
to be skipped by the compiler): 3.5-9 s of a run's wall time on a loaded box, more than the
sphere's whole optimization. These few tensor operations per parameter are all the loop needs.
"""

from __future__ import annotations

import torch


class Adam:
    """Adam (``decoupled``: AdamW) over ``params``; ``lr`` is read from ``param_groups[0]``
    at every step (the loop sets it from its schedule). ``param_groups`` is also what
    ``torch.amp.GradScaler`` reads to unscale the gradients."""

    def __init__(self, params, lr: float, betas=(0.9, 0.999), eps: float = 1e-8, weight_decay: float = 0.0,
                 decoupled: bool = True) -> None:
        self.params = list(params)
        self.param_groups = [{"params": self.params, "lr": float(lr)}]
        self.beta1, self.beta2 = (float(b) for b in betas)
        self.eps, self.weight_decay, self.decoupled = float(eps), float(weight_decay), decoupled
        self.steps = [0] * len(self.params)  # per parameter: one without a gradient is not stepped
        self.moments = [(torch.zeros_like(p), torch.zeros_like(p)) for p in self.params]

    def zero_grad(self, set_to_none: bool = True) -> None:
        for p in self.params:
            if set_to_none:
                p.grad = None
            elif p.grad is not None:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        lr, b1, b2 = self.param_groups[0]["lr"], self.beta1, self.beta2
        for k, (p, (m, v)) in enumerate(zip(self.params, self.moments)):
            g = p.grad
            if g is None:
                continue
            self.steps[k] += 1
            step_size = lr / (1 - b1 ** self.steps[k])
            bias2_sqrt = (1 - b2 ** self.steps[k]) ** 0.5
            if self.weight_decay != 0:
                if self.decoupled:
                    p.mul_(1 - lr * self.weight_decay)
                else:
                    g = g.add(p, alpha=self.weight_decay)
            m.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(m, (v.sqrt() / bias2_sqrt).add_(self.eps), value=-step_size)
