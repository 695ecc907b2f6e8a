"""Spatial sampling of camera poses at a fixed interval, and membership in axis-aligned cubes.

Cubes are axis-aligned in the world frame and centred on a camera centre; a point on a face is inside.
"""

from __future__ import annotations

import numpy as np


def camera_centre(cam_from_world: np.ndarray) -> np.ndarray:
    """[3] world position of a camera with pose ``cam_from_world`` [4, 4] (or [3, 4]): -R^T t."""
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


def camera_extent(centres: np.ndarray) -> float:
    """Diagonal of the bounding box of camera centres [N, 3] (metres; 0 for one camera)."""
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(centres.max(0) - centres.min(0))) if len(centres) else 0.0


def sample_positions(centres: np.ndarray, interval: float) -> np.ndarray:
    """Greedy sampling at a fixed spatial interval, in the given order.

    A centre is kept when it lies at least ``interval`` from every centre kept before it, so kept centres are
    pairwise >= ``interval`` apart and every centre lies within ``interval`` of a kept one.

    Args:
        centres: [N, 3] camera centres.
    Returns:
        [S] int64 indices into ``centres``, increasing.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    kept: list[int] = []
    for i, centre in enumerate(centres):
        if not kept or np.linalg.norm(centres[kept] - centre, axis=1).min() >= interval:
            kept.append(i)
    return np.asarray(kept, dtype=np.int64)


def cube_membership(points: np.ndarray, centres: np.ndarray, side: float) -> np.ndarray:
    """[N, S] bool: point n lies in the cube of side ``side`` centred on centre s.

    Args:
        points: [N, 3]; centres: [S, 3].
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 1, 3)
    centres = np.asarray(centres, dtype=np.float64).reshape(1, -1, 3)
    return np.all(np.abs(points - centres) <= side / 2, axis=-1)


def assign_to_cubes(points: np.ndarray, centres: np.ndarray, side: float) -> np.ndarray:
    """[N] int64 index of the cube that contains each point, the nearest centre on ties; -1 in none.

    Args:
        points: [N, 3]; centres: [S, 3].
    """
    inside = cube_membership(points, centres, side)
    distance = np.linalg.norm(np.asarray(points, np.float64)[:, None] - np.asarray(centres, np.float64)[None], axis=-1)
    distance = np.where(inside, distance, np.inf)
    best = distance.argmin(axis=1) if distance.shape[1] else np.zeros(len(distance), np.int64)
    return np.where(inside.any(axis=1), best, -1).astype(np.int64)
