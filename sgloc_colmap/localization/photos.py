"""``photos`` finish: the refined pose re-estimated from the real mapping photos nearest to it and to the coarse
candidates, through the 3D points of the map's COLMAP model.

Why: the render-based rounds lift keypoints with the map's rendered depth and find them in renders made at the
map's training resolution. Where the map is built from few views, its depth between the COLMAP points is off by
more than the points themselves, and where it is trained at a lower resolution than the
queries, its renders hold less detail than the photos; both bound the pose. Once the pose is right to within a few
pixels, the photos taken nearest to it are the images to match (as hloc matches the retrieved ones), and the
photo keypoints that coincide with observations of the model's triangulated points give exact 2D-3D matches.

Steps (:func:`finish_with_photos`): the photos (:meth:`ReferencePhotos.choose`): the ``conf.photos`` mapping photos
nearest to the pose and the ``conf.finish.retrieved`` nearest to the coarse candidates' poses (the images hloc's
retrieval pairs give it: where the refined pose has moved away from the mapping path, the nearest photos all lie
on one side of it, and the retrieved ones see the scene from elsewhere too), each with a viewing direction within
``conf.finish.max_angle``; their features at the feature conf's resolution (cached per photo), each keypoint tied
to the 3D point observed within ``conf.finish.association_px`` of it; the query's keypoints extracted from it in its
pixels as given (distorted pixels are not resampled, as the photos' are not, and PnP takes its camera model); 2D-3D
matches either guided by the refined pose (:func:`guided_correspondences`: each photo's 3D points projected into
the query take the most similar query keypoint within a window, no network) or by the feature matcher with each
photo (:func:`photo_correspondences`, also where no refined pose guides: the fallback below); PnP + LO-RANSAC over
the unique (query keypoint, 3D point) pairs, the pose then refined with each match weighed by its group's noise
(:func:`refine_by_noise`, ``conf.finish.noise_bins``). The query keypoints are used as detected: the photos are seen
from other viewpoints, and a translation-only tracker (the render rounds' sub-pixel step) is biased by the perspective
change between them. The new pose replaces the render-based one when it has ``conf.min_inliers`` inliers and lies
within ``conf.finish.max_change`` of it (radians + translation relative to the scene depth), so a wrong
association cannot move a right pose far.
When no candidate could be refined against the renders, the same step from the best coarse candidates (at most
``conf.finish.fallbacks``) is what hloc does with retrieved images; its pose is accepted with
``conf.finish.fallback_inliers`` inliers under a RANSAC threshold relative to the query's size
(``conf.finish.fallback_max_error``), as nothing bounds it.

Its 3D points: the map's own triangulation of its source model's poses with ``conf.finish.features``
(:func:`triangulated_reference`), or the model given to the :class:`~.localizer.Localizer` as is, or, with
``finish.features=None``, the source model's own points (one triangulated with ``conf.features``). It needs the
source model and its images (``map.json``'s ``source``, or those given); without them the finish is skipped with
the reason.
Pixel convention: COLMAP (top-left pixel centre at (0.5, 0.5)), full-resolution pixels of each image.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import shutil
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch
from scipy.spatial import cKDTree

from .. import logger
from ..errors import InputError
from ..features import Features, extract, extractor_version, match_features, resolve_conf
from ..features.triangulation import main as triangulate
from ..io import (
    atomic_write,
    folder_stamp,
    load_image,
    load_reconstruction,
    matrix_from_rigid,
    read_entry,
    scaled_size,
    write_entry,
)
from .config import LocalizerConf
from .frame import Frame
from .geometry import pose_change, project_through
from .pnp import estimate_pose, refine_pose_weighted, tick


class ObservedPoints:
    """The observations of 3D points in one model image, indexed for nearest-observation queries: reading them
    from pycolmap is a Python loop over the image's observations, so a caller that asks about one image again
    and again (a batch's log of hloc's keys) builds this once per image."""

    def __init__(self, image: pycolmap.Image):
        observed = [(p.xy, p.point3D_id) for p in image.get_observation_points2D()]
        self.point3D_ids = np.array([pid for _, pid in observed], np.int64)
        self.tree = cKDTree(np.array([xy for xy, _ in observed]).reshape(-1, 2))

    def associate(self, keypoints: np.ndarray, tolerance: float) -> np.ndarray:
        """3D point id ``[N]`` (-1: none) of each keypoint ``[N, 2]``: that of the observation within ``tolerance``
        pixels of it (the nearest one)."""
        ids = np.full(len(keypoints), -1, np.int64)
        if not len(self.point3D_ids) or not len(keypoints):
            return ids
        distance, nearest = self.tree.query(np.asarray(keypoints, np.float64).reshape(-1, 2))
        close = distance <= tolerance
        ids[close] = self.point3D_ids[nearest[close]]
        return ids


def associate_points3D(keypoints: np.ndarray, image: pycolmap.Image, tolerance: float) -> np.ndarray:
    """3D point id ``[N]`` (-1: none) of each keypoint ``[N, 2]`` of ``image``: that of the model observation
    within ``tolerance`` pixels of it (the nearest one)."""
    return ObservedPoints(image).associate(keypoints, tolerance)


# "guided" matching's least cosine similarity per extractor where the conf leaves it open: RootSIFT descriptors of
# one point agree more than DISK's
GUIDED_SIMILARITY: dict[str, float] = {"sift": 0.7, "disk": 0.5, "aliked": 0.5}


def conf_digest(conf: str | dict[str, Any]) -> str:
    """A short name for a feature conf: the folder of what a cache keeps per conf."""
    return hashlib.blake2b(json.dumps(conf, sort_keys=True).encode(), digest_size=8).hexdigest()


def triangulated_reference(source_model: str | Path, image_dir: str | Path, folder: str | Path,
                           conf: str | dict[str, Any], features: PhotoFeatureCache | None = None) -> tuple[Path, bool]:
    """The COLMAP model of the finish for features of ``conf``: the poses of ``source_model`` triangulated with
    them (:mod:`sgloc_colmap.features.triangulation`: pairs from the poses, the matches the poses confirm, the
    triangulation with the poses fixed; hloc's reference build), so that every photo keypoint the finish extracts
    with ``conf`` that observes a point is one of the model's observations. Kept in ``folder/<conf digest>/`` with
    the version of the source model it was made from (``source.json``), and made again when that model changes.
    The photos' features come from ``features`` when given (and stay there for the finish's matching).
    Returns (its folder, whether it was made by this call).

    Raises:
        InputError: the source model or its images cannot be triangulated (missing, no poses, unreadable).
    """

    source_model, out = Path(source_model), Path(folder) / conf_digest(conf)
    if not source_model.is_dir():
        raise InputError("the map's source COLMAP model is missing", source_model)
    version = json.dumps({"source": str(source_model.resolve()), "files": folder_stamp(source_model), "conf": conf},
                         sort_keys=True)

    def current() -> bool:
        stamp = out / "source.json"
        return stamp.is_file() and stamp.read_text() == version and (out / "points3D.bin").is_file()

    if current():
        return out, False
    logger.info(f"photo finish: triangulating the mapping photos' poses with {conf} into {out}")
    # built aside, one folder per process (batch workers may start it together), then moved in place: an
    # interrupted run leaves no half model behind `out`, and a model another process finished first is kept
    partial = out.with_name(f"{out.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        extract_image = None if features is None else lambda path, image: features.get(path, image, conf)
        triangulate(source_model, image_dir, partial, conf=conf, extract_image=extract_image)  # writes the model
        atomic_write(partial / "source.json", version)
        if not current():
            shutil.rmtree(out, ignore_errors=True)
            partial.rename(out)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return out, True


def extraction_size(width: int, height: int, conf: str | dict[str, Any]) -> tuple[int, int]:
    """(width, height) of the image that the extractor of ``conf`` sees for an image of this size."""
    return scaled_size(width, height, resolve_conf(conf)["extractor"]["resize_max"])


@dataclass
class PhotoFeatures:
    """Features of one mapping photo (full-resolution pixels), the 3D point at each keypoint (``point3D_ids``
    ``[N]``, -1: none) and its position (``points3D`` ``[N, 3]``, NaN: none)."""

    features: Features
    point3D_ids: np.ndarray
    points3D: np.ndarray

    @classmethod
    def of(cls, features: Features, point3D_ids: np.ndarray, model: pycolmap.Reconstruction) -> PhotoFeatures:
        xyz = np.full((len(point3D_ids), 3), np.nan)
        for i in np.flatnonzero(point3D_ids >= 0):
            xyz[i] = model.points3D[int(point3D_ids[i])].xyz
        return cls(features, point3D_ids, xyz)

    def with_points(self) -> PhotoFeatures:
        """Only the keypoints that carry a 3D point: the only ones a 2D-3D match can come from."""
        keep = self.point3D_ids >= 0
        return PhotoFeatures(self.features.subset(keep), self.point3D_ids[keep], self.points3D[keep])


class PhotoFeatureCache:
    """The features of photos by conf, extracted once: kept in ``cache_dir/<conf digest>/<image name>.npz`` (the conf
    in ``<conf digest>/conf.json``; an entry is used only for the same file, by size and time, and the same weight
    files, else replaced); None: not kept. The photo finish's triangulated reference and its matching share one, so
    that a photo is extracted once for both."""

    def __init__(self, cache_dir: str | Path | None = None):
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.extracted = 0  # photos whose features were extracted (not read from the disk cache)

    def folder(self, conf: str | dict[str, Any]) -> Path | None:
        """The disk cache's folder for features of ``conf`` (None: nothing kept): one per conf, so that each photo
        has one entry per conf, which a replaced photo overwrites."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / conf_digest(conf)

    def get(self, path: Path, image: pycolmap.Image, conf: str | dict[str, Any]) -> Features:
        """The features of ``image``'s photo at ``path`` (full-resolution pixels) from the disk cache when its
        entry was made from this file with these weights, else extracted (and stored there, replacing a stale
        entry)."""
        folder = self.folder(conf)
        cached = None if folder is None else folder / f"{image.name}.npz"
        version = ""
        if cached is not None and path.is_file():
            stat = path.stat()  # a replaced photo has another size or time
            version = json.dumps([str(path.resolve()), stat.st_size, stat.st_mtime_ns, extractor_version(conf)])
            arrays = read_entry(cached, version)
            if arrays is not None:
                return Features.from_arrays(arrays)
        pixels, _ = load_image(path, image.camera)
        feats = extract(pixels, conf)
        self.extracted += 1
        if cached is not None:
            try:
                conf_file = folder / "conf.json"
                if not conf_file.is_file():  # says which conf a folder holds, for whoever cleans the cache
                    atomic_write(conf_file, json.dumps(conf, indent=1, sort_keys=True))
                write_entry(cached, version, feats.arrays())
            except OSError as e:  # a read-only map: nothing kept on disk from here on
                logger.warning(f"photo features cache: cannot write {cached} ({e}); not caching on disk")
                self.cache_dir = None
        return feats


class ReferencePhotos:
    """The mapping photos of a map: their COLMAP model (cameras at full resolution, poses, 3D points) and folder.

    Args:
        model: COLMAP model with 3D points and their observations; image_dir: its images;
        names: the photos to use (default: every registered image of the model);
        max_cached: features of at most this many photos are kept in memory, the least recently used dropped first
            (DISK: ~1 MB per photo; a batch's queries mostly reuse the photos of their neighbours);
        cache_dir: folder where each photo's features are also stored on disk (:class:`PhotoFeatureCache`), as hloc
            keeps its reference features, so another run or ``--resume`` does not extract them again; None: memory
            only;
        cache: a :class:`PhotoFeatureCache` to share instead of one of ``cache_dir`` (which is then ignored).
    Raises:
        InputError: the model has no 3D points, or none of ``names`` is registered in it.
    """

    def __init__(self, model: pycolmap.Reconstruction, image_dir: str | Path, names: set[str] | None = None,
                 max_cached: int = 512, cache_dir: str | Path | None = None, cache: PhotoFeatureCache | None = None):
        if model.num_points3D() == 0:
            raise InputError("the map's COLMAP model has no 3D points to finish with photos")
        self.model, self.image_dir = model, Path(image_dir)
        self.images = [im for im in model.images.values() if im.has_pose and (names is None or im.name in names)]
        if not self.images:
            raise InputError("none of the map's images is registered in its COLMAP model")
        self.centers = np.stack([im.projection_center() for im in self.images])
        self.directions = np.stack([im.viewing_direction() for im in self.images])
        self._features: OrderedDict[tuple[str, str], PhotoFeatures] = OrderedDict()
        self.max_cached = max_cached
        self.cache = cache if cache is not None else PhotoFeatureCache(cache_dir)

    @property
    def cache_dir(self) -> Path | None:
        """The disk cache's folder (None: memory only)."""
        return self.cache.cache_dir

    @property
    def extracted(self) -> int:
        """Photos whose features were extracted (not read from the disk cache), by this object's cache."""
        return self.cache.extracted

    @classmethod
    def from_source(cls, info: dict[str, Any], names: set[str], model: str | Path | None = None,
                    image_dir: str | Path | None = None, cache_dir: str | Path | None = None,
                    cache: PhotoFeatureCache | None = None) -> ReferencePhotos:
        """The photos of a map from its ``map.json`` ``info`` (``source``), or from the given model and folder;
        ``cache_dir`` / ``cache`` as the constructor's."""
        source = info.get("source", {})
        model, image_dir = model or source.get("colmap"), image_dir or source.get("images")
        if not model or not image_dir:
            raise InputError("the map does not record its source COLMAP model and images")
        if not Path(image_dir).is_dir():
            raise InputError("the map's source image folder is missing", Path(image_dir))
        return cls(load_reconstruction(model), image_dir, names, cache_dir=cache_dir, cache=cache)

    def nearest(self, cam_from_world: np.ndarray, count: int, max_angle: float) -> list[pycolmap.Image]:
        """Up to ``count`` photos nearest to the camera of ``cam_from_world`` [4, 4] (by centre), among those
        whose viewing direction is within ``max_angle`` degrees of its own."""
        rot, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        center, direction = -rot.T @ t, rot[2]
        alike = self.directions @ direction >= np.cos(np.deg2rad(max_angle))
        distance = np.where(alike, np.linalg.norm(self.centers - center, axis=1), np.inf)
        order = [i for i in np.argsort(distance, kind="stable")[:count] if np.isfinite(distance[i])]
        return [self.images[i] for i in order]

    def choose(self, cam_from_world: np.ndarray, coarse_poses: Sequence[np.ndarray], count: int, retrieved: int,
               max_angle: float) -> list[pycolmap.Image]:
        """The ``count`` photos :meth:`nearest` to ``cam_from_world`` [4, 4], and the first ``retrieved`` distinct
        photos nearest to the ``coarse_poses`` [4, 4] taken in turn (each pose's nearest, then each one's second
        nearest, ...: hloc's retrieval pairs when the poses are those of retrieved images), without repeats."""
        chosen = {im.name: im for im in self.nearest(cam_from_world, count, max_angle)}
        queues = [self.nearest(pose, retrieved, max_angle) for pose in coarse_poses] if retrieved else []
        in_turn: dict[str, pycolmap.Image] = {}
        for im in itertools.chain(*itertools.zip_longest(*queues)):
            if im is not None:
                in_turn.setdefault(im.name, im)
        for im in list(in_turn.values())[:retrieved]:
            chosen.setdefault(im.name, im)
        return list(chosen.values())

    def features(self, image: pycolmap.Image, conf: str | dict[str, Any], tolerance_px: float) -> PhotoFeatures:
        """Features of a photo with ``conf`` and their 3D points (``tolerance_px`` in pixels of the extractor's
        resolution); computed once per photo and conf while cached (``max_cached``).

        Raises:
            InputError: the photo is missing, unreadable or of another size than its camera.
        """
        key = (image.name, json.dumps(conf, sort_keys=True))
        if key in self._features:
            self._features.move_to_end(key)
            return self._features[key]
        feats = self.cache.get(self.image_dir / image.name, image, conf)
        scale = image.camera.width / extraction_size(image.camera.width, image.camera.height, conf)[0]
        point_ids = associate_points3D(feats.keypoints, image, tolerance_px * scale)
        self._features[key] = out = PhotoFeatures.of(feats, point_ids, self.model)
        while len(self._features) > self.max_cached:
            self._features.popitem(last=False)
        return out


@dataclass
class PhotoResult:
    """Outcome of the finish: ``cam_from_world`` [4, 4] (None when it found no pose), PnP inliers over the 2D-3D
    matches (``inlier_mask`` [M]), the photos matched, their matches (guided: the candidate pairs within the
    windows; the matcher: the matches to keypoints with a 3D point), 2D-3D matches, whether the pose was accepted
    and why not (``reason``), seconds per step."""

    cam_from_world: np.ndarray | None = None
    num_inliers: int = 0
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    photos: list[str] = field(default_factory=list)
    num_matches: int = 0
    num_points: int = 0
    accepted: bool = False
    reason: str | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def log(self) -> dict[str, Any]:
        """The entry of a query's logs (no arrays)."""
        return {"photos": self.photos, "num_matches": self.num_matches, "num_points": self.num_points,
                "num_inliers": self.num_inliers, "accepted": self.accepted, "reason": self.reason,
                "timings": dict(self.timings)}


@dataclass
class PhotoMatches:
    """The query's 2D-3D matches through photos: its keypoints ``points2D`` [M, 2] (full-resolution pixels), their
    index among the query's keypoints ``keypoints`` [M], the 3D points ``points3D`` [M, 3]; ``num_matches``: the
    matcher's matches to keypoints with a 3D point, or the guided candidate pairs within the windows."""

    points2D: np.ndarray
    keypoints: np.ndarray
    points3D: np.ndarray
    num_matches: int

    @classmethod
    def of(cls, query_features: Features, keypoints: np.ndarray, points3D: np.ndarray,
           num_matches: int) -> PhotoMatches:
        keypoints = np.asarray(keypoints, np.int64).reshape(-1)
        return cls(query_features.keypoints[keypoints].astype(np.float64).reshape(-1, 2), keypoints,
                   np.asarray(points3D, np.float64).reshape(-1, 3), num_matches)


def photo_correspondences(photos: ReferencePhotos, query_features: Features, chosen: Sequence[pycolmap.Image],
                          conf: LocalizerConf, matched: dict[str, np.ndarray] | None = None) -> PhotoMatches:
    """The query's 2D-3D matches through the ``chosen`` photos: the query (``query_features``, full-resolution
    pixels) matched with each photo, only its matches to photo keypoints with a 3D point (``match_features``'s
    ``wanted1``: those of the whole matching, at a fraction of its cost), each kept once per (query keypoint, 3D
    point) in the order found; ``matched``: each photo's matches [M, 2] by name, read where present and filled
    where not (the same query's earlier calls)."""
    pairs: dict[tuple[int, int], np.ndarray] = {}
    num_matches = 0
    matched = {} if matched is None else matched
    for image in chosen:
        ref = photos.features(image, conf.finish_features, conf.finish.association_px)
        if image.name not in matched:
            matched[image.name] = match_features(query_features, ref.features, conf.finish_features,
                                                 wanted1=ref.point3D_ids >= 0)[0]
        matches = matched[image.name]
        num_matches += len(matches)
        for q, r in matches.tolist():
            pairs.setdefault((q, int(ref.point3D_ids[r])), ref.points3D[r])
    return PhotoMatches.of(query_features, [q for q, _ in pairs], np.array(list(pairs.values())), num_matches)


def guided_correspondences(photos: ReferencePhotos, query_features: Features, chosen: Sequence[pycolmap.Image],
                           cam_from_world: np.ndarray, camera: pycolmap.Camera, window_px: float,
                           conf: LocalizerConf, photo_ratio: float | None = None) -> PhotoMatches:
    """The query's 2D-3D matches through the ``chosen`` photos, guided by a pose: each 3D point that a photo
    keypoint observes is projected into the query with ``cam_from_world`` [4, 4] and ``camera`` (the query's, any
    model) and takes, among the query keypoints within ``window_px`` of it, the one whose descriptor is most
    similar to that photo keypoint's, if at least ``conf.finish.guided_similarity`` (cosine; None: the
    extractor's :data:`GUIDED_SIMILARITY`) and clearly closer than the second most similar there (descriptor
    distance ratio ``conf.finish.guided_ratio``); each query keypoint keeps its most similar point. A pose from the
    render rounds is right to a few pixels, so a small window replaces the matcher's attention over every keypoint
    pair (milliseconds instead of a network pass per photo). With ``photo_ratio``, each pair must also pass the
    matcher's ratio test in the point's photo (:func:`photo_ratio_test`); ``num_matches``: the candidate pairs
    within the window."""
    full = [photos.features(image, conf.finish_features, conf.finish.association_px) for image in chosen]
    refs = [ref.with_points() for ref in full]
    descriptors = np.concatenate([ref.features.descriptors for ref in refs])
    xyz = np.concatenate([ref.points3D for ref in refs])
    if not len(xyz) or not len(query_features):
        return PhotoMatches.of(query_features, [], [], 0)
    uv = project_through(xyz, cam_from_world, camera, min_depth=1e-6)
    uv[~np.isfinite(uv).all(axis=1)] = 1e9  # far from every keypoint: no match
    tree = cKDTree(query_features.keypoints.astype(np.float64))
    distance, nearest = tree.query(uv, k=8, distance_upper_bound=window_px)
    within = np.isfinite(distance)  # [P, 8]; out-of-window neighbours are index len(keypoints)
    padded = np.concatenate([query_features.descriptors, np.zeros((1, descriptors.shape[1]), np.float32)])
    similarity = np.einsum("pd,pkd->pk", descriptors, padded[nearest])
    similarity[~within] = -np.inf
    ranked = np.argsort(-similarity, axis=1)[:, :2]
    rows = np.arange(len(ranked))
    score, keypoint = similarity[rows, ranked[:, 0]], nearest[rows, ranked[:, 0]]
    least = conf.finish.guided_similarity
    if least is None:
        least = GUIDED_SIMILARITY[resolve_conf(conf.finish_features)["extractor"]["name"]]
    # Lowe's ratio within the window, on descriptor distances (unit vectors: d^2 = 2 - 2 cos); no second: passes
    second = np.maximum(similarity[rows, ranked[:, 1]], -1.0)
    distinct = np.sqrt(np.maximum(2 - 2 * score, 0)) <= conf.finish.guided_ratio * np.sqrt(2 - 2 * second)
    ok = (score >= least) & distinct
    # each query keypoint keeps its most similar point
    order = np.argsort(-score[ok], kind="stable")
    row = np.flatnonzero(ok)[order]
    _, first = np.unique(keypoint[row], return_index=True)
    row = row[first]
    if photo_ratio is not None:  # each row's photo and its keypoint there
        photo = np.concatenate([np.full(len(ref.point3D_ids), i) for i, ref in enumerate(refs)]).astype(np.int64)
        in_photo = np.concatenate([np.flatnonzero(ref.point3D_ids >= 0) for ref in full]).astype(np.int64)
        row = row[photo_ratio_test(query_features, full, keypoint[row], photo[row], in_photo[row], photo_ratio)]
    return PhotoMatches.of(query_features, keypoint[row], xyz[row], int(within.sum()))


def photo_ratio_test(query_features: Features, photos: Sequence[PhotoFeatures], keypoint: np.ndarray,
                     photo: np.ndarray, index: np.ndarray, ratio: float) -> np.ndarray:
    """Whether each pair of a query keypoint (``keypoint`` [M]) and the keypoint ``index`` [M] of photo ``photo``
    [M] (indices into ``photos``) passes the nearest-neighbour matcher's ratio test in that photo: the photo's
    keypoint is the query keypoint's nearest among all the photo's keypoints, at most ``ratio`` times as far as the
    second nearest (unit descriptors: distances from cosine similarities). Returns [M] bool."""
    keep = np.zeros(len(keypoint), bool)
    for i, ref in enumerate(photos):
        pairs = np.flatnonzero(photo == i)
        descriptors = ref.features.descriptors
        if len(descriptors) < 2:  # no second keypoint: the matcher's ratio is 0
            keep[pairs] = True
            continue
        # torch's product: numpy's BLAS starts a second thread pool, whose spinning threads slow torch's after it
        similarity = torch.from_numpy(query_features.descriptors[keypoint[pairs]]) @ torch.from_numpy(descriptors).T
        best = similarity.topk(2, dim=1)
        distance = torch.sqrt(torch.clamp(2 - 2 * best.values, min=0)).numpy()
        keep[pairs] = (best.indices[:, 0].numpy() == index[pairs]) & (distance[:, 0] <= ratio * distance[:, 1])
    return keep


def match_noise(errors: np.ndarray, inliers: np.ndarray, groups: np.ndarray, min_inliers: int = 10) -> np.ndarray:
    """Each 2D-3D match's noise [M] (pixels): the root median squared reprojection error (``errors`` [M], pixels)
    of the inliers (``inliers`` [M] bool) of its group (``groups`` [M]); that of all the inliers where its group has
    fewer than ``min_inliers``; 1 everywhere where the inliers' errors are all 0."""
    overall = float(np.sqrt(np.median(errors[inliers] ** 2))) if inliers.any() else 0.0
    if overall <= 0:
        return np.ones(len(errors))
    sigma = np.full(len(errors), overall)
    for group in np.unique(groups):
        member = groups == group
        if (inliers & member).sum() >= min_inliers:
            sigma[member] = max(float(np.sqrt(np.median(errors[inliers & member] ** 2))), 1e-3 * overall)
    return sigma


def refine_by_noise(cam_from_world: np.ndarray, points2D: np.ndarray, points3D: np.ndarray, inliers: np.ndarray,
                    scales: np.ndarray, bins: int, camera: pycolmap.Camera) -> np.ndarray:
    """The finish's pose ``cam_from_world`` [4, 4] refined again on its ``inliers`` [M] among ``points2D`` [M, 2] /
    ``points3D`` [M, 3], each match's error in units of its group's noise (:func:`match_noise`, from the errors at
    that pose), Cauchy at 1: the first ``len(scales)`` matches (the photos', ``scales`` [P]: their query keypoint's
    size) in ``bins`` quantiles of the inliers' sizes, the others (pooled from elsewhere) one group.

    Why: a keypoint detected at a coarser scale is located less precisely (ORB-SLAM weighs each match by its
    octave), and the pooled render-round matches err more than the photos'; pycolmap's refinement counts every
    inlier alike, with its robust loss at a fixed pixel scale. The noise is measured on the query's own inliers:
    a blurred image, whose finest keypoints are no more precise than its coarser ones, gets equal weights, and the
    loss follows the query's own noise level rather than a pixel constant."""
    if inliers.sum() < 6:
        return cam_from_world
    errors = np.linalg.norm(project_through(points3D, cam_from_world, camera) - points2D, axis=1)
    photo = np.arange(len(points2D)) < len(scales)
    groups = np.full(len(points2D), bins)
    sized = scales[inliers[photo]]
    if len(sized):
        groups[photo] = np.searchsorted(np.quantile(sized, np.linspace(0, 1, bins + 1)[1:-1]), scales)
    sigma = match_noise(errors, inliers & np.isfinite(errors), groups)
    return refine_pose_weighted(cam_from_world, points2D[inliers], points3D[inliers], sigma[inliers], camera)


def finish_with_photos(photos: ReferencePhotos, frame: Frame, cam_from_world: np.ndarray, conf: LocalizerConf,
                       min_inliers: int, max_change: float | None, coarse_poses: Sequence[np.ndarray] = (),
                       extra: tuple[np.ndarray, np.ndarray] | None = None) -> PhotoResult:
    """Re-estimate ``cam_from_world`` [4, 4] of the query (``frame``: its working frame; the PnP runs in the
    pixels of the query as given, ``frame.raw``, any camera model) from the photos nearest to it and to
    ``coarse_poses`` [4, 4] (see the module docstring), with ``extra`` 2D-3D matches (points2D [M, 2] in the
    query's pixels, points3D [M, 3], e.g. hloc's) in the same PnP; the pose is accepted with ``min_inliers`` inliers
    and, unless ``max_change`` is None, at most that far from ``cam_from_world`` (radians + translation relative to
    the scene depth). With ``conf.finish.matching == "guided"`` and a ``max_change`` (a refined pose to guide by),
    :func:`guided_correspondences`, else the matcher with each photo (:func:`photo_correspondences`)."""
    query = frame.raw
    result = PhotoResult()
    start = time.perf_counter()
    finish = conf.finish
    chosen = photos.choose(cam_from_world, coarse_poses, conf.photos, finish.retrieved, finish.max_angle)
    result.photos = [im.name for im in chosen]
    if not chosen:
        result.reason = f"no mapping photo looks within {finish.max_angle} deg of the poses"
        return result
    query_features = query.features(conf.finish_features)
    start = tick(result.timings, "extract", start)
    guided = finish.matching == "guided" and max_change is not None
    pose, ret = cam_from_world, None
    # the matcher: one pass; guided: one pass per window, each around the pose of the one before
    windows = finish.guided_px if guided else (None,)
    for pass_index, window in enumerate(windows):
        last = pass_index == len(windows) - 1
        if guided:  # the matcher's ratio test in the last pass, on the pairs its window leaves
            matches = guided_correspondences(photos, query_features, chosen, pose, query.camera, window, conf,
                                             finish.guided_photo_ratio if last else None)
        else:
            matched = query.photo_matches.setdefault(conf_digest(conf.finish_features), {})
            matches = photo_correspondences(photos, query_features, chosen, conf, matched)
        points2D, points3D, result.num_matches = matches.points2D, matches.points3D, matches.num_matches
        if extra is not None:
            points2D, points3D = np.concatenate([points2D, extra[0]]), np.concatenate([points3D, extra[1]])
        start = tick(result.timings, "match", start)  # with each photo's extraction on its first use
        result.num_points = len(points2D)
        if len(points2D) < max(min_inliers, 4):
            result.reason = f"{len(points2D)} 2D-3D matches through {len(chosen)} photos (need {min_inliers})"
            return result
        threshold = finish.max_error if max_change is not None else finish.fallback_max_error * max(query.size)
        ret = estimate_pose(points2D, points3D, query.camera, threshold)
        start = tick(result.timings, "pnp", start)
        if ret is None:
            result.reason = f"no PnP pose from {len(points2D)} 2D-3D matches"
            return result
        pose = matrix_from_rigid(ret["cam_from_world"])
        if last and finish.noise_bins and query_features.scales is not None:
            pose = refine_by_noise(pose, points2D, points3D, np.asarray(ret["inlier_mask"], dtype=bool),
                                   query_features.scales[matches.keypoints], finish.noise_bins, query.camera)
            start = tick(result.timings, "pnp", start)
    result.cam_from_world = pose
    result.num_inliers, result.inlier_mask = int(ret["num_inliers"]), np.asarray(ret["inlier_mask"], dtype=bool)
    depth = points3D @ cam_from_world[:3, :3].T[:, 2] + cam_from_world[2, 3]
    change = pose_change(cam_from_world, result.cam_from_world, float(np.median(np.abs(depth))))
    if result.num_inliers < min_inliers:
        result.reason = f"{result.num_inliers} PnP inliers (need {min_inliers})"
    elif max_change is not None and change > max_change:
        result.reason = f"the photos' pose is {change:.3f} away from the render-based one (max {max_change})"
    result.accepted = result.reason is None
    return result
