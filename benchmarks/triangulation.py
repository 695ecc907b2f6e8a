"""Known-pose triangulation benchmark: ``sgloc convert triangulate`` with each feature preset, side by side with
real hloc's SIFT reference build of the same posed images, in one run.

The posed models are the localization benchmark's mapping splits (``benchmarks/localize.py``: RedKitchen frames
0-395 of ``sfm_pgt``, the even images of castle_p19 and herzjesu_p8), their poses and cameras only. Every method
is a fresh process timed from its start to its exit (imports included), so the columns compare what a user waits
for: ``sgloc convert triangulate POSED IMAGES OUT --features F --num-neighbors N``, and hloc's
extraction, pairs (exhaustive up to 40 images, else ``pairs_from_poses`` with 20 each), NN-ratio matching and
triangulation (recipes/hloc_reference.py), whose in-process seconds are printed as well. Prints a markdown table:
seconds, points, mean track length, mean reprojection error.

    python -m benchmarks.triangulation --features sift sift-dense disk+lightglue --hloc
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import time
from pathlib import Path

from benchmarks.localize import DATASETS_DIR, ROOT, real_split
from recipes import hloc_reference
from recipes.colmap_project import posed_subset
from sgloc_colmap.features import confs as feature_confs
from sgloc_colmap.io import load_reconstruction


def timed(command: list[str]) -> float:
    """Wall seconds of a fresh process, start to exit; its output is kept only if it fails."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{done.stderr[-2000:]}")
    return seconds


def model_row(model: Path) -> dict[str, float]:
    reconstruction = load_reconstruction(model)
    return {"points": reconstruction.num_points3D(), "track": reconstruction.compute_mean_track_length(),
            "error": reconstruction.compute_mean_reprojection_error()}


def run_dataset(name: str, work: Path, presets: list[str], num_neighbors: int,
                hloc: Path | None) -> list[tuple[str, dict]]:
    model, images, _, mapping = real_split(name)
    posed = work / "posed"
    if not (posed / "images.txt").is_file():
        posed.mkdir(parents=True, exist_ok=True)
        posed_subset(load_reconstruction(model), set(mapping)).write_text(posed)
    rows = []
    for preset in presets:
        out = work / preset
        shutil.rmtree(out, ignore_errors=True)
        seconds = timed([sys.executable, "-m", "sgloc_colmap.cli", "convert", "triangulate", str(posed), str(images),
                         str(out), "--features", preset, "--num-neighbors", str(num_neighbors)])
        rows.append((f"sgloc convert triangulate --features {preset}", {"seconds": seconds, **model_row(out)}))
    if hloc is not None:
        out = work / "hloc"
        shutil.rmtree(out, ignore_errors=True)
        code = ("from pathlib import Path; from recipes import hloc_reference as h; "
                f"h.import_hloc({str(hloc)!r}); "
                f"h.build_reference(Path({str(posed)!r}), Path({str(images)!r}), {mapping!r}, Path({str(out)!r}))")
        seconds = timed([sys.executable, "-c", code])
        in_process = float((out / "build_seconds.txt").read_text())
        rows.append((f"hloc (SIFT + NN-ratio; in-process {in_process:.1f} s)",
                     {"seconds": seconds, **model_row(out / "sfm")}))
    return rows


def print_table(rows: list[tuple[str, str, dict]]) -> None:
    print("\n| dataset | method | s (process) | points | track length | reprojection error (px) |")
    print("|---|---|---|---|---|---|")
    for dataset, method, row in rows:
        print(f"| {dataset} | {method} | {row['seconds']:.1f} | {row['points']:,} | {row['track']:.2f} | "
              f"{row['error']:.2f} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", nargs="+", choices=("7scenes", "castle", "herzjesu"),
                        default=["7scenes", "castle", "herzjesu"])
    parser.add_argument("--features", nargs="+", choices=tuple(feature_confs), default=["sift-dense"],
                        help="feature presets of sgloc convert triangulate, one row each")
    parser.add_argument("--num-neighbors", type=int, default=5, help="pairs per image (the localization "
                        "benchmark's tables use 5)")
    parser.add_argument("--hloc", nargs="?", type=Path, const=hloc_reference.SHARED_HLOC, default=None,
                        help="also build real hloc's reference (default checkout: ../shared/third_party/hloc)")
    parser.add_argument("--work-dir", type=Path, default=ROOT / "outputs" / "bench_triangulation")
    args = parser.parse_args(argv)
    if args.hloc is not None and hloc_reference.import_hloc(args.hloc) is None:
        raise SystemExit(f"--hloc: no hloc package in {args.hloc} and none installed")
    if not DATASETS_DIR.is_dir():
        raise SystemExit(f"no shared datasets at {DATASETS_DIR}")
    rows = []
    for name in args.datasets:
        work = (args.work_dir / name).resolve()
        rows += [(name, method, row) for method, row in run_dataset(name, work, args.features, args.num_neighbors,
                                                                    args.hloc)]
    print_table(rows)


if __name__ == "__main__":
    main()
