"""What the association needs from a reconstruction: per-image point observations and the 3D points.

Observations are ``{image_name: (xy [K,2] float64, point3D_ids [K] int64)}``: where each 3D point is seen in
the image's label map, in COLMAP's pixel convention (the centre of the top-left pixel is (0.5, 0.5)) and in
that label map's pixel frame. Ids are opaque int64 keys: COLMAP point3D ids, or pseudo ids a caller makes up
(use negative ones, which COLMAP never gives) for points it adds to a :class:`Points3D` itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from ..errors import InputError

Observations = dict[str, tuple[np.ndarray, np.ndarray]]


@dataclass
class Points3D:
    """3D points by id, with their colour and the mean direction towards the cameras that see them.

    Attributes:
        ids: (P,) int64 unique point ids.
        xyz: (P, 3) float64 world positions.
        colors: (P, 3) float64 RGB in [0, 1].
        view_dirs: (P, 3) float64 unit vectors from the point towards its observing cameras (on average); they
            orient surface normals. Zero where unknown (such points' normals stay unoriented).
    """

    ids: np.ndarray
    xyz: np.ndarray
    colors: np.ndarray
    view_dirs: np.ndarray

    def __post_init__(self) -> None:
        self.ids = np.asarray(self.ids, np.int64).reshape(-1)
        self.xyz = np.asarray(self.xyz, np.float64).reshape(-1, 3)
        self.colors = np.asarray(self.colors, np.float64).reshape(-1, 3)
        self.view_dirs = np.asarray(self.view_dirs, np.float64).reshape(-1, 3)
        if not len(self.ids) == len(self.xyz) == len(self.colors) == len(self.view_dirs):
            raise ValueError(f"{len(self.ids)} ids, {len(self.xyz)} positions, {len(self.colors)} colours and "
                             f"{len(self.view_dirs)} view directions")
        if len(np.unique(self.ids)) != len(self.ids):
            raise ValueError("point ids are not unique")

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_reconstruction(cls, reconstruction: pycolmap.Reconstruction) -> Points3D:
        """All points3D of a reconstruction, view directions averaged over their tracks' registered images."""
        ids = np.fromiter(reconstruction.points3D.keys(), np.int64, len(reconstruction.points3D))
        records = [reconstruction.points3D[int(i)] for i in ids]
        xyz = np.array([r.xyz for r in records], np.float64).reshape(-1, 3)
        colors = np.array([r.color for r in records], np.float64).reshape(-1, 3) / 255.0
        index = {int(p): k for k, p in enumerate(ids)}
        dirs = np.zeros_like(xyz)
        for image in reconstruction.images.values():
            if not image.has_pose:
                continue
            seen = np.array([index[p.point3D_id] for p in image.get_observation_points2D()], np.int64)
            if len(seen):
                d = image.projection_center() - xyz[seen]
                np.add.at(dirs, seen, d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12))
        norm = np.linalg.norm(dirs, axis=1, keepdims=True)
        return cls(ids, xyz, colors, np.divide(dirs, norm, out=np.zeros_like(dirs), where=norm > 0))

    def concat(self, other: Points3D) -> Points3D:
        """These points and ``other``'s (e.g. pseudo points from rendered depth); ids must stay unique."""
        return Points3D(*(np.concatenate([getattr(self, f), getattr(other, f)])
                          for f in ("ids", "xyz", "colors", "view_dirs")))


def track_observations(
    reconstruction: pycolmap.Reconstruction,
    label_shapes: Mapping[str, tuple[int, int]],
    cameras: Mapping[str, pycolmap.Camera] | None = None,
) -> Observations:
    """Observations of the 3D points in each image, in the pixel frame of that image's label map.

    Args:
        reconstruction: COLMAP model; only points2D that have a 3D point are used.
        label_shapes: image name -> (H, W) of its label map.
        cameras: optional image name -> the camera of the image the label map was computed on, when that is not
            the model's camera, e.g. the PINHOLE camera of an undistorted image (``io.undistort_image``): the
            keypoints are then undistorted into it. The label map may still be a resized copy of that image.

    Returns:
        image name -> (xy (K, 2) float64, COLMAP pixel convention, scaled to the label map's size,
        point3D_ids (K,) int64). An image with no 3D points gets empty arrays.

    Raises:
        InputError: an image name is not registered in the reconstruction.
    """
    by_name = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    out: Observations = {}
    for name, (height, width) in label_shapes.items():
        image = by_name.get(name)
        if image is None:
            raise InputError(f"image {name!r} is not registered in the reconstruction")
        points = list(image.get_observation_points2D())
        xy = np.array([p.xy for p in points], np.float64).reshape(-1, 2)
        ids = np.array([p.point3D_id for p in points], np.int64)
        camera = reconstruction.cameras[image.camera_id]
        target = camera if cameras is None or name not in cameras else cameras[name]
        if target is not camera and len(xy):
            normalized = camera.cam_from_img(xy)
            xy = target.img_from_cam(np.concatenate([normalized, np.ones((len(xy), 1))], 1), check_cheirality=False)
        # COLMAP's convention puts the image corner at 0, so resizing is a plain scale of the coordinates.
        out[name] = (xy * [width / target.width, height / target.height], ids)
    return out


def observations_from_depth(
    depth: np.ndarray,
    K: np.ndarray,
    cam_from_world: np.ndarray,
    points: Points3D,
    max_distance: float,
    stride: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Observations of an image without tracks, from a depth map rendered in its label map's frame.

    Every ``stride``-th pixel with depth is back-projected and takes the id of the nearest 3D point within
    ``max_distance``, so the image's segments vote with the same points as the tracked views. Pixels with no
    point nearby are dropped; to keep them, give them pseudo ids (negative) and add their positions to the
    :class:`Points3D` passed to ``associate_instances`` (``points.concat``).

    Args:
        depth: HxW z-depth (the label map's size), 0 or non-finite = none.
        K: 3x3 intrinsics of the label map's frame (COLMAP pixel convention).
        cam_from_world: 4x4 world-to-camera pose.
        points: the 3D points.
        max_distance: metres (model units) from a back-projected pixel to the point it takes.
        stride: pixel step of the sampling grid.

    Returns:
        xy (K, 2) float64 (pixel centres), point3D_ids (K,) int64, as ``track_observations`` gives per image.
    """
    rows, cols = np.mgrid[stride // 2 : depth.shape[0] : stride, stride // 2 : depth.shape[1] : stride]
    z = depth[rows, cols].astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    u, v, z = cols[valid] + 0.5, rows[valid] + 0.5, z[valid]
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    world_from_cam = np.linalg.inv(cam_from_world)
    world = cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    if not len(points) or not len(world):
        return np.zeros((0, 2)), np.zeros(0, np.int64)
    dist, nearest = cKDTree(points.xyz).query(world, distance_upper_bound=max_distance)
    hit = np.isfinite(dist)
    return np.stack([u, v], 1)[hit], points.ids[nearest[hit]]
