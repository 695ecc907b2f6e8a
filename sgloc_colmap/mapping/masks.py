"""Multi-view-consistent instance masks of the training views, through ``sgloc_colmap.segmentation``.

Each view is segmented by the configured segmenter, and segments are tied across views by the 3D points they
observe. Observations come from COLMAP's tracks (keypoints undistorted into the views' PINHOLE cameras); a
view with fewer than ``min_tracked`` tracked points uses pseudo observations instead: the pixels of the
current splats' rendered depth, back-projected and given the id of the nearest 3D point.
Masks are written to ``MAP_DIR/masks/ids/`` (uint16 global ids, 0 = unassigned) and, for inspection, as colour
overlays to ``MAP_DIR/masks/preview/``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from .. import logger
from ..io import write_image
from ..segmentation import (
    Observations,
    Points3D,
    Segmenter,
    associate_instances,
    colorize_labels,
    observations_from_depth,
    track_observations,
)
from .dataset import View


def pseudo_observation_radius(points: Points3D, factor: float = 3.0) -> float:
    """Largest distance from a back-projected pixel to the 3D point it takes: a few typical point spacings."""
    if len(points) < 2:
        return float("inf")
    dist, _ = cKDTree(points.xyz).query(points.xyz, k=2)
    return factor * float(np.median(dist[:, 1]))


def view_observations(views: list[View], reconstruction: pycolmap.Reconstruction, points: Points3D,
                      render_depth: Callable[[View], np.ndarray], min_tracked: int) -> Observations:
    """Observations per view for ``associate_instances`` (see the module docstring for the sources)."""
    observations = track_observations(reconstruction, {v.name: (v.height, v.width) for v in views},
                                      cameras={v.name: v.camera for v in views})
    sparse = [v for v in views if len(observations[v.name][1]) < min_tracked]
    if sparse:
        logger.info(f"{len(sparse)} view(s) with fewer than {min_tracked} tracked points use rendered-depth "
                    "pseudo observations")
        radius = pseudo_observation_radius(points)
        for view in sparse:
            observations[view.name] = observations_from_depth(render_depth(view), view.K().double().numpy(),
                                                              view.cam_from_world, points, radius)
    return observations


def build_instance_masks(views: list[View], reconstruction: pycolmap.Reconstruction, segmenter: Segmenter,
                         render_depth: Callable[[View], np.ndarray], min_tracked: int,
                         association: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Global instance masks of ``views``.

    Args:
        segmenter: image HxWx3 in [0, 1] -> HxW int32 labels (``sgloc_colmap.segmentation.make_segmenter``).
        render_depth: view -> [H, W] depth of the current splats (for views without enough tracks).
        association: overrides of ``sgloc_colmap.segmentation.AssociationConf``.
    Returns:
        {view name: [H, W] int32 global instance ids, 0 = unassigned}.
    """
    labels = {v.name: np.asarray(segmenter(v.rgb().numpy()), dtype=np.int32) for v in views}
    points = Points3D.from_reconstruction(reconstruction)
    observations = view_observations(views, reconstruction, points, render_depth, min_tracked)
    instance_maps, _ = associate_instances(labels, observations, points, association)
    return {name: np.asarray(m, dtype=np.int32) for name, m in instance_maps.items()}


def mask_path(masks_dir: Path, name: str, kind: str = "ids") -> Path:
    return masks_dir / kind / Path(name).with_suffix(".png")


def save_masks(masks_dir: Path, masks: dict[str, np.ndarray], views: list[View]) -> None:
    """Write uint16 id masks and colour overlays on the views' images."""
    images = {v.name: v.rgb().numpy() for v in views}
    for name, ids in masks.items():
        path = mask_path(masks_dir, name)
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), ids.astype(np.uint16))
        colours = colorize_labels(ids)
        write_image(mask_path(masks_dir, name, "preview"), 0.4 * images[name] + 0.6 * colours / 255.0)


def load_masks(masks_dir: Path, names: list[str]) -> dict[str, np.ndarray] | None:
    """Masks written by :func:`save_masks`, or None when one is missing."""
    masks = {}
    for name in names:
        path = mask_path(masks_dir, name)
        ids = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) if path.is_file() else None
        if ids is None:
            return None
        masks[name] = ids.astype(np.int32)
    return masks
