"""2D instances of an image: segments of the mapping segmenter with per-instance attributes.

Pixel convention: COLMAP (centre of the top-left pixel at (0.5, 0.5)); UV centroids are given in normalised
camera coordinates ``((u - cx) / fx, (v - cy) / fy)``, so that they compare with the 3D centroids ``x / z, y / z``
of the submaps' instances whatever the query's intrinsics.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import pycolmap
import torch

from ..io import intrinsics_matrix, is_pinhole, resize_image, scaled_size, undistort_image
from ..segmentation import Segmenter
from .encoders import InstanceEncoder, segment_means

_beside: tuple[int, ThreadPoolExecutor] | None = None


def _beside_pool() -> ThreadPoolExecutor:
    """The thread for an encoder's dense pass (:func:`extract_instances`), one per process: a pool inherited
    through fork has no live thread and would never run what is submitted to it."""
    global _beside
    if _beside is None or _beside[0] != os.getpid():
        _beside = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="sgloc-dense-pass"))
    return _beside[1]


@dataclass
class Instances2D:
    """The K instances of one image, largest first.

    Attributes:
        labels: [H, W] int32, 0..K-1 the instances, -1 pixels in none (segments too small, or beyond the cap).
        features: [K, D] appearance features of the instance encoder.
        mean_color: [K, 3] mean RGB in [0, 1].
        size: [K, 3] sqrt of the area fraction, bounding-box width / W and height / H.
        uv: [K, 2] centroid in normalised camera coordinates.
        global_feature: [G] the encoder's whole-image feature.
    """

    labels: np.ndarray
    features: np.ndarray
    mean_color: np.ndarray
    size: np.ndarray
    uv: np.ndarray
    global_feature: np.ndarray

    def __len__(self) -> int:
        return len(self.features)


def prepare_image(image: np.ndarray, camera: pycolmap.Camera,
                  max_side: int | None) -> tuple[np.ndarray, pycolmap.Camera]:
    """Undistort to PINHOLE (when needed) and downscale so that the longer side is at most ``max_side``.

    Args:
        image: HxWx3 float32 in [0, 1] of size camera.width x camera.height.
    Returns:
        (image, the pinhole camera of its pixels).
    """
    if not is_pinhole(camera):
        image, camera = undistort_image(image, camera)
    width, height = scaled_size(image.shape[1], image.shape[0], max_side)
    image, camera = resize_image(image, camera, width, height)
    return image, camera


def select_segments(labels: np.ndarray, min_area: float, max_instances: int) -> np.ndarray:
    """Keep the ``max_instances`` largest segments covering at least ``min_area`` of the image, renumbered
    0..K-1 from the largest; [H, W] int32 with -1 elsewhere."""
    labels = np.asarray(labels)
    valid = labels >= 0
    counts = np.bincount(labels[valid].ravel()) if valid.any() else np.zeros(0, np.int64)
    order = [k for k in np.argsort(-counts, kind="stable") if counts[k] >= min_area * labels.size][:max_instances]
    lut = np.full(len(counts) + 1, -1, np.int32)
    lut[np.asarray(order, np.int64)] = np.arange(len(order), dtype=np.int32)
    return np.where(valid, lut[np.where(valid, labels, len(counts))], -1).astype(np.int32)


def extract_instances(image: np.ndarray, camera: pycolmap.Camera, segmenter: Segmenter, encoder: InstanceEncoder,
                      min_area: float = 0.002, max_instances: int = 32,
                      timings: dict[str, float] | None = None) -> Instances2D:
    """Segment a pinhole image and describe its instances (an image without segments gives K = 0).

    Args:
        image: HxWx3 float32 in [0, 1]; camera: its PINHOLE / SIMPLE_PINHOLE camera (see :func:`prepare_image`).
        min_area: smallest instance, as a fraction of the image area.
        max_instances: at most this many instances (the largest).
        timings: receives the seconds of "segment" and "encode" when given (with an encoder's ``dense`` pass run
            beside the segmentation, on more than one torch thread: "encode" is what is left of it after the
            segmentation, with the pooling).
    """
    height, width = image.shape[:2]
    start = time.perf_counter()
    future = None
    if hasattr(encoder, "dense") and torch.get_num_threads() > 1:
        # the network's pass (torch, which releases the GIL) beside the segmentation (numba without the GIL,
        # numpy) when there is more than one core to run them on
        future = _beside_pool().submit(encoder.dense, image)
    try:
        labels = select_segments(segmenter(image), min_area, max_instances)
    finally:
        segmented = time.perf_counter()
        dense = None if future is None else future.result()
    k = int(labels.max()) + 1
    features, global_feature = encoder(image, labels, k) if dense is None else encoder(image, labels, k, dense=dense)
    if timings is not None:
        timings["segment"], timings["encode"] = segmented - start, time.perf_counter() - segmented
    rows, cols = np.mgrid[0:height, 0:width]
    K = intrinsics_matrix(camera)
    pixels = np.stack([(cols + 0.5 - K[0, 2]) / K[0, 0], (rows + 0.5 - K[1, 2]) / K[1, 1]], axis=-1)
    size = np.zeros((k, 3), np.float32)
    for i in range(k):
        ys, xs = np.nonzero(labels == i)
        size[i] = np.sqrt(len(ys) / labels.size), (xs.max() - xs.min() + 1) / width, (ys.max() - ys.min() + 1) / height
    return Instances2D(labels, features.astype(np.float32), segment_means(image, labels, k), size,
                       segment_means(pixels, labels, k), global_feature.astype(np.float32))
