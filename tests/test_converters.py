from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from data_tools import seven_scenes, synthetic_scene, twelve_scenes
from data_tools.rgbd_model import DepthModelConf, RGBDFrame, project, read_depth, transform, write_depth_maps
from recipes.colmap_project import posed_subset
from sgloc_colmap.io import load_reconstruction, matrix_from_rigid, parse_image_list, write_poses
from sgloc_colmap.io.depth_maps import depth_map_path, read_depth_map
from sgloc_colmap.io.poses import rigid_from_matrix

from .conftest import shared_dataset

FAST = DepthModelConf(stride=6, max_points=20_000)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synthetic")
    synthetic_scene.main(out, layout="both", num_train_seqs=2, num_test_seqs=1, frames_per_seq=6,
                         width=160, height=120, seed=3, supersample=1)
    return out


def assert_gt_poses_survive(model: pycolmap.Reconstruction, scene_dir: Path, atol: float = 1e-6) -> None:
    for image in model.images.values():
        pose_file = scene_dir / image.name.replace(".color.png", ".pose.txt").replace(".color.jpg", ".pose.txt")
        world_from_cam = np.loadtxt(pose_file)
        np.testing.assert_allclose(np.linalg.inv(matrix_from_rigid(image.cam_from_world())), world_from_cam, atol=atol)


def depth_agreement(model: pycolmap.Reconstruction, scene_dir: Path, frame_name: str, camera: pycolmap.Camera) -> float:
    """Fraction of the model's 3D points visible in a (held-out) frame whose depth agrees within 3%."""
    xyz = np.array([p.xyz for p in model.points3D.values()])
    stem = frame_name.split(".color.")[0]
    world_from_cam = np.loadtxt(scene_dir / f"{stem}.pose.txt")
    depth = read_depth(scene_dir / f"{stem}.depth.png", 1000.0, 10.0)
    points = transform(np.linalg.inv(world_from_cam), xyz)
    uv = project(points, camera.calibration_matrix())
    h, w = depth.shape
    ok = (points[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    measured = depth[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
    valid = measured > 0
    assert valid.sum() > 50, "too few model points fall into the held-out frame"
    return float(np.mean(np.abs(measured[valid] - points[ok, 2][valid]) < 0.03 * measured[valid]))


def test_seven_scenes_layout(generated, tmp_path):
    scene = generated / "7scenes"
    stats = seven_scenes.main(scene, tmp_path / "out", conf=FAST)
    assert (stats.num_train, stats.num_test, stats.skipped) == (12, 6, {})
    model = load_reconstruction(tmp_path / "out" / "sfm")
    names = sorted(im.name for im in model.images.values())
    assert names[0] == "seq-01/frame-000000.color.png" and len(names) == 12
    assert_gt_poses_survive(model, scene)
    assert model.num_points3D() > 500
    assert min(p.track.length() for p in model.points3D.values()) >= 2
    queries = parse_image_list(tmp_path / "out" / "queries_with_intrinsics.txt", with_intrinsics=True)
    assert [n for n, _ in queries] == parse_image_list(tmp_path / "out" / "list_test.txt")
    assert queries[0][0] == "seq-03/frame-000000.color.png"
    camera = queries[0][1]
    assert camera.model.name == "SIMPLE_PINHOLE"
    np.testing.assert_allclose(camera.params, [525 / 4, 80, 60])  # 7-Scenes convention scaled to 160x120
    gt = load_reconstruction(tmp_path / "out" / "gt")
    assert gt.num_images() == 18
    assert_gt_poses_survive(gt, scene)
    # Points from the training depth agree with a test frame's depth: poses, intrinsics and pixel
    # conventions are consistent end to end.
    assert depth_agreement(model, scene, queries[0][0], camera) > 0.9


def test_seven_scenes_bad_frames_and_pgt(generated, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(generated / "7scenes", scene)
    (scene / "seq-01" / "frame-000001.pose.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (scene / "seq-01" / "frame-000002.color.png").unlink()
    (scene / "seq-02" / "frame-000003.color.png").write_bytes(b"broken")
    (scene / "seq-02" / "frame-000004.pose.txt").write_text("1 0 0\n")
    # A pseudo-GT file overrides one frame's pose and focal length.
    new_pose = rigid_from_matrix(np.array([[0, -1, 0, 0.1], [1, 0, 0, 0.2], [0, 0, 1, 0.3], [0, 0, 0, 1.0]]))
    write_poses(tmp_path / "pgt.txt", {"seq-03/frame-000000.color.png": new_pose}, prepend_camera_name=True)
    with open(tmp_path / "pgt.txt") as f:
        line = f.read().strip() + " 130.0\n"
    (tmp_path / "pgt.txt").write_text(line)
    stats = seven_scenes.main(scene, tmp_path / "out", pgt=[tmp_path / "pgt.txt"], conf=FAST)
    assert stats.num_train == 8
    assert stats.skipped == {
        "pose contains NaN or INF": 1, "colour image missing": 1, "colour image unreadable": 1,
        "expected a 4x4 matrix, got shape (3,)": 1,
    }
    gt = load_reconstruction(tmp_path / "out" / "gt")
    image = gt.find_image_with_name("seq-03/frame-000000.color.png")
    np.testing.assert_allclose(matrix_from_rigid(image.cam_from_world()), matrix_from_rigid(new_pose), atol=1e-12)
    assert image.camera.params[0] == 130.0


def depth_map_agreement(depth_dir: Path, model: pycolmap.Reconstruction, xyz: np.ndarray) -> float:
    """Fraction of the world points ``xyz`` [P, 3] in view of the model's images whose depth maps (``depth_dir``,
    at their own resolution) agree with the points' depth within 3%."""
    agree = []
    for image in model.images.values():
        depth = read_depth_map(depth_map_path(depth_dir, image.name))
        camera = pycolmap.Camera(image.camera.todict())
        camera.rescale(depth.shape[1], depth.shape[0])
        points = transform(matrix_from_rigid(image.cam_from_world()), xyz)
        points = points[points[:, 2] > 0.1]
        uv = camera.img_from_cam(points)
        h, w = depth.shape
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        measured = depth[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
        valid = measured > 0
        agree.append(np.abs(measured[valid] - points[ok, 2][valid]) < 0.03 * measured[valid])
    return float(np.mean(np.concatenate(agree)))


def test_seven_scenes_depth_maps_reach_the_colour_camera(generated, tmp_path):
    scene = generated / "7scenes"
    seven_scenes.main(scene, tmp_path / "out", conf=FAST, depth_maps=True)
    folder = tmp_path / "out" / "stereo" / "depth_maps"
    model = load_reconstruction(tmp_path / "out" / "sfm")
    assert sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*.geometric.bin")) == sorted(
        f"{im.name}.geometric.bin" for im in model.images.values())
    xyz = np.array([p.xyz for p in model.points3D.values()])
    assert depth_map_agreement(folder, model, xyz) > 0.85  # the rest: points hidden behind others in a frame
    # A model whose colour cameras sit elsewhere than the dataset's (depth-camera) poses: the depth reaches them
    # through both poses, and still agrees with the world's points.
    moved = load_reconstruction(tmp_path / "out" / "sfm")
    turn = cv2.Rodrigues(np.array([0.0, 0.08, 0.02]))[0]
    offset = np.eye(4)
    offset[:3, :3], offset[:3, 3] = turn, [0.05, 0.0, -0.3]
    for image in moved.images.values():
        cam_from_world = offset @ matrix_from_rigid(image.cam_from_world())
        moved.frames[image.frame_id].rig_from_world = rigid_from_matrix(cam_from_world)
    (tmp_path / "moved").mkdir()
    moved.write_binary(tmp_path / "moved")
    folder = seven_scenes.write_model_depth_maps(scene, tmp_path / "moved", tmp_path / "moved_out")
    moved = load_reconstruction(tmp_path / "moved")
    assert depth_map_agreement(folder, moved, xyz) > 0.85
    # as if depth and colour were registered: the depth lands in the moved cameras unmoved, and disagrees
    frames = [RGBDFrame(im.name, scene / im.name, scene / im.name.replace(".color.png", ".depth.png"),
                        matrix_from_rigid(im.cam_from_world()), im.camera) for im in moved.images.values()]
    depth_K = seven_scenes.read_intrinsics_file(scene / seven_scenes.DEPTH_INTRINSICS)
    depth_K = seven_scenes.default_depth_intrinsics(frames[0].depth_path) if depth_K is None else depth_K
    unmoved = write_depth_maps(tmp_path / "unmoved", frames, depth_K, DepthModelConf())
    assert depth_map_agreement(unmoved, moved, xyz) < 0.5
    with pytest.raises(ValueError, match="no image of the model has a depth frame"):
        seven_scenes.write_model_depth_maps(tmp_path / "out", tmp_path / "moved", tmp_path / "o")


def test_seven_scenes_holdout_and_errors(generated, tmp_path):
    stats = seven_scenes.main(generated / "7scenes", tmp_path / "out", holdout_every=3, frame_step=2, conf=FAST)
    assert stats.num_test == 6 + 4 and stats.num_train == 4
    with pytest.raises(ValueError, match="no seq-XX folders"):
        seven_scenes.main(tmp_path, tmp_path / "o")


def test_twelve_scenes_layout(generated, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(generated / "12scenes", scene)
    # 12-Scenes marks tracking failures with INF poses.
    (scene / "data" / "frame-000008.pose.txt").write_text("inf inf inf inf\n" * 4)
    stats = twelve_scenes.main(scene, tmp_path / "out", conf=FAST, depth_maps=True)
    assert stats.num_test == 6 and stats.num_train == 11 and stats.skipped == {"pose contains NaN or INF": 1}
    model = load_reconstruction(tmp_path / "out" / "sfm")
    assert_gt_poses_survive(model, scene)
    xyz = np.array([p.xyz for p in model.points3D.values()])
    assert depth_map_agreement(tmp_path / "out" / "stereo" / "depth_maps", model, xyz) > 0.85
    queries = parse_image_list(tmp_path / "out" / "queries_with_intrinsics.txt", with_intrinsics=True)
    assert queries[0][0] == "data/frame-000000.color.jpg"  # sequence0 is the test set
    assert queries[0][1].model.name == "PINHOLE"
    np.testing.assert_allclose(queries[0][1].params, [131.25, 131.25, 80, 60])
    assert depth_agreement(model, scene, queries[0][0], queries[0][1]) > 0.9
    (scene / "split.txt").write_text("sequence0 frames=6\n")
    with pytest.raises(ValueError, match=r"split.txt:1: expected 'sequenceN \[frames=N\]"):
        twelve_scenes.main(scene, tmp_path / "out2")


def test_real_7scenes_frames(tmp_path):
    scene = shared_dataset("7scenes_redkitchen")
    stats = seven_scenes.main(scene, tmp_path / "out", holdout_every=50, frame_step=20, conf=FAST)
    assert stats.num_test == 10 and stats.num_train == 25 and stats.skipped == {}
    model = load_reconstruction(tmp_path / "out" / "sfm")
    assert all(im.name.endswith(".color.jpg") for im in model.images.values())
    # The dataset's rotations are orthonormal to ~1e-4 only; COLMAP stores the nearest rotation.
    assert_gt_poses_survive(model, scene, atol=5e-4)
    camera = model.images[1].camera
    np.testing.assert_allclose(camera.params, [525, 320, 240])
    assert model.num_points3D() > 5000 and model.compute_mean_track_length() > 3
    # The dataset's colour is not registered to its depth: depth agreement is checked with the depth camera.
    depth_camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[585, 320, 240])
    name = parse_image_list(tmp_path / "out" / "list_test.txt")[0]
    assert depth_agreement(model, scene, name, depth_camera) > 0.8
    image = cv2.imread(str(scene / name))
    assert image.shape == (480, 640, 3)


def test_real_7scenes_depth_maps_for_the_sfm_pseudo_ground_truth(tmp_path):
    scene = shared_dataset("7scenes_redkitchen")
    model = load_reconstruction(scene / "sfm_pgt")
    names = sorted(im.name for im in model.images.values())[::20]
    (tmp_path / "model").mkdir()
    posed_subset(model, set(names)).write_binary(tmp_path / "model")
    folder = seven_scenes.write_model_depth_maps(scene, tmp_path / "model", tmp_path / "out")
    # The Kinect depth, moved into the SfM colour cameras through the dataset's depth-camera poses, agrees with the
    # SfM points to a few percent (docs/benchmarks.md: 6% median relative error over the 80 mapping frames).
    errors = []
    for name in names:
        image = model.find_image_with_name(name)
        depth = read_depth_map(depth_map_path(folder, image.name))
        assert depth.shape == (480, 640) and (depth > 0).mean() > 0.5
        xy = np.array([p.xy for p in image.points2D if p.has_point3D()])
        z = transform(matrix_from_rigid(image.cam_from_world()),
                      np.array([model.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()]))[:, 2]
        measured = depth[xy[:, 1].astype(int), xy[:, 0].astype(int)]
        errors.append(np.abs(measured - z)[measured > 0] / z[measured > 0])
    assert np.median(np.concatenate(errors)) < 0.08
