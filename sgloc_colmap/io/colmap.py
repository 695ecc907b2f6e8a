"""COLMAP reconstructions: loading with clear errors, intrinsics, undistortion to PINHOLE, validation."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..errors import InputError

MODEL_FILES = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
# Perspective models that COLMAP's undistorter maps to PINHOLE without losing much of the image.
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


def find_model_format(path: Path) -> str | None:
    """'.bin' or '.txt' when ``path`` holds a COLMAP model in that format, else None."""
    for ext in (".bin", ".txt"):
        if all((path / f"{name}{ext}").is_file() for name in MODEL_FILES):
            return ext
    return None


def load_reconstruction(path: str | Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary or text, any camera model).

    Raises:
        InputError: the folder does not exist, holds no COLMAP model, or the model is corrupt.
    """
    path = Path(path)
    if not path.is_dir():
        raise InputError("not a folder (expected a COLMAP model with cameras, images and points3D files)", path)
    if find_model_format(path) is None:
        raise InputError("not a COLMAP model: no cameras/images/points3D .bin or .txt files", path)
    if find_model_format(path) == ".txt":
        check_text_model(path)
    reconstruction = pycolmap.Reconstruction()
    try:
        reconstruction.read(path)
    except (ValueError, RuntimeError) as e:
        raise InputError(f"cannot read the COLMAP model: {e}", path)
    return reconstruction


def check_text_model(path: Path) -> None:
    """Check a text model's cameras and image poses line by line, so that a bad value is reported with its file and
    line (pycolmap's reader stops at an internal check that names neither).

    Raises:
        InputError: a camera line with an unknown model, a wrong parameter count or non-finite values; an image
            line with too few fields, non-numbers, NaN / INF or a zero quaternion, or an unknown camera id.
    """
    from .hloc_files import camera_from_fields  # the query lists' camera check, the same fields

    cameras_txt, images_txt = path / "cameras.txt", path / "images.txt"
    camera_ids = set()
    for lineno, line in enumerate(cameras_txt.read_text().splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < 4:
            raise InputError("expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'", cameras_txt, lineno)
        camera_from_fields(fields[1], fields[2], fields[3], fields[4:], cameras_txt, lineno)
        camera_ids.add(fields[0])
    lines = [(n, line) for n, line in enumerate(images_txt.read_text().splitlines(), start=1)
             if not line.startswith("#")]
    for lineno, line in lines[0::2]:  # each image: its pose line, then its (possibly empty) points line
        fields = line.split()
        if not fields:
            continue
        if len(fields) < 10:
            raise InputError("expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'", images_txt, lineno)
        try:
            values = np.array(fields[1:8], dtype=np.float64)
        except ValueError:
            raise InputError(f"image {fields[0]} ({fields[9]}): pose values must be numbers: "
                             f"{' '.join(fields[1:8])}", images_txt, lineno)
        if not np.all(np.isfinite(values)):
            raise InputError(f"image {fields[0]} ({fields[9]}): its pose contains NaN or INF", images_txt, lineno)
        if np.linalg.norm(values[:4]) < 1e-8:
            raise InputError(f"image {fields[0]} ({fields[9]}): its quaternion has zero norm", images_txt, lineno)
        if fields[8] not in camera_ids:
            raise InputError(f"image {fields[0]} ({fields[9]}): camera {fields[8]} is not in cameras.txt", images_txt,
                             lineno)


def intrinsics_matrix(camera: pycolmap.Camera) -> np.ndarray:
    """3x3 calibration matrix K (COLMAP pixel convention: centre of the top-left pixel at (0.5, 0.5))."""
    return np.asarray(camera.calibration_matrix(), dtype=np.float64)


def is_pinhole(camera: pycolmap.Camera) -> bool:
    """True for distortion-free models that a pinhole renderer can use as they are."""
    return camera.model.name in PINHOLE_MODELS


def pinhole_camera(camera: pycolmap.Camera) -> pycolmap.Camera:
    """The PINHOLE camera that undistorted images of ``camera`` have (COLMAP's undistorter)."""
    if is_pinhole(camera):
        fx, fy = camera.focal_length_x, camera.focal_length_y
        return pycolmap.Camera(
            model="PINHOLE", width=camera.width, height=camera.height,
            params=[fx, fy, camera.principal_point_x, camera.principal_point_y], camera_id=camera.camera_id,
        )
    undistorted = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), camera)
    undistorted.camera_id = camera.camera_id
    return undistorted


@functools.lru_cache(maxsize=8)
def _undistortion(model: str, width: int, height: int, params: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap tables (pixel-centred): where each pixel of the PINHOLE camera samples ``camera``'s image.

    COLMAP's undistorter samples each pinhole pixel centre's ray in the distorted image; the tables are that
    sampling computed once per camera, so that a stream of queries of one camera pays a remap only.
    """
    camera = pycolmap.Camera(model=model, width=width, height=height, params=list(params))
    pinhole = pinhole_camera(camera)
    x, y = np.meshgrid(np.arange(pinhole.width) + 0.5, np.arange(pinhole.height) + 0.5)
    rays = pinhole.cam_from_img(np.stack([x.ravel(), y.ravel()], 1))
    distorted = camera.img_from_cam(np.concatenate([rays, np.ones((len(rays), 1))], 1), check_cheirality=False)
    table = (distorted - 0.5).astype(np.float32).reshape(pinhole.height, pinhole.width, 2)
    return np.ascontiguousarray(table[..., 0]), np.ascontiguousarray(table[..., 1])


def undistort_image(image: np.ndarray, camera: pycolmap.Camera,
                    interpolation: int = cv2.INTER_LINEAR) -> tuple[np.ndarray, pycolmap.Camera]:
    """Undistort an image of ``camera`` to its PINHOLE camera (COLMAP's undistorter: the camera of
    :func:`pinhole_camera`, bilinear sampling, black outside the image).

    Args:
        image: HxWx3 uint8 or float32 in [0, 1] (or any HxW map), of size camera.height x camera.width.
        interpolation: OpenCV's; ``cv2.INTER_NEAREST`` for maps that must not blend neighbours (depth).
    Returns:
        (undistorted image of the same dtype, PINHOLE camera).
    """
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]} but its camera is {camera.width}x{camera.height}")
    if is_pinhole(camera):
        return image, pinhole_camera(camera)
    map_x, map_y = _undistortion(camera.model.name, camera.width, camera.height, tuple(camera.params))
    return cv2.remap(image, map_x, map_y, interpolation, borderMode=cv2.BORDER_CONSTANT), pinhole_camera(camera)


def registered_images(reconstruction: pycolmap.Reconstruction) -> list[pycolmap.Image]:
    """Images with a pose, sorted by name."""
    return sorted((im for im in reconstruction.images.values() if im.has_pose), key=lambda im: im.name)


def camera_problem(camera: pycolmap.Camera) -> str | None:
    """Why ``camera`` cannot be used (unsupported model, wrong parameter count, non-finite or implausible values:
    a focal length outside 0.1-10x the image size, a principal point outside the image), or None."""
    if camera.model.name not in SUPPORTED_MODELS:
        return (f"the camera model {camera.model.name} is not supported (supported: {', '.join(SUPPORTED_MODELS)}; "
                "undistort fisheye images first)")
    if min(camera.width, camera.height) <= 0:
        return f"image size must be positive, got {camera.width}x{camera.height}"
    if not camera.verify_params():
        expected = len(pycolmap.Camera.create_from_model_name(0, camera.model.name, 1.0, 1, 1).params)
        return f"camera model {camera.model.name} takes {expected} parameters, got {len(camera.params)}"
    if not np.all(np.isfinite(camera.params)):
        return "camera parameters must be finite"
    if camera.has_bogus_params(0.1, 10.0, 2.0):
        return (f"implausible {camera.model.name} parameters {np.round(camera.params, 3).tolist()} for "
                f"{camera.width}x{camera.height} (focal lengths must be 0.1-10x the image size, the principal point "
                "inside the image)")
    return None


def pose_problem(image: pycolmap.Image) -> str | None:
    """Why the registered ``image``'s pose cannot be used (NaN / INF values), or None."""
    pose = image.cam_from_world()
    if not (np.all(np.isfinite(pose.rotation.quat)) and np.all(np.isfinite(pose.translation))):
        return f"image {image.image_id} ({image.name}): its pose contains NaN or INF"
    return None


def validate_project(reconstruction: pycolmap.Reconstruction, image_dir: str | Path,
                     images: list[pycolmap.Image] | None = None, need_points: bool = True) -> list[str]:
    """Problems that would stop mapping from this project: empty model, no 3D points (unless not ``need_points``),
    unsupported or invalid cameras, non-finite poses, missing images; ``images``: only those (default: every
    registered image).

    Returns:
        One human-readable line per problem (empty when the project is usable).
    """
    image_dir = Path(image_dir)
    problems = []
    if not image_dir.is_dir():
        problems.append(f"{image_dir}: image folder not found")
    registered = registered_images(reconstruction)
    if not registered:
        problems.append("the model has no registered images")
    if need_points and reconstruction.num_points3D() == 0:
        problems.append("the model has no 3D points (run `sgloc convert triangulate` first)")
    images = registered if images is None else images
    for camera_id in sorted({im.camera_id for im in images}):
        why = camera_problem(reconstruction.cameras[camera_id])
        if why:
            problems.append(f"camera {camera_id}: {why}")
    problems += [why for why in map(pose_problem, images) if why]
    if image_dir.is_dir():
        missing = [im.name for im in images if not (image_dir / im.name).is_file()]
        if missing:
            problems.append(f"{image_dir}: {len(missing)} image(s) of the model are missing: "
                            + ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else ""))
    return problems
