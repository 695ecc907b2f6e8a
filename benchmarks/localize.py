"""Localization benchmark: sgloc (refine pnp, pnp+photos, and none for reference) side by side with real hloc
(``--hloc``) and an hloc-style structure-based baseline built from sgloc's matcher (benchmarks/hloc_baseline.py),
in one run. Prints a markdown table: median cm / deg, recall (1 cm, 1 deg) and (5 cm, 5 deg), seconds per query
per stage, and seconds to build the reference (map: splat training, retrieval model, submap renders, the photo
finish's triangulation and features; hloc: features, matching, triangulation; the known-pose triangulation that
seeds the map is not counted: docs/benchmarks.md times it).

Datasets (``--datasets``; everything is cached under ``--work-dir`` and reused by the next run):
- ``demo``: the generated room (data_tools.synthetic_scene, 7-Scenes layout) converted with depth-backprojected
  points, mapped from every 3rd training frame; queries: evenly spaced test frames.
- ``7scenes``: ../shared/datasets/7scenes_redkitchen/sfm_pgt (SfM pseudo ground truth): map from frames 0-395,
  query frames 400-495; with ``--depth-maps`` the mapping frames' Kinect depth, moved into their colour cameras
  (data_tools.seven_scenes.write_model_depth_maps), supervises the map's depth too.
- ``castle`` / ``herzjesu``: ../shared/datasets/castle_p19 and herzjesu_p8: map from the even images, query the
  odd ones; ground truth in gt/.
Real datasets: the query images are taken out and the rest re-triangulated with known poses
(recipes.colmap_project.split_project; ``--source-features``, default DISK+LightGlue), so no query observation
shapes the map; that model seeds the map and is the baseline's 3D structure (the baseline matches with its
features). The demo's baseline model is the known-pose triangulation of the map's own images.

Baseline: the query is matched to the mapping images paired with it (``--baseline-pairs``: ``retrieval``, the
nearest mapping views of the semantic retrieval's top submaps, hloc's pairs_from_retrieval with our retriever,
10 per query; ``all``: every mapping image; ``auto``: all when the map has at most 20 images), 2D-3D through the
triangulated tracks, pycolmap LO-RANSAC PnP (seeded, as sgloc's, so that the table reproduces; hloc leaves it
random). Its retrieval stage is timed separately.

Real hloc (``--hloc [PATH]``: an installed hloc, or the checkout at PATH, default ../shared/third_party/hloc;
recipes/hloc_reference.py): SIFT + NN-ratio features of the mapping images, pairs among them (exhaustive up to 40
images, else hloc's pairs_from_poses, 20 each), hloc's known-pose triangulation of their poses; queries matched
with every mapping image (``hloc (exhaustive)``) and with the semantic pairs (``hloc (semantic 10)``), hloc's
localize_sfm. Then sgloc's localize_sfm called as hloc's is on the exhaustive files: without a map (``sgloc no map,
hloc's files``: hloc's result) and with the map (``sgloc pnp, hloc's files``, ``sgloc pnp+photos, hloc's files``).
hloc's RANSAC is seeded here too (``config``), so its rows reproduce.

Each mode runs its localizer preset as shipped (``pnp+photos``: the render rounds of pnp, then the photo finish,
sgloc_colmap.localization.photos, with the 3 mapping photos nearest to the refined pose and the 10 nearest to the
coarse candidates, ``photo_retrieved``, its 3D points those of the map's own dense-SIFT triangulation of its source
poses, made by ``sgloc map`` and counted in the build seconds).

After the table: each row's median translation error with its 90 % bootstrap interval over the queries, and its
ratio to ``hloc (exhaustive)``'s median with a paired interval (the same resampled queries for both), which says
whether a median of so few queries decides a comparison; then where a query's time goes.

``--threads auto`` sizes the localizer's thread pools to the cores other processes leave free, query by query;
``--busy`` runs the sgloc rows a second time with a CPU-bound loop busy on one core (rows marked ``busy``).

``--suite`` runs the localization suite instead (benchmarks/suite.py, docs/suite.md): every shared scene with all
the queries its data allows, ``--builds`` maps per split, the hloc anchors, one score per mode across scenes.

    python -m benchmarks.localize --suite [--quick] [--scenes redkitchen castle herzjesu] [--builds N]
        [--modes ...] [--anchors hloc-sift hloc-sift-dense hloc-disk] [--cached-only] [--work-dir DIR]

    python -m benchmarks.localize [--datasets demo 7scenes castle herzjesu] [--quick] [--work-dir DIR]
        [--iterations N] [--max-queries N] [--modes pnp pnp+photos pnp+photos-disk none ...] [--hloc [PATH]]
        [--no-baseline] [--threads auto|N] [--busy] [--depth-maps] [--source-features PRESET] [--set FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import hloc_baseline
from recipes import colmap_project, hloc_reference, steps
from sgloc_colmap import logger
from sgloc_colmap.conf import merge, parse_assignments
from sgloc_colmap.features import confs as feature_confs
from sgloc_colmap.io import load_reconstruction, parse_image_list, read_logs
from sgloc_colmap.localization import PRESETS, make_conf

ROOT = Path(__file__).resolve().parents[1]

DATASETS_DIR = ROOT.parent / "shared" / "datasets"
FEATURES = "disk+lightglue"
RANSAC_SEED = 0  # the baseline's, as sgloc's PnP: a table that reproduces (benchmarks/photo_spread.py: over seeds)


@dataclass
class Prepared:
    """A dataset ready to localize: map, baseline model (and the feature preset it was triangulated with), queries
    (hloc list + names) and ground truth."""

    map_dir: Path
    baseline_model: Path
    images: Path
    queries: Path
    list_test: Path
    gt: Path
    features: str


def prepare_demo(work: Path, args: argparse.Namespace) -> Prepared:
    from data_tools import seven_scenes, synthetic_scene

    scene, converted = work / "scene", work / "converted"
    if not (converted / "conversion.json").is_file():
        synthetic_scene.main(scene, layout="7scenes", overwrite=True)
        seven_scenes.main(scene, converted)
    map_dir = steps.build_map(converted / "sfm", scene, work / "map", args.preset, args.iterations or 1000,
                              every=3, overrides=parse_assignments(args.assignments))
    info = load_reconstruction(map_dir / "reference")
    posed = work / "baseline_posed"
    if not steps.has_model(work / "baseline_sfm"):
        posed.mkdir(parents=True, exist_ok=True)
        names = {im.name for im in info.images.values()}
        colmap_project.posed_subset(load_reconstruction(converted / "sfm"), names).write_text(posed)
    baseline = steps.triangulate(posed, scene, work / "baseline_sfm", args.source_features,
                                 num_neighbors=args.num_neighbors)
    return Prepared(map_dir, baseline, scene, converted / "queries_with_intrinsics.txt",
                    converted / "list_test.txt", converted / "gt", args.source_features)


def prepare_project(work: Path, args: argparse.Namespace, model: Path, images: Path, query_names: list[str],
                    mapping_names: list[str], depth_scene: Path | None = None) -> Prepared:
    """Split the project, build its map; ``depth_scene``: a 7-Scenes scene whose depth frames give the mapping
    images depth maps (beside the mapping model, where ``sgloc map`` finds them)."""
    from data_tools import seven_scenes

    project = colmap_project.split_project(model, images, work, query_names, args.source_features,
                                           num_neighbors=args.num_neighbors, mapping_names=mapping_names)
    if depth_scene is not None and not (work / "map" / "map.json").is_file():
        seven_scenes.write_model_depth_maps(depth_scene, project.mapping_model, project.mapping_model.parent)
    map_dir = steps.build_map(project.mapping_model, images, work / "map", args.preset, args.iterations,
                              overrides=parse_assignments(args.assignments))
    return Prepared(map_dir, project.mapping_model, images, project.queries, project.list_test, model,
                    args.source_features)


def add_dataset_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments :func:`prepare` reads: how each dataset is split, triangulated and mapped."""
    parser.add_argument("--preset", default="cpu", help="mapping preset")
    parser.add_argument("--iterations", type=int, help="mapping iterations (default: the preset's; demo 1000)")
    parser.add_argument("--map-every", type=int, default=1, help="7scenes: map from every n-th of frames 0-395")
    parser.add_argument("--depth-maps", action="store_true", help="7scenes: map with the Kinect depth too")
    parser.add_argument("--set", dest="assignments", action="append", metavar="FIELD=VALUE", default=[],
                        help="override one MappingConf field of every map, e.g. --set antialiased=true (repeatable)")
    parser.add_argument("--num-neighbors", type=int, default=10, help="pairs per image in known-pose triangulation")
    parser.add_argument("--source-features", default=FEATURES, choices=tuple(feature_confs),
                        help="feature preset of the known-pose triangulation that seeds the map, and of the "
                             "baseline (a work dir caches one triangulation: use another --work-dir per preset)")


def prepare(name: str, work: Path, args: argparse.Namespace) -> Prepared:
    if name == "demo":
        return prepare_demo(work, args)
    model, images, queries, mapping = real_split(name)
    if name == "7scenes":
        return prepare_project(work, args, model, images, queries, mapping[::args.map_every],
                               model.parent if args.depth_maps else None)
    return prepare_project(work, args, model, images, queries, mapping)


def real_split(name: str) -> tuple[Path, Path, list[str], list[str]]:
    """(ground-truth model, image folder, query names, mapping names) of a real dataset's split: RedKitchen frames
    400-495 queried, 0-395 mapped; castle / herzjesu the odd images queried, the even ones mapped."""
    if name == "7scenes":
        model = DATASETS_DIR / "7scenes_redkitchen" / "sfm_pgt"
        names = sorted(im.name for im in load_reconstruction(model).images.values())
        frame = {n: int(n.split("frame-")[1][:6]) for n in names}
        return (model, model.parent, [n for n in names if 400 <= frame[n] <= 495],
                [n for n in names if frame[n] <= 395])
    folder = DATASETS_DIR / {"castle": "castle_p19", "herzjesu": "herzjesu_p8"}[name]
    names = sorted(im.name for im in load_reconstruction(folder / "gt").images.values())
    return folder / "gt", folder / "images", names[1::2], names[0::2]


def mean_stages(entries: dict[str, Any]) -> dict[str, float]:
    """Mean seconds per stage over the queries of a logs dict (hloc's ``{"loc": {name: {...}}}`` or flat)."""
    entries = entries.get("loc", entries)
    timings = [e["timings"] for e in entries.values() if isinstance(e, dict) and "timings" in e]
    return {k: float(np.mean([t.get(k, 0.0) for t in timings])) for k in (timings[0] if timings else {})}


def query_profile(logs: dict[str, Any]) -> dict[str, float]:
    """Mean seconds per query of every step the logs time: decoding, retrieval's steps, the filter, the
    refinement's steps summed over the refined candidates, the photo finish's steps, the total."""
    entries = [e for e in logs.get("loc", logs).values() if isinstance(e, dict) and "timings" in e]
    sums: dict[str, float] = {}

    def add(part: str, seconds: float) -> None:
        sums[part] = sums.get(part, 0.0) + seconds

    for entry in entries:
        timings = entry["timings"]
        add("decode", timings.get("load", 0.0))
        for step, seconds in ((entry.get("retrieval") or {}).get("timings") or {}).items():
            add(f"retrieval: {step}", seconds)
        add("filter", timings.get("filter", 0.0))
        for candidate in entry.get("candidates") or []:
            for step, seconds in (candidate.get("timings") or {}).items():
                if step not in ("total", "photos"):
                    add(f"refine: {step}", seconds)
            for step, seconds in ((candidate.get("photos") or {}).get("timings") or {}).items():
                add(f"photos: {step}", seconds)
        add("total", timings.get("total", 0.0))
    return {part: seconds / max(len(entries), 1) for part, seconds in sums.items()}


def print_profiles(rows: list[tuple[str, str, dict]]) -> None:
    """The per-step profile of each sgloc row (milliseconds per query), and the seconds its batch spent loading
    before the first query (rows computed in this run)."""
    for dataset, method, row in rows:
        profile = row.get("profile")
        if profile:
            steps_text = ", ".join(f"{part} {1000 * seconds:.0f}" for part, seconds in profile.items())
            loading = f"; loading {row['loading']:.1f} s, once" if "loading" in row else ""
            print(f"- {dataset}, {method} (ms / query{loading}): {steps_text}")


def run_sgloc(prepared: Prepared, mode: str, work: Path, queries: Path, list_test: Path, topk: int | None,
              threads: int | str | None = None, tag: str = "", overrides: dict[str, Any] | None = None) -> dict:
    """One sgloc row; ``threads``: the localizer's ``num_threads``; ``tag`` tells the results of a variant apart;
    ``overrides``: fields set on the mode's preset (nested dicts for the sections; the suite's variants)."""
    suffix = "".join(f"_{part}" for part in (f"threads-{threads}" if threads is not None else "", tag) if part)
    results = work / f"results_sgloc_{mode}_{queries.stem}{suffix}.txt"
    conf = merge({"preset": mode, **({} if threads is None else {"num_threads": threads})}, overrides or {})
    fresh = not results.is_file()  # a whole batch in this call (not a resumed or a skipped one)
    start = time.perf_counter()
    steps.localize(prepared.map_dir, queries, prepared.images, results, make_conf(mode).refine, topk, conf=conf)
    wall = time.perf_counter() - start
    metrics = steps.evaluate(prepared.gt, results, list_test)
    logs = read_logs(results)
    stages = mean_stages(logs)
    stages.setdefault("total", wall / max(metrics["num_images"], 1))
    row = {"metrics": metrics, "stages": stages, "profile": query_profile(logs)}
    if fresh:
        # what the batch spent outside its queries: loading the map and the retrieval model (the networks load
        # inside the first query)
        row["loading"] = wall - sum(e["timings"]["total"] for e in logs["loc"].values() if "timings" in e)
    return row


@contextlib.contextmanager
def busy_neighbour() -> Iterator[None]:
    """Another CPU-bound program on one core for the block (a pure Python loop: one thread, whatever the BLAS)."""
    process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        yield
    finally:
        process.kill()
        process.wait()


def baseline_pairs(prepared: Prepared, work: Path, queries: Path, choice: str) -> tuple[Path | None, float]:
    """(pairs file or None for all mapping images, retrieval seconds per query)."""
    num_mapping = load_reconstruction(prepared.baseline_model).num_reg_images()
    if choice == "all" or (choice == "auto" and num_mapping <= 20):
        return None, 0.0
    from sgloc_colmap import pairs_from_semantic_retrieval

    pairs = work / f"pairs_semantic10_{queries.stem}.txt"
    start = time.perf_counter()
    pairs_from_semantic_retrieval.main(prepared.map_dir, pairs, 10, queries=queries, images=prepared.images)
    return pairs, (time.perf_counter() - start) / len(parse_image_list(queries))


def run_baseline(prepared: Prepared, work: Path, queries: Path, list_test: Path, choice: str) -> dict:
    pairs, retrieval_s = baseline_pairs(prepared, work, queries, choice)
    results = work / f"results_baseline_{'all' if pairs is None else 'semantic10'}_{queries.stem}.txt"
    outputs = hloc_baseline.main(prepared.baseline_model, queries, results, prepared.images, pairs,
                                 conf=prepared.features, cache=work / "baseline_reference.pkl",
                                 random_seed=RANSAC_SEED)
    metrics = steps.evaluate(prepared.gt, results, list_test)
    stages = {k: float(np.mean([o["timings"][k] for o in outputs.values()])) for k in ("extract", "match", "pnp",
                                                                                         "total")}
    stages["retrieval"] = retrieval_s
    stages["total"] += retrieval_s
    return {"metrics": metrics, "stages": stages, "pairs": "all mapping images" if pairs is None else "semantic 10"}


def map_build_seconds(map_dir: Path) -> float:
    """Seconds that built a map: splat training, the retrieval model, the submaps' renders and the photos'
    features (map.json, retrieval.json, precomputed.json)."""
    import json

    info = json.loads((map_dir / "map.json").read_text())
    retrieval, views = map_dir / steps.RETRIEVAL_DONE, map_dir / steps.VIEWS_DONE
    seconds = info.get("training", {}).get("train_seconds", float("nan"))
    if retrieval.is_file():
        seconds += json.loads(retrieval.read_text()).get("training", {}).get("total_seconds", 0.0)
    for precomputed in (views, map_dir / steps.PHOTOS_DONE):
        if precomputed.is_file():
            seconds += json.loads(precomputed.read_text())["seconds"]
    return seconds


def run_hloc(prepared: Prepared, work: Path, queries: Path, list_test: Path, modes: list[str]) -> list[tuple]:
    """Real hloc (SIFT + NN-ratio, known-pose triangulation of the mapping images' poses) with exhaustive query
    pairs and with the semantic pairs; then sgloc's localize_sfm called as hloc's is, on hloc's exhaustive files,
    without a map and with it (each pnp mode). Every RANSAC seeded. Rows (method, row)."""
    from sgloc_colmap import localize_sfm

    model = load_reconstruction(prepared.baseline_model)
    mapping = sorted(im.name for im in model.images.values() if im.has_pose)
    reference = hloc_reference.build_reference(model, prepared.images, mapping, work / "hloc")
    names = [name for name, _ in parse_image_list(queries, with_intrinsics=True)]
    prepend = any("/" in n for n in names)
    exhaustive = hloc_reference.query_pairs(reference, queries, work / "hloc" / f"pairs-exhaustive_{queries.stem}.txt")
    semantic, retrieval_s = baseline_pairs(prepared, work, queries, "retrieval")
    rows, seeded = [], {"estimation": {"ransac": {"max_error": 12, "random_seed": RANSAC_SEED}}}

    def row(results: Path, seconds: dict[str, float], build: float) -> dict:
        stages = {k: v / len(names) for k, v in seconds.items()}
        stages["total"] = sum(stages.values())
        return {"metrics": steps.evaluate(prepared.gt, results, list_test), "stages": stages, "build": build}

    retrieval = {"retrieval": retrieval_s * len(names)}  # seconds in all, as the other stages
    for tag, pairs, extra in (("exhaustive", exhaustive, {}), ("semantic 10", semantic, retrieval)):
        results = work / "hloc" / f"results_hloc_{tag.replace(' ', '')}_{queries.stem}.txt"
        features, matches, seconds = hloc_reference.localize(reference, queries, pairs, results,
                                                             prepend_camera_name=prepend, config=seeded)
        rows.append((f"hloc ({tag})", row(results, {**extra, **seconds}, reference.build_seconds)))
        if tag != "exhaustive":
            continue
        for mode in ("no map", *(m for m in modes if m != "none")):
            results = work / f"results_sgloc_{mode.replace(' ', '')}_hloc_{queries.stem}.txt"
            with_map = {} if mode == "no map" else dict(map=prepared.map_dir, images=prepared.images, conf=mode)
            start = time.perf_counter()
            localize_sfm.main(reference.sfm, queries, pairs, features, matches, results,
                              covisibility_clustering=False, prepend_camera_name=prepend, config=seeded, **with_map)
            localized = {"extract": seconds["extract"], "match": seconds["match"],
                         "localize": time.perf_counter() - start}
            build = reference.build_seconds + (map_build_seconds(prepared.map_dir) if with_map else 0.0)
            rows.append((f"sgloc {mode}, hloc's files", row(results, localized, build)))
    return rows


def format_stages(stages: dict[str, float]) -> str:
    parts = [f"{k} {v:.2f}" for k, v in stages.items() if k != "total"]
    return f"{stages.get('total', float('nan')):.2f} ({', '.join(parts)})"


def print_table(rows: list[tuple[str, str, dict]]) -> None:
    print("\n| dataset | method | localized | median t (cm) | median R (deg) | recall (1cm,1deg) | recall (5cm,5deg) "
          "| s / query (stages) | build s |\n|---|---|---|---|---|---|---|---|---|")
    for dataset, method, row in rows:
        m = row["metrics"]
        build = f"{row['build']:.0f}" if "build" in row else "-"
        print(f"| {dataset} | {method} | {m['num_localized']}/{m['num_images']} | {m['median_t_cm']:.2f} "
              f"| {m['median_R_deg']:.3f} | {m['recall']['1cm_1deg'] * 100:.1f}% "
              f"| {m['recall']['5cm_5deg'] * 100:.1f}% | {format_stages(row['stages'])} | {build} |")


def median_intervals(errors: dict[str, float], reference: dict[str, float] | None = None, level: float = 0.9,
                     resamples: int = 2000, seed: int = 0) -> tuple[tuple[float, float], tuple[float, float] | None]:
    """Bootstrap intervals of a median error over the queries: ``errors`` {query: error} resampled with
    replacement ``resamples`` times (seeded), the central ``level`` of the resampled medians; with ``reference``
    ({query: error} of another method on the same queries), the interval of the ratio of the two medians on the
    same resampled queries (paired: a query hard for both moves both). A query missing from ``reference`` is
    an error; an unlocalized one is inf in both (a ratio of two inf medians is nan).
    Returns ((low, high) of the median, (low, high) of the ratio or None)."""
    names = sorted(errors)
    picks = np.random.default_rng(seed).integers(0, len(names), size=(resamples, len(names)))
    values = np.array([errors[n] for n in names], dtype=float)
    tail = (1 - level) / 2 * 100
    medians = np.median(values[picks], axis=1)
    bounds = tuple(float(v) for v in np.percentile(medians, [tail, 100 - tail]))
    if reference is None:
        return bounds, None
    other = np.median(np.array([reference[n] for n in names], dtype=float)[picks], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratios = medians / other
    return bounds, tuple(float(v) for v in np.percentile(ratios, [tail, 100 - tail]))


def print_intervals(rows: list[tuple[str, str, dict]], level: float = 0.9) -> None:
    """Each row's median translation error with its bootstrap interval over the queries, and its ratio to
    ``hloc (exhaustive)``'s median on the same queries where the run has that row (:func:`median_intervals`)."""
    hloc = {dataset: row["metrics"]["per_image"] for dataset, method, row in rows if method == "hloc (exhaustive)"}
    print(f"\nMedian translation error, {level:.0%} bootstrap interval over the queries, and the ratio to hloc "
          f"(exhaustive)'s median on the same resampled queries:\n\n| dataset | method | median t (cm) | interval "
          "(cm) | ratio to hloc | interval |\n|---|---|---|---|---|---|")
    for dataset, method, row in rows:
        m = row["metrics"]
        errors = {name: e[0] * 100 for name, e in m["per_image"].items()}
        reference = {name: e[0] * 100 for name, e in hloc[dataset].items()} if dataset in hloc else None
        (low, high), ratio = median_intervals(errors, reference, level)
        against = (f"{m['median_t_cm'] / np.median(list(reference.values())):.2f} | {ratio[0]:.2f}-{ratio[1]:.2f}"
                   if ratio is not None else "- | -")
        print(f"| {dataset} | {method} | {m['median_t_cm']:.2f} | {low:.2f}-{high:.2f} | {against} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", choices=("demo", "7scenes", "castle", "herzjesu"),
                        default=["demo", "7scenes", "castle", "herzjesu"])
    parser.add_argument("--work-dir", type=Path, help="cache of everything computed (default: outputs/"
                        "bench_localize; --suite: outputs/suite)")
    parser.add_argument("--max-queries", type=int, help="evenly spaced queries per dataset (default: all)")
    add_dataset_arguments(parser)
    parser.add_argument("--modes", nargs="+", choices=tuple(PRESETS), help="localizer presets (default: pnp "
                        "pnp+photos none; --suite --quick: pnp pnp+photos)")
    parser.add_argument("--topk", type=int, help="coarse candidates per query (default: the conf's)")
    parser.add_argument("--baseline-pairs", choices=("auto", "retrieval", "all"), default="auto")
    parser.add_argument("--hloc", nargs="?", type=Path, const=hloc_reference.SHARED_HLOC, default=None,
                        help="also run real hloc (an installed hloc, or the checkout at this path; default: "
                        "../shared/third_party/hloc) and sgloc on hloc's files, in the same run")
    parser.add_argument("--no-baseline", action="store_true", help="skip the hloc-style DISK+LightGlue baseline")
    parser.add_argument("--quick", action="store_true", help="5 queries per dataset, 500 mapping iterations, pnp only "
                        "(--suite: its smoke settings, benchmarks/suite.py)")
    parser.add_argument("--threads", type=lambda v: v if v == "auto" else int(v),
                        help="the localizer's num_threads: N, or auto (the cores other processes leave free)")
    parser.add_argument("--busy", action="store_true", help="run the sgloc rows again with another CPU-bound "
                        "process busy on one core the whole time (rows marked 'busy')")
    from benchmarks import suite  # it builds on this module

    suite.add_suite_arguments(parser)
    args = parser.parse_args()
    if args.suite:
        suite.run(args)
        return
    args.work_dir = args.work_dir or ROOT / "outputs" / "bench_localize"
    args.modes = args.modes or ["pnp", "pnp+photos", "none"]
    if args.quick:
        args.max_queries, args.iterations, args.modes = args.max_queries or 5, args.iterations or 500, ["pnp"]
    rows = []
    for name in args.datasets:
        work = (args.work_dir / name).resolve()
        work.mkdir(parents=True, exist_ok=True)
        prepared = prepare(name, work, args)
        queries, list_test = steps.subsample_queries(prepared.queries, prepared.list_test, work, args.max_queries)
        build = map_build_seconds(prepared.map_dir)
        for mode in args.modes:
            row = run_sgloc(prepared, mode, work, queries, list_test, args.topk, args.threads)
            rows.append((name, f"sgloc {mode}", {**row, "build": build}))
        if args.busy:
            with busy_neighbour():
                for mode in args.modes:
                    row = run_sgloc(prepared, mode, work, queries, list_test, args.topk, args.threads, "busy")
                    rows.append((name, f"sgloc {mode} (busy)", {**row, "build": build}))
        if args.hloc is not None:
            if hloc_reference.import_hloc(args.hloc) is None:
                raise SystemExit(f"--hloc: no hloc package in {args.hloc} and none installed")
            rows += [(name, method, row) for method, row in run_hloc(prepared, work, queries, list_test, args.modes)]
        if not args.no_baseline:
            baseline = run_baseline(prepared, work, queries, list_test, args.baseline_pairs)
            rows.append((name, f"baseline ({baseline['pairs']})", baseline))
        logger.info(f"[bench] {name} done")
    setting = "".join(f", --set {a}" for a in args.assignments) + (", 7scenes depth maps" if args.depth_maps else "")
    print(f"\nmapping preset {args.preset}{setting}, iterations {args.iterations or 'preset (demo: 1000)'}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}, source model and baseline "
          f"{args.source_features}, localizer threads {args.threads or 'as torch starts them'}")
    print_table(rows)
    print_intervals(rows)
    print("\nPer-step profile of one query (mean over the queries; refine: summed over the candidates refined):\n")
    print_profiles(rows)


if __name__ == "__main__":
    main()
