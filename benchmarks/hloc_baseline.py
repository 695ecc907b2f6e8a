"""hloc-style structure-based localization baseline (hloc's ``localize_sfm`` without covisibility clustering).

The query is matched (local features + matcher of ``sgloc_colmap.features``, DISK+LightGlue by default) to a list
of mapping images (retrieved pairs, or all of them); each match to a keypoint that has a 3D point in the
known-pose triangulated model gives a 2D-3D correspondence; pycolmap's LO-RANSAC P3P + refinement estimates the
pose. A query whose PnP fails gets the pose of its first paired image, as hloc does.

What it shares with the package and where it differs on purpose: the features, the matcher and the association of
keypoints with the model's observations (``sgloc_colmap.localization.associate_points3D``) are the package's; its
2D-3D pairs and PnP follow hloc's ``pose_from_cluster`` instead of the photo finish's (each (keypoint, 3D point) once
in index order, over the paired images; pycolmap's default refinement options, where the package's PnP tightens the
gradient tolerance for its sub-pixel render matches), so that it stays an hloc-style reference.

The mapping images' features are extracted again with the settings of the triangulation
(``data_tools.triangulation``: same conf, same ``max_side``) and tied to the model's 3D points by keypoint
position: the model's ``points2D`` are exactly the triangulation's keypoints (COLMAP pixel convention), and the
extractors are deterministic, so each keypoint finds its observation at distance ~0.

    python -m benchmarks.hloc_baseline --reference-sfm TRIANGULATED --images DIR --queries LIST \
        --results FILE [--retrieval PAIRS] [--features disk+lightglue] [--max-side PX]
"""

from __future__ import annotations

import argparse
import pickle
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from tqdm import tqdm

from sgloc_colmap import logger
from sgloc_colmap.errors import InputError
from sgloc_colmap.features import Features, extract, match_features
from sgloc_colmap.io import (
    atomic_write,
    load_image,
    load_reconstruction,
    parse_image_list,
    parse_retrieval,
    registered_images,
    write_logs,
    write_poses,
)
from sgloc_colmap.localization import associate_points3D

ASSOCIATION_TOLERANCE = 0.5  # pixels: a re-extracted keypoint and the model's observation of it coincide


@dataclass
class ReferenceImage:
    """Features of one mapping image, in its model camera's pixel frame (COLMAP convention).

    Attributes:
        features: keypoints ``[N, 2]``, descriptors ``[N, D]``...
        point3D_ids: ``[N]`` int64, the model's 3D point seen at each keypoint, -1 where none.
    """

    features: Features
    point3D_ids: np.ndarray


def extract_at(path: Path, camera: pycolmap.Camera, conf: str | dict, max_side: int | None) -> Features:
    """Features of an image file, extracted at ``max_side`` and returned in ``camera``'s pixel frame."""
    pixels, scaled = load_image(path, camera, max_side=max_side)
    feats = extract(pixels, conf)
    scale = np.array([camera.width / scaled.width, camera.height / scaled.height], np.float32)
    feats.keypoints = (feats.keypoints * scale).astype(np.float32)
    feats.image_size = (camera.width, camera.height)
    return feats


def reference_features(
    model: pycolmap.Reconstruction, image_dir: Path, conf: str | dict, max_side: int | None, cache: Path | None = None
) -> dict[str, ReferenceImage]:
    """{name: ReferenceImage} of every registered image of a triangulated model; cached in ``cache`` (a pickle)."""
    if cache is not None and cache.is_file():
        with open(cache, "rb") as f:
            return pickle.load(f)
    reference = {}
    for image in tqdm(registered_images(model), desc="baseline: reference features", unit="img"):
        feats = extract_at(image_dir / image.name, image.camera, conf, max_side)
        point3D_ids = associate_points3D(feats.keypoints, image, ASSOCIATION_TOLERANCE)
        reference[image.name] = ReferenceImage(feats, point3D_ids)
    associated = np.mean([np.mean(r.point3D_ids >= 0) for r in reference.values()])
    logger.info(f"Baseline reference: {len(reference)} images, {associated:.0%} of the keypoints have a 3D point")
    if cache is not None:
        atomic_write(cache, pickle.dumps(reference))
    return reference


def correspondences(
    query: Features, db_names: list[str], reference: dict[str, ReferenceImage], model: pycolmap.Reconstruction,
    conf: str | dict,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Unique (query keypoint, 3D point) pairs through the matches to ``db_names``, as hloc's ``pose_from_cluster``.

    Returns:
        ``points2D`` ``[M, 2]`` (query pixels), ``points3D`` ``[M, 3]`` (world), and the number of raw matches.
    """
    pairs: set[tuple[int, int]] = set()
    num_matches = 0
    for name in db_names:
        ref = reference[name]
        matches, _ = match_features(query, ref.features, conf)
        num_matches += len(matches)
        ids = ref.point3D_ids[matches[:, 1]]
        pairs.update(zip(matches[ids >= 0, 0].tolist(), ids[ids >= 0].tolist()))
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 3)), num_matches
    kp_idx, p3d_ids = map(np.array, zip(*sorted(pairs)))
    points3D = np.array([model.points3D[int(i)].xyz for i in p3d_ids])
    return query.keypoints[kp_idx].astype(np.float64), points3D, num_matches


def estimate_pose(
    points2D: np.ndarray, points3D: np.ndarray, camera: pycolmap.Camera, max_error: float, random_seed: int = -1
) -> dict[str, Any] | None:
    """pycolmap LO-RANSAC absolute pose + refinement (hloc's defaults but the threshold: unseeded, as hloc); None
    when it fails."""
    if len(points2D) < 4:
        return None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error
    options.ransac.random_seed = random_seed
    return pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, options)


class Baseline:
    """Structure-based localizer over a known-pose triangulated COLMAP model.

    Args:
        model: the triangulated model (poses + 3D points with tracks); image_dir: its images.
        conf: feature preset (the triangulation's); max_side: the triangulation's extraction size.
        ransac_max_error: RANSAC threshold in pixels of the query image as given (hloc: 12).
        cache: pickle file for the mapping images' features.
        random_seed: the RANSAC's seed (-1: random, as hloc; a fixed one makes a benchmark table reproducible).
    """

    def __init__(self, model: str | Path | pycolmap.Reconstruction, image_dir: str | Path,
                 conf: str | dict = "disk+lightglue", max_side: int | None = None, ransac_max_error: float = 12.0,
                 cache: str | Path | None = None, random_seed: int = -1):
        self.model = model if isinstance(model, pycolmap.Reconstruction) else load_reconstruction(model)
        if self.model.num_points3D() == 0:
            raise InputError("the baseline needs a model with 3D points (run known-pose triangulation first)")
        self.conf, self.max_side, self.ransac_max_error = conf, max_side, ransac_max_error
        self.random_seed = random_seed
        self.reference = reference_features(self.model, Path(image_dir), conf, max_side,
                                            None if cache is None else Path(cache))
        self.pose_of = {im.name: im.cam_from_world() for im in registered_images(self.model)}

    def localize(self, path: str | Path, camera: pycolmap.Camera, db_names: list[str] | None = None) -> dict[str, Any]:
        """Localize the query image file at ``path`` (intrinsics ``camera``) against ``db_names`` (default: all).

        Returns:
            dict with ``cam_from_world`` (pycolmap.Rigid3d; the first db image's pose when PnP fails),
            ``num_inliers``, ``inlier_mask`` ``[M]``, ``points2D`` / ``points3D`` ``[M, 2|3]``, ``num_matches``,
            ``success``, ``reason``, ``timings`` {"extract", "match", "pnp", "total"} in seconds.
        """
        db_names = list(self.reference) if db_names is None else [n for n in db_names if n in self.reference]
        if not db_names:
            raise InputError("no paired image is in the baseline's reference model", Path(path))
        start = time.perf_counter()
        query = extract_at(Path(path), camera, self.conf, self.max_side)
        extracted = time.perf_counter()
        points2D, points3D, num_matches = correspondences(query, db_names, self.reference, self.model, self.conf)
        matched = time.perf_counter()
        ret = estimate_pose(points2D, points3D, camera, self.ransac_max_error, self.random_seed)
        done = time.perf_counter()
        out = {
            "points2D": points2D, "points3D": points3D, "num_matches": num_matches, "db": db_names,
            "timings": {"extract": extracted - start, "match": matched - extracted, "pnp": done - matched,
                        "total": done - start},
        }
        if ret is None:
            return {**out, "cam_from_world": self.pose_of[db_names[0]], "num_inliers": 0,
                    "inlier_mask": np.zeros(len(points2D), bool), "success": False,
                    "reason": f"PnP failed with {len(points2D)} 2D-3D correspondences: pose of {db_names[0]}"}
        return {**out, "cam_from_world": ret["cam_from_world"], "num_inliers": int(ret["num_inliers"]),
                "inlier_mask": np.asarray(ret["inlier_mask"], bool), "success": True, "reason": None}


def main(reference_sfm: str | Path, queries: str | Path, results: str | Path, images: str | Path,
         retrieval: str | Path | None = None, query_images: str | Path | None = None,
         conf: str | dict = "disk+lightglue", max_side: int | None = None, cache: str | Path | None = None,
         random_seed: int = -1) -> dict[str, dict[str, Any]]:
    """Localize every query of an hloc query list; writes hloc's results file and ``<results>_logs.pkl``.

    Args:
        reference_sfm: known-pose triangulated model; images: its image folder.
        queries: hloc query list with intrinsics; query_images: their folder (default: ``images``).
        retrieval: hloc pairs file (default: every query against all mapping images).
        random_seed: the RANSAC's seed (-1: random, as hloc).
    Returns:
        {query name: the output of :meth:`Baseline.localize`}.
    """
    baseline = Baseline(reference_sfm, images, conf, max_side, cache=cache, random_seed=random_seed)
    pairs = parse_retrieval(retrieval) if retrieval is not None else {}
    query_dir = Path(query_images or images)
    outputs = {}
    for name, camera in tqdm(parse_image_list(queries, with_intrinsics=True), desc="baseline: localize", unit="img"):
        outputs[name] = baseline.localize(query_dir / name, camera, pairs.get(name) if retrieval else None)
    write_poses(results, {name: out["cam_from_world"] for name, out in outputs.items()}, prepend_camera_name="/" in
                next(iter(outputs)))
    write_logs(results, {"features": conf, "retrieval": str(retrieval), "loc": {
        name: {k: v for k, v in out.items() if k not in ("points2D", "points3D")} for name, out in outputs.items()}})
    failed = sum(not out["success"] for out in outputs.values())
    logger.info(f"Baseline localized {len(outputs) - failed}/{len(outputs)} queries (the rest got their first "
                f"paired image's pose); results in {results}")
    return outputs


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--reference-sfm", type=Path, required=True, help="known-pose triangulated COLMAP model")
    parser.add_argument("--images", type=Path, required=True, help="mapping image folder")
    parser.add_argument("--queries", type=Path, required=True, help="hloc query list with intrinsics")
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--retrieval", type=Path, help="hloc pairs file (default: all mapping images)")
    parser.add_argument("--query-images", type=Path, help="query image folder (default: --images)")
    parser.add_argument("--features", default="disk+lightglue")
    parser.add_argument("--max-side", type=int, help="the triangulation's extraction size")
    parser.add_argument("--random-seed", type=int, default=-1, help="RANSAC seed (default -1: random, as hloc)")
    args = parser.parse_args()
    main(args.reference_sfm, args.queries, args.results, args.images, args.retrieval, args.query_images,
         args.features, args.max_side, random_seed=args.random_seed)
