"""Training views: the selected registered images, undistorted to PINHOLE and downscaled with consistent
intrinsics, every n-th one held out for evaluation; all checks on the inputs happen here, before training.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch
from torch import Tensor

from .. import logger
from ..errors import InputError
from ..io import intrinsics_matrix, load_image, matrix_from_rigid, parse_image_list, registered_images, validate_project


@dataclass
class View:
    """One posed image at training resolution.

    ``camera`` is the PINHOLE camera of ``image`` (COLMAP pixel convention), ``cam_from_world`` [4, 4]
    world-to-camera, ``image`` [H, W, 3] uint8 (kept compact; see :meth:`rgb`).
    """

    name: str
    image_id: int
    camera: pycolmap.Camera
    cam_from_world: np.ndarray
    image: Tensor
    heldout: bool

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


def load_views(reconstruction: pycolmap.Reconstruction, image_dir: Path, images: list[pycolmap.Image],
               max_side: int | None, holdout_every: int) -> list[View]:
    """Read, undistort and downscale the images; image i (in name order) is held out when i % holdout_every == 0.

    Raises:
        InputError: an unreadable image, or one whose size differs from its camera's.
    """
    views = []
    for i, im in enumerate(images):
        pixels, camera = load_image(image_dir / im.name, reconstruction.cameras[im.camera_id], max_side, undistort=True)
        image = torch.from_numpy(np.round(np.clip(pixels, 0, 1) * 255).astype(np.uint8))
        views.append(View(im.name, im.image_id, camera, matrix_from_rigid(im.cam_from_world()), image,
                          heldout=i % holdout_every == 0))
    n_held = sum(v.heldout for v in views)
    logger.info(f"Loaded {len(views)} views at {views[0].width}x{views[0].height} "
                f"({len(views) - n_held} training, {n_held} held out)")
    return views


def _few(names: list[str], limit: int = 5) -> str:
    return ", ".join(names[:limit]) + (f" and {len(names) - limit} more" if len(names) > limit else "")
