from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from sgloc_colmap.errors import InputError
from sgloc_colmap.evaluate import evaluate, pose_errors
from sgloc_colmap.evaluate import main as evaluate_main
from sgloc_colmap.io import rigid_from_matrix, write_image_list, write_poses


def perturb(pose: pycolmap.Rigid3d, dist: float, angle_deg: float, rng: np.random.Generator) -> pycolmap.Rigid3d:
    """Move the camera centre by exactly ``dist`` and rotate the camera by exactly ``angle_deg``."""
    axis = rng.normal(size=3)
    delta = Rotation.from_rotvec(np.deg2rad(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
    direction = rng.normal(size=3)
    center = pose.inverse().translation + dist * direction / np.linalg.norm(direction)
    rot = delta @ pose.rotation.matrix()
    mat = np.eye(4)
    mat[:3, :3], mat[:3, 3] = rot, -rot @ center
    return rigid_from_matrix(mat)


@pytest.fixture
def gt_model(tmp_path):
    rng = np.random.default_rng(0)
    model = pycolmap.Reconstruction()
    for i in range(1, 11):
        camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[50, 32, 24], camera_id=i)
        model.add_camera_with_trivial_rig(camera)
        pose = rigid_from_matrix(np.block([[Rotation.random(random_state=i).as_matrix(), rng.normal(size=(3, 1))],
                                           [np.zeros((1, 3)), 1]]))
        image = pycolmap.Image(name=f"seq-01/frame-{i:06d}.color.png", camera_id=i, image_id=i)
        model.add_image_with_trivial_frame(image, pose)
    path = tmp_path / "gt"
    path.mkdir()
    model.write_text(path)
    return path, model


def test_errors_of_known_perturbations(gt_model, tmp_path):
    path, model = gt_model
    rng = np.random.default_rng(1)
    images = sorted(model.images.values(), key=lambda im: im.name)
    offsets = [(0.005 * (k + 1), 0.4 * (k + 1)) for k in range(len(images))]  # 0.5..5 cm, 0.4..4 deg
    estimates = {im.name: perturb(im.cam_from_world(), d, a, rng) for im, (d, a) in zip(images, offsets)}
    for im, (d, a) in zip(images, offsets):
        e_t, e_r = pose_errors(estimates[im.name], im.cam_from_world())
        assert e_t == pytest.approx(d, abs=1e-9) and e_r == pytest.approx(a, abs=1e-6)

    del estimates[images[-1].name]  # one query not localized: counts as inf / 180 deg
    write_poses(tmp_path / "results.txt", estimates, prepend_camera_name=True)
    metrics = evaluate(path, tmp_path / "results.txt")
    assert metrics["num_images"] == 10 and metrics["num_localized"] == 9
    t = np.array([d for d, _ in offsets[:-1]] + [np.inf])
    assert metrics["median_t_cm"] == pytest.approx(np.median(t) * 100)
    assert metrics["median_R_deg"] == pytest.approx(np.median([a for _, a in offsets[:-1]] + [180.0]))
    # (1cm,1deg): offsets 0.5cm/0.4deg and 1.0cm/0.8deg -> only the first is strictly within
    assert metrics["recall"]["1cm_1deg"] == pytest.approx(0.1)
    assert metrics["recall"]["2cm_2deg"] == pytest.approx(0.3)
    assert metrics["recall"]["5cm_5deg"] == pytest.approx(0.9)
    assert metrics["recall"]["5m_10deg"] == pytest.approx(0.9)
    assert metrics["per_image"][images[-1].name] == [np.inf, 180.0]

    only = evaluate(path, tmp_path / "results.txt", only_localized=True)
    assert only["num_images"] == 9

    write_image_list(tmp_path / "list_test.txt", [im.name for im in images[:3]])
    subset = evaluate(path, tmp_path / "results.txt", tmp_path / "list_test.txt")
    assert subset["num_images"] == 3 and subset["recall"]["2cm_2deg"] == pytest.approx(1.0)

    metrics = evaluate_main(path, tmp_path / "results.txt", json_out=tmp_path / "m.json")
    saved = json.loads((tmp_path / "m.json").read_text())
    assert saved["recall"] == metrics["recall"] and saved["per_image"][images[-1].name] == [None, 180.0]


def test_basenames_as_hloc_writes_them(gt_model, tmp_path):
    path, model = gt_model
    poses = {im.name: im.cam_from_world() for im in model.images.values()}
    write_poses(tmp_path / "results.txt", poses)  # hloc's default: file names without the sequence folder
    assert evaluate(path, tmp_path / "results.txt")["recall"]["1cm_1deg"] == 1.0


def test_unknown_image_in_results(gt_model, tmp_path):
    path, model = gt_model
    poses = {im.name: im.cam_from_world() for im in model.images.values()}
    poses["seq-09/unknown.png"] = poses["seq-01/frame-000001.color.png"]
    write_poses(tmp_path / "results.txt", poses, prepend_camera_name=True)
    with pytest.raises(InputError,
                       match=r"results.txt:11: image 'seq-09/unknown.png' is not in the ground-truth model"):
        evaluate(path, tmp_path / "results.txt")
