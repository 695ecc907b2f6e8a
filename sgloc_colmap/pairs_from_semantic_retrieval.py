"""hloc-style retrieval pairs from semantic submap retrieval, a drop-in for ``pairs_from_retrieval`` (NetVLAD).

    python -m sgloc_colmap.pairs_from_semantic_retrieval --map MAP_DIR --queries queries_with_intrinsics.txt \
        --output pairs-query-semantic10.txt [--num_matched 10] [--images IMAGE_DIR] [--num_submaps 5]

Each query (an hloc query list with intrinsics) is matched to the mapping images nearest to the poses of its
retrieved submaps: the submaps' nearest views are taken in turn (the best submap's nearest, the second's
nearest, ..., then each one's second nearest, ...) until ``num_matched`` distinct images. Image names are those
of the map's COLMAP model, so the file works with hloc's ``match_features`` / ``localize_sfm``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from . import logger
from .errors import InputError
from .io import parse_image_list, read_image, write_pairs
from .retrieval import Retrieval, SemanticRetriever
from .submaps import MapView, Submap


def views_by_proximity(submap: Submap, views: list[MapView]) -> list[str]:
    """Names of ``views`` by increasing pose distance to the submap's pose: centre distance in cube sides plus
    the angle between the optical axes in units of pi."""
    axis = submap.cam_from_world[2, :3]
    distance = [np.linalg.norm(v.center - submap.center) / submap.side
                + np.arccos(np.clip(axis @ v.cam_from_world[2, :3], -1.0, 1.0)) / np.pi for v in views]
    return [views[i].name for i in np.argsort(distance, kind="stable")]


def pairs_for_query(retrieval: Retrieval, submaps: list[Submap], views: list[MapView], num_matched: int) -> list[str]:
    """Up to ``num_matched`` distinct mapping image names, taken in turn from each retrieved submap's nearest."""
    by_id = {s.id: s for s in submaps}
    queues = [views_by_proximity(by_id[c.submap_id], views) for c in retrieval]
    names: list[str] = []
    for rank in range(len(views)):
        for queue in queues:
            if len(names) == num_matched:
                return names
            if queue[rank] not in names:
                names.append(queue[rank])
    return names


def main(map_dir: str | Path, queries: str | Path, output: str | Path, num_matched: int = 10,
         images: str | Path | None = None, num_submaps: int = 5, method: str = "semantic") -> dict[str, list[str]]:
    """Write an hloc pairs file ``query db`` for every query of an hloc query list with intrinsics.

    Args:
        map_dir: map directory with submaps and a trained retrieval model.
        queries: hloc query list with intrinsics (``name MODEL W H params...``).
        output: pairs file to write.
        num_matched: mapping images per query.
        images: folder the query names are relative to (default: the map's source image folder).
        num_submaps: retrieved submaps per query whose nearest views are paired.
        method: "semantic" (default) or "global" (the baseline).
    Returns:
        {query name: [mapping image names]}.
    """
    retriever = SemanticRetriever.load(map_dir)
    image_dir = Path(images) if images is not None else retriever.views.image_dir
    pairs: dict[str, list[str]] = {}
    fallbacks, failed = 0, []
    for name, camera in parse_image_list(queries, with_intrinsics=True):
        try:
            image = read_image(image_dir / name)
        except InputError as e:  # one bad query must not cost the others their pairs
            logger.error(f"{e}: query skipped")
            failed.append(name)
            continue
        retrieval = retriever.retrieve(image, camera, k=num_submaps, method=method)
        fallbacks += retrieval.reason is not None
        pairs[name] = pairs_for_query(retrieval, retriever.submaps, retriever.views.views, num_matched)
    write_pairs(output, [(q, db) for q, names in pairs.items() for db in names])
    logger.info(f"Wrote {sum(map(len, pairs.values()))} pairs for {len(pairs)} queries to {output}"
                + (f" ({fallbacks} queries ranked by global features, see the warnings)" if fallbacks else "")
                + (f"; {len(failed)} unreadable queries skipped" if failed else ""))
    return pairs


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", dest="map_dir", type=Path, required=True, help="map directory (MAP_DIR)")
    parser.add_argument("--queries", type=Path, required=True, help="hloc query list with intrinsics")
    parser.add_argument("--output", type=Path, required=True, help="pairs file to write")
    parser.add_argument("--num_matched", type=int, default=10)
    parser.add_argument("--images", type=Path, default=None, help="query image folder (default: the map's)")
    parser.add_argument("--num_submaps", type=int, default=5, help="retrieved submaps per query")
    parser.add_argument("--method", choices=("semantic", "global"), default="semantic")


def run_from_args(args: argparse.Namespace) -> dict[str, list[str]]:
    return main(args.map_dir, args.queries, args.output, args.num_matched, args.images, args.num_submaps, args.method)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run_from_args(parser.parse_args())
