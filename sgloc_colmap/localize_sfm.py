"""Localize a list of query images against a map directory, as hloc's ``localize_sfm`` does against an SfM model.

``main(reference_sfm, queries, retrieval, features, matches, results, ...)`` keeps hloc's first six arguments in
hloc's order: ``reference_sfm`` is a map directory (``sgloc map``), ``queries`` an hloc query list with intrinsics
(``name MODEL W H params...``; a glob pattern reads several), ``retrieval`` an optional hloc pairs file (then the
retrieved mapping images' poses, from the map's reference model, are the coarse candidates instead of semantic
retrieval), ``features`` / ``matches`` must be None (matching runs against renders of the map, not against
feature files). It writes hloc's results file (``name qw qx qy qz tx ty tz``, cam_from_world; bare file names
unless ``prepend_camera_name``) and ``<results>_logs.pkl``: ``{"reference_sfm", "retrieval", "features": None,
"matches": None, "conf", "loc": {query: {"db", "PnP_ret", "candidates", "chosen", "success", "reason",
"retrieval", "timings"}}}``.

Batch behaviour: a query that cannot be refined gets its best coarse pose (as hloc falls back to the top retrieved
image), one that cannot be read gets the top retrieved pose when a pairs file gives one, else no pose; either way
the reason goes to the logs and the batch continues. Both files are replaced atomically, every ``save_every``
seconds and at the end (also on Ctrl-C), so an interruption loses little and never leaves a half-written file;
``resume`` skips the queries already in the results file (queries that got no pose are tried again).

CLI: ``sgloc localize --map MAP_DIR --queries LIST --images DIR --results FILE [--retrieval PAIRS]
[--refine pnp|icomma|none] [--topk K] [--conf PRESET] [--photos N [--photos-model DIR --photos-images DIR]]
[--resume]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

import pycolmap
from tqdm import tqdm

from . import logger
from .errors import InputError
from .io import load_image, logs_path_for, parse_image_lists, parse_poses, parse_retrieval, read_logs, write_logs, \
    write_poses
from .localization import REFINE_MODES, Localizer, LocalizerConf, confs, make_conf


def result_name(query: str, prepend_camera_name: bool) -> str:
    """The name hloc writes for a query in a results file (its file name, optionally with its parent folder)."""
    parts = query.split("/")
    return "/".join(parts[-2:]) if prepend_camera_name and len(parts) > 1 else parts[-1]


def coarse_from_pairs(localizer: Localizer, query: str, retrieval: dict[str, list[str]],
                      topk: int) -> tuple[list[dict[str, Any]], str | None]:
    """Coarse candidates of a query from a pairs file: the poses of its retrieved mapping images, in file order.

    Returns:
        (candidates, None) or ([], why there are none).
    """
    if query not in retrieval:
        return [], "the query is not in the retrieval pairs file"
    poses = localizer.reference_poses
    db = [name for name in retrieval[query] if name in poses]
    if len(db) < len(retrieval[query]):
        logger.debug(f"{query}: {len(retrieval[query]) - len(db)} retrieved images are not in the map")
    if not db:
        return [], "none of its retrieved images is in the map's reference model"
    return [{"cam_from_world": poses[name], "score": -rank, "source": name}
            for rank, name in enumerate(db[:topk])], None


def failure(reason: str, coarse: list[dict[str, Any]], timings: dict[str, float]) -> dict[str, Any]:
    """Log entry of a query that could not be localized: its top coarse pose when there is one, else no pose."""
    pose = coarse[0]["cam_from_world"] if coarse else None
    return {"db": [c["source"] for c in coarse], "PnP_ret": {"cam_from_world": pose, "num_inliers": 0,
            "success": False}, "candidates": coarse, "chosen": 0 if coarse else None, "success": False,
            "reason": reason, "retrieval": None, "timings": timings}


def localize_query(localizer: Localizer, name: str, camera: pycolmap.Camera, image_dir: Path,
                   retrieval: dict[str, list[str]] | None) -> dict[str, Any]:
    """Localize one query of the batch; never raises for a bad query (the reason goes to its log entry)."""
    start = time.perf_counter()
    coarse = None
    if retrieval is not None:
        coarse, why = coarse_from_pairs(localizer, name, retrieval, localizer.conf.topk)
        if why:
            return failure(why, [], {"total": time.perf_counter() - start})
    try:
        image, camera = load_image(image_dir / name, camera)
        loaded = time.perf_counter()
        out = localizer.localize(image, camera, coarse)
    except InputError as e:
        return failure(str(e), coarse or [], {"total": time.perf_counter() - start})
    except Exception as e:  # noqa: BLE001 - one query's unexpected failure must not end the batch
        logger.exception(f"{name}: localization failed")
        return failure(f"{type(e).__name__}: {e}", coarse or [], {"total": time.perf_counter() - start})
    timings = {"load": loaded - start, **out["timings"]}
    timings["total"] = time.perf_counter() - start
    return {
        "db": [c["source"] if c["submap_id"] is None else c["submap_id"] for c in out["candidates"]],
        "PnP_ret": {"cam_from_world": out["cam_from_world"], "num_inliers": out["num_inliers"],
                    "inlier_mask": out["inlier_mask"], "success": out["success"]},
        "candidates": out["candidates"], "chosen": out["chosen"], "success": out["success"], "reason": out["reason"],
        "retrieval": out["retrieval"], "timings": timings,
    }


def main(
    reference_sfm: str | Path,
    queries: str | Path,
    retrieval: str | Path | None = None,
    features: Any = None,
    matches: Any = None,
    results: str | Path | None = None,
    *,
    images: str | Path,
    refine: str | None = None,
    topk: int | None = None,
    resume: bool = False,
    conf: LocalizerConf | str | dict[str, Any] | None = None,
    prepend_camera_name: bool = False,
    save_every: float = 30.0,
    photos: int | None = None,
    photos_model: str | Path | None = None,
    photos_images: str | Path | None = None,
) -> dict[str, Any]:
    """Localize every query of ``queries`` against the map ``reference_sfm`` and write ``results`` and its logs.

    Args:
        reference_sfm: map directory; queries: hloc query list with intrinsics (or a glob of lists);
        retrieval: optional hloc pairs file (query -> mapping images); features, matches: must be None;
        results: output results file; images: folder the query names are relative to;
        refine, topk: override ``conf``'s (default "pnp" and 5); conf: Localizer conf (preset name, dict, ...);
        resume: skip the queries already in ``results``; prepend_camera_name: as hloc;
        save_every: seconds between intermediate writes of the results and logs;
        photos: override ``conf``'s photo finish (photos nearest to the refined pose, 0: off); photos_model,
            photos_images: the COLMAP model with 3D points and the image folder it uses (default: the map's source,
            from map.json).
    Returns:
        The logs dict (also written to ``<results>_logs.pkl``).
    Raises:
        InputError: features/matches given, no results path, an empty or unreadable query list, a missing image
            folder, an incomplete map directory, or (without ``retrieval``) a map without submaps.
    """
    if features is not None or matches is not None:
        raise InputError("features and matches must be None: sgloc matches queries against renders of the map, "
                         "not against hloc feature/match files (pass the map directory as reference_sfm)")
    if results is None:
        raise InputError("a results file path is required")
    results, image_dir = Path(results), Path(images)
    if not image_dir.is_dir():
        raise InputError("query image folder not found", image_dir)
    query_list = parse_image_lists(queries, with_intrinsics=True)
    pairs = parse_retrieval(retrieval) if retrieval is not None else None
    localizer = Localizer(reference_sfm, make_conf(conf, refine=refine, topk=topk, photos=photos),
                          source_model=photos_model, source_images=photos_images)
    if pairs is None:
        localizer.retriever  # noqa: B018 - fail now, not at every query, when the map has no submaps

    poses: dict[str, pycolmap.Rigid3d] = {}
    logs: dict[str, Any] = {"reference_sfm": str(reference_sfm), "retrieval": None if retrieval is None else
                            str(retrieval), "features": None, "matches": None,
                            "conf": dataclasses.asdict(localizer.conf), "loc": {}}
    if resume and results.is_file():
        poses = parse_poses(results)
        if logs_path_for(results).is_file():
            logs["loc"].update(read_logs(results).get("loc", {}))
    todo = [(name, camera) for name, camera in query_list if result_name(name, prepend_camera_name) not in poses]
    if resume:
        logger.info(f"Resuming: {len(query_list) - len(todo)} of {len(query_list)} queries already localized")
    logger.info(f"Localizing {len(todo)} queries with refine={localizer.conf.refine}, topk={localizer.conf.topk}")

    def save() -> None:
        write_poses(results, poses, prepend_camera_name)
        write_logs(results, logs)

    last_save = time.perf_counter()
    try:
        for name, camera in tqdm(todo, desc="localize", unit="query"):
            entry = localize_query(localizer, name, camera, image_dir, pairs)
            logs["loc"][name] = entry
            if not entry["success"]:
                logger.warning(f"{name}: {entry['reason']}")
            pose = entry["PnP_ret"]["cam_from_world"]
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", dest="map_dir", type=Path, required=True, help="map directory (sgloc map)")
    parser.add_argument("--queries", type=Path, required=True,
                        help="hloc query list with intrinsics: name MODEL W H params... (a glob reads several)")
    parser.add_argument("--images", type=Path, required=True, help="folder the query names are relative to")
    parser.add_argument("--results", type=Path, required=True, help="output hloc results file")
    parser.add_argument("--retrieval", type=Path, help="hloc pairs file: coarse poses from these mapping images "
                        "instead of semantic retrieval")
    parser.add_argument("--refine", choices=REFINE_MODES, help="fine stage (default: pnp)")
    parser.add_argument("--topk", type=int, help="coarse candidates per query (default: 5)")
    parser.add_argument("--conf", choices=sorted(confs), help="localizer preset (--refine/--topk override it)")
    parser.add_argument("--photos", type=int, help="finish with this many mapping photos nearest to the refined "
                        "pose and the 10 (photo_retrieved) nearest to the coarse candidates, 2D-3D through the map's "
                        "COLMAP points (default: the preset's; pnp+photos: 3; 0: no finish)")
    parser.add_argument("--photos-model", type=Path, help="COLMAP model with 3D points for --photos, triangulated "
                        "with the localizer's features (default: the map's source model)")
    parser.add_argument("--photos-images", type=Path, help="image folder of --photos-model (default: the map's)")
    parser.add_argument("--resume", action="store_true", help="skip the queries already in the results file")
    parser.add_argument("--prepend-camera-name", action="store_true",
                        help="write parent-folder/file names in the results (as hloc's option)")


def run_from_args(args: argparse.Namespace) -> None:
    main(args.map_dir, args.queries, args.retrieval, None, None, args.results, images=args.images,
         refine=args.refine, topk=args.topk, resume=args.resume, conf=args.conf,
         prepend_camera_name=args.prepend_camera_name, photos=args.photos, photos_model=args.photos_model,
         photos_images=args.photos_images)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run_from_args(parser.parse_args())
