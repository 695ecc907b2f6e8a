"""Input checks for :func:`sgloc_colmap.render.rasterize`.

Every problem raises :class:`sgloc_colmap.errors.InputError` (a ``ValueError``) that names the argument and the
expected shape, so that bad input never reaches a native kernel.
"""

from __future__ import annotations

import math
import numbers
from typing import Optional

import torch
from torch import Tensor

from ..errors import InputError

RENDER_MODES = ("RGB", "D", "ED", "RGB+D", "RGB+ED")
MAX_SH_DEGREE = 3
FLOAT_DTYPES = (torch.float32, torch.float64)


def _shape(t: Tensor) -> str:
    return "[" + ", ".join(str(s) for s in t.shape) + "]"


def _check_tensor(name: str, t: object, expected: str, ndim: Optional[int] = None) -> Tensor:
    if not isinstance(t, Tensor):
        raise InputError(f"{name} must be a torch.Tensor of shape {expected}, got {type(t).__name__}")
    if ndim is not None and t.dim() != ndim:
        raise InputError(f"{name} must have shape {expected}, got {_shape(t)}")
    return t


def _check_finite(name: str, t: Tensor, expected: str) -> None:
    # A finite sum means finite elements, and one reduction costs a fifth of the elementwise test; that test only
    # decides when the sum is not finite (a NaN / inf, or finite values whose sum overflows).
    if t.numel() and not math.isfinite(float(t.detach().sum())) and not bool(torch.isfinite(t).all()):
        raise InputError(f"{name} (shape {expected}) contains non-finite values (NaN or inf)")


def validate_inputs(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    near_plane: float,
    far_plane: float,
    sh_degree: Optional[int],
    backgrounds: Optional[Tensor],
    render_mode: str,
    eps2d: float,
    radius_clip: float,
    tile_size: int,
) -> None:
    """Raise ``InputError`` (a ``ValueError``) naming the first bad argument and its expected shape."""
    _check_tensor("means", means, "[N, 3]", 2)
    n = means.shape[0]
    if means.shape[1] != 3:
        raise InputError(f"means must have shape [N, 3], got {_shape(means)}")
    if means.dtype not in FLOAT_DTYPES:
        raise InputError(f"means must be float32 or float64, got {means.dtype}")
    dtype, device = means.dtype, means.device

    _check_tensor("viewmats", viewmats, "[C, 4, 4]", 3)
    c = viewmats.shape[0]
    expected = {
        "quats": (quats, (n, 4), "[N, 4]"),
        "scales": (scales, (n, 3), "[N, 3]"),
        "opacities": (opacities, (n,), "[N]"),
        "viewmats": (viewmats, (c, 4, 4), "[C, 4, 4]"),
        "Ks": (Ks, (c, 3, 3), "[C, 3, 3]"),
    }
    for name, (t, shape, text) in expected.items():
        _check_tensor(name, t, text, len(shape))
        if tuple(t.shape) != shape:
            raise InputError(f"{name} must have shape {text} with N={n}, C={c}, got {_shape(t)}")
    if c == 0:
        raise InputError("viewmats must have shape [C, 4, 4] with C >= 1, got C=0")

    if sh_degree is None:
        _check_tensor("colors", colors, "[N, D] or [C, N, D]")
        ok = (colors.dim() == 2 and colors.shape[0] == n) or (colors.dim() == 3 and colors.shape[:2] == (c, n))
        if not ok or colors.shape[-1] < 1:
            raise InputError(
                f"colors must have shape [N, D] or [C, N, D] with N={n}, C={c}, D>=1, got {_shape(colors)}")
    else:
        if not isinstance(sh_degree, int) or not 0 <= sh_degree <= MAX_SH_DEGREE:
            raise InputError(f"sh_degree must be an int in 0..{MAX_SH_DEGREE} or None, got {sh_degree!r}")
        _check_tensor("colors", colors, "[N, K, 3] (SH coefficients)", 3)
        k_min = (sh_degree + 1) ** 2
        if colors.shape[0] != n or colors.shape[2] != 3 or colors.shape[1] < k_min:
            raise InputError(
                f"colors must have shape [N, K, 3] with N={n}, K>={k_min} SH coefficients for sh_degree={sh_degree}, "
                f"got {_shape(colors)}"
            )

    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors,
               "viewmats": viewmats, "Ks": Ks}
    if backgrounds is not None:
        d = 3 if sh_degree is not None else colors.shape[-1]
        _check_tensor("backgrounds", backgrounds, f"[C, D] = [{c}, {d}]", 2)
        if tuple(backgrounds.shape) != (c, d):
            raise InputError(f"backgrounds must have shape [C, D] = [{c}, {d}], got {_shape(backgrounds)}")
        tensors["backgrounds"] = backgrounds
    for name, t in tensors.items():
        if t.dtype != dtype:
            raise InputError(f"{name} must have the dtype of means ({dtype}), got {t.dtype}")
        if t.device != device:
            raise InputError(f"{name} must be on the device of means ({device}), got {t.device}")

    shapes = {"means": "[N, 3]", "quats": "[N, 4]", "scales": "[N, 3]", "opacities": "[N]",
              "colors": "[N, D]" if sh_degree is None else "[N, K, 3]", "viewmats": "[C, 4, 4]", "Ks": "[C, 3, 3]",
              "backgrounds": "[C, D]"}
    for name, t in tensors.items():
        _check_finite(name, t, shapes[name])
    if n and bool(((opacities < 0) | (opacities > 1)).any()):
        raise InputError("opacities (shape [N]) must lie in [0, 1] (activated, not logits)")
    det = torch.linalg.det(viewmats.detach().double())
    if not bool((det.abs() > 1e-12).all()):
        raise InputError("viewmats (shape [C, 4, 4], world-to-camera) must be invertible; got a singular matrix")

    if render_mode not in RENDER_MODES:
        raise InputError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
    for name, value in (("width", width), ("height", height), ("tile_size", tile_size)):
        if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < 1:
            raise InputError(f"{name} must be a positive int, got {value!r}")
    if not 0 < near_plane < far_plane:
        raise InputError(f"need 0 < near_plane < far_plane, got near_plane={near_plane}, far_plane={far_plane}")
    if eps2d < 0 or radius_clip < 0:
        raise InputError(f"eps2d and radius_clip must be >= 0, got eps2d={eps2d}, radius_clip={radius_clip}")
