"""Rendering a map at a candidate pose, as numpy arrays for matching and comparing (no gradients)."""

from __future__ import annotations

import numpy as np
import pycolmap
import torch

from ..mapping import SplatMap


def render_numpy(splat_map: SplatMap, cam_from_world: np.ndarray, camera: pycolmap.Camera,
                 backend: str | None = None, near_fraction: float = 0.0) -> dict[str, np.ndarray]:
    """Render ``splat_map`` at ``cam_from_world`` [4, 4] into the pinhole ``camera``, without the Gaussians nearer
    than ``near_fraction`` of the median depth of those in view (:meth:`SplatMap.render`).

    Returns:
        {"rgb": [H, W, 3] float32 in [0, 1], "depth": [H, W] z-depth (0 where empty), "alpha": [H, W]}.
    """
    with torch.no_grad():
        out = splat_map.render(np.asarray(cam_from_world, dtype=np.float32), camera, identity=False, backend=backend,
                               near_fraction=near_fraction)
    return {key: out[key].cpu().numpy() for key in ("rgb", "depth", "alpha")}


def psnr(image: np.ndarray, reference: np.ndarray) -> float:
    """PSNR in dB of two images in [0, 1] of the same shape (over all pixels; 100 dB when identical)."""
    mse = float(np.mean((np.asarray(image, np.float64) - np.asarray(reference, np.float64)) ** 2))
    return 100.0 if mse < 1e-10 else -10.0 * float(np.log10(mse))
