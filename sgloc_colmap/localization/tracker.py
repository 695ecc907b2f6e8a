"""The :class:`Tracker`: the frames of a sequence in temporal order, each posed against the map.

The first frame, and the first one after the tracker is lost, goes through the global :class:`.Localizer`
(retrieval, filter, refinement: no prior). Every other frame starts from a motion prediction (the previous pose, or
constant velocity from the two before) and is refined against the map alone: render RGB + depth at the prediction,
track the render's corners into the frame by pyramidal Lucas-Kanade (:func:`.pnp.tracked_correspondences`), lift
them with the rendered depth, PnP-RANSAC, and again from the new pose. No retrieval, no PSNR filter, no matcher:
a few renders at the working resolution instead of the top-k refinement. Every pose comes from 2D-3D matches
against renders of the map, never from the previous frame's pose chained on, so the error does not grow along the
sequence; the previous pose only says where to render.

A tracked pose must pass :class:`TrackConf`'s checks: enough PnP inliers, and enough of the tracked corners among
them, a move from the prediction that the motion model allows, and a render at the pose no darker in PSNR than the
recent frames' by more than ``max_psnr_drop``. A frame that fails them is relocalized globally at once
(``relocalize_at_once``; else it is lost and the next frame relocalizes); a relocalization must pass the PSNR check
too. Each frame's record says how it was posed (``mode``: ``tracked`` / ``relocalized`` / ``lost``), why tracking
or relocalization failed, and seconds per step: ``render``, ``track``, ``pnp``, ``check``, ``relocalization``.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..conf import build_conf, doc_field
from ..errors import InputError
from ..io import matrix_from_rigid, rigid_from_matrix, rotation_angle, scaled_size
from ..submaps import camera_centre
from ..threads import limit_threads
from .config import LocalizerConf
from .frame import Frame
from .geometry import pose_change
from .localizer import Localizer
from .pnp import Correspondences, estimate_pose, gray, lucas_kanade, tick, tracked_correspondences
from .records import Localization, PoseCandidate

TRACKED, RELOCALIZED, LOST = "tracked", "relocalized", "lost"
MOTION_MODELS = ("velocity", "static")
STEPS = ("render", "track", "pnp", "check", "relocalization")  # the seconds every frame's timings hold


TRACK_PRESET = "track"  # the localizer preset of `sgloc track`


def localizer_conf(conf: LocalizerConf | str | dict[str, Any] | None) -> LocalizerConf | str | dict[str, Any]:
    """A Tracker's localizer conf: ``conf``, over the ``track`` preset where it names none (None, or a dict without
    ``"preset"``)."""
    if conf is None or (isinstance(conf, dict) and "preset" not in conf):
        return {"preset": TRACK_PRESET, **(conf or {})}
    return conf

@dataclass
class TrackConf:
    """How frames are tracked between global localizations; the corners tracked, the forward-backward test and the
    RANSAC threshold are the :class:`.LocalizerConf`'s (``pnp.track_points``, ``pnp.track_consistency_px``,
    ``pnp.max_error``)."""

    motion: str = doc_field("velocity", "velocity: the last move repeated (after two consecutive posed frames); "
                            "static: the previous pose. Hand-held video moves smoothly: the repeated move starts "
                            "the tracker nearer.")
    max_side: int | None = doc_field(256, "working resolution of the tracked frames (longer side, pixels; None: "
                                     "the localizer's max_side, which the global localizations keep): a tracking "
                                     "round's render costs about its pixels on a CPU.")
    flow: bool = doc_field(True, "start from the previous frame's inlier 2D-3D matches tracked into this frame by "
                           "Lucas-Kanade (frame to frame: the same camera and exposure) and their PnP, a prediction "
                           "the motion model cannot give (turns, shakes) at no render. Only the prediction: the "
                           "render rounds set the pose, so it stays anchored to the map.")
    rounds: int = doc_field(1, "render -> track -> PnP rounds per frame, each rendered at the last round's pose "
                            "(the first at the prediction).")
    pool_rounds: int = doc_field(2, "with more rounds: the pose from the PnP of the last this many rounds' 2D-3D "
                                 "matches together, the first round left out (1: the last round's alone), as "
                                 "pnp.refine_pnp pools its rounds.")
    converged: float = doc_field(1e-4, "stop the rounds once the pose moves by less (radians + translation "
                                 "relative to the scene depth).")
    min_inliers: int = doc_field(12, "a tracked pose with fewer PnP inliers is not accepted (a blurry map leaves "
                                 "few corners that track forwards and backwards, most of them inliers).")
    min_inlier_ratio: float = doc_field(0.3, "nor one with fewer than this fraction of the consistently "
                                        "tracked corners among its inliers (a frame of something else leaves a "
                                        "few chance tracks that no pose explains).")
    max_rotation: float = doc_field(15.0, "degrees: a pose turned further from its prediction is a jump, not a "
                                    "move.")
    max_translation: float = doc_field(0.3, "the same for the camera centre, as a fraction of the median rendered "
                                       "depth.")
    max_psnr_drop: float | None = doc_field(6.0, "dB: a pose whose render (at filter.max_side) scores this much "
                                            "below the median of the recent accepted frames' is lost, a "
                                            "relocalized one too (a map renders each scene at a PSNR of its own: "
                                            "the bound is relative to the sequence's); None: no photometric check.")
    psnr_every: int = doc_field(5, "check the PSNR of every this many tracked frames (each check renders at "
                                "filter.max_side: on a CPU, about what the tracking round's own render costs); "
                                "relocalized frames are always checked.")
    psnr_window: int = doc_field(30, "the recent accepted frames whose median PSNR is the check's reference.")
    psnr_min_frames: int = doc_field(5, "the photometric check runs once this many accepted frames are in its "
                                 "window.")
    relocalize_at_once: bool = doc_field(True, "a frame whose tracking fails goes to the global localizer at once "
                                         "(false: it is lost, and the next frame relocalizes).")

    def validate(self) -> None:
        """Raise InputError for values that cannot work."""
        if self.motion not in MOTION_MODELS:
            raise InputError(f"track motion must be one of {MOTION_MODELS}, got {self.motion!r}")
        if self.max_side is not None and self.max_side < 16:
            raise InputError(f"track max_side must be >= 16 pixels, got {self.max_side}")
        if self.rounds < 1 or self.pool_rounds < 1 or self.min_inliers < 4:
            raise InputError("track rounds and pool_rounds must be >= 1, min_inliers >= 4")
        if not 0.0 <= self.min_inlier_ratio <= 1.0:
            raise InputError(f"track min_inlier_ratio must be in [0, 1], got {self.min_inlier_ratio}")
        if self.max_rotation <= 0 or self.max_translation <= 0:
            raise InputError("track max_rotation and max_translation must be > 0")
        if self.psnr_every < 1 or self.psnr_window < 1 or self.psnr_min_frames < 1:
            raise InputError("track psnr_every, psnr_window and psnr_min_frames must be >= 1")


def make_track_conf(conf: TrackConf | dict[str, Any] | None = None, **overrides: Any) -> TrackConf:
    """A TrackConf from None (the defaults), a dict of fields or a TrackConf, plus keyword overrides.

    Raises:
        InputError: an unknown field, a wrong type, or values that cannot work.
    """
    return build_conf(TrackConf, conf, overrides, what="track")


@dataclass
class TrackedLocalization(Localization):
    """A :class:`.Localization` of one frame of a sequence, with how it was posed and its tracking attempt."""

    mode: str = LOST  # "tracked" | "relocalized" (by the global localizer) | "lost" (no pose accepted)
    tracking: dict[str, Any] | None = None  # the tracking attempt (None: the frame went to the global localizer
    # directly): "prediction" [4, 4], "rounds", "inliers", "tracked" (corners), "rotation" (deg), "translation"
    # (fraction of the depth) from the prediction, "psnr", "reason" (None: accepted)


def _project(points3D: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels [N, 2] (COLMAP px) of world points [N, 3] and whether each is in front of the camera [N]."""
    cam = points3D @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    in_front = cam[:, 2] > 1e-9
    uv = cam[:, :2] / np.where(in_front, cam[:, 2], 1.0)[:, None] * np.diag(K)[:2] + K[:2, 2]
    return uv, in_front


def _median_depth(points3D: np.ndarray, cam_from_world: np.ndarray) -> float:
    depth = points3D @ cam_from_world[2, :3] + cam_from_world[2, 3]
    return float(np.median(np.abs(depth))) if len(depth) else 1.0


class Tracker:
    """Poses the frames of a sequence against one map directory, in order (see the module docstring).

    Args:
        map_dir: a map directory written by ``sgloc map`` (submaps and retrieval for the global localizations).
        conf: the Localizer's conf (preset name, dict of fields, LocalizerConf; None: ``pnp``): the global
            localizations and the working resolution of the tracked frames.
        track: the tracking's :class:`TrackConf` (or a dict of its fields; None: the defaults).
        source_model, source_images: as :class:`.Localizer`'s (the photo finish of the global localizations).
    Raises:
        InputError: not a (complete) map directory, or an invalid conf.
    """

    def __init__(self, map_dir: str | Path, conf: LocalizerConf | str | dict[str, Any] | None = None,
                 track: TrackConf | dict[str, Any] | None = None, source_model: str | Path | None = None,
                 source_images: str | Path | None = None):
        self.track_conf = make_track_conf(track)
        self.localizer = Localizer(map_dir, localizer_conf(conf), source_model, source_images)
        self.localizer.warm_up()
        self.conf = self.localizer.conf
        self.map = self.localizer.map
        self._psnrs: collections.deque[float] = collections.deque(maxlen=self.track_conf.psnr_window)
        self._poses: list[np.ndarray] = []  # the last (at most two) poses of consecutive accepted frames
        # the last accepted frame's grey pixels (working resolution) and 2D-3D matches, for the flow
        self._anchor: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._depth = 1.0  # the scene's median depth at the last accepted frame
        self._unchecked = 0  # tracked frames since the last photometric check

    @property
    def working_side(self) -> int | None:
        """The longer side of the tracked frames (pixels)."""
        return self.track_conf.max_side or self.localizer.max_side

    def reset(self) -> None:
        """Forget the sequence: the next frame is localized globally, and the photometric check starts afresh."""
        self._poses.clear()
        self._psnrs.clear()
        self._anchor = None

    @property
    def lost(self) -> bool:
        """Whether the next frame goes to the global localizer (no previous pose to start from)."""
        return not self._poses

    def predict(self) -> np.ndarray | None:
        """The next frame's predicted cam_from_world [4, 4] (None when lost)."""
        if not self._poses:
            return None
        if self.track_conf.motion == "velocity" and len(self._poses) == 2:
            before, last = self._poses
            return (last @ np.linalg.inv(before)) @ last  # the last move, again
        return self._poses[-1]

    def track(self, image: np.ndarray, camera: pycolmap.Camera) -> TrackedLocalization:
        """Pose the next frame of the sequence.

        Args:
            image: HxWx3 float32 in [0, 1] (uint8 accepted), of the camera's size; camera: its intrinsics.
        Returns:
            The frame's :class:`TrackedLocalization` (``success``: a pose was accepted; ``mode`` says how).
        Raises:
            InputError: the image does not fit its camera, the camera cannot be undistorted, or (globally) the map
                has no submaps for retrieval.
        """
        start = time.perf_counter()
        if np.asarray(image).dtype == np.uint8:
            image = np.asarray(image, dtype=np.float32) / 255.0
        timings = dict.fromkeys(STEPS, 0.0)
        prediction, attempt = self.predict(), None
        if prediction is not None:
            free = self.localizer.free_cores
            threads = free() if free is not None else self.conf.execution.num_threads
            with limit_threads(threads, threads):
                frame = Frame.from_query(image, camera, self.working_side)
                attempt = self._refine(frame, prediction, timings)
            if attempt.reason is None:
                return self._tracked(attempt, timings, start, threads)
            self._poses.clear()
            self._anchor = None
            if not self.track_conf.relocalize_at_once:
                return self._lost(rigid_from_matrix(prediction), f"tracking failed: {attempt.reason}", attempt,
                                  timings, start, threads)
        return self._relocalize(image, camera, attempt, timings, start)

    # --- tracking ---------------------------------------------------------------------------------------------
    def _refine(self, frame: Frame, prediction: np.ndarray, timings: dict[str, float]) -> _Attempt:
        """The tracking rounds from ``prediction`` and the checks of their pose."""
        conf, track = self.conf, self.track_conf
        attempt = _Attempt(frame, prediction)
        if track.flow and self._anchor is not None:
            attempt.flow = self._flow(frame, prediction, timings)
        pose, rounds = prediction if attempt.flow is None else attempt.flow, []
        for _ in range(track.rounds):
            corr = tracked_correspondences(self.map, frame, pose, conf, timings)
            start = time.perf_counter()
            ret = estimate_pose(corr.points2D, corr.points3D, frame.camera, conf.pnp.max_error) \
                if len(corr.points2D) >= 4 else None
            tick(timings, "pnp", start)
            num_inliers = 0 if ret is None else int(ret["num_inliers"])
            if num_inliers < track.min_inliers or num_inliers < track.min_inlier_ratio * len(corr.points2D):
                if not rounds:
                    attempt.reason = (f"{num_inliers} PnP inliers of {len(corr.points2D)} tracked corners (need "
                                      f"{track.min_inliers} and {track.min_inlier_ratio:.0%})")
                    attempt.tracked = len(corr.points2D)
                    return attempt
                break  # the rounds so far stand
            new = matrix_from_rigid(ret["cam_from_world"])
            rounds.append(corr)
            attempt.set_pose(new, num_inliers, np.asarray(ret["inlier_mask"], dtype=bool), corr)
            converged = pose_change(pose, new, corr.depth_scale) < track.converged
            pose = new
            if converged:
                break
        pooled = rounds[1:][-track.pool_rounds:]
        if len(pooled) >= 2:
            self._pool(attempt, pooled, timings)
        self._check(attempt, timings)
        return attempt

    def _flow(self, frame: Frame, prediction: np.ndarray, timings: dict[str, float]) -> np.ndarray | None:
        """The pose of the previous frame's inlier 2D-3D matches tracked into ``frame`` (forwards and backwards
        within ``conf.pnp.track_consistency_px``), where PnP finds one with the inliers tracking needs and a move that
        the motion model allows; else None."""
        start = time.perf_counter()
        grey, (before, points2D, points3D) = gray(frame.image), self._anchor
        guess, in_front = _project(points3D, prediction, frame.K)  # where the motion model expects them
        guess = np.where(in_front[:, None], guess, points2D)
        tracked, ok = lucas_kanade(before, grey, points2D, guess, levels=3)
        back, ok_back = lucas_kanade(grey, before, tracked, points2D, levels=1)
        ok &= ok_back & (np.linalg.norm(back - points2D, axis=1) <= self.conf.pnp.track_consistency_px)
        tick(timings, "track", start)
        if ok.sum() < self.track_conf.min_inliers:
            return None
        start = time.perf_counter()
        ret = estimate_pose(tracked[ok], points3D[ok], frame.camera, self.conf.pnp.max_error)
        tick(timings, "pnp", start)
        if ret is None or ret["num_inliers"] < max(self.track_conf.min_inliers,
                                                   self.track_conf.min_inlier_ratio * ok.sum()):
            return None
        pose = matrix_from_rigid(ret["cam_from_world"])
        return None if self._jump(*self._move(pose, prediction, self._depth)) else pose

    @staticmethod
    def _move(pose: np.ndarray, prediction: np.ndarray, depth: float) -> tuple[float, float]:
        """The rotation (degrees) and the camera centre's distance (a fraction of ``depth``, the scene's) from
        ``prediction`` to ``pose``."""
        return (rotation_angle(pose, prediction),
                float(np.linalg.norm(camera_centre(pose) - camera_centre(prediction)) / depth))

    def _jump(self, rotation: float, translation: float) -> str | None:
        """Why a move of ``rotation`` degrees and ``translation`` (:meth:`_move`) is too far for the motion model,
        or None."""
        track = self.track_conf
        if rotation > track.max_rotation or translation > track.max_translation:
            return (f"a jump of {rotation:.1f} deg and {translation:.2f} x the scene depth from the prediction (max "
                    f"{track.max_rotation} deg, {track.max_translation})")
        return None

    def _pool(self, attempt: _Attempt, rounds: list[Correspondences], timings: dict[str, float]) -> None:
        """The attempt's pose from the PnP of ``rounds``' 2D-3D matches together (kept as it is when that PnP
        finds too few inliers)."""
        start = time.perf_counter()
        points2D = np.concatenate([c.points2D for c in rounds])
        points3D = np.concatenate([c.points3D for c in rounds])
        ret = estimate_pose(points2D, points3D, attempt.frame.camera, self.conf.pnp.max_error)
        tick(timings, "pnp", start)
        if ret is not None and ret["num_inliers"] >= self.track_conf.min_inliers:
            attempt.set_pose(matrix_from_rigid(ret["cam_from_world"]), int(ret["num_inliers"]),
                             np.asarray(ret["inlier_mask"], dtype=bool),
                             Correspondences(points2D, points3D, sum(c.num_matches for c in rounds),
                                             rounds[-1].depth_scale), pooled=True)

    def _check(self, attempt: _Attempt, timings: dict[str, float]) -> None:
        """The motion model's and the photometric check of the attempt's pose (``reason`` set where one fails)."""
        start = time.perf_counter()
        pose, prediction = attempt.pose, attempt.prediction
        attempt.rotation, attempt.translation = self._move(pose, prediction, attempt.depth_scale)
        attempt.reason = self._jump(attempt.rotation, attempt.translation)
        self._unchecked += 1
        if (attempt.reason is None and self.track_conf.max_psnr_drop is not None
                and self._unchecked >= self.track_conf.psnr_every):
            attempt.psnr = self.localizer.render_psnr(attempt.frame, pose)
            attempt.reason = self._photometric_problem(attempt.psnr)
            self._unchecked = 0
        tick(timings, "check", start)

    def _photometric_problem(self, psnr: float) -> str | None:
        """Why a pose whose render scores ``psnr`` (dB) fails the photometric check, or None."""
        track = self.track_conf
        if track.max_psnr_drop is None or len(self._psnrs) < track.psnr_min_frames:
            return None
        usual = float(np.median(self._psnrs))
        if psnr < usual - track.max_psnr_drop:
            return f"its render is {psnr:.1f} dB, the recent frames' {usual:.1f} dB (max drop {track.max_psnr_drop})"
        return None

    def _accept(self, frame: Frame, pose: np.ndarray, psnr: float | None,
                matches: tuple[np.ndarray, np.ndarray, float] | None) -> None:
        """Take ``pose`` as the frame's; ``matches``: its 2D-3D matches (working-frame pixels [M, 2], world points
        [M, 3]) and the scene's depth, those within ``conf.pnp.max_error`` of the pose the next frame's flow."""
        self._poses = [*self._poses[-1:], pose]
        if psnr is not None:
            self._psnrs.append(psnr)
        self._anchor = None
        if matches is not None:
            points2D, points3D, self._depth = matches
            uv, in_front = _project(points3D, pose, frame.K)
            ok = in_front & (np.linalg.norm(uv - points2D, axis=1) <= self.conf.pnp.max_error)
            if ok.sum() >= self.track_conf.min_inliers:
                self._anchor = (gray(frame.image), points2D[ok], points3D[ok])

    # --- the records ------------------------------------------------------------------------------------------
    def _tracked(self, attempt: _Attempt, timings: dict[str, float], start: float,
                 threads: int | str | None) -> TrackedLocalization:
        self._accept(attempt.frame, attempt.pose, attempt.psnr, (*attempt.last_round, attempt.depth_scale))
        candidate = attempt.candidate()
        timings["total"] = time.perf_counter() - start
        return TrackedLocalization(
            cam_from_world=candidate.refined, num_inliers=attempt.num_inliers, inlier_mask=attempt.inlier_mask,
            candidates=[candidate], chosen=0, timings=timings, success=True, reason=None,
            retrieval={"method": "tracking", "reason": None}, structure=None, threads=threads, mode=TRACKED,
            tracking=attempt.log())

    def _lost(self, pose: pycolmap.Rigid3d, reason: str, attempt: _Attempt | None, timings: dict[str, float],
              start: float, threads: int | str | None, out: Localization | None = None) -> TrackedLocalization:
        """The record of a frame with no accepted pose (``pose``: the prediction, or the localizer's)."""
        timings["total"] = time.perf_counter() - start
        if out is None:
            candidates = [] if attempt is None else [attempt.candidate()]
            return TrackedLocalization(
                cam_from_world=pose, num_inliers=0, inlier_mask=np.zeros(0, dtype=bool), candidates=candidates,
                chosen=0, timings=timings, success=False, reason=reason,
                retrieval={"method": "tracking", "reason": None}, structure=None, threads=threads, mode=LOST,
                tracking=None if attempt is None else attempt.log())
        return TrackedLocalization(
            cam_from_world=pose, num_inliers=0, inlier_mask=np.zeros(0, dtype=bool), candidates=out.candidates,
            chosen=out.chosen, timings={**out.timings, **timings}, success=False, reason=reason,
            retrieval=out.retrieval, structure=out.structure, threads=out.threads, mode=LOST,
            tracking=None if attempt is None else attempt.log())

    def _relocalize(self, image: np.ndarray, camera: pycolmap.Camera, attempt: _Attempt | None,
                    timings: dict[str, float], start: float) -> TrackedLocalization:
        """The global localizer's pose of the frame, where it refined one that passes the photometric check."""
        relocalization = time.perf_counter()
        out = self.localizer.localize(image, camera)
        timings["relocalization"] = time.perf_counter() - relocalization
        failed = "" if attempt is None else f"tracking failed: {attempt.reason}; "
        if not out.success:
            return self._lost(out.cam_from_world, f"{failed}relocalization failed: {out.reason}", attempt, timings,
                              start, out.threads, out)
        check = time.perf_counter()
        pose = matrix_from_rigid(out.cam_from_world)
        frame = Frame.from_query(image, camera, self.working_side)
        psnr = None if self.track_conf.max_psnr_drop is None else self.localizer.render_psnr(frame, pose)
        problem = None if psnr is None else self._photometric_problem(psnr)
        tick(timings, "check", check)
        if problem is not None:
            return self._lost(out.cam_from_world, f"{failed}relocalized pose rejected: {problem}", attempt, timings,
                              start, out.threads, out)
        matches = out.best.inlier_matches
        if matches is not None:  # from the localizer's working pixels to the tracked frames'
            located = scaled_size(*frame.full.size, self.localizer.max_side)
            matches = (matches[0] * (np.array(frame.size) / np.array(located)), matches[1])
        self._accept(frame, pose, psnr, None if matches is None else (*matches, _median_depth(matches[1], pose)))
        timings["total"] = time.perf_counter() - start
        return TrackedLocalization(
            cam_from_world=out.cam_from_world, num_inliers=out.num_inliers, inlier_mask=out.inlier_mask,
            candidates=out.candidates, chosen=out.chosen, timings={**out.timings, **timings}, success=True,
            reason=None if attempt is None else f"tracking failed: {attempt.reason}", retrieval=out.retrieval,
            structure=out.structure, threads=out.threads, mode=RELOCALIZED,
            tracking=None if attempt is None else attempt.log())


@dataclass
class _Attempt:
    """One frame's tracking attempt as its rounds go: the pose of the last accepted round (or the pooled one),
    its inliers, and the checks' figures."""

    frame: Frame
    prediction: np.ndarray
    flow: np.ndarray | None = None  # the flow's pose (None: none, or it failed)
    pose: np.ndarray | None = None
    last_round: tuple[np.ndarray, np.ndarray] = (np.zeros((0, 2)), np.zeros((0, 3)))  # its 2D-3D matches
    num_inliers: int = 0
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    tracked: int = 0  # consistently tracked corners of the last round
    depth_scale: float = 1.0
    rounds: int = 0
    rotation: float | None = None
    translation: float | None = None
    psnr: float | None = None
    reason: str | None = None

    def set_pose(self, pose: np.ndarray, num_inliers: int, inlier_mask: np.ndarray, corr: Correspondences,
                 pooled: bool = False) -> None:
        self.pose, self.num_inliers, self.inlier_mask = pose, num_inliers, inlier_mask
        self.depth_scale = corr.depth_scale
        if not pooled:
            self.tracked, self.last_round = len(corr.points2D), (corr.points2D, corr.points3D)
            self.rounds += 1

    def candidate(self) -> PoseCandidate:
        """The attempt as the record's one candidate: the prediction as its coarse pose, the tracked one refined
        (None where it failed)."""
        ok = self.reason is None
        return PoseCandidate(rigid_from_matrix(self.prediction), "prediction",
                             refined=rigid_from_matrix(self.pose) if ok else None, num_inliers=self.num_inliers,
                             inlier_mask=self.inlier_mask, match_inliers=self.num_inliers, num_matches=self.tracked,
                             iterations=self.rounds, refined_psnr=self.psnr, reason=self.reason)

    def log(self) -> dict[str, Any]:
        return {"prediction": self.prediction, "flow": self.flow is not None, "rounds": self.rounds,
                "inliers": self.num_inliers, "tracked": self.tracked, "rotation": self.rotation,
                "translation": self.translation, "psnr": self.psnr, "reason": self.reason}
