"""A submap: a sampled mapping pose, the region cube around it, and the 3D instances of its context cube."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pycolmap

from ..io import rigid_from_matrix
from .sampling import camera_centre, cube_membership, viewing_direction


@dataclass
class SubmapInstance:
    """The part of one map instance that lies inside a submap's context cube (and, with the frustum filter of
    :class:`.config.SubmapConf`, that the submap's camera sees: "its Gaussians" below are those).

    Attributes:
        instance_id: the map's instance id (>= 1).
        points: [P, 3] float32 world xyz of a random subset of its Gaussian centres.
        colors: [P, 3] float32 RGB in [0, 1] of those Gaussians (view-independent colour).
        mean_color: [3] mean RGB of all its Gaussians.
        num_gaussians: how many Gaussians it has.
        centroid: [3] mean of those Gaussian centres in the submap camera's frame (x right, y down, z forward).
    """

    instance_id: int
    points: np.ndarray
    colors: np.ndarray
    mean_color: np.ndarray
    num_gaussians: int
    centroid: np.ndarray


@dataclass
class Submap:
    """A cubic region of the map centred on a sampled mapping pose, with the instances around it (several submaps
    may share about one centre with different viewing directions).

    Both cubes are axis-aligned in the world frame and centred on the camera centre.

    Attributes:
        id: index in the submap list (0..S-1).
        image_name: the mapping image whose pose was sampled.
        cam_from_world: [4, 4] float64 world-to-camera pose of that image.
        side: region cube side in metres: a pose in the region belongs to the submap.
        context: context cube side in metres (>= side): where the instances are gathered.
        instances: the instances with Gaussians in the context cube (that the camera sees; may be empty).
    """

    id: int
    image_name: str
    cam_from_world: np.ndarray
    side: float
    context: float
    instances: list[SubmapInstance] = field(default_factory=list)

    @property
    def center(self) -> np.ndarray:
        """[3] camera centre in world coordinates (the cube's centre)."""
        return camera_centre(self.cam_from_world)

    @property
    def direction(self) -> np.ndarray:
        """[3] unit viewing direction in world coordinates (the camera's z axis)."""
        return viewing_direction(self.cam_from_world)

    @property
    def pose(self) -> pycolmap.Rigid3d:
        """The sampled pose as a pycolmap.Rigid3d (cam_from_world)."""
        return rigid_from_matrix(self.cam_from_world)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """[N] bool: which world points [N, 3] lie in the region cube."""
        return cube_membership(points, self.center[None], self.side)[:, 0]
