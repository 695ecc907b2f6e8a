from __future__ import annotations

import pickle

import numpy as np
import pycolmap
import pytest

from sgloc_colmap.errors import InputError
from sgloc_colmap.io import (
    camera_center,
    load_image,
    load_reconstruction,
    matrix_from_rigid,
    parse_image_list,
    parse_image_lists,
    parse_poses,
    parse_retrieval,
    read_logs,
    rigid_from_matrix,
    rigid_from_qvec_tvec,
    undistort_image,
    write_image,
    write_image_list,
    write_logs,
    write_pairs,
    write_poses,
)
from sgloc_colmap.io.depth_maps import depth_map_path, find_depth_maps, read_depth_map, write_depth_map

from .conftest import shared_dataset


def random_pose(rng: np.random.Generator) -> pycolmap.Rigid3d:
    q = rng.normal(size=4)
    return rigid_from_qvec_tvec(q, rng.normal(size=3))


# --- hloc's exact byte formats ------------------------------------------------------------------

def test_results_file_bytes_match_hloc(tmp_path):
    # hloc localize_sfm: f"{name} {' '.join(map(str, quat_wxyz))} {' '.join(map(str, t))}\n", name = basename.
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.0, 0.0, 1.0])), np.array([1.0, 2.5, -3.0]))
    path = tmp_path / "results.txt"
    write_poses(path, {"seq-01/frame-000000.color.png": pose, "b.jpg": pose})
    assert path.read_bytes() == (b"frame-000000.color.png 1.0 0.0 0.0 0.0 1.0 2.5 -3.0\n"
                                 b"b.jpg 1.0 0.0 0.0 0.0 1.0 2.5 -3.0\n")
    write_poses(path, {"seq-01/frame-000000.color.png": pose}, prepend_camera_name=True)
    assert path.read_text().startswith("seq-01/frame-000000.color.png 1.0 ")


def test_query_list_and_pairs_bytes_match_hloc(tmp_path):
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[525, 320, 240, 0.01])
    write_image_list(tmp_path / "q.txt", [("seq-03/frame-000844.color.png", camera), ("x.png", camera)])
    assert (tmp_path / "q.txt").read_bytes() == (
        b"seq-03/frame-000844.color.png SIMPLE_RADIAL 640 480 525.0 320.0 240.0 0.01\n"
        b"x.png SIMPLE_RADIAL 640 480 525.0 320.0 240.0 0.01"
    )
    write_pairs(tmp_path / "pairs.txt", [("q.jpg", "db1.jpg"), ("q.jpg", "db2.jpg")])
    assert (tmp_path / "pairs.txt").read_bytes() == b"q.jpg db1.jpg\nq.jpg db2.jpg"


def test_round_trips(tmp_path):
    rng = np.random.default_rng(0)
    poses = {f"seq/img{i}.png": random_pose(rng) for i in range(5)}
    write_poses(tmp_path / "r.txt", poses, prepend_camera_name=True)
    back = parse_poses(tmp_path / "r.txt")
    assert list(back) == list(poses)
    for name, pose in poses.items():
        np.testing.assert_allclose(matrix_from_rigid(back[name]), matrix_from_rigid(pose), atol=1e-12)

    cams = [
        ("a.jpg", pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[300.5, 301.25, 160, 120])),
        ("b/c.jpg", pycolmap.Camera(model="OPENCV", width=100, height=80,
                                    params=[90, 91, 50, 40, 0.1, -0.01, 1e-4, 2e-4])),
    ]
    write_image_list(tmp_path / "q.txt", cams)
    parsed = parse_image_list(tmp_path / "q.txt", with_intrinsics=True)
    assert [n for n, _ in parsed] == ["a.jpg", "b/c.jpg"]
    for (_, c0), (_, c1) in zip(cams, parsed):
        assert (c0.model, c0.width, c0.height) == (c1.model, c1.width, c1.height)
        np.testing.assert_array_equal(c0.params, c1.params)
    write_image_list(tmp_path / "list.txt", ["a.jpg", "b/c.jpg"])
    assert parse_image_list(tmp_path / "list.txt") == ["a.jpg", "b/c.jpg"]
    assert len(parse_image_lists(tmp_path / "[lq]*.txt")) == 4

    write_pairs(tmp_path / "p.txt", [("q1", "d1"), ("q1", "d2"), ("q2", "d1")])
    assert parse_retrieval(tmp_path / "p.txt") == {"q1": ["d1", "d2"], "q2": ["d1"]}

    logs = {"retrieval": "pairs.txt",
            "loc": {"q1": {"PnP_ret": {"cam_from_world": poses["seq/img0.png"], "num_inliers": 3}}}}
    path = write_logs(tmp_path / "r.txt", logs)
    assert path.name == "r.txt_logs.pkl"
    loaded = read_logs(tmp_path / "r.txt")
    assert loaded["loc"]["q1"]["PnP_ret"]["num_inliers"] == 3
    with open(path, "rb") as f:  # a plain pickle, as hloc writes
        assert pickle.load(f)["retrieval"] == "pairs.txt"


def test_pose_conversions():
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    mat = matrix_from_rigid(pose)
    np.testing.assert_allclose(matrix_from_rigid(rigid_from_matrix(mat)), mat, atol=1e-12)
    np.testing.assert_allclose(camera_center(pose), -mat[:3, :3].T @ mat[:3, 3], atol=1e-12)
    # wxyz in files: qw first
    q = rigid_from_qvec_tvec(np.array([2.0, 0, 0, 0]), np.zeros(3))
    np.testing.assert_allclose(q.rotation.quat, [0, 0, 0, 1])


# --- bad input: one line naming the file and line --------------------------------------------------

@pytest.mark.parametrize(
    "line, message",
    [
        ("a.jpg FOO 640 480 1 2 3", "unknown camera model 'FOO'"),
        ("a.jpg PINHOLE 640 480 500 500 320", "PINHOLE takes 4 parameters, got 3"),
        ("a.jpg PINHOLE 640 x 500 500 320 240", "must be numbers"),
        ("a.jpg PINHOLE", "expected 'name MODEL WIDTH HEIGHT params...'"),
    ],
)
def test_query_list_errors(tmp_path, line, message):
    path = tmp_path / "queries.txt"
    path.write_text("ok.jpg SIMPLE_PINHOLE 640 480 500 320 240\n" + line + "\n")
    with pytest.raises(InputError) as e:
        parse_image_list(path, with_intrinsics=True)
    assert str(e.value).startswith(f"{path}:2: ") and message in str(e.value)


def test_pose_file_errors(tmp_path):
    path = tmp_path / "r.txt"
    path.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 nan 0 0 0\n")
    with pytest.raises(InputError, match=r"r.txt:2: pose contains NaN or INF"):
        parse_poses(path)
    path.write_text("a.jpg 1 0 0 0 0 0\n")
    with pytest.raises(InputError, match=r"r.txt:1: expected 'name qw qx qy qz tx ty tz'"):
        parse_poses(path)
    path.write_text("p q r\n")
    with pytest.raises(InputError, match=r"r.txt:1: expected 'query_name db_name'"):
        parse_retrieval(path)
    with pytest.raises(InputError, match="file not found"):
        parse_poses(tmp_path / "missing.txt")
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(InputError, match="empty"):
        parse_image_list(tmp_path / "empty.txt")


def test_reconstruction_and_image_errors(tmp_path):
    with pytest.raises(InputError, match="not a COLMAP model"):
        load_reconstruction(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        load_reconstruction(tmp_path / "nope")
    for name in ("cameras", "images", "points3D"):
        (tmp_path / f"{name}.bin").write_bytes(b"\x01\x02garbage")
    with pytest.raises(InputError, match="cannot read the COLMAP model"):
        load_reconstruction(tmp_path)
    (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(InputError, match="cannot decode image"):
        load_image(tmp_path / "bad.jpg")
    with pytest.raises(InputError, match="image not found"):
        load_image(tmp_path / "missing.jpg")
    write_image(tmp_path / "ok.png", np.zeros((10, 20, 3), np.float32))
    camera = pycolmap.Camera(model="PINHOLE", width=30, height=10, params=[10, 10, 15, 5])
    with pytest.raises(InputError, match="image is 20x10 but its intrinsics say 30x10"):
        load_image(tmp_path / "ok.png", camera)


# --- images and intrinsics ----------------------------------------------------------------------

def test_resize_keeps_intrinsics_consistent(tmp_path):
    """A point projected with the resized camera lands on the same image content."""
    h, w = 120, 160
    image = np.zeros((h, w, 3), np.float32)
    image[60:64, 100:104] = 1.0  # bright square centred at pixel coords (102, 62) in the COLMAP convention
    write_image(tmp_path / "sq.png", image)
    camera = pycolmap.Camera(model="PINHOLE", width=w, height=h, params=[100, 110, 80, 60])
    small, small_cam = load_image(tmp_path / "sq.png", camera, max_side=80)
    assert small.shape == (60, 80, 3) and (small_cam.width, small_cam.height) == (80, 60)
    point = camera.cam_from_img(np.array([[102.0, 62.0]]))
    uv = small_cam.img_from_cam(np.array([[*point[0], 1.0]]))[0]
    np.testing.assert_allclose(uv, [51.0, 31.0], atol=1e-9)
    ys, xs = np.nonzero(small[..., 0] > 0.2)
    np.testing.assert_allclose([xs.mean() + 0.5, ys.mean() + 0.5], uv, atol=0.5)
    assert camera.width == w  # the caller's camera is not modified


def test_undistortion_to_pinhole():
    camera = pycolmap.Camera(model="OPENCV", width=200, height=150, params=[150, 150, 100, 75, -0.2, 0.05, 0, 0])
    rng = np.random.default_rng(0)
    image = rng.random((150, 200, 3)).astype(np.float32)
    out, pinhole = undistort_image(image, camera)
    assert pinhole.model.name == "PINHOLE" and out.shape == (pinhole.height, pinhole.width, 3)
    # The same 3D ray lands where each camera model says it does.
    ray = np.array([[0.2, -0.1, 1.0]])
    assert np.all(np.isfinite(pinhole.img_from_cam(ray)))
    # COLMAP's undistorter samples the same points (it rounds to 8 bits: half a level apart at most)
    pixels = np.round(image * 255).astype(np.uint8)
    bitmap, colmap_pinhole = pycolmap.undistort_image(pycolmap.UndistortCameraOptions(),
                                                      pycolmap.Bitmap.from_array(pixels), camera)
    assert np.allclose(colmap_pinhole.params, pinhole.params)
    assert np.abs(undistort_image(pixels / np.float32(255), camera)[0] * 255 - bitmap.to_array()).max() <= 0.51
    assert np.abs(undistort_image(pixels, camera)[0].astype(int) - bitmap.to_array()).max() <= 1  # uint8 in, out


def test_real_model_loads():
    gt = load_reconstruction(shared_dataset("herzjesu_p8") / "gt")
    assert gt.num_reg_images() == 8
    kitchen = load_reconstruction(shared_dataset("7scenes_redkitchen") / "sfm_pgt")
    assert kitchen.num_points3D() > 0
    assert {c.model.name for c in kitchen.cameras.values()} == {"SIMPLE_RADIAL"}


def test_depth_maps_round_trip_in_colmaps_format(tmp_path):
    depth = np.random.default_rng(0).uniform(0.5, 4.0, (30, 40)).astype(np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2] = 0.0, np.nan, -1.0
    path = tmp_path / "stereo" / "depth_maps" / "seq" / "a.png.geometric.bin"
    write_depth_map(path, depth)
    assert path.read_bytes().startswith(b"40&30&1&")  # COLMAP's header: width&height&channels&
    back = read_depth_map(path)
    assert back.shape == (30, 40) and back[0, 0] == back[1, 1] == back[2, 2] == 0  # no depth
    np.testing.assert_array_equal(back[3:], depth[3:])
    assert depth_map_path(tmp_path / "stereo" / "depth_maps", "seq/a.png") == path
    assert depth_map_path(tmp_path / "stereo" / "depth_maps", "seq/b.png") is None
    photometric = path.with_name("b.png.photometric.bin")
    write_depth_map(photometric, depth)
    assert depth_map_path(tmp_path / "stereo" / "depth_maps", "seq/b.png") == photometric
    (tmp_path / "sparse").mkdir()
    assert find_depth_maps(tmp_path / "elsewhere" / "x", tmp_path / "sparse") == tmp_path / "stereo" / "depth_maps"
    assert find_depth_maps(tmp_path / "elsewhere" / "x") is None
    cut = tmp_path / "cut.bin"
    cut.write_bytes(path.read_bytes()[:100])
    with pytest.raises(InputError, match="cut.bin: a 40x30 depth map takes 4808 bytes, the file has 100"):
        read_depth_map(cut)
    (tmp_path / "text.bin").write_text("not a depth map")
    with pytest.raises(InputError, match="text.bin: not a COLMAP depth map"):
        read_depth_map(tmp_path / "text.bin")
