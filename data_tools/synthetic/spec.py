"""Scene description records and the constants the generator's parts share (texel size, clearances)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

TEXEL = 0.004  # metres per albedo texel
PAD = 2  # texels of margin around each chart, so bilinear lookups never bleed into a neighbour
ATLAS_WIDTH = 4096  # cv2.remap needs both atlas sides < 32767
LAYOUTS = ("7scenes", "12scenes", "both")

# Camera placement (metres / radians): cameras stay this far from furniture and walls, and see nothing
# closer than MIN_VIEW_DEPTH.
CLEARANCE = 0.3
WALL_MARGIN = 0.45
MIN_VIEW_DEPTH = 0.35


@dataclass(frozen=True)
class Instance:
    """One semantic instance: ``id`` >= 1 as written in the instance masks, ``color`` its base RGB (uint8)."""

    id: int
    name: str
    category: str
    color: tuple[int, int, int]


@dataclass
class SceneSpec:
    """A built room, ready for ray casting.

    Attributes:
        room_size: (3,) width (x), depth (y), height (z) in metres.
        instances: the instance table; ``instances[k].id == k + 1``.
        meshes: one Open3D tensor mesh per instance (same order as ``instances``), world frame.
        vertices: (3T, 3) float32 world corners, triangle t is rows 3t, 3t + 1, 3t + 2.
        tri_instance: (T,) uint16 instance id of each triangle.
        tri_uv: (T, 3, 2) float32 atlas coordinates (x, y) of each corner, cv2.remap convention
            (texel centres at integers).
        tri_normal: (T, 3, 3) float32 unit shading normal of each corner (smooth on cylinders).
        atlas: (Ha, Wa, 3) uint8 RGB albedo.
        obstacles: (M, 2, 3) world AABBs (min, max) of the furniture instances, for camera clearance.
        light: (3,) position of the point light.
    """

    room_size: np.ndarray
    instances: list[Instance]
    meshes: list[o3d.t.geometry.TriangleMesh]
    vertices: np.ndarray
    tri_instance: np.ndarray
    tri_uv: np.ndarray
    tri_normal: np.ndarray
    atlas: np.ndarray
    obstacles: np.ndarray
    light: np.ndarray


@dataclass
class Frame:
    """One rendered view: ``rgb`` HxWx3 uint8, ``depth_mm`` HxW uint16 (0 = no hit), ``instance`` HxW uint16."""

    rgb: np.ndarray
    depth_mm: np.ndarray
    instance: np.ndarray
