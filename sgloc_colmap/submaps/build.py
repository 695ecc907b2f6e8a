"""``sgloc submaps``: cut a map into submaps, cubes centred on mapping poses sampled at a fixed interval.

    sgloc submaps MAP_DIR [--interval M] [--heading-interval DEG] [--side M] [--context M] [--max-points N]
                          [--frustum-margin F]

Every mapping view (training and held-out) is a candidate centre; sampled in name order, a view is kept unless
a kept one is both within ``interval`` metres and within ``heading_interval`` degrees of viewing direction (so one
place gets a submap per way it was looked at). A submap's region is the cube of side ``side`` on its centre (a
pose there belongs to it); it keeps the instances with Gaussians inside the larger context cube of side
``context`` on the same centre that its camera sees (see :class:`.submap.SubmapInstance`). Writes
``MAP_DIR/submaps/`` (see :mod:`.storage`).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import pycolmap

from .. import logger
from ..errors import InputError
from ..io import check_writable, intrinsics_matrix
from .config import SubmapConf, make_submap_conf
from .sampling import camera_centre, camera_extent, cube_membership, sample_poses, viewing_direction
from .storage import SUBMAPS_DIR, SUBMAPS_JSON, load_submaps, write_submaps
from .submap import Submap, SubmapInstance
from .views import MapView, MapViews


def map_gaussians(map_dir: Path) -> dict[str, np.ndarray]:
    """Centres [N, 3], colours [N, 3], opacities [N] and instance ids [N] of a map's Gaussians (numpy, CPU)."""
    from ..mapping import SplatMap  # the map's file formats are the mapping package's business

    splat_map = SplatMap.load(map_dir)
    return {"means": splat_map.splats.means.numpy().astype(np.float64), "rgb": splat_map.colors().numpy(),
            "opacities": splat_map.splats.opacities.numpy(), "ids": splat_map.instance_ids.numpy()}


def in_view(points: np.ndarray, cam_from_world: np.ndarray, camera: pycolmap.Camera,
            margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Which world points [N, 3] a pinhole camera sees: in front of it and projecting inside its image enlarged
    by ``margin`` times its width and height on each side (no occlusion test).

    Returns:
        ([N] bool, [N, 3] the points in the camera frame).
    """
    cam = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    front = cam[:, 2] > 1e-6
    uv = cam @ intrinsics_matrix(camera).T
    u, v = uv[:, 0] / np.where(front, uv[:, 2], 1.0), uv[:, 1] / np.where(front, uv[:, 2], 1.0)
    du, dv = margin * camera.width, margin * camera.height
    seen = front & (u >= -du) & (u <= camera.width + du) & (v >= -dv) & (v <= camera.height + dv)
    return seen, cam


def median_view_depth(views: list[MapView], means: np.ndarray, max_points: int = 20_000) -> float | None:
    """Median over ``views`` of the median depth of the points [N, 3] each one sees (in its image, in front);
    None when no view sees any. A fixed random subset of at most ``max_points`` points is used."""
    if len(means) > max_points:
        means = means[np.random.default_rng(0).choice(len(means), max_points, replace=False)]
    depths = []
    for view in views:
        seen, cam = in_view(means, view.cam_from_world, view.camera)
        if seen.any():
            depths.append(np.median(cam[seen, 2]))
    return float(np.median(depths)) if depths else None


def submap_instances(view: MapView, context: float, gaussians: dict[str, np.ndarray], conf: SubmapConf,
                     rng: np.random.Generator) -> list[SubmapInstance]:
    """The instances of ``gaussians`` (already filtered to labelled, opaque ones) inside the context cube of a
    sampled view; with ``conf.frustum_margin`` set, only those it sees, described by their Gaussians it sees."""
    inside = cube_membership(gaussians["means"], view.center[None], context)[:, 0]
    ids, means, rgb = gaussians["ids"][inside], gaussians["means"][inside], gaussians["rgb"][inside]
    seen = np.ones(len(ids), bool)
    if conf.frustum_margin is not None:
        seen = in_view(means, view.cam_from_world, view.camera, conf.frustum_margin)[0]
    instances = []
    for instance in np.unique(ids):
        rows = np.flatnonzero(ids == instance)
        visible = rows[seen[rows]]
        if len(visible) < max(conf.min_instance_gaussians, conf.min_visible_fraction * len(rows)):
            continue
        pick = np.sort(rng.choice(visible, conf.max_points, replace=False)) if len(visible) > conf.max_points \
            else visible
        centroid = view.cam_from_world[:3, :3] @ means[visible].mean(0) + view.cam_from_world[:3, 3]
        instances.append(SubmapInstance(int(instance), means[pick].astype(np.float32), rgb[pick].astype(np.float32),
                                        rgb[visible].mean(0).astype(np.float32), len(visible),
                                        centroid.astype(np.float32)))
    return instances


def sample_submap_views(cams_from_world: np.ndarray, conf: SubmapConf, source: Path) -> tuple[np.ndarray, float]:
    """The mapping views that centre a submap, from their poses alone (a build plans with it before training).

    Args:
        cams_from_world: [N, 4, 4] the mapping views' poses, in name order; source: the file or folder they come from
            (named in the error).
    Returns:
        [S] increasing indices of the sampled views, and the interval in metres they were sampled at.
    Raises:
        InputError: the cameras are all at one place and ``conf.interval`` is not given.
    """
    poses = np.asarray(cams_from_world, dtype=np.float64).reshape(-1, 4, 4)
    centres = np.array([camera_centre(pose) for pose in poses]).reshape(-1, 3)
    interval = conf.interval or camera_extent(centres) / conf.interval_divisions
    if not interval > 0:
        raise InputError("all mapping cameras are at one place: give the submap interval explicitly (--interval)",
                         source)
    directions = np.array([viewing_direction(pose) for pose in poses]).reshape(-1, 3)
    return sample_poses(centres, directions, interval, conf.heading_interval), float(interval)


def build_submaps(map_dir: str | Path, conf: SubmapConf | dict | None = None) -> list[Submap]:
    """Build and store the submaps of a map directory (replacing any stored before).

    Args:
        map_dir: a map directory written by ``sgloc map``.
        conf: a :class:`SubmapConf`, a dict of its fields, or None for the defaults.
    Returns:
        The submaps, in id order (as :func:`load_submaps` reads them back).
    Raises:
        InputError: not a map directory, or an unusable configuration.
    """
    start = time.perf_counter()
    map_dir, conf = Path(map_dir), make_submap_conf(conf)
    map_views = MapViews(map_dir)
    views = map_views.views
    check_writable(map_dir / SUBMAPS_DIR / SUBMAPS_JSON, "submaps folder")
    chosen, interval = sample_submap_views(np.array([v.cam_from_world for v in views]), conf, map_dir)
    side = conf.side or conf.side_intervals * interval
    gaussians = map_gaussians(map_dir)
    keep = (gaussians["ids"] > 0) & (gaussians["opacities"] >= conf.min_opacity)
    gaussians = {k: v[keep] for k, v in gaussians.items()}
    if not map_views.info.get("configuration", {}).get("identity", True):
        logger.info(f"{map_dir}: the map was trained without identities: its submaps hold no instances")
    elif not keep.any():
        logger.warning(f"{map_dir}: the map has no Gaussians with an instance: every submap is empty and semantic "
                       "retrieval will fall back to global descriptors")
    sampled = [views[i] for i in chosen]
    depth = median_view_depth(sampled, gaussians["means"])
    context = conf.context or max(side, conf.context_depths * depth if depth else side)
    submaps = []
    for k, view in enumerate(sampled):
        instances = submap_instances(view, context, gaussians, conf, np.random.default_rng([conf.seed, k]))
        submaps.append(Submap(k, view.name, view.cam_from_world, side, context, instances))
    empty = [s.id for s in submaps if not s.instances]
    if empty and keep.any():
        logger.warning(f"{len(empty)} of {len(submaps)} submaps have no instances (ids {empty[:10]}"
                       f"{'...' if len(empty) > 10 else ''}): semantic retrieval ranks them by global descriptors")
    info = {"configuration": dataclasses.asdict(conf), "interval": interval, "side": side, "context": context,
            "camera_extent": camera_extent(np.array([v.center for v in views])), "median_view_depth": depth,
            "num_views": len(views)}
    write_submaps(map_dir, submaps, info)
    counts = [len(s.instances) for s in submaps]
    logger.info(f"Wrote {len(submaps)} submaps (interval {interval:.3f} m, region side {side:.3f} m, context side "
                f"{context:.3f} m, {np.mean(counts):.1f} instances each on average) "
                f"in {time.perf_counter() - start:.1f} s")
    return load_submaps(map_dir)


def main(map_dir: str | Path, interval: float | None = None, side: float | None = None,
         context: float | None = None, max_points: int | None = None, heading_interval: float | None = None,
         frustum_margin: float | None = None, conf: SubmapConf | dict | None = None) -> list[Submap]:
    """``sgloc submaps``: :func:`build_submaps` with the CLI's overrides applied to ``conf``; a negative
    ``heading_interval`` / ``frustum_margin`` turns heading sampling / the frustum filter off (sets None)."""
    conf = make_submap_conf(conf, interval=interval, side=side, context=context, max_points=max_points)
    for name, value in (("heading_interval", heading_interval), ("frustum_margin", frustum_margin)):
        if value is not None:  # None means "not given" here, so a negative value stands for None
            conf = dataclasses.replace(conf, **{name: value if value >= 0 else None})
    conf.validate()
    return build_submaps(map_dir, conf)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map_dir", type=Path, help="map directory written by `sgloc map` (MAP_DIR)")
    parser.add_argument("--interval", type=float, default=None,
                        help="metres between sampled poses (default: camera extent / 8)")
    parser.add_argument("--side", type=float, default=None, help="region cube side in metres (default: 3 x interval)")
    parser.add_argument("--context", type=float, default=None,
                        help="context cube side in metres, where instances are gathered "
                        "(default: 2 x median view depth)")
    parser.add_argument("--max-points", type=int, default=None, help="points kept per instance point cloud")
    parser.add_argument("--heading-interval", type=float, default=None,
                        help="degrees between the viewing directions of submaps at one place (default: "
                        f"{SubmapConf.heading_interval}; -1: sample by position only)")
    parser.add_argument("--frustum-margin", type=float, default=None,
                        help="keep the instances a submap's camera sees in its image enlarged by this fraction on "
                        f"each side (default: {SubmapConf.frustum_margin}; -1: all instances of the context cube)")


def run_from_args(args: argparse.Namespace) -> list[Submap]:
    return main(args.map_dir, args.interval, args.side, args.context, args.max_points, args.heading_interval,
                args.frustum_margin)


if __name__ == "__main__":
    from ..tool import tool_main

    tool_main(__doc__, add_arguments, run_from_args)
