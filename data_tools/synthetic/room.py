"""The room as triangles: walls, floor and ceiling, the furniture and objects on them, each face with its texture
chart in one atlas (``build_room``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import open3d as o3d

from .spec import ATLAS_WIDTH, PAD, TEXEL, Instance, SceneSpec
from .textures import (
    PATTERNS,
    _decals,
    _palette,
    _posters,
)

# ----------------------------------------------------------------------------------------------------
# Geometry


def _split_quads(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Quads (a, b, c, d), each (n, C) corner attributes, as triangles (a, b, c) and (a, c, d): (2n, 3, C)."""
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


@dataclass
class _Material:
    pattern: str
    palette: np.ndarray
    decal_density: float  # shapes per square metre
    posters: bool = False


class _RoomBuilder:
    """Collects instances, triangles (with per-corner chart UVs in metres and normals) and texture charts."""

    def __init__(self, seed: int):
        self.seed = seed
        self.instances: list[Instance] = []
        self.materials: list[_Material] = []
        self.corners: list[np.ndarray] = []  # (n, 3, 3) per part
        self.normals: list[np.ndarray] = []
        self.uv_m: list[np.ndarray] = []  # (n, 3, 2) metres inside the chart
        self.tri_chart: list[np.ndarray] = []
        self.tri_inst: list[np.ndarray] = []
        self.charts: list[tuple[int, int, int]] = []  # (rows, cols, instance id)

    def instance(self, name: str, category: str, material: _Material) -> int:
        iid = len(self.instances) + 1
        rgb = tuple(int(round(c * 255)) for c in material.palette.mean(0))
        self.instances.append(Instance(iid, name, category, rgb))
        self.materials.append(material)
        return iid

    def _chart(self, iid: int, u_len: float, v_len: float) -> int:
        rows = math.ceil(v_len / TEXEL) + 2 * PAD + 1
        cols = math.ceil(u_len / TEXEL) + 2 * PAD + 1
        self.charts.append((rows, cols, iid))
        return len(self.charts) - 1

    def _add(self, iid: int, chart: int, corners: np.ndarray, normals: np.ndarray, uv_m: np.ndarray) -> None:
        self.corners.append(corners.astype(np.float32))
        self.normals.append(normals.astype(np.float32))
        self.uv_m.append(uv_m.astype(np.float32))
        self.tri_chart.append(np.full(len(corners), chart, np.int64))
        self.tri_inst.append(np.full(len(corners), iid, np.uint16))

    def quad(self, iid: int, origin: np.ndarray, e1: np.ndarray, e2: np.ndarray) -> None:
        """A parallelogram origin + a e1 + b e2, facing along e1 x e2, with its own chart."""
        a, b = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
        corners = _split_quads(*(np.array([p]) for p in (origin, origin + e1, origin + e1 + e2, origin + e2)))
        uv = _split_quads(*(np.array([p], float) for p in ((0, 0), (a, 0), (a, b), (0, b))))
        normals = np.broadcast_to(np.cross(e1, e2) / (a * b), (2, 3, 3))
        self._add(iid, self._chart(iid, a, b), corners, normals, uv)

    def box(self, iid: int, centre: Sequence[float], size: Sequence[float], yaw: float = 0.0) -> None:
        """An oriented box (rotated by yaw about z), six quads facing outwards."""
        c, (sx, sy, sz) = np.asarray(centre, float), size
        rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        ex, ey, ez = rot[:, 0] * sx, rot[:, 1] * sy, rot[:, 2] * sz
        lo = c - (ex + ey + ez) / 2
        for origin, e1, e2 in (
            (lo + ex, ey, ez),  # +x
            (lo + ey, -ey, ez),  # -x
            (lo + ex + ey, -ex, ez),  # +y
            (lo, ex, ez),  # -y
            (lo + ez, ex, ey),  # +z
            (lo + ey, ex, -ey),  # -z
        ):
            self.quad(iid, origin, e1, e2)

    def cylinder(self, iid: int, base: Sequence[float], radius: float, height: float, segments: int = 32) -> None:
        """An upright closed cylinder from ``base`` (bottom centre); smooth normals on the side."""
        base = np.asarray(base, float)
        ang = np.linspace(0, 2 * np.pi, segments + 1)
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
        lo, hi = base + radius * ring, base + radius * ring + [0, 0, height]
        arc = radius * ang
        uv_lo, uv_hi = np.stack([arc, np.zeros_like(arc)], -1), np.stack([arc, np.full_like(arc, height)], -1)
        side = [(lo, hi), (ring, ring), (uv_lo, uv_hi)]  # unrolled side: u = arc length, v = height
        corners, normals, uv = (_split_quads(b[:-1], b[1:], t[1:], t[:-1]) for b, t in side)
        self._add(iid, self._chart(iid, 2 * np.pi * radius, height), corners, normals, uv)
        for z, up in ((height, 1.0), (0.0, -1.0)):
            centre = base + [0, 0, z]
            rim = centre + radius * ring
            tri = np.stack([np.broadcast_to(centre, (segments, 3)), rim[:-1], rim[1:]], 1)
            cap_uv = tri[:, :, :2] - centre[:2] + radius
            normals = np.broadcast_to([0.0, 0.0, up], tri.shape)
            self._add(iid, self._chart(iid, 2 * radius, 2 * radius), tri, normals, cap_uv)

    def _textures(self) -> tuple[np.ndarray, np.ndarray]:
        """Generate every chart and shelf-pack them into one atlas.

        Returns:
            atlas (Ha, Wa, 3) uint8 and chart origins (C, 2) as atlas (x, y) of each chart's texel (0, 0).
        """
        sizes = np.array([c[:2] for c in self.charts])
        order = np.argsort(-sizes[:, 0], kind="stable")
        origins = np.zeros((len(sizes), 2), np.int64)
        x = y = row_h = 0
        for c in order:
            rows, cols = sizes[c]
            if x + cols > ATLAS_WIDTH:
                x, y, row_h = 0, y + row_h, 0
            origins[c] = x, y
            x, row_h = x + cols, max(row_h, rows)
        atlas = np.zeros((y + row_h, ATLAS_WIDTH, 3), np.uint8)
        for c, (rows, cols, iid) in enumerate(self.charts):
            rng = np.random.default_rng([self.seed, 7, c])
            mat = self.materials[iid - 1]
            chart = PATTERNS[mat.pattern](rng, rows, cols, mat.palette)
            chart = np.ascontiguousarray(np.clip(chart * 255 + 0.5, 0, 255).astype(np.uint8))
            if mat.posters:
                _posters(rng, chart)
            _decals(rng, chart, mat.decal_density)
            ox, oy = origins[c]
            atlas[oy : oy + rows, ox : ox + cols] = chart
        return atlas, origins

    def build(self, room_size: np.ndarray, light: np.ndarray) -> SceneSpec:
        atlas, origins = self._textures()
        tri_chart = np.concatenate(self.tri_chart)
        tri_uv = origins[tri_chart][:, None, :] + PAD + np.concatenate(self.uv_m) / TEXEL
        corners = np.concatenate(self.corners)
        tri_inst = np.concatenate(self.tri_inst)
        meshes, obstacles = [], []
        for inst in self.instances:
            pts = corners[tri_inst == inst.id].reshape(-1, 3)
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(pts)
            mesh.triangle.indices = o3d.core.Tensor(np.arange(len(pts), dtype=np.int32).reshape(-1, 3))
            meshes.append(mesh)
            if inst.category not in ("wall", "floor", "ceiling"):
                obstacles.append([pts.min(0), pts.max(0)])
        return SceneSpec(
            room_size=room_size,
            instances=list(self.instances),
            meshes=meshes,
            vertices=corners.reshape(-1, 3),
            tri_instance=tri_inst,
            tri_uv=tri_uv.astype(np.float32),
            tri_normal=np.concatenate(self.normals),
            atlas=atlas,
            obstacles=np.array(obstacles, np.float32).reshape(-1, 2, 3),
            light=light.astype(np.float32),
        )


def _wall_frames(w: float, d: float) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """(name, point on the wall at floor level mid-wall, inward normal, wall length) for the four walls."""
    return [
        ("north", np.array([0.0, d / 2, 0.0]), np.array([0.0, -1.0, 0.0]), w),
        ("south", np.array([0.0, -d / 2, 0.0]), np.array([0.0, 1.0, 0.0]), w),
        ("east", np.array([w / 2, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), d),
        ("west", np.array([-w / 2, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), d),
    ]


class _Furnisher:
    """Places furniture, deciding materials from a shared rng and spreading base hues around the circle."""

    def __init__(self, builder: _RoomBuilder, rng: np.random.Generator):
        self.b, self.rng = builder, rng
        self.hue = rng.random()
        self.counts: dict[str, int] = {}

    def new(
        self,
        category: str,
        patterns: Sequence[str],
        pale: bool = False,
        decals: float = 40.0,
        posters: bool = False,
        name: str | None = None,
    ) -> int:
        """A new instance (named ``<category>_<n>`` unless ``name``), one of ``patterns`` in a fresh palette."""
        self.hue = (self.hue + 0.618034) % 1.0  # golden-ratio steps keep consecutive instances apart in hue
        pattern = patterns[self.rng.integers(len(patterns))]
        material = _Material(pattern, _palette(self.rng, self.hue, pale), decals, posters)
        self.counts[category] = self.counts.get(category, 0) + 1
        return self.b.instance(name or f"{category}_{self.counts[category]}", category, material)

    def small_object(self, base: np.ndarray, max_size: float, max_h: float, yaw: float = 0.0) -> None:
        """A box, book row (along yaw) or vase standing on ``base`` (bottom centre), fitting a max_size square."""
        rng, kind = self.rng, self.rng.integers(3)
        if kind == 0:
            iid = self.new("box", ("noise", "checker", "stripes", "blotches"))
            s = rng.uniform(0.5, 0.8, 3) * [max_size, max_size, min(max_h, 0.35) / 0.8]
            self.b.box(iid, base + [0, 0, s[2] / 2], s, yaw + rng.uniform(-0.3, 0.3))
        elif kind == 1:
            iid = self.new("vase", ("stripes", "noise", "blotches"))
            r = rng.uniform(0.25, 0.45) * max_size
            self.b.cylinder(iid, base, r, min(max_h, rng.uniform(0.12, 0.4)))
        else:
            iid = self.new("books", ("stripes", "checker", "noise"))
            along, x = np.array([math.cos(yaw), math.sin(yaw), 0.0]), -max_size / 2
            while x < max_size / 2 - 0.03:
                t, hb = rng.uniform(0.02, 0.05), min(max_h, rng.uniform(0.15, 0.28))
                size = [t - 0.002, rng.uniform(0.12, 0.2), hb]
                self.b.box(iid, base + along * (x + t / 2) + [0, 0, hb / 2], size, yaw)
                x += t

    def shelf(self, centre: np.ndarray, normal: np.ndarray, width: float, depth: float) -> None:
        """Open shelf against a wall: side panels, back, 3-5 boards, objects on the boards."""
        rng, iid = self.rng, self.new("shelf", ("wood", "noise"))
        yaw = math.atan2(normal[1], normal[0])
        ax, side = np.array([math.cos(yaw), math.sin(yaw), 0.0]), np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        height, th = rng.uniform(1.2, 1.9), 0.02
        n_boards = int(rng.integers(3, 6))
        for s in (-1, 1):
            self.b.box(iid, centre + side * s * (width / 2 - th / 2) + [0, 0, height / 2], [depth, th, height], yaw)
        back = centre - ax * (depth / 2 - th / 2) + [0, 0, height / 2]
        self.b.box(iid, back, [th, width - 2 * th - 0.002, height], yaw)
        levels = np.linspace(0.08, height - th / 2, n_boards)
        for z in levels:  # boards stop 1 mm short of the back and sides: no coplanar faces
            board = [depth - th - 0.003, width - 2 * th - 0.004, th]
            self.b.box(iid, centre + ax * (th - 0.001) / 2 + [0, 0, z], board, yaw)
        slot = min(0.22, width / 4 - 0.03)
        for z0, z1 in zip(levels[:-1], levels[1:]):
            for off in np.array([-1.0, 0.0, 1.0]) * width / 4:
                if rng.random() < 0.65:
                    base = centre + side * off + ax * 0.02 + [0, 0, z0 + th / 2]
                    self.small_object(base, slot, z1 - z0 - th - 0.03, yaw + np.pi / 2)

    def cabinet(self, centre: np.ndarray, normal: np.ndarray, width: float, depth: float) -> None:
        rng, iid = self.rng, self.new("cabinet", ("noise", "checker", "stripes", "blotches", "wood"))
        yaw = math.atan2(normal[1], normal[0])
        ax = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        height = rng.uniform(0.6, 1.1)
        self.b.box(iid, centre + [0, 0, height / 2], [depth, width, height], yaw)
        for z in (height * 0.35, height * 0.75):  # handles give the front some 3D detail
            self.b.box(iid, centre + ax * (depth / 2 + 0.015) + [0, 0, z], [0.03, width * 0.4, 0.03], yaw)
        if rng.random() < 0.8:
            self.small_object(centre + [0, 0, height], min(width, depth) * 0.7, 0.4)

    def lamp(self, base: np.ndarray) -> None:
        rng, iid = self.rng, self.new("lamp", ("stripes", "noise"))
        h = rng.uniform(1.3, 1.7)
        self.b.cylinder(iid, base, 0.15, 0.03)
        self.b.cylinder(iid, base, 0.02, h)
        self.b.cylinder(iid, base + [0, 0, h - 0.05], rng.uniform(0.14, 0.2), 0.25)

    def bin(self, base: np.ndarray) -> None:
        iid = self.new("bin", ("stripes", "noise", "blotches"))
        self.b.cylinder(iid, base, self.rng.uniform(0.13, 0.2), self.rng.uniform(0.3, 0.5))

    def table_group(self, centre: np.ndarray, size: np.ndarray) -> None:
        """Table with legs and 2-4 objects on top, plus a chair at one short end."""
        rng, iid = self.rng, self.new("table", ("wood", "noise", "checker"))
        (tw, td), height = size, rng.uniform(0.72, 0.78)
        self.b.box(iid, centre + [0, 0, height - 0.02], [tw, td, 0.04])
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = centre + [sx * (tw / 2 - 0.05), sy * (td / 2 - 0.05), (height - 0.04) / 2]
                self.b.box(iid, leg, [0.05, 0.05, height - 0.04])
        n = int(rng.integers(2, 5))
        for k, x in enumerate(np.linspace(-tw / 2, tw / 2, n + 2)[1:-1]):
            y = rng.uniform(-0.3, 0.3) * td / 2 * (1 if k % 2 else -1)
            self.small_object(centre + [x, y, height], min(0.22, tw / (n + 1) * 0.8), 0.35)
        cid = self.new("chair", ("wood", "noise", "stripes"))
        sign = 1 if rng.random() < 0.5 else -1
        c = centre + [sign * (tw / 2 + 0.05), rng.uniform(-0.1, 0.1), 0.0]
        seat, sh = 0.4, 0.45
        self.b.box(cid, c + [0, 0, sh], [seat, seat, 0.04])
        self.b.box(cid, c + [sign * (seat / 2 - 0.02), 0, sh + 0.22], [0.04, seat, 0.4])
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = c + [sx * (seat / 2 - 0.03), sy * (seat / 2 - 0.03), sh / 2]
                self.b.box(cid, leg, [0.035, 0.035, sh - 0.02])


def build_room(seed: int = 0) -> SceneSpec:
    """Build the procedural room for a seed (deterministic): shell, wall furniture, a central table group.

    Every object, wall, the floor and the ceiling is its own instance; furniture parts (shelf boards,
    table legs) belong to their piece's instance.
    """
    rng = np.random.default_rng([seed, 1])
    w, d, h = rng.uniform(4.6, 5.4), rng.uniform(3.6, 4.4), rng.uniform(2.5, 2.8)
    builder = _RoomBuilder(seed)
    f = _Furnisher(builder, rng)
    floor = f.new("floor", ("tiles", "wood", "noise"), decals=15.0)
    builder.quad(floor, np.array([-w / 2, -d / 2, 0.0]), np.array([w, 0.0, 0.0]), np.array([0.0, d, 0.0]))
    ceiling = f.new("ceiling", ("tiles", "plaster"), pale=True, decals=8.0)
    builder.quad(ceiling, np.array([-w / 2, d / 2, h]), np.array([w, 0.0, 0.0]), np.array([0.0, -d, 0.0]))
    up = np.array([0.0, 0.0, h])
    walls = _wall_frames(w, d)
    for name, mid, normal, length in walls:
        iid = f.new("wall", ("plaster",), pale=True, decals=15.0, posters=True, name=f"wall_{name}")
        along = np.cross([0.0, 0.0, 1.0], normal)  # wall's u axis, so that along x up = the inward normal
        builder.quad(iid, mid - along * length / 2, along * length, up)

    for _, mid, normal, length in walls:
        along = np.cross([0.0, 0.0, 1.0], normal)
        s = -length / 2 + 0.55 + rng.uniform(0.0, 0.4)  # corners stay free for lamps and bins
        while True:
            kind = rng.choice(["shelf", "cabinet", "shelf", "cabinet", "bin"])
            width = rng.uniform(0.3, 0.4) if kind == "bin" else rng.uniform(0.6, 1.3)
            if s + width > length / 2 - 0.5:
                break
            depth = rng.uniform(0.3, 0.42)
            centre = mid + along * (s + width / 2) + normal * (depth / 2 + 0.01)
            if kind == "bin":
                f.bin(centre)
            else:
                getattr(f, kind)(centre, normal, width, depth)
            s += width + rng.uniform(0.1, 0.5)
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = np.array([sx * (w / 2 - 0.27), sy * (d / 2 - 0.27), 0.0])
            if rng.random() < 0.35:
                f.lamp(corner)
            elif rng.random() < 0.5:
                f.bin(corner)
    table_centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.1, 0.1), 0.0])
    f.table_group(table_centre, np.array([rng.uniform(1.0, 1.3), rng.uniform(0.6, 0.75)]))
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), h - 0.25])
    return builder.build(np.array([w, d, h]), light)
