"""Pipeline steps shared by the recipes, each skipped when its output already exists (so a recipe resumes).

Every step takes paths and returns the path of what it produced; the checks for "already done" look at the files
each stage writes last (``map.json``, ``submaps/submaps.json``, ``retrieval/retrieval.json`` where the map trains
one, ``cache/render_views/precomputed.json``, the results file
with one line per query), so an interrupted step is redone, never mistaken for a finished one.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from sgloc_colmap import logger
from sgloc_colmap.io import load_reconstruction, parse_image_list, parse_poses, write_image_list
from sgloc_colmap.localization.localizer import PHOTOS_CACHE
from sgloc_colmap.localization.views import CACHE_DIR as VIEWS_CACHE
from sgloc_colmap.localization.views import PRECOMPUTED

MAP_JSON = "map.json"
SUBMAPS_DONE = Path("submaps") / "submaps.json"
RETRIEVAL_DONE = Path("retrieval") / "retrieval.json"
VIEWS_DONE = VIEWS_CACHE / PRECOMPUTED
PHOTOS_DONE = PHOTOS_CACHE / PRECOMPUTED  # where the map has photos to finish with
# what a complete map has written (the retrieval model, before the renders, only where it has more submaps than the
# localizer's topk)
MAP_BUILT = (MAP_JSON, SUBMAPS_DONE, VIEWS_DONE)
REFINE_MODES = ("pnp", "icomma", "none")


def has_model(path: Path) -> bool:
    """Whether ``path`` holds a COLMAP model (binary or text)."""
    return any((path / f"points3D.{ext}").is_file() for ext in ("bin", "txt"))


def triangulate(model_dir: Path, image_dir: Path, out_dir: Path, conf: str = "disk+lightglue",
                max_side: int | None = None, num_neighbors: int = 10) -> Path:
    """Known-pose triangulation of ``model_dir`` into ``out_dir`` (data_tools.triangulation), unless done."""
    if has_model(out_dir):
        logger.info(f"[skip] triangulated model exists: {out_dir}")
        return out_dir
    from data_tools import triangulation

    triangulation.main(model_dir, image_dir, out_dir, conf=conf, num_neighbors=num_neighbors, max_side=max_side)
    return out_dir


def build_map(model_dir: Path, image_dir: Path, map_dir: Path, preset: str = "cpu", iterations: int | None = None,
              max_side: int | None = None, every: int | None = None, overrides: dict | None = None) -> Path:
    """``sgloc map`` (splats, submaps, retrieval model, submap renders) unless all exist; an interrupted run
    resumes from its checkpoint or after its last complete stage. ``overrides``: MappingConf fields."""
    if all((map_dir / done).is_file() for done in MAP_BUILT):
        logger.info(f"[skip] map exists: {map_dir}")
        return map_dir
    from sgloc_colmap import build_map as sgloc_map

    resume = (map_dir / MAP_JSON).is_file() or (map_dir / "checkpoints" / "last.pt").is_file()
    fields = {"max_side": max_side, "iterations": iterations, **(overrides or {})}  # an override wins
    sgloc_map.main(model_dir, image_dir, map_dir, preset=preset, every=every, resume=resume,
                   overwrite=not resume and map_dir.exists(), **fields)
    return map_dir


def is_complete(results: Path, queries: Path) -> bool:
    """Whether ``results`` holds a pose for every query of the list (by full name, or file name as hloc writes)."""
    if not results.is_file():
        return False
    done = set(parse_poses(results))
    done |= {name.split("/")[-1] for name in done}
    return all(name in done or name.split("/")[-1] in done
               for name, _ in parse_image_list(queries, with_intrinsics=True))


def localize(map_dir: Path, queries: Path, image_dir: Path, results: Path, refine: str = "pnp", topk: int | None = None,
             retrieval: Path | None = None, photos: int | None = None, photos_model: Path | None = None,
             conf: dict | None = None) -> Path:
    """``sgloc_colmap.localize_sfm.main`` (resuming a partial results file), unless every query is done;
    ``photos`` / ``photos_model``: its photo finish; ``conf``: other localizer conf fields."""
    if is_complete(results, queries):
        logger.info(f"[skip] results exist: {results}")
        return results
    from sgloc_colmap import localize_sfm

    names = [name for name, _ in parse_image_list(queries, with_intrinsics=True)]
    # hloc writes bare file names; keep the folder when that is what tells frames apart (7-Scenes' seq-XX/)
    prepend = any("/" in n for n in names)
    localize_sfm.main(reference_sfm=map_dir, queries=queries, retrieval=retrieval, features=None, matches=None,
                      results=results, images=image_dir, refine=refine, topk=topk, resume=results.is_file(),
                      prepend_camera_name=prepend, photos=photos, photos_model=photos_model, conf=conf)
    return results


def evaluate(gt: Path | pycolmap.Reconstruction, results: Path, list_file: Path) -> dict[str, Any]:
    """hloc-protocol metrics of a results file, also written to ``<results>.json``."""
    from sgloc_colmap import evaluate as ev

    return ev.main(gt if isinstance(gt, pycolmap.Reconstruction) else load_reconstruction(gt), results, list_file,
                   json_out=results.with_suffix(results.suffix + ".json"))


def summary_row(name: str, metrics: dict[str, Any]) -> str:
    """One markdown table row: name, localized, median cm / deg, recall (5 cm, 5 deg)."""
    return (f"| {name} | {metrics['num_localized']}/{metrics['num_images']} | {metrics['median_t_cm']:.2f} "
            f"| {metrics['median_R_deg']:.3f} | {metrics['recall']['5cm_5deg'] * 100:.1f}% |")


def print_summary(rows: list[str]) -> None:
    print("\n| scene | localized | median cm | median deg | recall (5cm, 5deg) |\n|---|---|---|---|---|")
    print("\n".join(rows))


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """The mapping and localization options every recipe takes."""
    parser.add_argument("--outputs", type=Path, required=True, help="output folder (steps resume from it)")
    parser.add_argument("--preset", default="cpu", help="mapping preset (cpu | gpu)")
    parser.add_argument("--iterations", type=int, help="mapping iterations (default: the preset's)")
    parser.add_argument("--max-side", type=int, help="mapping image size (default: the preset's)")
    parser.add_argument("--refine", choices=REFINE_MODES, default="pnp")
    parser.add_argument("--topk", type=int, help="coarse candidates per query (default: the conf's)")


def run_converted(converted: Path, image_dir: Path, out_dir: Path, preset: str = "cpu",
                  iterations: int | None = None, max_side: int | None = None, every: int | None = None,
                  refine: str = "pnp", topk: int | None = None, max_queries: int | None = None) -> dict[str, Any]:
    """A converted RGB-D scene (``sfm/``, ``gt/``, query and test lists of data_tools) -> map -> localize ->
    evaluate; ``max_queries`` keeps an evenly spaced subset of the test frames."""
    queries, list_test = subsample_queries(converted / "queries_with_intrinsics.txt", converted / "list_test.txt",
                                           out_dir, max_queries)
    map_dir = build_map(converted / "sfm", image_dir, out_dir / "map", preset, iterations, max_side, every)
    results = localize(map_dir, queries, image_dir, out_dir / f"results_{refine}.txt", refine, topk)
    return evaluate(converted / "gt", results, list_test)


def subsample_queries(queries: Path, list_test: Path, out_dir: Path, count: int | None) -> tuple[Path, Path]:
    """Query list and test list of ``count`` evenly spaced queries of ``queries`` (written to ``out_dir``), or
    the given lists when they are not longer."""
    entries = parse_image_list(queries, with_intrinsics=True)
    if count is None or len(entries) <= count:
        return queries, list_test
    kept = [entries[i] for i in np.unique(np.linspace(0, len(entries) - 1, count).round().astype(int))]
    sub_queries, sub_list = out_dir / f"queries_{len(kept)}_with_intrinsics.txt", out_dir / f"list_test_{len(kept)}.txt"
    write_image_list(sub_queries, kept)
    write_image_list(sub_list, [name for name, _ in kept])
    return sub_queries, sub_list


def run_scenes(dataset: Path, outputs: Path, scenes: list[str], convert: Callable[[Path, Path], Any],
               **pipeline: Any) -> dict[str, dict[str, Any]]:
    """For each scene of an RGB-D dataset: ``convert(scene_dir, converted_dir)`` unless done, then
    :func:`run_converted` with ``pipeline``'s options; prints the summary table and returns {scene: metrics}."""
    metrics = {}
    for scene in scenes:
        converted = outputs / scene / "converted"
        if has_model(converted / "gt"):
            logger.info(f"[skip] converted scene exists: {converted}")
        else:
            convert(dataset / scene, converted)
        metrics[scene] = run_converted(converted, dataset / scene, outputs / scene, **pipeline)
    print_summary([summary_row(scene, m) for scene, m in metrics.items()])
    return metrics
