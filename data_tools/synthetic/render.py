"""Ray casting of the room into RGB, depth and instance frames (open3d's raycasting scene)."""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d

from .spec import Frame, SceneSpec

# ----------------------------------------------------------------------------------------------------
# Rendering


def intrinsics(width: int, height: int) -> np.ndarray:
    """(3, 3) K of the synthetic camera (7-Scenes-like: f = 525 at 640 px width), COLMAP pixel convention."""
    f = 525.0 * width / 640.0
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def _pixel_rays(K: np.ndarray, width: int, height: int, samples: int) -> np.ndarray:
    """Camera-frame ray directions (z = 1) of samples x samples sub-pixel centres per pixel.

    Returns:
        (height * samples, width * samples, 3) float32; sub-pixel (I, J) goes through u = (J + 0.5) / samples.
    """
    u = (np.arange(width * samples) + 0.5) / samples
    v = (np.arange(height * samples) + 0.5) / samples
    uu, vv = np.meshgrid(u, v)
    x, y = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], -1).astype(np.float32)


class SceneRenderer:
    """Ray-casts a SceneSpec with Open3D's RaycastingScene.

    Args:
        spec: the built room.
        K: (3, 3) intrinsics, COLMAP convention (pixel centres at +0.5).
        width, height: image size in pixels.
        supersample: rays per pixel along each axis for colour (anti-aliasing).
        ambient: share of light that reaches every surface regardless of its orientation.
        light_power, falloff: the point light adds ``light_power * cos / (1 + falloff * distance^2)``
            (times 1 - ambient) to the albedo multiplier.
    """

    def __init__(
        self,
        spec: SceneSpec,
        K: np.ndarray,
        width: int,
        height: int,
        supersample: int = 2,
        ambient: float = 0.35,
        light_power: float = 1.4,
        falloff: float = 0.12,
    ):
        self.spec, self.width, self.height, self.s = spec, width, height, supersample
        self.ambient, self.light_power, self.falloff = ambient, light_power, falloff
        self.scene = o3d.t.geometry.RaycastingScene()
        tris = np.arange(len(spec.vertices), dtype=np.uint32).reshape(-1, 3)
        self.scene.add_triangles(o3d.core.Tensor(spec.vertices.astype(np.float32)), o3d.core.Tensor(tris))
        self.sub_rays = _pixel_rays(K, width, height, supersample)
        self.centre_rays = _pixel_rays(K, width, height, 1)
        # Per-triangle (a0, a1 - a0, a2 - a0) of the corner attributes (uv, normal), so one gather and one
        # einsum interpolate both at Open3D's barycentric hit coordinates.
        attr = np.concatenate([spec.tri_uv, spec.tri_normal], -1)
        basis = np.stack([attr[:, 0], attr[:, 1] - attr[:, 0], attr[:, 2] - attr[:, 0]], 1)
        self.corner_basis = basis.reshape(len(attr), -1)

    def cast(
        self, cam_from_world: np.ndarray, dirs_cam: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Cast camera-frame rays (..., 3) from the camera centre.

        Returns:
            z-depth (...) float32 (inf on a miss), triangle index (...) int64 (-1 on a miss), barycentric
            (..., 2) float32, world directions (..., 3) float32.
        """
        rot, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
        rays = np.empty(dirs_cam.shape[:-1] + (6,), np.float32)
        rays[..., :3] = -rot.T @ t
        np.matmul(dirs_cam, rot.astype(np.float32), out=rays[..., 3:])  # R^T d per ray (float32: no slow path)
        hit = self.scene.cast_rays(o3d.core.Tensor(rays))
        dirs = rays[..., 3:]
        depth = hit["t_hit"].numpy()  # direction has z = 1 in the camera, so t is the z-depth
        tri = hit["primitive_ids"].numpy().astype(np.int64)
        tri[~np.isfinite(depth)] = -1
        return depth, tri, hit["primitive_uvs"].numpy(), dirs

    def render(self, cam_from_world: np.ndarray) -> Frame:
        """Render colour (supersampled), z-depth and instance ids for a (4, 4) cam_from_world pose."""
        spec, s = self.spec, self.s
        depth, tri, bary, dirs = self.cast(cam_from_world, self.sub_rays.reshape(-1, 3))
        hit = tri >= 0
        t = np.where(hit, tri, 0)
        weights = np.concatenate([np.ones_like(bary[:, :1]), bary], 1)  # hit = p0 + u (p1 - p0) + v (p2 - p0)
        attr = np.einsum("nk,nkc->nc", weights, np.take(self.corner_basis, t, axis=0).reshape(len(t), 3, -1))
        uv, normal = attr[:, :2].reshape(self.height * s, self.width * s, 2), attr[:, 2:]
        albedo = cv2.remap(spec.atlas, uv[..., 0].copy(), uv[..., 1].copy(), cv2.INTER_LINEAR)
        centre = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
        to_light = spec.light - (centre + dirs * np.where(hit, depth, 0.0)[:, None]).astype(np.float32)
        dist2 = np.einsum("ij,ij->i", to_light, to_light)
        norm2 = np.einsum("ij,ij->i", normal, normal)  # interpolated normals are not unit length
        cos = np.clip(np.einsum("ij,ij->i", normal, to_light) / np.sqrt(dist2 * norm2 + 1e-12), 0.0, None)
        shade = self.ambient + (1.0 - self.ambient) * self.light_power * cos / (1.0 + self.falloff * dist2)
        colour = albedo.astype(np.float32) * (shade * hit).reshape(self.height * s, self.width * s, 1)
        colour = cv2.resize(colour, (self.width, self.height), interpolation=cv2.INTER_AREA)  # s x s box mean
        rgb = np.clip(colour + 0.5, 0, 255).astype(np.uint8)

        depth_c, tri_c, _, _ = self.cast(cam_from_world, self.centre_rays)
        valid = tri_c >= 0
        depth_mm = np.where(valid, np.clip(np.round(depth_c * 1000.0), 1, 65534), 0).astype(np.uint16)
        instance = np.where(valid, spec.tri_instance[np.where(valid, tri_c, 0)], 0).astype(np.uint16)
        return Frame(rgb, depth_mm, instance)
