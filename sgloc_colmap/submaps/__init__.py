"""Submaps: cubes of the map centred on mapping poses sampled at a fixed interval, with their 3D instances.

``build_submaps(map_dir, conf)`` builds and stores them in ``MAP_DIR/submaps/``, ``load_submaps(map_dir)`` reads
them back; ``main`` / ``add_arguments`` / ``run_from_args`` are ``sgloc submaps MAP_DIR``. :class:`MapViews` gives
the mapping views (poses, cameras, pixels) of a map directory.
"""

from typing import Any

from .config import SubmapConf, make_submap_conf
from .sampling import (
    alike_membership,
    assign_to_cubes,
    assign_to_submaps,
    camera_centre,
    camera_extent,
    cube_membership,
    heading_angles,
    sample_poses,
    sample_positions,
    viewing_direction,
)
from .storage import FORMAT_VERSION, load_submaps, read_submaps_info, write_submaps
from .submap import Submap, SubmapInstance
from .views import MapView, MapViews, read_map_info, views_by_proximity

__all__ = [
    "FORMAT_VERSION", "MapView", "MapViews", "Submap", "SubmapConf", "SubmapInstance", "add_arguments",
    "alike_membership", "assign_to_cubes", "assign_to_submaps", "build_submaps", "camera_centre", "camera_extent",
    "cube_membership", "heading_angles", "load_submaps", "main", "make_submap_conf", "read_map_info",
    "read_submaps_info", "run_from_args", "sample_poses", "sample_positions", "sample_submap_views",
    "viewing_direction", "views_by_proximity", "write_submaps",
]

_BUILD = ("add_arguments", "build_submaps", "main", "run_from_args", "sample_submap_views")


def __getattr__(name: str) -> Any:
    # The builder is imported on first use, not with the package: `python -m sgloc_colmap.submaps.build` must find
    # it unimported (runpy warns about a module run as __main__ that its package already imported).
    if name in _BUILD:
        from . import build

        return getattr(build, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
