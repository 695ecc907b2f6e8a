"""Interactive 3D viewer of a map directory and of localization results, in the browser (viser).

``sgloc view MAP_DIR [--results RESULTS [--gt GT_MODEL]] [--queries LIST --images DIR] [--port 8080]
[--host 127.0.0.1]`` starts a local web server, prints its URL and serves until Ctrl-C. From Python,
``serve(map_dir, ...)`` returns the running ``viser.ViserServer`` (a notebook keeps using it; ``.stop()`` ends it).

Scene nodes (names are stable, for scripts and tests):
- ``/map/splats``: the Gaussians (RGB or colour-by-instance, a GUI control); ``/map/points``: the COLMAP points of
  the model the map was built from; ``/map/instances/<id>/box`` and ``.../label``: instance bounding boxes;
- ``/mapping/<image id>``: mapping cameras as frustums (a click shows the image, or a render where the image
  folder is gone); ``/submaps/<id>``: submap region cubes, coloured by the instances they hold;
- with ``--results``: ``/queries/<k>/estimate`` for each of the ``MAX_FRUSTUMS`` worst queries (k in the list's
  order, worst first), with ``--gt`` ``/queries/<k>/gt``; the other queries batched, so that a long sequence opens
  quickly: ``/queries/batched/estimates`` (their frustums as one set of lines, coloured by error),
  ``/queries/batched/gt`` and ``/queries/batched/centres`` (axes at the estimates, a click picks the query); the lines
  ``/queries/errors`` of every query, coloured by error; ``/selected/candidates/<i>``: the coarse candidates of the
  query picked (the chosen one highlighted);
- with the results of ``sgloc track`` (a sequence: its logs hold the track conf), ``/trajectory/estimate`` and with
  ``--gt`` ``/trajectory/gt``: lines through the camera centres of consecutive posed frames, in the sequence's
  order, the estimate's coloured by error.
A part the map or the arguments lack (instances, COLMAP points, submaps, retrieval, results) is named in the
panel's status text instead of being drawn.
"""

from __future__ import annotations

import argparse
import copy
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from . import logger
from .errors import InputError
from .evaluate import pose_errors
from .io import (
    camera_center,
    load_image,
    load_reconstruction,
    logs_path_for,
    matrix_from_rigid,
    parse_image_list,
    parse_poses,
    read_logs,
    scaled_size,
)
from .localization import LocalizerConf

MAX_POINTS = 200_000  # COLMAP points sent to the browser (a random subset beyond)
MAX_LISTED = 100  # query buttons in the panel (the worst ones); every query is still drawn
MAX_FRUSTUMS = 20  # queries (the worst ones) drawn as frustums of their own; the others as batched nodes (a scene
# node each takes the browser and the server a while: a long sequence would take a minute to open)
THUMBNAIL_SIDE = 320  # pixels, longer side of a mapping view shown on click
PANEL_SIDE = 480  # pixels, longer side of the query image of the query | render | overlay panel
GOOD, BAD = (0.01, 1.0), (1.0, 30.0)  # (m, deg): errors drawn green, and red, on a log scale in between


@dataclass
class QueryView:
    """One query of a results file: its pose estimate, ground truth and error (or None), its log entry and the
    camera and image to draw its panel with."""

    name: str
    estimate: pycolmap.Rigid3d | None
    gt: pycolmap.Rigid3d | None
    error: tuple[float, float] | None  # (m, deg)
    log: dict[str, Any]
    camera: pycolmap.Camera | None
    image: Path | None
    order: int = 0  # position in the logs (the order the queries were localized in: a sequence's), else the results

    @property
    def sort_key(self) -> tuple[float, str]:
        """Worst first: no estimate, then decreasing translation error (no ground truth: by name)."""
        if self.estimate is None:
            return -np.inf, self.name
        return (-self.error[0] if self.error else 0.0), self.name

    def label(self) -> str:
        if self.estimate is None:
            return f"{self.name}: not localized"
        if self.error is None:
            return self.name
        return f"{self.name}: {self.error[0] * 100:.1f} cm, {self.error[1]:.2f} deg"


def check_port(host: str, port: int) -> None:
    """Refuse a busy port up front: viser would otherwise quietly serve on the next free one.

    Raises:
        InputError: another process listens on ``host:port``.
    """
    if port == 0:  # the OS picks a free one
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds: TIME_WAIT is no conflict
        try:
            probe.bind((host, port))
        except OSError as e:
            raise InputError(f"cannot serve on {host}:{port} ({e.strerror}): pass another --port")


def _lookup(name: str, table: dict[str, Any]) -> Any:
    """``table[name]``, else the entry of its unique basename: hloc writes bare names unless prepend_camera_name."""
    if name in table:
        return table[name]
    base = name.split("/")[-1]
    matches = [v for k, v in table.items() if k.split("/")[-1] == base]
    return matches[0] if len(matches) == 1 else table.get(base)


def load_queries(results: Path, gt: Path | None, queries: Path | None, images: Path | None
                 ) -> tuple[list[QueryView], list[str]]:
    """The queries of a results file (with its logs, when there), worst first, and notes on what is missing.

    Raises:
        InputError: unreadable results, logs, ground-truth model or query list.
    """
    poses = parse_poses(results)
    notes = []
    logs: dict[str, Any] = {}
    if logs_path_for(results).is_file():
        logs = read_logs(results)
        logs = logs.get("loc", logs)
    else:
        notes.append(f"no logs next to the results ({logs_path_for(results).name}): no reasons, no candidates")
    gt_poses = {}
    if gt is not None:
        gt_poses = {im.name: im.cam_from_world() for im in load_reconstruction(gt).images.values() if im.has_pose}
    else:
        notes.append("no ground truth (--gt): errors are not shown")
    cameras = dict(parse_image_list(queries, with_intrinsics=True)) if queries is not None else {}
    if queries is None:
        notes.append("no query list and images (--queries, --images): the panel shows no query | render | overlay")
    names = list(logs) + [n for n in poses if _lookup(n, logs) is None]  # estimates the logs lack, if any
    views = []
    for order, name in enumerate(names):
        log = logs.get(name) or {}
        estimate = _lookup(name, poses)
        truth = _lookup(name, gt_poses)
        error = pose_errors(estimate, truth) if estimate is not None and truth is not None else None
        camera = _lookup(name, cameras) or (log.get("PnP_ret") or {}).get("camera")
        image = images / name if images is not None and queries is not None else None
        views.append(QueryView(name, estimate, truth, error, log if isinstance(log, dict) else {}, camera, image,
                               order))
    return sorted(views, key=lambda v: v.sort_key), notes


def is_sequence(results: Path) -> bool:
    """Whether a results file is a tracked sequence's (``sgloc track``: its logs hold the track conf)."""
    return logs_path_for(results).is_file() and "track" in read_logs(results)


def error_colour(error: tuple[float, float] | None) -> tuple[int, int, int]:
    """RGB 0-255: green at or below ``GOOD``, red at or above ``BAD`` (the worse of translation and rotation, log
    scale); blue without ground truth."""
    if error is None:
        return 40, 110, 255
    severity = max(np.log(max(e, g) / g) / np.log(b / g) for e, g, b in zip(error, GOOD, BAD))
    s = float(np.clip(severity, 0.0, 1.0))
    return round(255 * min(1.0, 2 * s)), round(255 * min(1.0, 2 * (1 - s))), 40


def instance_colours(ids: np.ndarray) -> np.ndarray:
    """[N, 3] float colours of instance ids [N]: the masks' colour table, grey for id 0 (no instance)."""
    from .segmentation.visualize import colorize_labels  # the segmentation package is slow to import: `sgloc -h`

    colours = colorize_labels(ids[:, None]).reshape(-1, 3).astype(np.float32) / 255.0
    colours[ids == 0] = 0.5
    return colours


def _wxyz(cam_from_world: pycolmap.Rigid3d) -> np.ndarray:
    """Quaternion (w, x, y, z) of world_from_cam: viser's frustums look along +z, y down, as COLMAP cameras."""
    x, y, z, w = cam_from_world.inverse().rotation.quat
    return np.array([w, x, y, z])


def _frustum(server: Any, name: str, pose: pycolmap.Rigid3d, camera: pycolmap.Camera | None, scale: float,
             colour: tuple[int, int, int]) -> Any:
    """A camera frustum at ``pose`` (60 deg, 4:3 without a camera)."""
    fov, aspect = np.deg2rad(60.0), 4 / 3
    if camera is not None:
        fov, aspect = 2 * np.arctan(camera.height / (2 * camera.focal_length_y)), camera.width / camera.height
    return server.scene.add_camera_frustum(name, fov=float(fov), aspect=float(aspect), scale=scale, color=colour,
                                           wxyz=_wxyz(pose), position=camera_center(pose))


def frustum_lines(poses: list[pycolmap.Rigid3d], cameras: list[pycolmap.Camera | None], scale: float) -> np.ndarray:
    """[8 N, 2, 3] line segments of the frustums that :func:`_frustum` draws (apex to the four corners, the four
    sides of the image), for many poses at once."""
    corners = []
    for camera in cameras:
        fov, aspect = np.deg2rad(60.0), 4 / 3
        if camera is not None:
            fov, aspect = 2 * np.arctan(camera.height / (2 * camera.focal_length_y)), camera.width / camera.height
        y = scale * np.tan(fov / 2)
        corners.append([[-aspect * y, -y, scale], [aspect * y, -y, scale], [aspect * y, y, scale],
                        [-aspect * y, y, scale]])
    corners = np.asarray(corners, np.float64).reshape(-1, 4, 3)
    rotations = np.array([p.rotation.matrix() for p in poses]).reshape(-1, 3, 3)
    centres = np.array([camera_center(p) for p in poses]).reshape(-1, 3)
    world = np.einsum("nji,nkj->nki", rotations, corners) + centres[:, None]  # R^T x + centre
    apex = np.repeat(centres[:, None], 4, axis=1)
    sides = np.stack([world, np.roll(world, -1, axis=1)], axis=2)
    return np.concatenate([np.stack([apex, world], axis=2), sides], axis=1).reshape(-1, 2, 3).astype(np.float32)


def centre_lines(poses: list[pycolmap.Rigid3d]) -> np.ndarray:
    """[N - 1, 2, 3] segments between consecutive camera centres."""
    centres = np.array([camera_center(p) for p in poses], np.float32).reshape(-1, 3)
    return np.stack([centres[:-1], centres[1:]], axis=1)


class Viewer:
    """The scene and GUI of one server; callbacks render with the map, one at a time."""

    def __init__(self, server: Any, splat_map: Any, queries: list[QueryView], notes: list[str],
                 sequence: bool = False) -> None:
        self.server, self.map, self.queries, self.sequence = server, splat_map, queries, sequence
        self.render_lock = threading.Lock()
        means = splat_map.splats.means.cpu().numpy()
        low, high = np.percentile(means, [2, 98], axis=0) if len(means) else (np.zeros(3), np.ones(3))
        self.extent = float(max(np.linalg.norm(high - low), 1e-3))  # of the scene, in model units
        self.scale = 0.04 * self.extent  # frustum size
        self.status = server.gui.add_markdown("")
        self.notes = list(notes)
        self.layers = server.gui.add_folder("Layers")
        self.mapping_panel = server.gui.add_folder("Mapping view", expand_by_default=False)
        with self.mapping_panel:
            self.mapping_text = server.gui.add_markdown("Click a mapping camera.")
            self.mapping_image = server.gui.add_image(np.zeros((2, 2, 3), np.uint8), visible=False)
        self.add_splats(means)
        self.add_points()
        self.add_instances()
        self.add_mapping_cameras()
        self.add_submaps()
        self.add_queries()
        self.status.content = "\n".join(f"- {line}" for line in self.notes)
        self.set_initial_camera(means)

    def set_initial_camera(self, means: np.ndarray) -> None:
        """Start behind the mapping cameras, along their mean viewing direction, with their image up (COLMAP has
        no gravity): the map as the mapping images saw it, from further back."""
        poses = [im.cam_from_world() for im in self.map.reference.images.values()]
        if not poses:
            return
        rotations = np.array([p.rotation.matrix() for p in poses])  # rows: camera x, y, z axes in the world
        forward, down = rotations[:, 2].mean(axis=0), rotations[:, 1].mean(axis=0)
        forward /= max(np.linalg.norm(forward), 1e-9)
        centre = np.mean([camera_center(p) for p in poses], axis=0)
        depth = float(np.dot(np.median(means, axis=0) - centre, forward)) if len(means) else 1.0
        camera = self.server.initial_camera
        camera.position = centre - 0.2 * self.extent * forward
        camera.look_at = centre + max(depth, 0.1 * self.extent) * forward
        camera.up = -down

    def layer_toggle(self, label: str, node: str) -> None:
        """A checkbox in "Layers" that shows / hides the scene node ``node`` and its children."""
        with self.layers:
            box = self.server.gui.add_checkbox(label, initial_value=True)

        @box.on_update
        def _(_: Any) -> None:
            handle = self.server.scene.get_handle_by_name(node)
            if handle is not None:
                handle.visible = box.value

    def add_splats(self, means: np.ndarray) -> None:
        from .render.projection import quat_scale_to_matrix

        splats = self.map.splats
        m = quat_scale_to_matrix(splats.quats, splats.scales)
        covariances = (m @ m.transpose(-1, -2)).cpu().numpy()
        rgb = {"RGB": self.map.colors().clamp(0, 1).cpu().numpy(),
               "instance": instance_colours(self.map.instance_ids.cpu().numpy())}
        handle = self.server.scene.add_gaussian_splats(
            "/map/splats", centers=means, covariances=covariances, rgbs=rgb["RGB"],
            opacities=splats.opacities.cpu().numpy()[:, None])
        with self.layers:
            colour_by = self.server.gui.add_dropdown("Splat colours", tuple(rgb), initial_value="RGB")

        @colour_by.on_update
        def _(_: Any) -> None:
            handle.rgbs = rgb[colour_by.value]

        self.layer_toggle("splats", "/map/splats")
        self.notes.append(f"{len(means)} Gaussians, {len(self.map.instances)} instances")

    def add_points(self) -> None:
        source = (self.map.info.get("source") or {}).get("colmap")
        if not source or not Path(source).is_dir():
            self.notes.append(f"no COLMAP points: the source model {source} is not there" if source else
                              "no COLMAP points: the map records no source model")
            return
        points = load_reconstruction(source).points3D
        xyz = np.array([p.xyz for p in points.values()], np.float32).reshape(-1, 3)
        rgb = np.array([p.color for p in points.values()], np.uint8).reshape(-1, 3)
        if len(xyz) > MAX_POINTS:
            keep = np.random.default_rng(0).choice(len(xyz), MAX_POINTS, replace=False)
            xyz, rgb = xyz[keep], rgb[keep]
        self.server.scene.add_point_cloud("/map/points", points=xyz, colors=rgb, point_size=self.scale / 20,
                                          visible=False)  # under the splats; the checkbox shows them
        with self.layers:
            box = self.server.gui.add_checkbox("COLMAP points", initial_value=False)

        @box.on_update
        def _(_: Any) -> None:
            self.server.scene.get_handle_by_name("/map/points").visible = box.value

    def add_instances(self) -> None:
        if not self.map.instances:
            self.notes.append("no instances in this map: no labels, no colour-by-instance")
            return
        ids = np.array([row["id"] for row in self.map.instances])
        for row, colour in zip(self.map.instances, (instance_colours(ids) * 255).astype(int)):
            low, high = np.array(row["bbox_min"]), np.array(row["bbox_max"])
            name = f"/map/instances/{row['id']}"
            self.server.scene.add_box(f"{name}/box", color=tuple(colour), dimensions=np.maximum(high - low, 1e-3),
                                      position=(low + high) / 2, wireframe=True)
            self.server.scene.add_label(f"{name}/label", f"instance {row['id']} ({row['num_gaussians']})",
                                        position=np.array(row["centroid"]))
        self.layer_toggle("instances", "/map/instances")

    def add_mapping_cameras(self) -> None:
        reference = self.map.reference
        for image in reference.images.values():
            pose, camera = image.cam_from_world(), reference.cameras[image.camera_id]
            handle = _frustum(self.server, f"/mapping/{image.image_id}", pose, camera, self.scale, (90, 90, 90))
            handle.on_click(lambda _, image=image: self.show_mapping_view(image))
        self.layer_toggle("mapping cameras", "/mapping")

    def show_mapping_view(self, image: pycolmap.Image) -> None:
        """The mapping image of a clicked frustum, from the map's source folder, else rendered from the map."""
        from .localization.rendering import render_numpy

        folder = (self.map.info.get("source") or {}).get("images")
        path = Path(folder or "") / image.name
        if folder and path.is_file():
            pixels, where = load_image(path, max_side=THUMBNAIL_SIDE)[0], "image"
        else:
            camera = copy.deepcopy(self.map.reference.cameras[image.camera_id])
            camera.rescale(*scaled_size(camera.width, camera.height, THUMBNAIL_SIDE))
            with self.render_lock:
                pixels = render_numpy(self.map, matrix_from_rigid(image.cam_from_world()), camera)["rgb"]
            where = "render of the map (the image folder is not there)"
        self.mapping_panel.expand_by_default = True
        self.mapping_text.content = f"**{image.name}** ({where})"
        self.mapping_image.image = (np.clip(pixels, 0, 1) * 255).astype(np.uint8)
        self.mapping_image.visible = True

    def add_submaps(self) -> None:
        from .submaps import load_submaps
        from .submaps.storage import SUBMAPS_DIR, SUBMAPS_JSON

        if not (self.map.path / SUBMAPS_DIR / SUBMAPS_JSON).is_file():
            self.notes.append("no submaps: run `sgloc submaps MAP_DIR`")
        else:
            submaps = load_submaps(self.map.path)
            for submap in submaps:
                ids = np.array([inst.instance_id for inst in submap.instances], np.int64)
                weights = np.array([inst.num_gaussians for inst in submap.instances], np.float64)
                colour = (instance_colours(ids).T @ weights / weights.sum() if len(ids) else np.full(3, 0.5))
                self.server.scene.add_box(f"/submaps/{submap.id}", color=tuple((colour * 255).astype(int)),
                                          dimensions=(submap.side,) * 3, position=submap.center, wireframe=True)
            self.layer_toggle("submaps", "/submaps")
            self.notes.append(f"{len(submaps)} submaps")
            # a map of at most every_submap_limit submaps needs none: the localizer takes every one
            trained = (self.map.path / "retrieval" / "retrieval.json").is_file()
            if len(submaps) > LocalizerConf().every_submap_limit and not trained:
                self.notes.append("no semantic retrieval model: run `sgloc map` (localize with --retrieval pairs)")

    def add_queries(self) -> None:
        if not self.queries:
            self.notes.append("no results: pass --results RESULTS to see localized queries")
            return
        for k, query in enumerate(self.queries[:MAX_FRUSTUMS]):  # the worst ones: frustums of their own
            if query.estimate is not None:
                handle = _frustum(self.server, f"/queries/{k}/estimate", query.estimate, query.camera, self.scale,
                                  error_colour(query.error))
                handle.on_click(lambda _, query=query: self.show_query(query))
            if query.gt is not None:
                _frustum(self.server, f"/queries/{k}/gt", query.gt, query.camera, self.scale, (0, 0, 0))
        self.add_batched_queries(self.queries[MAX_FRUSTUMS:])
        both = [q for q in self.queries if q.estimate is not None and q.gt is not None]
        if both:
            colours = np.array([error_colour(q.error) for q in both], np.uint8)
            self.server.scene.add_line_segments(
                "/queries/errors", points=np.array([[camera_center(q.estimate), camera_center(q.gt)] for q in both],
                                                   np.float32),
                colors=np.repeat(colours[:, None], 2, axis=1), thickness=2.0, thickness_units="screen")
        self.layer_toggle("queries", "/queries")
        if self.sequence:
            self.add_trajectories()
        localized = sum(q.estimate is not None for q in self.queries)
        self.notes.append(f"{localized}/{len(self.queries)} queries localized")
        with self.server.gui.add_folder("Queries (worst first)"):
            if len(self.queries) > MAX_LISTED:
                self.server.gui.add_markdown(f"the {MAX_LISTED} worst of {len(self.queries)}; click a frustum "
                                             "for the others")
            for query in self.queries[:MAX_LISTED]:
                button = self.server.gui.add_button(query.label())
                button.on_click(lambda _, query=query: self.show_query(query))
        with self.server.gui.add_folder("Selected query"):
            self.query_text = self.server.gui.add_markdown("Click a query.")
            self.query_image = self.server.gui.add_image(np.zeros((2, 2, 3), np.uint8), visible=False)

    def add_batched_queries(self, queries: list[QueryView]) -> None:
        """The queries beyond the worst ones, as one node per kind rather than nodes of their own: their frustums
        as line sets, clickable axes at the estimates."""
        estimated = [q for q in queries if q.estimate is not None]
        if estimated:
            colours = np.array([error_colour(q.error) for q in estimated], np.uint8)
            self.server.scene.add_line_segments(
                "/queries/batched/estimates", frustum_lines([q.estimate for q in estimated],
                                                            [q.camera for q in estimated], self.scale),
                colors=np.repeat(colours, 8, axis=0)[:, None].repeat(2, axis=1), thickness=1.5,
                thickness_units="screen")
            axes = self.server.scene.add_batched_axes(
                "/queries/batched/centres", batched_wxyzs=np.array([_wxyz(q.estimate) for q in estimated]),
                batched_positions=np.array([camera_center(q.estimate) for q in estimated]),
                axes_length=self.scale / 2, axes_radius=self.scale / 40)
            axes.on_click(lambda event: self.show_query(estimated[event.instance_index])
                          if event.instance_index is not None else None)
        truths = [q for q in queries if q.gt is not None]
        if truths:
            self.server.scene.add_line_segments(
                "/queries/batched/gt", frustum_lines([q.gt for q in truths], [q.camera for q in truths], self.scale),
                colors=(0, 0, 0), thickness=1.0, thickness_units="screen")

    def add_trajectories(self) -> None:
        """A tracked sequence's estimated and true camera paths: lines between consecutive posed frames."""
        frames = sorted(self.queries, key=lambda q: q.order)
        posed = [q for q in frames if q.estimate is not None]
        if len(posed) >= 2:
            colours = np.array([error_colour(q.error) for q in posed[1:]], np.uint8)
            self.server.scene.add_line_segments(
                "/trajectory/estimate", centre_lines([q.estimate for q in posed]),
                colors=np.repeat(colours[:, None], 2, axis=1), thickness=3.0, thickness_units="screen")
        truths = [q.gt for q in frames if q.gt is not None]
        if len(truths) >= 2:
            self.server.scene.add_line_segments("/trajectory/gt", centre_lines(truths), colors=(0, 0, 0),
                                                thickness=2.0, thickness_units="screen")
        self.layer_toggle("trajectory", "/trajectory")
        self.notes.append(f"a tracked sequence: {len(posed)} of {len(frames)} frames posed")

    def show_query(self, query: QueryView) -> None:
        """The query's panel (query | render at the estimate | overlay), log and coarse candidates."""
        from .report import panel_grid, render_panels

        lines = [f"### {query.label()}", f"- reason: {query.log.get('reason') or 'none (success)'}"]
        retrieval = query.log.get("retrieval")
        if isinstance(retrieval, dict):
            lines.append(f"- retrieval: {retrieval.get('method')} {retrieval.get('reason') or ''}".rstrip())
        candidates = query.log.get("candidates") or []
        chosen = query.log.get("chosen")
        self.server.scene.remove_by_name("/selected")
        if candidates:
            lines += ["", "| # | source | submap | PSNR | refined PSNR | note |", "|---|---|---|---|---|---|"]
        for i, c in enumerate(candidates):
            psnr = "" if c.get("psnr") is None else f"{c['psnr']:.1f}"
            refined = "" if c.get("refined_psnr") is None else f"{c['refined_psnr']:.1f}"
            note = "**chosen**" if i == chosen else (c.get("reason") or "")
            submap = "" if c.get("submap_id") is None else c["submap_id"]
            lines.append(f"| {i} | {c.get('source')} | {submap} | {psnr} | {refined} | {note} |")
            _frustum(self.server, f"/selected/candidates/{i}", c["cam_from_world"], query.camera, self.scale * 0.8,
                     (255, 0, 255) if i == chosen else (170, 170, 170))
        grid = None
        if query.estimate is not None and query.image is not None and query.camera is not None:
            try:
                image, camera = load_image(query.image, query.camera, PANEL_SIDE, undistort=True)
            except InputError as e:
                lines.append(f"- no panel: {e}")
            else:
                with self.render_lock:
                    panels = render_panels(self.map, {query.name: (image, camera)}, {query.name: query.estimate})
                grid = panel_grid(panels)
        elif query.estimate is not None:
            lines.append("- no panel: pass --queries and --images")
        self.query_text.content = "\n".join(lines)
        if grid is not None:
            self.query_image.image = (grid * 255).astype(np.uint8)
        self.query_image.visible = grid is not None


def serve(map_dir: str | Path, results: str | Path | None = None, gt: str | Path | None = None,
          queries: str | Path | None = None, images: str | Path | None = None, port: int = 8080,
          host: str = "127.0.0.1") -> Any:
    """Start the viewer of a map directory (and of a results file) on ``http://host:port``.

    Args:
        map_dir: a map directory written by ``sgloc map``.
        results: hloc results file (``<results>_logs.pkl`` next to it adds reasons and candidates).
        gt: COLMAP model of the queries' ground-truth cameras (errors, colours).
        queries / images: hloc query list with intrinsics and its image folder (the query | render | overlay panel).
        port: 0 lets the OS pick a free port.
    Returns:
        the running viser.ViserServer (``get_port()``, ``scene``, ``gui``; ``stop()`` ends it).
    Raises:
        InputError: a busy port, a missing or unreadable input, an option that needs another.
    """
    from .mapping import SplatMap
    from .mapping.splat_map import read_map_info

    if gt is not None and results is None:
        raise InputError("--gt needs --results (the ground truth of which estimates?)")
    if (queries is None) != (images is None):
        raise InputError("--queries and --images go together (the query list and its image folder)")
    if images is not None and not Path(images).is_dir():
        raise InputError("query image folder not found", images)
    check_port(host, port)
    read_map_info(map_dir)
    views, notes = load_queries(Path(results), gt, queries, images and Path(images)) if results else ([], [])
    sequence = results is not None and is_sequence(Path(results))
    splat_map = SplatMap.load(map_dir)

    import viser

    server = viser.ViserServer(host=host, port=port, label=f"sgloc view {Path(map_dir).name}", verbose=False)
    if port and server.get_port() != port:  # taken between the check and viser's bind: viser moved on
        server.stop()
        raise InputError(f"cannot serve on {host}:{port}: the port was taken meanwhile; pass another --port")
    server.gui.configure_theme(control_width="large")
    viewer = Viewer(server, splat_map, views, notes, sequence)
    for note in viewer.notes:  # the panel's status text, also in the terminal
        logger.info(note)
    logger.info(f"Viewer of {map_dir} at http://{host}:{server.get_port()} (Ctrl-C to stop)")
    return server


def main(map_dir: Path, results: Path | None = None, gt: Path | None = None, queries: Path | None = None,
         images: Path | None = None, port: int = 8080, host: str = "127.0.0.1") -> None:
    """Serve the viewer until Ctrl-C (KeyboardInterrupt goes on to the caller once the server is stopped)."""
    server = serve(map_dir, results, gt, queries, images, port, host)
    try:
        while True:
            time.sleep(1.0)
    finally:
        # viser's stop joins its threads with timeouts of its own; bounded here too, so that a busy machine never
        # turns Ctrl-C into a hang
        stopper = threading.Thread(target=server.stop, daemon=True)
        stopper.start()
        stopper.join(timeout=10.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map_dir", type=Path, help="map directory (sgloc map)")
    parser.add_argument("--results", type=Path, metavar="RESULTS", help="hloc results file (and its _logs.pkl) to show")
    parser.add_argument("--gt", type=Path, metavar="GT_MODEL", help="COLMAP model of the queries' ground-truth cameras")
    parser.add_argument("--queries", type=Path, metavar="LIST",
                        help="query list with intrinsics (with --images: query panels)")
    parser.add_argument("--images", type=Path, metavar="DIR", help="folder of the query images")
    parser.add_argument("--port", type=int, default=8080, help="port (0: any free one)")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on (0.0.0.0: the whole network)")


def run_from_args(args: argparse.Namespace) -> None:
    main(args.map_dir, args.results, args.gt, args.queries, args.images, args.port, args.host)


if __name__ == "__main__":
    from .tool import tool_main

    tool_main(__doc__, add_arguments, run_from_args)
