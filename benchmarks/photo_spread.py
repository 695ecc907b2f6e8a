"""Where the difference between the photo finish (``pnp+photos``) and the hloc-style baseline comes from: the
RANSAC's randomness, the photos matched, or the few queries. Run after ``benchmarks/localize.py`` with the same
``--work-dir`` / ``--datasets`` / ``--max-queries``: it reads both methods' logs there (the photos each query
matched), builds each query's 2D-3D matches once (cached in the work dir), then reruns only the PnP under
``--seeds`` RANSAC seeds:

- ``baseline``: its own matches (its retrieved images, :mod:`hloc_baseline`) and PnP (hloc's options);
- ``finish``: the finish's photos and PnP (:func:`sgloc_colmap.localization.photo_correspondences`, the finish's
  threshold and refinement);
- ``finish on the baseline's images``: the finish's PnP over the baseline's images, which isolates the photo choice.

Prints the median position error over the queries (mean, min and max over the seeds), and, for seed 0, a
bootstrap 95% interval of median(finish) - median(baseline) over the queries and on how many queries the finish
is closer. A seed spread well below the gap means the gap is the photos; an interval that holds 0 means the
queries do not tell the two apart.

    python -m benchmarks.photo_spread --work-dir DIR [--datasets 7scenes castle herzjesu demo] [--max-queries N]
        [--seeds 10] [the dataset arguments the benchmarks.localize run was given: --num-neighbors, --set, ...]
"""

from __future__ import annotations

import argparse
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import hloc_baseline, localize
from recipes import steps
from sgloc_colmap import logger
from sgloc_colmap.evaluate import pose_errors
from sgloc_colmap.io import (
    atomic_write,
    load_image,
    load_reconstruction,
    parse_image_list,
    read_logs,
)
from sgloc_colmap.localization import Frame, LocalizerConf, ReferencePhotos, make_conf, photo_correspondences
from sgloc_colmap.localization.pnp import estimate_pose

ROOT = Path(__file__).resolve().parents[1]

Matches = tuple[np.ndarray, np.ndarray]  # points2D [M, 2], points3D [M, 3]


def query_matches(prepared: localize.Prepared, work: Path, queries: Path) -> dict[str, dict[str, Any]]:
    """{query: {"camera", "baseline": Matches, "finish": Matches, "finish_on_baseline": Matches}} (cached)."""
    cache = work / f"photo_spread_{queries.stem}.pkl"
    if cache.is_file():
        with open(cache, "rb") as f:
            return pickle.load(f)
    finish_logs = read_logs(work / f"results_sgloc_pnp+photos_{queries.stem}.txt")["loc"]
    baseline_results = next(work.glob(f"results_baseline_*_{queries.stem}.txt"))
    baseline_logs = read_logs(baseline_results)["loc"]
    model = load_reconstruction(prepared.baseline_model)
    baseline = hloc_baseline.Baseline(model, prepared.images, prepared.features,
                                      cache=work / "baseline_reference.pkl")
    conf: LocalizerConf = make_conf("pnp+photos")
    photos = ReferencePhotos(model, prepared.images, cache_dir=prepared.map_dir / "cache" / "photo_features")
    by_name = {im.name: im for im in photos.images}
    out = {}
    for name, camera in parse_image_list(queries, with_intrinsics=True):
        chosen = finish_logs[name].get("chosen")
        finish = {} if chosen is None else finish_logs[name]["candidates"][chosen].get("photos") or {}
        if not finish.get("accepted"):
            logger.warning(f"{name}: the finish's pose was not accepted there, left out")
            continue
        db = baseline_logs[name]["db"]
        base = baseline.localize(prepared.images / name, camera, db)
        image, _ = load_image(prepared.images / name, camera)
        features = Frame(image, camera).features(conf.features)
        out[name] = {"camera": camera, "baseline": (base["points2D"], base["points3D"])}
        for key, names in (("finish", finish["photos"]), ("finish_on_baseline", db)):
            matches = photo_correspondences(photos, features, [by_name[n] for n in names], conf)
            out[name][key] = (matches.points2D, matches.points3D)
    atomic_write(cache, pickle.dumps(out))
    return out


def position_errors(matches: dict[str, dict[str, Any]], key: str, gt: dict[str, Any], seed: int) -> np.ndarray:
    """Position error (cm) of each query's PnP pose from ``matches[q][key]`` with RANSAC seed ``seed``."""
    max_error = make_conf("pnp+photos").photo_max_error
    errors = []
    for name, entry in matches.items():
        points2D, points3D = entry[key]
        if key == "baseline":
            ret = hloc_baseline.estimate_pose(points2D, points3D, entry["camera"], max_error, random_seed=seed)
        else:
            ret = estimate_pose(points2D, points3D, entry["camera"], max_error, random_seed=seed)
        errors.append(np.inf if ret is None else pose_errors(ret["cam_from_world"], gt[name])[0] * 100)
    return np.array(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", choices=("demo", "7scenes", "castle", "herzjesu"),
                        default=["7scenes", "castle", "herzjesu"])
    parser.add_argument("--work-dir", type=Path, default=ROOT / "outputs" / "bench_localize")
    parser.add_argument("--max-queries", type=int, help="as given to benchmarks/localize.py")
    parser.add_argument("--seeds", type=int, default=10, help="RANSAC seeds 0..N-1")
    localize.add_dataset_arguments(parser)  # as given to benchmarks/localize.py, whose maps it reads
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print("\n| dataset | queries | method | median cm: mean over seeds [min, max] | finish - baseline, 95% interval "
          "| finish closer |\n|---|---|---|---|---|---|")
    for name in args.datasets:
        work = (args.work_dir / name).resolve()
        prepared = localize.prepare(name, work, args)
        queries, _ = steps.subsample_queries(prepared.queries, prepared.list_test, work, args.max_queries)
        matches = query_matches(prepared, work, queries)
        gt_model = load_reconstruction(prepared.gt)
        gt = {im.name: im.cam_from_world() for im in gt_model.images.values()}
        gt = {q: gt.get(q, gt.get(Path(q).name)) for q in matches}
        for key, label in (("baseline", "baseline"), ("finish", "finish"),
                           ("finish_on_baseline", "finish on the baseline's images")):
            errors = [position_errors(matches, key, gt, seed) for seed in range(args.seeds)]
            medians = np.array([np.median(e) for e in errors])
            spread = f"{medians.mean():.3f} [{medians.min():.3f}, {medians.max():.3f}]"
            if key == "baseline":
                reference = errors[0]
                print(f"| {name} | {len(matches)} | {label} | {spread} | | |")
                continue
            draws = rng.integers(0, len(reference), (10000, len(reference)))
            gap = np.median(errors[0][draws], axis=1) - np.median(reference[draws], axis=1)
            low, high = np.percentile(gap, [2.5, 97.5])
            closer = int((errors[0] < reference).sum())
            print(f"| {name} | {len(matches)} | {label} | {spread} | "
                  f"{np.median(errors[0]) - np.median(reference):+.3f} [{low:+.3f}, {high:+.3f}] "
                  f"| {closer}/{len(reference)} |")


if __name__ == "__main__":
    main()
