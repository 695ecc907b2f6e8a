"""Training views: the selected registered images, undistorted to PINHOLE and downscaled with consistent
intrinsics (their dense depth maps, where the project has them, alike), every n-th one held out for evaluation;
all checks on the inputs happen here, before training.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch
from torch import Tensor

from .. import logger
from ..errors import InputError
from ..io import (
    intrinsics_matrix,
    load_image,
    matrix_from_rigid,
    parse_image_list,
    registered_images,
    resize_image,
    undistort_image,
    validate_project,
)
from ..io.depth_maps import depth_map_path, find_depth_maps, read_depth_map


@dataclass
class View:
    """One posed image at training resolution.

    ``camera`` is the PINHOLE camera of ``image`` (COLMAP pixel convention), ``cam_from_world`` [4, 4]
    world-to-camera, ``image`` [H, W, 3] uint8 (kept compact; see :meth:`rgb`), ``depth`` [H, W] float32 z-depth
    from the project's depth map (0: none there) or None without one.
    """

    name: str
    image_id: int
    camera: pycolmap.Camera
    cam_from_world: np.ndarray
    image: Tensor
    heldout: bool
    depth: Tensor | None = None

    @property
    def width(self) -> int:
        return self.camera.width

    @property
    def height(self) -> int:
        return self.camera.height

    def K(self) -> Tensor:
        """[3, 3] float32 intrinsics."""
        return torch.as_tensor(intrinsics_matrix(self.camera), dtype=torch.float32)

    def viewmat(self) -> Tensor:
        """[4, 4] float32 world-to-camera."""
        return torch.as_tensor(self.cam_from_world, dtype=torch.float32)

    def rgb(self) -> Tensor:
        """[H, W, 3] float32 in [0, 1]."""
        return self.image.float() / 255.0

    def downscaled(self, scale: float) -> View:
        """This view at ``scale`` (0 < scale <= 1) of its resolution, at least 1 x 1: the image area-averaged, the
        depth map (if any) nearest-sampled, the intrinsics rescaled with them."""
        width, height = max(1, round(self.width * scale)), max(1, round(self.height * scale))
        if (width, height) == (self.width, self.height):
            return self
        image, camera = resize_image(self.image.numpy(), self.camera, width, height, cv2.INTER_AREA)
        depth = None
        if self.depth is not None:
            depth = torch.from_numpy(resize_image(self.depth.numpy(), None, width, height, cv2.INTER_NEAREST)[0])
        return dataclasses.replace(self, camera=camera, image=torch.from_numpy(np.ascontiguousarray(image)),
                                   depth=depth)


def select_images(reconstruction: pycolmap.Reconstruction, every: int | None = None,
                  image_list: str | Path | None = None) -> list[pycolmap.Image]:
    """The registered images to map from (sorted by name): all, every n-th, or those named in a list file.

    Raises:
        InputError: both selections given, every < 1, names not registered in the model, fewer than 2 images.
    """
    registered = registered_images(reconstruction)
    if every is not None and image_list is not None:
        raise InputError("give either --every or --image-list, not both")
    if every is not None:
        if every < 1:
            raise InputError(f"--every must be >= 1, got {every}")
        selected = registered[::every]
    elif image_list is not None:
        names = set(parse_image_list(image_list))
        by_name = {im.name: im for im in registered}
        unknown = sorted(names - set(by_name))
        if unknown:
            raise InputError(f"{len(unknown)} image(s) not registered in the model: {_few(unknown)}", image_list)
        selected = [im for im in registered if im.name in names]
    else:
        selected = registered
    if len(selected) < 2:
        raise InputError(f"mapping needs at least 2 images (one to train, one to hold out); {len(selected)} selected")
    return selected


def check_project(reconstruction: pycolmap.Reconstruction, image_dir: Path, images: list[pycolmap.Image],
                  model_path: Path) -> None:
    """Reject a project that cannot be mapped (:func:`~sgloc_colmap.io.validate_project` on the selected images).

    Raises:
        InputError naming the model and every problem found.
    """
    problems = validate_project(reconstruction, image_dir, images)
    if problems:
        raise InputError("; ".join(problems), model_path)


def resolve_depth_maps(setting: str | None, model_path: Path, image_dir: Path) -> Path | None:
    """The depth-map folder of ``MappingConf.depth_maps``: "auto" finds a COLMAP workspace's (None if none), a path
    must be a folder, None is off.

    Raises:
        InputError: a path that is not a folder.
    """
    if setting is None:
        return None
    if setting == "auto":
        return find_depth_maps(model_path, image_dir)
    folder = Path(setting)
    if not folder.is_dir():
        raise InputError("depth_maps: not a folder (give COLMAP's stereo/depth_maps, 'auto' or None)", folder)
    return folder


def load_depth(path: Path, camera: pycolmap.Camera, width: int, height: int) -> Tensor:
    """[height, width] float32 depth of a training view from the depth map of its image (``camera``: the image's
    camera in the model), brought to the image's size, undistorted and downscaled as the image is, without blending
    neighbouring depths (nearest samples: a blend across an occlusion edge is a depth on neither surface).

    Raises:
        InputError: a depth map that is unreadable or not of the image's aspect ratio.
    """
    depth = read_depth_map(path)
    h, w = depth.shape
    if abs(w * camera.height - h * camera.width) > max(w, h):  # more than one pixel off the image's shape
        raise InputError(f"depth map is {w}x{h}, its image {camera.width}x{camera.height}: a depth map must have "
                         "its image's aspect ratio", path)
    depth, _ = resize_image(depth, None, camera.width, camera.height, cv2.INTER_NEAREST)
    depth, _ = undistort_image(depth, camera, cv2.INTER_NEAREST)
    depth, _ = resize_image(depth, None, width, height, cv2.INTER_NEAREST)
    return torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))


def load_views(reconstruction: pycolmap.Reconstruction, image_dir: Path, images: list[pycolmap.Image],
               max_side: int | None, holdout_every: int, depth_dir: Path | None = None) -> list[View]:
    """Read, undistort and downscale the images (and the depth maps in ``depth_dir`` of those that have one); image
    i (in name order) is held out when i % holdout_every == 0 (none when holdout_every is 0).

    Raises:
        InputError: an unreadable image, or one whose size differs from its camera's; an unusable depth map.
    """
    views = []
    for i, im in enumerate(images):
        source_camera = reconstruction.cameras[im.camera_id]
        pixels, camera = load_image(image_dir / im.name, source_camera, max_side, undistort=True)
        image = torch.from_numpy(np.round(np.clip(pixels, 0, 1) * 255).astype(np.uint8))
        depth_path = None if depth_dir is None else depth_map_path(depth_dir, im.name)
        depth = None if depth_path is None else load_depth(depth_path, source_camera, camera.width, camera.height)
        views.append(View(im.name, im.image_id, camera, matrix_from_rigid(im.cam_from_world()), image,
                          heldout=holdout_every > 0 and i % holdout_every == 0, depth=depth))
    n_held = sum(v.heldout for v in views)
    logger.info(f"Loaded {len(views)} views at {views[0].width}x{views[0].height} "
                f"({len(views) - n_held} training, {n_held} held out)")
    if depth_dir is not None:
        logger.info(f"Dense depth for {sum(v.depth is not None for v in views)} of {len(views)} views from {depth_dir}")
    return views


def _few(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")
