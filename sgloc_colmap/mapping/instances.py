"""Per-Gaussian instances: classifier argmax with confidence, cleaning of tiny or scattered instances, and the
instance table (id, Gaussian count, centroid, mean colour, bounding box).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from .identity import IdentityClassifier, predict


def assign_instances(identity: Tensor, classifier: IdentityClassifier, min_confidence: float) -> tuple[Tensor, Tensor]:
    """Instance id of each Gaussian: the classifier's argmax over ids >= 1, or 0 when its probability is low.

    Args:
        identity: [N, D] encodings.
    Returns:
        (ids [N] int64, confidence [N]).
    """
    with torch.no_grad():
        ids, confidence = predict(identity, classifier)
    return torch.where(confidence >= min_confidence, ids, torch.zeros_like(ids)), confidence


def clean_instances(means: Tensor, ids: Tensor, k: int, min_gaussians: int, min_cohesion: float) -> Tensor:
    """Drop stray Gaussians and tiny or scattered instances (their Gaussians get id 0).

    Neighbours are searched among all Gaussians (labelled or not). A Gaussian is stray when none of its k
    nearest neighbours shares its id. An instance is dropped when it keeps fewer than ``min_gaussians``
    Gaussians, or when the mean fraction of same-id neighbours of its Gaussians (its cohesion) is below
    ``min_cohesion``: its Gaussians are scattered among other instances' or unlabelled ones.

    Args:
        means: [N, 3]; ids: [N] int64 (0 = none).
    Returns:
        cleaned ids [N].
    """
    ids = ids.clone()
    labelled = torch.nonzero(ids > 0).squeeze(1)
    if len(labelled) == 0 or len(ids) <= k:
        return torch.zeros_like(ids)
    xyz = means.detach().cpu().numpy()
    _, nn_idx = cKDTree(xyz).query(xyz[labelled.numpy()], k=k + 1)
    all_ids, own = ids.numpy(), ids[labelled].numpy()
    same = (all_ids[nn_idx[:, 1:]] == own[:, None]).mean(axis=1)
    keep = same > 0
    values, inverse = np.unique(own, return_inverse=True)
    counts = np.bincount(inverse, weights=keep, minlength=len(values))
    cohesion = np.bincount(inverse, weights=same, minlength=len(values)) / np.bincount(inverse, minlength=len(values))
    good = (counts >= min_gaussians) & (cohesion >= min_cohesion)
    keep &= good[inverse]
    ids[labelled[torch.from_numpy(~keep)]] = 0
    return ids


def class_to_instance(num_classes: int, ids: Tensor) -> Tensor:
    """[num_classes] lookup from classifier class to kept instance id (0 for classes that were cleaned away)."""
    lut = torch.zeros(num_classes, dtype=torch.int64)
    kept = torch.unique(ids[ids > 0])
    lut[kept] = kept
    return lut


def instance_table(means: Tensor, rgb: Tensor, ids: Tensor) -> list[dict]:
    """One row per instance id > 0.

    Args:
        means: [N, 3]; rgb: [N, 3] view-independent colours in [0, 1]; ids: [N].
    Returns:
        [{"id", "num_gaussians", "centroid", "mean_color", "bbox_min", "bbox_max"}] sorted by id
        (bounding box: min / max of the Gaussian centres).
    """
    table = []
    for instance in torch.unique(ids[ids > 0]).tolist():
        mask = ids == instance
        xyz = means[mask].double()
        table.append({
            "id": int(instance),
            "num_gaussians": int(mask.sum()),
            "centroid": xyz.mean(0).tolist(),
            "mean_color": rgb[mask].double().mean(0).tolist(),
            "bbox_min": xyz.min(0).values.tolist(),
            "bbox_max": xyz.max(0).values.tolist(),
        })
    return table
