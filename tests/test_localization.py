"""The fine stage on a small textured splat map: PSNR filter, pnp and icomma refinement, the Localizer."""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch

from sgloc_colmap.errors import InputError
from sgloc_colmap.evaluate import pose_errors
from sgloc_colmap.io import matrix_from_rigid, rigid_from_matrix
from sgloc_colmap.localization import Frame, Localizer, LocalizerConf, keep_mask, make_conf, refine_icomma, refine_pnp
from sgloc_colmap.localization import localizer as localizer_module
from sgloc_colmap.localization import pnp as pnp_module
from sgloc_colmap.localization.geometry import apply_increment, lift, project
from sgloc_colmap.localization.pnp import estimate_pose, matched_exposure
from sgloc_colmap.localization.rendering import render_numpy
from sgloc_colmap.mapping import SplatMap
from sgloc_colmap.threads import limit_threads

from .scenes.room import FOCAL, HEIGHT, WIDTH, camera, points_model, query, view_pose


def perturb(cam_from_world: np.ndarray, translation: float, degrees: float, seed: int = 0) -> np.ndarray:
    """The pose moved by ``translation`` (scene units) and turned by ``degrees`` about random axes."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    xi = torch.tensor(np.concatenate([direction * translation, axis * math.radians(degrees)]))
    return apply_increment(xi, torch.tensor(cam_from_world)).numpy()


@pytest.fixture(autouse=True)
def one_thread():
    """Localizer.localize runs on one thread (its default conf); the building blocks called directly do too."""
    with limit_threads(1, 1):
        yield


@pytest.fixture(scope="module")
def splat_map(room_map) -> SplatMap:
    return SplatMap.load(room_map)



def errors(estimate: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    return pose_errors(rigid_from_matrix(estimate), rigid_from_matrix(gt))


def test_lift_and_project_are_inverse(splat_map):
    pose = view_pose(2)
    cam = camera()
    render = render_numpy(splat_map, pose, cam)
    rng = np.random.default_rng(0)
    points2D = rng.uniform([20, 20], [WIDTH - 20, HEIGHT - 20], size=(50, 2))
    K = np.array(cam.calibration_matrix())
    world = lift(points2D, render["depth"], K, pose)
    uv, z = project(torch.tensor(world), torch.tensor(pose), torch.tensor(K))
    assert np.allclose(uv.numpy(), points2D, atol=1e-6)
    assert (z.numpy() > 0).all()
    # the lifted points lie on the room's planes (back wall z = 3, left wall x = -2, floor y = 1.5)
    on_plane = np.min(np.abs(np.stack([world[:, 2] - 3.0, world[:, 0] + 2.0, world[:, 1] - 1.5])), axis=0)
    assert np.median(on_plane) < 0.02


def test_psnr_filter_never_drops_all():
    assert keep_mask(np.array([3.0, 4.0, 2.0]), min_psnr=20.0, margin=1.0).tolist() == [False, True, False]
    assert keep_mask(np.array([25.0, 24.0, 18.0]), min_psnr=10.0, margin=3.0).tolist() == [True, True, False]
    assert keep_mask(np.array([]), 10.0, 3.0).tolist() == []


def test_pnp_recovers_a_perturbed_pose(splat_map):
    image, gt = query(splat_map, 2.5)
    start = perturb(gt, 0.08, 4.0, seed=1)
    t0, r0 = errors(start, gt)
    frame = Frame(image, camera())
    result = refine_pnp(splat_map, frame, start, make_conf())
    t1, r1 = errors(result.cam_from_world, gt)
    assert result.success, result.reason
    assert result.num_inliers >= 50 and result.inlier_mask.sum() == result.num_inliers
    assert t1 < 0.01 and r1 < 0.3, (t0, r0, t1, r1)


def test_pnp_pools_the_last_refining_rounds(splat_map, monkeypatch):
    """The pose is the PnP of the last ``pnp_pool_rounds`` tracking rounds' 2D-3D matches together, the first
    tracking round (rendered at the matcher round's pose) left out; with 1, or with only one round after the first,
    that of the last round alone."""
    image, gt = query(splat_map, 2.5)
    start = perturb(gt, 0.08, 4.0, seed=1)
    frame = Frame(image, camera())
    rounds = []
    real = pnp_module.tracked_correspondences

    def recorded(*args, **kwargs):
        rounds.append(real(*args, **kwargs))
        return rounds[-1]

    monkeypatch.setattr(pnp_module, "tracked_correspondences", recorded)
    for iterations, pool, num_used in ((5, 3, 3), (4, 2, 2), (4, 1, 1), (3, 2, 1)):
        rounds.clear()
        conf = make_conf(pnp={"iterations": iterations, "pool_rounds": pool, "converged": 0.0})  # every round runs
        result = refine_pnp(splat_map, frame, start, conf)
        assert result.success and result.iterations == iterations and len(rounds) == iterations - 1, result.reason
        used = rounds[-num_used:]
        expected = estimate_pose(np.concatenate([c.points2D for c in used]),
                                 np.concatenate([c.points3D for c in used]), frame.camera, conf.pnp.max_error)
        assert np.allclose(result.cam_from_world, matrix_from_rigid(expected["cam_from_world"]))
        assert result.num_inliers == expected["num_inliers"] == result.inlier_mask.sum()
        assert len(result.inlier_mask) == sum(len(c.points2D) for c in used)
        np.testing.assert_array_equal(result.matches.points2D, np.concatenate([c.points2D for c in used]))
        np.testing.assert_array_equal(result.matches.points2D[result.last_round], rounds[-1].points2D)
        t, r = errors(result.cam_from_world, gt)
        assert t < 0.01 and r < 0.3, (iterations, pool, t, r)


def test_matched_exposure_gives_the_render_the_querys_grey_levels():
    rng = np.random.default_rng(0)
    source = rng.integers(20, 200, size=(40, 60)).astype(np.uint8)
    target = np.clip(0.6 * source + 40 + rng.normal(0, 2, source.shape), 0, 255).astype(np.uint8)
    mask = np.zeros(source.shape, dtype=bool)
    mask[5:35, 10:50] = True
    out = matched_exposure(source, target, mask)
    assert out.dtype == np.uint8 and out.shape == source.shape
    assert abs(out[mask].mean() - target[mask].mean()) < 0.5
    assert abs(out[mask].std() - target[mask].std()) < 0.5
    assert np.abs(out.astype(float) - (0.6 * source + 40)).max() <= 3  # one affine map for every pixel
    assert matched_exposure(source, target, np.zeros_like(mask)) is source


def test_pnp_tracks_a_query_of_another_exposure(splat_map):
    image, gt = query(splat_map, 2.5)
    darker = np.clip(0.55 * image + 0.02, 0.0, 1.0).astype(np.float32)  # the query's camera exposed for less
    start = perturb(gt, 0.08, 4.0, seed=1)
    frame = Frame(darker, camera())
    matched = refine_pnp(splat_map, frame, start, make_conf())
    assert matched.success and matched.num_inliers >= 50, (matched.reason, matched.num_inliers)
    t_matched, r_matched = errors(matched.cam_from_world, gt)
    assert t_matched < 0.01 and r_matched < 0.3, (t_matched, r_matched)


def test_icomma_reduces_the_pose_error(splat_map):
    image, gt = query(splat_map, 1.5)
    start = perturb(gt, 0.06, 2.0, seed=2)
    t0, r0 = errors(start, gt)
    conf = make_conf("icomma", icomma={"levels": (0.5, 1.0), "steps": (40, 30)})
    result = refine_icomma(splat_map, Frame(image, camera()), start, conf)
    t1, r1 = errors(result.cam_from_world, gt)
    assert result.steps > 0 and result.matching_rounds > 0
    assert t1 < 0.5 * t0 and r1 < 0.5 * r0, (t0, r0, t1, r1)


def test_icomma_pixel_loss_alone_reduces_the_error(splat_map):
    image, gt = query(splat_map, 3.0)
    start = perturb(gt, 0.03, 1.0, seed=3)
    t0, r0 = errors(start, gt)
    conf = make_conf("icomma", icomma={"lambda_match": 0.0, "levels": (0.5, 1.0), "steps": (30, 20)})
    result = refine_icomma(splat_map, Frame(image, camera()), start, conf)
    t1, r1 = errors(result.cam_from_world, gt)
    assert result.matching_rounds == 0
    assert t1 + 0.01 * r1 < t0 + 0.01 * r0, (t0, r0, t1, r1)


def test_localizer_chooses_the_right_candidate(room_map, splat_map):
    localizer = Localizer(room_map)
    image, gt = query(splat_map, 3.5)
    far = view_pose(0)  # looks elsewhere: a wrong coarse candidate
    coarse = [rigid_from_matrix(far), rigid_from_matrix(perturb(gt, 0.1, 5.0, seed=4)),
              {"cam_from_world": rigid_from_matrix(perturb(gt, 0.15, 8.0, seed=5)), "score": 0.5, "source": "x"}]
    out = localizer.localize(image, camera(), coarse=coarse)
    assert out.success and out.reason is None
    assert out.chosen in (1, 2)
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert t < 0.01 and r < 0.3
    assert out.num_inliers == out.best.num_inliers >= localizer.conf.min_inliers
    assert out.inlier_mask.dtype == bool and out.inlier_mask.sum() == out.num_inliers
    assert set(out.timings) >= {"retrieval", "filter", "refine", "total"}
    assert all(c.psnr is not None for c in out.candidates)
    assert out.candidates[2].source == "x"


WARM_UP_SCRIPT = """
import json
import sys
from sgloc_colmap.io import rigid_from_matrix
from sgloc_colmap.localization import Localizer
from sgloc_colmap.mapping import SplatMap
from sgloc_colmap.render import backend_cpu
from tests.scenes.room import camera, query

kernels = [getattr(backend_cpu, name) for name in dir(backend_cpu) if hasattr(getattr(backend_cpu, name), "signatures")]
localizer = Localizer(sys.argv[1])
before = {k.__name__: len(k.signatures) for k in kernels}
localizer.warm_up()
warm = {k.__name__: len(k.signatures) for k in kernels}
image, gt = query(SplatMap.load(sys.argv[1]), 3.5)
localizer.localize(image, camera(), coarse=[rigid_from_matrix(gt)])
print(json.dumps([before, warm, {k.__name__: len(k.signatures) for k in kernels}]))
"""


def test_warm_up_loads_every_kernel_a_query_renders_with(room_map):
    """In a fresh process, warm_up loads the renderer's kernels (from numba's on-disk cache or by compiling them):
    the query after it loads no other."""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", WARM_UP_SCRIPT, str(room_map)], cwd=root, capture_output=True,
                         text=True, check=True, env={**os.environ, "PYTHONPATH": str(root)})
    before, warm, after = json.loads(out.stdout.strip().splitlines()[-1])
    assert not any(before.values())  # nothing loaded by opening the map
    assert warm["_project"] and warm["_forward"]
    assert after == warm


def test_localizer_undistorts_and_rescales_queries(room_map, splat_map):
    """A query at twice the map's resolution with a SIMPLE_RADIAL camera (zero distortion) localizes as well."""
    localizer = Localizer(room_map)
    big = pycolmap.Camera(model="SIMPLE_RADIAL", width=2 * WIDTH, height=2 * HEIGHT,
                          params=[2 * FOCAL, WIDTH, HEIGHT, 0.0])
    image, gt = query(splat_map, 4.2, camera(2 * WIDTH, 2 * HEIGHT))
    out = localizer.localize(image, big, coarse=[rigid_from_matrix(perturb(gt, 0.08, 4.0, seed=6))])
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert out.success and t < 0.01 and r < 0.3


def test_an_antialiased_map_is_localized_at_the_matchers_resolution(room_map, splat_map, tmp_path):
    """A map trained with Mip-Splatting's filters renders any resolution, so the localizer works at the query's
    own (capped by the matcher's resize_max) instead of the map's training one, and renders with the mip filter."""
    antialiased = tmp_path / "map"
    shutil.copytree(room_map, antialiased)
    info = json.loads((antialiased / "map.json").read_text())
    (antialiased / "map.json").write_text(json.dumps({**info, "rendering": {"rasterize_mode": "antialiased"}}))
    assert Localizer(room_map).max_side == WIDTH
    localizer = Localizer(antialiased, {"match_max_side": 2 * WIDTH})
    assert localizer.map.rasterize_mode == "antialiased" and localizer.max_side == 2 * WIDTH
    assert Localizer(antialiased).max_side == 1600  # the sift preset's resize_max
    image, gt = query(splat_map, 4.2, camera(2 * WIDTH, 2 * HEIGHT))
    big = pycolmap.Camera(model="PINHOLE", width=2 * WIDTH, height=2 * HEIGHT,
                          params=[2 * FOCAL, 2 * FOCAL, WIDTH, HEIGHT])
    out = localizer.localize(image, big, coarse=[rigid_from_matrix(perturb(gt, 0.08, 4.0, seed=6))])
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert out.success and t < 0.01 and r < 0.3


def test_a_map_for_the_photo_finish_warns_a_localizer_without_photos(room_map, tmp_path, caplog):
    fast = tmp_path / "map"
    shutil.copytree(room_map, fast, ignore=shutil.ignore_patterns("cache"))
    info = json.loads((fast / "map.json").read_text())
    (fast / "map.json").write_text(json.dumps({**info, "preset": "cpu-fast"}))
    with caplog.at_level("WARNING"):
        Localizer(room_map, "pnp")
        Localizer(fast, "pnp+photos")
        assert "cpu-fast" not in caplog.text
        Localizer(fast, "pnp")
    assert Localizer(fast).map.serves_photo_finish_only and not Localizer(room_map).map.serves_photo_finish_only
    assert f"{fast}: mapped with the cpu-fast preset, for the photo finish" in caplog.text


def test_coarse_renders_are_made_once_and_kept_on_disk(room_map, splat_map, tmp_path):
    """The filter's and the first pnp round's renders of a coarse pose are kept: a second localizer on the same map
    finds them on disk and localizes to the same pose; another near culling or new splats make them again."""
    map_dir = tmp_path / "map"
    shutil.copytree(room_map, map_dir, ignore=shutil.ignore_patterns("cache"))
    image, gt = query(splat_map, 3.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.1, 5.0, seed=4)), rigid_from_matrix(view_pose(0))]
    first = Localizer(map_dir)
    out = first.localize(image, camera(), coarse=coarse)
    assert out.success and (first.views.hits, first.views.misses) == (0, 3)  # 2 filter renders, 1 first round
    assert len(list((map_dir / "cache" / "render_views").glob("*.npz"))) == 3
    again = Localizer(map_dir)
    repeat = again.localize(image, camera(), coarse=coarse)
    assert (again.views.hits, again.views.misses) == (3, 0)
    assert np.array_equal(matrix_from_rigid(repeat.cam_from_world), matrix_from_rigid(out.cam_from_world))
    assert [c.psnr for c in repeat.candidates] == [c.psnr for c in out.candidates]
    uncached = Localizer(map_dir, {"execution": {"render_disk_cache": False}}).localize(image, camera(), coarse=coarse)
    assert np.array_equal(matrix_from_rigid(uncached.cam_from_world), matrix_from_rigid(out.cam_from_world))
    uncut = Localizer(map_dir, {"render": {"near_fraction": 0.0}})  # renders of all the Gaussians are other renders
    uncut.localize(image, camera(), coarse=coarse)
    assert (uncut.views.hits, uncut.views.misses) == (0, 3)
    os.utime(map_dir / "splats.ply", ns=(0, 0))  # another splats file: the kept renders are stale
    stale = Localizer(map_dir)
    stale.localize(image, camera(), coarse=coarse)
    assert (stale.views.hits, stale.views.misses) == (0, 3)


def test_frame_keeps_the_query_as_given_beside_its_pinhole_copies():
    """Renders need pinhole pixels; the photo finish matches the query as given (``raw``), as the photos are."""
    rng = np.random.default_rng(0)
    image = rng.random((2 * HEIGHT, 2 * WIDTH, 3), dtype=np.float32)
    radial = pycolmap.Camera(model="SIMPLE_RADIAL", width=2 * WIDTH, height=2 * HEIGHT,
                             params=[2 * FOCAL, WIDTH, HEIGHT, -0.05])
    frame = Frame.from_query(image, radial, max_side=WIDTH)
    assert frame.camera.model.name == frame.full.camera.model.name == "PINHOLE" and max(frame.size) == WIDTH
    assert frame.raw.camera.model.name == "SIMPLE_RADIAL" and frame.raw is frame.full.raw
    np.testing.assert_array_equal(frame.raw.image, image)
    assert frame.full.size != frame.raw.size  # resampled by the undistortion
    pinhole = Frame.from_query(image, camera(2 * WIDTH, 2 * HEIGHT), max_side=WIDTH)
    assert pinhole.raw is pinhole.full and pinhole.full is not pinhole
    # working-frame pixels into the query's as given: the same rays there, through the distortion and the scale
    points = np.array([[10.5, 7.25], [WIDTH - 3.0, HEIGHT / 2], [0.5, HEIGHT - 0.5]])
    raw = frame.raw_pixels(points)
    np.testing.assert_allclose(radial.cam_from_img(raw), frame.camera.cam_from_img(points), atol=1e-9)
    np.testing.assert_allclose(pinhole.raw_pixels(points), 2 * points)
    np.testing.assert_array_equal(pinhole.full.raw_pixels(points), points)


def test_pnp_finished_by_icomma_steps(room_map, splat_map):
    localizer = Localizer(room_map, {"preset": "pnp+icomma", "pnp": {"icomma_steps": 5}})
    image, gt = query(splat_map, 0.7)
    out = localizer.localize(image, camera(), coarse=[rigid_from_matrix(perturb(gt, 0.05, 3.0, seed=8))])
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert out.success and "icomma" in out.candidates[0].timings
    assert t < 0.01 and r < 0.3


def test_failed_refinement_falls_back_to_the_coarse_pose(room_map, splat_map):
    localizer = Localizer(room_map, {"refine": "pnp"})
    noise = np.random.default_rng(0).random((HEIGHT, WIDTH, 3)).astype(np.float32)  # matches nothing
    coarse = [rigid_from_matrix(view_pose(1)), rigid_from_matrix(view_pose(4))]
    out = localizer.localize(noise, camera(), coarse=coarse)
    assert not out.success and "coarse pose kept" in out.reason
    assert out.num_inliers == 0 and len(out.inlier_mask) == 0
    chosen = out.best
    assert np.allclose(matrix_from_rigid(out.cam_from_world), matrix_from_rigid(chosen.cam_from_world))


def test_dropped_candidates_are_refined_when_no_kept_one_is(room_map, splat_map, monkeypatch):
    """min_psnr above every render keeps only the best one; its refinement is made to fail (as on a map that
    renders unlike the photos): the dropped candidate refines next."""
    image, gt = query(splat_map, 2.0)
    coarse = [perturb(gt, 0.05, 2.0, seed=3), perturb(gt, 0.05, 2.0, seed=4)]
    real = localizer_module.refine_pnp
    calls: list[np.ndarray] = []

    def first_fails(splat, frame, pose, conf, views=None):
        calls.append(pose)
        out = real(splat, frame, pose, conf, views)
        if len(calls) == 1:
            out.reason = "made to fail"
        return out

    monkeypatch.setattr(localizer_module, "refine_pnp", first_fails)
    localizer = Localizer(room_map, {"filter": {"min_psnr": 99.0}})
    out = localizer.localize(image, camera(), coarse=[rigid_from_matrix(p) for p in coarse])
    kept = [c.kept for c in out.candidates]
    assert sorted(kept) == [False, True] and np.allclose(calls[0], coarse[kept.index(True)])
    assert out.success and out.chosen == kept.index(False) and len(calls) == 2
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert t < 0.01 and r < 0.3


def test_none_mode_and_coarse_preset(room_map, splat_map):
    image, gt = query(splat_map, 2.0)
    coarse = [rigid_from_matrix(view_pose(5)), rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=7))]
    out = Localizer(room_map, "none").localize(image, camera(), coarse=coarse)
    assert out.success and out.chosen == 1  # the filter's best render
    out = Localizer(room_map, "coarse").localize(image, camera(), coarse=coarse)
    assert out.chosen == 0 and out.candidates[0].psnr is None  # no rendering: the first candidate


def test_bad_queries_and_confs_are_clear_errors(room_map, splat_map, tmp_path):
    localizer = Localizer(room_map)
    image, gt = query(splat_map, 2.0)
    with pytest.raises(InputError, match="intrinsics say"):
        localizer.localize(image, camera(WIDTH + 10, HEIGHT), coarse=[rigid_from_matrix(gt)])
    with pytest.raises(InputError, match="no coarse candidate"):
        localizer.localize(image, camera(), coarse=[])
    with pytest.raises(InputError, match="no submaps"):
        localizer.localize(image, camera())  # semantic retrieval needs submaps
    with pytest.raises(InputError, match="refine must be"):
        make_conf({"refine": "magic"})
    with pytest.raises(InputError, match="unknown localizer option"):
        make_conf({"topk": 3, "nope": 1})
    with pytest.raises(InputError, match="not a map directory"):
        Localizer(tmp_path)
    assert isinstance(make_conf(LocalizerConf(topk=2), refine="icomma"), LocalizerConf)


PHOTO_FEATURES = "disk+lightglue"  # the features whose keypoints photo_model's observations are


def photo_model(splat_map: SplatMap, out_dir: Path) -> tuple[Path, Path]:
    """A COLMAP model of the 6 mapping views whose 3D points are the views' DISK keypoints lifted with the rendered
    depth (each observed where it was detected, as known-pose triangulation with these features gives), and the
    views' images; returns (model folder, image folder)."""
    from sgloc_colmap.features import extract

    return points_model(splat_map, out_dir, lambda render: extract(
        np.round(render["rgb"] * 255).astype(np.uint8), PHOTO_FEATURES).keypoints.astype(np.float64))


def test_photo_finish_reestimates_the_pose_from_the_mapping_photos(room_map, splat_map, tmp_path):
    from sgloc_colmap.localization.photos import ReferencePhotos, extraction_size

    model_dir, images = photo_model(splat_map, tmp_path)
    image, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    localizer = Localizer(room_map, {"preset": "pnp+photos", "photos": 2,
                                     "finish": {"retrieved": 0, "features": PHOTO_FEATURES}},
                          source_model=model_dir, source_images=images)
    out = localizer.localize(image, camera(), coarse=coarse)
    finish = out.best.photos
    assert out.success and finish["accepted"] and finish["reason"] is None, finish
    assert sorted(finish["photos"]) == ["view_02.png", "view_03.png"]  # the two nearest to view 2.5
    assert out.num_inliers == finish["num_inliers"] >= localizer.conf.min_inliers
    assert out.inlier_mask.sum() == out.num_inliers and "photos" in out.timings
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    # the photos' keypoints as detected, at 160x120 (1 px = 0.44 deg): within a pixel's worth
    assert t < 0.02 and r < 0.44

    # nothing matches the renders: the photos nearest to the coarse poses are tried, and find nothing either
    noise = np.random.default_rng(1).random((HEIGHT, WIDTH, 3)).astype(np.float32)
    out = localizer.localize(noise, camera(), coarse=coarse)
    finish = out.candidates[0].photos
    assert not out.success and finish["from"] == "coarse" and not finish["accepted"] and finish["reason"]

    photos = ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images)
    assert [im.name for im in photos.nearest(view_pose(0), 3, 60.0)] == ["view_00.png", "view_01.png",
                                                                         "view_02.png"]
    backwards = view_pose(0).copy()
    backwards[:3] = np.diag([-1.0, 1.0, -1.0]) @ backwards[:3]  # turned 180 degrees about its y axis
    assert photos.nearest(backwards, 3, 60.0) == []
    # the nearest to the pose, then those nearest to the coarse poses in turn (first of each, second of each, ...)
    coarse_poses = [view_pose(5), view_pose(0.1), backwards]
    names = [im.name for im in photos.choose(view_pose(2.4), coarse_poses, 1, 3, 60.0)]
    assert names == ["view_02.png", "view_05.png", "view_00.png", "view_04.png"]
    names = [im.name for im in photos.choose(view_pose(0.1), coarse_poses, 2, 3, 60.0)]
    assert names == ["view_00.png", "view_01.png", "view_05.png", "view_04.png"]  # retrieved 5, 0, 4: 0 was in
    assert [im.name for im in photos.choose(view_pose(2.4), coarse_poses, 1, 0, 60.0)] == ["view_02.png"]
    # the feature cache keeps the most recently used photos only
    photos = ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, max_cached=2)
    first, second, third = sorted(photos.images, key=lambda im: im.name)[:3]
    kept = photos.features(first, "disk+lightglue", 0.1)
    assert len(kept.features) and (kept.point3D_ids >= 0).mean() > 0.9  # keypoints where the model observed them
    dropped = photos.features(second, "disk+lightglue", 0.1)
    assert photos.features(first, "disk+lightglue", 0.1) is kept  # used again: now the most recent
    photos.features(third, "disk+lightglue", 0.1)  # drops the second
    assert photos.features(first, "disk+lightglue", 0.1) is kept
    assert photos.features(second, "disk+lightglue", 0.1) is not dropped  # extracted again

    # the disk cache: another instance reads the features back instead of extracting them
    import sgloc_colmap.localization.photos as photos_module

    cache = tmp_path / "photo_cache"
    extracted = ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
        first, "disk+lightglue", 0.1)
    (entry,) = cache.rglob("*.npz")
    assert entry.relative_to(cache).parts[1:] == (f"{first.name}.npz",)
    assert json.loads((entry.parent / "conf.json").read_text()) == "disk+lightglue"  # which conf the folder holds
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(photos_module, "extract", lambda *a, **k: pytest.fail("extracted despite the cache"))
        again = ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
            first, "disk+lightglue", 0.1)
    for name in ("keypoints", "scores", "descriptors"):
        np.testing.assert_array_equal(getattr(again.features, name), getattr(extracted.features, name))
    assert again.features.image_size == extracted.features.image_size
    assert again.features.extractor == extracted.features.extractor == "disk"
    np.testing.assert_array_equal(again.point3D_ids, extracted.point3D_ids)
    entry.write_bytes(b"damaged")  # a damaged entry is extracted again
    repaired = ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
        first, "disk+lightglue", 0.1)
    np.testing.assert_array_equal(repaired.features.keypoints, extracted.features.keypoints)
    # a stale entry (the photo replaced, or other weights installed) is extracted again and overwritten in place
    calls = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(photos_module, "extract", lambda *a, **k: calls.append(1) or extracted.features)
        photo = images / first.name
        os.utime(photo, ns=(photo.stat().st_atime_ns, photo.stat().st_mtime_ns + 10**9))
        ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
            first, "disk+lightglue", 0.1)
        patch.setattr(photos_module, "extractor_version", lambda conf: "another release")
        ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
            first, "disk+lightglue", 0.1)
        ReferencePhotos(pycolmap.Reconstruction(str(model_dir)), images, cache_dir=cache).features(
            first, "disk+lightglue", 0.1)  # now current
    assert len(calls) == 2 and list(cache.rglob("*.npz")) == [entry]
    assert extraction_size(3072, 2048, "disk+lightglue") == (1024, 683) == extraction_size(1024, 683, "disk+lightglue")

    (images / "view_03.png").unlink()  # a missing photo: logged, the render-based pose stays
    localizer = Localizer(room_map, {"preset": "pnp+photos", "finish": {"features": PHOTO_FEATURES}},
                          source_model=model_dir, source_images=images)
    out = localizer.localize(image, camera(), coarse=coarse)
    assert out.success and "view_03.png" in out.best.photos["reason"]


def test_photo_finish_by_the_feature_matcher(room_map, splat_map, tmp_path, monkeypatch):
    """finish.matching="matcher": the query matched with each chosen photo by the feature matcher, and the pose is
    as good as the guided one's."""
    from sgloc_colmap.localization import photos as photos_module

    model_dir, images = photo_model(splat_map, tmp_path)
    image, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    seen = []
    real = photos_module.match_features
    monkeypatch.setattr(photos_module, "match_features",
                        lambda query_features, ref, conf, wanted1: seen.append(len(wanted1) == len(ref)) or real(
                            query_features, ref, conf, wanted1=wanted1))
    localizer = Localizer(room_map, {"preset": "pnp+photos", "photos": 2,
                                     "finish": {"retrieved": 0, "features": PHOTO_FEATURES, "matching": "matcher"}},
                          source_model=model_dir, source_images=images)
    out = localizer.localize(image, camera(), coarse=coarse)
    # one matcher call per photo, for its keypoints with a 3D point
    assert out.success and out.best.photos["accepted"] and seen == [True, True]
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert t < 0.02 and r < 0.44


def test_the_fallback_finishes_match_each_photo_once(room_map, splat_map, tmp_path, monkeypatch):
    """Where no candidate refines, each fallback finishes from its coarse pose with the matcher, under a RANSAC
    threshold relative to the query's size; the photos that two fallbacks both choose are matched with the query
    once."""
    from sgloc_colmap.localization import photos as photos_module

    model_dir, images = photo_model(splat_map, tmp_path)
    _, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=seed)) for seed in (9, 10)]
    calls, thresholds = [], []
    real, real_pose = photos_module.match_features, photos_module.estimate_pose
    monkeypatch.setattr(photos_module, "match_features",
                        lambda query_features, ref, conf, **kw: calls.append(1) or real(query_features, ref, conf,
                                                                                        **kw))
    monkeypatch.setattr(photos_module, "estimate_pose", lambda points2D, points3D, cam, max_error: thresholds.append(
        max_error) or real_pose(points2D, points3D, cam, max_error))
    localizer = Localizer(room_map, {"preset": "pnp+photos", "photos": 2,
                                     "finish": {"retrieved": 2, "features": PHOTO_FEATURES}},
                          source_model=model_dir, source_images=images)
    noise = np.random.default_rng(1).random((HEIGHT, WIDTH, 3)).astype(np.float32)
    out = localizer.localize(noise, camera(), coarse=coarse)
    tried = [c.photos for c in out.candidates if c.photos]
    assert not out.success and len(tried) == localizer.conf.finish.fallbacks == 2
    # nothing bounds a fallback's pose: its RANSAC threshold is relative to the query's size, not hloc's 12 px
    assert thresholds == [pytest.approx(localizer.conf.finish.fallback_max_error * max(WIDTH, HEIGHT))] * 2
    assert all(finish["from"] == "coarse" and finish["photos"] for finish in tried)
    assert len(calls) == len(set().union(*(finish["photos"] for finish in tried))) < sum(
        len(finish["photos"]) for finish in tried)


def test_guided_photo_finish_matches_without_the_matcher(room_map, splat_map, tmp_path, monkeypatch):
    """finish.matching="guided": the photos' 3D points projected with the refined pose find their query keypoints
    by descriptor within a window, no matcher call, and the pose is as good as the matcher's; the query's keypoints
    are extracted from it as given (a query at twice the map's resolution)."""
    from sgloc_colmap.localization import photos as photos_module

    model_dir, images = photo_model(splat_map, tmp_path)
    big = camera(2 * WIDTH, 2 * HEIGHT)
    image, gt = query(splat_map, 2.5, big)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    localizer = Localizer(room_map, {"preset": "pnp+photos", "photos": 2, "features": PHOTO_FEATURES,
                                     "finish": {"retrieved": 0, "features": PHOTO_FEATURES, "matching": "guided"}},
                          source_model=model_dir, source_images=images)
    monkeypatch.setattr(photos_module, "match_features", lambda *a, **k: pytest.fail("the matcher was called"))
    extracted = []
    real = localizer_module.Frame.features
    monkeypatch.setattr(localizer_module.Frame, "features",
                        lambda self, conf: extracted.append(self.size) or real(self, conf))
    out = localizer.localize(image, big, coarse=coarse)
    finish = out.best.photos
    assert out.success and finish["accepted"] and finish["num_inliers"] >= localizer.conf.min_inliers, finish
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert t < 0.02 and r < 0.44
    assert (2 * WIDTH, 2 * HEIGHT) in extracted


def test_the_matcher_takes_the_query_sift_from_the_finish(room_map, splat_map, tmp_path, monkeypatch):
    """finish.shared_sift: with SIFT for the matcher and the finish, a pinhole query (twice the map's resolution) is
    extracted once, with the finish's conf, and the matcher round takes from it the keypoints its own conf detects
    at the working resolution; the pose is as good as with two extractions."""
    from sgloc_colmap.features import extract
    from sgloc_colmap.io import scaled_size
    from sgloc_colmap.localization import frame as frame_module

    model_dir, images = points_model(splat_map, tmp_path, lambda render: extract(
        np.round(render["rgb"] * 255).astype(np.uint8), "sift-dense").keypoints.astype(np.float64))
    big = camera(2 * WIDTH, 2 * HEIGHT)
    image, gt = query(splat_map, 2.5, big)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    extracted = []
    real = frame_module.extract
    monkeypatch.setattr(frame_module, "extract",
                        lambda pixels, conf: extracted.append((pixels.shape[1], conf)) or real(pixels, conf))
    for shared in (True, False):
        extracted.clear()
        localizer = Localizer(room_map, {"preset": "pnp+photos", "photos": 2, "features": "sift",
                                         "finish": {"retrieved": 0, "features": "sift-dense", "shared_sift": shared}},
                              source_model=model_dir, source_images=images)
        working = scaled_size(2 * WIDTH, 2 * HEIGHT, localizer.max_side)[0]
        out = localizer.localize(image, big, coarse=coarse)
        finish = out.best.photos
        assert out.success and finish["accepted"] and out.best.match_inliers >= localizer.conf.min_inliers, finish
        t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
        assert t < 0.02 and r < 0.44, shared
        own = [] if shared else [(working, "sift")]
        assert sorted(extracted) == sorted([(2 * WIDTH, "sift-dense"), *own]), shared


def test_guided_matching_skips_look_alikes_within_the_window():
    """A photo's 3D point projected between two query keypoints of almost the same descriptor takes neither (Lowe's
    ratio within the window); one clearly closer is taken; with the ratio off (1.0), the more similar look-alike is."""
    from sgloc_colmap.features import Features
    from sgloc_colmap.localization.photos import PhotoFeatures, guided_correspondences

    rng = np.random.default_rng(0)
    unit = lambda v: (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)  # noqa: E731
    a, b, c = unit(rng.normal(size=(3, 128)))
    look_alikes = [unit(a + 0.03 * b), unit(a + 0.03 * c)]  # as far from a as each other
    query = Features(np.array([[40.0, 50.0], [44.0, 50.0], [140.0, 50.0], [144.0, 50.0]], np.float32),
                     np.ones(4, np.float32), np.stack([*look_alikes, b, unit(b + 2.0 * a)]), (200, 100))
    cam = pycolmap.Camera(model="PINHOLE", width=200, height=100, params=[100.0, 100.0, 100.0, 50.0])
    points3D = np.array([[(42.0 - 100) / 100, 0.0, 1.0], [(142.0 - 100) / 100, 0.0, 1.0]])  # at (42, 50), (142, 50)
    ref = PhotoFeatures(Features(np.zeros((2, 2), np.float32), np.ones(2, np.float32), np.stack([a, b]), (200, 100)),
                        np.array([0, 1]), points3D)

    class Photos:
        def features(self, image, conf, tolerance):
            return ref

    for ratio, expected in ((0.9, [[140.0, 50.0]]), (1.0, [[40.0, 50.0], [140.0, 50.0]])):
        conf = make_conf({"finish": {"guided_ratio": ratio}})
        matches = guided_correspondences(Photos(), query, [None], np.eye(4), cam, 6.0, conf)
        np.testing.assert_allclose(sorted(matches.points2D.tolist()), expected)
        np.testing.assert_array_equal(query.keypoints[matches.keypoints], matches.points2D)
    with pytest.raises(InputError, match="finish.guided_ratio"):
        make_conf({"finish": {"guided_ratio": 0.0}})


def test_guided_matching_takes_the_matchers_ratio_test_in_the_photo():
    """With a photo ratio (the guided finish's last pass), a pair whose photo keypoint has a look-alike elsewhere in
    its photo (one without a 3D point, which the window never sees) is dropped, as the matcher's ratio test drops
    it; a distinct one is kept; without it both are taken."""
    from sgloc_colmap.features import Features
    from sgloc_colmap.localization.photos import PhotoFeatures, guided_correspondences, photo_ratio_test

    rng = np.random.default_rng(1)
    unit = lambda v: (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)  # noqa: E731
    a, b, c = unit(rng.normal(size=(3, 128)))
    query = Features(np.array([[42.0, 50.0], [142.0, 50.0]], np.float32), np.ones(2, np.float32), np.stack([a, b]),
                     (200, 100))
    cam = pycolmap.Camera(model="PINHOLE", width=200, height=100, params=[100.0, 100.0, 100.0, 50.0])
    points3D = np.array([[(42.0 - 100) / 100, 0.0, 1.0], [np.nan] * 3, [(142.0 - 100) / 100, 0.0, 1.0],
                         [np.nan] * 3])
    photo = Features(np.zeros((4, 2), np.float32), np.ones(4, np.float32),
                     np.stack([unit(a + 0.05 * c), unit(a - 0.05 * c), b, c]), (200, 100))
    ref = PhotoFeatures(photo, np.array([0, -1, 1, -1]), points3D)

    class Photos:
        def features(self, image, conf, tolerance):
            return ref

    conf = make_conf()
    for ratio, expected in ((0.9, [[142.0, 50.0]]), (None, [[42.0, 50.0], [142.0, 50.0]])):
        matches = guided_correspondences(Photos(), query, [None], np.eye(4), cam, 6.0, conf, ratio)
        np.testing.assert_allclose(sorted(matches.points2D.tolist()), expected)
    # the test itself: pairs of (query keypoint, photo, keypoint in that photo)
    np.testing.assert_array_equal(photo_ratio_test(query, [ref, ref], np.array([0, 1, 1, 0]), np.array([0, 0, 1, 1]),
                                                   np.array([0, 2, 2, 1]), 0.9), [False, True, True, False])
    assert conf.finish.guided_photo_ratio == 0.9 and make_conf("pnp+photos-disk").finish.guided_photo_ratio is None
    with pytest.raises(InputError, match="finish.guided_photo_ratio"):
        make_conf({"finish": {"guided_photo_ratio": 1.5}})


def synthetic_matches(camera: pycolmap.Camera, sigma: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Points in front of an identity camera and their pixels with Gaussian noise of ``sigma`` [M] px."""
    rng = np.random.default_rng(seed)
    points3D = rng.uniform([-2.0, -1.5, 3.0], [2.0, 1.5, 8.0], (len(sigma), 3))
    return camera.img_from_cam(points3D) + rng.normal(size=(len(sigma), 2)) * sigma[:, None], points3D


@pytest.mark.parametrize("model, params", [("PINHOLE", [500.0, 510.0, 320.0, 240.0]),
                                           ("SIMPLE_RADIAL", [527.0, 320.0, 240.0, -0.05])])
def test_weighted_pose_refinement_is_pycolmaps_with_equal_noise_and_weighs_by_it(model, params):
    """All noise 1: pycolmap's refinement (Cauchy at 1 px) to a small fraction of the pose's own error, also through
    a distortion; matches of known unequal noise (0.1 and 1.5 px) weighed by it: nearer the true pose than
    pycolmap's over trials; points behind the camera count for nothing."""
    from sgloc_colmap.localization.pnp import refine_pose_weighted

    camera_ = pycolmap.Camera(model=model, width=640, height=480, params=params)
    centre = lambda pose: -pose[:3, :3].T @ pose[:3, 3]  # noqa: E731 (the true pose is the identity)
    plain, weighted = [], []
    for seed in range(12):
        sigma = np.where(np.arange(400) % 2 == 0, 0.1, 1.5)
        points2D, points3D = synthetic_matches(camera_, sigma, seed)
        pose = matrix_from_rigid(estimate_pose(points2D, points3D, camera_, 12.0)["cam_from_world"])
        same = refine_pose_weighted(pose, points2D, points3D, np.ones(len(sigma)), camera_)
        assert np.abs(same - pose).max() < 0.1 * np.linalg.norm(centre(pose))
        plain.append(np.linalg.norm(centre(pose)))
        weighted.append(np.linalg.norm(centre(refine_pose_weighted(pose, points2D, points3D, sigma, camera_))))
    assert np.median(weighted) < 0.8 * np.median(plain)
    # a point behind the camera counts for nothing
    behind = np.concatenate([points3D, [[0.0, 0.0, -5.0]]]), np.concatenate([points2D, [[320.0, 240.0]]])
    moved = refine_pose_weighted(pose, behind[1], behind[0], np.ones(len(behind[0])), camera_)
    np.testing.assert_allclose(moved, refine_pose_weighted(pose, points2D, points3D, np.ones(len(points2D)), camera_),
                               atol=1e-9)
    # every point behind it: nothing fixes the pose, which is returned as given
    np.testing.assert_array_equal(refine_pose_weighted(pose, points2D, -points3D, np.ones(len(points2D)), camera_),
                                  pose)


def test_match_noise_is_each_groups_spread_over_all_inliers():
    """Each group's root median squared error; that of all the inliers for a group of too few, 1 for a set of exact
    matches; the finish's refinement with the coarse keypoints' noise 15x the fine ones' comes nearer the true pose
    than pycolmap's, and a query whose errors do not grow with scale stays near pycolmap's pose."""
    from sgloc_colmap.localization.photos import match_noise, refine_by_noise

    errors = np.concatenate([np.full(50, 0.5), np.full(50, 2.0), np.full(5, 8.0), np.full(20, 40.0)])
    groups = np.repeat([0, 1, 2, 3], [50, 50, 5, 20])
    inliers = errors < 10  # group 3: outliers only
    overall = np.sqrt(np.median(errors[inliers] ** 2))
    np.testing.assert_allclose(match_noise(errors, inliers, groups),
                               np.concatenate([np.full(50, 0.5), np.full(50, 2.0), np.full(25, overall)]))
    np.testing.assert_array_equal(match_noise(np.zeros(20), np.ones(20, bool), np.zeros(20, int)), np.ones(20))

    camera_ = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[527.0, 320.0, 240.0, -0.05])
    centre = lambda pose: -pose[:3, :3].T @ pose[:3, 3]  # noqa: E731
    plain, weighted = [], []
    for seed in range(12):
        scales = np.where(np.arange(600) % 2 == 0, 2.0, 16.0)
        points2D, points3D = synthetic_matches(camera_, np.where(scales < 5, 0.1, 1.5), seed)
        ret = estimate_pose(points2D, points3D, camera_, 12.0)
        pose, inliers = matrix_from_rigid(ret["cam_from_world"]), np.asarray(ret["inlier_mask"], bool)
        plain.append(np.linalg.norm(centre(pose)))
        weighted.append(np.linalg.norm(centre(refine_by_noise(pose, points2D, points3D, inliers, scales, 4,
                                                              camera_))))
    assert np.median(weighted) < 0.8 * np.median(plain)
    # the same noise at every scale: the weights stay near 1, the pose near pycolmap's
    points2D, points3D = synthetic_matches(camera_, np.ones(600), 0)
    ret = estimate_pose(points2D, points3D, camera_, 12.0)
    pose, inliers = matrix_from_rigid(ret["cam_from_world"]), np.asarray(ret["inlier_mask"], bool)
    again = refine_by_noise(pose, points2D, points3D, inliers, scales, 4, camera_)
    assert np.linalg.norm(centre(again) - centre(pose)) < 0.3 * np.linalg.norm(centre(pose))
    assert make_conf().finish.noise_bins == 4 and make_conf({"finish": {"noise_bins": None}}).finish.noise_bins is None
    with pytest.raises(InputError, match="finish.noise_bins"):
        make_conf({"finish": {"noise_bins": 0}})


def test_photo_finish_model_is_triangulated_once_per_source_model(tmp_path, monkeypatch):
    """The finish's own model (its features' triangulation of the source poses) is made once per source model and
    feature conf, made again when the source model changes, and an interrupted run leaves no model behind."""
    from sgloc_colmap.localization import photos as photos_module
    from sgloc_colmap.localization.photos import triangulated_reference

    source, images, folder = tmp_path / "sparse", tmp_path / "images", tmp_path / "photo_reference"
    source.mkdir()
    images.mkdir()
    (source / "images.bin").write_bytes(b"poses")
    calls = []

    def fake_triangulation(model_dir, image_dir, out_dir, conf, extract_image=None):
        calls.append((Path(model_dir), conf))
        if conf == "broken":
            raise KeyboardInterrupt
        (Path(out_dir) / "points3D.bin").write_bytes(b"points")

    monkeypatch.setattr(photos_module, "triangulate", fake_triangulation)
    first, made = triangulated_reference(source, images, folder, "sift")
    assert made and (first / "points3D.bin").is_file() and calls == [(source, "sift")]
    assert triangulated_reference(source, images, folder, "sift") == (first, False) and len(calls) == 1
    other, made = triangulated_reference(source, images, folder, {"preset": "sift", "extractor": {"max_keypoints": 8}})
    assert made and other != first and len(calls) == 2  # one model per conf
    stat = (source / "images.bin").stat()
    os.utime(source / "images.bin", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # the source model changed
    assert triangulated_reference(source, images, folder, "sift") == (first, True) and len(calls) == 3
    with pytest.raises(KeyboardInterrupt):
        triangulated_reference(source, images, folder, "broken")
    assert sorted(p.name for p in folder.iterdir()) == sorted([first.name, other.name])  # nothing half-made
    with pytest.raises(InputError, match="source COLMAP model is missing"):
        triangulated_reference(tmp_path / "nowhere", images, folder, "sift")


def test_the_finish_reference_and_the_finish_extract_each_photo_once(mapping_project, tmp_path):
    """The triangulation of the finish's reference takes its photo features from the cache that the finish then
    reads: one extraction a photo for both, and every observation of the model is a keypoint of those features."""
    from sgloc_colmap.localization.photos import PhotoFeatureCache, ReferencePhotos, triangulated_reference

    cache = PhotoFeatureCache(tmp_path / "photo_features")
    folder, made = triangulated_reference(mapping_project["colmap"], mapping_project["images"], tmp_path / "reference",
                                          "sift", cache)
    model = pycolmap.Reconstruction(str(folder))
    assert made and model.num_points3D() > 0 and cache.extracted == model.num_reg_images()
    photos = ReferencePhotos(model, mapping_project["images"], cache=cache)
    for image in photos.images:
        feats = photos.features(image, "sift", 0.1)
        observed = np.array([p.xy for p in image.points2D if p.has_point3D()])
        gaps = np.linalg.norm(observed[:, None] - feats.features.keypoints[None], axis=-1).min(axis=1)
        assert len(observed) > 0 and gaps.max() < 1e-3 and (feats.point3D_ids >= 0).any()
    assert cache.extracted == len(photos.images) == photos.extracted  # read back, not extracted again


def test_photo_finish_without_photos_keeps_the_render_based_pose(room_map, splat_map):
    """The test map records no source model: the finish is skipped with the reason, the pose is pnp's."""
    image, gt = query(splat_map, 1.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=10))]
    out = Localizer(room_map, "pnp+photos").localize(image, camera(), coarse=coarse)
    chosen = out.best
    assert out.success and not chosen.photos["accepted"]
    assert "does not record its source" in chosen.photos["reason"]
    plain = Localizer(room_map, {"preset": "pnp+photos", "photos": 0}).localize(image, camera(), coarse=coarse)
    assert np.allclose(matrix_from_rigid(out.cam_from_world), matrix_from_rigid(plain.cam_from_world))


def structure_pose(model_dir: Path, cam_from_world: np.ndarray, noise_px: float, seed: int = 0):
    """A structure-based pose at ``cam_from_world`` with its 2D-3D matches: the model's points it sees, projected
    with ``noise_px`` of pixel noise (as hloc's matches would be)."""
    from sgloc_colmap.localization.structure import StructurePose

    xyz = np.array([p.xyz for p in pycolmap.Reconstruction(str(model_dir)).points3D.values()])
    in_camera = xyz @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uv = np.asarray(camera().img_from_cam(in_camera[in_camera[:, 2] > 0.1]), dtype=np.float64)
    inside = (uv[:, 0] > 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] > 0) & (uv[:, 1] < HEIGHT)
    uv = uv[inside] + np.random.default_rng(seed).normal(0, noise_px, (inside.sum(), 2))
    return StructurePose(rigid_from_matrix(cam_from_world), len(uv), uv, xyz[in_camera[:, 2] > 0.1][inside])


def test_a_structure_pose_stands_where_the_map_agrees_and_joins_the_photo_finish(room_map, splat_map, tmp_path):
    model_dir, images = photo_model(splat_map, tmp_path)
    image, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    close = structure_pose(model_dir, perturb(gt, 0.004, 0.1, seed=3), 0.3)
    localizer = Localizer(room_map, "pnp")
    out = localizer.localize(image, camera(), coarse=[{"cam_from_world": close.cam_from_world, "source": "features"},
                                                      *coarse], structure=close)
    assert out.structure["accepted"] and out.best.source == "features"
    assert np.allclose(matrix_from_rigid(out.cam_from_world), matrix_from_rigid(close.cam_from_world))
    assert out.num_inliers == close.num_inliers

    # a wrong structure pose (another place) is checked by the map's refined pose and replaced by it
    wrong = structure_pose(model_dir, perturb(gt, 0.8, 30.0, seed=4), 0.3)
    out = localizer.localize(image, camera(), coarse=coarse, structure=wrong)
    assert not out.structure["accepted"] and "away from the map's pose" in out.structure["reason"]
    assert errors(matrix_from_rigid(out.cam_from_world), gt)[0] < 0.02

    # with the photo finish, the structure's matches join the photos' in one PnP (both after the tracking rounds:
    # with hloc's features the finish never starts from the matcher round)
    photos = Localizer(room_map, {"preset": "pnp+photos", "photos": 2, "finish": {
                                  "retrieved": 0, "features": PHOTO_FEATURES, "from_matcher_round": False}},
                       source_model=model_dir, source_images=images)
    alone = photos.localize(image, camera(), coarse=coarse)
    pooled = photos.localize(image, camera(), coarse=coarse, structure=close)
    points_alone = alone.best.photos["num_points"]
    finish = pooled.best.photos
    assert finish["accepted"] and finish["num_points"] == points_alone + len(close.points2D)
    t, r = errors(matrix_from_rigid(pooled.cam_from_world), gt)
    assert t < 0.02 and r < 0.44


def test_the_photo_finish_pools_the_last_render_rounds_inliers(room_map, splat_map, tmp_path, monkeypatch):
    """The refined pose's inlier 2D-3D matches against the last render round join the photos' in the finish's PnP
    (in the query's pixels as given); the pooled rounds' PnP counts both rounds'."""
    from sgloc_colmap.localization import photos as photos_module

    model_dir, images = photo_model(splat_map, tmp_path)
    image, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    # the finish after the tracking rounds, which pool
    conf = {"preset": "pnp+photos", "photos": 2,
            "finish": {"retrieved": 0, "features": PHOTO_FEATURES, "from_matcher_round": False}}
    refined = Localizer(room_map, {**conf, "photos": 0}).localize(image, camera(), coarse=coarse).best
    points2D, points3D = refined.inlier_matches
    assert 20 <= len(points2D) == len(points3D) < refined.num_inliers
    pose = matrix_from_rigid(refined.refined)
    projected = np.asarray(camera().img_from_cam(points3D @ pose[:3, :3].T + pose[:3, 3]))
    assert np.linalg.norm(projected - points2D, axis=1).max() <= make_conf().pnp.max_error  # inliers of that pose

    from_photos = []
    real = photos_module.guided_correspondences
    monkeypatch.setattr(photos_module, "guided_correspondences",
                        lambda *args: (lambda out: from_photos.append(len(out.points2D)) or out)(real(*args)))
    pooled = Localizer(room_map, conf, source_model=model_dir, source_images=images).localize(
        image, camera(), coarse=coarse)
    finish = pooled.best.photos
    assert finish["accepted"] and from_photos[-1] > 0 and finish["num_points"] == from_photos[-1] + len(points2D)
    t, r = errors(matrix_from_rigid(pooled.cam_from_world), gt)
    assert t < 0.02 and r < 0.44


def test_the_finish_from_the_matcher_round_tracks_only_where_it_is_rejected(room_map, splat_map, tmp_path,
                                                                            monkeypatch):
    """pnp+photos finishes from the matcher round's pose (one round, its inliers pooled with the photos'); where
    that finish is rejected, the tracking rounds run and the finish again from their pose."""
    from sgloc_colmap.localization import photos as photos_module

    from_photos = []
    real = photos_module.guided_correspondences
    monkeypatch.setattr(photos_module, "guided_correspondences",
                        lambda *args: (lambda out: from_photos.append(len(out.points2D)) or out)(real(*args)))
    model_dir, images = photo_model(splat_map, tmp_path)
    image, gt = query(splat_map, 2.5)
    coarse = [rigid_from_matrix(perturb(gt, 0.05, 2.0, seed=9))]
    conf = {"preset": "pnp+photos", "photos": 2, "finish": {"retrieved": 0, "features": PHOTO_FEATURES}}
    out = Localizer(room_map, conf, source_model=model_dir, source_images=images).localize(
        image, camera(), coarse=coarse)
    best = out.best
    assert best.iterations == 1 and best.photos["accepted"] and "after_matcher_round" not in best.photos
    assert best.photos["num_points"] == from_photos[-1] + len(best.inlier_matches[0]) > from_photos[-1] > 0
    t, r = errors(matrix_from_rigid(out.cam_from_world), gt)
    assert t < 0.02 and r < 0.44

    # a bound no finish meets: rejected from the matcher round, the tracking rounds run, rejected again
    strict = {**conf, "finish": {**conf["finish"], "max_change": 1e-12}}
    out = Localizer(room_map, strict, source_model=model_dir, source_images=images).localize(
        image, camera(), coarse=coarse)
    best = out.best
    assert best.iterations > 1 and not best.photos["accepted"]
    assert not best.photos["after_matcher_round"]["accepted"] and "away from" in best.photos["reason"]
    assert out.success and errors(matrix_from_rigid(out.cam_from_world), gt)[0] < 0.05  # the tracked pose stands
