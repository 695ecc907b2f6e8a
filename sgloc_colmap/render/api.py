"""``rasterize``: one gsplat-shaped entry point in front of the ``torch``, ``cpu`` and ``cuda`` backends."""

from __future__ import annotations

import os
from typing import Any, Optional

import torch
from torch import Tensor

from ..errors import InputError
from . import backend_cpu, backend_cuda, backend_torch
from .projection import project_gaussians, tile_grid, tile_rects
from .sh import sh_to_rgb
from .validation import validate_inputs

BACKENDS = ("torch", "cpu", "cuda")
RASTERIZE_MODES = ("classic", "antialiased")
ENV_VAR = "SGLOC_RENDER_BACKEND"
_RASTERIZERS_2D = {"torch": backend_torch.rasterize_2d, "cpu": backend_cpu.rasterize_2d}


def select_backend(backend: Optional[str], device: torch.device) -> str:
    """Resolve the backend: the argument, else ``$SGLOC_RENDER_BACKEND``, else automatic.

    Automatic ("auto", also accepted as argument or environment value): "cuda" for CUDA tensors when gsplat
    imports, "cpu" for CPU tensors, "torch" otherwise (it runs on any device).
    """
    name = backend or os.environ.get(ENV_VAR) or "auto"
    if name == "auto":
        if device.type == "cuda" and backend_cuda.available():
            return "cuda"
        return "cpu" if device.type == "cpu" else "torch"
    if name not in BACKENDS:
        raise InputError(f"backend must be one of {BACKENDS} or 'auto', got {name!r} (argument or ${ENV_VAR})")
    if name == "cuda" and not (device.type == "cuda" and backend_cuda.available()):
        raise InputError(f"backend 'cuda' needs gsplat installed and CUDA tensors; tensors are on {device}")
    if name == "cpu" and device.type != "cpu":
        raise InputError(f"backend 'cpu' needs CPU tensors; tensors are on {device}")
    return name


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    sh_degree: Optional[int] = None,
    backgrounds: Optional[Tensor] = None,
    render_mode: str = "RGB",
    eps2d: float = 0.3,
    radius_clip: float = 0.0,
    tile_size: int = 16,
    absgrad: bool = False,
    rasterize_mode: str = "classic",
    backend: Optional[str] = None,
) -> tuple[Tensor, Tensor, dict[str, Any]]:
    """Render N 3D Gaussians into C pinhole cameras; differentiable w.r.t. all Gaussian parameters and viewmats.

    Conventions are gsplat's: ``viewmats`` world-to-camera, pixel (row i, column j) centred at (j + 0.5, i + 0.5)
    (COLMAP), 2D covariance low-passed by ``eps2d``, 3-sigma radii, ``alpha = min(0.99, o * exp(-0.5 d^T S^-1 d))``,
    Gaussians with alpha < 1/255 skipped, a pixel stops before its transmittance would drop to <= 1e-4.

    Args:
        means: [N, 3] world-space centres.
        quats: [N, 4] rotations, wxyz, need not be normalised.
        scales: [N, 3] linear (not log) standard deviations.
        opacities: [N] in [0, 1].
        colors: [N, D] or [C, N, D] features (any D), or [N, K, 3] SH coefficients when ``sh_degree`` is set
            (colour = max(SH(dir) + 0.5, 0), dir from the camera centre to the mean).
        viewmats: [C, 4, 4] world-to-camera.
        Ks: [C, 3, 3] intrinsics.
        width, height: image size in pixels.
        near_plane, far_plane: depth range kept.
        sh_degree: SH degree 0..3, or None for plain features.
        backgrounds: [C, D] colour behind the Gaussians, or None (black).
        render_mode: "RGB" (features), "D" (accumulated depth sum w_i z_i), "ED" (expected depth D / alpha),
            "RGB+D", "RGB+ED" (depth appended as the last channel).
        eps2d: low-pass variance added to the 2D covariances (pixels^2).
        radius_clip: Gaussians with a radius <= this many pixels are skipped.
        tile_size: tile edge in pixels.
        absgrad: also accumulate per-pixel absolute means2d gradients into ``meta["means2d"].absgrad`` (AbsGS).
        rasterize_mode: "classic", or "antialiased": gsplat's mode, Mip-Splatting's 2D mip filter (opacities scaled
            by ``sqrt(det(S) / det(S + eps2d I))`` of the 2D covariance S, so that a Gaussian smaller than a pixel
            does not turn into an ``eps2d``-wide blob at full opacity); ``meta["opacities"]`` are the scaled ones.
        backend: "torch", "cpu", "cuda", "auto" or None (``$SGLOC_RENDER_BACKEND``, else automatic).

    Returns:
        render_colors: [C, H, W, D'] with D' = D ("RGB"), 1 ("D", "ED") or D + 1 ("RGB+D", "RGB+ED").
        render_alphas: [C, H, W, 1].
        meta: dict with "means2d" [C, N, 2] (non-leaf: call ``.retain_grad()`` before backward for
            densification, see :func:`screen_space_grads`), "conics" [C, N, 3], "radii" [C, N] int32 (0 = culled),
            "depths" [C, N], "visible" [C, N] bool, "opacities" [C, N], "isect_offsets" [C, TH, TW] and
            "flatten_ids" [n_isects] (tile lists into the flattened [C * N] Gaussians), "gaussian_ids" (None:
            dense layout), "width", "height", "n_cameras", "tile_size", "tile_width", "tile_height", "backend".

    Raises:
        InputError (a ValueError): bad shapes, dtypes, devices, non-finite values or a singular viewmat.
    """
    validate_inputs(means, quats, scales, opacities, colors, viewmats, Ks, width, height, near_plane, far_plane,
                    sh_degree, backgrounds, render_mode, eps2d, radius_clip, tile_size)
    if rasterize_mode not in RASTERIZE_MODES:
        raise InputError(f"rasterize_mode must be one of {RASTERIZE_MODES}, got {rasterize_mode!r}")
    name = select_backend(backend, means.device)
    if name == "cuda":
        return backend_cuda.rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                      near_plane, far_plane, sh_degree, backgrounds, render_mode, eps2d, radius_clip,
                                      tile_size, absgrad, rasterize_mode)

    n_cams, n = viewmats.shape[0], means.shape[0]
    # The cpu backend's fused projection has no gradient to the cameras: a pose refinement projects with autograd.
    camera_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (viewmats, Ks))
    project = backend_cpu.project_gaussians if name == "cpu" and not camera_grad else project_gaussians
    proj = project(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d, radius_clip,
                   compensate=rasterize_mode == "antialiased")
    if sh_degree is not None:
        feats = sh_to_rgb(sh_degree, colors, means, proj.cam_centres)
    else:
        feats = colors.expand(n_cams, n, colors.shape[-1]) if colors.dim() == 2 else colors
    depth = proj.depths[..., None]
    if render_mode in ("D", "ED"):
        feats, backgrounds = depth, None  # gsplat renders depth over a zero background
    elif render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depth], dim=-1)
        if backgrounds is not None:
            backgrounds = torch.cat([backgrounds, backgrounds.new_zeros(n_cams, 1)], dim=-1)
    opacities_c = opacities[None].expand(n_cams, n)
    if proj.compensations is not None:
        opacities_c = opacities_c * proj.compensations

    absgrad_buf = None
    if absgrad:
        absgrad_buf = torch.zeros_like(proj.means2d).detach()
        proj.means2d.absgrad = absgrad_buf  # filled by the backward pass, as gsplat's means2d.absgrad
    tile_width, tile_height = tile_grid(width, height, tile_size)
    rects = tile_rects(proj.means2d.detach(), proj.radii, tile_size, tile_width, tile_height)
    render_colors, render_alphas, offsets, flatten_ids = _RASTERIZERS_2D[name](
        proj.means2d, proj.conics, feats.contiguous(), opacities_c.contiguous(), rects, proj.depths.detach(),
        width, height, tile_size, absgrad_buf)

    if backgrounds is not None:
        render_colors = render_colors + (1.0 - render_alphas) * backgrounds[:, None, None, :]
    if render_mode in ("ED", "RGB+ED"):
        expected = render_colors[..., -1:] / render_alphas.clamp(min=1e-10)
        render_colors = torch.cat([render_colors[..., :-1], expected], dim=-1)

    meta = {
        "means2d": proj.means2d,
        "conics": proj.conics,
        "radii": proj.radii,
        "depths": proj.depths,
        "visible": proj.radii > 0,
        "opacities": opacities_c,
        "isect_offsets": offsets[:-1].reshape(n_cams, tile_height, tile_width),
        "flatten_ids": flatten_ids,
        "gaussian_ids": None,
        "camera_ids": None,
        "width": width,
        "height": height,
        "n_cameras": n_cams,
        "tile_size": tile_size,
        "tile_width": tile_width,
        "tile_height": tile_height,
        "backend": name,
    }
    return render_colors, render_alphas, meta


def screen_space_grads(meta: dict[str, Any], absgrad: bool = False) -> Tensor:
    """Per-Gaussian screen-space gradient for densification, normalised as gsplat's ``DefaultStrategy``.

    Usage: call ``meta["means2d"].retain_grad()`` after :func:`rasterize` and before ``loss.backward()``; then
    ``screen_space_grads(meta).norm(dim=-1)`` [C, N] is what the trainer accumulates for Gaussians with
    ``meta["visible"]``. The pixel gradient is scaled by ``width / 2`` and ``height / 2`` (pixels to NDC) and by
    the number of cameras (losses are usually averaged over the batch).

    Args:
        meta: the dict returned by :func:`rasterize`.
        absgrad: use ``meta["means2d"].absgrad`` (rasterize(..., absgrad=True)) instead of ``.grad``.

    Returns:
        [C, N, 2] gradients.
    """
    means2d = meta["means2d"]
    grad = getattr(means2d, "absgrad", None) if absgrad else means2d.grad
    if grad is None:
        raise RuntimeError(
            "no means2d gradient: call meta['means2d'].retain_grad() before backward"
            + (" and rasterize(..., absgrad=True)" if absgrad else "")
        )
    scale = grad.new_tensor([meta["width"] / 2.0, meta["height"] / 2.0]) * meta["n_cameras"]
    return grad * scale
