"""Structure-based localization from hloc's feature and match files: hloc's ``localize_sfm`` for one query.

The query's keypoints (``features.h5``) matched with its retrieved reference images (``matches.h5``) give 2D-3D
matches through the reference model's tracks, each (query keypoint, 3D point) once; pycolmap's LO-RANSAC P3P and
refinement estimates the pose. With covisibility clustering the retrieved images are split into covisible groups
and the group whose pose has the most inliers wins. Where hloc is importable its own functions do this
(``hloc.localize_sfm.QueryLocalizer``, ``pose_from_cluster``, ``do_covisibility_clustering``), so the result is
hloc's; elsewhere the same steps run here. Each query's log holds hloc's keys with hloc's meanings.

Pixel convention: hloc's files use a top-left pixel centre at (0, 0); the query keypoints in the logs and the PnP are
in COLMAP's (0.5, 0.5), as hloc's.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pycolmap

from .. import logger
from ..errors import InputError
from ..io import check_hloc_entries, matrix_from_rigid, read_keypoints, read_matches
from .geometry import project_through


@dataclass
class StructurePose:
    """A structure-based pose handed to the :class:`~.localizer.Localizer`: ``cam_from_world``, its PnP inliers and
    its 2D-3D matches, ``points2D`` ``[M, 2]`` (the query's pixels as given, COLMAP convention) and ``points3D``
    ``[M, 3]`` (the scene depth that scales a pose change; the photo finish pools them with its own)."""

    cam_from_world: pycolmap.Rigid3d
    num_inliers: int
    points2D: np.ndarray
    points3D: np.ndarray

    @classmethod
    def from_log(cls, ret: dict[str, Any], log: dict[str, Any],
                 reconstruction: pycolmap.Reconstruction) -> StructurePose:
        """From a PnP result and the log (the best cluster's with clustering) of :meth:`StructureLocalizer.localize`."""
        part = log["log_clusters"][log["best_cluster"]] if log.get("covisibility_clustering") else log
        xyz = np.array([reconstruction.points3D[p].xyz for p in part["points3D_ids"]]).reshape(-1, 3)
        keypoints = np.asarray(part["keypoints_query"], dtype=np.float64).reshape(-1, 2)
        return cls(ret["cam_from_world"], int(ret["num_inliers"]), keypoints, xyz)


def hloc_localize_sfm() -> ModuleType | None:
    """hloc's ``localize_sfm`` module when hloc is importable, else None."""
    try:
        from hloc import localize_sfm
    except ImportError:
        return None
    return localize_sfm


def estimation_config(ransac_thresh: float, config: dict[str, Any] | None) -> dict[str, Any]:
    """hloc's PnP options: ``ransac_thresh`` (pixels) as the RANSAC error, overridden by ``config``'s entries."""
    return {"estimation": {"ransac": {"max_error": ransac_thresh}}, **(config or {})}


def covisibility_clusters(image_ids: Sequence[int], reconstruction: pycolmap.Reconstruction) -> list[list[int]]:
    """``image_ids`` split into groups connected by shared 3D points, largest first (hloc's
    ``do_covisibility_clustering``)."""
    wanted, visited, clusters = set(image_ids), set(), []
    for image_id in image_ids:
        if image_id in visited:
            continue
        clusters.append([])
        queue = {image_id}
        while queue:
            current = queue.pop()
            if current in visited:
                continue
            visited.add(current)
            clusters[-1].append(current)
            connected = {el.image_id for p in reconstruction.images[current].get_observation_points2D()
                         for el in reconstruction.points3D[p.point3D_id].track.elements}
            queue |= (connected & wanted) - visited
    return sorted(clusters, key=len, reverse=True)


class StructureLocalizer:
    """hloc's structure-based localization against one reference SfM model and its feature / match files.

    Args:
        reconstruction: the reference model (with 3D points) the features were triangulated into;
        features, matches: hloc's ``features.h5`` (query keypoints) and ``matches.h5`` (query-reference pairs);
        ransac_thresh: RANSAC error in pixels; covisibility_clustering: as hloc's option;
        config: hloc's ``{"estimation": ..., "refinement": ...}`` PnP options;
        use_hloc: use hloc's functions when it is importable (False: always this module's).
    Raises:
        InputError: the model has no 3D points, or a file is missing.
    """

    def __init__(self, reconstruction: pycolmap.Reconstruction, features: str | Path, matches: str | Path,
                 ransac_thresh: float = 12, covisibility_clustering: bool = False,
                 config: dict[str, Any] | None = None, use_hloc: bool = True):
        for path in (features, matches):
            if not Path(path).is_file():
                raise InputError("file not found", path)
        if reconstruction.num_points3D() == 0:
            raise InputError("the reference SfM model has no 3D points (triangulate it first)")
        self.reconstruction = reconstruction
        self.features, self.matches = Path(features), Path(matches)
        self.config = estimation_config(ransac_thresh, config)
        self.covisibility_clustering = covisibility_clustering
        self.hloc = hloc_localize_sfm() if use_hloc else None
        self._hloc_localizer = None if self.hloc is None else self.hloc.QueryLocalizer(reconstruction, self.config)
        self.image_ids = {im.name: image_id for image_id, im in reconstruction.images.items()}

    def db_ids(self, names: Sequence[str]) -> list[int]:
        """Reference image ids of the retrieved ``names`` that the model holds, in order."""
        missing = [n for n in names if n not in self.image_ids]
        if missing:
            logger.warning(f"{len(missing)} retrieved images are not in the reference model (e.g. {missing[0]})")
        return [self.image_ids[n] for n in names if n in self.image_ids]

    def localize(self, name: str, camera: pycolmap.Camera, db_ids: Sequence[int]) -> tuple[dict | None, dict]:
        """Pose of query ``name`` from its retrieved reference images.

        Returns:
            (pycolmap's PnP result with "camera" added, or None when no pose was found; hloc's log entry: "db",
            "PnP_ret", "keypoints_query", "points3D_ids", "points3D_xyz", "num_matches", "keypoint_index_to_db",
            "covisibility_clustering", or with clustering "db", "best_cluster", "log_clusters").
        Raises:
            InputError: the query or a pair is missing from the feature / match files.
        """
        db_ids = list(db_ids)
        if self.hloc is not None:  # hloc's readers raise KeyError / ValueError: a message that names the file first
            check_hloc_entries(self.features, self.matches, name,
                               [self.reconstruction.images[i].name for i in db_ids])
        if not self.covisibility_clustering:
            ret, log = self._pose_from_cluster(name, camera, db_ids)
            return ret, {**log, "covisibility_clustering": False}
        cluster = self.hloc.do_covisibility_clustering if self.hloc else covisibility_clusters
        logs, best, best_inliers = [], None, 0
        for i, ids in enumerate(cluster(db_ids, self.reconstruction)):
            ret, log = self._pose_from_cluster(name, camera, ids)
            if ret is not None and ret["num_inliers"] > best_inliers:
                best, best_inliers = i, ret["num_inliers"]
            logs.append(log)
        ret = None if best is None else logs[best]["PnP_ret"]
        return ret, {"db": db_ids, "best_cluster": best, "log_clusters": logs, "covisibility_clustering": True}

    def _pose_from_cluster(self, name: str, camera: pycolmap.Camera, db_ids: list[int]) -> tuple[dict | None, dict]:
        if self.hloc is None:
            return self._own_pose_from_cluster(name, camera, db_ids)
        return self.hloc.pose_from_cluster(self._hloc_localizer, name, camera, db_ids, self.features, self.matches)

    def _own_pose_from_cluster(self, name: str, camera: pycolmap.Camera,
                               db_ids: list[int]) -> tuple[dict | None, dict]:
        keypoints = read_keypoints(self.features, name) + 0.5  # COLMAP pixel convention
        points_of_keypoint: dict[int, list[int]] = {}
        db_of_point: dict[int, dict[int, list[int]]] = defaultdict(lambda: defaultdict(list))
        num_matches = 0
        for i, image_id in enumerate(db_ids):
            image = self.reconstruction.images[image_id]
            if image.num_points3D == 0:
                continue
            point_ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
            matches = read_matches(self.matches, name, image.name)
            matches = matches[point_ids[matches[:, 1]] != -1]
            num_matches += len(matches)
            for q, r in matches.tolist():
                point_id = int(point_ids[r])
                db_of_point[q][point_id].append(i)
                points = points_of_keypoint.setdefault(q, [])
                if point_id not in points:  # each (query keypoint, 3D point) once
                    points.append(point_id)
        keypoint_idxs = [q for q, points in points_of_keypoint.items() for _ in points]
        point_ids = [p for points in points_of_keypoint.values() for p in points]
        ret = None
        if keypoint_idxs:
            ret = pycolmap.estimate_and_refine_absolute_pose(
                keypoints[keypoint_idxs], [self.reconstruction.points3D[p].xyz for p in point_ids], camera,
                estimation_options=self.config.get("estimation", {}),
                refinement_options=self.config.get("refinement", {}))
            if ret is not None:
                ret["camera"] = camera
        log = {"db": db_ids, "PnP_ret": ret, "keypoints_query": keypoints[keypoint_idxs], "points3D_ids": point_ids,
               "points3D_xyz": None, "num_matches": num_matches,
               "keypoint_index_to_db": (keypoint_idxs, [(p, db_of_point[q][p]) for q, points in
                                                        points_of_keypoint.items() for p in points])}
        return ret, log


def inliers_under(log: dict[str, Any], cam_from_world: pycolmap.Rigid3d, camera: pycolmap.Camera,
                  reconstruction: pycolmap.Reconstruction, max_error: float) -> np.ndarray:
    """Which of a structure log's 2D-3D matches (``keypoints_query`` / ``points3D_ids``) reproject within
    ``max_error`` pixels at ``cam_from_world``: the ``inlier_mask`` of a pose that another stage chose. Bool [M]."""
    if not len(log["points3D_ids"]):
        return np.zeros(0, dtype=bool)
    xyz = np.array([reconstruction.points3D[p].xyz for p in log["points3D_ids"]])
    projected = project_through(xyz, matrix_from_rigid(cam_from_world), camera)
    return np.linalg.norm(projected - log["keypoints_query"], axis=1) <= max_error
