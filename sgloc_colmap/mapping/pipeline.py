"""``sgloc map``: build a semantic 3DGS map (splats + Gaussian Grouping identities) from a COLMAP project.

    sgloc map --colmap SPARSE_DIR --images IMAGE_DIR --out MAP_DIR [--preset cpu|cpu-fast|cpu-full|gpu]
              [--max-side PX] [--iterations N] [--every N | --image-list FILE] [--seed S] [--resume] [--overwrite]

Every image selected trains; with ``--set holdout_every=N`` every N-th (in name order, starting with the first)
is held out instead and evaluated at the end.
Bad input (empty model, missing or unreadable images, unsupported cameras, a MAP_DIR that holds another map)
is reported before any training.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import resource
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from .. import __version__, logger
from ..errors import InputError
from ..io import check_writable, exclusive, load_reconstruction, registered_images
from ..segmentation import Segmenter, make_segmenter
from ..threads import limit_threads
from .config import LEARNING_RATES, PRESETS, make_conf
from .dataset import check_project, load_views, resolve_depth_maps, select_images
from .splat_map import CLASSIFIER, FORMAT_VERSION, INSTANCES, MAP_JSON, REFERENCE, SPLATS, reference_model, write_map
from .trainer import CHECKPOINT, Trainer

# "submaps" and "retrieval" are built from the splats by later stages: replacing a map removes them too.
MAP_ENTRIES = (SPLATS, INSTANCES, CLASSIFIER, MAP_JSON, REFERENCE, "masks", "checkpoints", "submaps", "retrieval")
MAP_LOCK = ".lock"


def lock_map_dir(out: Path) -> contextlib.AbstractContextManager[None]:
    """The OS lock on ``MAP_DIR/.lock`` that a build holds from its checks to its last file (re-entrant in a
    process: ``sgloc map`` holds it around its stages, which take it too). A second build of the folder is refused;
    a killed one's lock goes with its process, so ``--resume`` finds it free.

    Raises:
        InputError: another process is building this map.
    """
    return exclusive(out / MAP_LOCK, "another `sgloc map` (pid {pid}) is building this map; wait for it to finish",
                     out)


def default_preset() -> str:
    return "gpu" if torch.cuda.is_available() else "cpu"


def check_map_dir(out: Path, resume: bool, overwrite: bool) -> None:
    """Refuse to mix two maps in one directory.

    Raises:
        InputError: --resume with --overwrite, a directory holding a map without either, --resume without a
        checkpoint, or ``out`` being a file.
    """
    if resume and overwrite:
        raise InputError("give --resume or --overwrite, not both")
    if out.exists() and not out.is_dir():
        raise InputError("the map output path is a file, not a directory", out)
    holds_map = any((out / entry).exists() for entry in MAP_ENTRIES)
    if resume and not (out / CHECKPOINT).is_file():
        raise InputError(f"nothing to resume: no {CHECKPOINT}", out)
    if holds_map and not (resume or overwrite):
        raise InputError("the directory already holds a map: pass --resume to continue it or --overwrite to "
                         "replace it", out)
    check_writable(out / MAP_JSON, "map directory")  # found now, not when the trained map is written


def load_segmenter(conf: str | dict | None) -> Segmenter:
    """The instance segmenter, built before training so that a bad conf or a missing checkpoint stops early."""
    try:
        return make_segmenter(conf)
    except ValueError as e:  # InputError is a ValueError too and keeps its own message
        raise e if isinstance(e, InputError) else InputError(f"segmenter: {e}")


def main(
    colmap: str | Path,
    images: str | Path,
    out: str | Path,
    preset: str | dict | None = None,
    max_side: int | None = None,
    iterations: int | None = None,
    every: int | None = None,
    image_list: str | Path | None = None,
    seed: int | None = None,
    resume: bool = False,
    overwrite: bool = False,
    **overrides: Any,
) -> dict[str, Any]:
    """Build a map; the Python equivalent of ``sgloc map``.

    Args:
        colmap: COLMAP model folder (binary or text); images: the image folder its names are relative to.
        out: map directory.
        preset: a name of ``PRESETS`` ("cpu", "cpu-fast", "cpu-full", "gpu"; default: "gpu" with CUDA, else
            "cpu") or a dict of :class:`MappingConf` fields; ``max_side``, ``iterations``, ``seed`` and
            ``overrides`` (any MappingConf field) replace the preset's values.
        every / image_list: map from every n-th registered image, or from those named in an image list file.
        resume: continue from ``out/checkpoints/last.pt``; overwrite: replace the map in ``out``.

    Returns:
        The contents of ``map.json``.
    Raises:
        InputError: bad input, or another build of ``out`` running, before any training; OutputError: a checkpoint
        or a map file could not be written (named; the previous checkpoint stays).
    """
    start = time.perf_counter()
    colmap, images, out = Path(colmap), Path(images), Path(out)
    preset = default_preset() if preset is None else preset
    conf = make_conf(preset, max_side=max_side, iterations=iterations, seed=seed, **overrides)
    reconstruction = load_reconstruction(colmap)
    selected = select_images(reconstruction, every, image_list)
    check_project(reconstruction, images, selected, colmap)
    with contextlib.ExitStack() as held:
        if out.is_dir():  # a build running there is said before anything else about the folder
            held.enter_context(lock_map_dir(out))
        check_map_dir(out, resume, overwrite)
        held.enter_context(lock_map_dir(out))
        segmenter = load_segmenter(conf.segmenter) if conf.identity else None
        depth_dir = resolve_depth_maps(conf.depth_maps, colmap, images)
        views = load_views(reconstruction, images, selected, conf.max_side, conf.holdout_every, depth_dir)
        configuration = dataclasses.asdict(conf)
        fingerprint = {"configuration": configuration, "images": [v.name for v in views],
                       "colmap": str(colmap.resolve()), "num_points3D": reconstruction.num_points3D(),
                       "depth_maps": None if depth_dir is None else str(depth_dir.resolve())}
        if overwrite:
            for entry in MAP_ENTRIES:
                path = out / entry
                shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
        out.mkdir(parents=True, exist_ok=True)
        with limit_threads(conf.num_threads):
            trainer = Trainer(conf, views, reconstruction, out, fingerprint, segmenter)
            if resume:
                trainer.load_checkpoint()
            logger.info(f"Mapping {len(trainer.train_views)} views from {len(trainer.model)} Gaussians, "
                        f"{trainer.conf.iterations} iterations on {trainer.device}")
            trainer.train()
        evaluation = trainer.evaluate()
        ids, confidence, lut, table = trainer.instances()
        info = {
            "created_by": f"sgloc_colmap {__version__}",
            "source": {"colmap": str(colmap.resolve()), "images": str(images.resolve()),
                       "num_registered": len(registered_images(reconstruction)),
                       "num_points3D": reconstruction.num_points3D(),
                       "depth_maps": fingerprint["depth_maps"],
                       "num_depth_maps": sum(v.depth is not None for v in views)},
            "preset": preset if isinstance(preset, str) else preset.get("preset", "custom") if isinstance(preset, dict)
            else "custom",
            "configuration": configuration,
            "rendering": {"rasterize_mode": trainer.rasterize_mode},
            "images": {"train": [v.name for v in trainer.train_views],
                       "heldout": [v.name for v in trainer.heldout_views],
                       "width": views[0].width, "height": views[0].height},
            "training": {
                "iterations": trainer.iteration,
                "learning_rates": {name: getattr(trainer.conf, name) for name in LEARNING_RATES},
                "train_seconds": round(trainer.elapsed, 2),
                "seconds_per_iteration": round(trainer.elapsed / max(trainer.iteration, 1), 4),
                "wall_seconds_this_session": round(time.perf_counter() - start, 2),
                "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
                "profile_seconds_per_iteration": trainer.profile.per_iteration(),
                "num_gaussians": len(trainer.model), "final_loss": trainer.running["loss"],
                "train_psnr": trainer.running["psnr"], "densification": trainer.densify_totals,
                "device": str(trainer.device),
            },
            "evaluation": {"heldout_psnr": evaluation["psnr"], "heldout_ssim": evaluation["ssim"],
                           "heldout_depth_error": evaluation["depth_error"],
                           "heldout_dense_depth_error": evaluation["dense_depth_error"],
                           "num_heldout": evaluation["num_views"], "per_view": evaluation["per_view"]},
            "instances": {"count": len(table), "num_classes": len(lut),
                          "gaussians_with_instance": int((ids > 0).sum())},
        }
        params = dict(trainer.model.params)
        if trainer.model.filter_3d is not None:
            params["filter_3d"] = trainer.model.filter_3d
        write_map(out, params, ids, confidence, trainer.classifier, lut, table, reference_model(views), info)
        psnr_text = "n/a" if evaluation["psnr"] is None else f"{evaluation['psnr']:.2f} dB"
        logger.info(f"Wrote {out}: {len(trainer.model)} Gaussians, {len(table)} instances, held-out PSNR {psnr_text}, "
                    f"{info['training']['wall_seconds_this_session']:.0f} s")
        return {"format_version": FORMAT_VERSION, **info}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--colmap", type=Path, required=True, help="COLMAP model folder (SPARSE_DIR)")
    parser.add_argument("--images", type=Path, required=True, help="image folder (IMAGE_DIR)")
    parser.add_argument("--out", type=Path, required=True, help="map directory (MAP_DIR)")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="configuration preset (default: gpu with CUDA, else cpu)")
    parser.add_argument("--max-side", type=int, default=None, help="longer image side for training, pixels")
    parser.add_argument("--iterations", type=int, default=None,
                        help="training iterations (cpu and cpu-fast size a run by its views: the most)")
    subset = parser.add_mutually_exclusive_group()
    subset.add_argument("--every", type=int, default=None, help="map from every n-th registered image")
    subset.add_argument("--image-list", type=Path, default=None, help="map from the images named in this file")
    parser.add_argument("--seed", type=int, default=None)
    parser.add_argument("--resume", action="store_true", help="continue from MAP_DIR/checkpoints/last.pt")
    parser.add_argument("--overwrite", action="store_true", help="replace the map in MAP_DIR")


def run_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return main(args.colmap, args.images, args.out, args.preset, args.max_side, args.iterations, args.every,
                args.image_list, args.seed, args.resume, args.overwrite)


if __name__ == "__main__":
    from ..tool import tool_main

    tool_main(__doc__, add_arguments, run_from_args)
