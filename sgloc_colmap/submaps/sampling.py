"""Sampling of camera poses at a fixed spatial (and angular) interval, membership in axis-aligned cubes, and the
assignment of poses to submaps.

Cubes are axis-aligned in the world frame and centred on a camera centre; a point on a face is inside. A pose's
heading is its viewing direction, the camera's z axis in the world; angles between headings are in degrees.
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


def viewing_direction(cam_from_world: np.ndarray) -> np.ndarray:
    """[..., 3] unit viewing direction in the world (the camera's z axis) of poses [..., 4, 4] (or [..., 3, 4])."""
    return np.asarray(cam_from_world, dtype=np.float64)[..., 2, :3]


def heading_angles(directions: np.ndarray, others: np.ndarray) -> np.ndarray:
    """[N, S] angle in degrees between unit directions [N, 3] and [S, 3]."""
    cosine = np.asarray(directions, np.float64).reshape(-1, 3) @ np.asarray(others, np.float64).reshape(-1, 3).T
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def sample_poses(centres: np.ndarray, directions: np.ndarray, interval: float,
                 heading_interval: float | None) -> np.ndarray:
    """Greedy sampling of poses at a fixed spatial and angular interval, in the given order.

    A pose is kept unless a pose kept before it is both within ``interval`` of its centre and within
    ``heading_interval`` degrees of its viewing direction, so every pose has a kept one that close on both counts.
    With ``heading_interval`` None this is :func:`sample_positions`.

    Args:
        centres: [N, 3] camera centres; directions: [N, 3] unit viewing directions (see :func:`viewing_direction`).
    Returns:
        [S] int64 indices into ``centres``, increasing.
    """
    if heading_interval is None:
        return sample_positions(centres, interval)
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    kept: list[int] = []
    for i in range(len(centres)):
        near = np.linalg.norm(centres[kept] - centres[i], axis=1) < interval
        alike = heading_angles(directions[i], directions[kept])[0] < heading_interval
        if not (near & alike).any():
            kept.append(i)
    return np.asarray(kept, dtype=np.int64)


def assign_to_submaps(centres: np.ndarray, directions: np.ndarray, submap_centres: np.ndarray,
                      submap_directions: np.ndarray, side: float) -> np.ndarray:
    """[N] int64 index of the submap for each pose: among the cubes that contain its centre, the one with the
    nearest viewing direction, the nearest centre on ties; -1 in none.

    Args:
        centres, directions: [N, 3] camera centres and unit viewing directions of the poses;
        submap_centres, submap_directions: [S, 3] those of the submaps.
    """
    inside = cube_membership(centres, submap_centres, side)
    angle = np.where(inside, heading_angles(directions, submap_directions), np.inf)
    distance = np.linalg.norm(np.asarray(centres, np.float64).reshape(-1, 1, 3)
                              - np.asarray(submap_centres, np.float64).reshape(1, -1, 3), axis=-1)
    # Angles within a millidegree tie (numerical noise between equal headings); then the nearest centre wins.
    key = np.where(inside, np.round(angle, 3) * 1e6 + distance, np.inf)
    best = key.argmin(axis=1) if key.shape[1] else np.zeros(len(key), np.int64)
    return np.where(inside.any(axis=1), best, -1).astype(np.int64)


def alike_membership(centres: np.ndarray, directions: np.ndarray, submap_centres: np.ndarray,
                     submap_directions: np.ndarray, side: float, heading_interval: float | None) -> np.ndarray:
    """[N, S] bool: submap s's cube holds pose n's centre and (unless ``heading_interval`` is None) its viewing
    direction is within ``heading_interval`` degrees of the pose's: submaps that see about what the pose sees."""
    inside = cube_membership(centres, submap_centres, side)
    if heading_interval is None:
        return inside
    return inside & (heading_angles(directions, submap_directions) <= heading_interval)
