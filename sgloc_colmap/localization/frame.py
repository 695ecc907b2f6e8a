"""The query as the fine stage sees it: pinhole pixels at a working resolution, smaller copies, cached features.

Pixel convention (COLMAP): the centre of the top-left pixel is (0.5, 0.5); every copy has the pinhole camera of
its own pixels (``resize_image`` rescales the intrinsics per axis, which is exact in this convention).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
import pycolmap
import torch

from ..errors import InputError
from ..features import Features, extract, sift_subset
from ..io import intrinsics_matrix, is_pinhole, pinhole_camera, resize_image, scaled_size, undistort_image


def as_pinhole(image: np.ndarray, camera: pycolmap.Camera) -> tuple[np.ndarray, pycolmap.Camera]:
    """Check ``image`` against ``camera`` and undistort it to a PINHOLE camera (any COLMAP model).

    Raises:
        InputError: the image is not HxWx3 of the camera's size, or the camera model cannot be undistorted.
    """
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"query image must be HxWx3, got shape {image.shape}")
    if image.shape[:2] != (camera.height, camera.width):
        raise InputError(f"query image is {image.shape[1]}x{image.shape[0]} but its intrinsics say "
                         f"{camera.width}x{camera.height}")
    if is_pinhole(camera):
        return np.ascontiguousarray(image, dtype=np.float32), pinhole_camera(camera)
    try:
        image, camera = undistort_image(np.ascontiguousarray(image, dtype=np.float32), camera)
    except (ValueError, RuntimeError) as e:
        raise InputError(f"cannot undistort a {camera.model.name} camera for rendering: {e}")
    return image, camera


class Frame:
    """A pinhole query image at one resolution, with lazily computed features and smaller copies.

    Attributes:
        image: HxWx3 float32 in [0, 1]; camera: PINHOLE pycolmap.Camera of these pixels; K: [3, 3] float64;
        full: the query at its own (undistorted) resolution, itself unless made smaller by :meth:`from_query`;
        raw: the query as given, with its own camera model (distorted pixels where it has distortion), for matching
            real photos, which are not resampled either; ``full`` for a pinhole query.
        photo_matches: the photo finish's matches [M, 2] of these features with mapping photos (to the photo
            keypoints with a 3D point), by feature conf digest and photo name (a query's fallback finishes choose
            mostly the same photos: each pair once).
        feature_sources: the frame and conf whose SIFT stands for this frame's features of a conf, by conf
            (:meth:`take_features`).
    """

    def __init__(self, image: np.ndarray, camera: pycolmap.Camera):
        self.image, self.camera = image, camera
        self.K = intrinsics_matrix(camera)
        self._features: dict[str, Features] = {}
        self._scaled: dict[int, Frame] = {}
        self._tensor: torch.Tensor | None = None
        self.photo_matches: dict[str, dict[str, np.ndarray]] = {}
        self.feature_sources: dict[str, tuple[Frame, str | dict[str, Any]]] = {}
        self.full = self.raw = self

    @classmethod
    def from_query(cls, image: np.ndarray, camera: pycolmap.Camera, max_side: int | None) -> Frame:
        """Undistort a query (any camera model) and downscale it to ``max_side`` (its longer side)."""
        pinhole_image, pinhole = as_pinhole(image, camera)
        full = cls(pinhole_image, pinhole)
        if not is_pinhole(camera):
            full.raw = cls(np.ascontiguousarray(image, dtype=np.float32), camera)
        width, height = scaled_size(pinhole.width, pinhole.height, max_side)
        if (width, height) == full.size:
            return full
        frame = cls(*resize_image(pinhole_image, pinhole, width, height))
        frame.full, frame.raw = full, full.raw
        return frame

    @property
    def size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def tensor(self) -> torch.Tensor:
        """[H, W, 3] float32 torch view of the pixels."""
        if self._tensor is None:
            self._tensor = torch.from_numpy(np.ascontiguousarray(self.image, dtype=np.float32))
        return self._tensor

    def features(self, conf: str | dict[str, Any]) -> Features:
        """Local features of this image with a feature conf (computed once per conf; from another frame's where
        :meth:`take_features` says so)."""
        key = json.dumps(conf, sort_keys=True)
        if key not in self._features:
            if key in self.feature_sources:
                source, source_conf = self.feature_sources[key]
                found = source.features(source_conf)
                if source is self.raw and self.raw is not self.full:  # distorted pixels: into the pinhole ones
                    found = self.full.from_raw(found)
                self._features[key] = sift_subset(found, conf, self.size)
            else:
                self._features[key] = extract(self.image, conf)
        return self._features[key]

    def take_features(self, conf: str | dict[str, Any], source: Frame, source_conf: str | dict[str, Any]) -> None:
        """Take this frame's features with ``conf`` from ``source``'s with ``source_conf`` (the same pixels, at
        least as large; the query as given, ``raw``, whose keypoints move into these pixels through the cameras)
        instead of extracting them: those an extraction with ``conf`` would detect here
        (:func:`~..features.sift_subset`; both confs SIFT, see :func:`~..features.sift_subset_applies`)."""
        self.feature_sources[json.dumps(conf, sort_keys=True)] = (source, source_conf)

    def from_raw(self, features: Features) -> Features:
        """``features`` of the query as given (``raw``) with their keypoints moved into this frame's pixels through
        the cameras, those that land inside it (scales and descriptors as they are: distortion changes them little
        over a keypoint's extent)."""
        rays = self.raw.camera.cam_from_img(np.asarray(features.keypoints, dtype=np.float64))
        points = self.camera.img_from_cam(np.concatenate([rays, np.ones((len(rays), 1))], axis=1),
                                          check_cheirality=False)
        inside = np.flatnonzero(np.isfinite(points).all(axis=1) & (points >= 0).all(axis=1)
                                & (points < np.array(self.size)).all(axis=1))
        return dataclasses.replace(
            features, keypoints=points[inside].astype(np.float32), scores=features.scores[inside],
            descriptors=features.descriptors[inside], image_size=self.size,
            scales=None if features.scales is None else features.scales[inside],
            oris=None if features.oris is None else features.oris[inside])

    def raw_pixels(self, points: np.ndarray) -> np.ndarray:
        """Pixels [M, 2] of this frame moved into those of the query as given (``raw``), through the cameras."""
        if self.raw is self:
            return np.asarray(points, dtype=np.float64)
        rays = self.camera.cam_from_img(np.asarray(points, dtype=np.float64))
        return self.raw.camera.img_from_cam(np.concatenate([rays, np.ones((len(rays), 1))], axis=1),
                                            check_cheirality=False)

    def scaled(self, max_side: int) -> Frame:
        """This frame with its longer side at most ``max_side`` (cached; itself when already small enough)."""
        width, height = scaled_size(*self.size, max_side)
        if (width, height) == self.size:
            return self
        if max_side not in self._scaled:
            image, camera = resize_image(self.image, self.camera, width, height)
            self._scaled[max_side] = Frame(image, camera)
        return self._scaled[max_side]
