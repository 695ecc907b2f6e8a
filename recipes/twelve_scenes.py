"""12-Scenes: dataset root -> convert (data_tools.twelve_scenes) -> map -> localize the test split -> evaluate.

    python -m recipes.twelve_scenes --dataset 12SCENES_ROOT --outputs OUT [--scenes apt1/kitchen ...]
        [--frame-step 10] [--every N] [--max-queries N] [--preset cpu] [--refine pnp]

A scene is a folder with ``info.txt``, ``split.txt`` and ``data/`` (e.g. ``apt1/kitchen``); ``OUT/<scene>/`` holds
``converted/``, ``map/`` and ``results_<refine>.txt``; every step is skipped when its output exists.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sgloc_colmap.errors import InputError

from . import steps


def find_scenes(dataset: Path, scenes: list[str] | None) -> list[str]:
    """The requested scenes, or every folder under ``dataset`` (two levels deep at most) with an ``info.txt``."""
    if scenes:
        missing = [s for s in scenes if not (dataset / s / "info.txt").is_file()]
        if missing:
            raise InputError(f"not 12-Scenes scene folder(s) (no info.txt): {', '.join(missing)}", dataset)
        return scenes
    found = sorted(str(p.parent.relative_to(dataset)) for pattern in ("*/info.txt", "*/*/info.txt")
                   for p in dataset.glob(pattern))
    if not found:
        raise InputError("no 12-Scenes scene (a folder with info.txt, e.g. apt1/kitchen)", dataset)
    return found


def main(dataset: Path, outputs: Path, scenes: list[str] | None = None, frame_step: int = 1,
         every: int | None = None, max_queries: int | None = None, preset: str = "cpu",
         iterations: int | None = None, max_side: int | None = None, refine: str = "pnp", topk: int | None = None
         ) -> dict[str, dict[str, Any]]:
    """Run the recipe on each scene; returns {scene: metrics}."""
    from data_tools import twelve_scenes

    dataset, outputs = Path(dataset), Path(outputs)
    def convert(scene_dir: Path, out_dir: Path) -> None:
        twelve_scenes.main(scene_dir, out_dir, frame_step=frame_step)

    return steps.run_scenes(dataset, outputs, find_scenes(dataset, scenes), convert, preset=preset,
                            iterations=iterations, max_side=max_side, every=every, refine=refine, topk=topk,
                            max_queries=max_queries)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="12-Scenes root (holds apt1/, apt2/, ...)")
    parser.add_argument("--scenes", nargs="+", help="scene folders relative to the root (default: all found)")
    parser.add_argument("--frame-step", type=int, default=1, help="convert every N-th training frame")
    parser.add_argument("--every", type=int, help="map from every N-th converted training frame")
    parser.add_argument("--max-queries", type=int, help="localize this many evenly spaced test frames per scene")
    steps.add_pipeline_arguments(parser)


def run_from_args(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    return main(args.dataset, args.outputs, args.scenes, args.frame_step, args.every, args.max_queries,
                args.preset, args.iterations, args.max_side, args.refine, args.topk)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run_from_args(parser.parse_args())
