"""Adaptive density control (3DGS): clone / split by accumulated screen-space gradient, prune, opacity reset,
all within a budget on the number of Gaussians.

- clone: Gaussians with a mean gradient >= threshold and a largest scale <= percent_dense * extent are copied;
- split: larger ones are replaced by two samples from themselves, with scales divided by 1.6;
- prune: opacity < min_opacity, and (after the first opacity reset) Gaussians larger than max_screen_size
  pixels in a view or max_world_size * extent in the world;
- budget: when clone + split would exceed ``max_gaussians``, only the largest gradients are densified.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from kornia.geometry.conversions import quaternion_to_rotation_matrix
from torch import Tensor

from ..render import screen_space_grads
from .config import MappingConf
from .gaussians import GaussianModel


@dataclass
class DensifyStats:
    cloned: int = 0
    split: int = 0
    pruned: int = 0


class DensityControl:
    """Per-Gaussian statistics between densification steps and the steps themselves."""

    def __init__(self, num: int, device: torch.device | str = "cpu"):
        self.grad_sum = torch.zeros(num, device=device)
        self.count = torch.zeros(num, device=device)
        self.max_radii = torch.zeros(num, device=device)

    def accumulate(self, meta: dict, ids: Tensor, absgrad: bool = False, pixel_scale: float = 1.0) -> None:
        """Add one view's screen-space gradients (call after backward, with the rendered ``ids`` [M]; ``absgrad``:
        the absolute ones, from a render made with ``absgrad=True``). ``pixel_scale``: the view's pixels per pixel
        of the render, for renders below the view's resolution (radii are compared in the views' pixels)."""
        grads = screen_space_grads(meta, absgrad).norm(dim=-1)[0]
        radii = meta["radii"][0].float() * pixel_scale
        visible = radii > 0
        rows = ids[visible]
        self.grad_sum.index_add_(0, rows, grads[visible])
        self.count.index_add_(0, rows, torch.ones_like(rows, dtype=torch.float32))
        self.max_radii[rows] = torch.maximum(self.max_radii[rows], radii[visible])

    def reset(self, num: int) -> None:
        self.__init__(num, self.grad_sum.device)

    def step(self, model: GaussianModel, conf: MappingConf, prune_large: bool, generator: torch.Generator,
             densify: bool = True) -> DensifyStats:
        """Densify (when ``densify``) then prune; resets the statistics."""
        stats = DensifyStats()
        if densify:
            self._densify(model, conf, generator, stats)
        with torch.no_grad():
            opacities = torch.sigmoid(model.params["opacities"])
            prune = opacities < conf.min_opacity
            if prune_large:
                big_world = torch.exp(model.params["scales"]).max(dim=-1).values > conf.max_world_size * model.extent
                prune |= (self.max_radii > conf.max_screen_size) | big_world
            if bool(prune.all()):  # never prune everything: keep the most opaque Gaussian
                prune[opacities.argmax()] = False
        stats.pruned = int(prune.sum())
        if stats.pruned:
            model.replace(keep=~prune)
        self.reset(len(model))
        return stats

    def _densify(self, model: GaussianModel, conf: MappingConf, generator: torch.Generator,
                 stats: DensifyStats) -> None:
        grads = self.grad_sum / self.count.clamp(min=1)
        candidates = grads >= conf.densify_grad_threshold
        room = conf.max_gaussians - len(model)
        if room <= 0 or not bool(candidates.any()):
            return
        if int(candidates.sum()) > room:  # budget: keep the largest gradients (each adds one Gaussian)
            top = torch.topk(torch.where(candidates, grads, torch.full_like(grads, -1.0)), room).indices
            candidates = torch.zeros_like(candidates)
            candidates[top] = True
        with torch.no_grad():
            p = model.params
            large = torch.exp(p["scales"]).max(dim=-1).values > conf.percent_dense * model.extent
            clone, split = candidates & ~large, candidates & large
            new = {name: value.detach()[clone] for name, value in p.items()}
            if bool(split.any()):
                halves = split_gaussians({name: value.detach()[split] for name, value in p.items()}, generator)
                new = {name: torch.cat([new[name], halves[name]]) for name in new}
        stats.cloned, stats.split = int(clone.sum()), int(split.sum())
        model.replace(keep=~split, append=new)
        # Rows as the model's: kept ones, then the new ones (not seen yet).
        self.max_radii = torch.cat([self.max_radii[~split], self.max_radii.new_zeros(len(new["means"]))])

    def state_dict(self) -> dict:
        return {"grad_sum": self.grad_sum, "count": self.count, "max_radii": self.max_radii}

    def load_state_dict(self, state: dict) -> None:
        self.grad_sum, self.count, self.max_radii = state["grad_sum"], state["count"], state["max_radii"]


def split_gaussians(params: dict[str, Tensor], generator: torch.Generator, n: int = 2) -> dict[str, Tensor]:
    """Replace each Gaussian by ``n`` samples of its own distribution with scales / (0.8 n) (3DGS).

    Args:
        params: raw parameters of the Gaussians to split ([M, ...] each).
    Returns:
        raw parameters of the n * M new Gaussians.
    """
    scales = torch.exp(params["scales"])
    rot = quaternion_to_rotation_matrix(torch.nn.functional.normalize(params["quats"], dim=-1))  # wxyz
    offsets = torch.randn(n, *scales.shape, generator=generator).to(scales) * scales  # [n, M, 3] local
    means = params["means"][None] + torch.einsum("mij,nmj->nmi", rot, offsets)
    out = {name: value[None].expand(n, *value.shape).reshape(n * value.shape[0], *value.shape[1:])
           for name, value in params.items()}
    out["means"] = means.reshape(-1, 3)
    out["scales"] = out["scales"] - math.log(0.8 * n)
    return out


def reset_opacities(model: GaussianModel, ceiling: float = 0.01) -> None:
    """3DGS opacity reset: clamp every opacity to at most ``ceiling`` (Adam moments of opacity zeroed)."""
    with torch.no_grad():
        logits = model.params["opacities"]
        capped = torch.minimum(logits, torch.full_like(logits, math.log(ceiling / (1 - ceiling))))
    model.replace(reset={"opacities": capped})
