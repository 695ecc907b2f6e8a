"""The :class:`Localizer`: a query image and its intrinsics in, a 6-DoF pose out.

Stages: coarse candidates (semantic retrieval of submaps, every submap on a map of at most
``conf.every_submap_limit`` of them, or poses given by the caller) -> candidate filter
(renders at low resolution compared by PSNR, :mod:`.filtering`) -> refinement of the best kept candidates
(``pnp`` / ``icomma`` / ``none``) -> choice of the refined pose whose render agrees best with the query (PnP
inliers for ``pnp``, then PSNR; PSNR for ``icomma`` and ``none``) -> with ``conf.photos``, the photo finish of the
chosen pose from the nearest real mapping photos (:mod:`.photos`). A query that cannot be refined gets its best
coarse pose, ``success=False`` and the reason, as hloc falls back to the top retrieved image.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .. import logger
from ..errors import InputError
from ..features import resolve_conf, reuse_dense_passes, sift_subset_applies
from ..io import as_rigid, atomic_write, matrix_from_rigid, rigid_from_matrix, scaled_size
from ..mapping import SplatMap
from ..submaps import MapViews, Submap, load_submaps
from ..threads import FreeCores, limit_threads
from .config import LocalizerConf, make_conf
from .filtering import candidate_psnrs, keep_mask
from .frame import Frame
from .geometry import pose_change
from .icomma import refine_icomma
from .photos import PhotoFeatureCache, ReferencePhotos, finish_with_photos, triangulated_reference
from .pnp import refine_pnp
from .records import Localization, PoseCandidate
from .rendering import psnr, render_numpy
from .structure import StructurePose
from .views import CACHE_DIR as VIEWS_CACHE
from .views import PRECOMPUTED, ViewCache

PHOTOS_CACHE = Path("cache") / "photo_features"
PHOTO_REFERENCE = Path("cache") / "photo_reference"

# the coarse stage's method when every submap is a candidate (no ranking could change which are refined)
EVERY_SUBMAP = "every submap"

Coarse = Any  # a coarse pose: pycolmap.Rigid3d, [4, 4] array, {"cam_from_world", ...} or a retrieval.Candidate


class Localizer:
    """Localizes query images against one map directory.

    Args:
        map_dir: a map directory written by ``sgloc map`` (with ``submaps/`` and ``retrieval/`` for semantic
            retrieval; without them, pass coarse poses to :meth:`localize`).
        conf: None (the ``pnp`` preset), a preset name of ``PRESETS``, a dict of fields or a LocalizerConf.
        source_model, source_images: the COLMAP model (with 3D points) and image folder of the mapping photos for
            ``conf.photos`` (default: those ``map.json`` records).
    Raises:
        InputError: not a (complete) map directory, or an invalid conf.
    """

    def __init__(self, map_dir: str | Path, conf: LocalizerConf | str | dict[str, Any] | None = None,
                 source_model: str | Path | None = None, source_images: str | Path | None = None):
        self.conf = make_conf(conf)
        self.source = (source_model, source_images)
        self.map_dir = Path(map_dir)
        self.map = SplatMap.load(self.map_dir, device=self.conf.execution.device)
        if self.map.serves_photo_finish_only and not self.conf.photos:
            logger.warning(f"{self.map_dir}: mapped with the {self.map.info['preset']} preset, for the photo finish; "
                           "without photos (photos = 0) its poses can be far less accurate: localize with pnp+photos, "
                           "or map with --preset cpu")
        sides = [max(c.width, c.height) for c in self.map.reference.cameras.values()]
        if not sides:
            raise InputError("the map's reference model has no cameras", self.map_dir / "reference")
        self.max_side = self.conf.max_side or self.default_max_side(max(sides))
        self._retriever = None
        # the coarse poses' renders (filter, first pnp round), made once per pose and camera
        cache = self.map_dir / VIEWS_CACHE if self.conf.execution.render_disk_cache else None
        self.views = ViewCache(self.map, self.conf, cache)
        self.free_cores = FreeCores() if self.conf.execution.num_threads == "auto" else None

    def default_max_side(self, training_side: int) -> int | None:
        """The working resolution where the conf leaves it open: an anti-aliased map (Mip-Splatting's filters)
        renders the query's resolution faithfully, so the matcher's (its ``resize_max``; None: the query's own);
        any other map its training resolution, above which its renders alias."""
        if self.map.rasterize_mode != "antialiased":
            return training_side
        return resolve_conf(self.conf.feature_conf)["extractor"]["resize_max"]

    @property
    def retriever(self):
        """The map's SemanticRetriever, loaded on first use (InputError when the map has no submaps)."""
        if self._retriever is None:
            from ..retrieval import SemanticRetriever  # the retrieval networks load only when needed

            self._retriever = SemanticRetriever.load(self.map_dir, device=self.conf.execution.device)
        return self._retriever

    @functools.cached_property
    def photo_features(self) -> PhotoFeatureCache:
        """The mapping photos' features, shared by the finish's triangulated reference and its matching
        (``MAP_DIR/cache/photo_features/``; without ``execution.photo_disk_cache`` nothing is kept, and each
        extracts its own)."""
        return PhotoFeatureCache(self.map_dir / PHOTOS_CACHE if self.conf.execution.photo_disk_cache else None)

    @functools.cached_property
    def reference_photos(self) -> ReferencePhotos | str:
        """The mapping photos for the photo finish, or why there are none (loaded on first use)."""
        names = {im.name for im in self.map.reference.images.values()}
        try:
            model, image_dir = self.source
            if self.triangulates_photo_reference:
                model, _ = self.photo_reference()
            return ReferencePhotos.from_source(self.map.info, names, model, image_dir, cache=self.photo_features)
        except InputError as e:
            logger.warning(f"localize: no photo finish ({e})")
            return str(e)

    @property
    def triangulates_photo_reference(self) -> bool:
        """Whether the finish's 3D points are the map's own triangulation (:meth:`photo_reference`): no
        ``source_model`` was given and ``conf.finish.features`` names the finish's features."""
        return self.source[0] is None and self.conf.finish.features is not None

    def photo_reference(self) -> tuple[Path, bool]:
        """The photo finish's COLMAP model where no ``source_model`` is given and ``conf.finish.features`` names
        the finish's own features: the map's source model triangulated with them
        (:func:`.photos.triangulated_reference`, in ``MAP_DIR/cache/photo_reference/``; made once, by ``sgloc
        map`` or else at the first query that needs it). Returns (its folder, whether this call made it).

        Raises:
            InputError: the map records no source model and images, or they cannot be triangulated.
        """
        source = self.map.info.get("source", {})
        model, image_dir = source.get("colmap"), self.source[1] or source.get("images")
        if not model or not image_dir:
            raise InputError("the map does not record its source COLMAP model and images")
        if not Path(image_dir).is_dir():
            raise InputError("the map's source image folder is missing", Path(image_dir))
        try:
            return triangulated_reference(model, image_dir, self.map_dir / PHOTO_REFERENCE,
                                          self.conf.finish_features, self.photo_features)
        except OSError as e:  # e.g. a read-only map
            raise InputError(f"cannot write the photo finish's model under {self.map_dir / PHOTO_REFERENCE} ({e})")

    @functools.cached_property
    def reference_poses(self) -> dict[str, pycolmap.Rigid3d]:
        """cam_from_world of the mapping images of the map's reference model, by image name."""
        return {im.name: im.cam_from_world() for im in self.map.reference.images.values() if im.has_pose}

    def precompute_views(self, max_sides: Sequence[int | None] = ()) -> dict[str, Any]:
        """Make the filter's and the first pnp round's render (:mod:`.views`) of every submap's pose for the camera
        of its mapping image in the source model (as a query taken with that camera sees it: undistorted, at the
        working resolution and at each of ``max_sides``, the working resolutions of other presets with this conf's
        features and lifting; None: the query's own), into the disk cache;
        ``MAP_DIR/cache/render_views/precomputed.json`` says how many and how long it took to make them. Returns
        that record (``{"views", "rendered", "seconds"}``)."""
        start, before = time.perf_counter(), self.views.misses
        cameras = self.map_views.source_cameras or {}
        reference = {im.name: self.map.reference.cameras[im.camera_id] for im in self.map.reference.images.values()}
        working: dict[tuple[str, int | None], tuple[pycolmap.Camera, pycolmap.Camera]] = {}
        made: set[tuple[int, str, bool]] = set()
        for submap in self.submaps:
            camera = cameras.get(submap.image_name) or reference[submap.image_name]
            for side in (self.max_side, *max_sides):
                key = (str(camera), side)
                if key not in working:  # the query's path: undistorted, at the working and the filter's resolution
                    frame = Frame.from_query(np.zeros((camera.height, camera.width, 3), np.float32), camera, side)
                    working[key] = frame.camera, frame.scaled(self.conf.filter.max_side).camera
                for view_camera, matching in zip(working[key], (True, False)):
                    self.views.get(submap.cam_from_world, view_camera, matching=matching)
                    made.add((int(submap.id), str(view_camera), matching))
        record = {"views": len(made), "rendered": self.views.misses - before,
                  "seconds": round(time.perf_counter() - start, 2)}
        logger.info(f"render views: {record['rendered']} of {record['views']} made in {record['seconds']:.0f} s")
        return self._record(self.views.cache_dir, record, record["rendered"] == 0)

    def precompute_photo_features(self) -> dict[str, Any]:
        """Extract the features of every mapping photo for the photo finish into its disk cache
        (``MAP_DIR/cache/photo_features/``), as hloc extracts its reference features once; ``precomputed.json``
        there says how many and how long it took to extract them. Returns that record (``{"photos", "extracted",
        "seconds"}``, or ``{"skipped": why}`` where the map has no photos to finish with)."""
        start, triangulated, before = time.perf_counter(), False, self.photo_features.extracted
        if self.triangulates_photo_reference:
            try:  # timed here rather than inside the first use of reference_photos
                _, triangulated = self.photo_reference()
            except InputError:
                pass  # reference_photos says why
        photos = self.reference_photos
        if isinstance(photos, str) or not self.conf.execution.photo_disk_cache:
            return {"skipped": photos if isinstance(photos, str) else "execution.photo_disk_cache is off"}
        for image in photos.images:
            photos.features(image, self.conf.finish_features, self.conf.finish.association_px)
        record = {"photos": len(photos.images), "extracted": photos.extracted - before, "triangulated": triangulated,
                  "seconds": round(time.perf_counter() - start, 2)}
        logger.info(f"photo features: {record['extracted']} of {record['photos']} photos extracted"
                    f"{' and triangulated' if triangulated else ''} in {record['seconds']:.0f} s")
        return self._record(photos.cache_dir, record, record["extracted"] == 0 and not triangulated)

    @staticmethod
    def _record(folder: Path | None, record: dict[str, Any], found_all: bool) -> dict[str, Any]:
        """Write ``record`` as ``folder``'s precomputed.json, except where this call found everything made (the
        record of the call that made it stands); return the record in the file."""
        if folder is None:  # the cache could not be written
            return record
        path = folder / PRECOMPUTED
        if found_all and path.is_file():
            return json.loads(path.read_text())
        atomic_write(path, json.dumps(record, indent=1))
        return record

    @functools.cached_property
    def submaps(self) -> list[Submap]:
        """The map's submaps (InputError when it has none)."""
        return load_submaps(self.map_dir)

    @functools.cached_property
    def map_views(self) -> MapViews:
        """The views the map was built from (its reference model's posed images)."""
        return MapViews(self.map_dir)

    @property
    def takes_every_submap(self) -> bool:
        """Whether every submap is a candidate (retrieval is skipped): a map of at most ``every_submap_limit``
        submaps, whose candidates the PSNR filter orders from renders made once."""
        return self.conf.filter.enabled and len(self.submaps) <= self.conf.every_submap_limit

    # --- the stages -------------------------------------------------------------------------------------------
    def every_submap(self) -> tuple[list[PoseCandidate], dict]:
        """Every submap as a candidate, in id order (the filter orders them), and the coarse stage's record."""
        candidates = [PoseCandidate(s.pose, EVERY_SUBMAP, submap_id=int(s.id)) for s in self.submaps]
        return candidates, {"method": EVERY_SUBMAP, "reason": None, "timings": {}}

    def coarse_candidates(self, image: np.ndarray, camera: pycolmap.Camera) -> tuple[list[PoseCandidate], dict]:
        """The top-k submaps of semantic retrieval as candidates, and retrieval's method / reason."""
        retrieval = self.retriever.retrieve(image, camera, k=self.conf.topk, method=self.conf.retrieval_method)
        info = {"method": retrieval.method, "reason": retrieval.reason, "timings": retrieval.timings}
        return [PoseCandidate.from_coarse(c, retrieval.method) for c in retrieval], info

    def shares_query_sift(self, frame: Frame) -> bool:
        """Whether the matcher takes the query's SIFT from the photo finish's (``finish.shared_sift``): the finish
        runs (photos, pnp, the mapping photos at hand), both feature confs are SIFT of one detector
        (:func:`~..features.sift_subset_applies`), and the finish's extraction (from the query as given) is at least
        as large as the matcher's."""
        c = self.conf
        if not (c.finish.shared_sift and c.photos > 0 and c.refine == "pnp"
                and sift_subset_applies(c.finish_features, c.feature_conf)):
            return False
        finish = scaled_size(*frame.raw.size, resolve_conf(c.finish_features)["extractor"]["resize_max"])
        matcher = scaled_size(*frame.size, resolve_conf(c.feature_conf)["extractor"]["resize_max"])
        return max(finish) >= max(matcher) and not isinstance(self.reference_photos, str)

    def filter(self, frame: Frame, candidates: list[PoseCandidate]) -> list[int]:
        """Score and mark the candidates (``psnr``, ``kept``); return all indices, best PSNR first (retrieval order
        without the filter)."""
        if not self.conf.filter.enabled:
            return list(range(len(candidates)))
        small = frame.scaled(self.conf.filter.max_side)
        poses = [matrix_from_rigid(c.cam_from_world) for c in candidates]
        psnrs = candidate_psnrs(self.views, poses, small)
        keep = keep_mask(psnrs, self.conf.filter.min_psnr, self.conf.filter.psnr_margin)
        for c, value, kept in zip(candidates, psnrs, keep):
            c.psnr, c.kept = float(value), bool(kept)
            if not kept:
                c.reason = f"dropped by the PSNR filter ({value:.1f} dB, best {psnrs.max():.1f} dB)"
        return [int(i) for i in np.argsort(-psnrs, kind="stable")]

    @functools.cached_property
    def matcher_round_conf(self) -> LocalizerConf:
        """``conf`` with the pnp matcher round alone (``finish.from_matcher_round``)."""
        return dataclasses.replace(self.conf, pnp=dataclasses.replace(self.conf.pnp, iterations=1, pool_rounds=1))

    def refine(self, frame: Frame, candidate: PoseCandidate, conf: LocalizerConf | None = None) -> None:
        """Refine one candidate in place (with ``conf``, default the localizer's): ``refined``, ``num_inliers``,
        ``refined_psnr``, ``final_score``, ``reason`` (None when the refinement succeeded)."""
        conf = conf or self.conf
        pose = matrix_from_rigid(candidate.cam_from_world)
        if conf.refine == "pnp":
            result = refine_pnp(self.map, frame, pose, conf, self.views)
            candidate.num_inliers, candidate.match_inliers = result.num_inliers, result.match_inliers
            candidate.num_matches, candidate.inlier_mask = result.num_matches, result.inlier_mask
            candidate.iterations, candidate.reason = result.iterations, result.reason
            candidate.timings.update(result.timings)
            if not result.success:
                return
            if result.matches is not None:  # the last round's: the pooled rounds track mostly the same corners
                rows = result.last_round
                inliers = result.inlier_mask[rows]
                candidate.inlier_matches = (result.matches.points2D[rows][inliers],
                                            result.matches.points3D[rows][inliers])
            pose = result.cam_from_world
            if conf.pnp.icomma_steps:
                polish = refine_icomma(self.map, frame, pose, conf, levels=conf.icomma.levels[-1:],
                                       steps=(conf.pnp.icomma_steps,))
                pose = polish.cam_from_world
                candidate.timings["icomma"] = sum(polish.timings.values())
        elif conf.refine == "icomma":
            result = refine_icomma(self.map, frame, pose, conf)
            candidate.iterations, candidate.matching_rounds = result.steps, result.matching_rounds
            candidate.timings.update(result.timings)
            pose = result.cam_from_world
        refined_psnr = self.render_psnr(frame, pose)
        if conf.refine == "icomma" and candidate.psnr is not None and refined_psnr < candidate.psnr:
            candidate.reason = f"icomma made the render worse ({candidate.psnr:.1f} -> {refined_psnr:.1f} dB)"
            return
        candidate.refined, candidate.refined_psnr = rigid_from_matrix(pose), refined_psnr
        candidate.final_score = float(candidate.match_inliers) if conf.refine == "pnp" else refined_psnr

    def finish(self, frame: Frame, candidate: PoseCandidate, refined: bool,
               coarse_poses: Sequence[np.ndarray] = (), structure: StructurePose | None = None) -> bool:
        """The photo finish (:mod:`.photos`) of a candidate from its refined pose, or from its coarse pose when
        ``refined`` is False, with the photos nearest to it and to ``coarse_poses`` [4, 4] (all candidates'), and
        ``structure``'s 2D-3D matches and the refinement's last round's inliers pooled with the photos' (where the
        photos' structure is thin, past the mapped path, the render's matches hold the pose; where it is dense, the
        photos' outnumber them; only the last round's, as the pooled rounds track mostly the same corners, which
        would count twice against the photos'); sets ``photos`` (its log) and, when the new pose is accepted,
        ``refined``, ``num_inliers`` and ``inlier_mask``, in place. Returns whether it was accepted."""
        photos = self.reference_photos
        if isinstance(photos, str):
            candidate.photos = {"accepted": False, "reason": photos}
            return False
        conf = self.conf
        pose = matrix_from_rigid(candidate.refined if refined else candidate.cam_from_world)
        extra = [] if structure is None else [(structure.points2D, structure.points3D)]
        if refined and candidate.inlier_matches is not None:
            points2D, points3D = candidate.inlier_matches
            extra.append((frame.raw_pixels(points2D), points3D))
        try:
            result = finish_with_photos(photos, frame, pose, conf, conf.min_inliers if refined else
                                        conf.finish.fallback_inliers, conf.finish.max_change if refined else None,
                                        coarse_poses, tuple(np.concatenate(part) for part in zip(*extra)) if extra
                                        else None)
        except InputError as e:  # an unreadable photo: the pose stays as it is
            candidate.photos = {"accepted": False, "reason": str(e)}
            return False
        candidate.photos = {**result.log(), "from": "refined" if refined else "coarse"}
        candidate.timings["photos"] = sum(result.timings.values())
        if result.accepted:
            candidate.refined, candidate.num_inliers = rigid_from_matrix(result.cam_from_world), result.num_inliers
            candidate.inlier_mask, candidate.reason = result.inlier_mask, None
        return result.accepted

    def check_structure(self, refined: pycolmap.Rigid3d | None, structure: StructurePose) -> dict[str, Any]:
        """Whether a structure-based pose stands: it has ``conf.min_inliers`` inliers and lies within
        ``conf.finish.max_change`` of the map's ``refined`` pose (None: the map refined none, nothing to check it
        against), the photo finish's bound. Returns its log: "accepted", "reason", "change"."""
        if structure.num_inliers < self.conf.min_inliers:
            return {"accepted": False, "change": None,
                    "reason": f"{structure.num_inliers} PnP inliers (need {self.conf.min_inliers})"}
        if refined is None:
            return {"accepted": True, "change": None, "reason": "the map refined no candidate"}
        a, b = matrix_from_rigid(refined), matrix_from_rigid(structure.cam_from_world)
        depth = structure.points3D @ a[2, :3] + a[2, 3]
        change = pose_change(a, b, float(np.median(np.abs(depth))) if len(depth) else 1.0)
        if change > self.conf.finish.max_change:
            return {"accepted": False, "change": change,
                    "reason": f"{change:.3f} away from the map's pose (max {self.conf.finish.max_change})"}
        return {"accepted": True, "change": change, "reason": None}

    def render_psnr(self, frame: Frame, cam_from_world: np.ndarray) -> float:
        """PSNR (dB) of the render at ``cam_from_world`` [4, 4], at the filter's resolution."""
        small = frame.scaled(self.conf.filter.max_side)
        render = render_numpy(self.map, cam_from_world, small.camera, self.conf.execution.backend,
                              self.conf.render.near_fraction)
        return psnr(render["rgb"], small.image)

    def warm_up(self) -> float:
        """Render the map once, at a tiny size, at its first posed reference image: the renderer's compiled kernels
        (numba's from its on-disk cache, or gsplat's) load here, once per process, where a batch or a sequence opens
        its map, rather than inside its first query. Returns the seconds it took."""
        start = time.perf_counter()
        posed = [im for im in self.map.reference.images.values() if im.has_pose]
        if posed:  # the kernels' types, not the image's size, decide what loads
            camera = pycolmap.Camera(model="PINHOLE", width=8, height=6, params=[8.0, 8.0, 4.0, 3.0])
            render_numpy(self.map, matrix_from_rigid(posed[0].cam_from_world()), camera,
                         self.conf.execution.backend, self.conf.render.near_fraction)
        return time.perf_counter() - start

    # --- the entry point --------------------------------------------------------------------------------------
    def localize(self, image: np.ndarray, camera: pycolmap.Camera, coarse: Sequence[Coarse] | None = None,
                 structure: StructurePose | None = None) -> Localization:
        """Localize one query image.

        Args:
            image: HxWx3 float32 in [0, 1] (uint8 accepted), of the camera's size.
            camera: its intrinsics, any COLMAP model (undistorted to PINHOLE here).
            coarse: candidate poses (pycolmap.Rigid3d cam_from_world, or dicts with "cam_from_world" and optional
                "score", "submap_id", "source"), best first; None: the map's semantic retrieval (top ``topk``).
            structure: a structure-based pose (hloc's, from its feature and match files; usually also one of
                ``coarse``, source "features"): where :meth:`check_structure` accepts it against the map's refined
                pose, or the map refines no candidate and it has enough inliers, it replaces the chosen pose, and
                the photo finish pools its 2D-3D matches with the photos'.
        Returns:
            The :class:`Localization`: the chosen pose, its inliers, every :class:`PoseCandidate`, timings, success
            and why not, retrieval's method, the structure check.
        Raises:
            InputError: the image does not fit its camera, the camera cannot be undistorted, no coarse candidate.
        """
        # retrieval and the matcher share the query's DISK pass when they see the same pixels
        threads = self.free_cores() if self.free_cores is not None else self.conf.execution.num_threads
        with limit_threads(threads, threads), reuse_dense_passes():
            out = self._localize(image, camera, coarse, structure)
        out.threads = threads
        return out

    def _localize(self, image: np.ndarray, camera: pycolmap.Camera, coarse: Sequence[Coarse] | None,
                  structure: StructurePose | None) -> Localization:
        start = time.perf_counter()
        if np.asarray(image).dtype == np.uint8:
            image = np.asarray(image, dtype=np.float32) / 255.0
        frame = Frame.from_query(image, camera, self.max_side)
        if self.shares_query_sift(frame):
            frame.take_features(self.conf.feature_conf, frame.raw, self.conf.finish_features)
        timings: dict[str, float] = {}
        if coarse is not None:
            candidates = [PoseCandidate.from_coarse(c, "given") for c in coarse][: self.conf.topk]
            retrieval = {"method": "given", "reason": None}
        elif self.takes_every_submap:
            candidates, retrieval = self.every_submap()
        else:  # retrieval takes the pixels undistorted once, as the frame has them
            size = scaled_size(*frame.full.size, self.retriever.max_side)
            pinhole = frame if size == frame.size else frame.full
            candidates, retrieval = self.coarse_candidates(pinhole.image, pinhole.camera)
        if not candidates:
            raise InputError("no coarse candidate pose (empty retrieval)")
        timings["retrieval"] = time.perf_counter() - start
        order = self.filter(frame, candidates)
        if retrieval["method"] == EVERY_SUBMAP:  # unranked: the filter's order is their rank (the finish's too)
            candidates, order = [candidates[i] for i in order], list(range(len(order)))
        timings["filter"] = time.perf_counter() - start - timings["retrieval"]
        # finish.from_matcher_round: the candidates' matcher rounds alone before the finish, the tracking rounds
        # only where it is rejected
        early = (self.conf.photos and self.conf.finish.from_matcher_round and self.conf.refine == "pnp"
                 and structure is None)
        chosen = self.refine_and_choose(frame, candidates, order, self.matcher_round_conf if early else None)
        timings["refine"] = time.perf_counter() - start - timings["retrieval"] - timings["filter"]
        best = candidates[chosen]
        success = best.refined is not None
        checked = None
        if structure is not None:
            checked = self.check_structure(best.refined if success else None, structure)
            if checked["accepted"]:  # it stands for its candidate (the first, "features"), the map's pose checked it
                chosen = next((i for i, c in enumerate(candidates) if c.source == "features"), chosen)
                best, success = candidates[chosen], True
                best.refined, best.num_inliers = as_rigid(structure.cam_from_world), structure.num_inliers
                best.inlier_mask, best.reason = np.zeros(0, dtype=bool), None
        if self.conf.photos and self.conf.refine != "none":
            finish_start = time.perf_counter()
            coarse_poses = [matrix_from_rigid(c.cam_from_world) for c in candidates]  # in retrieval order
            if success:  # the structure's own 2D-3D matches join the photos' where it stood
                accepted = self.finish(frame, best, True, coarse_poses,
                                       structure if checked and checked["accepted"] else None)
                if early and not accepted:  # the tracking rounds, then the finish again from their pose
                    first = best.photos
                    self.refine(frame, best)
                    if best.refined is not None:
                        self.finish(frame, best, True, coarse_poses)
                        best.photos = {**best.photos, "after_matcher_round": first}
            else:  # as hloc: the photos nearest to the best coarse poses
                for i in order[: self.conf.finish.fallbacks]:
                    if self.finish(frame, candidates[i], False, coarse_poses):
                        chosen, best, success = i, candidates[i], True
                        break
            timings["photos"] = time.perf_counter() - finish_start
        reason = None if success else f"no candidate could be refined, coarse pose kept ({best.reason})"
        if not success:
            logger.debug(f"localize: {reason}")
        timings["total"] = time.perf_counter() - start
        return Localization(
            cam_from_world=best.refined if success else best.cam_from_world,
            num_inliers=int(best.num_inliers) if success else 0,
            inlier_mask=best.inlier_mask if success else np.zeros(0, dtype=bool),
            candidates=candidates, chosen=chosen, timings=timings, success=success, reason=reason,
            retrieval=retrieval, structure=checked)

    def refine_and_choose(self, frame: Frame, candidates: list[PoseCandidate], order: list[int],
                          conf: LocalizerConf | None = None) -> int:
        """Refine the kept candidates of ``order`` (all candidates, best filter score first; ``conf``: the
        refinement's, default the localizer's), stopping early at a clearly right one; when none refines, the
        dropped ones next, in the same order.
        Return the chosen index: the best refined candidate, else the first of ``order`` (its coarse pose)."""
        conf = conf or self.conf
        kept = [i for i in order if candidates[i].kept]
        if conf.refine == "none":
            for i in kept:
                c = candidates[i]
                c.refined, c.refined_psnr, c.final_score = c.cam_from_world, c.psnr, c.psnr
            return order[0]
        self._refine_in_order(frame, candidates, kept, conf)
        dropped = [i for i in order if not candidates[i].kept]
        if dropped and all(candidates[i].refined is None for i in kept):
            # an absolute PSNR says little where the map renders unlike the photos (all candidates score low)
            logger.debug(f"localize: no kept candidate refined, refining the {len(dropped)} dropped ones")
            self._refine_in_order(frame, candidates, dropped, conf)
        refined = [i for i in order if candidates[i].refined is not None]
        if not refined:
            return order[0]
        return max(refined, key=lambda i: (candidates[i].final_score, candidates[i].refined_psnr))

    def _refine_in_order(self, frame: Frame, candidates: list[PoseCandidate], order: list[int],
                         conf: LocalizerConf) -> None:
        """Refine the first ``conf.candidates.max_refine`` candidates of ``order`` until one is accepted (pnp:
        enough matcher inliers, and a render no worse than the coarse one)."""
        for rank, i in enumerate(order):
            c = candidates[i]
            if rank >= conf.candidates.max_refine:
                c.reason = f"not refined (candidates.max_refine={conf.candidates.max_refine})"
                continue
            start = time.perf_counter()
            self.refine(frame, c, conf)
            c.timings["total"] = time.perf_counter() - start
            accept = conf.candidates
            if (conf.refine == "pnp" and c.refined is not None and c.match_inliers >= accept.accept_inliers
                    and (c.psnr is None or c.refined_psnr >= c.psnr + accept.accept_psnr_gain)):
                for j in order[rank + 1:]:
                    candidates[j].reason = "not refined (an earlier candidate was accepted)"
                break
