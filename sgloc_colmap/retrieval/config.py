"""Retrieval configuration: one typed dataclass with the paper's training defaults."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from ..conf import build_conf, check_nested, check_threads, doc_field
from ..errors import InputError
from ..segmentation.segmenters import resolve_segmenter_conf
from .encoders import resolve_encoder_conf


@dataclass
class RetrievalConf:
    """Semantic retrieval's training on the map's own views: the 2D and 3D instances, the network, the training."""

    # 2D instances
    segmenter: str | dict | None = doc_field(None, "segmenter preset or conf of the 2D instances (None: the one "
                                             "the map was built with, map.json).")
    encoder: str | dict = doc_field("disk", "instance encoder preset or conf (see sgloc_colmap.retrieval.encoders).")
    min_area: float = doc_field(0.002, "smallest 2D instance, fraction of the image.")
    max_instances_2d: int = doc_field(32, "most 2D instances of an image (the largest kept).")
    # 3D instances
    max_instances_3d: int = doc_field(64, "most 3D instances of a submap.")
    num_points: int = doc_field(32, "points per instance fed to the point-cloud encoder.")
    point_checkpoint: str | None = doc_field(None, "pretrained point-cloud encoder state dict (None: trained from "
                                             "scratch).")
    # Network
    dim: int = doc_field(256, "length of the instance and scene descriptors.")
    hidden: int = doc_field(128, "length of each instance attribute's encoding.")
    heads: int = doc_field(4, "self-attention heads over the instances (dim must be a multiple of "
                             "them).")
    layers: int = doc_field(2, "self-attention layers over the instances.")
    # Training (symmetric InfoNCE)
    epochs: int = doc_field(24, "training epochs over the map's views.")
    min_steps: int = doc_field(400, "small maps train for more epochs, so that they get at least this many updates "
                               "(fewer leave a small map underfit).")
    batch_size: int = doc_field(32, "views per training batch.")
    lr: float = doc_field(1e-4, "Adam's learning rate (the paper's larger ones collapse every descriptor to one on "
                          "small maps).")
    tau: float = doc_field(0.1, "temperature of the InfoNCE loss.")
    instance_dropout: float = doc_field(0.2, "training drops each 2D instance with this probability (one "
                                            "always stays).")
    color_jitter: float = doc_field(0.05, "training gives each instance set a colour gain and "
                                        "per-channel offsets of this standard deviation (the offsets half of it).")
    ignore_overlaps: bool = doc_field(True, "other submaps whose cube holds an image's pose are not its negatives.")
    seed: int = doc_field(0, "seed of the training's random choices.")
    num_threads: int | str | None = doc_field("auto", "torch threads while describing the views and training (auto: "
                                              "the cores that other processes leave free when it starts, as this "
                                              "network's small ops run slower on busy cores than on fewer idle "
                                              "ones; None: torch's default).")

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if min(self.epochs, self.batch_size, self.max_instances_2d, self.max_instances_3d, self.num_points) < 1:
            raise InputError("epochs, batch_size, max_instances_2d/3d and num_points must be >= 1")
        if self.min_steps < 0:
            raise InputError(f"min_steps must be >= 0, got {self.min_steps}")
        if self.dim % self.heads:
            raise InputError(f"dim ({self.dim}) must be a multiple of heads ({self.heads})")
        if not (self.tau > 0 and self.lr > 0 and 0 <= self.instance_dropout < 1):
            raise InputError("tau and lr must be > 0 and instance_dropout in [0, 1)")
        check_threads(self.num_threads, "num_threads")
        if self.segmenter is not None:
            check_nested("segmenter", resolve_segmenter_conf, self.segmenter)
        check_nested("encoder", resolve_encoder_conf, self.encoder)


# One registry per stage, as the mapping and localizer ones: these stages' defaults fit every scene so far.
PRESETS: dict[str, dict[str, Any]] = {"default": {}}


def make_conf(conf: RetrievalConf | str | dict[str, Any] | None = None, **overrides: Any) -> RetrievalConf:
    """A RetrievalConf from None (the defaults), a preset name, a dict of fields or a RetrievalConf, plus
    overrides (None ignored).

    Raises:
        InputError: unknown preset or field, a wrong type, or values that cannot work.
    """
    return build_conf(RetrievalConf, conf, overrides, what="retrieval", presets=PRESETS, default="default")


make_retrieval_conf = make_conf  # the name sgloc_colmap.retrieval exports
