"""``sgloc``: command-line entry point. Thin: each subcommand parses its arguments and calls a module's main."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from types import ModuleType

from . import __version__, evaluate, logger
from .errors import InputError

NOT_YET = {
    "localize": ("localize query images against a map", "the fine stage and localizer (issue 6)"),
}


def _add_module_command(subparsers: argparse._SubParsersAction, name: str, module: ModuleType, help_text: str) -> None:
    """A subcommand backed by an hloc-style module: its docstring, ``add_arguments`` and ``run_from_args``."""
    sub = subparsers.add_parser(name, help=help_text, description=module.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(sub)
    sub.set_defaults(run=module.run_from_args)


def _convert_parser(subparsers: argparse._SubParsersAction) -> None:
    from data_tools import colmap_project, seven_scenes, synthetic_scene, triangulation, twelve_scenes

    convert = subparsers.add_parser("convert", help="convert datasets and prepare COLMAP projects")
    kinds = convert.add_subparsers(dest="kind", required=True, metavar="KIND")
    for name, module, help_text in (
        ("7scenes", seven_scenes, "one 7-Scenes scene -> sfm/, gt/, query list, test list"),
        ("12scenes", twelve_scenes, "one 12-Scenes scene -> sfm/, gt/, query list, test list"),
        ("colmap", colmap_project, "check a COLMAP project (model + images) before mapping"),
        ("triangulate", triangulation, "known-pose triangulation: add 3D points to a posed model"),
        ("synthetic", synthetic_scene, "generate the synthetic demo room (7-Scenes / 12-Scenes layouts)"),
    ):
        _add_module_command(kinds, name, module, help_text)


def _not_yet(name: str, planned: str) -> Callable[[argparse.Namespace], None]:
    def run(args: argparse.Namespace) -> None:
        raise SystemExit(f"sgloc {name}: not implemented yet; it comes with {planned}.")
    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sgloc", description="Semantic localization against 3DGS maps of COLMAP projects.")
    parser.add_argument("--version", action="version", version=f"sgloc_colmap {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _convert_parser(subparsers)
    for name, (help_text, planned) in NOT_YET.items():
        sub = subparsers.add_parser(name, help=f"{help_text} [not implemented yet]",
                                    description=f"{help_text}. Not implemented yet: it comes with {planned}.")
        sub.set_defaults(run=_not_yet(name, planned))
    from . import build_map, demo, submaps

    for name, module, help_text in (
        ("map", build_map, "build a semantic 3DGS map (splats, submaps, retrieval model) from a COLMAP project"),
        ("submaps", submaps, "(re)build the submaps of a map directory"),
        ("evaluate", evaluate, "median errors and recalls of a results file (hloc protocol)"),
        ("demo", demo, "run the pipeline on a generated scene"),
    ):
        _add_module_command(subparsers, name, module, help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    args, unknown = build_parser().parse_known_args(argv)
    if unknown and args.command not in NOT_YET:
        build_parser().parse_args(argv)  # let argparse report the unknown arguments
    try:
        args.run(args)
    except InputError as e:
        logger.error(str(e))
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
