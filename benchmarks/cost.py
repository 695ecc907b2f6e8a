"""What a map and a query cost, per stage, against real hloc, and how both scale with the number of mapping images.

    python -m benchmarks.cost [--frames 20 40 80] [--queries 10] [--iterations N] [--source-features PRESET]
        [--num-neighbors K] [--hloc [PATH]] [--plot PNG] [--work-dir DIR]
    python -m benchmarks.cost --strecha [castle herzjesu] [--repeats 3] [--source-features PRESET] [--hloc [PATH]]
        [--set FIELD=VALUE ...] [--work-dir DIR]

RedKitchen's SfM pseudo ground truth (../shared/datasets/7scenes_redkitchen/sfm_pgt, every 5th frame): for each N
of ``--frames``, a map from N of its frames evenly spaced over frames 0-395 (80 at most), and the same ``--queries``
frames evenly spaced over 400-495 queried against every one of them. Per N, in one run:

- the known-pose triangulation of the N frames without the queries (``--source-features``; the map's seed, what a
  COLMAP user's own model already holds), then ``sgloc map`` with the ``cpu`` preset, each of its stages timed
  (splats, submaps, retrieval model, submap renders, photo-finish reference);
- real hloc's reference of the same N frames (SIFT + NN-ratio, known-pose triangulation; ``--hloc``);
- the queries with sgloc's ``pnp`` and ``pnp+photos`` presets (map and networks loaded once) and with real hloc,
  exhaustive pairs (every query with every mapping image), each with its s/query and median error.

Prints the build table (seconds per stage, sgloc's total over hloc's) and the query table (s/query against the
number of references), and with ``--plot`` draws both. Everything is cached under ``--work-dir``; a stage's seconds
are stored when it runs (``WORK/N/seconds.json``) and shown from there, marked ``(cached)``, when a rerun finds its
output, as are sgloc's query rows read back from the logs of a complete results file named by the preset's
resolved conf (hloc's queries run anew).
With ``--strecha``: the map build of the suite's query-odd split of each Strecha scene (the even images,
re-triangulated with known poses once and cached) against real hloc's SIFT reference of the same images, ``--repeats``
times in turn, each build in a fresh process (as a user's ``sgloc map`` and hloc's pipeline run: nothing loaded or
compiled by the build before) and from scratch; prints every pair, the medians and their ratio (the cost target: at
most 20x). ``--set`` overrides a ``MappingConf`` field of those builds (each is made anew, so nothing cached is
reused under another conf).
Timings mean something only on an otherwise idle machine, as ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import localize, suite
from recipes import colmap_project, hloc_reference, steps
from sgloc_colmap import build_map, logger
from sgloc_colmap.conf import parse_assignments
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import load_reconstruction, read_logs
from sgloc_colmap.localization import make_conf
from sgloc_colmap.mapping import make_conf as make_mapping_conf

REDKITCHEN = localize.DATASETS_DIR / "7scenes_redkitchen"
MODES = ("pnp", "pnp+photos")
BUILD_STAGES = ("triangulation", "splats", "submaps", "retrieval model", "submap renders", "photo finish reference")


def split(frames: int, queries: int) -> tuple[Path, list[str], list[str]]:
    """(ground-truth model, query names, mapping names): ``frames`` frames evenly spaced over 0-395, ``queries``
    over 400-495."""
    model, _, query_names, mapping_names = localize.real_split("7scenes")
    if frames > len(mapping_names):
        raise SystemExit(f"--frames {frames}: {model} holds {len(mapping_names)} frames in 0-395 to map from")
    pick = lambda names, n: [names[i] for i in np.unique(np.linspace(0, len(names) - 1, n).round().astype(int))]  # noqa: E731
    return model, pick(query_names, queries), pick(mapping_names, frames)


class Seconds:
    """The measured seconds of one work folder, kept in ``seconds.json`` across runs."""

    def __init__(self, folder: Path):
        self.path = folder / "seconds.json"
        self.values: dict[str, float] = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.cached: set[str] = set(self.values)

    def record(self, values: dict[str, float]) -> None:
        self.values.update(values)
        self.cached -= set(values)
        self.path.write_text(json.dumps(self.values, indent=1))


def build(frames: int, args: argparse.Namespace) -> tuple[colmap_project.Project, Path, Seconds]:
    """The split's triangulation and its map, timed (stages that are done are read back)."""
    work = (args.work_dir / f"frames-{frames}").resolve()
    work.mkdir(parents=True, exist_ok=True)
    seconds = Seconds(work)
    model, query_names, mapping_names = split(frames, args.queries)
    start, triangulated = time.perf_counter(), steps.has_model(work / "sfm")
    project = colmap_project.split_project(model, REDKITCHEN, work, query_names, args.source_features,
                                           num_neighbors=args.num_neighbors, mapping_names=mapping_names)
    if not triangulated:
        seconds.record({"triangulation": time.perf_counter() - start})
    map_dir = work / "map"
    if not all((map_dir / done).is_file() for done in steps.MAP_BUILT):
        result = build_map.main(project.mapping_model, REDKITCHEN, map_dir, preset="cpu", iterations=args.iterations,
                                overwrite=map_dir.exists())
        seconds.record(result["seconds"])
    return project, map_dir, seconds


def query_row(results: Path, gt: Path, list_test: Path) -> dict[str, float]:
    """s/query (mean of the logs' totals) and the median translation error (cm) of a results file."""
    metrics = steps.evaluate(gt, results, list_test)
    return {"s/query": localize.mean_stages(read_logs(results))["total"], "median cm": metrics["median_t_cm"]}


def measure(frames: int, args: argparse.Namespace) -> dict[str, Any]:
    """One N: build seconds per stage (sgloc and hloc) and per-query seconds and errors."""
    project, map_dir, seconds = build(frames, args)
    work = map_dir.parent
    row: dict[str, Any] = {"frames": frames, "submaps": len(json.loads((map_dir / steps.SUBMAPS_DONE).read_text())
                                                        ["submaps"]), "queries": {}}
    for mode in MODES:
        # named by the preset's resolved conf: a changed preset queries anew rather than reading stale rows back
        results = work / f"results_{mode}-{suite.cache_key(make_conf(mode), '')}.txt"
        cached = steps.is_complete(results, project.queries)
        steps.localize(map_dir, project.queries, REDKITCHEN, results, conf={"preset": mode})
        row["queries"][f"sgloc {mode}"] = {**query_row(results, project.gt, project.list_test), "cached": cached}
    if args.hloc is not None:
        mapping = sorted(im.name for im in load_reconstruction(project.mapping_model).images.values())
        reference = hloc_reference.build_reference(load_reconstruction(project.mapping_model), REDKITCHEN, mapping,
                                                   work / "hloc")
        if "hloc reference" not in seconds.values:  # a reference found built keeps the seconds that built it
            seconds.record({"hloc reference": reference.build_seconds})
        pairs = hloc_reference.query_pairs(reference, project.queries, work / "hloc" / "pairs-exhaustive.txt")
        results = work / "hloc" / "results_exhaustive.txt"
        _, _, spent = hloc_reference.localize(reference, project.queries, pairs, results, prepend_camera_name=True,
                                              config={"estimation": {"ransac": {"max_error": 12, "random_seed": 0}}})
        metrics = steps.evaluate(project.gt, results, project.list_test)
        row["queries"]["hloc (exhaustive)"] = {"s/query": sum(spent.values()) / metrics["num_images"],
                                               "median cm": metrics["median_t_cm"]}
    row["build"], row["cached"] = dict(seconds.values), sorted(seconds.cached)
    return row


STRECHA = ("castle", "herzjesu")
# one build each, in a fresh interpreter; the last line of stdout is the JSON of its seconds
SGLOC_BUILD = ("import json, sys; from sgloc_colmap import build_map; "
               "result = build_map.main(sys.argv[1], sys.argv[2], sys.argv[3], preset='cpu', overwrite=True, "
               "**json.loads(sys.argv[4])); print(json.dumps(result['seconds']))")
HLOC_BUILD = ("import json, sys; from pathlib import Path; from recipes import hloc_reference; "
              "hloc_reference.import_hloc(sys.argv[5]); "
              "reference = hloc_reference.build_reference(Path(sys.argv[1]), Path(sys.argv[2]), "
              "json.loads(sys.argv[3]), Path(sys.argv[4])); print(json.dumps(reference.build_seconds))")


def fresh_process(code: str, *argv: str) -> Any:
    """Run ``code`` in a new interpreter from the repository root; the JSON of its last stdout line."""
    done = subprocess.run([sys.executable, "-c", code, *argv], cwd=localize.ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"a timed build failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def strecha_builds(scene: str, args: argparse.Namespace) -> dict[str, Any]:
    """``args.repeats`` sgloc builds of the scene's query-odd mapping images, each followed by hloc's reference."""
    split = suite.scene_splits(scene)[0]
    work = (args.work_dir / "strecha" / scene).resolve()
    project = colmap_project.split_project(split.model, split.images, work / "split", split.queries,
                                           args.source_features, num_neighbors=args.num_neighbors,
                                           mapping_names=split.mapping)
    row: dict[str, Any] = {"scene": scene, "images": len(split.mapping), "sgloc": [], "hloc": []}
    for _ in range(args.repeats):
        shutil.rmtree(work / "map", ignore_errors=True)
        stages = fresh_process(SGLOC_BUILD, str(project.mapping_model), str(split.images), str(work / "map"),
                               json.dumps(args.overrides))
        row["sgloc"].append(sum(stages.values()))
        shutil.rmtree(work / "hloc", ignore_errors=True)
        row["hloc"].append(fresh_process(HLOC_BUILD, str(project.mapping_model), str(split.images),
                                         json.dumps(split.mapping), str(work / "hloc"), str(args.hloc)))
    return row


def print_strecha(rows: list[dict[str, Any]], assignments: list[str]) -> None:
    setting = "".join(f", --set {a}" for a in assignments)
    print("\nMap build against hloc SIFT's reference, each build in a fresh process, in turn "
          f"(`cpu` preset{setting}):\n")
    print("| split (mapping images) | sgloc build s | hloc reference s | sgloc / hloc |\n|---|---|---|---|")
    for r in rows:
        pairs = [f"{s:.1f} / {h:.2f} ({s / h:.0f}x)" for s, h in zip(r["sgloc"], r["hloc"])]
        sgloc, hloc = statistics.median(r["sgloc"]), statistics.median(r["hloc"])
        print(f"| {r['scene']} ({r['images']}) | {', '.join(f'{s:.1f}' for s in r['sgloc'])}; median {sgloc:.1f} | "
              f"{', '.join(f'{h:.2f}' for h in r['hloc'])}; median {hloc:.2f} | {sgloc / hloc:.1f}x of medians "
              f"({'; '.join(pairs)}) |")


def print_tables(rows: list[dict[str, Any]]) -> None:
    has_hloc = any("hloc reference" in r["build"] for r in rows)
    print("\nMap build, seconds per stage (RedKitchen, `cpu` preset):\n")
    head = ["frames", "submaps", *BUILD_STAGES, "sgloc total"]
    head += ["hloc reference", "sgloc / hloc"] if has_hloc else []
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        b = r["build"]
        total = sum(b.get(s, 0.0) for s in BUILD_STAGES)
        cells = [str(r["frames"]), str(r["submaps"])]
        cells += [f"{b[s]:.0f}{' (cached)' if s in r['cached'] else ''}" if s in b else "-" for s in BUILD_STAGES]
        cells.append(f"{total:.0f}")
        if has_hloc:
            hloc = b.get("hloc reference")
            cells += ([f"{hloc:.0f}{' (cached)' if 'hloc reference' in r['cached'] else ''}", f"{total / hloc:.1f}x"]
                      if hloc else ["-", "-"])
        print("| " + " | ".join(cells) + " |")
    methods = list(dict.fromkeys(m for r in rows for m in r["queries"]))
    print("\nPer query against the number of references (s/query, median cm):\n")
    print("| references | " + " | ".join(methods) + " |\n|---|" + "---|" * len(methods))
    for r in rows:
        cells = [f"{q['s/query']:.2f} s, {q['median cm']:.2f} cm{' (cached)' if q.get('cached') else ''}"
                 if (q := r["queries"].get(m)) else "-" for m in methods]
        print(f"| {r['frames']} | " + " | ".join(cells) + " |")


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = [r["frames"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    bottom = np.zeros(len(rows))
    for stage in BUILD_STAGES:
        values = np.array([r["build"].get(stage, 0.0) for r in rows])
        left.bar([str(f) for f in frames], values, bottom=bottom, label=stage)
        bottom += values
    if any("hloc reference" in r["build"] for r in rows):
        left.plot([str(f) for f in frames], [r["build"].get("hloc reference", np.nan) for r in rows], "k-o",
                  label="hloc reference")
    left.set(xlabel="mapping images", ylabel="seconds", title="map build")
    left.legend(fontsize=7)
    for method in dict.fromkeys(m for r in rows for m in r["queries"]):
        right.plot(frames, [r["queries"].get(method, {}).get("s/query", np.nan) for r in rows], "-o", label=method)
    right.set_xscale("log", base=2)
    right.set_xticks(frames, [str(f) for f in frames])
    right.set(xlabel="references (mapping images)", ylabel="seconds per query", title="query", ylim=(0, None))
    right.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    logger.info(f"wrote {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", nargs="+", type=int,
                        help="mapping images per map (at most 80: the pseudo ground truth's frames in 0-395; "
                             "default 20 40 80, none with --strecha)")
    parser.add_argument("--strecha", nargs="*", choices=STRECHA,
                        help="time the Strecha splits' builds against hloc's reference instead (no scene: both)")
    parser.add_argument("--repeats", type=int, default=3, help="builds of each Strecha split (--strecha)")
    parser.add_argument("--queries", type=int, default=10, help="query frames (of 400-495)")
    parser.add_argument("--iterations", type=int, help="mapping iterations (default: the cpu preset's)")
    parser.add_argument("--source-features", default="sift", help="feature preset of the known-pose triangulation")
    parser.add_argument("--num-neighbors", type=int, default=5, help="pairs per image in known-pose triangulation")
    parser.add_argument("--hloc", nargs="?", type=Path, const=hloc_reference.SHARED_HLOC, default=None,
                        help="also real hloc (an installed one, or the checkout at this path)")
    parser.add_argument("--plot", type=Path, help="draw both tables into this PNG")
    parser.add_argument("--set", dest="assignments", action="append", metavar="FIELD=VALUE", default=[],
                        help="override one MappingConf field of the --strecha builds (repeatable)")
    parser.add_argument("--work-dir", type=Path, default=localize.ROOT / "outputs" / "bench_cost")
    args = parser.parse_args()
    if args.assignments and (args.strecha is None or args.frames):
        raise SystemExit("--set: only with --strecha and no --frames (the scaling maps are cached by size alone)")
    try:  # a typo fails before any build
        args.overrides = parse_assignments(args.assignments)
        make_mapping_conf("cpu", **args.overrides)
    except InputError as error:
        raise SystemExit(str(error)) from None
    if args.strecha is not None:
        args.hloc = args.hloc or hloc_reference.SHARED_HLOC  # the point of the comparison
    if args.hloc is not None and hloc_reference.import_hloc(args.hloc) is None:
        raise SystemExit(f"--hloc: no hloc package in {args.hloc} and none installed")
    if args.strecha is not None:
        print_strecha([strecha_builds(scene, args) for scene in args.strecha or STRECHA], args.assignments)
        if not args.frames:
            return
    if not REDKITCHEN.is_dir():
        raise SystemExit(f"{REDKITCHEN} not found")
    rows = [measure(n, args) for n in sorted(args.frames or [20, 40, 80])]
    print_tables(rows)
    if args.plot:
        plot(rows, args.plot)


if __name__ == "__main__":
    main()
