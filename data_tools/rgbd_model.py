"""Turn posed RGB-D frames into the files a localization benchmark needs (shared by the dataset converters).

Output folder:
- ``sfm/``: COLMAP model of the training frames with their ground-truth poses and 3D points back-projected
  from depth (voxel-subsampled), each point observed in every training frame whose depth confirms it, so
  the model has real multi-view tracks.
- ``gt/``: COLMAP model (poses only) of all kept frames, training and test: the reference for ``sgloc evaluate``.
- ``queries_with_intrinsics.txt`` (hloc query list) and ``list_test.txt`` for the test frames.
- with ``depth_maps``: ``stereo/depth_maps/<name>.geometric.bin``, each training frame's depth as its colour camera
  sees it (COLMAP's dense-workspace layout, :mod:`sgloc_colmap.io.depth_maps`), which ``sgloc map`` then trains
  its depth against.
Depth and colour are assumed registered (same extrinsics) as 7-Scenes and 12-Scenes tools usually do, unless a
frame says how its depth camera sits in its colour camera (``RGBDFrame.rgb_from_depth``); each keeps its own
intrinsics.
"""

from __future__ import annotations

import copy
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from sgloc_colmap import logger
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import read_image, rigid_from_matrix, write_image_list
from sgloc_colmap.io.depth_maps import WORKSPACE_FOLDER, write_depth_map
from sgloc_colmap.io.poses import is_rotation_matrix


@dataclass
class RGBDFrame:
    """One posed frame. ``name`` is the image path relative to the scene folder (the model's image name)."""

    name: str
    color_path: Path
    depth_path: Path | None
    cam_from_world: np.ndarray  # [4,4]
    camera: pycolmap.Camera  # RGB intrinsics for this frame's image size
    rgb_from_depth: np.ndarray | None = None  # [4,4] depth camera -> colour camera; None: registered (identity)


@dataclass
class DepthModelConf:
    stride: int = 8  # depth pixels sampled every `stride` pixels along each axis
    voxel_size: float = 0.02  # metres; one 3D point per voxel
    max_points: int = 150_000
    depth_scale: float = 1000.0  # depth units per metre
    max_depth: float = 10.0  # metres
    depth_tolerance: float = 0.03  # relative depth agreement for a point to count as seen in a frame
    min_track_length: int = 2
    seed: int = 0

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if self.stride < 1 or self.max_points < 1 or self.min_track_length < 1:
            raise InputError("stride, max_points and min_track_length must be >= 1")
        if not (self.voxel_size > 0 and self.depth_scale > 0 and self.max_depth > 0 and self.depth_tolerance > 0):
            raise InputError("voxel_size, depth_scale, max_depth and depth_tolerance must be > 0")


@dataclass
class ConversionStats:
    """Counts reported by a converter; ``skipped`` maps a reason to the number of frames dropped for it."""

    num_train: int = 0
    num_test: int = 0
    num_points3D: int = 0
    mean_track_length: float = 0.0
    skipped: dict[str, int] = field(default_factory=dict)

    def skip(self, reason: str, path: Path) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        logger.warning(f"Skipping {path}: {reason}")


COLOR_EXTENSIONS = ("png", "jpg", "jpeg")


def probe_frame(
    frame_dir: Path, stem: str, need_depth: bool, stats: ConversionStats
) -> tuple[Path, Path, tuple[int, int]] | None:
    """(colour path, depth path, colour (width, height)) of frame ``stem``, or None when it is unusable.

    A frame is unusable without a readable colour image (``stem.color.{png,jpg}``), or, when ``need_depth``,
    without ``stem.depth.png``; the reason is counted in ``stats``.
    """
    candidates = (frame_dir / f"{stem}.color.{ext}" for ext in COLOR_EXTENSIONS)
    color = next((p for p in candidates if p.is_file()), None)
    if color is None:
        stats.skip("colour image missing", frame_dir / f"{stem}.pose.txt")
        return None
    pixels = cv2.imread(str(color), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        stats.skip("colour image unreadable", color)
        return None
    depth = frame_dir / f"{stem}.depth.png"
    if need_depth and not depth.is_file():
        stats.skip("depth image missing", depth)
        return None
    return color, depth, (pixels.shape[1], pixels.shape[0])


def read_pose_file(path: Path) -> np.ndarray:
    """Read a 4x4 camera-to-world pose file and return cam_from_world [4,4].

    Raises:
        InputError: missing file, wrong shape, NaN/INF, or a rotation that is not orthonormal.
    """
    try:
        world_from_cam = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise InputError(f"unreadable pose file ({e})", path)
    if world_from_cam.shape != (4, 4):
        raise InputError(f"expected a 4x4 matrix, got shape {world_from_cam.shape}", path)
    if not np.all(np.isfinite(world_from_cam)):
        raise InputError("pose contains NaN or INF", path)
    if not is_rotation_matrix(world_from_cam[:3, :3], atol=1e-3):
        raise InputError("rotation part is not orthonormal", path)
    # Re-orthonormalise: text files keep ~7 digits, COLMAP wants an exact rotation.
    u, _, vt = np.linalg.svd(world_from_cam[:3, :3])
    world_from_cam[:3, :3] = u @ vt
    return np.linalg.inv(world_from_cam)


def read_depth(path: Path, depth_scale: float, max_depth: float) -> np.ndarray:
    """Depth image in metres [H,W]; 0 (and 65535, Kinect's invalid) become 0."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2:
        raise InputError("unreadable depth image (expected a 16-bit single-channel PNG)", path)
    depth = raw.astype(np.float32) / depth_scale
    depth[(raw == 0) | (raw == 65535) | (depth > max_depth)] = 0.0
    return depth


def backproject(depth: np.ndarray, depth_K: np.ndarray, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points [M,3] of valid depth pixels on a grid, and their pixel coordinates [M,2] (+0.5)."""
    rows, cols = np.mgrid[stride // 2 : depth.shape[0] : stride, stride // 2 : depth.shape[1] : stride]
    z = depth[rows, cols]
    valid = z > 0
    u, v, z = cols[valid] + 0.5, rows[valid] + 0.5, z[valid]
    x = (u - depth_K[0, 2]) / depth_K[0, 0] * z
    y = (v - depth_K[1, 2]) / depth_K[1, 1] * z
    return np.stack([x, y, z], axis=1), np.stack([u, v], axis=1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection [M,3] -> [M,2] (COLMAP pixel convention)."""
    z = np.maximum(points_cam[:, 2:3], 1e-9)
    return points_cam[:, :2] / z * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def transform(mat: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ mat[:3, :3].T + mat[:3, 3]


def depth_in_color(frame: RGBDFrame, depth_K: np.ndarray, conf: DepthModelConf) -> np.ndarray:
    """The frame's depth as its colour camera sees it: [H, W] float32 z-depth in metres (0: none).

    Every valid depth pixel is lifted with ``depth_K``, moved into the colour camera (``frame.rgb_from_depth``) and
    projected, the nearest one kept per pixel. The map has the colour image's aspect ratio at the depth image's
    width: a colour image larger than the depth one would otherwise get holes between the projected samples.
    """
    depth = read_depth(frame.depth_path, conf.depth_scale, conf.max_depth)
    points, _ = backproject(depth, depth_K, stride=1)
    if frame.rgb_from_depth is not None:
        points = transform(frame.rgb_from_depth, points)
    camera = copy.deepcopy(frame.camera)
    width = min(depth.shape[1], camera.width)
    camera.rescale(width, max(1, round(camera.height * width / camera.width)))
    points = points[points[:, 2] > 1e-6]
    uv = camera.img_from_cam(points)
    col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    out = np.full((camera.height, camera.width), np.inf, dtype=np.float32)
    np.minimum.at(out, (row[inside], col[inside]), points[inside, 2].astype(np.float32))
    return np.where(np.isfinite(out), out, 0).astype(np.float32)


def write_depth_maps(out_dir: Path, frames: list[RGBDFrame], depth_K: np.ndarray, conf: DepthModelConf) -> Path:
    """``out_dir/stereo/depth_maps/<name>.geometric.bin`` of every frame (:func:`depth_in_color`); the folder."""
    folder = out_dir / WORKSPACE_FOLDER
    for frame in frames:
        write_depth_map(folder / f"{frame.name}.geometric.bin", depth_in_color(frame, depth_K, conf))
    logger.info(f"Wrote {len(frames)} depth maps to {folder}")
    return folder


def add_depth_maps_argument(parser) -> None:
    """The converters' ``--depth-maps`` flag (argparse)."""
    parser.add_argument("--depth-maps", action="store_true",
                        help="also write the training frames' depth maps (OUT_DIR/stereo/depth_maps, COLMAP's layout): "
                             "sgloc map then trains its depth against them")


def sample_points(
    frames: list[RGBDFrame], depth_K: np.ndarray, conf: DepthModelConf
) -> tuple[np.ndarray, np.ndarray]:
    """World points [P,3] and colours [P,3] uint8, one per voxel, from the frames' depth maps."""
    xyz_all, rgb_all = [], []
    for frame in frames:
        depth = read_depth(frame.depth_path, conf.depth_scale, conf.max_depth)
        points_cam, _ = backproject(depth, depth_K, conf.stride)
        K = np.asarray(frame.camera.calibration_matrix())
        uv = project(points_cam, K)
        w, h = frame.camera.width, frame.camera.height
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        image = read_image(frame.color_path)
        cols, rows = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
        rgb_all.append(np.round(image[rows, cols] * 255).astype(np.uint8))
        xyz_all.append(transform(np.linalg.inv(frame.cam_from_world), points_cam[inside]))
    xyz, rgb = np.concatenate(xyz_all), np.concatenate(rgb_all)
    _, keep = np.unique(np.floor(xyz / conf.voxel_size).astype(np.int64), axis=0, return_index=True)
    if len(keep) > conf.max_points:
        keep = np.random.default_rng(conf.seed).choice(keep, conf.max_points, replace=False)
    keep = np.sort(keep)
    return xyz[keep], rgb[keep]


def observations(
    xyz: np.ndarray, frame: RGBDFrame, depth_K: np.ndarray, conf: DepthModelConf
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the points that ``frame`` sees (its depth agrees) and their RGB pixel coordinates."""
    depth = read_depth(frame.depth_path, conf.depth_scale, conf.max_depth)
    points_cam = transform(frame.cam_from_world, xyz)
    z = points_cam[:, 2]
    uv_depth = project(points_cam, depth_K)
    dh, dw = depth.shape
    ok = (z > 0.05) & (uv_depth[:, 0] >= 0) & (uv_depth[:, 0] < dw) & (uv_depth[:, 1] >= 0) & (uv_depth[:, 1] < dh)
    idx = np.flatnonzero(ok)
    measured = depth[uv_depth[idx, 1].astype(int), uv_depth[idx, 0].astype(int)]
    idx = idx[(measured > 0) & (np.abs(measured - z[idx]) < conf.depth_tolerance * z[idx])]
    uv = project(points_cam[idx], np.asarray(frame.camera.calibration_matrix()))
    w, h = frame.camera.width, frame.camera.height
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return idx[inside], uv[inside]


def add_posed_images(reconstruction: pycolmap.Reconstruction, frames: list[RGBDFrame],
                     keypoints: list[np.ndarray] | None = None) -> None:
    """Add one posed image per frame (ids from 1); frames with identical intrinsics share one camera and rig."""
    camera_ids: dict[tuple, int] = {}
    for i, frame in enumerate(frames, start=1):
        key = (frame.camera.model.name, frame.camera.width, frame.camera.height, tuple(frame.camera.params))
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            reconstruction.add_camera_with_trivial_rig(pycolmap.Camera(
                model=key[0], width=key[1], height=key[2], params=key[3], camera_id=camera_ids[key],
            ))
        kp = np.zeros((0, 2)) if keypoints is None else keypoints[i - 1]
        image = pycolmap.Image(name=frame.name, keypoints=kp.astype(np.float64), camera_id=camera_ids[key], image_id=i)
        reconstruction.add_image_with_trivial_frame(image, rigid_from_matrix(frame.cam_from_world))


def build_depth_model(frames: list[RGBDFrame], depth_K: np.ndarray, conf: DepthModelConf) -> pycolmap.Reconstruction:
    """COLMAP model of ``frames`` with 3D points from depth and their observations as tracks."""
    xyz, rgb = sample_points(frames, depth_K, conf)
    seen = [observations(xyz, frame, depth_K, conf) for frame in frames]
    track_length = np.bincount(np.concatenate([idx for idx, _ in seen]), minlength=len(xyz))
    keep_point = track_length >= conf.min_track_length
    seen = [(idx[keep_point[idx]], uv[keep_point[idx]]) for idx, uv in seen]
    reconstruction = pycolmap.Reconstruction()
    add_posed_images(reconstruction, frames, [uv for _, uv in seen])
    tracks: dict[int, list] = {}
    for image_id, (idx, _) in enumerate(seen, start=1):
        for point2D_idx, point in enumerate(idx.tolist()):
            tracks.setdefault(point, []).append(pycolmap.TrackElement(image_id, point2D_idx))
    for point, elements in tracks.items():
        reconstruction.add_point3D(xyz[point], pycolmap.Track(elements), rgb[point])
    return reconstruction


def write_benchmark(
    out_dir: Path,
    train: list[RGBDFrame],
    test: list[RGBDFrame],
    depth_K: np.ndarray,
    conf: DepthModelConf,
    stats: ConversionStats,
    source: str,
    depth_maps: bool = False,
) -> ConversionStats:
    """Write ``sfm/``, ``gt/``, ``queries_with_intrinsics.txt``, ``list_test.txt``, ``conversion.json`` and with
    ``depth_maps`` the training frames' depth maps."""
    if not train:
        raise InputError("no usable training frames", source)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = build_depth_model(train, depth_K, conf)
    (out_dir / "sfm").mkdir(exist_ok=True)
    model.write_binary(out_dir / "sfm")
    gt = pycolmap.Reconstruction()
    add_posed_images(gt, train + test)
    (out_dir / "gt").mkdir(exist_ok=True)
    gt.write_binary(out_dir / "gt")
    write_image_list(out_dir / "queries_with_intrinsics.txt", [(f.name, f.camera) for f in test])
    write_image_list(out_dir / "list_test.txt", [f.name for f in test])
    if depth_maps:
        write_depth_maps(out_dir, train, depth_K, conf)
    stats.num_train, stats.num_test = len(train), len(test)
    stats.num_points3D = model.num_points3D()
    stats.mean_track_length = float(model.compute_mean_track_length()) if model.num_points3D() else 0.0
    (out_dir / "conversion.json").write_text(
        json.dumps({"source": source, "conf": asdict(conf), "stats": asdict(stats)}, indent=2)
    )
    skipped = sum(stats.skipped.values())
    logger.info(
        f"Wrote {out_dir}: {stats.num_train} training frames, {stats.num_test} test frames, "
        f"{stats.num_points3D} points (mean track length {stats.mean_track_length:.1f}), {skipped} frames skipped"
        + (f" {stats.skipped}" if skipped else "")
    )
    return stats
