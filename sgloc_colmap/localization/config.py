"""Localizer configuration: one typed dataclass, named presets (``PRESETS``) and their resolution.

Candidate filter: each coarse candidate is rendered at ``filter_max_side`` and compared with the
query by PSNR (dB, over all pixels, the query and the render in [0, 1]). SGLoc's threshold is in the units of its
own renders, so the default here is relative: a candidate is kept when its PSNR is at least ``min_psnr`` *and*
within ``psnr_margin`` dB of the best candidate's. The best candidate is always kept, so the filter never drops all
of them; and when no kept candidate can be refined, the dropped ones are refined next (``refine_dropped``): on maps
that render unlike the photos (7-Scenes: 9-13 dB for right and wrong poses alike) the absolute threshold can drop
the one right candidate.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..conf import build_conf, check_nested
from ..errors import InputError
from ..features.conf import resolve_conf
from ..retrieval.retriever import METHODS as RETRIEVAL_METHODS

REFINE_MODES = ("pnp", "icomma", "none")
PHOTO_MATCHING = ("matcher", "guided")
PHOTO_QUERY_FEATURES = ("full", "working")


@dataclass
class IcommaConf:
    """Gradient descent on an se(3) increment of the pose (iComMa), see :mod:`.icomma`."""

    levels: tuple[float, ...] = (0.25, 0.5)  # coarse-to-fine, fractions of the working resolution
    steps: tuple[int, ...] = (60, 30)  # at most this many Adam steps per level
    lr_rotation: float = 1e-2  # radians per step (Adam's step size), decaying to a tenth over a level
    lr_translation: float = 1e-2  # times the median rendered depth (scene units) per step, same decay
    lambda_match: float = 0.5  # loss = lambda * L_match + (1 - lambda) * L_pixel
    match_every: int = 15  # re-match query <-> render every this many steps (a "matching round")
    match_robust_px: float = 4.0  # Cauchy scale of the keypoint residuals, pixels of the working resolution
    match_converged_px: float = 1.0  # matching is switched off once the median residual is below this
    track_max_px: float = 5.0  # a round tracks (Lucas-Kanade) instead of matching when the pose is this close
    min_matches: int = 8  # fewer matches: the round uses L_pixel only
    min_improvement: float = 1e-3  # early stop: the loss improved by less than this fraction ...
    patience: int = 5  # ... for this many consecutive steps


@dataclass
class LocalizerConf:
    """Everything the :class:`.Localizer` does; pixels are of the working resolution unless said otherwise."""

    refine: str = "pnp"  # "pnp" | "icomma" | "none" (coarse pose of the best filtered candidate)
    topk: int = 10  # coarse candidates (semantic retrieval, or the first k of a pairs file)
    retrieval_method: str = "semantic"  # SemanticRetriever method ("semantic" | "global")
    features: str | dict = "sift"  # sgloc_colmap.features preset or conf of the query <-> render matching
    match_max_side: int | None = None  # the matcher sees images downscaled to this (its conf's resize_max; None:
    # the working resolution); the tracking rounds and sub-pixel steps still run at the working resolution
    max_side: int | None = None  # working resolution (longer side); None: the map's training resolution (an
    # anti-aliased map: the matcher's resize_max)
    # Candidate filter (see the module docstring)
    filter: bool = True  # False: no rendering, candidates in retrieval order (the coarse-only ablation)
    filter_max_side: int = 128
    min_psnr: float = 10.0  # dB
    psnr_margin: float = 3.0  # dB below the best candidate
    refine_dropped: bool = True  # when no kept candidate refines, refine the dropped ones (best PSNR first)
    # Refinement budget and selection
    max_refine: int = 5  # refine at most this many kept candidates, best PSNR first (stops at an accepted one)
    accept_inliers: int = 20  # stop refining other candidates once one has this many inliers in its matcher round ...
    accept_psnr_gain: float = 0.0  # ... and its refined render beats its coarse render by at least this (dB)
    min_inliers: int = 12  # a PnP pose with fewer inliers is a failure
    # PnP refinement (see :mod:`.pnp`)
    pnp_iterations: int = 4  # render -> match (or track) -> lift -> PnP rounds, each from the new pose (one
    # matcher round, then tracking rounds: herzjesu's pose moves by 5e-4 to 1e-3 in its third round, still its
    # error's size; 4 and the last 2 pooled against 2, over four builds of the localization table's maps: `pnp`
    # herzjesu 0.98-1.08 -> 0.71-0.81 cm (hloc 0.93), RedKitchen 0.35-0.42 -> 0.35-0.40, castle below hloc's
    # 8.40 either way; two more renders a query, docs/benchmarks.md)
    pnp_pool_rounds: int = 2  # the pose from the last this many refining rounds' 2D-3D matches together, the
    # first one left out (1: the last round's alone), see pnp.refine_pnp
    pnp_max_error: float = 3.0  # RANSAC threshold, pixels of the working resolution
    max_match_rounds: int = 2  # matcher rounds allowed before one reaches min_inliers
    pnp_track: bool = True  # rounds after the first track render corners by Lucas-Kanade instead of matching
    track_points: int = 1000  # corners tracked per round
    track_consistency_px: float = 0.5  # forward-backward tracking error allowed (pixels)
    match_exposure: bool = True  # Lucas-Kanade (tracking rounds, sub-pixel step) sees the render at the query's
    # exposure: its grey levels given the query's mean and spread (pnp.matched_exposure)
    pnp_converged: float = 1e-4  # stop iterating when the pose moves less (radians + relative translation)
    near_fraction: float = 0.2  # every render leaves out the Gaussians nearer to the camera than this fraction of
    # the median depth of those in view: floaters in the free space between the mapping photos' paths, which no
    # training view saw up close, cover the render at a query's pose off those paths (castle_p19 `pnp` 12.40 ->
    # 2.86 cm on the localization table's map, RedKitchen and herzjesu unchanged; docs/benchmarks.md); 0: off
    min_alpha: float = 0.95  # lift only keypoints where the render is opaque ...
    max_depth_jump: float = 0.05  # ... and the depth varies by less than this fraction over the 3x3 pixels around
    subpixel_px: float = 1.5  # refine matched query keypoints to sub-pixel by Lucas-Kanade from the render, moving
    # them at most this far (pixels; 0: off), see pnp.subpixel
    pnp_icomma_steps: int = 0  # finish pnp with this many icomma steps at the finest icomma level (0: none)
    icomma: IcommaConf = field(default_factory=IcommaConf)
    # Finish with real photos (see :mod:`.photos`): the chosen refined pose re-estimated from the nearest mapping
    # photos through the 3D points of the map's COLMAP model; pixels of the feature extractor's resolution, except
    # photo_max_error (the query's own pixels)
    photos: int = 0  # photos nearest to the refined pose matched (0: no photo finish)
    photo_retrieved: int = 10  # and this many nearest to the coarse candidates' poses, taken in turn (hloc's
    # retrieval pairs: the photos near a slightly wrong pose still see the query's scene)
    photo_max_angle: float = 60.0  # degrees between the viewing directions of the pose and of a photo
    photo_features: str | dict | None = "sift-dense"  # feature preset or conf of the photos and the query in the
    # finish; its 3D points: the map's source poses triangulated with these features (MAP_DIR/cache/photo_reference,
    # made by ``sgloc map``), or the ``source_model`` given to the Localizer as is. None: ``features``, and the
    # source model as is (one triangulated with them, e.g. by ``sgloc convert triangulate``). sift-dense rather than
    # sift: 3x the points (with photo_guided_ratio 0.8: RedKitchen 0.41 -> 0.30 cm, herzjesu 0.82 -> 0.64,
    # castle 3.63 -> 4.92; docs/benchmarks.md)
    photo_association_px: float = 0.1  # a photo keypoint takes the 3D point observed this close to it (the
    # model triangulated with these features: the same positions; any other model: only where they coincide)
    photo_max_error: float = 12.0  # RANSAC threshold, pixels of the query as given (hloc's localize_sfm default:
    # a loose threshold leaves more inliers to the final refinement)
    photo_max_change: float = 0.05  # accept the new pose only this close to the render-based one (radians +
    # translation relative to the median depth of its points)
    photo_points_only: bool = False  # match only the photo keypoints that carry a 3D point (fewer for the matcher
    # to attend over; its context of the other keypoints is lost)
    photo_matching: str = "guided"  # "guided": the photos' 3D points projected with the refined pose, each taking
    # the most similar query keypoint near it (no network); "matcher": the feature matcher with each photo
    photo_guided_px: tuple[float, ...] = (24.0, 6.0)  # "guided": the window around each projected point (pixels
    # of the query as given), one pass per window, each from the pose of the pass before
    photo_guided_similarity: float | None = None  # "guided": least cosine similarity of the descriptors (None:
    # the extractor's, photos.GUIDED_SIMILARITY: RootSIFT's are higher than DISK's for the same pair)
    photo_guided_ratio: float = 0.8  # "guided": the best keypoint's descriptor distance at most this times the
    # second best's in the window (Lowe's ratio: repeated structure puts look-alikes side by side; 1: off)
    photo_query_features: str = "full"  # "full": extracted from the query as given; "working": the render rounds'
    # (working resolution) moved into its pixels, no second extraction: faster, less accurate on queries larger
    # than the working resolution
    # the refined pose's inlier 2D-3D matches against its last render round join the photos' in the finish's PnP:
    # where the photos' structure is thin (past the mapped path) the render's matches hold the pose, where it is
    # dense the photos' outnumber them (`pnp+photos`, two builds of the localization benchmark's maps: castle
    # 4.92 / 7.52 -> 2.88 / 3.20 cm, RedKitchen 0.34 / 0.30 -> 0.30 / 0.31, herzjesu 0.64 / 0.64 -> 0.64 / 0.66).
    # Only the last round's: the pooled rounds track mostly the same corners, and both rounds' matches would
    # count each one twice against the photos' (RedKitchen 0.31 / 0.31, castle 2.51 / 2.94; docs/benchmarks.md)
    photo_pool_render: bool = True
    photo_fallbacks: int = 2  # when no candidate could be refined, try the photos of this many coarse ones ...
    photo_fallback_inliers: int = 50  # ... and accept a pose with this many inliers (no refined pose bounds it)
    photo_disk_cache: bool = True  # keep the photos' features in MAP_DIR/cache/photo_features/ across runs
    render_disk_cache: bool = True  # keep the coarse poses' renders (filter, first pnp round: render, features,
    # lifted keypoints) in MAP_DIR/cache/render_views/ across runs (``sgloc map`` makes those of its cameras)
    # Execution
    device: str = "cpu"
    backend: str | None = None  # renderer backend (None: sgloc_colmap.render's automatic choice)
    num_threads: int | str | None = "auto"  # torch, numba and OpenCV threads while localizing ("auto": the cores
    # that other processes leave free, measured before each query, so that a busy machine is not oversubscribed;
    # None: leave them as they are)

    @property
    def feature_conf(self) -> str | dict[str, Any]:
        """``features`` with ``match_max_side`` as the extractor's ``resize_max``."""
        if self.match_max_side is None:
            return self.features
        conf = {"preset": self.features} if isinstance(self.features, str) else dict(self.features)
        conf["extractor"] = {**conf.get("extractor", {}), "resize_max": self.match_max_side}
        return conf

    @property
    def finish_features(self) -> str | dict[str, Any]:
        """The feature conf of the photo finish: ``photo_features``, else ``features``."""
        return self.features if self.photo_features is None else self.photo_features

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if self.refine not in REFINE_MODES:
            raise InputError(f"refine must be one of {REFINE_MODES}, got {self.refine!r}")
        if self.topk < 1 or self.max_refine < 1 or self.pnp_iterations < 1 or self.pnp_pool_rounds < 1:
            raise InputError("topk, max_refine, pnp_iterations and pnp_pool_rounds must be >= 1")
        if self.photos < 0 or self.photo_retrieved < 0:
            raise InputError(f"photos and photo_retrieved must be >= 0, got {self.photos}, {self.photo_retrieved}")
        if not 0.0 <= self.near_fraction < 1.0:
            raise InputError(f"near_fraction must be in [0, 1), got {self.near_fraction}")
        if (self.max_side is not None and self.max_side < 16) or self.filter_max_side < 16:
            raise InputError("max_side and filter_max_side must be >= 16 pixels")
        if not 0.0 <= self.icomma.lambda_match <= 1.0:
            raise InputError(f"icomma.lambda_match must be in [0, 1], got {self.icomma.lambda_match}")
        if len(self.icomma.levels) != len(self.icomma.steps) or not self.icomma.levels:
            raise InputError("icomma.levels and icomma.steps must have the same (non-zero) length")
        if self.num_threads is not None and self.num_threads != "auto" and not (
                isinstance(self.num_threads, int) and self.num_threads >= 1):
            raise InputError(f"num_threads must be an int >= 1, 'auto' or None, got {self.num_threads!r}")
        if not 0.0 < self.photo_guided_ratio <= 1.0:
            raise InputError(f"photo_guided_ratio must be in (0, 1], got {self.photo_guided_ratio}")
        if not self.photo_guided_px or min(self.photo_guided_px) <= 0:
            raise InputError(f"photo_guided_px must be one or more windows > 0 px, got {self.photo_guided_px}")
        if self.photo_matching not in PHOTO_MATCHING or self.photo_query_features not in PHOTO_QUERY_FEATURES:
            raise InputError(f"photo_matching must be one of {PHOTO_MATCHING} and photo_query_features one of "
                             f"{PHOTO_QUERY_FEATURES}, got {self.photo_matching!r}, {self.photo_query_features!r}")
        if self.retrieval_method not in RETRIEVAL_METHODS:
            raise InputError(f"retrieval_method must be one of {RETRIEVAL_METHODS}, got {self.retrieval_method!r}")
        check_nested("features", resolve_conf, self.features)
        if self.photo_features is not None:
            check_nested("photo_features", resolve_conf, self.photo_features)
            if self.photo_query_features == "working" and resolve_conf(self.photo_features) != resolve_conf(
                    self.features):
                raise InputError("photo_query_features='working' reuses the render rounds' features: it needs "
                                 "photo_features to be None or the same conf as features")


PRESETS: dict[str, dict[str, Any]] = {
    "pnp": {"refine": "pnp"},
    "pnp+icomma": {"refine": "pnp", "pnp_icomma_steps": 20},
    "pnp+photos": {"refine": "pnp", "photos": 3},
    # DISK + LightGlue against the renders and the photos (these through the source model as is: one triangulated
    # with them, as `sgloc convert triangulate` does by default): the more accurate finish, at 5-10x the time; its
    # second tracking round puts 15 of RedKitchen's 20 queries closer (the same median); DISK's guided finish and
    # its rounds keep the settings they were measured with (ratio 0.9; three rounds, the last one's pose)
    "pnp+photos-disk": {"refine": "pnp", "photos": 3, "features": "disk+lightglue", "accept_inliers": 50,
                        "photo_features": None, "photo_guided_ratio": 0.9, "pnp_iterations": 3,
                        "pnp_pool_rounds": 1},
    "icomma": {"refine": "icomma"},
    "none": {"refine": "none"},
    "coarse": {"refine": "none", "filter": False},  # retrieval's top-1 pose, no rendering at all
}
DEFAULT_PRESET = "pnp"


def make_conf(conf: LocalizerConf | str | dict[str, Any] | None = None, **overrides: Any) -> LocalizerConf:
    """A LocalizerConf from None (the ``pnp`` preset), a preset name, a dict of fields (``"preset"`` picks the
    base, default ``pnp``; an ``"icomma"`` dict overrides IcommaConf fields) or a LocalizerConf, plus keyword
    overrides (None ignored).

    Raises:
        InputError: unknown preset or field, a wrong type, or values that cannot work.
    """
    return build_conf(LocalizerConf, conf, overrides, what="localizer", presets=PRESETS, default=DEFAULT_PRESET)
