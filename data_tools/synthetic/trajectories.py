"""Camera trajectories through the room that keep clear of walls and furniture."""

from __future__ import annotations

import math

import numpy as np

from .render import SceneRenderer, intrinsics
from .spec import CLEARANCE, MIN_VIEW_DEPTH, WALL_MARGIN, SceneSpec

# ----------------------------------------------------------------------------------------------------
# Trajectories


def look_pose(position: np.ndarray, yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """(4, 4) cam_from_world of an OpenCV camera at ``position`` looking along (yaw, pitch) in the z-up world."""
    fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    right = math.cos(roll) * right + math.sin(roll) * down
    world_from_cam = np.stack([right, np.cross(fwd, right), fwd], 1)
    pose = np.eye(4)
    pose[:3, :3] = world_from_cam.T
    pose[:3, 3] = -world_from_cam.T @ position
    return pose


def _sequence(
    spec: SceneSpec, frames: int, rng: np.random.Generator, look_base: float, coverage: float
) -> np.ndarray:
    """A smooth loop around the room centre covering ``coverage`` turns: (frames, 4, 4) cam_from_world.

    The camera moves along a wobbling ellipse inside the free floor; its yaw is the outward radial
    direction plus ``look_base`` (0 = towards the walls, pi = across the room) plus a slow sweep. Loops
    that face inwards run wider; all look down enough that furniture, not bare wall, fills most views.
    """
    w, d, h = spec.room_size
    t = np.linspace(0.0, 1.0, frames, endpoint=False)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    theta = rng.uniform(0, 2 * np.pi) + direction * 2 * np.pi * coverage * t
    phase = rng.uniform(0, 2 * np.pi, 5)
    scale = rng.uniform(0.6, 0.8) + 0.25 * (1.0 - math.cos(look_base)) / 2
    radius = scale * (1.0 + 0.1 * np.sin(2 * np.pi * rng.uniform(1, 2.5) * t + phase[0]))
    ax, ay = w / 2 - 0.95, d / 2 - 0.95
    z = rng.uniform(1.25, 1.6) + 0.12 * np.sin(2 * np.pi * rng.uniform(0.5, 2) * t + phase[1])
    pos = np.stack([ax * radius * np.cos(theta), ay * radius * np.sin(theta), z], -1)
    offset = look_base + rng.uniform(0.5, 0.9) * np.sin(2 * np.pi * rng.uniform(1, 2) * t + phase[2])
    inward = (1.0 - np.cos(offset)) / 2
    pitch = -0.28 + 0.08 * inward + 0.1 * np.sin(2 * np.pi * rng.uniform(0.5, 2) * t + phase[3])
    roll = 0.05 * np.sin(2 * np.pi * rng.uniform(0.5, 1.5) * t + phase[4])
    return np.stack([look_pose(p, a + o, b, r) for p, a, o, b, r in zip(pos, theta, offset, pitch, roll)])


def _poses_ok(spec: SceneSpec, probe: SceneRenderer, poses: np.ndarray) -> bool:
    """Cameras keep CLEARANCE from furniture, WALL_MARGIN from walls, and see nothing closer than MIN_VIEW_DEPTH."""
    w, d, h = spec.room_size
    for pose in poses:
        c = -pose[:3, :3].T @ pose[:3, 3]
        if abs(c[0]) > w / 2 - WALL_MARGIN or abs(c[1]) > d / 2 - WALL_MARGIN or not 0.8 < c[2] < h - 0.4:
            return False
        gap = np.maximum(np.maximum(spec.obstacles[:, 0] - c, c - spec.obstacles[:, 1]), 0.0)
        if len(gap) and np.linalg.norm(gap, axis=-1).min() < CLEARANCE:
            return False
        if probe.cast(pose, probe.centre_rays)[0].min() < MIN_VIEW_DEPTH:
            return False
    return True


def make_trajectories(
    spec: SceneSpec, num_train: int, num_test: int, frames_per_seq: int, seed: int = 0, max_tries: int = 200
) -> list[np.ndarray]:
    """Smooth camera loops: training sequences first, then test ones; each (frames_per_seq, 4, 4) cam_from_world.

    Training loops cycle their viewing direction over outward / inward / sideways and cover the whole
    loop; test loops run at other radii, heights and phases through the same region, so they revisit what
    training saw from new positions. Candidate loops that get too close to anything are redrawn.
    """
    rng = np.random.default_rng([seed, 2])
    probe = SceneRenderer(spec, intrinsics(32, 24), 32, 24, supersample=1)
    bases = (0.0, np.pi, np.pi / 2, -np.pi / 2)
    sequences = []
    for k in range(num_train + num_test):
        train = k < num_train
        for _ in range(max_tries):
            if train:
                args = bases[k % len(bases)], rng.uniform(0.9, 1.0)
            else:
                args = rng.uniform(-0.6, 0.6) + np.pi / 2 * rng.integers(0, 2), rng.uniform(0.6, 0.9)
            poses = _sequence(spec, frames_per_seq, rng, *args)
            if _poses_ok(spec, probe, poses):
                sequences.append(poses)
                break
        else:
            raise RuntimeError(f"no collision-free camera loop found for sequence {k} after {max_tries} tries")
    return sequences
