"""Adam over named tensors, for the Gaussians and the identity classifier.

The arithmetic is ``torch.optim.Adam``'s single-tensor path (no weight decay, no amsgrad); the moments are kept
by parameter name, so that densification edits their rows as it edits the parameters'
(:meth:`sgloc_colmap.mapping.gaussians.GaussianModel.replace`). torch's optimizers import ``torch._dynamo`` when
they are made, a fixed cost of every map build that a map of a few views notices (docs/benchmarks.md, Mapping).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor


class Adam:
    """Adam (Kingma and Ba) with one learning rate per named tensor.

    Args:
        params: the tensors by name, read at every :meth:`step` (a caller may replace an entry, e.g. with more
            rows, and edit its moments in ``state`` to match).
        lrs: learning rate of each name to train (a subset of ``params``' names); :attr:`lr` may be changed
            between steps.
        betas, eps: as torch.optim.Adam's.

    ``state[name]`` holds ``step`` (int), ``exp_avg`` and ``exp_avg_sq`` (shaped as the tensor), made at its first
    gradient.
    """

    def __init__(self, params: dict[str, Tensor], lrs: dict[str, float], betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8):
        unknown = sorted(set(lrs) - set(params))
        if unknown:
            raise ValueError(f"learning rates for tensors that are not parameters: {unknown}")
        self.params, self.lr, self.betas, self.eps = params, dict(lrs), betas, eps
        self.state: dict[str, dict[str, Any]] = {}

    @torch.no_grad()
    def step(self) -> None:
        """One update of every tensor with a gradient."""
        beta1, beta2 = self.betas
        for name, lr in self.lr.items():
            param = self.params[name]
            grad = param.grad
            if grad is None:
                continue
            state = self.state.get(name)
            if state is None:
                state = self.state[name] = {"step": 0, "exp_avg": torch.zeros_like(param),
                                            "exp_avg_sq": torch.zeros_like(param)}
            state["step"] += 1
            t = state["step"]
            state["exp_avg"].lerp_(grad, 1 - beta1)
            state["exp_avg_sq"].mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
            denom = (state["exp_avg_sq"].sqrt() / math.sqrt(1 - beta2**t)).add_(self.eps)
            param.addcdiv_(state["exp_avg"], denom, value=-lr / (1 - beta1**t))

    def zero_grad(self) -> None:
        """Drop every tensor's gradient (torch's ``set_to_none=True``)."""
        for name in self.lr:
            self.params[name].grad = None

    def state_dict(self) -> dict[str, Any]:
        return {"lr": dict(self.lr), "betas": self.betas, "eps": self.eps,
                "state": {name: {k: v.clone() if isinstance(v, Tensor) else v for k, v in s.items()}
                          for name, s in self.state.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output, or a ``torch.optim.Adam`` state dict over the same tensors in the
        order of ``lrs`` (a checkpoint written with torch's optimizer)."""
        if "param_groups" in state:
            state = self._from_torch(state)
        self.lr, self.betas, self.eps = dict(state["lr"]), tuple(state["betas"]), state["eps"]
        self.state = {name: dict(s) for name, s in state["state"].items()}

    def _from_torch(self, state: dict[str, Any]) -> dict[str, Any]:
        names, groups = list(self.lr), state["param_groups"]
        lrs, moments = {}, {}
        for group in groups:
            for index in group["params"]:  # torch numbers the tensors in the order it was given them
                lrs[names[index]] = group["lr"]
                s = state["state"].get(index)
                if s is not None:
                    moments[names[index]] = {"step": int(s["step"]), "exp_avg": s["exp_avg"],
                                             "exp_avg_sq": s["exp_avg_sq"]}
        return {"lr": lrs, "betas": groups[0]["betas"], "eps": groups[0]["eps"], "state": moments}
