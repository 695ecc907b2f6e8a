"""The map directory and :class:`SplatMap`, the loaded, renderable map.

Map directory (format version ``FORMAT_VERSION``):
- ``splats.ply``: Gaussians in the INRIA 3DGS layout plus identity fields (see :mod:`.ply`);
- ``instances.json``: instance table (id, num_gaussians, centroid, mean_color, bbox_min, bbox_max);
- ``identity_classifier.npz``: classifier ``weight`` [C, D], ``bias`` [C], ``class_to_instance`` [C];
- ``reference/``: COLMAP text model of the training and held-out views at training resolution (PINHOLE
  cameras, poses; no points);
- ``map.json``: format version, source model, configuration, training statistics, held-out PSNR/SSIM
  (written last: a map directory without it is incomplete);
- ``masks/`` (instance masks of the training views, for inspection) and ``checkpoints/`` (for ``--resume``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch
from torch import Tensor

from ..errors import InputError
from ..io import as_rigid, atomic_write, intrinsics_matrix, is_pinhole, load_reconstruction, matrix_from_rigid
from .gaussians import Splats, activate, sh_to_rgb0
from .identity import IdentityClassifier, predict
from .ply import params_from_fields, read_ply, write_ply
from .rendering import render

FORMAT_VERSION = 1
SPLATS, INSTANCES, CLASSIFIER, REFERENCE, MAP_JSON = (
    "splats.ply", "instances.json", "identity_classifier.npz", "reference", "map.json")


def reference_model(views: list) -> pycolmap.Reconstruction:
    """COLMAP model (cameras and poses, no points) of training views (:class:`.dataset.View`)."""
    reconstruction = pycolmap.Reconstruction()
    for view in views:
        if view.camera.camera_id not in reconstruction.cameras:
            reconstruction.add_camera_with_trivial_rig(view.camera)
        image = pycolmap.Image(name=view.name, keypoints=np.zeros((0, 2)), camera_id=view.camera.camera_id,
                               image_id=view.image_id)
        reconstruction.add_image_with_trivial_frame(image, as_rigid(view.cam_from_world))
    return reconstruction


def write_map(map_dir: Path, params: dict[str, Tensor], instance_ids: Tensor, confidence: Tensor,
              classifier: IdentityClassifier | None, class_to_instance: Tensor, instances: list[dict],
              reference: pycolmap.Reconstruction, info: dict[str, Any]) -> None:
    """Write every file of a map directory; ``map.json`` (``info`` plus the format version) goes last."""
    map_dir.mkdir(parents=True, exist_ok=True)
    write_ply(map_dir / SPLATS, params, instance_ids, confidence)
    atomic_write(map_dir / INSTANCES, json.dumps(instances, indent=1))
    dim = params["identity"].shape[1]
    weight = classifier.linear.weight.detach().numpy() if classifier is not None else np.zeros((1, dim), np.float32)
    bias = classifier.linear.bias.detach().numpy() if classifier is not None else np.zeros(1, np.float32)
    with open(map_dir / CLASSIFIER, "wb") as f:
        np.savez(f, weight=weight, bias=bias, class_to_instance=class_to_instance.numpy())
    (map_dir / REFERENCE).mkdir(exist_ok=True)
    reference.write_text(map_dir / REFERENCE)
    atomic_write(map_dir / MAP_JSON, json.dumps({"format_version": FORMAT_VERSION, **info}, indent=1))


def read_map_info(map_dir: str | Path) -> dict[str, Any]:
    """``map.json`` of a map directory, checked for this package's format version.

    Raises:
        InputError: not a (complete) map directory, a corrupt ``map.json``, or a map of another format version.
    """
    map_dir = Path(map_dir)
    info_path = map_dir / MAP_JSON
    if not info_path.is_file():
        raise InputError(f"not a map directory (no {MAP_JSON}; an interrupted `sgloc map` leaves none: "
                         "finish it with --resume)", map_dir)
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"corrupt map file: {e}", info_path)
    version = info.get("format_version") if isinstance(info, dict) else None
    if version != FORMAT_VERSION:
        raise InputError(f"map format version {version} is not supported: this sgloc_colmap reads version "
                         f"{FORMAT_VERSION}; rebuild the map with `sgloc map`", info_path)
    return info


class SplatMap:
    """A loaded semantic splat map: Gaussians, identity classifier, instance table and reference views.

    Attributes:
        splats: activated Gaussians (:class:`.gaussians.Splats`) on ``device``.
        instance_ids: [N] int64 per-Gaussian instance ids (0 = none); instance_confidence: [N].
        instances: the instance table (list of dicts, see ``instances.json``).
        reference: pycolmap.Reconstruction of the views the map was built from (training resolution).
        info: the contents of ``map.json``.
    """

    def __init__(self, splats: Splats, instance_ids: Tensor, instance_confidence: Tensor,
                 classifier: IdentityClassifier | None, class_to_instance: Tensor, instances: list[dict],
                 reference: pycolmap.Reconstruction, info: dict[str, Any], path: Path | None = None):
        self.splats, self.instance_ids, self.instance_confidence = splats, instance_ids, instance_confidence
        self.classifier, self.class_to_instance = classifier, class_to_instance
        self.instances, self.reference, self.info, self.path = instances, reference, info, path
        # maps trained with Mip-Splatting's filters render with its 2D mip filter too
        self.rasterize_mode = info.get("rendering", {}).get("rasterize_mode", "classic")

    @classmethod
    def load(cls, map_dir: str | Path, device: str | torch.device = "cpu") -> SplatMap:
        """Load a map directory written by ``sgloc map``.

        Raises:
            InputError: not a (complete) map directory, or a map of another format version.
        """
        map_dir = Path(map_dir)
        info = read_map_info(map_dir)
        params, ids, confidence = params_from_fields(read_ply(map_dir / SPLATS), map_dir / SPLATS)
        with np.load(map_dir / CLASSIFIER) as data:
            weight, bias, lut = (torch.from_numpy(data[k]) for k in ("weight", "bias", "class_to_instance"))
        classifier = None
        if params["identity"].shape[1] and weight.shape[1] == params["identity"].shape[1]:
            classifier = IdentityClassifier(weight.shape[1], weight.shape[0])
            with torch.no_grad():
                classifier.linear.weight.copy_(weight)
                classifier.linear.bias.copy_(bias)
            classifier = classifier.to(device).eval()
        p = {k: v.to(device) for k, v in params.items()}
        splats = activate(p, p.get("filter_3d"))
        instances = json.loads((map_dir / INSTANCES).read_text())
        reference = load_reconstruction(map_dir / REFERENCE)
        return cls(splats, ids.to(device), confidence.to(device), classifier, lut.to(device), instances,
                   reference, info, map_dir)

    def __len__(self) -> int:
        return len(self.splats)

    @property
    def sh_degree(self) -> int:
        return int(round(self.splats.sh.shape[1] ** 0.5)) - 1

    def colors(self) -> Tensor:
        """[N, 3] view-independent colours in [0, 1]."""
        return sh_to_rgb0(self.splats.sh[:, 0])

    def render(self, cam_from_world: pycolmap.Rigid3d | np.ndarray | Tensor, camera: pycolmap.Camera,
               identity: bool = True, background: Tensor | None = None,
               backend: str | None = None, near_fraction: float = 0.0) -> dict[str, Tensor]:
        """Render the map into a pinhole camera.

        Pixel convention: COLMAP (centre of the top-left pixel at (0.5, 0.5)); the image is camera.width x
        camera.height. Outputs are torch tensors on the map's device. The splats carry no gradient; pass
        ``cam_from_world`` as a [4, 4] tensor with requires_grad for pose gradients (wrap the call in
        ``torch.no_grad()`` otherwise when that tensor requires grad).

        Args:
            cam_from_world: world-to-camera pose, pycolmap.Rigid3d or [4, 4].
            camera: SIMPLE_PINHOLE or PINHOLE pycolmap.Camera (undistort other models first).
            identity: also render the identity channels and the instance map.
            background: [3] colour behind the Gaussians (default black).
            backend: renderer backend (None: automatic).
            near_fraction: leave out the Gaussians nearer than this fraction of the median depth of those in
                view (:func:`.rendering.render`; 0: none).

        Returns:
            dict with "rgb" [H, W, 3] in [0, 1], "depth" [H, W] (expected depth, 0 where empty), "alpha" [H, W],
            and with ``identity``: "identity" [H, W, D] and "instance" [H, W] int64 (the classifier's argmax mapped
            to kept instance ids; 0 where alpha < 0.5 or the class was cleaned away).
        """
        if not is_pinhole(camera):
            raise InputError(f"SplatMap.render needs a pinhole camera, got {camera.model.name}: undistort first "
                             "(sgloc_colmap.io.undistort_image / pinhole_camera)")
        device = self.splats.means.device
        if isinstance(cam_from_world, pycolmap.Rigid3d):
            viewmat = torch.as_tensor(matrix_from_rigid(cam_from_world), dtype=torch.float32, device=device)
        else:
            viewmat = torch.as_tensor(cam_from_world, dtype=torch.float32, device=device)
        K = torch.as_tensor(intrinsics_matrix(camera), dtype=torch.float32, device=device)
        with_identity = identity and self.splats.identity is not None and self.splats.identity.shape[1] > 0
        out = render(self.splats, viewmat, K, camera.width, camera.height, self.sh_degree, background,
                     with_identity, backend, rasterize_mode=self.rasterize_mode, near_fraction=near_fraction)
        result = {"rgb": out["rgb"].clamp(0.0, 1.0), "depth": out["depth"], "alpha": out["alpha"]}
        if with_identity:
            result["identity"] = out["identity"]
            result["instance"] = self.instance_map(out["identity"], out["alpha"])
        return result

    def instance_map(self, identity: Tensor, alpha: Tensor) -> Tensor:
        """[H, W] instance ids of a rendered identity image [H, W, D] and alpha [H, W]."""
        if self.classifier is None:
            return torch.zeros(alpha.shape, dtype=torch.int64, device=alpha.device)
        with torch.no_grad():
            classes, _ = predict(identity, self.classifier)
        ids = self.class_to_instance[classes]
        return torch.where(alpha >= 0.5, ids, torch.zeros_like(ids))
