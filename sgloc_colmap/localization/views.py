"""Renders of the map at the coarse poses, made once and kept: the filter's small render and the first ``pnp``
round's render with its features and lifted keypoints.

Semantic retrieval returns submap poses, a fixed set, and the queries of a batch mostly share one camera, so the
filter and the first matcher round render the same (pose, camera) pairs again and again; rendering and extracting
features from a render cost more than the matching itself on a CPU. A :class:`RenderedView` depends only on the
pose, the camera (the query's working camera), the map's splats, the near culling, the feature conf and the lifting
thresholds, so :class:`ViewCache` keeps it in memory (least recently used dropped first) and on disk
(``MAP_DIR/cache/render_views/<key>.npz``; an entry is used only when it was made from the same splats file, by
size and time, and the same weight files), and ``sgloc map``'s last step
(:meth:`.localizer.Localizer.precompute_views`) makes the views of every submap for the cameras of the mapping
images, so the queries taken with them find theirs ready. A query with another camera makes its own on first use.
Cached and fresh views are the same numbers: the matching render is quantized to 8 bits before its features are
extracted (the precision the matcher and the tracker read an image at), and stored as such.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .. import logger
from ..features import Features, extract, extractor_version
from ..io import intrinsics_matrix, read_entry, write_entry
from ..mapping import SplatMap
from ..mapping.splat_map import SPLATS
from .config import LocalizerConf
from .geometry import lift, liftable
from .rendering import render_numpy

CACHE_DIR = Path("cache") / "render_views"
PRECOMPUTED = "precomputed.json"  # in each cache folder: what ``sgloc map`` made there


@dataclass
class RenderedView:
    """The map rendered at ``cam_from_world`` [4, 4] into a pinhole camera: ``rgb`` [H, W, 3] float32 in [0, 1];
    for matching also its ``features`` (COLMAP px of the render), the world point of each keypoint ``points3D``
    [N, 3] (NaN where the rendered depth cannot be trusted, :func:`.geometry.liftable`) and ``depth_scale``, the
    median rendered depth (scene units)."""

    rgb: np.ndarray
    features: Features | None = None
    points3D: np.ndarray | None = None
    depth_scale: float = 1.0

    def arrays(self) -> dict[str, np.ndarray]:
        arrays = {"rgb": self.rgb, "depth_scale": np.array(self.depth_scale)}
        if self.features is not None:
            arrays.update(self.features.arrays("features."), points3D=self.points3D)
        return arrays

    @classmethod
    def from_arrays(cls, f: Mapping[str, np.ndarray]) -> RenderedView:
        if "points3D" not in f:
            return cls(f["rgb"], depth_scale=float(f["depth_scale"]))
        return cls(f["rgb"], Features.from_arrays(f, "features."), f["points3D"], float(f["depth_scale"]))


def quantized(rgb: np.ndarray) -> np.ndarray:
    """``rgb`` at 8 bits per channel, as float32 in [0, 1] (what the matcher and the tracker see of it)."""
    return (np.round(np.clip(rgb, 0.0, 1.0) * 255.0) / 255.0).astype(np.float32)


def render_view(splat_map: SplatMap, cam_from_world: np.ndarray, camera: pycolmap.Camera, conf: LocalizerConf,
                matching: bool = True) -> RenderedView:
    """Render ``splat_map`` at ``cam_from_world`` [4, 4] into the pinhole ``camera``; with ``matching``, extract
    the render's features (``conf.feature_conf``) and lift them with the rendered depth."""
    render = render_numpy(splat_map, cam_from_world, camera, conf.execution.backend, conf.render.near_fraction)
    if not matching:
        return RenderedView(render["rgb"])
    rgb = quantized(render["rgb"])
    features = extract(rgb, conf.feature_conf)
    points = features.keypoints.astype(np.float64)
    ok = liftable(points, render["depth"], render["alpha"], conf.render.min_alpha, conf.render.max_depth_jump)
    points3D = np.full((len(points), 3), np.nan)
    points3D[ok] = lift(points[ok], render["depth"], intrinsics_matrix(camera), cam_from_world)
    visible = render["depth"][render["alpha"] > 0.5]
    return RenderedView(rgb, features, points3D, float(np.median(visible)) if visible.size else 1.0)


def _camera_key(camera: pycolmap.Camera) -> list:
    # rounded: the same camera reached through another chain of resizing may differ in the last bits
    return [camera.model.name, camera.width, camera.height, [round(float(p), 4) for p in camera.params]]


class ViewCache:
    """The :class:`RenderedView` of each (pose, camera) of one map, in memory and on disk.

    Args:
        splat_map: the map; conf: the localizer's conf (feature conf, lifting thresholds, renderer backend);
        cache_dir: the disk folder (None: memory only); max_cached: views kept in memory.
    """

    def __init__(self, splat_map: SplatMap, conf: LocalizerConf, cache_dir: str | Path | None,
                 max_cached: int = 256):
        self.map, self.conf, self.max_cached = splat_map, conf, max_cached
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self._views: OrderedDict[str, RenderedView] = OrderedDict()
        self.hits = self.misses = 0
        splats = None if splat_map.path is None else Path(splat_map.path) / SPLATS
        stat = splats.stat() if splats is not None and splats.is_file() else None
        self.version = json.dumps([None if stat is None else [stat.st_size, stat.st_mtime_ns], len(splat_map),
                                   splat_map.rasterize_mode, extractor_version(conf.feature_conf)])

    def key(self, cam_from_world: np.ndarray, camera: pycolmap.Camera, matching: bool) -> str:
        conf = self.conf
        # the near cut only when on: the renders of every Gaussian keep the keys they were stored under
        parts = [np.round(np.asarray(cam_from_world, np.float64)[:3], 9).tolist(), _camera_key(camera),
                 conf.execution.backend, matching] + ([conf.render.near_fraction] if conf.render.near_fraction else [])
        if matching:
            parts += [conf.feature_conf, conf.render.min_alpha, conf.render.max_depth_jump]
        return hashlib.blake2b(json.dumps(parts, sort_keys=True).encode(), digest_size=12).hexdigest()

    def get(self, cam_from_world: np.ndarray, camera: pycolmap.Camera, matching: bool = True) -> RenderedView:
        """The view at ``cam_from_world`` [4, 4] in ``camera``: from memory, from disk, or rendered (and kept)."""
        key = self.key(cam_from_world, camera, matching)
        if key in self._views:
            self.hits += 1
            self._views.move_to_end(key)
            return self._views[key]
        view = self._read(key)
        if view is None:
            self.misses += 1
            view = render_view(self.map, cam_from_world, camera, self.conf, matching)
            self._write(key, view)
        else:
            self.hits += 1
        self._views[key] = view
        while len(self._views) > self.max_cached:
            self._views.popitem(last=False)
        return view

    def _read(self, key: str) -> RenderedView | None:
        if self.cache_dir is None:
            return None
        arrays = read_entry(self.cache_dir / f"{key}.npz", self.version)
        return None if arrays is None else RenderedView.from_arrays(arrays)

    def _write(self, key: str, view: RenderedView) -> None:
        if self.cache_dir is None:
            return
        try:
            write_entry(self.cache_dir / f"{key}.npz", self.version, view.arrays())
        except OSError as e:  # a read-only map: memory only
            logger.warning(f"render views cache: cannot write in {self.cache_dir} ({e}); not caching on disk")
            self.cache_dir = None
