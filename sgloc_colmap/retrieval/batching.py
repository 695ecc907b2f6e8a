"""Padded network inputs of 2D instance sets (images) and 3D instance sets (submaps), with augmentations.

2D attributes per instance: ``appearance`` (the instance encoder's feature), ``color`` (mean RGB), ``size``
(sqrt area fraction, bounding-box width and height fractions), ``uv`` (centroid in normalised camera coordinates).
3D attributes, in the submap camera's frame with lengths in units of half the context cube side: ``points`` [P, 6]
(offsets from the instance centroid, RGB), ``color`` (mean RGB), ``count`` (log Gaussian count / 8), ``centroid``
(xyz, its projection x / z, y / z when in front, and an in-front flag).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..submaps import Submap
from .instances2d import Instances2D

ATTRIBUTES_3D = {"points": 6, "color": 3, "count": 1, "centroid": 6}
POINT_ATTRIBUTES = ("points",)
MAX_PROJECTION = 4.0  # |x / z| and |y / z| are clipped here (a 150 degree field of view)


def attributes_2d(appearance_dim: int) -> dict[str, int]:
    return {"appearance": appearance_dim, "color": 3, "size": 3, "uv": 2}


@dataclass
class Augmentation:
    """Training-time augmentations: each instance is dropped with ``instance_dropout`` (one always stays), colours
    get a per-set gain and per-channel offset of standard deviation ``color_jitter`` (offsets half of it)."""

    instance_dropout: float
    color_jitter: float
    rng: np.random.Generator

    def keep(self, count: int) -> np.ndarray:
        keep = self.rng.random(count) >= self.instance_dropout
        if count and not keep.any():
            keep[self.rng.integers(count)] = True
        return np.flatnonzero(keep)

    def jitter(self) -> tuple[float, np.ndarray]:
        return 1.0 + self.rng.normal(0.0, self.color_jitter), self.rng.normal(0.0, self.color_jitter / 2, 3)


def _pad(rows: list[dict[str, np.ndarray]], sizes: dict[str, tuple[int, ...]]) -> tuple[dict[str, Tensor], Tensor]:
    """Stack per-set attribute arrays [K_b, ...] into zero-padded [B, K, ...] tensors and the [B, K] mask."""
    k = max([len(next(iter(r.values()))) for r in rows] + [1])
    out = {name: np.zeros((len(rows), k, *shape), np.float32) for name, shape in sizes.items()}
    mask = np.zeros((len(rows), k), bool)
    for b, row in enumerate(rows):
        for name, value in row.items():
            out[name][b, :len(value)] = value
        mask[b, :len(next(iter(row.values())))] = True
    return {name: torch.from_numpy(v) for name, v in out.items()}, torch.from_numpy(mask)


def batch_2d(sets: list[Instances2D], augment: Augmentation | None = None) -> tuple[dict[str, Tensor], Tensor]:
    """[B, K, size] 2D attributes and the [B, K] mask (K: the largest set; an empty set is all padding)."""
    rows = []
    for inst in sets:
        index = augment.keep(len(inst)) if augment else np.arange(len(inst))
        color = inst.mean_color[index]
        if augment:
            gain, offset = augment.jitter()
            color = np.clip(color * gain + offset, 0.0, 1.0)
        rows.append({"appearance": inst.features[index], "color": color, "size": inst.size[index],
                     "uv": np.clip(inst.uv[index], -MAX_PROJECTION, MAX_PROJECTION)})
    dim = sets[0].features.shape[1] if sets else 1
    return _pad(rows, {"appearance": (dim,), "color": (3,), "size": (3,), "uv": (2,)})


def submap_attributes(submap: Submap, max_instances: int, num_points: int,
                      augment: Augmentation | None = None) -> dict[str, np.ndarray]:
    """[K, ...] 3D attributes of at most ``max_instances`` instances of a submap, those in front of its camera
    first, largest first (see the module docstring)."""
    instances = sorted(submap.instances, key=lambda inst: (inst.centroid[2] <= 0, -inst.num_gaussians))[:max_instances]
    if augment:
        instances = [instances[i] for i in augment.keep(len(instances))]
    gain, offset = augment.jitter() if augment else (1.0, np.zeros(3))
    scale = submap.context / 2
    rot, trans = submap.cam_from_world[:3, :3], submap.cam_from_world[:3, 3]
    points, colors, counts, centroids = [], [], [], []
    for inst in instances:
        if augment:
            pick = augment.rng.choice(len(inst.points), num_points, replace=len(inst.points) < num_points)
        else:
            pick = np.resize(np.arange(len(inst.points)), num_points)  # repeats points: max-pooling ignores that
        xyz = (inst.points[pick] @ rot.T + trans - inst.centroid) / scale
        rgb = np.clip(inst.colors[pick] * gain + offset, 0.0, 1.0)
        points.append(np.concatenate([xyz, rgb], axis=1))
        colors.append(np.clip(inst.mean_color * gain + offset, 0.0, 1.0))
        counts.append([np.log1p(inst.num_gaussians) / 8.0])
        x, y, z = inst.centroid
        front = z > 0.05 * scale
        projection = np.clip([x / z, y / z], -MAX_PROJECTION, MAX_PROJECTION) if front else np.zeros(2)
        centroids.append(np.concatenate([inst.centroid / scale, projection, [float(front)]]))
    shapes = {"points": (0, num_points, 6), "color": (0, 3), "count": (0, 1), "centroid": (0, 6)}
    values = {"points": points, "color": colors, "count": counts, "centroid": centroids}
    return {name: np.asarray(values[name], np.float32).reshape(-1, *shapes[name][1:]) for name in shapes}


def batch_3d(submaps: list[Submap], max_instances: int, num_points: int,
             augment: Augmentation | None = None) -> tuple[dict[str, Tensor], Tensor]:
    """[B, K, ...] 3D attributes and the [B, K] mask of submaps (an empty submap is all padding)."""
    rows = [submap_attributes(s, max_instances, num_points, augment) for s in submaps]
    return _pad(rows, {"points": (num_points, 6), "color": (3,), "count": (1,), "centroid": (6,)})
