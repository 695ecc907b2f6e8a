"""``sgloc``: command-line entry point. Thin: each subcommand parses its arguments and calls a module's main."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence
from types import ModuleType

from . import __version__
from .tool import run_tool

# subcommand: (module of sgloc_colmap, help); "convert" takes a kind: (module of data_tools, help)
COMMANDS = {
    "map": ("build_map", "build a semantic 3DGS map (splats, submaps, retrieval model) from a COLMAP project"),
    "submaps": ("submaps", "(re)build the submaps of a map directory"),
    "pairs": ("pairs_from_semantic_retrieval", "hloc retrieval pairs from the map's semantic retrieval"),
    "localize": ("localize_sfm", "localize query images against a map (hloc results file and logs)"),
    "evaluate": ("evaluate", "median errors and recalls of a results file (hloc protocol)"),
    "demo": ("demo", "run the pipeline on a generated scene"),
    "config": ("config_show", "show the resolved configuration of map or localize (--conf, --set)"),
    "view": ("viewer", "interactive 3D viewer of a map and of localization results, in the browser"),
    "track": ("track", "pose the frames of a video or image sequence against a map, in order (tracking)"),
}
CONVERTERS = {
    "7scenes": ("seven_scenes", "one 7-Scenes scene -> sfm/, gt/, query list, test list"),
    "12scenes": ("twelve_scenes", "one 12-Scenes scene -> sfm/, gt/, query list, test list"),
    "colmap": ("colmap_project", "check a COLMAP project (model + images) before mapping"),
    "triangulate": ("triangulation", "known-pose triangulation: add 3D points to a posed model"),
    "synthetic": ("synthetic_scene", "generate the synthetic demo room (7-Scenes / 12-Scenes layouts)"),
}


def _own_module(name: str) -> ModuleType:
    return importlib.import_module(f"{__package__}.{name}")


def _converter(name: str) -> ModuleType:
    # imported by name, not through importlib, so that the import contracts see sgloc's one use of data_tools
    from data_tools import colmap_project, seven_scenes, synthetic_scene, triangulation, twelve_scenes

    modules = (colmap_project, seven_scenes, synthetic_scene, triangulation, twelve_scenes)
    return {module.__name__.rsplit(".", 1)[1]: module for module in modules}[name]


def _add_commands(subparsers: argparse._SubParsersAction, commands: dict[str, tuple[str, str]],
                  load: Callable[[str], ModuleType], wanted: str | None) -> None:
    """One subcommand per entry, each backed by an hloc-style module (its docstring, ``add_arguments`` and
    ``run_from_args``). Only ``wanted``'s module is imported (every one's when it is None): the others get their
    name and help, all that a parse that does not run them reads, and a command pays for its own imports alone."""
    for name, (module_name, help_text) in commands.items():
        if wanted is not None and name != wanted:
            subparsers.add_parser(name, help=help_text)
            continue
        module = load(module_name)
        sub = subparsers.add_parser(name, help=help_text, description=module.__doc__,
                                    formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(sub)
        sub.set_defaults(run=module.run_from_args)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``sgloc`` parser for ``argv`` (its subcommand's arguments only; None: every subcommand's)."""
    positional = None if argv is None else [a for a in argv if not a.startswith("-")]
    command = None if positional is None else positional[0] if positional else ""
    kind = None if positional is None else positional[1] if len(positional) > 1 else ""
    parser = argparse.ArgumentParser(prog="sgloc",
                                     description="Semantic localization against 3DGS maps of COLMAP projects.")
    parser.add_argument("--version", action="version", version=f"sgloc_colmap {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    convert = subparsers.add_parser("convert", help="convert datasets and prepare COLMAP projects")
    kinds = convert.add_subparsers(dest="kind", required=True, metavar="KIND")
    _add_commands(kinds, CONVERTERS, _converter, kind if command in (None, "convert") else "")
    _add_commands(subparsers, COMMANDS, _own_module, command)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    return run_tool(args.run, args)


if __name__ == "__main__":
    sys.exit(main())
