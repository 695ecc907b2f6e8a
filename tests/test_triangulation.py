from __future__ import annotations

import numpy as np
import pytest

from data_tools.triangulation import epipolar_errors, main, pairs_from_poses
from sgloc_colmap.io import load_reconstruction, matrix_from_rigid, registered_images

from .conftest import shared_dataset


@pytest.mark.slow
def test_known_pose_triangulation_on_real_photos(tmp_path):
    herzjesu = shared_dataset("herzjesu_p8")
    # 1024 keypoints an image: LightGlue's cost grows with the square of their number
    conf = {"preset": "disk+lightglue", "extractor": {"max_keypoints": 1024}}
    reconstruction = main(herzjesu / "gt", herzjesu / "images", tmp_path / "tri", conf=conf, num_neighbors=3)
    assert reconstruction.num_points3D() > 1000
    assert reconstruction.compute_mean_reprojection_error() < 1.5
    assert reconstruction.compute_mean_track_length() > 2.5
    written = load_reconstruction(tmp_path / "tri")  # a complete COLMAP model on disk
    assert written.num_points3D() == reconstruction.num_points3D()
    gt = load_reconstruction(herzjesu / "gt")
    for image in registered_images(gt):  # poses stay fixed
        out = written.find_image_with_name(image.name)
        np.testing.assert_allclose(matrix_from_rigid(out.cam_from_world()), matrix_from_rigid(image.cam_from_world()),
                                   atol=1e-9)
    # Points lie in front of the cameras that observe them.
    for point in list(written.points3D.values())[:200]:
        for element in point.track.elements:
            image = written.images[element.image_id]
            assert (image.cam_from_world() * point.xyz)[2] > 0


def test_sift_dense_triangulates_several_times_the_points_of_sift(tmp_path):
    """The looser SIFT preset's extra matches are the known poses' to verify: more points, still sub-pixel."""
    herzjesu = shared_dataset("herzjesu_p8")
    models = {conf: main(herzjesu / "gt", herzjesu / "images", tmp_path / conf, conf=conf, num_neighbors=3)
              for conf in ("sift", "sift-dense")}
    assert models["sift-dense"].num_points3D() > 2 * models["sift"].num_points3D()
    assert models["sift-dense"].compute_mean_reprojection_error() < 0.6
    assert models["sift-dense"].compute_mean_track_length() > 2.5


def test_pairs_and_epipolar_errors():
    gt = load_reconstruction(shared_dataset("herzjesu_p8") / "gt")
    images = registered_images(gt)
    pairs = pairs_from_poses(images, num_neighbors=2, max_angle=60.0)
    assert all(a < b for a, b in pairs) and len(pairs) >= len(images) - 1
    # A 3D point projected into two views has zero Sampson error; shifting one projection by 3 px along the
    # image's x axis gives an error of at most 3 px.
    im0, im1 = gt.images[1], gt.images[2]
    point = im0.cam_from_world().inverse() * np.array([0.0, 0.0, 8.0])
    uv0 = im0.camera.img_from_cam((im0.cam_from_world() * point)[None])
    uv1 = im1.camera.img_from_cam((im1.cam_from_world() * point)[None])
    assert epipolar_errors(uv0, uv1, im0, im1)[0] < 1e-6
    shifted = epipolar_errors(uv0, uv1 + np.array([[3.0, 0.0]]), im0, im1)[0]
    assert 0.1 < shifted <= 3.0 + 1e-6


def test_triangulation_at_reduced_resolution(tmp_path):
    """Features extracted at 384 px are triangulated in the model's full-resolution (768 px) pixels."""
    herzjesu = shared_dataset("herzjesu_p8")
    reconstruction = main(herzjesu / "gt", herzjesu / "images", tmp_path / "tri", conf="disk+lightglue",
                          num_neighbors=2, max_side=384)
    assert reconstruction.num_points3D() > 300
    assert reconstruction.compute_mean_reprojection_error() < 3.0  # full-resolution pixels


def test_triangulation_benchmark_runs_the_command_beside_hloc(tmp_path, capsys):
    """benchmarks.triangulation: each method a fresh process on the localization benchmark's mapping split, the
    models written where the table says, one row per method."""
    from benchmarks import triangulation as bench
    from recipes import hloc_reference

    shared_dataset("herzjesu_p8")
    with_hloc = hloc_reference.import_hloc() is not None
    bench.main(["--datasets", "herzjesu", "--features", "sift", "--num-neighbors", "2", "--work-dir", str(tmp_path)]
               + (["--hloc"] if with_hloc else []))
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| herzjesu |")]
    assert len(rows) == 1 + with_hloc and "--features sift" in rows[0]
    sgloc = load_reconstruction(tmp_path / "herzjesu" / "sift")
    assert sgloc.num_reg_images() == 4 and sgloc.num_points3D() > 100  # the even images of herzjesu_p8
    assert f"{sgloc.num_points3D():,}" in rows[0]
    if with_hloc:
        assert load_reconstruction(tmp_path / "herzjesu" / "hloc" / "sfm").num_points3D() > 50
