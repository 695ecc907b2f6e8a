"""Known-pose triangulation: a complete COLMAP model (with 3D points) from a model that has poses only.

As hloc's ``triangulation.main``: extract features, match image pairs, keep the matches that the known poses
confirm, write a COLMAP database and let COLMAP triangulate (with bundle adjustment of the points only: poses and
intrinsics stay fixed). Pairs come from the poses: every image is paired with its nearest neighbours by camera
centre whose viewing directions differ by less than ``max_angle``.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from .. import logger
from ..errors import InputError
from ..io import (
    check_writable,
    load_image,
    load_reconstruction,
    registered_images,
    validate_project,
    write_pairs,
)
from .api import Features, extract, match_features


def pairs_from_poses(images: list[pycolmap.Image], num_neighbors: int, max_angle: float) -> list[tuple[int, int]]:
    """Unordered image-id pairs (i < j): each image with its ``num_neighbors`` nearest cameras that look alike."""
    ids = np.array([im.image_id for im in images])
    centers = np.stack([im.projection_center() for im in images])
    directions = np.stack([im.viewing_direction() for im in images])
    dist = np.linalg.norm(centers[:, None] - centers[None], axis=-1)
    angle = np.rad2deg(np.arccos(np.clip(directions @ directions.T, -1.0, 1.0)))
    dist[(angle > max_angle) | np.eye(len(ids), dtype=bool)] = np.inf
    pairs = set()
    for i in range(len(ids)):
        for j in np.argsort(dist[i])[:num_neighbors]:
            if np.isfinite(dist[i, j]):
                pairs.add((min(ids[i], ids[j]), max(ids[i], ids[j])))
    return sorted((int(a), int(b)) for a, b in pairs)


def epipolar_errors(
    kpts0: np.ndarray, kpts1: np.ndarray, image0: pycolmap.Image, image1: pycolmap.Image
) -> np.ndarray:
    """Sampson distance in pixels [M] of correspondences under the known relative pose (any camera model)."""
    cam0, cam1 = image0.camera, image1.camera
    x0, x1 = cam0.cam_from_img(kpts0.astype(np.float64)), cam1.cam_from_img(kpts1.astype(np.float64))
    cam1_from_cam0 = image1.cam_from_world() * image0.cam_from_world().inverse()
    E = pycolmap.essential_matrix_from_pose(cam1_from_cam0)
    sq = np.asarray(pycolmap.compute_squared_sampson_error(x0, x1, E))
    return np.sqrt(sq) * 0.5 * (cam0.mean_focal_length() + cam1.mean_focal_length())


@contextlib.contextmanager
def quiet_colmap() -> Iterator[None]:
    """COLMAP logs every triangulated image at INFO level; keep warnings and errors only."""
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 1
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def create_database(reference: pycolmap.Reconstruction, path: Path) -> pycolmap.Database:
    """A fresh COLMAP database holding the reference's rigs, cameras, frames and images with their ids."""
    path.unlink(missing_ok=True)
    db = pycolmap.Database.open(path)
    for rig in reference.rigs.values():
        db.write_rig(rig, use_rig_id=True)
    for camera in reference.cameras.values():
        camera = copy.deepcopy(camera)
        camera.has_prior_focal_length = True
        db.write_camera(camera, use_camera_id=True)
    for frame in reference.frames.values():
        db.write_frame(frame, use_frame_id=True)
    for image in reference.images.values():
        db.write_image(pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
                       use_image_id=True)
    return db


def main(
    model_dir: Path,
    image_dir: Path,
    out_dir: Path,
    conf: str | dict = "disk+lightglue",
    num_neighbors: int = 10,
    max_angle: float = 60.0,
    max_error: float = 4.0,
    min_num_matches: int = 15,
    max_side: int | None = None,
    extract_image: Callable[[Path, pycolmap.Image], Features] | None = None,
) -> pycolmap.Reconstruction:
    """Triangulate ``model_dir`` (poses, no points needed) with features from ``image_dir`` into ``out_dir``.

    Args:
        conf: feature preset of ``sgloc_colmap.features.confs`` (or a dict).
        max_error: epipolar (Sampson) threshold in pixels for a match to be kept.
        max_side: downscale images to this longer side for extraction (keypoints are scaled back).
        extract_image: the features of a registered image from its file's path (full-resolution pixels, as
            ``extract`` gives them with ``conf``), e.g. a cache's, instead of extracting them here; not with
            ``max_side``.
    """
    if extract_image is not None and max_side is not None:
        raise ValueError("extract_image gives full-resolution features: not with max_side")
    model_dir, image_dir, out_dir = Path(model_dir), Path(image_dir), Path(out_dir)
    reference = load_reconstruction(model_dir)
    images = registered_images(reference)
    if len(images) < 2:
        raise InputError(f"known-pose triangulation needs at least 2 registered images, found {len(images)}", model_dir)
    # every input checked before the first extraction: cameras, poses, image files (3D points are what it makes)
    problems = validate_project(reference, image_dir, images, need_points=False)
    if problems:
        raise InputError("; ".join(problems), model_dir)
    check_writable(out_dir / "points3D.bin", "triangulated model")

    features: dict[int, Features] = {}
    for image in tqdm(images, desc="extract", unit="img"):
        if extract_image is not None:
            features[image.image_id] = extract_image(image_dir / image.name, image)
            continue
        pixels, camera = load_image(image_dir / image.name, image.camera, max_side=max_side)
        feats = extract(pixels, conf)
        scale = np.array([image.camera.width / camera.width, image.camera.height / camera.height])
        # Back to the model's full-resolution pixels, image size (LightGlue normalises by it) and SIFT sizes too.
        feats = dataclasses.replace(
            feats, keypoints=(feats.keypoints * scale).astype(np.float32),
            image_size=(image.camera.width, image.camera.height),
            scales=None if feats.scales is None else (feats.scales * scale.mean()).astype(np.float32))
        features[image.image_id] = feats

    pairs = pairs_from_poses(images, num_neighbors, max_angle)
    write_pairs(out_dir / "pairs.txt", [(reference.images[a].name, reference.images[b].name) for a, b in pairs])
    db = create_database(reference, out_dir / "database.db")
    for image_id, feats in features.items():
        db.write_keypoints(image_id, feats.keypoints.astype(np.float32))
    num_verified = 0
    for id0, id1 in tqdm(pairs, desc="match", unit="pair"):
        matches, _ = match_features(features[id0], features[id1], conf)
        if len(matches) == 0:
            continue
        db.write_matches(id0, id1, matches.astype(np.uint32))
        err = epipolar_errors(
            features[id0].keypoints[matches[:, 0]], features[id1].keypoints[matches[:, 1]],
            reference.images[id0], reference.images[id1],
        )
        inliers = matches[err < max_error]
        if len(inliers) >= min_num_matches:
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = inliers.astype(np.uint32)
            db.write_two_view_geometry(id0, id1, geometry)
            num_verified += 1
    db.close()
    logger.info(f"{num_verified}/{len(pairs)} pairs verified by the known poses; triangulating...")

    options = pycolmap.IncrementalPipelineOptions()
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    with quiet_colmap():
        reconstruction = pycolmap.triangulate_points(
            reference, out_dir / "database.db", image_dir, out_dir, clear_points=True, options=options
        )
    logger.info(
        f"Triangulated {reconstruction.num_points3D()} points, mean track length "
        f"{reconstruction.compute_mean_track_length():.2f}, mean reprojection error "
        f"{reconstruction.compute_mean_reprojection_error():.3f} px; model written to {out_dir}"
    )
    return reconstruction
