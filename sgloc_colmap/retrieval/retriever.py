"""Retrieval of the submaps a query image sees, from the image and its intrinsics only.

Ranking methods:
- ``"semantic"`` (default): cosine between the query's scene descriptor (its 2D instances through the trained
  network) and the submaps' descriptors; submaps without instances rank last (score -1);
- ``"global"``: the baseline, cosine between the query's global feature and those of the mapping views, a submap
  scoring its best view inside its cube.
Bad input does not fail a batch: a query without segments, or a map without a (fitting) trained model, is ranked by
the global features instead, and the result says why (``Retrieval.reason``); without a model nor the mapping
images, submaps come in id order (method "none").
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
import torch

from .. import logger
from ..errors import InputError
from ..mapping.splat_map import verify_files
from ..segmentation import make_segmenter
from ..submaps import MapViews, Submap, cube_membership, load_submaps
from .batching import batch_2d
from .config import RetrievalConf, make_retrieval_conf
from .encoders import make_encoder, resolve_encoder_conf
from .instances2d import Instances2D, extract_instances, prepare_image
from .storage import INFO, RETRIEVAL_DIR, GlobalIndex, RetrievalModel, read_model
from .train import RETRIEVAL_FILES, segmenter_conf

METHODS = ("semantic", "global")
NO_MODEL = ("the map has no trained retrieval model (train it with train_retrieval or `sgloc map`; a map small "
            "enough for the localizer to take every submap needs one only for a localizer that ranks them: "
            "`sgloc map --resume --train-retrieval`)")
STALE_MODEL = "the retrieval model was trained on other submaps (retrain it with train_retrieval)"


@dataclass(frozen=True)
class Candidate:
    """A retrieved submap: its id, the ranking score (cosine) and its pose, a coarse pose of the query."""

    submap_id: int
    score: float
    cam_from_world: pycolmap.Rigid3d


class Retrieval(list):
    """The candidates, best first (a list of :class:`Candidate`), with the method that ranked them, when the
    requested method could not be used the reason, and the seconds of each step ("segment", "encode",
    "descriptor", "rank")."""

    def __init__(self, candidates: list[Candidate], method: str, reason: str | None = None,
                 timings: dict[str, float] | None = None):
        super().__init__(candidates)
        self.method, self.reason, self.timings = method, reason, dict(timings or {})


@dataclass(frozen=True)
class Query:
    """A described query: its 2D instances and, with a trained model, its scene descriptor [D] (None without),
    and the seconds each step of describing it took."""

    instances: Instances2D
    descriptor: np.ndarray | None
    timings: dict[str, float] = field(default_factory=dict)


class SemanticRetriever:
    """Retrieves submaps of one map directory; build it with :meth:`load`."""

    def __init__(self, map_dir: Path, submaps: list[Submap], views: MapViews, model: RetrievalModel | None,
                 conf: RetrievalConf | dict | None = None, unavailable: str | None = None):
        self.map_dir, self.submaps, self.views = map_dir, submaps, views
        self.unavailable = unavailable  # why there is no usable model (None when there is one)
        if model is None:
            self.network, self.descriptors, self.empty, self._index, info = None, None, None, None, {}
            conf = make_retrieval_conf(conf)
            self.segmenter_conf = segmenter_conf(conf, views.info)
            self.encoder_conf = resolve_encoder_conf(conf.encoder)
            self.max_side = views.max_side
        else:
            self.network, self.descriptors, self.empty, self._index, info = (
                model.network, model.descriptors, model.empty, model.index, model.info)
            self.segmenter_conf, self.encoder_conf, self.max_side = info["segmenter"], info["encoder"], info["max_side"]
            if self.encoder_conf["name"] == "disk" and "scale" not in self.encoder_conf:
                self.encoder_conf = {**self.encoder_conf, "scale": 1.0}  # recorded without one: full resolution
            conf = make_retrieval_conf(info["configuration"])
        self.conf, self.info = conf, info
        self.segmenter, self.encoder = make_segmenter(self.segmenter_conf), make_encoder(self.encoder_conf)

    @classmethod
    def load(cls, map_dir: str | Path, device: str | torch.device = "cpu", image_dir: str | Path | None = None,
             conf: RetrievalConf | dict | None = None) -> SemanticRetriever:
        """Load the submaps and the trained model of a map directory.

        A map without a usable trained model (none, or one trained on other submaps) still loads, with a warning:
        it then ranks by global features, computed from the mapping images (``image_dir``, default the source
        folder in ``map.json``) on first use, with the segmenter and encoder of ``conf`` (default RetrievalConf()).

        Raises:
            InputError: not a map directory, no submaps, or a damaged or unreadable model.
        """
        map_dir = Path(map_dir)
        submaps = load_submaps(map_dir)
        if (map_dir / RETRIEVAL_DIR / INFO).is_file():  # a damaged model file is named, not only its folder
            verify_files(map_dir, RETRIEVAL_FILES)
        model, unavailable = read_model(map_dir, device), None
        if model is None:
            unavailable = NO_MODEL
        elif len(model.descriptors) != len(submaps) or not np.array_equal(model.empty,
                                                                          [not s.instances for s in submaps]):
            model, unavailable = None, STALE_MODEL
        if unavailable:
            logger.warning(f"{map_dir}: {unavailable}")
        return cls(map_dir, submaps, MapViews(map_dir, image_dir), model, conf, unavailable)

    # --- describing queries ---------------------------------------------------------------------------------
    def describe(self, image: np.ndarray, camera: pycolmap.Camera) -> Query:
        """2D instances (and the descriptor) of a query image at the map's working resolution.

        Args:
            image: HxWx3 float32 in [0, 1]; camera: its intrinsics (any COLMAP model: undistorted here).
        """
        timings: dict[str, float] = {}
        image, camera = prepare_image(image, camera, self.max_side)
        instances = extract_instances(image, camera, self.segmenter, self.encoder, self.conf.min_area,
                                      self.conf.max_instances_2d, timings)
        start = time.perf_counter()
        descriptor = None
        if self.network is not None and len(instances):
            with torch.no_grad():
                descriptor = self.network.encode_2d(*batch_2d([instances]))[0].numpy()
        timings["descriptor"] = time.perf_counter() - start
        return Query(instances, descriptor, timings)

    # --- ranking ----------------------------------------------------------------------------------------------
    @functools.cached_property
    def global_index(self) -> GlobalIndex | None:
        """The trained model's global index, else one computed now from the mapping images (None without them)."""
        if self._index is not None:
            return self._index
        logger.info("Computing the global features of the mapping views (no trained retrieval model)...")
        features = []
        for view in self.views.views:
            try:
                image = self.views.load(view)
            except InputError as e:
                logger.error(f"{e}: no global features either")
                return None
            features.append(self.encoder(image, np.full(image.shape[:2], -1, np.int64), 0)[1])
        centres = np.array([v.center for v in self.views.views])
        membership = cube_membership(centres, np.array([s.center for s in self.submaps]), self.submaps[0].side)
        return GlobalIndex([v.name for v in self.views.views], np.stack(features), membership)

    def global_scores(self, query: Query) -> np.ndarray:
        """[S] best cosine between the query's global feature and the mapping views in each cube (-1 for none).

        Raises:
            InputError: no trained model, and the mapping images are unavailable.
        """
        index = self.global_index
        if index is None:
            raise InputError(f"{self.map_dir}: no global features (no trained model, mapping images unavailable)")
        similarity = index.view_global @ query.instances.global_feature
        return np.where(index.membership, similarity[:, None], -1.0).max(axis=0, initial=-1.0)

    def scores(self, query: Query, method: str = "semantic") -> tuple[np.ndarray, str, str | None]:
        """(scores [S], the method used, the reason when it is not the requested one).

        The method used is the requested one, else "global", else "none" (all scores 0: submaps in id order) when
        the map has neither a usable model nor readable mapping images.
        """
        if method not in METHODS:
            raise ValueError(f"unknown retrieval method {method!r}; valid: {METHODS}")
        reason = None
        if method == "semantic":
            if self.network is None:
                reason = self.unavailable or NO_MODEL
            elif query.descriptor is None:
                reason = "no segments found in the query image"
            elif self.empty.all():
                reason = "no submap has instances"
            else:
                return np.where(self.empty, -1.0, self.descriptors @ query.descriptor), method, None
        if self.global_index is None:
            note = "no global features either (mapping images unavailable): submaps in id order"
            return np.zeros(len(self.submaps)), "none", note if reason is None else f"{reason}; {note}"
        return self.global_scores(query), "global", None if reason is None else reason + ": ranked by global features"

    def rank(self, query: Query, k: int = 5, method: str = "semantic") -> Retrieval:
        """The ``k`` best submaps of a described query (see :meth:`scores`)."""
        start = time.perf_counter()
        scores, used, reason = self.scores(query, method)
        order = np.argsort(-scores, kind="stable")[:k]
        if reason:
            logger.warning(f"retrieval: {reason}")
        timings = {**query.timings, "rank": time.perf_counter() - start}
        return Retrieval([Candidate(int(self.submaps[i].id), float(scores[i]), self.submaps[i].pose) for i in order],
                         used, reason, timings)

    def retrieve(self, image: np.ndarray, camera: pycolmap.Camera, k: int = 5, method: str = "semantic") -> Retrieval:
        """The ``k`` submaps the query most likely sees: ``[(submap_id, score, cam_from_world)]``, best first.

        Args:
            image: HxWx3 float32 in [0, 1]; camera: its intrinsics (pycolmap.Camera, any model).
            method: "semantic" or "global" (see the module docstring).
        Returns:
            A :class:`Retrieval` (a list of :class:`Candidate`) with ``.method`` and ``.reason``.
        """
        return self.rank(self.describe(image, camera), k, method)
