"""7-Scenes: dataset root -> convert (data_tools.seven_scenes) -> map -> localize the test split -> evaluate.

    python -m recipes.seven_scenes --dataset 7SCENES_ROOT --outputs OUT [--scenes chess fire ...]
        [--pgt PGT_DIR] [--frame-step 10] [--every N] [--max-queries N] [--preset cpu] [--refine pnp]

``--pgt``: a folder of pseudo-GT pose files named ``<scene>*.txt`` (e.g. the SfM pseudo ground truth of Brachmann
et al., ICCV 2021, as hloc's 7-Scenes pipeline uses) that replace the dataset's depth-camera poses. Per scene
``OUT/<scene>/`` holds ``converted/``, ``map/`` and ``results_<refine>.txt``; every step is skipped when its output
exists, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sgloc_colmap.errors import InputError

from . import steps

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")


def find_scenes(dataset: Path, scenes: list[str] | None) -> list[str]:
    """The requested scenes, or every folder of ``dataset`` with ``seq-XX`` subfolders."""
    if scenes:
        missing = [s for s in scenes if not (dataset / s).is_dir()]
        if missing:
            raise InputError(f"scene folder(s) not found: {', '.join(missing)}", dataset)
        return scenes
    found = sorted(p.name for p in dataset.iterdir() if p.is_dir() and any(p.glob("seq-*")))
    if not found:
        raise InputError(f"no 7-Scenes scene (a folder with seq-XX subfolders, e.g. {', '.join(SCENES)})", dataset)
    return found


def main(dataset: Path, outputs: Path, scenes: list[str] | None = None, pgt: Path | None = None,
         frame_step: int = 1, every: int | None = None, max_queries: int | None = None, preset: str = "cpu",
         iterations: int | None = None, max_side: int | None = None, refine: str = "pnp", topk: int | None = None
         ) -> dict[str, dict[str, Any]]:
    """Run the recipe on each scene; returns {scene: metrics}."""
    from data_tools import seven_scenes

    dataset, outputs = Path(dataset), Path(outputs)
    pgt_files = sorted(Path(pgt).glob("*.txt")) if pgt is not None else None

    def convert(scene_dir: Path, out_dir: Path) -> None:
        own = [f for f in pgt_files if f.name.startswith(scene_dir.name)] if pgt_files is not None else None
        seven_scenes.main(scene_dir, out_dir, pgt=own, frame_step=frame_step)

    return steps.run_scenes(dataset, outputs, find_scenes(dataset, scenes), convert, preset=preset,
                            iterations=iterations, max_side=max_side, every=every, refine=refine, topk=topk,
                            max_queries=max_queries)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="7-Scenes root (holds chess/, fire/, ...)")
    parser.add_argument("--scenes", nargs="+", help=f"default: every scene found ({', '.join(SCENES)})")
    parser.add_argument("--pgt", type=Path, help="folder of pseudo-GT pose files <scene>*.txt")
    parser.add_argument("--frame-step", type=int, default=1, help="convert every N-th training frame")
    parser.add_argument("--every", type=int, help="map from every N-th converted training frame")
    parser.add_argument("--max-queries", type=int, help="localize this many evenly spaced test frames per scene")
    steps.add_pipeline_arguments(parser)


def run_from_args(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    return main(args.dataset, args.outputs, args.scenes, args.pgt, args.frame_step, args.every, args.max_queries,
                args.preset, args.iterations, args.max_side, args.refine, args.topk)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run_from_args(parser.parse_args())
