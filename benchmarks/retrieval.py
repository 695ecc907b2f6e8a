"""Semantic 2D-3D retrieval vs a global-descriptor baseline: recall of a correct submap on held-out frames.

    python -m benchmarks.retrieval --work /tmp/retrieval_bench [--datasets demo redkitchen] [--iterations 600]

Per dataset, under WORK/<dataset>/ (each step is skipped when its output exists, so reruns reuse maps):
- demo: the generated room (data_tools.synthetic_scene, 3 training sequences + 1 test sequence, 320x240),
  converted with data_tools.seven_scenes; the map is built from the training sequences, queries are the test
  sequence;
- redkitchen: ../shared/datasets/7scenes_redkitchen converted with --holdout-every 5 --frame-step 2 (every 5th
  frame is a query, every other remaining frame maps); the map is built at 320 px.
Maps use the "cpu" mapping preset (``--iterations``). Then submaps (default configuration) and retrieval
training (timed) run, and every query is ranked by both methods from one description (segments + DISK computed
once). A submap is correct when the query's ground-truth camera centre lies in its cube; recall@k is over the
queries that lie in at least one cube. "chance" is the expected recall of a random ranking. The median top-1
distance and rotation compare the best submap's pose (the coarse pose) with the query's ground truth.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from sgloc_colmap import logger
from sgloc_colmap.io import load_reconstruction, matrix_from_rigid, parse_image_list, read_image
from sgloc_colmap.retrieval import SemanticRetriever, train_retrieval
from sgloc_colmap.submaps import build_submaps, cube_membership

REPO = Path(__file__).resolve().parents[1]
REDKITCHEN = REPO.parent / "shared" / "datasets" / "7scenes_redkitchen"
KS = (1, 5)


def prepare(name: str, work: Path, iterations: int) -> tuple[Path, Path, Path, Path]:
    """(map dir, query list, ground-truth model, query image folder) of a dataset, built when missing."""
    from data_tools import seven_scenes, synthetic_scene
    from sgloc_colmap import mapping

    root = work / name
    conv, map_dir = root / "conv", root / "map"
    if name == "demo":
        scene = root / "scene"
        if not (scene / "TestSplit.txt").is_file():
            synthetic_scene.main(scene, layout="7scenes", seed=0, overwrite=True)
        if not (conv / "sfm").is_dir():
            seven_scenes.main(scene, conv)
        max_side = None
    else:
        scene = REDKITCHEN
        if not scene.is_dir():
            raise SystemExit(f"{scene} not found")
        if not (conv / "sfm").is_dir():
            seven_scenes.main(scene, conv, holdout_every=5, frame_step=2)
        max_side = 320
    if not (map_dir / "map.json").is_file():
        mapping.main(conv / "sfm", scene, map_dir, preset="cpu", iterations=iterations, max_side=max_side,
                     overwrite=True, segmenter="felzenszwalb")
    return map_dir, conv / "queries_with_intrinsics.txt", conv / "gt", scene


def chance_recall(num_correct: np.ndarray, num_submaps: int, k: int) -> float:
    """Mean over queries of 1 - C(S - c, k) / C(S, k): a random ranking's recall@k."""
    return float(np.mean([1 - math.comb(num_submaps - c, k) / math.comb(num_submaps, k) for c in num_correct]))


def rotation_error(pose: np.ndarray, reference: np.ndarray) -> float:
    """Angle in degrees between the rotations of two [4, 4] cam_from_world poses."""
    cosine = (np.trace(pose[:3, :3] @ reference[:3, :3].T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def evaluate(map_dir: Path, queries: Path, gt_model: Path, image_dir: Path) -> dict:
    retriever = SemanticRetriever.load(map_dir)
    submaps = retriever.submaps
    centres = np.array([s.center for s in submaps])
    gt = {im.name: im for im in load_reconstruction(gt_model).images.values()}
    gt_poses = {name: matrix_from_rigid(im.cam_from_world()) for name, im in gt.items()}
    rows = {"semantic": [], "global": []}
    correct_counts, fallbacks, outside, seconds = [], 0, 0, []
    for name, camera in parse_image_list(queries, with_intrinsics=True):
        centre = gt[name].projection_center()
        correct = cube_membership(centre[None], centres, submaps[0].side)[0]
        if not correct.any():
            outside += 1
            continue
        start = time.perf_counter()
        query = retriever.describe(read_image(image_dir / name), camera)
        for method in rows:
            ranked = retriever.rank(query, k=len(submaps), method=method)
            fallbacks += method == "semantic" and ranked.method != "semantic"
            ids = [c.submap_id for c in ranked]
            rows[method].append((correct[ids], np.linalg.norm(centres[ids[0]] - centre),
                                 rotation_error(submaps[ids[0]].cam_from_world, gt_poses[name])))
        seconds.append(time.perf_counter() - start)
        correct_counts.append(int(correct.sum()))
    result = {"num_queries": len(correct_counts), "outside_every_cube": outside, "num_submaps": len(submaps),
              "side": submaps[0].side, "semantic_fallbacks": fallbacks, "seconds_per_query": float(np.mean(seconds))}
    for method, hits in rows.items():
        result[method] = {f"recall@{k}": float(np.mean([h[:k].any() for h, _, _ in hits])) for k in KS}
        result[method]["median_top1_distance"] = float(np.median([d for _, d, _ in hits]))
        result[method]["median_top1_rotation"] = float(np.median([r for _, _, r in hits]))
    result["chance"] = {f"recall@{k}": chance_recall(np.array(correct_counts), len(submaps), k) for k in KS}
    return result


def table(results: dict[str, dict]) -> str:
    lines = ["| dataset | method | recall@1 | recall@5 | median top-1 distance (m) | median top-1 rotation (deg) "
             "| queries | submaps (cube side) | training (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        for method in ("semantic", "global", "chance"):
            m = r[method]
            distance = f"{m['median_top1_distance']:.2f}" if "median_top1_distance" in m else "-"
            rotation = f"{m['median_top1_rotation']:.1f}" if "median_top1_rotation" in m else "-"
            label = {"semantic": "semantic (ours)", "global": "global DISK baseline", "chance": "chance"}[method]
            lines.append(f"| {name} | {label} | {100 * m['recall@1']:.1f}% | {100 * m['recall@5']:.1f}% | {distance} "
                         f"| {rotation} | {r['num_queries']} | {r['num_submaps']} ({r['side']:.2f} m) | "
                         f"{r['train_seconds'] if method == 'semantic' else '-'} |")
    return "\n".join(lines)


def main(work: Path, datasets: list[str], iterations: int, retrain: bool, conf: dict,
         submap_conf: dict | None = None) -> dict[str, dict]:
    results = {}
    for name in datasets:
        map_dir, queries, gt_model, image_dir = prepare(name, work, iterations)
        info_path = map_dir / "retrieval" / "retrieval.json"
        if retrain or not info_path.is_file():
            build_submaps(map_dir, submap_conf)
            info = train_retrieval(map_dir, conf)
        else:
            info = json.loads(info_path.read_text())
        results[name] = {**evaluate(map_dir, queries, gt_model, image_dir),
                         "train_seconds": info["training"]["train_seconds"],
                         "describe_seconds": info["training"]["describe_seconds"],
                         "map_iterations": json.loads((map_dir / "map.json").read_text())["training"]["iterations"]}
        logger.info(f"{name}: {json.dumps(results[name])}")
    print(table(results))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-dir", "--work", dest="work", type=Path, default=Path("outputs/retrieval_bench"))
    parser.add_argument("--datasets", nargs="+", choices=("demo", "redkitchen"), default=["demo", "redkitchen"])
    parser.add_argument("--iterations", type=int, default=600, help="mapping iterations (cpu preset)")
    parser.add_argument("--retrain", action="store_true", help="rebuild submaps and retrain even if trained")
    parser.add_argument("--conf", type=json.loads, default={}, help="RetrievalConf overrides as JSON")
    parser.add_argument("--submap-conf", type=json.loads, default={}, help="SubmapConf overrides as JSON")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args()
    out = main(args.work, args.datasets, args.iterations, args.retrain, args.conf, args.submap_conf)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
