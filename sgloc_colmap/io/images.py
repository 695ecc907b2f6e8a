"""Image loading, and resizing that keeps a camera's intrinsics consistent with the pixels."""

from __future__ import annotations

import contextlib
import copy
import os
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import InputError
from .colmap import undistort_image


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as RGB.

    Returns:
        HxWx3 float32 in [0, 1].
    Raises:
        InputError: the file is missing or cannot be decoded.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("image not found", path)
    with decoder_messages() as messages:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.size == 0:
        raise InputError("cannot decode image (corrupt or unsupported format)", path)
    problems = [line for line in messages if line.startswith(DECODER_PROBLEMS)]
    if problems:  # libjpeg / libpng return what they could decode and only say so on stderr
        raise InputError(f"image decodes with errors (truncated or corrupt: {problems[0]})", path)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0


# What libjpeg and libpng print when they decode only part of a file, or decode damaged data.
DECODER_PROBLEMS = ("Premature end of JPEG", "Corrupt JPEG data", "Invalid JPEG", "Bogus", "JPEG datastream",
                    "Unsupported marker", "libpng error", "libpng warning", "IDAT", "Huffman", "Not a JPEG")


@contextlib.contextmanager
def decoder_messages() -> Iterator[list[str]]:
    """Collect what C libraries write to the process's stderr (file descriptor 2) inside the block: the lines are
    in the yielded list afterwards, and written on to stderr as well, so nothing is swallowed."""
    lines: list[str] = []
    sys.stderr.flush()
    with tempfile.TemporaryFile() as captured:
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            yield lines
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            text = captured.read().decode(errors="replace")
            if text:
                sys.stderr.write(text)
            lines += [line.strip() for line in text.splitlines() if line.strip()]


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write an HxWx3 RGB image (float in [0, 1] or uint8)."""
    pixels = image if image.dtype == np.uint8 else np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)):
        raise InputError("cannot write image", path)


def scaled_size(width: int, height: int, max_side: int | None) -> tuple[int, int]:
    """(width, height) scaled so that the longer side is at most ``max_side`` (never enlarged)."""
    if max_side is None or max(width, height) <= max_side:
        return width, height
    scale = max_side / max(width, height)
    return max(1, round(width * scale)), max(1, round(height * scale))


def resize_image(
    image: np.ndarray, camera: pycolmap.Camera | None, width: int, height: int, interpolation: int | None = None
) -> tuple[np.ndarray, pycolmap.Camera | None]:
    """Resize an image to width x height and rescale its camera's intrinsics to match.

    The camera is copied: focal lengths and principal point scale per axis, which is exact in the COLMAP
    pixel convention (pixel centres at +0.5). ``interpolation``: OpenCV's (None: area averaging down, bilinear up).
    """
    h0, w0 = image.shape[:2]
    if (w0, h0) != (width, height):
        if interpolation is None:
            interpolation = cv2.INTER_AREA if width < w0 else cv2.INTER_LINEAR
        image = cv2.resize(image, (width, height), interpolation=interpolation)
    if camera is not None:
        camera = copy.deepcopy(camera)
        camera.rescale(width, height)
    return image, camera


def load_image(
    path: str | Path,
    camera: pycolmap.Camera | None = None,
    max_side: int | None = None,
    undistort: bool = False,
) -> tuple[np.ndarray, pycolmap.Camera | None]:
    """Read an image, check it against its camera, optionally undistort to PINHOLE and downscale.

    Returns:
        (HxWx3 float32 image in [0, 1], the camera that describes the returned pixels, or None).
    Raises:
        InputError: missing/corrupt file, or an image whose size differs from its camera's.
    """
    image = read_image(path)
    if camera is not None:
        h, w = image.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise InputError(
                f"image is {w}x{h} but its intrinsics say {camera.width}x{camera.height}", path
            )
        if undistort:
            image, camera = undistort_image(image, camera)
    width, height = scaled_size(image.shape[1], image.shape[0], max_side)
    return resize_image(image, camera, width, height)
