"""SIFT keypoints and (Root)SIFT descriptors from OpenCV: the weight-free extractor.

Same interface as :mod:`.extractors`: takes ``(1, 3, H, W)`` float32 in [0, 1], returns ``keypoints`` ``(N, 2)``
with the centre of the top-left pixel at ``(0, 0)``, ``scores`` (detector response), ``descriptors`` ``(N, 128)``
L2-normalised, plus ``scales`` (OpenCV ``KeyPoint.size``, px) and ``oris`` (degrees), which AdaLAM uses.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch


class SiftExtractor:
    """OpenCV SIFT. Conf: ``max_keypoints`` (None or <= 0: all), ``root_sift``, ``contrast_threshold``,
    ``edge_threshold``, ``n_octave_layers``, ``sigma``."""

    defaults: dict[str, Any] = {
        "max_keypoints": 2048,
        "root_sift": True,
        "contrast_threshold": 0.04,
        "edge_threshold": 10.0,
        "n_octave_layers": 3,
        "sigma": 1.6,
    }

    @staticmethod
    def weight_files(conf: dict[str, Any]) -> tuple[str, ...]:
        return ()

    def __init__(self, conf: dict[str, Any]) -> None:
        self.conf = conf
        n = conf["max_keypoints"]
        # The default (imprecise) 2x upscaling of the first octave shifts keypoints by +0.25 px.
        self.sift = cv2.SIFT_create(
            nfeatures=n if n is not None and n > 0 else 0,
            nOctaveLayers=conf["n_octave_layers"],
            contrastThreshold=conf["contrast_threshold"],
            edgeThreshold=conf["edge_threshold"],
            sigma=conf["sigma"],
            enable_precise_upscale=True,
        )

    def to(self, device: torch.device | str) -> SiftExtractor:
        """OpenCV runs on the CPU whatever the device; outputs are CPU tensors."""
        return self

    def __call__(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        """Detect and describe ``image`` ``(1, 3, H, W)``; see the module docstring for the outputs."""
        rgb = image[0].permute(1, 2, 0).float().cpu().numpy()
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        gray = np.clip(np.rint(gray * 255.0), 0, 255).astype(np.uint8)
        kpts, desc = self.sift.detectAndCompute(gray, None)
        n = self.conf["max_keypoints"]
        if n is not None and 0 < n < len(kpts):  # OpenCV keeps ties at the cut
            order = np.argsort([-k.response for k in kpts], kind="stable")[:n]
            kpts, desc = [kpts[i] for i in order], desc[order]
        if desc is None:
            desc = np.zeros((0, 128), np.float32)
        desc = desc.astype(np.float32)
        if self.conf["root_sift"]:  # Arandjelovic & Zisserman 2012: Hellinger kernel, L2-normalised result
            desc = np.sqrt(desc / np.maximum(desc.sum(1, keepdims=True), 1e-12))
        else:
            desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        return {
            "keypoints": torch.tensor([k.pt for k in kpts], dtype=torch.float32).reshape(-1, 2),
            "scores": torch.tensor([k.response for k in kpts], dtype=torch.float32),
            "descriptors": torch.from_numpy(np.ascontiguousarray(desc, dtype=np.float32)),
            "scales": torch.tensor([k.size for k in kpts], dtype=torch.float32),
            "oris": torch.tensor([k.angle for k in kpts], dtype=torch.float32),
        }
