"""Semantic splat mapping: 3DGS training with Gaussian Grouping identities from a COLMAP project.

``main`` / ``add_arguments`` / ``run_from_args`` are ``sgloc map``; :class:`SplatMap` loads and renders a map
directory (see :mod:`.splat_map` for its layout).
"""

from .config import PRESETS, MappingConf, make_conf
from .pipeline import add_arguments, main, run_from_args
from .splat_map import FORMAT_VERSION, SplatMap

__all__ = ["FORMAT_VERSION", "PRESETS", "MappingConf", "SplatMap", "add_arguments", "main", "make_conf",
           "run_from_args"]
