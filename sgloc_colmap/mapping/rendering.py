"""Render activated Gaussians (colour, expected depth, alpha and identity channels) into one pinhole view.

Colour and identity go through one rasterization: the SH colours are evaluated here and the D identity
channels are appended as plain features, with the depth as the last channel ("RGB+ED"). Gaussians that surely
miss the view are culled first (a cheap conservative test on the centre and the largest scale), so that the
rasterizer's per-Gaussian work scales with what the view sees, not with the map.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..render import rasterize
from ..render.sh import sh_to_rgb
from .gaussians import Splats


def frustum_cull(means: Tensor, radii: Tensor, viewmat: Tensor, K: Tensor, width: int, height: int,
                 near_plane: float = 0.01, near_fraction: float = 0.0) -> Tensor:
    """Indices of the Gaussians whose bounding sphere may reach the image (conservative).

    Args:
        means: [N, 3]; radii: [N] world-space radii (3 x the largest standard deviation).
        viewmat: [4, 4] world-to-camera; K: [3, 3].
        near_fraction: also cull the Gaussians whose centre is nearer than this fraction of the median depth of
            the centres in view (0: off), see :func:`render`.
    Returns:
        [M] int64 indices, increasing.
    """
    with torch.no_grad():
        means_c = means @ viewmat[:3, :3].T.to(means) + viewmat[:3, 3].to(means)
        z = means_c[:, 2]
        front = z > near_plane
        z_safe = torch.where(front, z, torch.ones_like(z))
        fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        u, v = means_c[:, 0] / z_safe, means_c[:, 1] / z_safe
        # Footprint half-width in tangent space: r / z, stretched by up to 1 + tan^2 off the axis, plus the
        # rasterizer's low-pass (3 sqrt(0.3) px) and ceil: 3 pixels.
        reach = radii / z_safe * (1.0 + u * u + v * v) + 3.0 / min(fx, fy)
        inside = ((u + reach > -cx / fx) & (u - reach < (width - cx) / fx)
                  & (v + reach > -cy / fy) & (v - reach < (height - cy) / fy))
        keep = front & inside
        if near_fraction > 0 and bool(keep.any()):
            keep &= z > near_fraction * z[keep].median()
        return torch.nonzero(keep).squeeze(1)


def render(
    splats: Splats,
    viewmat: Tensor,
    K: Tensor,
    width: int,
    height: int,
    sh_degree: int,
    background: Tensor | None = None,
    with_identity: bool = False,
    backend: str | None = None,
    ids: Tensor | None = None,
    rasterize_mode: str = "classic",
    near_fraction: float = 0.0,
    absgrad: bool = False,
) -> dict[str, Any]:
    """Render one view.

    Pixel convention: COLMAP / gsplat, pixel (row i, column j) is centred at (j + 0.5, i + 0.5) in K's frame.

    Args:
        splats: the Gaussians (``splats.identity`` is needed when ``with_identity``).
        viewmat: [4, 4] world-to-camera (may require grad: the pose gradient flows).
        K: [3, 3] pinhole intrinsics.
        width, height: image size in pixels.
        sh_degree: SH degree in use (<= the degree of ``splats.sh``).
        background: [3] colour behind the Gaussians (None: black); identity channels have a zero background.
        with_identity: also render the identity channels.
        backend: renderer backend (None: automatic).
        ids: [M] when the caller culled already: ``splats`` are then just those Gaussians and ``ids`` their rows
            in the map (returned as "ids"); None: cull here (:func:`frustum_cull`).
        rasterize_mode: "classic" or "antialiased" (the 2D mip filter, see :func:`sgloc_colmap.render.rasterize`).
        near_fraction: leave out the Gaussians nearer to the camera than this fraction of the median depth of
            those in view (0: none; ignored with ``ids``). A map has Gaussians in the free space between the
            paths of its training views that none of them saw from close by; a camera off those paths (a query's)
            can sit right behind one, and it covers the render.
        absgrad: also accumulate the absolute screen-space gradients (``meta["means2d"].absgrad``, AbsGS).

    Returns:
        dict with "rgb" [H, W, 3] (not clamped), "depth" [H, W] (expected depth, 0 where nothing was hit),
        "alpha" [H, W], "identity" [H, W, D] or None, "meta" (the rasterizer's, for densification) and "ids" [M]
        (the Gaussians given to the rasterizer: the rows of meta's per-Gaussian tensors).
    """
    if ids is None:
        ids = frustum_cull(splats.means, 3.0 * splats.scales.amax(dim=-1), viewmat, K, width, height,
                           near_fraction=near_fraction)
        splats = splats.subset(ids, identity=with_identity)
    viewmats = viewmat[None].to(splats.means)
    cam_centres = torch.linalg.inv(viewmats)[:, :3, 3]
    rgb = sh_to_rgb(sh_degree, splats.sh, splats.means, cam_centres)  # [1, N, 3]
    feats = torch.cat([rgb, splats.identity[None].to(rgb)], dim=-1) if with_identity else rgb
    backgrounds = None
    if background is not None:
        backgrounds = torch.zeros(1, feats.shape[-1], dtype=feats.dtype, device=feats.device)
        backgrounds[0, :3] = background
    colors, alphas, meta = rasterize(
        splats.means, splats.quats, splats.scales, splats.opacities, feats, viewmats, K[None].to(splats.means),
        width, height, backgrounds=backgrounds, render_mode="RGB+ED", backend=backend, rasterize_mode=rasterize_mode,
        absgrad=absgrad,
    )
    out = colors[0]
    depth = out[..., -1]
    return {
        "rgb": out[..., :3],
        "depth": torch.where(alphas[0, ..., 0] > 1e-6, depth, torch.zeros_like(depth)),
        "alpha": alphas[0, ..., 0],
        "identity": out[..., 3:-1] if with_identity else None,
        "meta": meta,
        "ids": ids,
    }
