"""Localizer configuration: a typed dataclass in sections, named presets (``PRESETS``) and their resolution.

Top level: the refinement mode, the coarse candidates, the features, the working resolution, the photo count of the
finish; sections: ``filter`` (the PSNR candidate filter), ``candidates`` (which kept candidates are refined, when
the refinement stops), ``render`` (renders at the candidate poses and the lifting of their keypoints), ``pnp``
(the render -> match -> PnP rounds), ``icomma`` (gradient descent through the renderer), ``finish`` (the photo
finish) and ``execution`` (device, renderer, threads, disk caches). The flat names of these fields (``min_psnr``,
``pnp_iterations``, ``photo_max_error``, ...) are still accepted, with a warning (``LocalizerConf.renamed``).

Candidate filter: each coarse candidate is rendered at ``filter.max_side`` and compared with the query by PSNR (dB,
over all pixels, the query and the render in [0, 1]). SGLoc's threshold is in the units of its own renders, so the
default here is relative: a candidate is kept when its PSNR is at least ``filter.min_psnr`` *and* within
``filter.psnr_margin`` dB of the best candidate's. The best candidate is always kept, so the filter never drops all
of them; and when no kept candidate can be refined, the dropped ones are refined next: on maps that render unlike
the photos, right and wrong poses score alike and the absolute threshold can drop the one right candidate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from ..conf import RenamedFields, build_conf, check_nested, check_threads, doc_field
from ..errors import InputError
from ..features.conf import resolve_conf
from ..retrieval.retriever import METHODS as RETRIEVAL_METHODS

REFINE_MODES = ("pnp", "icomma", "none")
PHOTO_MATCHING = ("matcher", "guided")


@dataclass
class FilterConf:
    """The PSNR candidate filter (see the module docstring)."""

    enabled: bool = doc_field(True, "render the coarse candidates and compare them with the query; false: no "
                              "rendering, the candidates in retrieval order (the coarse-only preset).")
    max_side: int = doc_field(128, "longer side (pixels) of the query and the renders that the filter compares.")
    min_psnr: float = doc_field(10.0, "least PSNR (dB) of a kept candidate's render.")
    psnr_margin: float = doc_field(3.0, "a kept candidate's PSNR is at most this far (dB) below the best one's.")


@dataclass
class CandidatesConf:
    """Which kept candidates are refined, best PSNR first, and when the refinement of others stops."""

    max_refine: int = doc_field(5, "refine at most this many kept candidates (it stops at an accepted one).")
    accept_inliers: int = doc_field(20, "a pnp candidate is accepted, and no other one refined, once it has this "
                                    "many PnP inliers in its matcher round and its render gained accept_psnr_gain.")
    accept_psnr_gain: float = doc_field(0.0, "an accepted pnp candidate's refined render beats its coarse render by "
                                        "at least this (dB).")


@dataclass
class RenderConf:
    """The map's renders at the candidate poses, and which of their pixels lift keypoints to 3D points."""

    near_fraction: float = doc_field(0.2, "every render leaves out the Gaussians nearer to the camera than this "
                                     "fraction of the median depth of those in view: floaters in the free space "
                                     "between the mapping photos' paths, which no training view saw up close, cover "
                                     "the render at a query's pose off those paths (0: off).")
    min_alpha: float = doc_field(0.95, "lift only keypoints where the render is at least this opaque.")
    max_depth_jump: float = doc_field(0.05, "lift only keypoints where the rendered depth varies by less than this "
                                      "fraction over the 3x3 pixels around them (a depth edge lifts to neither "
                                      "surface).")


@dataclass
class PnPConf:
    """``pnp`` refinement (see :mod:`.pnp`): render -> match (or track) -> lift -> PnP rounds, each from the new pose;
    pixels of the working resolution."""

    iterations: int = doc_field(4, "rounds at most: a matcher round, then rounds that track the render's corners "
                                "into the query, each from the pose before (pnp.converged ends them early).")
    pool_rounds: int = doc_field(2, "the pose from the last this many refining rounds' 2D-3D matches together, the "
                                 "first refining round left out (1: the last round's alone), see pnp.refine_pnp.")
    max_error: float = doc_field(3.0, "RANSAC threshold of the PnP (pixels).")
    max_match_rounds: int = doc_field(2, "matcher rounds allowed before one reaches min_inliers.")
    converged: float = doc_field(1e-4, "stop the rounds once the pose moves by less than this (radians + "
                                 "translation relative to the scene depth).")
    track_points: int = doc_field(1000, "corners of the render tracked into the query per tracking round.")
    track_consistency_px: float = doc_field(0.5, "a track must come back within this many pixels when tracked "
                                            "from the query back into the render.")
    subpixel_px: float = doc_field(1.5, "move the matcher round's query keypoints to sub-pixel positions by "
                                   "Lucas-Kanade from the render, at most this far (pixels; 0: off), see "
                                   "pnp.subpixel.")
    icomma_steps: int = doc_field(0, "finish pnp with this many icomma steps at the finest icomma level (0: none).")


@dataclass
class IcommaConf:
    """``icomma`` refinement (see :mod:`.icomma`): gradient descent on an se(3) increment of the pose (iComMa);
    pixels of the working resolution."""

    levels: tuple[float, ...] = doc_field((0.25, 0.5), "coarse-to-fine pyramid levels, fractions of the working "
                                          "resolution.")
    steps: tuple[int, ...] = doc_field((60, 30), "Adam steps at most at each level.")
    lr_rotation: float = doc_field(1e-2, "radians per step (Adam's step size), decaying to a tenth over a level.")
    lr_translation: float = doc_field(1e-2, "times the median rendered depth (scene units) per step, decaying "
                                      "likewise.")
    lambda_match: float = doc_field(0.5, "the loss is lambda * L_match + (1 - lambda) * L_pixel.")
    match_every: int = doc_field(15, "match the query with the render again every this many steps (a matching "
                                 "round).")
    match_robust_px: float = doc_field(4.0, "Cauchy scale of the keypoint residuals (pixels).")
    match_converged_px: float = doc_field(1.0, "matching is switched off once the median residual is below this "
                                          "(pixels).")
    track_max_px: float = doc_field(5.0, "a round tracks (Lucas-Kanade) instead of matching once the median "
                                    "residual is below this (pixels).")
    min_matches: int = doc_field(8, "a round with fewer matches uses L_pixel only.")
    min_improvement: float = doc_field(1e-3, "a level stops early once the loss has improved by less than this "
                                       "fraction for patience consecutive steps.")
    patience: int = doc_field(5, "consecutive steps without min_improvement that stop a level early.")


@dataclass
class FinishConf:
    """The photo finish (see :mod:`.photos`, with ``photos`` > 0): the chosen refined pose re-estimated from the
    nearest mapping photos through the 3D points of the map's COLMAP model; pixels of the feature extractor's
    resolution unless said otherwise."""

    retrieved: int = doc_field(10, "besides the photos nearest to the refined pose, this many nearest to the "
                               "coarse candidates' poses, taken in turn (hloc's retrieval pairs: the photos near a "
                               "slightly wrong pose still see the query's scene).")
    max_angle: float = doc_field(60.0, "most degrees between the viewing directions of the pose and of a photo.")
    features: str | dict | None = doc_field("sift-dense", "feature preset or conf of the photos and the query; the "
                                            "3D points: the map's source poses triangulated with these features "
                                            "(MAP_DIR/cache/photo_reference, made by sgloc map), or the "
                                            "source_model given to the Localizer as is. None: the top-level "
                                            "features, and the source model as is (one triangulated with them, "
                                            "e.g. by sgloc convert triangulate). Dense SIFT: many more points than "
                                            "SIFT's at little more time.")
    association_px: float = doc_field(0.1, "a photo keypoint takes the 3D point observed this close to it (the "
                                      "model triangulated with these features: the same positions; any other "
                                      "model: only where they coincide).")
    max_error: float = doc_field(12.0, "RANSAC threshold of the finish from a refined pose, pixels of the query as "
                                 "given (hloc's localize_sfm default: a loose threshold leaves more inliers to the "
                                 "final refinement; the fallback's: fallback_max_error).")
    max_change: float = doc_field(0.05, "accept the new pose only this close to the render-based one (radians + "
                                  "translation relative to the median depth of its points).")
    matching: str = doc_field("guided", "guided: the photos' 3D points projected with the refined pose, each taking "
                              "the most similar query keypoint near it (no network); matcher: the feature matcher "
                              "with each photo (also where no refined pose guides: the fallback).")
    guided_px: tuple[float, ...] = doc_field((24.0, 6.0), "guided: the window around each projected point (pixels "
                                             "of the query as given), one pass per window, each from the pose of "
                                             "the pass before.")
    guided_similarity: float | None = doc_field(None, "guided: least cosine similarity of the descriptors (None: "
                                                "the extractor's, photos.GUIDED_SIMILARITY: RootSIFT's run higher "
                                                "than DISK's for the same pair).")
    guided_ratio: float = doc_field(0.8, "guided: the best keypoint's descriptor distance at most this times the "
                                    "second best's in the window (Lowe's ratio: repeated structure puts look-alikes "
                                    "side by side; 1: off).")
    guided_photo_ratio: float | None = doc_field(0.9, "guided: the last pass keeps a pair only where the point's "
                                                 "photo keypoint is the query keypoint's nearest among all that "
                                                 "photo's keypoints, at most this times as far as the second "
                                                 "nearest (the matcher's ratio test, which the window alone does "
                                                 "not make: it drops points whose look-alikes repeat in the photo; "
                                                 "None: off).")
    noise_bins: int | None = doc_field(4, "the final pose refined again with each inlier's error in units of its "
                                       "group's spread among the query's inliers (Cauchy at 1): the photos' matches "
                                       "in this many quantiles of their query keypoint's scale (coarser SIFT "
                                       "keypoints are located less precisely), the pooled matches (render round, "
                                       "hloc's) one group. Needs keypoint scales (SIFT); None: pycolmap's refinement "
                                       "alone.")
    from_matcher_round: bool = doc_field(False, "finish from the pnp matcher round's pose, before any tracking "
                                         "round (the pnp rounds rendering nothing at query time); where that finish "
                                         "is rejected, the chosen candidate's tracking rounds run and it finishes "
                                         "again from their pose. Not with hloc's features, whose pose is checked "
                                         "against the tracked one.")
    fallbacks: int = doc_field(2, "when no candidate could be refined, try the photos nearest to this many coarse "
                               "candidates, best PSNR first (as hloc does with its retrieved images).")
    fallback_inliers: int = doc_field(25, "a pose from those photos is accepted with this many PnP inliers (no "
                                      "refined pose bounds it).")
    fallback_max_error: float = doc_field(0.012, "RANSAC threshold of those poses, a fraction of the query's longer "
                                          "side (hloc's 12 px at 1000 px): under a fixed pixel threshold, random "
                                          "matches of a small image agree on a pose.")
    shared_sift: bool = doc_field(True, "the pnp matcher round takes the query's SIFT from the finish's (extracted "
                                  "once, from the query as given): the keypoints that the matcher's SIFT would "
                                  "detect at the working resolution, moved into its pixels, instead of a second "
                                  "extraction. Where both feature confs are SIFT of one detector, the finish's "
                                  "contrast threshold no higher.")


@dataclass
class ExecutionConf:
    """Where and how the localizer runs, and what it keeps on disk across runs."""

    device: str = doc_field("cpu", "torch device of the map and the networks.")
    backend: str | None = doc_field(None, "renderer backend (None: sgloc_colmap.render's automatic choice).")
    num_threads: int | str | None = doc_field("auto", "torch, numba and OpenCV threads while localizing (auto: the "
                                              "cores that other processes leave free, measured before each query, "
                                              "so that a busy machine is not oversubscribed; None: leave them as "
                                              "they are).")
    render_disk_cache: bool = doc_field(True, "keep the coarse poses' renders (filter, first pnp round: render, "
                                        "features, lifted keypoints) in MAP_DIR/cache/render_views/ across runs "
                                        "(sgloc map makes those of its cameras).")
    photo_disk_cache: bool = doc_field(True, "keep the photos' features in MAP_DIR/cache/photo_features/ across "
                                       "runs.")


@dataclass
class LocalizerConf(RenamedFields):
    """Everything the :class:`.Localizer` does; pixels are of the working resolution unless said otherwise."""

    refine: str = doc_field("pnp", "pnp | icomma | none (none: the coarse pose of the best filtered candidate).")
    topk: int = doc_field(10, "coarse candidates (semantic retrieval's top k, or the first k of a pairs file).")
    every_submap_up_to: int | None = doc_field(None, "a map of at most this many submaps (None: three times topk; "
                                               "never fewer than topk) makes every one a candidate, unranked, when the "
                                               "filter is on (it orders them from the renders sgloc map made), and "
                                               "its build trains no retrieval model: on a map this small describing "
                                               "the query for retrieval costs more than it saves.")
    retrieval_method: str = doc_field("semantic", "SemanticRetriever method (semantic | global).")
    features: str | dict = doc_field("sift", "sgloc_colmap.features preset or conf of the query <-> render "
                                     "matching.")
    max_side: int | None = doc_field(None, "working resolution (longer side, pixels); None: the map's training "
                                     "resolution (an anti-aliased map: the matcher's resize_max).")
    match_max_side: int | None = doc_field(None, "the matcher sees images downscaled to this (its conf's "
                                           "resize_max; None: the working resolution); the tracking rounds and "
                                           "sub-pixel steps still run at the working resolution.")
    min_inliers: int = doc_field(12, "a pose with fewer PnP inliers is a failure (pnp, the photo finish, a "
                                 "structure-based pose).")
    photos: int = doc_field(0, "mapping photos nearest to the refined pose matched in the photo finish (0: no "
                            "finish; the finish section says how).")
    filter: FilterConf = doc_field(doc="the PSNR candidate filter.", factory=FilterConf)
    candidates: CandidatesConf = doc_field(doc="which kept candidates are refined, best PSNR first, and when the "
                                           "refinement of others stops.", factory=CandidatesConf)
    render: RenderConf = doc_field(doc="the renders at candidate poses and which of their pixels lift keypoints to "
                                   "3D points.", factory=RenderConf)
    pnp: PnPConf = doc_field(doc="the pnp refinement: render -> match (or track) -> lift -> PnP rounds.",
                             factory=PnPConf)
    icomma: IcommaConf = doc_field(doc="the icomma refinement: gradient descent through the renderer.",
                                   factory=IcommaConf)
    finish: FinishConf = doc_field(doc="the photo finish: the refined pose re-estimated from the nearest mapping "
                                   "photos (with photos > 0).", factory=FinishConf)
    execution: ExecutionConf = doc_field(doc="device, renderer, threads and disk caches.", factory=ExecutionConf)

    # the flat names of the sections' fields, still accepted (with a warning)
    renamed: ClassVar[dict[str, str]] = {
        "filter": "filter.enabled", "filter_max_side": "filter.max_side", "min_psnr": "filter.min_psnr",
        "psnr_margin": "filter.psnr_margin",
        **{name: f"candidates.{name}" for name in ("max_refine", "accept_inliers", "accept_psnr_gain")},
        **{name: f"render.{name}" for name in ("near_fraction", "min_alpha", "max_depth_jump")},
        **{f"pnp_{name}": f"pnp.{name}" for name in ("iterations", "pool_rounds", "max_error", "converged",
                                                      "icomma_steps")},
        **{name: f"pnp.{name}" for name in ("max_match_rounds", "track_points", "track_consistency_px",
                                            "subpixel_px")},
        **{f"photo_{name}": f"finish.{name}" for name in (
            "retrieved", "max_angle", "features", "association_px", "max_error", "max_change", "matching",
            "guided_px", "guided_similarity", "guided_ratio", "fallbacks", "fallback_inliers")},
        **{name: f"execution.{name}" for name in ("device", "backend", "num_threads", "render_disk_cache",
                                                  "photo_disk_cache")},
    }
    # options that only switched off a step for a measurement, and the value whose behaviour remains
    removed: ClassVar[dict[str, Any]] = {
        "refine_dropped": True, "pnp_track": True, "match_exposure": True, "photo_points_only": False,
        "photo_query_features": "full", "photo_pool_render": True}

    @property
    def feature_conf(self) -> str | dict[str, Any]:
        """``features`` with ``match_max_side`` as the extractor's ``resize_max``."""
        if self.match_max_side is None:
            return self.features
        conf = {"preset": self.features} if isinstance(self.features, str) else dict(self.features)
        conf["extractor"] = {**conf.get("extractor", {}), "resize_max": self.match_max_side}
        return conf

    @property
    def every_submap_limit(self) -> int:
        """The most submaps a map may have for every one to be a candidate (see ``every_submap_up_to``)."""
        return max(self.topk, 3 * self.topk if self.every_submap_up_to is None else self.every_submap_up_to)

    @property
    def finish_features(self) -> str | dict[str, Any]:
        """The feature conf of the photo finish: ``finish.features``, else ``features``."""
        return self.features if self.finish.features is None else self.finish.features

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        pnp, icomma, finish = self.pnp, self.icomma, self.finish
        if self.refine not in REFINE_MODES:
            raise InputError(f"refine must be one of {REFINE_MODES}, got {self.refine!r}")
        if min(self.topk, self.candidates.max_refine, pnp.iterations, pnp.pool_rounds) < 1:
            raise InputError("topk, candidates.max_refine, pnp.iterations and pnp.pool_rounds must be >= 1")
        if self.every_submap_up_to is not None and self.every_submap_up_to < 0:
            raise InputError(f"every_submap_up_to must be >= 0 or None, got {self.every_submap_up_to}")
        if self.photos < 0 or finish.retrieved < 0:
            raise InputError(f"photos and finish.retrieved must be >= 0, got {self.photos}, {finish.retrieved}")
        if not 0.0 <= self.render.near_fraction < 1.0:
            raise InputError(f"render.near_fraction must be in [0, 1), got {self.render.near_fraction}")
        if (self.max_side is not None and self.max_side < 16) or self.filter.max_side < 16:
            raise InputError("max_side and filter.max_side must be >= 16 pixels")
        if not 0.0 <= icomma.lambda_match <= 1.0:
            raise InputError(f"icomma.lambda_match must be in [0, 1], got {icomma.lambda_match}")
        if len(icomma.levels) != len(icomma.steps) or not icomma.levels:
            raise InputError("icomma.levels and icomma.steps must have the same (non-zero) length")
        check_threads(self.execution.num_threads, "execution.num_threads")
        if not 0.0 < finish.fallback_max_error < 1.0:
            raise InputError(f"finish.fallback_max_error must be in (0, 1), got {finish.fallback_max_error}")
        if not 0.0 < finish.guided_ratio <= 1.0:
            raise InputError(f"finish.guided_ratio must be in (0, 1], got {finish.guided_ratio}")
        if finish.guided_photo_ratio is not None and not 0.0 < finish.guided_photo_ratio <= 1.0:
            raise InputError(f"finish.guided_photo_ratio must be in (0, 1] or None, got {finish.guided_photo_ratio}")
        if finish.noise_bins is not None and not (isinstance(finish.noise_bins, int) and finish.noise_bins >= 1):
            raise InputError(f"finish.noise_bins must be an integer >= 1 or None, got {finish.noise_bins!r}")
        if not finish.guided_px or min(finish.guided_px) <= 0:
            raise InputError(f"finish.guided_px must be one or more windows > 0 px, got {finish.guided_px}")
        if finish.matching not in PHOTO_MATCHING:
            raise InputError(f"finish.matching must be one of {PHOTO_MATCHING}, got {finish.matching!r}")
        if self.retrieval_method not in RETRIEVAL_METHODS:
            raise InputError(f"retrieval_method must be one of {RETRIEVAL_METHODS}, got {self.retrieval_method!r}")
        check_nested("features", resolve_conf, self.features)
        if finish.features is not None:
            check_nested("finish.features", resolve_conf, finish.features)


PRESETS: dict[str, dict[str, Any]] = {
    "pnp": {"refine": "pnp"},
    "pnp+icomma": {"refine": "pnp", "pnp": {"icomma_steps": 20}},
    # the finish re-estimates the pose at the query's own resolution, so the render rounds only guide its windows:
    # the finish from the matcher round against the 512 px render that `sgloc map` made, the tracking rounds only
    # where it is rejected (docs/benchmarks.md, Localization suite: the same score)
    "pnp+photos": {"refine": "pnp", "photos": 3, "max_side": 512, "finish": {"from_matcher_round": True}},
    # DISK + LightGlue against the renders and the photos (these through the source model as is: one triangulated
    # with them, as `sgloc convert triangulate` does by default): the more accurate finish, at several times the
    # time; DISK's guided finish and its rounds keep the settings they were measured with (ratio 0.9; three rounds,
    # the last one's pose)
    "pnp+photos-disk": {"refine": "pnp", "photos": 3, "features": "disk+lightglue",
                        "candidates": {"accept_inliers": 50}, "pnp": {"iterations": 3, "pool_rounds": 1},
                        "finish": {"features": None, "guided_ratio": 0.9, "guided_photo_ratio": None}},
    "icomma": {"refine": "icomma"},
    "none": {"refine": "none"},
    "coarse": {"refine": "none", "filter": {"enabled": False}},  # retrieval's top-1 pose, no rendering at all
    # `sgloc track`'s global localizations and tracking rounds (its TrackConf sets the rest): a tracked frame's
    # render is at the tracker's lower resolution, where the forward-backward test needs the wider bound
    "track": {"refine": "pnp", "pnp": {"track_consistency_px": 1.0}},
}
DEFAULT_PRESET = "pnp"
PHOTOS_PRESET = "pnp+photos"  # the mode to use where the map has its photos: `sgloc map` prepares for it too


def make_conf(conf: LocalizerConf | str | dict[str, Any] | None = None, **overrides: Any) -> LocalizerConf:
    """A LocalizerConf from None (the ``pnp`` preset), a preset name, a dict of fields (``"preset"`` picks the
    base, default ``pnp``; a section's dict, e.g. ``"pnp": {"iterations": 3}``, overrides its fields only) or a
    LocalizerConf, plus keyword overrides (None ignored; ``photos`` is the finish's photo count). The flat names
    of the sections' fields (``min_psnr``, ``pnp_iterations``, ...) are accepted with a warning.

    Raises:
        InputError: unknown preset or field, a wrong type, or values that cannot work.
    """
    return build_conf(LocalizerConf, conf, overrides, what="localizer", presets=PRESETS, default=DEFAULT_PRESET)
