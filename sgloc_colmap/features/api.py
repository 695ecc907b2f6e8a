"""Entry points: :func:`extract` local features, :func:`match_features` of two images, :func:`match` two images.

Pixel convention (COLMAP): the centre of the top-left pixel is ``(0.5, 0.5)``; keypoints are always in the pixel
frame of the image given to :func:`extract`, whatever ``resize_max`` did internally. Networks are loaded once per
(conf, device) and cached; :func:`clear_cache` frees them.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from .. import logger
from .conf import DEFAULT_CONF, EXTRACTORS, MATCHERS, resolve_conf
from .matchers import NearestNeighborMatcher
from .weights import weights_version

Conf = str | Mapping[str, Any] | None
Image = np.ndarray | torch.Tensor


@dataclass
class Features:
    """Local features of one image, in COLMAP's pixel convention (top-left pixel centre at ``(0.5, 0.5)``).

    Attributes:
        keypoints: ``(N, 2)`` float32 ``(x, y)`` in the input image's pixel frame.
        scores: ``(N,)`` float32 detection scores (higher is stronger).
        descriptors: ``(N, D)`` float32, L2-normalised.
        image_size: ``(width, height)`` of the input image.
        scales: ``(N,)`` float32 keypoint size in px (OpenCV ``KeyPoint.size``), SIFT only, else None.
        oris: ``(N,)`` float32 keypoint orientation in degrees, SIFT only, else None.
        extractor: name of the extractor that made them (``"disk"``, ``"aliked"``, ``"sift"``), or None when
            unknown; :func:`match_features` refuses to run a LightGlue trained for other features on them.
    """

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray
    image_size: tuple[int, int]
    scales: np.ndarray | None = None
    oris: np.ndarray | None = None
    extractor: str | None = None

    def __len__(self) -> int:
        return len(self.keypoints)

    def arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """The features as named arrays (``np.savez``'s keyword arguments), each name after ``prefix``."""
        arrays = {"keypoints": self.keypoints, "scores": self.scores, "descriptors": self.descriptors,
                  "image_size": np.array(self.image_size), "extractor": np.array(self.extractor or ""),
                  "scales": self.scales, "oris": self.oris}
        return {prefix + k: v for k, v in arrays.items() if v is not None}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray], prefix: str = "") -> Features:
        """The features of :meth:`arrays` (an ``np.load`` of them)."""
        def get(name: str) -> np.ndarray | None:
            return arrays[prefix + name] if prefix + name in arrays else None

        return cls(get("keypoints"), get("scores"), get("descriptors"), tuple(get("image_size").tolist()),
                   scales=get("scales"), oris=get("oris"), extractor=str(get("extractor")) or None)

    def subset(self, keep: np.ndarray) -> Features:
        """The features ``keep`` selects (a bool mask ``(N,)`` or indices), in their order."""
        return Features(self.keypoints[keep], self.scores[keep], self.descriptors[keep], self.image_size,
                        None if self.scales is None else self.scales[keep],
                        None if self.oris is None else self.oris[keep], self.extractor)


def _device(device: torch.device | str | None) -> torch.device:
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _as_rgb(image: Image) -> np.ndarray:
    """Return ``image`` (HxWx3 or HxW, float in [0, 1] or uint8; numpy or torch) as HxWx3 float32 in [0, 1]."""
    array = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[..., 0]
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"image must be HxWx3 or HxW, got shape {tuple(array.shape)}")
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    if not np.issubdtype(array.dtype, np.floating):
        raise ValueError(f"image must be float in [0, 1] or uint8, got dtype {array.dtype}")
    if array.size and (array.min() < -1e-3 or array.max() > 1.0 + 1e-3):
        raise ValueError(f"float image values must be in [0, 1], got [{array.min():g}, {array.max():g}]")
    return np.ascontiguousarray(array, dtype=np.float32)


def _resize(rgb: np.ndarray, resize_max: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Downscale so the longer side is at most ``resize_max`` (never upscale).

    Returns:
        The image and the per-axis factors ``(sx, sy)`` that map its COLMAP-convention pixels to the input's.
    """
    h, w = rgb.shape[:2]
    if resize_max is None or max(h, w) <= resize_max:
        return rgb, np.ones(2, np.float32)
    scale = resize_max / max(h, w)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    resized = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return resized, np.array([w / size[0], h / size[1]], np.float32)


@functools.lru_cache(maxsize=8)
def _model(kind: str, name: str, params: str, device: str) -> Any:
    """Build (and load the weights of) one extractor or matcher; cached per (conf, device)."""
    registry = EXTRACTORS if kind == "extractor" else MATCHERS
    logger.debug("Loading %s %s %s on %s", kind, name, params, device)
    return registry[name](json.loads(params)).to(device)


def clear_cache() -> None:
    """Drop the cached networks (frees their memory; the next call reloads the weights)."""
    _model.cache_clear()


def extractor_version(conf: Conf = DEFAULT_CONF) -> str:
    """:func:`~.weights.weights_version` of the weight files that ``conf``'s extractor loads (``"none"`` for
    SIFT): the key of features extracted with ``conf`` and cached on disk."""
    section = resolve_conf(conf)["extractor"]
    return weights_version(EXTRACTORS[section["name"]].weight_files(section))


def _load(kind: str, section: Mapping[str, Any], device: torch.device) -> Any:
    params = {k: v for k, v in section.items() if k not in ("name", "resize_max")}
    return _model(kind, section["name"], json.dumps(params, sort_keys=True), str(device))


def extract(image: Image, conf: Conf = DEFAULT_CONF, device: torch.device | str | None = None) -> Features:
    """Detect and describe local features in one image.

    Args:
        image: HxWx3 RGB or HxW gray, float in [0, 1] or uint8, numpy array or torch tensor.
        conf: preset name (see ``confs``) or dict of overrides (see :func:`~.conf.resolve_conf`).
        device: torch device for the networks; default CUDA if available, else CPU.

    Returns:
        The features, keypoints in COLMAP's pixel convention in ``image``'s frame.
    """
    full = resolve_conf(conf)
    section = full["extractor"]
    dev = _device(device)
    rgb = _as_rgb(image)
    resized, factors = _resize(rgb, section["resize_max"])
    extractor = _load("extractor", section, dev)
    with torch.inference_mode():
        tensor = torch.from_numpy(resized).permute(2, 0, 1)[None].to(dev)
        out = {k: v.float().cpu().numpy() for k, v in extractor(tensor).items()}
    return Features(
        keypoints=((out["keypoints"] + 0.5) * factors).astype(np.float32),  # (0, 0)-centred -> COLMAP, then rescale
        scores=out["scores"],
        descriptors=out["descriptors"],
        image_size=(rgb.shape[1], rgb.shape[0]),
        scales=out["scales"] * float(factors.mean()) if "scales" in out else None,
        oris=out.get("oris"),
        extractor=section["name"],
    )


def sift_subset_applies(source: Conf, target: Conf) -> bool:
    """Whether :func:`sift_subset` can stand for an extraction with ``target`` from ``source``'s features: both
    SIFT of one detector and descriptor, ``source``'s contrast threshold no higher than ``target``'s."""
    s, t = resolve_conf(source)["extractor"], resolve_conf(target)["extractor"]
    if not s["name"] == t["name"] == "sift":
        return False
    same = all(s[k] == t[k] for k in ("root_sift", "edge_threshold", "n_octave_layers", "sigma"))
    return same and s["contrast_threshold"] <= t["contrast_threshold"]


def sift_subset(features: Features, conf: Conf, image_size: tuple[int, int]) -> Features:
    """The SIFT ``features`` of an image that an extraction with ``conf`` from the same image at ``image_size``
    (width, height; at most the features' size) would detect, in the pixels of that size (see
    :func:`sift_subset_applies` for the confs it holds for).

    OpenCV's SIFT reports no keypoint finer than ``sigma * 2 ** (0.5 / n_octave_layers)`` pixels of the image it
    describes (its first octave is that image upscaled 2x, and the interpolation reaches half a layer below the
    first) and none whose response is under ``contrast_threshold / n_octave_layers``: the keypoints of a finer
    image with a lower threshold that pass both, at the extraction's resolution (``conf``'s ``resize_max``), the
    strongest ``max_keypoints`` of them. The positions and descriptors are the finer image's.
    """
    section = resolve_conf(conf)["extractor"]
    width, height = image_size
    factors = np.array([width / features.image_size[0], height / features.image_size[1]], np.float32)
    scales = features.scales * float(factors.mean())
    side = max(width, height)
    resize = section["resize_max"] / side if section["resize_max"] is not None and side > section["resize_max"] else 1
    layers = section["n_octave_layers"]
    finest = section["sigma"] * 2 ** (0.5 / layers) * (1 - 1e-3)  # OpenCV's float round-off at the bound
    keep = np.flatnonzero((scales * resize >= finest) & (features.scores * layers >= section["contrast_threshold"]))
    count = section["max_keypoints"]
    if count is not None and 0 < count < len(keep):
        keep = keep[np.argsort(-features.scores[keep], kind="stable")[:count]]
    return Features(keypoints=(features.keypoints[keep] * factors).astype(np.float32), scores=features.scores[keep],
                    descriptors=features.descriptors[keep], image_size=(width, height),
                    scales=scales[keep], oris=features.oris[keep],
                    extractor=features.extractor)


def _to_matcher_input(feats: Features, device: torch.device) -> dict[str, torch.Tensor]:
    """Tensors for a matcher: keypoints back in the (0, 0)-centred convention the networks were trained in."""
    data = {
        "keypoints": torch.as_tensor(np.asarray(feats.keypoints, np.float32) - 0.5, device=device).reshape(-1, 2),
        "descriptors": torch.as_tensor(np.asarray(feats.descriptors, np.float32), device=device),
        "image_size": torch.tensor(feats.image_size, dtype=torch.float32, device=device),
    }
    for key in ("scales", "oris"):
        if getattr(feats, key) is not None:
            data[key] = torch.as_tensor(np.asarray(getattr(feats, key), np.float32), device=device)
    return data


def match_features(
    feats0: Features, feats1: Features, conf: Conf = DEFAULT_CONF, device: torch.device | str | None = None,
    wanted1: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Match two feature sets (from :func:`extract` with the same conf); ``wanted1`` ``(N1,)`` bool: only the
    matches to these keypoints of ``feats1``, the same ones as without it (e.g. those with a 3D point; the
    nearest-neighbour matcher then computes only what they need, the others filter their matches).

    Returns:
        ``matches`` ``(M, 2)`` int64 indices into ``feats0`` / ``feats1`` and ``scores`` ``(M,)`` float32.

    Raises:
        ValueError: the descriptors differ in dimension, the conf's LightGlue was trained for other features, or
            ``wanted1`` is not one flag per keypoint of ``feats1``.
    """
    section = resolve_conf(conf)["matcher"]
    if feats0.descriptors.shape[1:] != feats1.descriptors.shape[1:]:
        raise ValueError(
            f"descriptor dimensions differ: {feats0.descriptors.shape[1:]} vs {feats1.descriptors.shape[1:]}"
        )
    if section["name"] == "lightglue":
        for feats in (feats0, feats1):
            if feats.extractor not in (None, section["weights"]):
                raise ValueError(
                    f"LightGlue weights {section['weights']!r} do not fit {feats.extractor!r} features; "
                    f"match with the conf the features were extracted with"
                )
    if wanted1 is not None and np.shape(wanted1) != (len(feats1.keypoints),):
        raise ValueError(f"wanted1 has shape {np.shape(wanted1)}, not ({len(feats1.keypoints)},)")
    dev = _device(device)
    matcher = _load("matcher", section, dev)
    with torch.inference_mode():
        inputs = _to_matcher_input(feats0, dev), _to_matcher_input(feats1, dev)
        wanted = None if wanted1 is None else torch.as_tensor(np.asarray(wanted1, bool), device=dev)
        if isinstance(matcher, NearestNeighborMatcher):
            matches, scores = matcher(*inputs, wanted1=wanted)
        else:
            matches, scores = matcher(*inputs)
            if wanted is not None:
                keep = wanted[matches[:, 1]]
                matches, scores = matches[keep], scores[keep]
    return matches.cpu().numpy().astype(np.int64).reshape(-1, 2), scores.cpu().numpy().astype(np.float32)


def match(
    image0: Image, image1: Image, conf: Conf = DEFAULT_CONF, device: torch.device | str | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Extract and match two images.

    Returns:
        ``kpts0`` ``(M, 2)``, ``kpts1`` ``(M, 2)`` float32 matched keypoints in COLMAP's pixel convention, each in
        its image's frame, and ``scores`` ``(M,)`` float32.
    """
    feats0 = extract(image0, conf, device)
    feats1 = extract(image1, conf, device)
    matches, scores = match_features(feats0, feats1, conf, device)
    return feats0.keypoints[matches[:, 0]], feats1.keypoints[matches[:, 1]], scores
