"""One batch of queries: what it localizes with (:class:`Setup`), one query's orchestration and its logs entry
(:class:`~.localization.records.QueryLog`), and the runner that saves results and logs as they come.

:class:`SetupArgs` is what opens a Setup, so the driver hands it to Ray workers (:mod:`.distributed`) that open their
own; :func:`run_batch` takes any ``localize`` that yields ``(name, cam_from_world or None, QueryLog)``, in this
process (:func:`in_process`) or on workers (:class:`.distributed.LocalizerPool`). The hloc-shaped entry point on top
is :mod:`.localize_sfm`, whose docstring describes the files.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from tqdm import tqdm

from . import logger
from .errors import InputError
from .io import (
    camera_problem,
    load_image,
    load_reconstruction,
    logs_path_for,
    parse_poses,
    parse_retrieval,
    read_logs,
    write_logs,
    write_poses,
)
from .localization import Frame, Localization, Localizer, LocalizerConf
from .localization.photos import ObservedPoints
from .localization.records import PoseCandidate, QueryLog
from .localization.structure import StructureLocalizer, StructurePose, inliers_under
from .mapping.splat_map import MAP_JSON, REFERENCE, read_map_info
from .submaps import views_by_proximity

# a map point takes the reference model's 3D point observed this close (pixels) to its projection in a db image:
# the map's surface and the model's points agree to about a pixel where the map fits its photos
ASSOCIATION_PX = 2.0

Localize = Callable[[list[tuple[str, pycolmap.Camera]]], Iterator[tuple[str, "pycolmap.Rigid3d | None", QueryLog]]]


def result_name(query: str, prepend_camera_name: bool) -> str:
    """The name hloc writes for a query in a results file (its file name, optionally with its parent folder)."""
    parts = query.split("/")
    return "/".join(parts[-2:]) if prepend_camera_name and len(parts) > 1 else parts[-1]


def is_map_dir(path: Any) -> bool:
    """Whether ``path`` is a map directory (``sgloc map``) rather than an SfM model or a Reconstruction."""
    return isinstance(path, (str, Path)) and (Path(path) / MAP_JSON).is_file()


@dataclass
class Setup:
    """What every query of a batch is localized with.

    Attributes:
        reference: the model whose image ids ``db`` holds (``reference_sfm``; the map's reference without one);
        localizer: the map's Localizer (None: structure-based only, as hloc);
        structure: hloc's features / matches (None: render-based only);
        pairs: the retrieval pairs file's {query: [reference names]} (None: the map's semantic retrieval);
        image_dir: the folder the query names are relative to (with a map);
        ransac_thresh: hloc's RANSAC error in pixels, also the inlier test of a pose chosen by the map.
    """

    reference: pycolmap.Reconstruction
    localizer: Localizer | None
    structure: StructureLocalizer | None
    pairs: dict[str, list[str]] | None
    image_dir: Path | None
    ransac_thresh: float
    _observed: dict[int, ObservedPoints] = dataclasses.field(default_factory=dict, init=False, repr=False)

    @functools.cached_property
    def image_ids(self) -> dict[str, int]:
        return {im.name: image_id for image_id, im in self.reference.images.items()}

    @functools.cached_property
    def points_model(self) -> pycolmap.Reconstruction | None:
        """The model with 3D points that the map's own 2D-3D matches are logged through: ``reference`` where it has
        points, else the map's photo model (``photos_model``, else its source COLMAP model), which share the map's
        image ids; None where there is none (loaded at the first query that needs it)."""
        if self.reference.num_points3D():
            return self.reference
        if self.localizer is None:
            return None
        model = self.localizer.source[0] or self.localizer.map.info.get("source", {}).get("colmap")
        if not model or not Path(model).is_dir():
            return None
        try:
            loaded = load_reconstruction(model)
        except InputError as e:
            logger.warning(f"the map's 2D-3D matches are not logged in hloc's keys ({e})")
            return None
        return loaded if loaded.num_points3D() else None

    def observations(self, image_id: int) -> ObservedPoints:
        """The points model's observations in an image, indexed at the first query that logs against it."""
        if image_id not in self._observed:
            self._observed[image_id] = ObservedPoints(self.points_model.images[image_id])
        return self._observed[image_id]


@dataclass(frozen=True)
class SetupArgs:
    """The arguments of :func:`open_setup`: what the driver sends each Ray worker to open its own Setup (picklable;
    the map is read from its path where it is used)."""

    reference_sfm: str | Path | pycolmap.Reconstruction | None
    retrieval: str | Path | None
    features: str | Path | None
    matches: str | Path | None
    ransac_thresh: float
    covisibility_clustering: bool
    config: dict | None
    map_dir: str | Path | None
    images: str | Path | None
    conf: LocalizerConf
    photos_model: str | Path | None
    photos_images: str | Path | None

    def open(self) -> Setup:
        return open_setup(**{f.name: getattr(self, f.name) for f in dataclasses.fields(self)})


def open_setup(reference_sfm: str | Path | pycolmap.Reconstruction | None, retrieval: str | Path | None,
               features: str | Path | None, matches: str | Path | None, ransac_thresh: float,
               covisibility_clustering: bool, config: dict | None, map_dir: str | Path | None,
               images: str | Path | None, conf: LocalizerConf, photos_model: str | Path | None,
               photos_images: str | Path | None) -> Setup:
    """Check the inputs of a batch and load what it localizes with (before any query is read; the map, the
    expensive part, last)."""
    if (features is None) != (matches is None):
        raise InputError("features and matches go together: give both hloc files or neither")
    if features is not None and retrieval is None:
        raise InputError("hloc's features and matches need the retrieval pairs file they were matched over")
    if map_dir is None and is_map_dir(reference_sfm):
        map_dir, reference_sfm = reference_sfm, None
    if map_dir is None and features is None:
        raise InputError(f"{reference_sfm} is not a map directory, so this is hloc's structure-based call: it needs "
                         "retrieval pairs, features and matches (or pass map=MAP_DIR)")
    source = {} if map_dir is None else read_map_info(map_dir).get("source", {})
    if isinstance(reference_sfm, pycolmap.Reconstruction):
        reference = reference_sfm
    elif reference_sfm is not None:
        reference = load_reconstruction(reference_sfm)
    elif features is not None:  # the map's own COLMAP model, which hloc's triangulation kept the ids of
        reference = load_reconstruction(photos_model or source.get("colmap") or Path(map_dir) / REFERENCE)
    else:
        reference = None  # the map's reference model, once loaded
    structure = None
    if features is not None:
        structure = StructureLocalizer(reference, features, matches, ransac_thresh, covisibility_clustering, config)
    pairs = parse_retrieval(retrieval) if retrieval is not None else None
    localizer, image_dir = None, None
    if map_dir is not None:
        image_dir = Path(images or source.get("images", ""))
        if not image_dir.is_dir():
            raise InputError("query image folder not found (pass images=)", image_dir)
        localizer = Localizer(map_dir, conf, source_model=photos_model, source_images=photos_images)
        # fail now, not at every query, when the map has no submaps (or no usable retrieval model: a warning)
        if pairs is None and not localizer.takes_every_submap:
            localizer.retriever  # noqa: B018
        localizer.warm_up()
    return Setup(localizer.map.reference if reference is None else reference, localizer, structure, pairs,
                 image_dir, ransac_thresh)


def setup_logs(setup: Setup) -> dict[str, Any]:
    """The logs entries that describe a Setup: its map directory and localizer conf (None without a map)."""
    localizer = setup.localizer
    return {"map": None if localizer is None else str(localizer.map_dir),
            "conf": None if localizer is None else dataclasses.asdict(localizer.conf)}


# --- one query ------------------------------------------------------------------------------------------------
def not_localized(reason: str) -> QueryLog:
    """The entry of a query that got no pose and did no work."""
    return QueryLog(success=False, reason=reason, timings={"total": 0.0})


def coarse_from_pairs(setup: Setup, names: list[str], topk: int) -> tuple[list[PoseCandidate], str | None]:
    """Coarse candidates from a query's retrieved reference images: their poses in the map, in file order.

    Returns:
        (candidates, None) or ([], why there are none).
    """
    poses = setup.localizer.reference_poses
    db = [name for name in names if name in poses]
    if len(db) < len(names):
        logger.debug(f"{len(names) - len(db)} retrieved images are not in the map")
    if not db:
        return [], "none of its retrieved images is in the map's reference model"
    return [PoseCandidate(poses[name], source=name, score=-rank) for rank, name in enumerate(db[:topk])], None


def reported_log(structure_log: dict[str, Any]) -> dict[str, Any] | None:
    """The part of a structure log whose ``PnP_ret`` hloc reads: the log itself, or with clustering the best
    cluster's (the first one when none gave a pose, as hloc's visualization takes); None without clusters."""
    if not structure_log.get("covisibility_clustering"):
        return structure_log
    clusters = structure_log["log_clusters"]
    return clusters[structure_log["best_cluster"] or 0] if clusters else None


def localize_query(setup: Setup, name: str, camera: pycolmap.Camera) -> tuple[pycolmap.Rigid3d | None, QueryLog]:
    """Localize one query of the batch; never raises for a bad query (the reason goes to its log entry).

    Returns:
        (cam_from_world or None, the query's log entry).
    """
    start = time.perf_counter()
    timings: dict[str, float] = {}
    why = camera_problem(camera)
    if why:  # a pose from wrong intrinsics would be wrong without a sign of it
        return None, not_localized(f"not localized: invalid intrinsics in the query list ({why})")
    names = None
    if setup.pairs is not None:
        names = setup.pairs.get(name)
        if names is None:
            return None, not_localized("the query is not in the retrieval pairs file")
    ids = setup.image_ids
    db = [ids[n] for n in names if n in ids] if names is not None else []
    structure_ret, log, why = None, {"db": db}, None
    if setup.structure is not None:
        try:
            structure_ret, log = setup.structure.localize(name, camera, setup.structure.db_ids(names))
        except InputError as e:
            why = str(e)
        timings["structure"] = time.perf_counter() - start
        if structure_ret is None and why is None:
            why = f"no PnP pose from {log.get('num_matches', 0)} 2D-3D matches"
    if setup.localizer is None:
        pose = None if structure_ret is None else structure_ret["cam_from_world"]
        if pose is None and db and not log.get("covisibility_clustering"):  # hloc's fallback: the first retrieved
            pose = setup.reference.images[db[0]].cam_from_world()
        timings["total"] = time.perf_counter() - start
        return pose, QueryLog.of(log, success=structure_ret is not None, reason=why, timings=timings)
    return localize_with_map(setup, name, camera, names, structure_ret, log, timings, start)


def localize_with_map(setup: Setup, name: str, camera: pycolmap.Camera, names: list[str] | None,
                      structure_ret: dict | None, log: dict[str, Any], timings: dict[str, float],
                      start: float) -> tuple[pycolmap.Rigid3d | None, QueryLog]:
    """The map's stages for one query, from the structure-based pose (if any) and the retrieved images (if any)."""
    localizer = setup.localizer
    coarse: list[PoseCandidate] = []
    if structure_ret is not None:
        coarse.append(PoseCandidate(structure_ret["cam_from_world"], source="features"))
    why = None
    if names is not None:
        from_pairs, why = coarse_from_pairs(setup, names, localizer.conf.topk)
        coarse += from_pairs
    structure = None if structure_ret is None else {
        "cam_from_world": structure_ret["cam_from_world"], "num_inliers": int(structure_ret["num_inliers"])}

    def unrefined(pose: pycolmap.Rigid3d | None, reason: str) -> tuple[pycolmap.Rigid3d | None, QueryLog]:
        timings["total"] = time.perf_counter() - start
        return pose, QueryLog.of(log, success=False, reason=reason, timings=timings, structure=structure,
                                 candidates=[c.log() for c in coarse], chosen=0 if pose is not None else None)

    def fallback(reason: str) -> tuple[pycolmap.Rigid3d | None, QueryLog]:
        return unrefined(coarse[0].cam_from_world if coarse else None, reason)

    if names is not None and not coarse:
        return fallback(why)
    loaded = time.perf_counter()
    try:
        image, camera = load_image(setup.image_dir / name, camera)
    except InputError as e:  # nothing to localize: no pose rather than a guess
        return unrefined(None, f"not localized: {e}")
    timings["load"] = time.perf_counter() - loaded
    try:
        out = localizer.localize(image, camera, coarse or None, None if structure_ret is None else
                                 StructurePose.from_log(structure_ret, log, setup.structure.reconstruction))
    except InputError as e:
        return fallback(str(e))
    except Exception as e:  # noqa: BLE001 - one query's unexpected failure must not end the batch
        logger.exception(f"{name}: localization failed")
        return fallback(f"{type(e).__name__}: {e}")
    timings.update(out.timings)
    timings["total"] = time.perf_counter() - start
    pose, success = out.cam_from_world, out.success
    if structure is not None:
        structure = {**structure, **out.structure}
    if setup.structure is None:  # the map's own 2D-3D matches in hloc's keys
        db = log["db"] or db_of_candidates(setup, out.candidates)
        log = {**map_matches(setup, out, image, camera, db), "db": db}
    target = reported_log(log)
    stands = structure_ret is not None and np.allclose(pose.matrix(), structure_ret["cam_from_world"].matrix())
    if target is not None and stands:
        target["PnP_ret"] = {**target["PnP_ret"], "success": True}  # hloc's own result stands
    elif target is not None:
        reconstruction = setup.points_model if setup.structure is None else setup.structure.reconstruction
        mask = inliers_under(target, pose, camera, reconstruction, setup.ransac_thresh)
        # the map's pose counts its own inliers unless hloc's matches carry it
        hloc_matches = setup.structure is not None and len(target["points3D_ids"])
        num_inliers = int(mask.sum()) if hloc_matches else int(np.asarray(out.inlier_mask).sum())
        target["PnP_ret"] = {"cam_from_world": pose, "num_inliers": num_inliers, "inlier_mask": mask,
                             "camera": camera, "success": success}
    return pose, QueryLog.of(log, success=success, reason=out.reason, timings=timings, structure=structure,
                             submaps=[c.submap_id for c in out.candidates if c.submap_id is not None],
                             candidates=out.log()["candidates"], chosen=out.chosen, retrieval=out.retrieval,
                             threads=out.threads)


def db_of_candidates(setup: Setup, candidates: list[PoseCandidate]) -> list[int]:
    """Reference image ids behind the map's candidates, in candidate order: a pairs file's image, or the mapping
    view nearest to a retrieved submap."""
    ids, names = setup.image_ids, []
    for c in candidates:
        name = c.source
        if c.submap_id is not None:
            submap = next(s for s in setup.localizer.submaps if s.id == c.submap_id)
            name = views_by_proximity(submap, setup.localizer.map_views.views)[0]
        if name in ids and name not in names:
            names.append(name)
    return [ids[n] for n in names]


def map_matches(setup: Setup, out: Localization, image: np.ndarray, camera: pycolmap.Camera,
                db: list[int]) -> dict[str, Any]:
    """hloc's 2D-3D keys for the map's chosen pose: its refinement's inlier matches (query pixels, map points) whose
    map point projects onto an observed 3D point of the points model in a ``db`` image, as hloc's matches of the
    query keypoint with that image's keypoint (so hloc's ``visualize_loc`` draws them against that model). No
    matches without a points model."""
    model, matches = setup.points_model, out.best.inlier_matches
    keypoints, world = np.zeros((0, 2)), np.zeros((0, 3))
    if model is not None and matches is not None and len(matches[0]) and out.success:
        # the working frame's pixels to the query's as given, as the localizer made the frame
        keypoints = Frame.from_query(image, camera, setup.localizer.max_side).raw_pixels(matches[0])
        world = np.asarray(matches[1], dtype=np.float64)
    points_of_keypoint: dict[int, list[int]] = {}
    db_of_point: dict[int, dict[int, list[int]]] = defaultdict(lambda: defaultdict(list))
    num_matches = 0
    for i, image_id in enumerate(db if len(world) else []):
        db_image = model.images[image_id] if image_id in model.images else None
        if db_image is None or db_image.name != setup.reference.images[image_id].name or not db_image.num_points3D:
            continue  # another model's image under this id
        cam_from_world = db_image.cam_from_world()
        in_camera = world @ cam_from_world.rotation.matrix().T + cam_from_world.translation
        front = np.flatnonzero(in_camera[:, 2] > 1e-9)
        if not len(front):
            continue
        projected = np.asarray(model.cameras[db_image.camera_id].img_from_cam(in_camera[front]), np.float64)
        point_ids = setup.observations(image_id).associate(projected.reshape(-1, 2), ASSOCIATION_PX)
        for k, point_id in zip(front.tolist(), point_ids.tolist()):
            if point_id == -1:
                continue
            num_matches += 1
            db_of_point[k][point_id].append(i)
            points = points_of_keypoint.setdefault(k, [])
            if point_id not in points:
                points.append(point_id)
    keypoint_idxs = [k for k, points in points_of_keypoint.items() for _ in points]
    return {"keypoints_query": keypoints[keypoint_idxs].reshape(-1, 2),
            "points3D_ids": [p for points in points_of_keypoint.values() for p in points], "num_matches": num_matches,
            "keypoint_index_to_db": (keypoint_idxs, [(p, db_of_point[k][p]) for k, points in
                                                     points_of_keypoint.items() for p in points])}


# --- the batch ------------------------------------------------------------------------------------------------
def in_process(setup: Setup) -> Localize:
    """The ``localize`` of :func:`run_batch` in this process: :func:`localize_query` of each query in turn."""

    def localize(todo: list[tuple[str, pycolmap.Camera]]) -> Iterator[tuple[str, Any, QueryLog]]:
        return ((name, *localize_query(setup, name, camera)) for name, camera in todo)

    return localize


def unique_queries(query_list: list[tuple[str, pycolmap.Camera]]) -> list[tuple[str, pycolmap.Camera]]:
    """The query list without repeated names (the first entry of each kept, the others named in a warning)."""
    seen: dict[str, pycolmap.Camera] = {}
    for name, camera in query_list:
        seen.setdefault(name, camera)
    if len(seen) < len(query_list):
        repeated = sorted({n for n, _ in query_list if [m for m, _ in query_list].count(n) > 1})
        logger.warning(f"{len(query_list) - len(seen)} repeated query names, each localized once: "
                       + ", ".join(repeated[:5]) + (" ..." if len(repeated) > 5 else ""))
    return list(seen.items())


def run_batch(localize: Localize, query_list: list[tuple[str, pycolmap.Camera]], results: Path,
              logs: dict[str, Any], resume: bool, prepend_camera_name: bool, save_every: float) -> dict[str, Any]:
    """Localize the queries not yet in ``results`` (with ``resume``), saving results and logs as they come.

    Args:
        localize: given [(name, camera)], yields ``(name, cam_from_world or None, entry)`` for each, in their order,
            ``entry`` a :class:`~.localization.records.QueryLog` (its ``success`` and ``reason`` are logged, its
            ``log()`` stored under ``logs["loc"][name]``); a pose of None writes no line to the results file. E.g.
            :func:`in_process` or :meth:`.distributed.LocalizerPool.localize`.
        query_list: [(name, camera)], unique names (:func:`unique_queries`);
        results: the results file (checked writable by the caller); logs: the logs dict to fill and write, with its
            ``"loc"`` dict and the entries ``"conf"`` (None or a dict with "refine" and "topk") and ``"features"``;
        resume: skip the queries whose entries the logs file of ``results`` holds (without a logs file: the
            queries with a line in ``results``);
        prepend_camera_name: as hloc's; save_every: seconds between the atomic rewrites of both files (also at the
            end, on Ctrl-C and on any error).
    Returns:
        ``logs``.
    """
    conf = logs["conf"]
    poses: dict[str, pycolmap.Rigid3d] = {}
    saved: dict[str, Any] | None = None  # the log entries of the run resumed
    if resume and results.is_file():
        poses = parse_poses(results)
        if logs_path_for(results).is_file():
            saved = read_logs(results).get("loc", {})
    if saved is None:
        todo = [(name, camera) for name, camera in query_list if result_name(name, prepend_camera_name) not in poses]
    else:
        # A save writes the results, then the logs: a query is done once its log entry is saved (without a
        # results line it got no pose); a line whose entry was not saved is from a save cut short, and its query
        # is localized again.
        logs["loc"].update(saved)
        kept = {result_name(name, prepend_camera_name) for name in saved}
        poses = {name: pose for name, pose in poses.items() if name in kept}
        todo = [(name, camera) for name, camera in query_list if name not in saved]
    if resume:
        logger.info(f"Resuming: {len(query_list) - len(todo)} of {len(query_list)} queries already localized")
    logger.info(f"Localizing {len(todo)} queries" + ("" if conf is None else
                f" with refine={conf['refine']}, topk={conf['topk']}")
                + ("" if logs["features"] is None else " from hloc's features and matches"))

    def save() -> None:
        write_poses(results, poses, prepend_camera_name)
        write_logs(results, logs)

    last_save = time.perf_counter()
    try:
        for name, pose, entry in tqdm(localize(todo), total=len(todo), desc="localize", unit="query"):
            logs["loc"][name] = entry.log()
            if not entry.success:
                logger.warning(f"{name}: {entry.reason}")
            if pose is not None:
                poses[name] = pose
            if time.perf_counter() - last_save > save_every:
                save()
                last_save = time.perf_counter()
    finally:
        save()
    num_failed = sum(not logs["loc"][name]["success"] for name, _ in todo)
    logger.info(f"Localized {len(todo) - num_failed} of {len(todo)} queries ({num_failed} with a fallback or no "
                f"pose); wrote {results}")
    return logs
