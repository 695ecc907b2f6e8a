"""Mapping benchmark: wall time, CPU time, peak memory, Gaussian count, held-out PSNR / SSIM, the median relative
error of the held-out views' rendered depth at the COLMAP points they observe (what lifting keypoints with it
inherits) and, on the demo
scene, the identity mIoU of held-out views against the generator's instance ids. Prints a markdown table, then per
scene the trainer's profile: milliseconds per iteration of each part (data, culling, render forward, each loss with
its backward to the rendered images, render backward, optimizer, densification).

Scenes:
- ``demo``: the generated room (data_tools.synthetic_scene, 4 x 50 frames at 320x240, 7-Scenes layout) converted
  to a COLMAP model with depth-backprojected points (data_tools.seven_scenes); mapped from every ``--every``-th
  training frame. Identity mIoU: SplatMap.render(...)["instance"] of every held-out view against its
  ``instance.png`` (nearest-resized), one Hungarian matching over all held-out views
  (``segmentation.matched_miou_views``), so ids must also agree across views.
- ``castle``: ../shared/datasets/castle_p19 (19 photos, GT poses), points from known-pose triangulation
  (data_tools.triangulation, cached in the work folder), mapped at the preset's size (``cpu``: 384x256,
  ``cpu-full``: 768x512).

Every 8th view of each scene is held out (``holdout_every``; maps built to localize in train on every view).
Each map is built in a fresh process (``sgloc_colmap.mapping.main``), so peak memory is that run's own.

    python -m benchmarks.mapping [--scenes demo castle] [--preset cpu] [--every 3] [--demo-iterations 1000]
                                 [--iterations N] [--set FIELD=VALUE ...] [--work-dir DIR]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from sgloc_colmap.conf import parse_assignments

ROOT = Path(__file__).resolve().parents[1]
CASTLE = ROOT.parent / "shared" / "datasets" / "castle_p19"
HOLDOUT_EVERY = 8  # every 8th view held out (the maps that localize train on all; --set holdout_every=N overrides)


def _mapping_run(args: dict) -> dict:
    """``mapping.main(**args)``'s map.json with the run's CPU seconds and its process's peak memory."""
    import resource

    from sgloc_colmap.mapping import main

    start = time.process_time()
    info = main(**args)
    info["cpu_seconds"] = time.process_time() - start
    info["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return info


def build_map(args: dict) -> tuple[dict, float]:
    """Map in a fresh process, so that peak memory is that run's own; returns (map.json plus cpu / peak memory,
    wall seconds)."""
    start = time.perf_counter()
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        info = pool.submit(_mapping_run, args).result()
    return info, time.perf_counter() - start


def prepare_demo(work: Path) -> tuple[Path, Path]:
    from data_tools import seven_scenes, synthetic_scene

    scene, converted = work / "demo_scene", work / "demo_converted"
    if not (converted / "sfm").is_dir():
        synthetic_scene.main(scene, layout="7scenes", num_train_seqs=3, num_test_seqs=1, frames_per_seq=50,
                             overwrite=True)
        seven_scenes.main(scene, converted)
    return converted / "sfm", scene


def prepare_castle(work: Path) -> tuple[Path, Path]:
    from data_tools import triangulation

    if not CASTLE.is_dir():
        raise SystemExit(f"{CASTLE} not found")
    model = work / "castle_triangulated"
    if not (model / "points3D.bin").is_file() and not (model / "points3D.txt").is_file():
        triangulation.main(CASTLE / "gt", CASTLE / "images", model)
    return model, CASTLE / "images"


def identity_miou(map_dir: Path, scene: Path) -> float:
    """Matched mIoU of the rendered instances of the held-out views against the generator's instance ids."""
    from sgloc_colmap.mapping import SplatMap
    from sgloc_colmap.segmentation import matched_miou_views

    splat_map = SplatMap.load(map_dir)
    by_name = {im.name: im for im in splat_map.reference.images.values()}
    preds, gts = [], []
    for name in splat_map.info["images"]["heldout"]:
        image = by_name[name]
        camera = splat_map.reference.cameras[image.camera_id]
        preds.append(splat_map.render(image.cam_from_world(), camera)["instance"].numpy())
        gt = cv2.imread(str(scene / name.replace(".color.png", ".instance.png")), cv2.IMREAD_UNCHANGED)
        gts.append(cv2.resize(gt, (camera.width, camera.height), interpolation=cv2.INTER_NEAREST).astype(np.int64))
    return matched_miou_views(preds, gts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-dir", type=Path, default=ROOT / "outputs" / "bench_mapping")
    parser.add_argument("--scenes", nargs="+", choices=("demo", "castle"), default=["demo", "castle"])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--every", type=int, default=3, help="demo: map from every n-th training frame")
    parser.add_argument("--iterations", type=int, default=None, help="castle: override the preset's iterations")
    parser.add_argument("--demo-iterations", type=int, default=1000, help="demo: iterations (0: the preset's)")
    parser.add_argument("--set", dest="assignments", action="append", metavar="FIELD=VALUE", default=[],
                        help="override one MappingConf field on every scene, e.g. --set num_threads=2 (repeatable)")
    args = parser.parse_args()
    overrides = parse_assignments(args.assignments)
    work = args.work_dir.resolve()
    work.mkdir(parents=True, exist_ok=True)

    rows = []
    for scene in args.scenes:
        if scene == "demo":
            model, images = prepare_demo(work)
            run = {"every": args.every, "iterations": args.demo_iterations or None}
        else:
            model, images = prepare_castle(work)
            run = {"iterations": args.iterations}
        map_dir = work / f"map_{scene}"
        info, wall = build_map({"colmap": str(model), "images": str(images), "out": str(map_dir),
                                "preset": args.preset, "overwrite": True, "holdout_every": HOLDOUT_EVERY, **run,
                                **overrides})
        miou = identity_miou(map_dir, images) if scene == "demo" else None
        rows.append((scene, info, wall, miou))

    load = os.getloadavg()[0]
    setting = "".join(f", --set {a}" for a in args.assignments)
    print(f"\npreset {args.preset}{setting}, {os.cpu_count()} CPUs, load average at the end {load:.1f}\n")
    print("| scene | views (train / held-out) | size | iterations | wall | CPU time | peak memory | Gaussians "
          "| held-out PSNR | held-out SSIM | held-out depth error | identity mIoU |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for scene, info, wall, miou in rows:
        images, training, evaluation = info["images"], info["training"], info["evaluation"]
        print(f"| {scene} | {len(images['train'])} / {len(images['heldout'])} | {images['width']}x{images['height']} "
              f"| {training['iterations']} | {wall / 60:.1f} min | {info['cpu_seconds'] / 60:.1f} min "
              f"| {info['peak_rss_mb'] / 1024:.2f} GB | {training['num_gaussians']:,} "
              f"| {evaluation['heldout_psnr']:.2f} dB | {evaluation['heldout_ssim']:.3f} "
              f"| {depth_error_text(evaluation.get('heldout_depth_error'))} "
              f"| {'-' if miou is None else f'{miou:.3f}'} |")
    print_profile(rows)


def depth_error_text(error: float | None) -> str:
    """The median relative error of rendered depth at the COLMAP points of held-out views, in percent."""
    return "-" if error is None else f"{100 * error:.1f} %"


def print_profile(rows: list[tuple[str, dict, float, float | None]]) -> None:
    """Mean milliseconds per training iteration of each part (the trainer's profile) and its share, per scene."""
    for scene, info, _, _ in rows:
        profile = info["training"].get("profile_seconds_per_iteration") or {}
        total = sum(profile.values())
        if not total:
            continue
        print(f"\n{scene}: {total * 1000:.0f} ms per iteration\n\n| part | ms / iteration | share |\n|---|---|---|")
        for part, seconds in profile.items():
            print(f"| {part} | {seconds * 1000:.1f} | {seconds / total:.0%} |")


if __name__ == "__main__":
    main()
