"""Gaussian parameters: initialisation from COLMAP points, activations, Adam with the 3DGS learning rates.

Parameters are stored as in the INRIA implementation (the ``.ply`` layout follows from them):
``means`` [N, 3], ``sh0`` [N, 1, 3] and ``shN`` [N, K-1, 3] SH coefficients, ``opacities`` [N] logits,
``scales`` [N, 3] log standard deviations, ``quats`` [N, 4] wxyz (normalised on use), ``identity`` [N, D]
Gaussian Grouping identity encodings (rendered as they are, no SH).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ..render.filters import apply_smoothing_filter_3d
from .config import MappingConf
from .optim import Adam

SH_C0 = 0.28209479177387814
PARAM_NAMES = ("means", "sh0", "shN", "opacities", "scales", "quats", "identity")


def rgb_to_sh(rgb: Tensor) -> Tensor:
    """Degree-0 SH coefficient of a colour in [0, 1] (the renderer adds 0.5 back)."""
    return (rgb - 0.5) / SH_C0


def sh_to_rgb0(sh0: Tensor) -> Tensor:
    """View-independent colour of degree-0 coefficients, clipped to [0, 1]."""
    return (sh0 * SH_C0 + 0.5).clamp(0.0, 1.0)


@dataclass
class Splats:
    """Activated Gaussians, ready for :func:`sgloc_colmap.mapping.rendering.render`.

    means [N, 3], quats [N, 4] wxyz unit, scales [N, 3] linear, opacities [N] in [0, 1], sh [N, K, 3],
    identity [N, D] or None.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    opacities: Tensor
    sh: Tensor
    identity: Tensor | None

    def __len__(self) -> int:
        return self.means.shape[0]

    def subset(self, ids: Tensor, identity: bool = True) -> Splats:
        """The Gaussians ``ids`` [M] (differentiable gather); without their identities unless ``identity``."""
        return Splats(self.means[ids], self.quats[ids], self.scales[ids], self.opacities[ids], self.sh[ids],
                      self.identity[ids] if identity and self.identity is not None else None)


def activate(params: dict[str, Tensor], filter_3d: Tensor | None = None) -> Splats:
    """Splats from raw parameters (log scales, opacity logits, unnormalised quaternions; "identity" optional),
    convolved with the 3D smoothing filter ``filter_3d`` [N] when given."""
    scales, opacities = torch.exp(params["scales"]), torch.sigmoid(params["opacities"])
    if filter_3d is not None:
        scales, opacities = apply_smoothing_filter_3d(scales, opacities, filter_3d.to(scales))
    return Splats(means=params["means"], quats=torch.nn.functional.normalize(params["quats"], dim=-1), scales=scales,
                  opacities=opacities, sh=torch.cat([params["sh0"], params["shN"]], dim=1),
                  identity=params.get("identity"))


def nearest_neighbor_scales(xyz: np.ndarray, k: int = 3) -> np.ndarray:
    """Per-point RMS distance to its k nearest neighbours (3DGS' initial isotropic scale).

    Args:
        xyz: [N, 3] points.
    Returns:
        [N] distances, floored at 1e-7 (duplicated points).
    """
    k = min(k, len(xyz) - 1)
    if k < 1:
        return np.ones(len(xyz))
    dist, _ = cKDTree(xyz).query(xyz, k=k + 1)
    return np.sqrt(np.maximum((dist[:, 1:] ** 2).mean(axis=1), 1e-14))


def init_params(xyz: np.ndarray, rgb: np.ndarray, conf: MappingConf, generator: torch.Generator) -> dict[str, Tensor]:
    """Parameters of one Gaussian per point.

    Args:
        xyz: [N, 3] positions; rgb: [N, 3] colours in [0, 1].
        conf: sh_degree, init_opacity, init_scale_neighbors, identity_dim are used.
        generator: seeds the identity encodings (random, to break the symmetry between instances).
    Returns:
        dict of float32 tensors named as ``PARAM_NAMES``.
    """
    n = len(xyz)
    scale = nearest_neighbor_scales(xyz, conf.init_scale_neighbors)
    num_rest = (conf.sh_degree + 1) ** 2 - 1
    quats = torch.zeros(n, 4)
    quats[:, 0] = 1.0
    return {
        "means": torch.as_tensor(xyz, dtype=torch.float32),
        "sh0": rgb_to_sh(torch.as_tensor(rgb, dtype=torch.float32))[:, None, :],
        "shN": torch.zeros(n, num_rest, 3),
        "opacities": torch.full((n,), math.log(conf.init_opacity / (1 - conf.init_opacity))),
        "scales": torch.as_tensor(np.log(scale), dtype=torch.float32)[:, None].repeat(1, 3),
        "quats": quats,
        "identity": rgb_to_sh(torch.rand(n, conf.identity_dim, generator=generator)),
    }


def scene_extent(camera_centres: np.ndarray) -> float:
    """3DGS' ``cameras_extent``: 1.1 x the largest distance of a camera centre from their mean ([C, 3])."""
    centre = camera_centres.mean(axis=0)
    radius = float(np.linalg.norm(camera_centres - centre, axis=1).max()) if len(camera_centres) else 0.0
    return 1.1 * radius if radius > 0 else 1.0


def exponential_lr(step: int, lr_init: float, lr_final: float, max_steps: int) -> float:
    """Log-linear interpolation from lr_init (step 0) to lr_final (max_steps), as 3DGS' position schedule."""
    t = min(max(step / max(max_steps, 1), 0.0), 1.0)
    return math.exp(math.log(lr_init) * (1 - t) + math.log(lr_final) * t)


class GaussianModel:
    """Trainable Gaussians: parameters, one Adam (:class:`.optim.Adam`) with a learning rate per parameter, and the
    position-LR schedule.

    Densification replaces parameters through :meth:`replace`, which keeps Adam's moments aligned with the rows.
    """

    def __init__(self, params: dict[str, Tensor], conf: MappingConf, extent: float):
        self.conf = conf
        self.extent = extent
        self.params = {name: torch.nn.Parameter(params[name].contiguous()) for name in PARAM_NAMES}
        # [N] standard deviations of Mip-Splatting's 3D filter (not trained: set from the training views after
        # every change of the rows); None: no filter
        self.filter_3d: Tensor | None = None
        lrs = self.base_lrs()
        self.optimizer = Adam(self.params, {name: lrs[name] for name in PARAM_NAMES}, eps=1e-15)

    def base_lrs(self) -> dict[str, float]:
        c = self.conf
        return {"means": c.position_lr_init * self.extent, "sh0": c.feature_lr, "shN": c.feature_lr / 20.0,
                "opacities": c.opacity_lr, "scales": c.scaling_lr, "quats": c.rotation_lr, "identity": c.identity_lr}

    def __len__(self) -> int:
        return self.params["means"].shape[0]

    def update_lr(self, step: int) -> float:
        """Set the position learning rate of ``step``; returns it."""
        c = self.conf
        lr = exponential_lr(step, c.position_lr_init * self.extent, c.position_lr_final * self.extent, c.iterations)
        self.optimizer.lr["means"] = lr
        return lr

    def splats(self, with_identity: bool = True, ids: Tensor | None = None) -> Splats:
        """Activated (differentiable) view of the parameters, of all Gaussians or of the rows ``ids`` only
        (activating only what a view sees keeps the per-iteration cost off the map size), through the 3D smoothing
        filter when the model has one (``filter_3d``)."""
        names = [k for k in PARAM_NAMES if with_identity or k != "identity"]
        p = {k: self.params[k] if ids is None else self.params[k][ids] for k in names}
        filter_3d = None if self.filter_3d is None else self.filter_3d if ids is None else self.filter_3d[ids]
        return activate(p, filter_3d)

    def replace(self, keep: Tensor | None = None, append: dict[str, Tensor] | None = None,
                reset: dict[str, Tensor] | None = None) -> None:
        """Edit the rows of every parameter, keeping Adam's state consistent.

        Args:
            keep: [N] bool, rows to keep (their moments are kept too).
            append: new rows per parameter name (all names), appended after the kept rows with zero moments.
            reset: new values for whole parameters (same shape), whose moments are zeroed (opacity reset).
        """
        for name in PARAM_NAMES:
            state = self.optimizer.state.get(name)
            value = self.params[name].detach()
            if reset is not None and name in reset:
                value = reset[name].to(value)
                if state is not None:
                    state["exp_avg"].zero_()
                    state["exp_avg_sq"].zero_()
            if keep is not None:
                value = value[keep]
                if state is not None:
                    state["exp_avg"], state["exp_avg_sq"] = state["exp_avg"][keep], state["exp_avg_sq"][keep]
            if append is not None:
                extra = append[name].detach().to(value)
                value = torch.cat([value, extra])
                if state is not None:
                    zeros = torch.zeros_like(extra)
                    state["exp_avg"] = torch.cat([state["exp_avg"], zeros])
                    state["exp_avg_sq"] = torch.cat([state["exp_avg_sq"], zeros])
            self.params[name] = torch.nn.Parameter(value.contiguous())

    def state_dict(self) -> dict:
        return {"params": {k: v.detach().clone() for k, v in self.params.items()},
                "optimizer": self.optimizer.state_dict(), "extent": self.extent}

    @classmethod
    def from_state_dict(cls, state: dict, conf: MappingConf) -> GaussianModel:
        model = cls(state["params"], conf, state["extent"])
        model.optimizer.load_state_dict(state["optimizer"])
        return model
