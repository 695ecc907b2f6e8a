"""``sgloc map``: the whole map of a COLMAP project, splats first, then submaps, then the retrieval model, then what
the localizer matches with: the submaps' renders (:mod:`sgloc_colmap.localization.views`) and the mapping photos'
features.

    sgloc map --colmap SPARSE_DIR --images IMAGE_DIR --out MAP_DIR [--preset cpu|cpu-fast|cpu-full|gpu]
              [--max-side PX] [--iterations N] [--every N | --image-list FILE] [--seed S] [--resume] [--overwrite]
              [--submap-interval M] [--submap-side M] [--no-retrieval | --train-retrieval]

Each stage is its own module (``mapping``, ``submaps``, ``retrieval``) with its own ``main``; this one chains them
in the order the data flows. With ``--resume``, stages whose output is already complete are skipped, so an
interrupted run continues where it stopped, and a stage whose files are damaged (they do not match the digests in
``map.json``) is made again. One build at a time writes a map directory (``MAP_DIR/.lock``). It ends with the seconds
of each stage.

A map of at most the localizer's default ``every_submap_limit`` submaps (three times its ``topk``) trains no retrieval
model: the localizer makes every submap a candidate there, ranked by the PSNR filter from the renders this command
makes (``--train-retrieval`` trains one anyway, for a localizer that ranks by retrieval or for ``sgloc pairs``).
The identities are what that model learns from: a build that trains none trains splats without them (``--set
identity=true`` keeps them), its submap count planned from the selected images' poses before training.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import logger, mapping
from .conf import add_conf_arguments, conf_from_args
from .errors import InputError
from .io import load_reconstruction, matrix_from_rigid
from .localization import PHOTOS_PRESET, Localizer, LocalizerConf
from .localization import make_conf as make_localizer_conf
from .mapping.config import PRESETS
from .mapping.dataset import select_images
from .mapping.pipeline import default_preset, lock_map_dir
from .mapping.splat_map import MAP_JSON, REBUILD, map_problem, read_map_info
from .retrieval import make_retrieval_conf, train_retrieval
from .retrieval.storage import INFO as RETRIEVAL_INFO
from .retrieval.storage import RETRIEVAL_DIR
from .submaps import SubmapConf, build_submaps, load_submaps, make_submap_conf, sample_submap_views
from .submaps.storage import SUBMAPS_DIR, SUBMAPS_JSON


def trains_identities(colmap: str | Path, every: int | None, image_list: str | Path | None,
                      preset: str | dict | None, submap_conf: SubmapConf, train_retrieval_model: bool | None,
                      limit: int, mapping_overrides: dict[str, Any]) -> bool:
    """Whether the splats train identities: as set (``identity`` in the overrides or a preset dict), else where the
    build trains a retrieval model, the only stage that reads them (the localizer takes every submap of a map of at
    most ``limit`` submaps; their count follows from the selected images' poses before any training).

    Raises:
        InputError: an unreadable model, a bad image selection, or cameras all at one place.
    """
    for given in (mapping_overrides, preset if isinstance(preset, dict) else {}):
        if "identity" in given:
            return bool(given["identity"])
    if train_retrieval_model is not None:
        return train_retrieval_model
    selected = select_images(load_reconstruction(colmap), every, image_list)
    chosen, _ = sample_submap_views(np.array([matrix_from_rigid(im.cam_from_world()) for im in selected]),
                                    submap_conf, Path(colmap))
    if len(chosen) > limit:
        return True
    logger.info(f"{len(chosen)} submaps planned, at most the localizer's every_submap_limit ({limit}): no retrieval "
                "model, so the splats train no identities (--train-retrieval or --set identity=true trains them)")
    return False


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
    submaps: dict[str, Any] | None = None,
    retrieval: dict[str, Any] | None = None,
    train_retrieval_model: bool | None = None,
    **mapping_overrides: Any,
) -> dict[str, Any]:
    """Build splats (:func:`sgloc_colmap.mapping.main`), submaps, the semantic retrieval model, the submaps'
    renders and the mapping photos' features (:meth:`sgloc_colmap.localization.Localizer.precompute_views`,
    ``precompute_photo_features``) into ``out``.

    Args:
        colmap ... overwrite: as :func:`sgloc_colmap.mapping.main` (``mapping_overrides`` too).
        submaps: :class:`sgloc_colmap.submaps.SubmapConf` fields; retrieval: ``RetrievalConf`` fields.
        train_retrieval_model: False stops after the submaps (retrieval then ranks by global features); None
            trains the model where the map has more submaps than the localizer's default ``every_submap_limit``;
            True always.
    Returns:
        {"map": map.json contents, "num_submaps": int, "retrieval": retrieval.json contents or None,
        "views", "photo_features": the records of what was precomputed for the localizer, "seconds": {stage: s},
        this call's seconds of each stage (0 for a stage kept from before)}.
    Raises:
        InputError: bad input (configurations are checked before any stage runs).
    """
    out = Path(out)
    # Validate the downstream configurations first: a typo must not cost a mapping run.
    submap_conf, retrieval_conf = make_submap_conf(submaps), make_retrieval_conf(retrieval)
    with contextlib.ExitStack() as held:
        if out.is_dir():  # a build running there is said before anything else (the mapping stage takes it too)
            held.enter_context(lock_map_dir(out))
        # --resume keeps each finished stage whose files are intact; a damaged one is made again, and the stages
        # after it (made from it) too
        damaged = resume and (out / MAP_JSON).is_file() and map_problem(out)
        if damaged:
            logger.warning(f"{damaged.removesuffix(f': {REBUILD}')}: writing the map again from its checkpoint")
        mapped = resume and (out / MAP_JSON).is_file() and not damaged
        seconds, clock = {}, time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            seconds[stage], clock = round(time.perf_counter() - clock, 2), time.perf_counter()

        limit = LocalizerConf().every_submap_limit
        if mapped:
            logger.info(f"{out / MAP_JSON} exists: mapping done, resuming after it")
            info = read_map_info(out)
        else:
            if not trains_identities(colmap, every, image_list, preset, submap_conf, train_retrieval_model, limit,
                                     mapping_overrides):
                mapping_overrides = {**mapping_overrides, "identity": False}
            info = mapping.main(colmap, images, out, preset, max_side, iterations, every, image_list, seed, resume,
                                overwrite, **mapping_overrides)
        lap("splats")
        held.enter_context(lock_map_dir(out))
        # Later stages are kept only on splats this call did not (re)build: new splats need new submaps and model.
        keep_submaps = mapped and intact(out, SUBMAPS_DIR, SUBMAPS_JSON)
        num_submaps = len(load_submaps(out) if keep_submaps else build_submaps(out, submap_conf))
        lap("submaps")
        retrieval_info = None
        if train_retrieval_model is None and num_submaps <= limit:
            logger.info(f"{num_submaps} submaps, at most the localizer's every_submap_limit ({limit}): every one is "
                        "a candidate, no retrieval model to train (--train-retrieval trains one)")
        elif train_retrieval_model is not False:
            if keep_submaps and intact(out, RETRIEVAL_DIR, RETRIEVAL_INFO):
                logger.info("the retrieval model exists: nothing left to do")
            else:
                retrieval_info = train_retrieval(out, retrieval_conf, images)
        lap("retrieval model")
        # what the localizer would otherwise make at its first queries: the submaps' renders for the mapping
        # cameras, at the default preset's working resolution and at pnp+photos' (the mode to use), the mapping
        # photos' features (those already on disk are kept)
        localizer = Localizer(out)
        views = localizer.precompute_views(max_sides=[make_localizer_conf(PHOTOS_PRESET).max_side])
        lap("submap renders")
        photo_features = localizer.precompute_photo_features()
        lap("photo finish reference")
    logger.info("sgloc map, seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
                + f"; total {sum(seconds.values()):.0f}")
    return {"map": info, "num_submaps": num_submaps, "retrieval": retrieval_info, "views": views,
            "photo_features": photo_features, "seconds": seconds}


def intact(out: Path, stage: str, last: str) -> bool:
    """Whether a later stage (``submaps``, ``retrieval``) is complete (its ``last`` file written) and its files
    match the map's manifest; a damaged stage is said and made again."""
    if not (out / stage / last).is_file():
        return False
    names = [name for name in read_map_info(out).get("files", {}) if name.startswith(f"{stage}/")]
    problem = map_problem(out, names)
    if problem:
        logger.warning(f"{problem.removesuffix(f': {REBUILD}')}: making the {stage} again")
    return problem is None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    mapping.add_arguments(parser)
    add_conf_arguments(parser, PRESETS)
    parser.epilog = ("--set takes MappingConf fields (--set iterations=500), and submaps.FIELD / retrieval.FIELD for "
                     "SubmapConf / RetrievalConf (--set retrieval.epochs=200); `sgloc config show map` lists them.")
    parser.add_argument("--submap-interval", type=float, default=None,
                        help="metres between sampled submap poses (default: camera extent / 8)")
    parser.add_argument("--submap-side", type=float, default=None,
                        help="submap region cube side in metres (default: 3 x interval)")
    training = parser.add_mutually_exclusive_group()
    training.add_argument("--no-retrieval", action="store_true",
                          help="stop after the submaps (no semantic retrieval model: retrieval ranks by global "
                          "features)")
    training.add_argument("--train-retrieval", action="store_true",
                          help="train the retrieval model (and the identities it learns from) also on a map of at "
                          "most the localizer's default every_submap_limit submaps (where the localizer takes every "
                          "submap)")


def run_from_args(args: argparse.Namespace) -> dict[str, Any]:
    conf = conf_from_args(args, PRESETS)
    if args.preset and conf.get("preset", args.preset) != args.preset:
        raise InputError(f"--preset {args.preset} and --conf {conf['preset']} name different presets")
    conf.setdefault("preset", args.preset or default_preset())
    submaps = {**conf.pop("submaps", {}), **{k: v for k, v in (("interval", args.submap_interval),
                                                                ("side", args.submap_side)) if v is not None}}
    retrieval = conf.pop("retrieval", None)
    return main(args.colmap, args.images, args.out, conf, args.max_side, args.iterations, args.every,
                args.image_list, args.seed, args.resume, args.overwrite, submaps=submaps, retrieval=retrieval,
                train_retrieval_model=False if args.no_retrieval else True if args.train_retrieval else None)


if __name__ == "__main__":
    from .tool import tool_main

    tool_main(__doc__, add_arguments, run_from_args)
