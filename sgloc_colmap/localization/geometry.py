"""Geometry of the fine stage: lifting keypoints with rendered depth, projecting, se(3) pose increments.

Pixel convention (COLMAP): the centre of the top-left pixel is (0.5, 0.5), so ``u = fx X / Z + cx`` with the
calibration matrix of ``sgloc_colmap.io.intrinsics_matrix`` gives keypoint coordinates directly. Poses are
``cam_from_world`` [4, 4].
"""

from __future__ import annotations

import numpy as np
import pycolmap
import torch
from torch import Tensor

from ..io import rotation_angle


def sample_bilinear(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` [H, W] at ``points`` [N, 2] (COLMAP px, clamped to the image) -> [N]."""
    h, w = image.shape
    x = np.clip(points[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(points[:, 1] - 0.5, 0.0, h - 1.0)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(h - 2, 0))
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


def liftable(points: np.ndarray, depth: np.ndarray, alpha: np.ndarray, min_alpha: float,
             max_depth_jump: float) -> np.ndarray:
    """[N] bool: keypoints whose rendered depth can be trusted.

    The render must be opaque at the keypoint's pixel, and the depth must be smooth over its 3x3 neighbourhood:
    at occlusion edges the expected depth blends foreground and background into a point on neither.
    """
    h, w = depth.shape
    col = np.clip(np.floor(points[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(points[:, 1]).astype(np.int64), 0, h - 1)
    ok = alpha[row, col] >= min_alpha
    lo, hi = np.full(len(points), np.inf), np.zeros(len(points))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            d = depth[np.clip(row + dr, 0, h - 1), np.clip(col + dc, 0, w - 1)]
            lo, hi = np.minimum(lo, d), np.maximum(hi, d)
    return ok & (lo > 0) & (hi - lo <= max_depth_jump * np.maximum(lo, 1e-12))


def lift(points: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """World points [N, 3] of keypoints ``points`` [N, 2] (COLMAP px) of a render with z-depth ``depth`` [H, W]
    (pinhole ``K`` [3, 3], ``cam_from_world`` [4, 4] of the render)."""
    z = sample_bilinear(depth, points)
    x = (points[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (points[:, 1] - K[1, 2]) / K[1, 1] * z
    cam = np.stack([x, y, z], axis=1)
    rot, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return (cam - t) @ rot  # R^T (X_cam - t), row-wise


def project_through(points3D: np.ndarray, cam_from_world: np.ndarray, camera: pycolmap.Camera,
                    min_depth: float = 1e-9) -> np.ndarray:
    """Pixels [N, 2] of world points ``points3D`` [N, 3] in ``camera`` (a pycolmap.Camera, any model) at
    ``cam_from_world`` [4, 4]; inf for a point not at least ``min_depth`` in front of the camera."""
    cam = np.asarray(points3D, np.float64).reshape(-1, 3) @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    pixels = np.full((len(cam), 2), np.inf)
    front = cam[:, 2] > min_depth
    if front.any():
        pixels[front] = np.asarray(camera.img_from_cam(cam[front], check_cheirality=False), np.float64).reshape(-1, 2)
    return pixels


def project(points: Tensor, cam_from_world: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points [N, 3] -> (pixels [N, 2] COLMAP px, depths [N]); differentiable in the pose."""
    cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = cam[:, 2]
    uv = cam[:, :2] / z.clamp(min=1e-6)[:, None] * torch.stack([K[0, 0], K[1, 1]]) + torch.stack([K[0, 2], K[1, 2]])
    return uv, z


def skew(w: Tensor) -> Tensor:
    """[3] -> [3, 3] cross-product matrix."""
    zero = torch.zeros((), dtype=w.dtype, device=w.device)
    return torch.stack([torch.stack([zero, -w[2], w[1]]), torch.stack([w[2], zero, -w[0]]),
                        torch.stack([-w[1], w[0], zero])])


def rotation_exp(w: Tensor) -> Tensor:
    """Rodrigues' formula, [3] axis-angle -> [3, 3]; smooth at 0 (its gradient there is the identity map)."""
    theta2 = (w * w).sum()
    theta = torch.sqrt(theta2 + 1e-24)
    small = theta2 < 1e-8
    # Taylor expansions below 1e-4 rad avoid 0/0 in the gradient
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-24))
    k = skew(w)
    return torch.eye(3, dtype=w.dtype, device=w.device) + a * k + b * (k @ k)


def apply_increment(xi: Tensor, base: Tensor, pivot_depth: float = 0.0) -> Tensor:
    """The pose ``base`` [4, 4] moved by xi = (rho [3], w [3]), both in its camera frame.

    Camera coordinates become ``X' = R(w) (X - p) + p + rho`` with the pivot ``p = (0, 0, pivot_depth)``: w turns
    the camera about a point on its optical axis and rho moves it along its own axes. With the pivot at the
    scene's depth, rho shifts the image of the scene and w mostly changes its perspective. Turning about the
    camera centre instead (``pivot_depth=0``), a small turn and a sideways move shift the image alike, a narrow
    valley of the loss that gradient descent with per-coordinate steps (Adam) crosses slowly.
    """
    rot = rotation_exp(xi[3:])
    pivot = torch.zeros(3, dtype=base.dtype, device=base.device)
    pivot[2] = pivot_depth
    top = torch.cat([rot @ base[:3, :3], (rot @ (base[:3, 3] - pivot) + pivot + xi[:3])[:, None]], dim=1)
    return torch.cat([top, base[3:]], dim=0)


def pose_change(a: np.ndarray, b: np.ndarray, scale: float) -> float:
    """Rotation angle (radians) plus camera-centre distance / ``scale`` between two poses [4, 4]."""
    angle = float(np.radians(rotation_angle(a, b)))
    ca, cb = -a[:3, :3].T @ a[:3, 3], -b[:3, :3].T @ b[:3, 3]
    return angle + float(np.linalg.norm(ca - cb)) / max(scale, 1e-12)
