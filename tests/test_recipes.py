"""Tests for the recipes (recipes/), their step-skipping, and the hloc-style baseline (benchmarks/hloc_baseline.py)."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pycolmap
import pytest

import sgloc_colmap
from recipes import colmap_project, seven_scenes, steps, twelve_scenes
from sgloc_colmap.errors import InputError
from sgloc_colmap.io import load_reconstruction, parse_image_list, registered_images, write_image_list, write_poses

from .conftest import shared_dataset

ROOT = Path(__file__).resolve().parents[1]


def load_baseline():
    """The hloc-style baseline module of the benchmarks."""
    from benchmarks import hloc_baseline

    return hloc_baseline


def parse(module, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return parser.parse_args(argv)


def posed_model(num_images: int = 6) -> pycolmap.Reconstruction:
    """Cameras on a line looking down +z, one shared PINHOLE camera, no points."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=64, height=48,
                                                    params=[50.0, 50.0, 32.0, 24.0], camera_id=1))
    for i in range(num_images):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([-0.1 * i, 0.0, 0.0]))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"im{i:02d}.png", camera_id=1, image_id=i + 1), pose)
    return rec


# --- argument parsing -------------------------------------------------------------------------------------------

def test_recipe_arguments(tmp_path):
    args = parse(seven_scenes, ["--dataset", "7s", "--outputs", "out", "--scenes", "chess", "fire",
                                "--max-queries", "20", "--refine", "icomma", "--iterations", "500"])
    assert args.scenes == ["chess", "fire"] and args.max_queries == 20 and args.refine == "icomma"
    assert args.iterations == 500 and args.preset == "cpu" and args.topk is None and args.pgt is None
    args = parse(twelve_scenes, ["--dataset", "12s", "--outputs", "out", "--frame-step", "10"])
    assert args.frame_step == 10 and args.scenes is None and args.refine == "pnp"
    args = parse(colmap_project, ["--model", "m", "--images", "i", "--outputs", "o", "--holdout-every", "2",
                                  "--holdout-offset", "1"])
    assert (args.holdout_every, args.holdout_offset, args.query_images) == (2, 1, None)
    for bad in (["--holdout-every", "2", "--query-images", "q"], [], ["--holdout-every", "2", "--refine", "x"]):
        with pytest.raises(SystemExit):
            parse(colmap_project, ["--model", "m", "--images", "i", "--outputs", "o", *bad])


def test_scene_discovery(tmp_path):
    for scene in ("chess", "fire"):
        (tmp_path / "7s" / scene / "seq-01").mkdir(parents=True)
    (tmp_path / "7s" / "notes").mkdir()
    assert seven_scenes.find_scenes(tmp_path / "7s", None) == ["chess", "fire"]
    with pytest.raises(InputError, match="not found"):
        seven_scenes.find_scenes(tmp_path / "7s", ["heads"])
    for scene in ("apt1/kitchen", "office2/5a"):
        (tmp_path / "12s" / scene).mkdir(parents=True)
        (tmp_path / "12s" / scene / "info.txt").write_text("m_depthShift = 1000\n")
    assert twelve_scenes.find_scenes(tmp_path / "12s", None) == ["apt1/kitchen", "office2/5a"]
    with pytest.raises(InputError, match="no 12-Scenes scene"):
        twelve_scenes.find_scenes(tmp_path / "7s", None)


# --- holding queries out of a COLMAP project ---------------------------------------------------------------------

def test_holdout_and_posed_subset():
    model = posed_model(6)
    assert colmap_project.holdout_names(model, 2, 1) == ["im01.png", "im03.png", "im05.png"]
    with pytest.raises(InputError):
        colmap_project.holdout_names(model, 2, 2)
    subset = colmap_project.posed_subset(model, {"im00.png", "im02.png"})
    assert sorted(im.name for im in registered_images(subset)) == ["im00.png", "im02.png"]
    assert subset.num_points3D() == 0
    image = subset.find_image_with_name("im02.png")
    np.testing.assert_allclose(image.cam_from_world().translation, [-0.2, 0.0, 0.0])
    assert image.camera.params.tolist() == [50.0, 50.0, 32.0, 24.0]


def test_split_project_holds_queries_out_and_skips_done_steps(tmp_path, monkeypatch):
    model_dir = tmp_path / "model"
    model_dir.mkdir()
    posed_model(6).write_text(model_dir)
    calls = []

    def fake_triangulate(posed, image_dir, out_dir, conf="disk+lightglue", max_side=None, num_neighbors=10):
        calls.append(sorted(im.name for im in registered_images(load_reconstruction(posed))))
        out_dir.mkdir(parents=True)
        (out_dir / "points3D.txt").write_text("")
        return out_dir

    monkeypatch.setattr(steps, "triangulate", fake_triangulate)
    queries = ["im01.png", "im04.png"]
    project = colmap_project.split_project(model_dir, tmp_path / "images", tmp_path / "out", queries)
    assert calls == [["im00.png", "im02.png", "im03.png", "im05.png"]]  # no query shapes the map
    assert [name for name, _ in parse_image_list(project.queries, with_intrinsics=True)] == queries
    assert parse_image_list(project.list_test) == queries and project.gt == model_dir
    colmap_project.split_project(model_dir, tmp_path / "images", tmp_path / "out", queries)
    assert len(calls) == 1  # the triangulated model exists: skipped
    with pytest.raises(InputError, match="not registered"):
        colmap_project.split_project(model_dir, tmp_path / "images", tmp_path / "out2", ["nope.png"])


# --- step skipping -----------------------------------------------------------------------------------------------

def test_build_map_resumes_and_skips_what_exists(tmp_path, monkeypatch):
    import sgloc_colmap.build_map as sgloc_map

    calls = []
    monkeypatch.setattr(sgloc_map, "main", lambda *a, **k: calls.append((k["resume"], k["overwrite"])))
    map_dir = tmp_path / "map"
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert calls == [(False, False)]
    map_dir.mkdir()
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert calls[-1] == (False, True)  # a folder without a checkpoint: start again
    (map_dir / "checkpoints").mkdir(parents=True)
    (map_dir / "checkpoints" / "last.pt").write_bytes(b"")
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert calls[-1] == (True, False)  # an interrupted map resumes from its checkpoint
    (map_dir / "map.json").write_text("{}")
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert calls[-1] == (True, False)  # splats done, submaps missing: resume after the splats
    (map_dir / steps.SUBMAPS_DONE).parent.mkdir(parents=True, exist_ok=True)
    (map_dir / steps.SUBMAPS_DONE).write_text("{}")
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert len(calls) == 5 and calls[-1] == (True, False)  # the localizer's renders missing: resume for them
    (map_dir / steps.VIEWS_DONE).parent.mkdir(parents=True)
    (map_dir / steps.VIEWS_DONE).write_text("{}")
    steps.build_map(tmp_path / "sfm", tmp_path / "images", map_dir)
    assert len(calls) == 5  # complete: skipped


def test_build_map_overrides_win_over_its_own_arguments(tmp_path, monkeypatch):
    import sgloc_colmap.build_map as sgloc_map

    calls = []
    monkeypatch.setattr(sgloc_map, "main", lambda *a, **k: calls.append(k))
    steps.build_map(tmp_path / "sfm", tmp_path / "images", tmp_path / "map", iterations=1000, max_side=384,
                    overrides={"max_side": 640, "lambda_depth": 0.1})
    assert (calls[0]["max_side"], calls[0]["iterations"], calls[0]["lambda_depth"]) == (640, 1000, 0.1)


def test_localize_resumes_partial_results_and_skips_complete_ones(tmp_path, monkeypatch):
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[50.0, 32.0, 24.0])
    queries = tmp_path / "queries.txt"
    write_image_list(queries, [("seq-01/a.png", camera), ("seq-01/b.png", camera)])
    results = tmp_path / "results.txt"
    calls = []

    class FakeLocalizeSfm:
        @staticmethod
        def main(**kwargs):
            calls.append(kwargs)
            write_poses(kwargs["results"], {"seq-01/a.png": pycolmap.Rigid3d(), "seq-01/b.png": pycolmap.Rigid3d()})

    monkeypatch.setattr(sgloc_colmap, "localize_sfm", FakeLocalizeSfm, raising=False)
    write_poses(results, {"seq-01/a.png": pycolmap.Rigid3d()})  # an interrupted run: one query done
    assert not steps.is_complete(results, queries)
    steps.localize(tmp_path / "map", queries, tmp_path / "images", results, refine="icomma", topk=3)
    assert len(calls) == 1 and calls[0]["resume"] and calls[0]["refine"] == "icomma" and calls[0]["topk"] == 3
    assert calls[0]["features"] is None and calls[0]["matches"] is None
    assert steps.is_complete(results, queries)
    steps.localize(tmp_path / "map", queries, tmp_path / "images", results)
    assert len(calls) == 1  # complete: skipped


# --- the hloc-style baseline ------------------------------------------------------------------------------------

def test_baseline_association_and_pnp():
    baseline = load_baseline()
    rng = np.random.default_rng(0)
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[500.0, 320.0, 240.0, -0.02])
    true = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.05, -0.1, 0.02])), np.array([0.3, -0.1, 0.5]))
    world = rng.uniform([-2, -2, 3], [2, 2, 6], (200, 3))
    pixels = camera.img_from_cam(np.array([true * p for p in world]))
    ret = baseline.estimate_pose(pixels + rng.normal(0, 0.5, pixels.shape), world, camera, max_error=4.0)
    assert ret is not None and ret["num_inliers"] > 190
    np.testing.assert_allclose(ret["cam_from_world"].translation, true.translation, atol=0.02)
    assert baseline.estimate_pose(pixels[:3], world[:3], camera, 4.0) is None
    image = pycolmap.Image(name="a.png", camera_id=1, image_id=1, keypoints=pixels[:5])
    for i in (1, 3):
        image.points2D[i].point3D_id = 10 + i
    keypoints = np.array([pixels[1] + 0.1, pixels[2], pixels[3], [1.0, 1.0]])
    ids = baseline.associate_points3D(keypoints, image, baseline.ASSOCIATION_TOLERANCE)
    assert ids.tolist() == [11, -1, 13, -1]
    assert baseline.associate_points3D(keypoints, image, 0.05).tolist() == [-1, -1, 13, -1]


@pytest.mark.slow
def test_baseline_localizes_a_held_out_photo(tmp_path):
    """Triangulate three herzjesu views (known poses), localize a view between two of them."""
    from data_tools import triangulation

    herzjesu = shared_dataset("herzjesu_p8")
    baseline = load_baseline()
    gt = load_reconstruction(herzjesu / "gt")
    (tmp_path / "posed").mkdir()
    colmap_project.posed_subset(gt, {"0002.jpg", "0004.jpg", "0006.jpg"}).write_text(tmp_path / "posed")
    triangulation.main(tmp_path / "posed", herzjesu / "images", tmp_path / "tri", num_neighbors=2)
    query = gt.find_image_with_name("0003.jpg")
    loc = baseline.Baseline(tmp_path / "tri", herzjesu / "images", cache=tmp_path / "ref.pkl")
    out = loc.localize(herzjesu / "images" / "0003.jpg", query.camera, ["0002.jpg", "0004.jpg"])
    assert out["success"] and out["num_inliers"] > 100
    assert set(out["timings"]) == {"extract", "match", "pnp", "total"}
    error_m = np.linalg.norm(out["cam_from_world"].inverse().translation - query.projection_center())
    assert error_m < 0.1  # herzjesu is ~10 m across
    assert (tmp_path / "ref.pkl").is_file()
