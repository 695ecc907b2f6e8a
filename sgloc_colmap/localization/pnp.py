"""``pnp`` refinement: render RGB + depth at the pose, match query <-> render, lift the render's keypoints with the
rendered depth, PnP + LO-RANSAC with pycolmap, and again from the new pose.

The render is made in the query's own (working-resolution, pinhole) camera, so the query's keypoints and the
lifted points are 2D-3D matches for that camera. The lifted points are exact world points of the map whatever the
pose error, since they are lifted with the pose the render was made at; a closer pose only brings better matches
(less viewpoint change), hence the iterations.

- The first round matches with the feature matcher (``conf.feature_conf``, DISK+LightGlue by default), then moves the
  matched query keypoints to sub-pixel positions by Lucas-Kanade (:func:`subpixel`).
- Later rounds start from a pose that is already close, where the render and the query differ by a few pixels:
  they track corners of the render into the query by pyramidal Lucas-Kanade, checked forwards and backwards
  (:func:`tracked_correspondences`), which costs milliseconds instead of a matcher call and gives sub-pixel, denser
  correspondences. Lucas-Kanade sees the render at the query's exposure (:func:`matched_exposure`).
Pixel convention: COLMAP (top-left pixel centre at (0.5, 0.5)).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap

from ..features import match_features
from ..io import matrix_from_rigid
from ..mapping import SplatMap
from .config import LocalizerConf
from .frame import Frame
from .geometry import lift, liftable, pose_change
from .rendering import render_numpy
from .views import ViewCache, render_view


@dataclass
class Correspondences:
    """2D-3D matches of one round: query keypoints [M, 2] (COLMAP px), world points [M, 3]; ``num_matches`` is
    the count before lifting, ``depth_scale`` the median rendered depth (scene units)."""

    points2D: np.ndarray
    points3D: np.ndarray
    num_matches: int
    depth_scale: float


@dataclass
class PnPResult:
    """The refined pose ``cam_from_world`` [4, 4] and the inliers of its last PnP (``inlier_mask`` [M] over that
    PnP's 2D-3D matches ``matches``: the last round's, or the pooled rounds'; ``last_round``: the rows of
    ``matches`` that the last round gave); ``match_inliers`` / ``num_matches`` are those of the matcher round,
    which rank candidates; rounds run; why it failed (``reason``; None on success); seconds per step."""

    cam_from_world: np.ndarray
    num_inliers: int = 0
    inlier_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    matches: Correspondences | None = None
    last_round: slice = field(default_factory=lambda: slice(None))
    match_inliers: int = 0
    num_matches: int = 0
    iterations: int = 0
    reason: str | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.reason is None


def tick(timings: dict[str, float], key: str, start: float) -> float:
    """Add the seconds since ``start`` to ``timings[key]`` (steps that run several times add up); return now."""
    now = time.perf_counter()
    timings[key] = timings.get(key, 0.0) + now - start
    return now


def gray(image: np.ndarray) -> np.ndarray:
    """[H, W, 3] RGB in [0, 1] -> [H, W] uint8 gray, the input of :func:`lucas_kanade`."""
    return cv2.cvtColor(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)


def lucas_kanade(source: np.ndarray, target: np.ndarray, points: np.ndarray, guess: np.ndarray,
                  levels: int) -> tuple[np.ndarray, np.ndarray]:
    """Track ``points`` [M, 2] of ``source`` into ``target`` (uint8 gray) from ``guess`` [M, 2]; COLMAP px in
    and out (the +0.5 offset cancels in OpenCV's pixel-centred convention). Returns (tracked [M, 2], ok [M])."""
    tracked, status, _ = cv2.calcOpticalFlowPyrLK(
        source, target, points.astype(np.float32).reshape(-1, 1, 2) - 0.5,
        guess.astype(np.float32).reshape(-1, 1, 2) - 0.5, winSize=(15, 15), maxLevel=levels,
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    return tracked.reshape(-1, 2).astype(np.float64) + 0.5, status.reshape(-1) == 1


def matched_exposure(source: np.ndarray, target: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``source`` (uint8 grey: the render) with the mean and the standard deviation of ``target`` (uint8 grey: the
    query) over ``mask`` [H, W] bool, the render's opaque pixels.

    The map renders the average exposure of its photos; the query has its own (auto-exposure, light), and
    Lucas-Kanade assumes the brightness constant between the two. The spread is matched rather than ``target ~ a
    source + b`` fitted by least squares: the images are not aligned to the pixel yet, and least squares then shrinks
    the gain (errors in both variables).
    """
    if not mask.any():
        return source
    s, t = source[mask].astype(np.float64), target[mask].astype(np.float64)
    gain = t.std() / max(s.std(), 1e-6)
    return np.clip(np.round(gain * source + (t.mean() - gain * s.mean())), 0, 255).astype(np.uint8)


def subpixel(render: np.ndarray, query: np.ndarray, render_points: np.ndarray, query_points: np.ndarray,
             max_shift: float) -> np.ndarray:
    """Query keypoints [M, 2] of matches, moved to where Lucas-Kanade tracks the render's keypoints.

    Detectors place keypoints on the pixel grid, so once the render is close to the query both images yield the
    same grid positions and PnP stops improving within half a pixel. Tracking each render keypoint's patch into
    the query (starting from its matched keypoint) gives sub-pixel positions; a track that fails or moves farther
    than ``max_shift`` pixels from the matched keypoint keeps the keypoint. The render first takes the query's
    exposure (:func:`matched_exposure`, over its non-black pixels: the renders' background is black).
    """
    source, target = gray(render), gray(query)
    source = matched_exposure(source, target, source > 0)
    tracked, ok = lucas_kanade(source, target, render_points, query_points, levels=1)
    ok &= np.linalg.norm(tracked - query_points, axis=1) <= max_shift
    return np.where(ok[:, None], tracked, query_points)


def _lifted(render: dict[str, np.ndarray], render_points: np.ndarray, query_points: np.ndarray,
            frame: Frame, cam_from_world: np.ndarray, conf: LocalizerConf, num_matches: int) -> Correspondences:
    """Correspondences of the matches whose render point has a trustworthy depth."""
    ok = liftable(render_points, render["depth"], render["alpha"], conf.render.min_alpha, conf.render.max_depth_jump)
    visible = render["depth"][render["alpha"] > 0.5]
    return Correspondences(
        points2D=query_points[ok],
        points3D=lift(render_points[ok], render["depth"], frame.K, cam_from_world),
        num_matches=num_matches,
        depth_scale=float(np.median(visible)) if visible.size else 1.0,
    )


def correspondences(splat_map: SplatMap, frame: Frame, cam_from_world: np.ndarray, conf: LocalizerConf,
                    timings: dict[str, float], views: ViewCache | None = None) -> Correspondences:
    """Match the query with the map's render at ``cam_from_world`` [4, 4] (from ``views``, else rendered here) and
    take the world points of the render's matched keypoints."""
    start = time.perf_counter()
    view = (render_view(splat_map, cam_from_world, frame.camera, conf) if views is None
            else views.get(cam_from_world, frame.camera))
    start = tick(timings, "render", start)  # with the render's extraction
    features = conf.feature_conf
    query_features = frame.features(features)
    start = tick(timings, "extract", start)
    matches, _ = match_features(query_features, view.features, features)
    start = tick(timings, "match", start)
    num_matches = len(matches)
    matches = matches[np.isfinite(view.points3D[matches[:, 1], 0])]  # lifted where the depth is trustworthy
    render_points = view.features.keypoints[matches[:, 1]].astype(np.float64)
    query_points = query_features.keypoints[matches[:, 0]].astype(np.float64)
    if conf.pnp.subpixel_px > 0 and len(matches):
        query_points = subpixel(view.rgb, frame.image, render_points, query_points, conf.pnp.subpixel_px)
        tick(timings, "subpixel", start)
    return Correspondences(query_points, view.points3D[matches[:, 1]], num_matches, view.depth_scale)


def tracked_correspondences(splat_map: SplatMap, frame: Frame, cam_from_world: np.ndarray, conf: LocalizerConf,
                            timings: dict[str, float]) -> Correspondences:
    """Render at ``cam_from_world`` [4, 4] (close to the query's pose), track the render's corners into the query
    by pyramidal Lucas-Kanade and keep the tracks that come back within ``conf.pnp.track_consistency_px``; the
    render first takes the query's exposure (:func:`matched_exposure`)."""
    start = time.perf_counter()
    render = render_numpy(splat_map, cam_from_world, frame.camera, conf.execution.backend, conf.render.near_fraction)
    start = tick(timings, "render", start)
    source, target = gray(render["rgb"]), gray(frame.image)
    mask = (render["alpha"] >= conf.render.min_alpha).astype(np.uint8)
    source = matched_exposure(source, target, mask > 0)
    corners = cv2.goodFeaturesToTrack(source, maxCorners=conf.pnp.track_points, qualityLevel=0.01, minDistance=4,
                                      mask=mask)
    if corners is None:
        tick(timings, "track", start)
        return Correspondences(np.zeros((0, 2)), np.zeros((0, 3)), 0, 1.0)
    points = corners.reshape(-1, 2).astype(np.float64) + 0.5
    tracked, ok = lucas_kanade(source, target, points, points, levels=3)
    back, ok_back = lucas_kanade(target, source, tracked, points, levels=1)
    ok &= ok_back & (np.linalg.norm(back - points, axis=1) <= conf.pnp.track_consistency_px)
    tick(timings, "track", start)
    return _lifted(render, points[ok], tracked[ok], frame, cam_from_world, conf, int(len(points)))


def estimate_pose(points2D: np.ndarray, points3D: np.ndarray, camera: pycolmap.Camera,
                  max_error: float, random_seed: int = 0) -> dict | None:
    """pycolmap LO-RANSAC PnP + refinement (``max_error`` in pixels); None when it finds no pose. The fixed
    ``random_seed`` makes results and tests reproducible (-1: COLMAP's random seed)."""
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error
    options.ransac.random_seed = random_seed
    # COLMAP's default gradient tolerance (1.0) stops the refinement far from the optimum when the residuals are
    # sub-pixel, as they are against renders of the map
    refinement = pycolmap.AbsolutePoseRefinementOptions(gradient_tolerance=1e-10, max_num_iterations=100)
    return pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, options, refinement)


def refine_pose_weighted(cam_from_world: np.ndarray, points2D: np.ndarray, points3D: np.ndarray,
                         sigma: np.ndarray, camera: pycolmap.Camera, loss_scale: float = 1.0,
                         max_iterations: int = 50) -> np.ndarray:
    """``cam_from_world`` [4, 4] refined on 2D-3D matches (``points2D`` [M, 2] in pixels of ``camera``, any model;
    ``points3D`` [M, 3]) whose reprojection errors count divided by ``sigma`` [M] (each match's noise, pixels; all
    1: the cost of pycolmap's refinement in :func:`estimate_pose`, which ceres's default function tolerance stops
    short of its minimum). Gauss-Newton on COLMAP's loss, Cauchy at ``loss_scale`` (in units of the divided errors),
    iteratively reweighted, on the reprojection errors in pixels; the pose moves by increments in its camera frame,
    and the camera model's own derivative (its distortion) is taken by finite differences in its normalised plane.
    Returns the refined [4, 4]."""
    points2D = np.asarray(points2D, np.float64).reshape(-1, 2)
    inverse_sigma = 1.0 / np.asarray(sigma, np.float64)
    rot, t = cam_from_world[:3, :3].copy(), cam_from_world[:3, 3].copy()
    delta = 1e-6  # of the normalised plane: about a thousandth of a pixel
    for _ in range(max_iterations):
        cam = points3D @ rot.T + t
        front = cam[:, 2] > 1e-9  # a point behind the camera counts for nothing
        inverse_z = np.where(front, 1.0 / np.where(front, cam[:, 2], 1.0), 0.0)
        x, y = cam[:, 0] * inverse_z, cam[:, 1] * inverse_z
        plane = np.stack([x, y, np.ones_like(x)], axis=1)
        pixels = camera.img_from_cam(plane)
        d_x = (camera.img_from_cam(plane + [delta, 0, 0]) - pixels) / delta  # d(pixel) / dx [M, 2]
        d_y = (camera.img_from_cam(plane + [0, delta, 0]) - pixels) / delta
        error = (pixels - points2D) * inverse_sigma[:, None]
        weight = front / (1.0 + (error ** 2).sum(axis=1) / loss_scale ** 2)
        # d(x, y) / d(w, v) for cam -> exp(w) cam + v, then through the camera model to pixels
        zero = np.zeros_like(x)
        plane_x = np.stack([-x * y, 1 + x * x, -y, inverse_z, zero, -x * inverse_z], axis=1)
        plane_y = np.stack([-1 - y * y, x * y, x, zero, inverse_z, -y * inverse_z], axis=1)
        jacobian_u = (d_x[:, :1] * plane_x + d_y[:, :1] * plane_y) * inverse_sigma[:, None]
        jacobian_v = (d_x[:, 1:] * plane_x + d_y[:, 1:] * plane_y) * inverse_sigma[:, None]
        hessian = (jacobian_u * weight[:, None]).T @ jacobian_u + (jacobian_v * weight[:, None]).T @ jacobian_v
        gradient = jacobian_u.T @ (weight * error[:, 0]) + jacobian_v.T @ (weight * error[:, 1])
        try:
            step = -np.linalg.solve(hessian, gradient)
        except np.linalg.LinAlgError:  # too few points in front of the camera to fix the pose
            break
        if not np.isfinite(step).all():
            break
        turn = cv2.Rodrigues(step[:3])[0]
        rot, t = turn @ rot, turn @ t + step[3:]
        # converged: under a nanoradian and a billionth of the points' depth
        if max(np.abs(step[:3]).max(), np.abs(step[3:]).max() / max(float(np.median(cam[front, 2])), 1e-12)) < 1e-9:
            break
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def refine_pnp(splat_map: SplatMap, frame: Frame, cam_from_world: np.ndarray, conf: LocalizerConf,
               views: ViewCache | None = None) -> PnPResult:
    """Up to ``conf.pnp.iterations`` render -> match (or track) -> PnP rounds from ``cam_from_world`` [4, 4]
    (``views``: where the first round's render is kept, :mod:`.views`; None: rendered here).

    Matcher rounds repeat from each new pose until one finds ``conf.min_inliers`` inliers (a pose from too few
    inliers may still be closer: its render matches better), for at most ``conf.pnp.max_match_rounds`` rounds and
    only while a round finds at least half of them; the refinement fails when none succeeds. Then tracking rounds
    follow; one that finds fewer than ``conf.min_inliers``, or no pose, ends the iterations and keeps the previous
    pose; one that moves the pose by less than ``conf.pnp.converged`` (radians + translation relative to the scene
    depth) is the last. With ``conf.pnp.pool_rounds`` > 1 the pose returned is the PnP of the last that many
    refining rounds' 2D-3D matches together, the first refining round left out (its render is made at the matcher
    round's pose, still far off): each round's render errs at the sub-pixel level in its own way, so from round to
    round the pose wanders about the one the map supports instead of settling, and the pooled PnP averages the last
    rounds' errors where the last round alone keeps its own.
    """
    result = PnPResult(np.asarray(cam_from_world, dtype=np.float64), reason="no round ran")
    pose = result.cam_from_world
    refining: list[Correspondences] = []  # the 2D-3D matches of the refining rounds that gave a pose
    for iteration in range(1, conf.pnp.iterations + 1):
        matched = result.success  # a matcher round has succeeded: this round refines
        if matched:
            corr = tracked_correspondences(splat_map, frame, pose, conf, result.timings)
        else:
            corr = correspondences(splat_map, frame, pose, conf, result.timings, views if iteration == 1 else None)
        start = time.perf_counter()
        ret = None
        if len(corr.points2D) >= 4:
            ret = estimate_pose(corr.points2D, corr.points3D, frame.camera, conf.pnp.max_error)
        tick(result.timings, "pnp", start)
        num_inliers = 0 if ret is None else int(ret["num_inliers"])
        if matched and num_inliers < conf.min_inliers:
            break
        if matched:
            refining.append(corr)
        else:
            if ret is None or num_inliers < max(result.match_inliers, 4):
                if iteration == 1:
                    result.reason = f"{len(corr.points2D)} liftable matches of {corr.num_matches}, no PnP pose"
                break
            result.match_inliers, result.num_matches = num_inliers, corr.num_matches
            result.reason = (None if num_inliers >= conf.min_inliers
                             else f"{num_inliers} PnP inliers (need {conf.min_inliers})")
            if result.reason and (iteration >= conf.pnp.max_match_rounds or num_inliers < conf.min_inliers // 2):
                break  # hopeless, or out of matcher rounds
        new = matrix_from_rigid(ret["cam_from_world"])
        change = pose_change(pose, new, corr.depth_scale)
        result.cam_from_world, result.num_inliers, result.iterations = new, num_inliers, iteration
        result.inlier_mask, result.matches = np.asarray(ret["inlier_mask"], dtype=bool), corr
        pose = new
        if result.success and change < conf.pnp.converged:
            break
    pooled = refining[1:][-conf.pnp.pool_rounds:]
    if len(pooled) >= 2:
        _pool(result, pooled, frame, conf)
    return result


def _pool(result: PnPResult, rounds: list[Correspondences], frame: Frame, conf: LocalizerConf) -> None:
    """``result``'s pose, inliers and mask from the PnP of ``rounds``' 2D-3D matches together (kept as they
    are when that PnP finds no pose with ``conf.min_inliers`` inliers)."""
    start = time.perf_counter()
    pooled = Correspondences(np.concatenate([c.points2D for c in rounds]), np.concatenate([c.points3D for c in rounds]),
                             sum(c.num_matches for c in rounds), rounds[-1].depth_scale)
    ret = estimate_pose(pooled.points2D, pooled.points3D, frame.camera, conf.pnp.max_error)
    tick(result.timings, "pnp", start)
    if ret is not None and ret["num_inliers"] >= conf.min_inliers:
        result.cam_from_world, result.num_inliers = matrix_from_rigid(ret["cam_from_world"]), int(ret["num_inliers"])
        result.inlier_mask, result.matches = np.asarray(ret["inlier_mask"], dtype=bool), pooled
        result.last_round = slice(len(pooled.points2D) - len(rounds[-1].points2D), None)
