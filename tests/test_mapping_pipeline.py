"""End-to-end mapping on a tiny rendered scene: training, identities, resume, SplatMap, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

import sgloc_colmap.mapping.trainer as trainer_module
from sgloc_colmap.errors import InputError
from sgloc_colmap.io.depth_maps import write_depth_map
from sgloc_colmap.mapping import FORMAT_VERSION, SplatMap, add_arguments, main, make_conf, run_from_args
from sgloc_colmap.mapping.config import LEARNING_RATES
from sgloc_colmap.mapping.dataset import load_depth, load_views, resolve_depth_maps, select_images
from sgloc_colmap.mapping.losses import dense_depth_errors, photometric_loss
from sgloc_colmap.mapping.ply import read_ply
from sgloc_colmap.mapping.trainer import Trainer, observed_points
from sgloc_colmap.render import rasterize
from sgloc_colmap.segmentation import make_segmenter

from .scenes.project import (
    FAST,
    FOCAL,
    HEIGHT,
    WIDTH,
    build_scene,
    gt_mask_builder,
    write_depth_maps,
)


@pytest.fixture
def gt_masks(mapping_project, monkeypatch):
    monkeypatch.setattr(trainer_module, "build_instance_masks", gt_mask_builder(mapping_project["gt"]))


@pytest.fixture(scope="module")
def built_map(mapping_project, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("map") / "map"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(trainer_module, "build_instance_masks", gt_mask_builder(mapping_project["gt"]))
        info = main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3, **FAST)
    return out, info


@pytest.mark.slow
def test_training_improves_photometry_and_separates_instances(mapping_project, gt_masks, tmp_path):
    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    # plain 3DGS + identities (the sparse depth term is tested on its own below)
    conf = make_conf("cpu", **{**FAST, "iterations": 100}, lambda_depth=0.0)
    views = load_views(rec, mapping_project["images"], select_images(rec), None, conf.holdout_every)
    trainer = Trainer(conf, views, rec, tmp_path, {}, segmenter=make_segmenter())
    def photometric() -> float:  # the training loss without its identity terms, over all training views
        return float(np.mean([float(photometric_loss(trainer.render_view(v)["rgb"], v.rgb()))
                              for v in trainer.train_views]))

    loss_before, psnr_before = photometric(), trainer.evaluate(trainer.train_views)["psnr"]
    trainer.train()
    assert photometric() < 0.7 * loss_before
    assert trainer.evaluate(trainer.train_views)["psnr"] > psnr_before + 3.0
    # Identity: each object's Gaussians get one instance, different for the two objects and the wall.
    ids, _, lut, table = trainer.instances()
    means = trainer.model.params["means"].detach()
    left = ids[(means - torch.tensor([-0.6, 0.0, 0.0])).norm(dim=1) < 0.3]
    right = ids[(means - torch.tensor([0.6, 0.1, 0.0])).norm(dim=1) < 0.3]
    assert len(left) > 20 and len(right) > 20
    for ids_near, expected in ((left, 1), (right, 2)):
        labelled = ids_near[ids_near > 0]  # 0: not confident enough, or cleaned away
        assert len(labelled) > 0.5 * len(ids_near) and (labelled == expected).float().mean() > 0.9
    assert {row["id"] for row in table} >= {1, 2}


def test_sparse_depth_supervision_puts_the_surface_at_the_colmap_points(mapping_project, tmp_path):
    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    views = load_views(rec, mapping_project["images"], select_images(rec), None, 8)

    def depth_error(lambda_depth: float) -> float:
        """Median relative error of the rendered depth at the observed points of the training views."""
        conf = make_conf("cpu", **{**FAST, "identity": False}, lambda_depth=lambda_depth)
        trainer = Trainer(conf, views, rec, tmp_path / str(lambda_depth), {})
        trainer.train()
        errors = []
        for view, points in observed_points(rec, trainer.train_views).items():
            v = next(v for v in trainer.train_views if v.name == view)
            rotation, translation = torch.as_tensor(v.cam_from_world[:3, :3]), torch.as_tensor(v.cam_from_world[:3, 3])
            cam = points.double() @ rotation.T + translation
            uv = cam[:, :2] / cam[:, 2:] * torch.tensor([v.K()[0, 0], v.K()[1, 1]]) + v.K()[:2, 2]
            col = uv[:, 0].long().clamp(0, v.width - 1)
            row = uv[:, 1].long().clamp(0, v.height - 1)
            depth = trainer.render_view(v)["depth"][row, col]
            errors.append(((depth - cam[:, 2]).abs() / cam[:, 2]).numpy())
        return float(np.median(np.concatenate(errors)))

    plain, supervised = depth_error(0.0), depth_error(0.5)
    assert observed_points(rec, views) and supervised < 0.8 * plain


def test_dense_depth_supervision_fits_the_depth_maps(mapping_project, tmp_path):
    p = _copy_project(mapping_project, tmp_path)
    folder = write_depth_maps(p)
    assert resolve_depth_maps("auto", p["colmap"], p["images"]) == folder
    rec = pycolmap.Reconstruction(p["colmap"])
    views = load_views(rec, p["images"], select_images(rec), None, 8, folder)
    assert all(v.depth is not None and v.depth.shape == (v.height, v.width) for v in views)

    def dense_error(weight: float) -> float:
        """Median relative error of the rendered depth against the depth maps of the training views."""
        conf = make_conf("cpu", **{**FAST, "identity": False}, lambda_depth=0.0, lambda_dense_depth=weight)
        trainer = Trainer(conf, views, rec, tmp_path / str(weight), {})
        trainer.train()
        errors = []
        for v in trainer.train_views:
            out = trainer.render_view(v)
            errors.append(dense_depth_errors(out["depth"], out["alpha"], v.depth))
        return float(torch.cat(errors).median())

    plain, supervised = dense_error(0.0), dense_error(1.0)
    assert supervised < 0.8 * plain


def test_map_with_depth_maps_records_and_evaluates_them(mapping_project, tmp_path, gt_masks):
    p = _copy_project(mapping_project, tmp_path)
    folder = write_depth_maps(p)
    (folder / "view_03.png.geometric.bin").unlink()  # a view without a depth map trains without the term
    info = main(p["colmap"], p["images"], tmp_path / "map", preset="cpu", **{**FAST, "iterations": 20})
    assert info["source"]["depth_maps"] == str(folder.resolve()) and info["source"]["num_depth_maps"] == 9
    assert 0 <= info["evaluation"]["heldout_dense_depth_error"] < 1
    assert "dense depth" in info["training"]["profile_seconds_per_iteration"]
    off = main(p["colmap"], p["images"], tmp_path / "off", preset={"preset": "cpu", "depth_maps": None},
               **{**FAST, "iterations": 2})
    assert off["source"]["depth_maps"] is None and off["evaluation"]["heldout_dense_depth_error"] is None


def test_depth_maps_are_undistorted_and_scaled_like_their_images(tmp_path):
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=80, height=60, params=[70.0, 40.0, 30.0, 0.08])
    x = np.tile(np.arange(80) + 0.5, (60, 1))
    plane_depth = (2.0 + 0.01 * x).astype(np.float32)  # a marker that survives the remap: depth grows to the right
    half = cv2.resize(plane_depth, (40, 30), interpolation=cv2.INTER_NEAREST)  # half size, as COLMAP's can be
    path = tmp_path / "a.png.geometric.bin"
    write_depth_map(path, half)
    depth = load_depth(path, camera, 40, 30).numpy()
    assert depth.shape == (30, 40)
    # every output depth is one of the input's values (nearest samples: no blend across edges)
    values = np.unique(half)
    valid = depth > 0
    assert valid.mean() > 0.8 and np.isin(depth[valid], values).all()
    # the undistorted centre keeps its depth
    assert depth[15, 20] == pytest.approx(2.0 + 0.01 * 40, abs=0.03)
    write_depth_map(path, np.ones((30, 30), np.float32))
    with pytest.raises(InputError, match="aspect ratio"):
        load_depth(path, camera, 40, 30)
    with pytest.raises(InputError, match="not a folder"):
        resolve_depth_maps(str(tmp_path / "missing"), tmp_path, tmp_path)
    assert resolve_depth_maps(None, tmp_path, tmp_path) is None


def test_map_directory_and_splatmap(built_map, mapping_project):
    out, info = built_map
    for entry in ("splats.ply", "instances.json", "map.json", "identity_classifier.npz", "reference/images.txt",
                  "checkpoints/last.pt", "masks/ids/view_01.png", "masks/preview/view_01.png"):
        assert (out / entry).exists(), entry
    saved = json.loads((out / "map.json").read_text())
    assert saved["format_version"] == FORMAT_VERSION
    assert saved["images"]["heldout"] == ["view_00.png", "view_08.png"]
    assert saved["evaluation"]["num_heldout"] == 2 and saved["evaluation"]["heldout_psnr"] > 13
    # the rendered depth at the COLMAP points of the held-out views: within a few percent of their depth
    assert 0 <= saved["evaluation"]["heldout_depth_error"] < 0.1
    assert all(row["depth_error"] is not None for row in saved["evaluation"]["per_view"])
    assert saved["configuration"]["iterations"] == 60 and saved["training"]["iterations"] == 60
    # the whole run (cpu's 40 iterations a view reach --iterations): the rates as given, recorded
    assert saved["training"]["learning_rates"] == {name: saved["configuration"][name] for name in LEARNING_RATES}

    splat_map = SplatMap.load(out)
    assert len(splat_map) == info["training"]["num_gaussians"]
    reference = splat_map.reference
    image = next(im for im in reference.images.values() if im.name == "view_08.png")
    camera = reference.cameras[image.camera_id]
    result = splat_map.render(image.cam_from_world(), camera)
    assert result["rgb"].shape == (HEIGHT, WIDTH, 3) and result["depth"].shape == (HEIGHT, WIDTH)
    assert result["alpha"].shape == (HEIGHT, WIDTH) and result["identity"].shape == (HEIGHT, WIDTH, 16)
    assert result["instance"].shape == (HEIGHT, WIDTH) and result["instance"].dtype == torch.int64
    assert 0 <= float(result["rgb"].min()) and float(result["rgb"].max()) <= 1
    # Held-out view: the rendered instances agree with the ground truth.
    gt = mapping_project["gt"]["view_08.png"]
    pred = result["instance"].numpy()
    ious = [np.logical_and(pred == k, gt == k).sum() / max(np.logical_or(pred == k, gt == k).sum(), 1) for k in (1, 2)]
    assert min(ious) > 0.5
    # Depth of the objects (about 3 m away) and the 4x4 pose form give the same render.
    matrix = np.eye(4)
    matrix[:3] = image.cam_from_world().matrix()
    again = splat_map.render(matrix, camera, identity=False)
    assert torch.allclose(again["rgb"], result["rgb"], atol=1e-5) and "identity" not in again
    assert 2.0 < float(result["depth"][result["alpha"] > 0.9].median()) < 5.0


def test_antialiased_map_keeps_its_filters(mapping_project, gt_masks, tmp_path):
    """conf.antialiased: the 3D filter follows the Gaussians through densification, is stored in the ply as
    Mip-Splatting's filter_3D, and the loaded map renders with it and the 2D mip filter, as in training."""
    out = tmp_path / "map"
    info = main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3,
                **{**FAST, "identity": False}, antialiased=True)
    assert info["rendering"] == {"rasterize_mode": "antialiased"} and info["evaluation"]["heldout_psnr"] > 13
    fields = read_ply(out / "splats.ply")
    assert len(fields["filter_3D"]) == info["training"]["num_gaussians"] and (fields["filter_3D"] > 0).all()
    splat_map = SplatMap.load(out)
    assert splat_map.rasterize_mode == "antialiased"
    raw = torch.exp(torch.from_numpy(np.stack([fields[f"scale_{i}"] for i in range(3)], 1)))
    assert (splat_map.splats.scales > raw).all()  # convolved with the filter
    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    conf = make_conf("cpu", **{**FAST, "identity": False}, antialiased=True)
    views = load_views(rec, mapping_project["images"], select_images(rec), None, conf.holdout_every)
    trainer = Trainer(conf, views, rec, tmp_path / "again", {})
    expected = trainer.model.filter_3d
    assert expected is not None and len(expected) == len(trainer.model)
    # the filter is the finest sampling of each Gaussian by the training views, at the training resolution
    view = trainer.train_views[0]
    assert float(expected.max()) < 0.2 ** 0.5 * 10 / float(view.K()[0, 0])  # < 10 pixels at 1 m


def test_absgrad_densifies_on_the_absolute_gradients(mapping_project, tmp_path):
    """conf.absgrad: the trainer renders with absgrad and accumulates the absolute screen-space gradients, at
    least the signed ones per Gaussian, from the same start (same seed, same first view)."""
    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    stats = {}
    for absgrad in (False, True):
        conf = make_conf("cpu", **{**FAST, "identity": False}, absgrad=absgrad)
        views = load_views(rec, mapping_project["images"], select_images(rec), None, conf.holdout_every)
        trainer = Trainer(conf, views, rec, tmp_path / str(absgrad), {})
        trainer.step(0)
        stats[absgrad] = trainer.density.grad_sum.clone()
    seen = stats[False] > 0
    assert seen.any() and (stats[True][seen] >= stats[False][seen] * (1 - 1e-5)).all()
    assert float(stats[True].sum()) > 1.05 * float(stats[False].sum())


def test_splatmap_rejects_other_format_versions(built_map, tmp_path):
    out, _ = built_map
    copy = tmp_path / "old_map"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("checkpoints", "masks"))
    info = json.loads((copy / "map.json").read_text())
    info["format_version"] = FORMAT_VERSION + 1
    (copy / "map.json").write_text(json.dumps(info))
    with pytest.raises(InputError, match="format version"):
        SplatMap.load(copy)
    with pytest.raises(InputError, match="not a map directory"):
        SplatMap.load(tmp_path)
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=8, height=8, params=[8, 4, 4, 0.1])
    with pytest.raises(InputError, match="pinhole"):
        SplatMap.load(out).render(np.eye(4), camera)


def test_resume_after_interruption_matches_uninterrupted_run(built_map, mapping_project, gt_masks, tmp_path,
                                                            monkeypatch):
    reference, _ = built_map
    out = tmp_path / "map"
    step = Trainer.step

    def ctrl_c(self, it):
        if it == 37:  # after identities started (24) and a checkpoint (20), inside the densification window
            os.kill(os.getpid(), signal.SIGINT)  # deferred: iteration 37 completes and is checkpointed
        return step(self, it)

    monkeypatch.setattr(Trainer, "step", ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3, **FAST)
    assert torch.load(out / "checkpoints/last.pt", weights_only=True)["iteration"] == 38
    assert not (out / "map.json").exists()

    def crash(self, it):
        if it == 45:  # an interrupt inside an iteration: nothing saved, the checkpoint of iteration 40 stays
            raise KeyboardInterrupt
        return step(self, it)

    monkeypatch.setattr(Trainer, "step", crash)
    with pytest.raises(KeyboardInterrupt):
        main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3, resume=True, **FAST)
    assert torch.load(out / "checkpoints/last.pt", weights_only=True)["iteration"] == 40
    monkeypatch.setattr(Trainer, "step", step)
    with pytest.raises(InputError, match="already holds a map"):
        main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3, **FAST)
    with pytest.raises(InputError, match="different settings"):
        main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=4, resume=True, **FAST)
    main(mapping_project["colmap"], mapping_project["images"], out, preset="cpu", seed=3, resume=True, **FAST)
    assert (out / "splats.ply").read_bytes() == (reference / "splats.ply").read_bytes()
    assert (out / "instances.json").read_text() == (reference / "instances.json").read_text()


def test_instance_masks_from_tracks_and_from_rendered_depth(mapping_project, tmp_path):
    """The default segmenter + track association gives ids that agree across views; views without tracks get
    the same ids through rendered-depth pseudo observations."""
    from sgloc_colmap.mapping.masks import build_instance_masks, load_masks, save_masks
    from sgloc_colmap.segmentation import matched_miou_views

    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    views = load_views(rec, mapping_project["images"], select_images(rec), None, 8)
    scene = build_scene(np.random.default_rng(0))

    def true_depth(view):
        n = len(scene["means"])
        quats = torch.zeros(n, 4)
        quats[:, 0] = 1
        depth, _, _ = rasterize(scene["means"], quats, scene["scales"], torch.full((n,), 0.9), scene["rgb"],
                                view.viewmat()[None], view.K()[None], view.width, view.height, render_mode="ED")
        return depth[0, ..., 0].numpy()

    gts = [mapping_project["gt"][v.name] for v in views]
    tracked = build_instance_masks(views, rec, make_segmenter(), true_depth, min_tracked=20)
    assert set(tracked) == {v.name for v in views}
    assert matched_miou_views([tracked[v.name] for v in views], gts) > 0.5
    # Two views lose their tracks: they are tied to the others through their rendered depth.
    for image_id in (3, 6):
        image = rec.images[image_id]
        for idx in [k for k, p in enumerate(image.points2D) if p.has_point3D()]:
            rec.delete_observation(image_id, idx)
    pseudo = build_instance_masks(views, rec, make_segmenter(), true_depth, min_tracked=20)
    assert matched_miou_views([pseudo[v.name] for v in views], gts) > 0.5
    assert matched_miou_views([pseudo["view_02.png"], pseudo["view_05.png"]], [gts[2], gts[5]]) > 0.5
    save_masks(tmp_path, tracked, views)
    loaded = load_masks(tmp_path, [v.name for v in views])
    assert all(np.array_equal(loaded[name], tracked[name]) for name in tracked)
    assert (tmp_path / "preview" / "view_00.png").is_file() and load_masks(tmp_path, ["nope.png"]) is None


# --- bad input: an InputError before any training ------------------------------------------------------

@pytest.fixture
def no_training(monkeypatch):
    def fail(self):
        raise AssertionError("training started on bad input")
    monkeypatch.setattr(Trainer, "train", fail)


def _copy_project(mapping_project: dict, root: Path) -> dict:
    shutil.copytree(mapping_project["images"], root / "images")
    shutil.copytree(mapping_project["colmap"], root / "sparse")
    return {"colmap": root / "sparse", "images": root / "images"}


def _edit_model(path: Path, edit) -> None:
    rec = pycolmap.Reconstruction(path)
    edit(rec)
    rec.write_text(path)


def test_bad_input_is_rejected_before_training(mapping_project, tmp_path, no_training):
    p = _copy_project(mapping_project, tmp_path)
    out = tmp_path / "out"
    run = lambda **kw: main(p["colmap"], p["images"], out, **{"preset": "cpu", **kw})  # noqa: E731

    with pytest.raises(InputError, match="not a COLMAP model"):
        main(tmp_path, p["images"], out)
    with pytest.raises(InputError, match="either --every or --image-list"):
        run(every=2, image_list=tmp_path / "list.txt")
    (tmp_path / "list.txt").write_text("view_01.png\nnot_there.png\n")
    with pytest.raises(InputError, match="not registered"):
        run(image_list=tmp_path / "list.txt")
    with pytest.raises(InputError, match="unknown mapping preset"):
        run(preset="tpu")
    (p["images"] / "view_03.png").rename(tmp_path / "moved.png")
    with pytest.raises(InputError, match="missing: view_03.png"):
        run()
    (p["images"] / "view_03.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match="cannot decode"):
        run()
    (tmp_path / "moved.png").rename(p["images"] / "view_03.png")
    (out / "checkpoints").mkdir(parents=True)
    with pytest.raises(InputError, match="already holds a map"):
        run()
    with pytest.raises(InputError, match="not both"):
        run(resume=True, overwrite=True)
    with pytest.raises(InputError, match="nothing to resume"):
        run(resume=True)
    assert (out / "checkpoints").is_dir()  # nothing was deleted on bad input

    def fisheye(rec):
        rec.cameras[2] = pycolmap.Camera(model="OPENCV_FISHEYE", width=WIDTH, height=HEIGHT,
                                         params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2, 0, 0, 0, 0], camera_id=2)
    _edit_model(p["colmap"], fisheye)
    with pytest.raises(InputError, match="camera model OPENCV_FISHEYE is not supported"):
        run(overwrite=True)
    _edit_model(p["colmap"], lambda rec: [rec.delete_point3D(i) for i in list(rec.points3D)])
    with pytest.raises(InputError, match="no 3D points"):
        run(overwrite=True)


def test_cli_arguments_reach_main(mapping_project, monkeypatch):
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    seen = {}
    monkeypatch.setattr("sgloc_colmap.mapping.pipeline.main", lambda *a: seen.setdefault("args", a))
    args = parser.parse_args(["--colmap", "m", "--images", "i", "--out", "o", "--preset", "cpu", "--max-side", "320",
                              "--iterations", "7", "--every", "2", "--seed", "5", "--resume"])
    run_from_args(args)
    assert seen["args"] == (Path("m"), Path("i"), Path("o"), "cpu", 320, 7, 2, None, 5, True, False)
    with pytest.raises(SystemExit):
        parser.parse_args(["--colmap", "m", "--images", "i", "--out", "o", "--every", "2", "--image-list", "l"])


def test_views_are_undistorted_and_scaled(mapping_project, tmp_path):
    p = _copy_project(mapping_project, tmp_path)

    def distort(rec):
        rec.cameras[1] = pycolmap.Camera(model="SIMPLE_RADIAL", width=WIDTH, height=HEIGHT,
                                         params=[FOCAL, WIDTH / 2, HEIGHT / 2, 0.05], camera_id=1)
    _edit_model(p["colmap"], distort)
    rec = pycolmap.Reconstruction(p["colmap"])
    views = load_views(rec, p["images"], select_images(rec, every=3), 32, 8)
    assert [v.name for v in views] == ["view_00.png", "view_03.png", "view_06.png", "view_09.png"]
    assert [v.heldout for v in views] == [True, False, False, False]
    assert not any(v.heldout for v in load_views(rec, p["images"], select_images(rec, every=3), 32, 0))
    for view in views:
        assert view.camera.model.name == "PINHOLE" and max(view.width, view.height) == 32
        assert view.image.shape == (view.height, view.width, 3) and view.image.dtype == torch.uint8
    assert views[1].camera.focal_length_x == pytest.approx(FOCAL / 2, rel=1e-3)
    assert cv2.imread(str(p["images"] / "view_00.png")).shape[:2] == (HEIGHT, WIDTH)


def test_a_run_sized_by_its_views_trains_that_many_iterations_a_training_view(mapping_project, tmp_path):
    rec = pycolmap.Reconstruction(mapping_project["colmap"])
    conf = make_conf("cpu", **{**FAST, "identity": False}, iterations_per_view=2, min_iterations=5)
    views = load_views(rec, mapping_project["images"], select_images(rec), None, conf.holdout_every)
    trainer = Trainer(conf, views, rec, tmp_path, {})
    train = len(trainer.train_views)
    assert 5 < 2 * train < FAST["iterations"] and len(trainer.heldout_views) > 0  # held-out views are not counted
    assert trainer.conf == conf.for_views(train) and trainer.conf.iterations == 2 * train
    scale = FAST["iterations"] / (2 * train)  # the shorter run's longer steps, in its optimizer
    lrs = trainer.model.optimizer.lr
    assert lrs["opacities"] == pytest.approx(conf.opacity_lr * scale)
    assert lrs["sh0"] == pytest.approx(conf.feature_lr * scale)
    assert trainer.model.update_lr(0) == pytest.approx(conf.position_lr_init * scale * trainer.model.extent)
    assert trainer.conf.densify_every_iterations == -(-FAST["densify_every_iterations"] * 2 * train
                                                       // FAST["iterations"])
    trainer.train()
    assert trainer.iteration == 2 * train


def test_coarse_iterations_train_at_the_coarse_resolution(mapping_project, tmp_path, monkeypatch):
    p = _copy_project(mapping_project, tmp_path)
    folder = write_depth_maps(p)
    rec = pycolmap.Reconstruction(p["colmap"])
    conf = make_conf("cpu", **{**FAST, "identity": False}, coarse_until_fraction=0.5, coarse_scale=0.5)
    views = load_views(rec, p["images"], select_images(rec), None, conf.holdout_every, folder)
    trainer = Trainer(conf, views, rec, tmp_path / "map", {})
    for view in trainer.train_views:
        small = trainer.coarse_views[view.name]
        assert (small.width, small.height) == (round(view.width / 2), round(view.height / 2))
        assert small.image.shape == (small.height, small.width, 3) and small.depth.shape == small.image.shape[:2]
        assert torch.allclose(small.K()[:2], view.K()[:2] / 2)  # COLMAP's pixel convention: centres scale too
        mean = view.image.double().reshape(small.height, 2, small.width, 2, 3).mean((1, 3))
        assert (small.image.double() - mean).abs().max() <= 1.0  # area averaging
    sizes, radii = [], []
    render = trainer_module.render
    accumulate = trainer.density.accumulate

    def recording_render(splats, viewmat, K, width, height, *args, **kwargs):
        sizes.append((width, height))
        return render(splats, viewmat, K, width, height, *args, **kwargs)

    def recording_accumulate(meta, ids, absgrad=False, pixel_scale=1.0):
        radii.append((float(meta["radii"].max()), pixel_scale))
        accumulate(meta, ids, absgrad, pixel_scale)

    psnr_before = trainer.evaluate(trainer.train_views)["psnr"]
    monkeypatch.setattr(trainer_module, "render", recording_render)
    monkeypatch.setattr(trainer.density, "accumulate", recording_accumulate)
    trainer.train()
    half = trainer.conf.at(0.5)
    assert len(sizes) == trainer.conf.iterations
    assert sizes[:half] == [(round(WIDTH / 2), round(HEIGHT / 2))] * half and set(sizes[half:]) == {(WIDTH, HEIGHT)}
    assert {scale for _, scale in radii[:half]} == {WIDTH / round(WIDTH / 2)} and radii[-1][1] == 1.0
    assert trainer.evaluate(trainer.train_views)["psnr"] > psnr_before + 3.0
