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

``map.json`` is the map's manifest: ``files`` records the size and SHA-256 digest of every file of the map, the
later stages' (``submaps/``, ``retrieval/``) added as they are written, and each loader checks the files it reads
against it, so that a truncated, emptied or swapped file stops the load with one line naming it. Maps of format
version 1 have no ``files`` and load unchecked, with a warning.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import json
import tempfile
import zipfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch
from torch import Tensor

from .. import logger
from ..errors import InputError
from ..io import (
    OutputError,
    as_rigid,
    atomic_output,
    atomic_write,
    file_digest,
    intrinsics_matrix,
    is_pinhole,
    load_reconstruction,
    matrix_from_rigid,
)
from .config import PHOTO_FINISH_PRESETS
from .gaussians import Splats, activate, sh_to_rgb0
from .identity import IdentityClassifier, predict
from .ply import params_from_fields, read_ply, write_ply
from .rendering import render

FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: no per-file digests
SPLATS, INSTANCES, CLASSIFIER, REFERENCE, MAP_JSON = (
    "splats.ply", "instances.json", "identity_classifier.npz", "reference", "map.json")
REBUILD = ("rerun the map's `sgloc map` command with --resume (it rewrites what is damaged, from the last "
           "checkpoint)")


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
    """Write every file of a map directory; ``map.json`` (``info``, the format version and the files' digests) goes
    last, and any older one first, so that a failed write leaves a directory that says it is incomplete.

    Raises:
        OutputError: a file could not be written (named; the files already in place are unchanged).
    """
    map_dir.mkdir(parents=True, exist_ok=True)
    try:
        (map_dir / MAP_JSON).unlink(missing_ok=True)
    except OSError as e:
        raise OutputError(map_dir / MAP_JSON, e, "cannot replace this file") from None
    write_ply(map_dir / SPLATS, params, instance_ids, confidence)
    atomic_write(map_dir / INSTANCES, json.dumps(instances, indent=1))
    dim = params["identity"].shape[1]
    weight = classifier.linear.weight.detach().numpy() if classifier is not None else np.zeros((1, dim), np.float32)
    bias = classifier.linear.bias.detach().numpy() if classifier is not None else np.zeros(1, np.float32)
    with atomic_output(map_dir / CLASSIFIER) as f:
        np.savez(f, weight=weight, bias=bias, class_to_instance=class_to_instance.numpy())
    names = [SPLATS, INSTANCES, CLASSIFIER] + write_reference(map_dir, reference)
    files = {name: file_digest(map_dir / name) for name in names}
    atomic_write(map_dir / MAP_JSON, json.dumps({"format_version": FORMAT_VERSION, **info, "files": files}, indent=1))


def write_reference(map_dir: Path, reference: pycolmap.Reconstruction) -> list[str]:
    """Write the reference model as text into ``MAP_DIR/reference/``, each file atomically; returns the files'
    names relative to ``map_dir``.

    pycolmap's writer does not report a failed write, so the model is written to a temporary folder first and read
    back before its files replace the old ones.

    Raises:
        OutputError: the model could not be written.
    """
    folder = map_dir / REFERENCE
    try:
        with tempfile.TemporaryDirectory(dir=map_dir, prefix=".reference.") as tmp:
            reference.write_text(tmp)
            try:
                written = pycolmap.Reconstruction(tmp)
                complete = (written.num_images(), written.num_cameras()) == (reference.num_images(),
                                                                             reference.num_cameras())
            except (RuntimeError, ValueError):
                complete = False
            if not complete:
                raise OSError(5, "the model read back incomplete (a full disk or a file size limit?)")
            names = sorted(f.name for f in Path(tmp).iterdir())
            for name in names:
                atomic_write(folder / name, (Path(tmp) / name).read_bytes())
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(folder, e, "cannot write the reference model") from None
    return [f"{REFERENCE}/{name}" for name in names]


def read_map_info(map_dir: str | Path) -> dict[str, Any]:
    """``map.json`` of a map directory, checked for a format version this package reads.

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
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"corrupt map manifest ({e}): {REBUILD}", info_path)
    version = info.get("format_version") if isinstance(info, dict) else None
    if version not in READABLE_VERSIONS:
        raise InputError(f"map format version {version} is not supported: this sgloc_colmap reads versions "
                         f"{', '.join(map(str, READABLE_VERSIONS))} and writes {FORMAT_VERSION}; rebuild the map with "
                         "`sgloc map`", info_path)
    return info


def mapping_files(info: dict[str, Any]) -> list[str]:
    """The files the mapping stage wrote (``map.json``'s records of them), relative to the map directory."""
    return [name for name in info.get("files", {}) if name.split("/")[0] not in ("submaps", "retrieval")]


@contextlib.contextmanager
def verified(map_dir: str | Path, names: Iterable[str], info: dict[str, Any] | None = None) -> Iterator[None]:
    """Check that each of ``names`` (relative to ``map_dir``) is the file ``map.json`` records: its size before the
    block, its digest on a thread while the block reads the files (hashing releases the GIL), compared at the end.
    A damaged file's digest is reported rather than the error it caused in the block. A map without records (format
    version 1) is not checked, with a warning.

    Raises:
        InputError: a file is missing, of another size, or of another content (named, with what to do).
    """
    map_dir = Path(map_dir)
    records = (read_map_info(map_dir) if info is None else info).get("files")
    if records is None:
        logger.warning(f"{map_dir}: a map of format version 1 (no file digests): its files are not checked for "
                       "damage; rebuild it to add them")
        yield
        return
    checked = []
    for name in names:
        path, record = map_dir / name, records.get(name)
        if record is None:
            logger.warning(f"{path}: {MAP_JSON} records no digest of this file (written by an older sgloc_colmap): "
                           "not checked")
            continue
        if not path.is_file():
            raise InputError(f"missing (the map's {MAP_JSON} lists it): {REBUILD}", path)
        size = path.stat().st_size
        if size != record["size"]:
            raise InputError(f"{size} bytes where the map's {MAP_JSON} records {record['size']} (truncated, emptied "
                             f"or replaced): {REBUILD}", path)
        checked.append((path, record))

    def mismatch() -> InputError | None:
        for path, record in checked:
            if file_digest(path)["sha256"] != record.get("sha256"):
                return InputError(f"its content does not match the digest the map's {MAP_JSON} records (damaged, or "
                                  f"another map's file, or {MAP_JSON} is another map's): {REBUILD}", path)
        return None

    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        digests = pool.submit(mismatch)
        try:
            yield
        except InputError:
            problem = digests.result()
            if problem is not None:
                raise problem from None
            raise
        problem = digests.result()
    if problem is not None:
        raise problem


def verify_files(map_dir: str | Path, names: Iterable[str], info: dict[str, Any] | None = None) -> None:
    """:func:`verified` with nothing to read meanwhile."""
    with verified(map_dir, names, info):
        pass


def map_problem(map_dir: str | Path, names: Iterable[str] | None = None) -> str | None:
    """Why the map (or its files ``names``; default: the mapping stage's) cannot be loaded as it is, or None."""
    try:
        info = read_map_info(map_dir)
        verify_files(map_dir, mapping_files(info) if names is None else names, info)
    except InputError as e:
        return str(e)
    return None


def record_files(map_dir: str | Path, names: Iterable[str]) -> None:
    """Add the digests of files a later stage wrote (``names``, relative to ``map_dir``) to ``map.json``; a folder
    without a version-2 ``map.json`` is left as it is.

    Raises:
        OutputError: ``map.json`` could not be rewritten.
    """
    map_dir = Path(map_dir)
    try:
        info = read_map_info(map_dir)
    except InputError:
        return
    if "files" not in info:
        return
    info["files"].update({name: file_digest(map_dir / name) for name in names})
    atomic_write(map_dir / MAP_JSON, json.dumps(info, indent=1))


@contextlib.contextmanager
def reading(path: Path, what: str = "map file") -> Iterator[None]:
    """Turn a failure to parse ``path`` (an unchecked old map's damaged file) into one line naming it."""
    try:
        yield
    except InputError:
        raise
    except (OSError, ValueError, KeyError, EOFError, RuntimeError, zipfile.BadZipFile) as e:
        raise InputError(f"cannot read this {what} ({type(e).__name__}: {e}): {REBUILD}", path) from None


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
            InputError: not a (complete) map directory, a map of another format version, or a damaged file
            (named, with what to do).
        """
        map_dir = Path(map_dir)
        info = read_map_info(map_dir)
        with verified(map_dir, mapping_files(info), info):
            with reading(map_dir / SPLATS):
                params, ids, confidence = params_from_fields(read_ply(map_dir / SPLATS), map_dir / SPLATS)
            with reading(map_dir / CLASSIFIER), np.load(map_dir / CLASSIFIER) as data:
                weight, bias, lut = (torch.from_numpy(data[k]) for k in ("weight", "bias", "class_to_instance"))
            with reading(map_dir / INSTANCES):
                instances = json.loads((map_dir / INSTANCES).read_text())
            with reading(map_dir / REFERENCE, "reference model"):
                reference = load_reconstruction(map_dir / REFERENCE)
        classifier = None
        if params["identity"].shape[1] and weight.shape[1] == params["identity"].shape[1]:
            classifier = IdentityClassifier(weight.shape[1], weight.shape[0])
            with torch.no_grad():
                classifier.linear.weight.copy_(weight)
                classifier.linear.bias.copy_(bias)
            classifier = classifier.to(device).eval()
        p = {k: v.to(device) for k, v in params.items()}
        splats = activate(p, p.get("filter_3d"))
        return cls(splats, ids.to(device), confidence.to(device), classifier, lut.to(device), instances,
                   reference, info, map_dir)

    def __len__(self) -> int:
        return len(self.splats)

    @property
    def serves_photo_finish_only(self) -> bool:
        """Whether the map was built with a preset for the photo finish alone (``config.PHOTO_FINISH_PRESETS``)."""
        return self.info.get("preset") in PHOTO_FINISH_PRESETS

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
