"""Any COLMAP project (model + images) -> map -> localize queries -> evaluate where ground truth exists.

Queries are either held out of the project (``--holdout-every N [--holdout-offset K]``: every N-th registered
image in name order, or ``--query-list FILE``: the images it names), or a folder of new images
(``--query-images DIR``, intrinsics from the model's camera when its size matches, else from EXIF). Held-out
images are removed from the model and the rest re-triangulated with their poses fixed (known-pose triangulation
with ``--features``), so no query observation shapes the map; they are evaluated against the original model. A
folder of new images is evaluated only with ``--gt MODEL``.

    python -m recipes.colmap_project --model SPARSE --images DIR --outputs OUT --holdout-every 2 --holdout-offset 1

Outputs (each step is skipped when its output exists): ``sfm/`` (mapping model), ``queries_with_intrinsics.txt``,
``list_test.txt``, ``map/``, ``results_<refine>.txt`` (+ ``_logs.pkl``, ``.json`` metrics).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pycolmap

from sgloc_colmap import logger
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import (
    load_reconstruction,
    parse_image_list,
    read_image,
    registered_images,
    write_image_list,
)

from . import steps

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".JPG", ".JPEG", ".PNG")


@dataclass
class Project:
    """Paths of a prepared localization split.

    Attributes:
        mapping_model: COLMAP model the map is built from (with 3D points).
        queries: hloc query list with intrinsics; list_test: their names.
        query_images: folder the query names are relative to.
        gt: model with the queries' true poses, or None.
    """

    mapping_model: Path
    queries: Path
    list_test: Path
    query_images: Path
    gt: Path | None


def holdout_names(model: pycolmap.Reconstruction, every: int, offset: int = 0) -> list[str]:
    """Every ``every``-th registered image name in name order, starting at index ``offset``."""
    if every < 2 or not 0 <= offset < every:
        raise InputError(f"--holdout-every must be >= 2 and 0 <= --holdout-offset < it, got {every} and {offset}")
    names = sorted(im.name for im in registered_images(model))
    return names[offset::every]


def posed_subset(model: pycolmap.Reconstruction, names: set[str]) -> pycolmap.Reconstruction:
    """A new model with the named images only: their cameras and poses, no 3D points (one trivial rig each camera)."""
    subset = pycolmap.Reconstruction()
    for image in sorted(registered_images(model), key=lambda im: im.image_id):
        if image.name not in names:
            continue
        if image.camera_id not in subset.cameras:
            camera = pycolmap.Camera(model=image.camera.model, width=image.camera.width, height=image.camera.height,
                                     params=image.camera.params, camera_id=image.camera_id)
            subset.add_camera_with_trivial_rig(camera)
        subset.add_image_with_trivial_frame(
            pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image.image_id),
            image.cam_from_world())
    return subset


def query_camera(path: Path, model: pycolmap.Reconstruction) -> pycolmap.Camera:
    """The model's camera when it has one of the image's size (the first such), else one guessed from EXIF."""
    image = read_image(path)
    for camera in model.cameras.values():
        if (camera.width, camera.height) == (image.shape[1], image.shape[0]):
            return camera
    return pycolmap.infer_camera_from_image(path)


def split_project(model_dir: Path, image_dir: Path, out_dir: Path, query_names: list[str],
                  features: str = "disk+lightglue", max_side: int | None = None, num_neighbors: int = 10,
                  mapping_names: list[str] | None = None) -> Project:
    """Hold ``query_names`` out of the project: query list + test list, and the mapping images (default: all the
    others) re-triangulated with known poses in ``out_dir/sfm/``."""
    model = load_reconstruction(model_dir)
    by_name = {im.name: im for im in registered_images(model)}
    missing = [n for n in query_names if n not in by_name]
    if missing:
        raise InputError(f"{len(missing)} query images are not registered in the model, e.g. '{missing[0]}'",
                         model_dir)
    if not query_names:
        raise InputError("no query image to hold out", model_dir)
    queries, list_test = out_dir / "queries_with_intrinsics.txt", out_dir / "list_test.txt"
    if not queries.is_file():
        write_image_list(queries, [(n, by_name[n].camera) for n in query_names])
        write_image_list(list_test, query_names)
    mapping_model = out_dir / "sfm"
    if not steps.has_model(mapping_model):
        posed = out_dir / "sfm_posed"
        posed.mkdir(parents=True, exist_ok=True)
        mapping = set(by_name if mapping_names is None else mapping_names) - set(query_names)
        posed_subset(model, mapping).write_text(posed)
        steps.triangulate(posed, image_dir, mapping_model, conf=features, max_side=max_side,
                          num_neighbors=num_neighbors)
    return Project(mapping_model, queries, list_test, image_dir, model_dir)


def folder_project(model_dir: Path, query_dir: Path, out_dir: Path, gt: Path | None) -> Project:
    """Queries from a folder of images, mapped from the whole project (which needs 3D points then)."""
    model = load_reconstruction(model_dir)
    if model.num_points3D() == 0:
        raise InputError("the model has no 3D points: triangulate it first (sgloc convert triangulate)", model_dir)
    names = sorted(str(p.relative_to(query_dir)) for p in query_dir.rglob("*") if p.suffix in IMAGE_SUFFIXES)
    if not names:
        raise InputError("no .jpg / .png image found", query_dir)
    queries, list_test = out_dir / "queries_with_intrinsics.txt", out_dir / "list_test.txt"
    if not queries.is_file():
        write_image_list(queries, [(n, query_camera(query_dir / n, model)) for n in names])
        write_image_list(list_test, names)
    return Project(model_dir, queries, list_test, query_dir, gt)


def main(model: Path, images: Path, outputs: Path, holdout_every: int | None = None, holdout_offset: int = 0,
         query_list: Path | None = None, query_images: Path | None = None, gt: Path | None = None,
         preset: str = "cpu", iterations: int | None = None, max_side: int | None = None, refine: str = "pnp",
         topk: int | None = None, features: str = "disk+lightglue", triangulation_max_side: int | None = None
         ) -> dict[str, Any] | None:
    """Run the recipe; returns the metrics (None without ground truth)."""
    model, images, outputs = Path(model), Path(images), Path(outputs)
    if sum(x is not None for x in (holdout_every, query_list, query_images)) != 1:
        raise InputError("give exactly one of --holdout-every, --query-list, --query-images")
    if query_images is not None:
        project = folder_project(model, Path(query_images), outputs, gt)
    else:
        names = (holdout_names(load_reconstruction(model), holdout_every, holdout_offset) if holdout_every
                 else parse_image_list(query_list))
        project = split_project(model, images, outputs, names, features, triangulation_max_side)
    map_dir = steps.build_map(project.mapping_model, images, outputs / "map", preset, iterations, max_side)
    results = steps.localize(map_dir, project.queries, project.query_images, outputs / f"results_{refine}.txt",
                             refine, topk)
    if project.gt is None:
        logger.info(f"No ground truth: poses in {results}")
        return None
    metrics = steps.evaluate(project.gt, results, project.list_test)
    steps.print_summary([steps.summary_row(outputs.name, metrics)])
    return metrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True, help="COLMAP model folder (poses; points optional "
                        "when queries are held out)")
    parser.add_argument("--images", type=Path, required=True, help="the model's image folder")
    queries = parser.add_mutually_exclusive_group(required=True)
    queries.add_argument("--holdout-every", type=int, help="hold out every N-th registered image (name order)")
    queries.add_argument("--query-list", type=Path, help="hold out the model images named in this file")
    queries.add_argument("--query-images", type=Path, help="folder of new query images")
    parser.add_argument("--holdout-offset", type=int, default=0, help="first held-out index (with --holdout-every)")
    parser.add_argument("--gt", type=Path, help="ground-truth model of --query-images")
    parser.add_argument("--features", default="disk+lightglue", help="feature preset of the re-triangulation")
    parser.add_argument("--triangulation-max-side", type=int, help="image size for the re-triangulation's features")
    steps.add_pipeline_arguments(parser)


def run_from_args(args: argparse.Namespace) -> dict[str, Any] | None:
    return main(args.model, args.images, args.outputs, args.holdout_every, args.holdout_offset, args.query_list,
                args.query_images, args.gt, args.preset, args.iterations, args.max_side, args.refine, args.topk,
                args.features, args.triangulation_max_side)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run_from_args(parser.parse_args())
