"""End-to-end demo on a generated scene: no data to download, nothing outside this repository.

Generates the synthetic room (7-Scenes layout: 3 training and 1 test sequence of 50 frames at 320x240), converts
it into a COLMAP model with depth-backprojected points, runs ``sgloc map`` on it
(:func:`sgloc_colmap.build_map.main`: preset "cpu" with a budget of ``MAX_GAUSSIANS``, every 3rd training frame, 1000
iterations; splats, submaps, the semantic retrieval model where the map has more submaps than the localizer's
``every_submap_limit``, the submaps' renders, the photo finish's triangulation of the source poses and its photos'
features; ``--train-retrieval`` trains the model always), localizes 5 evenly spaced test frames (``--queries``)
with each localizer preset of ``--modes`` (default: the coarse pose for reference, ``pnp`` and ``pnp+photos``, the
modes to use; ``pnp+icomma`` and ``icomma`` on request), evaluates them, prints a table and writes a visual report
(``report/panels.png``, ``report/error_cdf.png``, ``report/trajectory.png``) into the output folder, the panels at
the recommended mode's poses.

Every step is skipped when its output exists (the map's stages as ``sgloc map --resume`` skips them), so a second
run only redoes what is missing.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from . import logger
from .io import check_writable

MODES = ("none", "pnp", "pnp+photos", "pnp+icomma", "icomma")  # localizer presets the demo can compare
DEFAULT_MODES = ("none", "pnp", "pnp+photos")
RECOMMENDED = ("pnp+photos", "pnp")  # the first of these that ran is the one shown in the panels and the viewer
LABELS = {"none": "coarse only", "pnp": "pnp", "pnp+photos": "pnp+photos", "pnp+icomma": "pnp+icomma",
          "icomma": "icomma"}
NUM_PANELS = 4
# the room's depth-backprojected points densify up to the cpu preset's own budget; this smaller one maps it in the
# demo's minutes at the same accuracy (docs/benchmarks.md, The demo's budget)
MAX_GAUSSIANS = 100_000


class Steps:
    """Runs named steps, skipping those whose output exists, and keeps the seconds each took."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def __call__(self, name: str, done: Path | None, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        if done is not None and done.exists():
            logger.info(f"[demo] {name}: done before ({done})")
            return None
        logger.info(f"[demo] {name}...")
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        self.seconds[name] = time.perf_counter() - start
        return result

    def staged(self, name: str, fn: Callable[..., dict[str, Any]], *args: Any, **kwargs: Any) -> dict[str, Any]:
        """Run a step that resumes by itself and returns ``{"seconds": {stage: s}}``: its stages' seconds are kept
        (``name: stage``; 0 for a stage kept from a run before) in place of their sum."""
        result = self(name, None, fn, *args, **kwargs)
        del self.seconds[name]
        self.seconds.update({f"{name}: {stage}": seconds for stage, seconds in result["seconds"].items()})
        return result


def query_subset(queries: Path, out_dir: Path, count: int) -> tuple[Path, list[str]]:
    """An hloc query list of ``count`` evenly spaced test frames (the whole list when it is shorter)."""
    from .io import parse_image_list, write_image_list

    entries = parse_image_list(queries, with_intrinsics=True)
    kept = [entries[i] for i in np.unique(np.linspace(0, len(entries) - 1, min(count, len(entries))).round()
                                          .astype(int))]
    path = out_dir / f"queries_{len(kept)}_with_intrinsics.txt"
    write_image_list(path, kept)
    return path, [name for name, _ in kept]


def seconds_per_query(results: Path, wall: float | None, num_queries: int) -> tuple[float, dict[str, float]]:
    """(mean total seconds per query, mean seconds per stage) from the localizer's logs; the step's wall time
    over the queries when the logs have no timings."""
    from .io import read_logs

    entries = read_logs(results)
    entries = entries.get("loc", entries)
    timings = [e["timings"] for e in entries.values() if isinstance(e, dict) and "timings" in e]
    stages = {k: float(np.mean([t.get(k, 0.0) for t in timings])) for k in (timings[0] if timings else {})}
    total = stages.get("total", (wall or float("nan")) / max(num_queries, 1))
    return total, stages


def table(rows: dict[str, dict[str, Any]]) -> str:
    """Markdown table: mode, localized, median cm / deg, recalls, seconds per query."""
    lines = ["| mode | localized | median t (cm) | median R (deg) | 1cm,1deg | 2cm,2deg | 5cm,5deg "
             "| s / query |", "|---|---|---|---|---|---|---|---|"]
    for mode, row in rows.items():
        m, r = row["metrics"], row["metrics"]["recall"]
        lines.append(f"| {LABELS[mode]} | {m['num_localized']}/{m['num_images']} | {m['median_t_cm']:.2f} "
                     f"| {m['median_R_deg']:.3f} | {r['1cm_1deg'] * 100:.0f}% | {r['2cm_2deg'] * 100:.0f}% "
                     f"| {r['5cm_5deg'] * 100:.0f}% | {row['seconds_per_query']:.2f} |")
    return "\n".join(lines)


def visual_report(out_dir: Path, map_dir: Path, scene: Path, gt_model: Path, queries: Path,
                  results: dict[str, Path], errors: dict[str, dict[str, list[float]]], panel_mode: str) -> dict:
    """Panels (query | render | overlay) of ``NUM_PANELS`` queries at ``panel_mode``'s poses, error CDFs and the
    top-down trajectory of every mode."""
    from .io import load_image, load_reconstruction, parse_image_list, parse_poses
    from .mapping import SplatMap
    from .report import render_panels, write_report

    gt_rec = load_reconstruction(gt_model)
    gt_by_name = {im.name: im.cam_from_world() for im in gt_rec.images.values() if im.has_pose}
    entries = parse_image_list(queries, with_intrinsics=True)
    names = [name for name, _ in entries]
    by_basename = {n.split("/")[-1]: n for n in names}
    estimates = {LABELS[mode]: {by_basename.get(k, k): v for k, v in parse_poses(path).items()}
                 for mode, path in results.items()}
    splat_map = SplatMap.load(map_dir)
    picked = [entries[i] for i in np.linspace(0, len(entries) - 1, min(NUM_PANELS, len(entries))).round().astype(int)]
    images = {name: load_image(scene / name, camera, undistort=True) for name, camera in picked}
    per_image = errors[panel_mode]
    captions = {n: f"{LABELS[panel_mode]}: {per_image[n][0] * 100:.1f} cm, {per_image[n][1]:.2f} deg"
                for n in images if n in per_image}
    panels = render_panels(splat_map, images, estimates[LABELS[panel_mode]], captions)
    arrays = {LABELS[mode]: (np.array([e[0] for e in per.values()]), np.array([e[1] for e in per.values()]))
              for mode, per in errors.items()}
    mapping = [im.cam_from_world() for im in splat_map.reference.images.values()]
    return write_report(out_dir, {n: gt_by_name[n] for n in names}, estimates, arrays, panels, mapping)


def recommended_mode(modes: tuple[str, ...]) -> str:
    """The mode whose results the report's panels and the printed viewer command show: the most accurate of the
    recommended ones that ran, else the last one."""
    return next((m for m in RECOMMENDED if m in modes), modes[-1])


def main(out_dir: Path, seed: int = 0, num_queries: int = 5, iterations: int = 1000, every: int = 3,
         modes: tuple[str, ...] = DEFAULT_MODES, topk: int | None = None,
         train_retrieval_model: bool | None = None) -> dict[str, Any]:
    """Run the whole pipeline on a generated scene under ``out_dir``.

    Args:
        num_queries: evenly spaced test frames to localize (of 50).
        iterations / every: mapping iterations, and map from every n-th training frame.
        modes: localizer presets to compare (of ``MODES``).
        train_retrieval_model: as :func:`sgloc_colmap.build_map.main` (None: where the map has more submaps than
            the localizer's default ``every_submap_limit``).
    Returns:
        {"seconds": {step: s}, "modes": {mode: {"metrics", "seconds_per_query", "stages"}}, "report": {name: path}}.
    """
    from data_tools import colmap_project, seven_scenes, synthetic_scene

    from . import build_map, evaluate, localize_sfm
    from .mapping.splat_map import MAP_JSON
    from .mapping.trainer import CHECKPOINT

    out_dir = check_writable(Path(out_dir) / "demo.json", "demo output folder").parent
    step = Steps()
    scene, converted, map_dir = out_dir / "scene", out_dir / "converted", out_dir / "map"
    step("generate the synthetic room", scene / "TestSplit.txt", synthetic_scene.main, scene, layout="7scenes",
         seed=seed, overwrite=True)
    step("convert (7-Scenes layout -> COLMAP)", converted / "conversion.json", seven_scenes.main, scene, converted)
    problems = colmap_project.main(converted / "sfm", scene)
    if problems:
        raise RuntimeError(f"the converted demo project has problems: {problems}")
    # a map begun before (its checkpoint, or done: map.json) resumes; anything else there is written over
    resume = (map_dir / MAP_JSON).is_file() or (map_dir / CHECKPOINT).is_file()
    step.staged("sgloc map", build_map.main, converted / "sfm", scene, map_dir, preset="cpu", iterations=iterations,
                every=every, seed=seed, resume=resume, overwrite=not resume,
                train_retrieval_model=train_retrieval_model, max_gaussians=MAX_GAUSSIANS)
    queries, names = query_subset(converted / "queries_with_intrinsics.txt", out_dir, num_queries)
    list_test = out_dir / f"list_test_{len(names)}.txt"
    list_test.write_text("\n".join(names))

    rows, results, errors = {}, {}, {}
    for mode in modes:
        results[mode] = out_dir / f"results_{mode}_{len(names)}.txt"
        name = f"localize {len(names)} queries, --conf {mode}"
        # resume: a second run only localizes the queries that the results file does not hold yet
        step(name, None, localize_sfm.main, reference_sfm=map_dir, queries=queries, retrieval=None,
             features=None, matches=None, results=results[mode], images=scene, conf=mode, topk=topk, resume=True,
             prepend_camera_name=True)  # frame names repeat across seq-XX folders, as hloc's 7-Scenes pipeline
        metrics = evaluate.evaluate(converted / "gt", results[mode], list_test)
        total, stages = seconds_per_query(results[mode], step.seconds.get(name), len(names))
        rows[mode] = {"metrics": {k: v for k, v in metrics.items() if k != "per_image"},
                      "seconds_per_query": total, "stages": stages}
        errors[mode] = metrics["per_image"]
    shown = recommended_mode(modes)
    written = step("visual report", None, visual_report, out_dir / "report", map_dir, scene, converted / "gt",
                   queries, results, errors, shown)
    summary = {"seconds": step.seconds, "modes": rows, "report": {k: str(v) for k, v in written.items()},
               "recommended": shown, "num_queries": len(names), "iterations": iterations, "every": every,
               "max_gaussians": MAX_GAUSSIANS}
    (out_dir / "demo.json").write_text(json.dumps(summary, indent=2, default=float))
    print(f"\nsgloc demo: {len(names)} test frames of the generated room, map from every {every}rd training frame, "
          f"{iterations} iterations\n\n{table(rows)}\n")
    print("Seconds per step:\n" + "\n".join(f"  {t:7.1f}  {n}" for n, t in step.seconds.items()))
    print(f"Total {sum(step.seconds.values()):.0f} s. Visual report: " + ", ".join(map(str, written.values())))
    print(f"Explore the {LABELS[shown]} results in the browser: sgloc view {map_dir} --results {results[shown]} "
          f"--gt {converted / 'gt'} --queries {queries} --images {scene}")
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", dest="out_dir", type=Path, default=Path("outputs/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--queries", dest="num_queries", type=int, default=5, help="test frames to localize")
    parser.add_argument("--iterations", type=int, default=1000, help="mapping iterations")
    parser.add_argument("--every", type=int, default=3, help="map from every n-th training frame")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(DEFAULT_MODES),
                        help="localizer presets to compare (icomma from the coarse pose is slow and converges only "
                        "from a few cm / degrees)")
    parser.add_argument("--topk", type=int, help="coarse candidates per query (default: the conf's)")
    parser.add_argument("--train-retrieval", action="store_true",
                        help="train the semantic retrieval model also where the map has at most the localizer's "
                        "default every_submap_limit submaps (where the localizer takes every submap)")


def run_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return main(args.out_dir, args.seed, args.num_queries, args.iterations, args.every, tuple(args.modes), args.topk,
                True if args.train_retrieval else None)


if __name__ == "__main__":
    from .tool import tool_main

    tool_main(__doc__, add_arguments, run_from_args)
