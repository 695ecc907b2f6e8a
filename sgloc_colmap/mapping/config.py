"""Mapping configuration: one typed dataclass with the standard 3DGS / Gaussian Grouping defaults, named presets.

Schedules (densification, opacity reset, SH ramp-up, identity training) are given as fractions of
``iterations`` (the ``*_fraction`` fields) so that a preset stays consistent when ``--iterations`` changes, periods
of work done during training in iterations (the ``*_iterations`` fields); the GPU preset reproduces the
INRIA 30k-iteration schedule (densify 500..15000 every 100, reset every 3000, SH degree +1 every 1000).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

from ..conf import build_conf, check_nested, doc_field
from ..errors import InputError
from ..segmentation.segmenters import resolve_segmenter_conf

# every learning rate of a run, which a run sized by its views scales (MappingConf.scale_lr_to_run)
LEARNING_RATES = ("position_lr_init", "position_lr_final", "feature_lr", "opacity_lr", "scaling_lr", "rotation_lr",
                  "identity_lr", "classifier_lr")


@dataclass
class MappingConf:
    """Everything ``sgloc map`` trains: the data, the optimisation, the initialisation, the adaptive density control,
    the identities (Gaussian Grouping), the instances and the run's periods."""

    # Data
    max_side: int | None = doc_field(None, "downscale training images so that their longer side is at most this "
                                     "(pixels; None: as they are).")
    holdout_every: int = doc_field(0, "0: every selected image trains the map, as a map to localize in wants (and "
                                   "INRIA 3DGS without --eval); n >= 2: every n-th image (index % n == 0) is held "
                                   "out, for the held-out PSNR / SSIM / depth error in map.json.")
    # Optimisation
    iterations: int = doc_field(30_000, "training iterations (one view each); the schedules' fractions are of "
                                "these. With iterations_per_view, the most a run takes.")
    iterations_per_view: int = doc_field(0, "0: the run is `iterations` long whatever the number of views; n >= 1: "
                                         "n iterations a training view, at least min_iterations and at most "
                                         "iterations, densified as many times (MappingConf.for_views).")
    min_iterations: int = doc_field(1, "the fewest iterations of a run sized by iterations_per_view.")
    scale_lr_to_run: bool = doc_field(True, "a run sized by iterations_per_view to n < iterations iterations "
                                      "multiplies every learning rate (LEARNING_RATES) by iterations / n: Adam moves "
                                      "a parameter about one learning rate a step, so fewer steps must be longer to "
                                      "go as far; False: the rates as given.")
    coarse_until_fraction: float = doc_field(0.0, "fraction of the iterations trained at coarse_scale of the "
                                             "views' resolution (a fraction of the pixels, so cheaper iterations, "
                                             "while the coarse structure forms); the rest at full resolution. 0: "
                                             "every iteration at full resolution.")
    coarse_scale: float = doc_field(0.5, "resolution of those iterations, as a fraction of the views' (0 < s <= 1).")
    seed: int = doc_field(0, "seed of the view order, the initial subset and every random choice of the training.")
    device: str = doc_field("auto", "torch device (auto: CUDA when available, else CPU).")
    num_threads: int | None = doc_field(None, "torch intra-op threads while mapping (None: torch's default).")
    backend: str | None = doc_field(None, "renderer backend (None: sgloc_colmap.render's automatic choice).")
    sh_degree: int = doc_field(3, "highest spherical-harmonics degree of the Gaussians' colours (0-3).")
    sh_increase_every_fraction: float = doc_field(1000 / 30_000, "fraction of the iterations between SH degree "
                                                  "increments.")
    lambda_dssim: float = doc_field(0.2, "weight of the D-SSIM term against L1 in the photometric loss.")
    antialiased: bool = doc_field(False, "Mip-Splatting's filters: each Gaussian convolved with a 3D filter no finer "
                                  "than the training views sample it (recomputed from them after every "
                                  "densification) and rendered with the 2D mip filter, so that renders at other "
                                  "resolutions than the training one do not alias; the map records it and renders "
                                  "so too.")
    lambda_depth: float = doc_field(0.0, "sparse depth supervision: the rendered expected depth at the projections "
                                    "of the COLMAP points a view observes, L1 of the relative error. Without it a "
                                    "few-view map fits the photos with Gaussians in front of the surfaces, and "
                                    "lifting keypoints with that depth (the fine stage) inherits the error. 0: off "
                                    "(plain 3DGS).")
    depth_maps: str | None = doc_field("auto", "dense depth supervision where the project has depth maps (COLMAP's "
                                       "layout, sgloc_colmap.io.depth_maps): their folder; auto: the COLMAP "
                                       "workspace's stereo/depth_maps beside the model or the images, when there is "
                                       "one; None: off. Views without a depth map go without.")
    lambda_dense_depth: float = doc_field(0.1, "weight of the dense depth term: the rendered expected depth against "
                                          "the depth maps at every opaque pixel with depth, L1 of the relative "
                                          "error.")
    random_background: bool = doc_field(False, "train against a random background colour each iteration (instead "
                                        "of black).")
    position_lr_init: float = doc_field(1.6e-4, "learning rate of the Gaussians' positions at the start, times the "
                                        "scene extent (as 3DGS).")
    position_lr_final: float = doc_field(1.6e-6, "the same at the end of the run, times the scene extent "
                                         "(an exponential decay between the two).")
    feature_lr: float = doc_field(2.5e-3, "learning rate of the SH degree 0 colours; higher degrees use feature_lr "
                                  "/ 20.")
    opacity_lr: float = doc_field(0.025, "learning rate of the opacities.")
    scaling_lr: float = doc_field(5e-3, "learning rate of the (log) scales.")
    rotation_lr: float = doc_field(1e-3, "learning rate of the rotations.")
    # Initialisation
    init_opacity: float = doc_field(0.1, "opacity of the initial Gaussians (one per COLMAP point).")
    init_scale_neighbors: int = doc_field(3, "initial scale: RMS distance to this many nearest neighbours.")
    max_init_points: int | None = doc_field(None, "a random subset of the COLMAP points when there are more (None: "
                                            "all).")
    # Adaptive density control
    densify_from_fraction: float = doc_field(500 / 30_000, "fraction of the iterations after which densification "
                                             "starts.")
    densify_until_fraction: float = doc_field(15_000 / 30_000, "fraction of the iterations after which it stops.")
    densify_every_iterations: int = doc_field(100, "iterations between densifications.")
    densify_grad_threshold: float = doc_field(2e-4, "a Gaussian whose mean screen-space position gradient exceeds "
                                              "this is cloned or split.")
    absgrad: bool = doc_field(False, "AbsGS (gsplat's absgrad): densify on the sum of each pixel's absolute "
                              "screen-space gradient, which texture cannot cancel as it cancels the signed sum; its "
                              "threshold is several times the signed one's (gsplat uses 0.0008).")
    percent_dense: float = doc_field(0.01, "Gaussians smaller than this fraction of the scene extent are cloned, "
                                     "larger ones split.")
    opacity_reset_every_fraction: float = doc_field(3000 / 30_000, "fraction of the iterations between opacity "
                                                    "resets.")
    min_opacity: float = doc_field(0.005, "fainter Gaussians are pruned at each densification.")
    max_screen_size: float = doc_field(20.0, "prune Gaussians larger than this on screen (pixels) after the first "
                                       "opacity reset.")
    max_world_size: float = doc_field(0.1, "prune Gaussians larger than this fraction of the scene extent, likewise.")
    max_gaussians: int = doc_field(3_000_000, "budget: densification never exceeds it.")
    # Identities (Gaussian Grouping)
    identity: bool = doc_field(True, "train an identity encoding per Gaussian (Gaussian Grouping) for the instances "
                               "that semantic retrieval needs (`sgloc map` leaves it out where it trains no "
                               "retrieval model, unless set).")
    identity_dim: int = doc_field(16, "length of each Gaussian's identity encoding.")
    identity_from_fraction: float = doc_field(0.0, "fraction of the iterations after which the masks are built and "
                                              "the identities trained.")
    identity_lr: float = doc_field(2.5e-3, "learning rate of the identity encodings.")
    classifier_lr: float = doc_field(5e-4, "learning rate of the linear classifier of the identities.")
    lambda_identity: float = doc_field(1.0, "weight of the 2D cross-entropy of the rendered identities, divided by "
                                       "log(number of classes) as in Gaussian Grouping.")
    lambda_3d: float = doc_field(2.0, "weight of the 3D KNN KL regulariser of the identities.")
    reg3d_every_iterations: int = doc_field(2, "iterations between evaluations of the 3D regulariser.")
    reg3d_k: int = doc_field(5, "neighbours of each sampled Gaussian in the 3D regulariser.")
    reg3d_sample: int = doc_field(1000, "Gaussians sampled for the 3D regulariser each time.")
    segmenter: str | dict | None = doc_field(None, "sgloc_colmap.segmentation.make_segmenter preset or conf of the "
                                             "training masks (None: the default segmenter).")
    association: dict | None = doc_field(None, "overrides of sgloc_colmap.segmentation.AssociationConf (the "
                                         "masks' association across views).")
    min_track_observations: int = doc_field(20, "images with fewer tracked COLMAP points get rendered-depth pseudo "
                                            "observations for the association.")
    # Instance extraction and cleaning
    min_confidence: float = doc_field(0.5, "classifier probability for a Gaussian to get an instance id.")
    min_instance_gaussians: int = doc_field(20, "smaller instances are dropped.")
    min_instance_cohesion: float = doc_field(0.3, "instances whose Gaussians mostly neighbour other instances' are "
                                             "dropped.")
    clean_k: int = doc_field(8, "neighbours of each Gaussian in the instances' cleaning.")
    # Run
    checkpoint_every_iterations: int = doc_field(1000, "iterations between training checkpoints (an "
                                                 "interrupted run resumes from the last).")
    eval_every_iterations: int = doc_field(0, "iterations between held-out evaluations during training (0: only at "
                                           "the end).")
    log_every_iterations: int = doc_field(10, "iterations between progress-bar refreshes.")

    # names before their unit was part of them, still accepted (with a warning)
    renamed: ClassVar[dict[str, str]] = {
        name: f"{name}_{unit}" for unit, names in (
            ("fraction", ("sh_increase_every", "densify_from", "densify_until", "opacity_reset_every",
                          "identity_from")),
            ("iterations", ("densify_every", "reg3d_every", "checkpoint_every", "eval_every", "log_every")))
        for name in names}

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if self.iterations < 1 or self.min_iterations < 1:
            raise InputError(f"iterations and min_iterations must be >= 1, got {self.iterations} and "
                             f"{self.min_iterations}")
        if self.iterations_per_view < 0:
            raise InputError(f"iterations_per_view must be >= 0, got {self.iterations_per_view}")
        if self.max_side is not None and self.max_side < 16:
            raise InputError(f"max_side must be >= 16 pixels, got {self.max_side}")
        if not 0 < self.coarse_scale <= 1:
            raise InputError(f"coarse_scale must be in (0, 1], got {self.coarse_scale}")
        if not 0 <= self.sh_degree <= 3:
            raise InputError(f"sh_degree must be 0..3, got {self.sh_degree}")
        if self.holdout_every < 2 and self.holdout_every != 0:
            raise InputError(f"holdout_every must be 0 (no held-out views) or >= 2, got {self.holdout_every}")
        if self.max_gaussians < 1:
            raise InputError(f"max_gaussians must be >= 1, got {self.max_gaussians}")
        if self.lambda_depth < 0 or self.lambda_dense_depth < 0:
            raise InputError(f"lambda_depth and lambda_dense_depth must be >= 0, got {self.lambda_depth} and "
                             f"{self.lambda_dense_depth}")
        fractions = {name: getattr(self, name) for name in self.__dataclass_fields__ if name.endswith("_fraction")}
        outside = [f"{name}={value}" for name, value in fractions.items() if not 0 <= value <= 1]
        if outside:
            raise InputError(f"fractions of the run must be in [0, 1]: {', '.join(outside)}")
        periods = {name: getattr(self, name) for name in self.__dataclass_fields__
                   if name.endswith("_every_iterations")}
        below = [f"{name}={value}" for name, value in periods.items()
                 if value < (0 if name == "eval_every_iterations" else 1)]
        if below:
            raise InputError(f"periods in iterations must be >= 1 (eval_every_iterations >= 0): {', '.join(below)}")
        check_nested("segmenter", resolve_segmenter_conf, self.segmenter)

    def for_views(self, num_views: int) -> MappingConf:
        """The run for ``num_views`` training views. With ``iterations_per_view``, that many iterations a view,
        clamped to [``min_iterations``, ``iterations``], ``densify_every_iterations`` scaled alike (rounded up), so
        that the schedule's fractions keep its densifications and opacity resets, and with ``scale_lr_to_run`` the
        learning rates scaled by ``iterations`` / the run's; without, this conf."""
        if not self.iterations_per_view:
            return self
        n = min(self.iterations, max(self.min_iterations, self.iterations_per_view * num_views))
        every = -(-self.densify_every_iterations * n // self.iterations)
        scale = self.iterations / n if self.scale_lr_to_run else 1.0
        rates = {name: getattr(self, name) * scale for name in LEARNING_RATES}
        return dataclasses.replace(self, iterations=n, densify_every_iterations=every, iterations_per_view=0, **rates)

    def at(self, fraction: float) -> int:
        """Iteration number of a schedule fraction."""
        return int(round(fraction * self.iterations))

    def every(self, fraction: float) -> int:
        """Period in iterations of a schedule fraction (at least 1)."""
        return max(1, self.at(fraction))

    def densifying_at(self, i: int) -> bool:
        """Whether iteration ``i`` (1-based) lies in the densification phase: as 3DGS, before (not at)
        ``densify_until_fraction``."""
        return i < self.at(self.densify_until_fraction)

    def densifies_after(self, i: int) -> bool:
        """Whether the adaptive density control runs after iteration ``i`` (1-based): in the densification phase,
        after ``densify_from_fraction``, every ``densify_every_iterations``."""
        return (self.densifying_at(i) and i > self.at(self.densify_from_fraction)
                and i % self.densify_every_iterations == 0)

    def resets_opacity_after(self, i: int) -> bool:
        """Whether the opacities are reset after iteration ``i`` (1-based), in the densification phase."""
        return self.densifying_at(i) and i % self.every(self.opacity_reset_every_fraction) == 0


PRESETS: dict[str, dict[str, Any]] = {
    # The INRIA / Gaussian Grouping defaults at full resolution with the CUDA backend when gsplat is installed.
    "gpu": {"max_side": 1600, "lambda_depth": 0.1},
    # Tuned for a 2-core CPU: low resolution, a short schedule, a small budget, SH degree 1.
    "cpu": {
        "max_side": 384,
        "iterations": 1000,
        # a map of few views needs fewer (longer) steps; 25 a view leave castle's 10-view maps behind
        # (docs/suite.md, "A schedule sized by the views")
        "iterations_per_view": 40,
        "min_iterations": 160,
        # half the dataclass's threshold: more Gaussians, a higher held-out PSNR and better `pnp` poses on the suite
        # (docs/suite.md, "The densification threshold at 1e-4")
        "densify_grad_threshold": 1e-4,
        "sh_degree": 1,
        "sh_increase_every_fraction": 0.25,
        # a short schedule leaves the depth far off without a strong depth term (docs/benchmarks.md, Mapping)
        "lambda_depth": 0.5,
        # rendered at the queries' resolution without aliasing, where the queries are larger than the map's views
        "antialiased": True,
        "densify_from_fraction": 0.05,
        "densify_until_fraction": 0.6,
        "densify_every_iterations": 100,
        "opacity_reset_every_fraction": 0.3,
        "max_gaussians": 200_000,
        "identity_from_fraction": 0.6,  # after the last densification and opacity reset: identities on settled geometry
        "identity_lr": 0.025,  # 10x Gaussian Grouping's: identities get 400 instead of 30000 iterations
        "classifier_lr": 0.005,
        "reg3d_every_iterations": 5,
        "checkpoint_every_iterations": 250,
    },
}
# The `cpu` schedule at up to 768 px (the Strecha and 7-Scenes photos' own size) with a stronger depth term
# (docs/benchmarks.md, Mapping), measured at 1000 iterations whatever the views.
PRESETS["cpu-full"] = {**PRESETS["cpu"], "max_side": 768, "lambda_depth": 2.0, "iterations_per_view": 0,
                       "min_iterations": 1}
# The `cpu` schedule in 10 iterations a view (at least 125, at most cpu's 1000), densified as many times, for the
# photo finish (pnp+photos). The finish re-estimates the pose from the mapping photos, and its poses hold on such a
# map; poses from the map alone (pnp) do not on every scene (docs/suite.md, "A map for the photo finish").
# Its figures are at the dataclass's densification threshold.
PRESETS["cpu-fast"] = {**PRESETS["cpu"], "iterations_per_view": 10, "min_iterations": 125,
                       "densify_grad_threshold": 2e-4}
# Presets whose maps serve the photo finish only: a localizer without photos warns on them.
PHOTO_FINISH_PRESETS = ("cpu-fast",)


def make_conf(preset: str | dict | MappingConf | None = "cpu", **overrides: Any) -> MappingConf:
    """A MappingConf from a preset name (see PRESETS), a dict of fields (``"preset"`` picks the base, else the
    dataclass defaults), a MappingConf or None (the dataclass defaults), plus overrides (None ones ignored).

    Raises:
        InputError: unknown preset or field, a wrong type, a value out of range.
    """
    return build_conf(MappingConf, preset, overrides, what="mapping", presets=PRESETS)
