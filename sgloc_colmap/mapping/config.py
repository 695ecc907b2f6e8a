"""Mapping configuration: one typed dataclass with the standard 3DGS / Gaussian Grouping defaults, named presets.

Schedules (densification, opacity reset, SH ramp-up, identity training) are given as fractions of
``iterations`` (the ``*_fraction`` fields) so that a preset stays consistent when ``--iterations`` changes, periods
of work done during training in iterations (the ``*_iterations`` fields); the GPU preset reproduces the
INRIA 30k-iteration schedule (densify 500..15000 every 100, reset every 3000, SH degree +1 every 1000).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..conf import build_conf, check_nested
from ..errors import InputError
from ..segmentation.segmenters import resolve_segmenter_conf


@dataclass
class MappingConf:
    # Data
    max_side: int | None = None  # downscale training images so that their longer side is at most this
    # 0: every selected image trains the map, as a map to localize in wants (and INRIA 3DGS without --eval); n >= 2:
    # every n-th (index % n == 0) is held out, for the held-out PSNR / SSIM / depth error in map.json
    holdout_every: int = 0
    # Optimisation
    iterations: int = 30_000
    seed: int = 0
    device: str = "auto"  # "auto": CUDA when available, else CPU
    num_threads: int | None = None  # torch intra-op threads while mapping (None: torch's default)
    backend: str | None = None  # renderer backend (None: sgloc_colmap.render's automatic choice)
    sh_degree: int = 3
    sh_increase_every_fraction: float = 1000 / 30_000  # fraction of iterations between SH degree increments
    lambda_dssim: float = 0.2
    # Mip-Splatting's filters: each Gaussian convolved with a 3D filter no finer than the training views sample it
    # (recomputed from them after every densification) and rendered with the 2D mip filter, so that renders at
    # other resolutions than the training one do not alias; the map records it and renders so too.
    antialiased: bool = False  # Mip-Splatting's 3D smoothing and 2D mip filters (above)
    # Sparse depth supervision: the rendered expected depth at the projections of the COLMAP points a view
    # observes, L1 of the relative error. Without it a few-view map fits the photos with Gaussians in front of
    # the surfaces (renders' depth 5-15% short on castle_p19 and 7-Scenes), and lifting keypoints with that depth
    # (the fine stage) inherits the error. 0: off (plain 3DGS).
    lambda_depth: float = 0.0
    # Dense depth supervision where the project has depth maps (COLMAP's layout, sgloc_colmap.io.depth_maps): the
    # rendered expected depth against them at every opaque pixel with depth, L1 of the relative error. Views
    # without a depth map go without.
    depth_maps: str | None = "auto"  # their folder; "auto": the COLMAP workspace's stereo/depth_maps beside the
    # model or the images, when there is one; None: off
    lambda_dense_depth: float = 0.1
    random_background: bool = False
    position_lr_init: float = 1.6e-4  # times the scene extent, as 3DGS
    position_lr_final: float = 1.6e-6
    feature_lr: float = 2.5e-3  # SH degree 0; higher degrees use feature_lr / 20
    opacity_lr: float = 0.025
    scaling_lr: float = 5e-3
    rotation_lr: float = 1e-3
    # Initialisation
    init_opacity: float = 0.1
    init_scale_neighbors: int = 3  # initial scale: RMS distance to this many nearest neighbours
    max_init_points: int | None = None  # random subset of points3D when there are more
    # Adaptive density control
    densify_from_fraction: float = 500 / 30_000
    densify_until_fraction: float = 15_000 / 30_000
    densify_every_iterations: int = 100
    densify_grad_threshold: float = 2e-4
    # AbsGS (gsplat's absgrad): densify on the sum of each pixel's absolute screen-space gradient, which texture
    # cannot cancel as it cancels the signed sum; its threshold is ~4x the signed one's (gsplat: 0.0008)
    absgrad: bool = False
    percent_dense: float = 0.01  # clone below, split above this fraction of the scene extent
    opacity_reset_every_fraction: float = 3000 / 30_000
    min_opacity: float = 0.005
    max_screen_size: float = 20.0  # pixels; prune larger Gaussians after the first opacity reset
    max_world_size: float = 0.1  # fraction of the scene extent; same
    max_gaussians: int = 3_000_000  # budget: densification never exceeds it
    # Identities (Gaussian Grouping)
    identity: bool = True
    identity_dim: int = 16
    identity_from_fraction: float = 0.0  # fraction of iterations after which masks are built and identities trained
    identity_lr: float = 2.5e-3
    classifier_lr: float = 5e-4
    lambda_identity: float = 1.0  # 2D cross-entropy, divided by log(num classes) as Gaussian Grouping
    lambda_3d: float = 2.0  # 3D KNN KL regulariser
    reg3d_every_iterations: int = 2
    reg3d_k: int = 5
    reg3d_sample: int = 1000
    segmenter: str | dict | None = None  # sgloc_colmap.segmentation.make_segmenter preset or conf (None: default)
    association: dict | None = None  # overrides of sgloc_colmap.segmentation.AssociationConf
    min_track_observations: int = 20  # images with fewer tracked points get rendered-depth pseudo observations
    # Instance extraction and cleaning
    min_confidence: float = 0.5  # classifier probability for a Gaussian to get an instance id
    min_instance_gaussians: int = 20  # smaller instances are dropped
    min_instance_cohesion: float = 0.3  # instances whose Gaussians mostly neighbour other instances are dropped
    clean_k: int = 8
    # Run
    checkpoint_every_iterations: int = 1000
    eval_every_iterations: int = 0  # held-out evaluation during training (0: only at the end)
    log_every_iterations: int = 10  # progress-bar refresh

    # names before their unit was part of them, still accepted (with a warning)
    renamed: ClassVar[dict[str, str]] = {
        name: f"{name}_{unit}" for unit, names in (
            ("fraction", ("sh_increase_every", "densify_from", "densify_until", "opacity_reset_every",
                          "identity_from")),
            ("iterations", ("densify_every", "reg3d_every", "checkpoint_every", "eval_every", "log_every")))
        for name in names}

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if self.iterations < 1:
            raise InputError(f"iterations must be >= 1, got {self.iterations}")
        if self.max_side is not None and self.max_side < 16:
            raise InputError(f"max_side must be >= 16 pixels, got {self.max_side}")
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

    def at(self, fraction: float) -> int:
        """Iteration number of a schedule fraction."""
        return int(round(fraction * self.iterations))

    def every(self, fraction: float) -> int:
        """Period in iterations of a schedule fraction (at least 1)."""
        return max(1, self.at(fraction))


PRESETS: dict[str, dict[str, Any]] = {
    # The INRIA / Gaussian Grouping defaults at full resolution with the CUDA backend when gsplat is installed.
    "gpu": {"max_side": 1600, "lambda_depth": 0.1},
    # Tuned for a 2-core CPU: low resolution, a short schedule, a small budget, SH degree 1.
    "cpu": {
        "max_side": 384,
        "iterations": 1000,
        "sh_degree": 1,
        "sh_increase_every_fraction": 0.25,
        # castle_p19 at 1000 iterations: rendered depth 21 % -> 1.6 % off at the held-out views' points (0.1 -> 0.5)
        "lambda_depth": 0.5,
        # rendered at the queries' resolution without aliasing (2x the map's on castle_p19 / herzjesu_p8): `pnp`
        # 14.07 -> 7.16 and 3.62 -> 1.86 cm there, RedKitchen unchanged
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
# The `cpu` schedule at up to 768 px (the Strecha and 7-Scenes photos' own size). castle_p19 at 768x512: the
# default densification threshold (2e-4) leaves 31 k Gaussians there; 1e-4 and the depth term at 2.0 give 21.998 dB
# held out in 10.9 min; 1200 iterations densify to 190 k Gaussians and pass 15 min (docs/benchmarks.md, Mapping).
PRESETS["cpu-full"] = {**PRESETS["cpu"], "max_side": 768, "densify_grad_threshold": 1e-4, "lambda_depth": 2.0}


def make_conf(preset: str | dict | MappingConf | None = "cpu", **overrides: Any) -> MappingConf:
    """A MappingConf from a preset name (see PRESETS), a dict of fields (``"preset"`` picks the base, else the
    dataclass defaults), a MappingConf or None (the dataclass defaults), plus overrides (None ones ignored).

    Raises:
        InputError: unknown preset or field, a wrong type, a value out of range.
    """
    return build_conf(MappingConf, preset, overrides, what="mapping", presets=PRESETS)
