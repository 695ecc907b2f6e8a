"""Dense depth maps in COLMAP's dense-workspace layout, read and written through ``pycolmap.DepthMap``.

``DEPTH_DIR/<image name>.geometric.bin`` (else ``.photometric.bin``): z-depth along the camera axis, in the model's
units, for the pixels of the image as its camera in the model describes them (a depth map may be smaller than the
image, as COLMAP's ``PatchMatchStereo.max_image_size`` makes them, with the same aspect ratio); 0 or less: no depth.
A COLMAP dense workspace keeps them in ``stereo/depth_maps/`` beside ``sparse/`` and ``images/``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pycolmap

from ..errors import InputError

SUFFIXES = (".geometric.bin", ".photometric.bin")  # COLMAP's fused-consistency depth first
WORKSPACE_FOLDER = Path("stereo") / "depth_maps"


def find_depth_maps(*project_paths: str | Path) -> Path | None:
    """The ``stereo/depth_maps`` folder of the COLMAP workspace that holds one of ``project_paths`` (a sparse model
    folder, an image folder: their parent is the workspace), or None."""
    for path in project_paths:
        folder = Path(path).parent / WORKSPACE_FOLDER
        if folder.is_dir():
            return folder
    return None


def depth_map_path(depth_dir: str | Path, image_name: str) -> Path | None:
    """The depth map of ``image_name`` (its name in the model) in ``depth_dir``, or None when it has none."""
    for suffix in SUFFIXES:
        path = Path(depth_dir) / (image_name + suffix)
        if path.is_file():
            return path
    return None


def read_depth_map(path: str | Path) -> np.ndarray:
    """[H, W] float32 depth, 0 where the map has none (non-finite or non-positive values).

    Raises:
        InputError naming the file: unreadable, or not a single-channel COLMAP depth map.
    """
    depth_map = pycolmap.DepthMap()
    try:
        depth_map.read(str(path))
    except ValueError as e:
        raise InputError(f"not a COLMAP depth map ({str(e).splitlines()[0]})", path)
    depth = np.asarray(depth_map.to_array(), dtype=np.float32)
    if depth.ndim != 2 or depth.size == 0:
        raise InputError(f"expected a single-channel depth map, got shape {depth.shape}", path)
    # the reader does not notice a file cut short: its header ("W&H&C&") and the float32 pixels must fill it
    with open(path, "rb") as f:
        header = f.read(64)
    expected = len(b"&".join(header.split(b"&")[:3])) + 1 + depth.size * 4
    if os.path.getsize(path) != expected:
        raise InputError(f"a {depth.shape[1]}x{depth.shape[0]} depth map takes {expected} bytes, the file has "
                         f"{os.path.getsize(path)} (cut short or not a depth map)", path)
    return np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)


def write_depth_map(path: str | Path, depth: np.ndarray) -> None:
    """Write ``depth`` [H, W] (0: none) as a COLMAP depth map, atomically (a temporary file, then a rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    valid = depth[depth > 0]
    depth_min, depth_max = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 0.0)
    partial = path.with_name(path.name + f".partial-{os.getpid()}")
    pycolmap.DepthMap.from_array(depth, depth_min, depth_max).write(str(partial))
    os.replace(partial, path)
