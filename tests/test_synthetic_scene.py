"""Tests for the synthetic demo scene generator (data_tools/synthetic_scene.py)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_tools import synthetic_scene as ss
from data_tools.synthetic.spec import CLEARANCE
from sgloc_colmap.errors import InputError

W, H = 160, 120
TRAIN, TEST, FRAMES = 2, 1, 4
CORRUPT = [5]
KW = dict(layout="both", num_train_seqs=TRAIN, num_test_seqs=TEST, frames_per_seq=FRAMES, width=W, height=H)
FRAME_SUFFIXES_7 = ("color.png", "depth.png", "pose.txt", "instance.png")
FRAME_SUFFIXES_12 = ("color.jpg", "depth.png", "pose.txt", "instance.png")


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ss.main(tmp_path_factory.mktemp("synthetic") / "scene", seed=0, corrupt_pose_frames=CORRUPT, **KW)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _read16(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None and img.dtype == np.uint16 and img.shape == (H, W), path
    return img


def _seq7(scene: Path, seq: int, i: int, suffix: str) -> Path:
    return scene / "7scenes" / f"seq-{seq:02d}" / f"frame-{i:06d}.{suffix}"


def test_deterministic_for_a_seed(scene: Path, tmp_path: Path) -> None:
    again = ss.main(tmp_path / "again", seed=0, corrupt_pose_frames=CORRUPT, **KW)
    assert _tree(again) == _tree(scene)
    other = ss.main(tmp_path / "other", seed=1, **{**KW, "layout": "7scenes", "frames_per_seq": 1})
    # a single layout is written straight into output_dir
    assert not (other / "7scenes").exists()
    assert (other / "seq-01" / "frame-000000.color.png").read_bytes() != _seq7(scene, 1, 0, "color.png").read_bytes()


def test_7scenes_layout(scene: Path) -> None:
    root = scene / "7scenes"
    seqs = [f"seq-{s:02d}" for s in range(1, TRAIN + TEST + 1)]
    assert sorted(p.name for p in root.iterdir()) == sorted(
        seqs + ["TrainSplit.txt", "TestSplit.txt", "camera-intrinsics.txt", "instances.json"]
    )
    for seq in seqs:
        names = sorted(p.name for p in (root / seq).iterdir())
        assert names == sorted(f"frame-{i:06d}.{s}" for i in range(FRAMES) for s in FRAME_SUFFIXES_7)
    assert (root / "TrainSplit.txt").read_text().split() == [f"sequence{s}" for s in range(1, TRAIN + 1)]
    assert (root / "TestSplit.txt").read_text().split() == [f"sequence{s}" for s in range(TRAIN + 1, TRAIN + TEST + 1)]
    K = np.loadtxt(root / "camera-intrinsics.txt")
    np.testing.assert_allclose(K, [[525 * W / 640, 0, W / 2], [0, 525 * W / 640, H / 2], [0, 0, 1]])
    colour = cv2.imread(str(_seq7(scene, 1, 0, "color.png")), cv2.IMREAD_UNCHANGED)
    assert colour.dtype == np.uint8 and colour.shape == (H, W, 3)
    depth = _read16(_seq7(scene, 1, 0, "depth.png"))
    assert depth.min() > 0 and depth.max() < 65535  # a closed room: every ray hits


def test_default_intrinsics_match_7scenes_at_half_resolution() -> None:
    np.testing.assert_allclose(ss.intrinsics(320, 240), [[262.5, 0, 160], [0, 262.5, 120], [0, 0, 1]])


def test_12scenes_layout(scene: Path) -> None:
    root = scene / "12scenes"
    n = (TRAIN + TEST) * FRAMES
    assert sorted(p.name for p in root.iterdir()) == ["data", "info.txt", "instances.json", "split.txt"]
    assert sorted(p.name for p in (root / "data").iterdir()) == sorted(
        f"frame-{i:06d}.{s}" for i in range(n) for s in FRAME_SUFFIXES_12
    )
    lines = (root / "info.txt").read_text().splitlines()
    info = dict(line.split(" = ") for line in lines)
    assert lines[7].startswith("m_calibrationColorIntrinsic = ")  # DSAC*'s setup script reads line 8
    head = ["m_versionNumber", "m_sensorName", "m_colorWidth", "m_colorHeight", "m_depthWidth", "m_depthHeight"]
    assert list(info)[:7] == head + ["m_depthShift"]
    assert (int(info["m_colorWidth"]), int(info["m_colorHeight"]), int(info["m_depthShift"])) == (W, H, 1000)
    assert int(info["m_frames.size"]) == n
    k4 = np.array(info["m_calibrationColorIntrinsic"].split(), float).reshape(4, 4)
    np.testing.assert_allclose(k4[:3, :3], ss.intrinsics(W, H))
    np.testing.assert_allclose(np.array(info["m_calibrationDepthIntrinsic"].split(), float).reshape(4, 4), k4)
    for key in ("m_calibrationColorExtrinsic", "m_calibrationDepthExtrinsic"):
        np.testing.assert_allclose(np.array(info[key].split(), float).reshape(4, 4), np.eye(4))
    expected = [f"sequence{p} [frames={FRAMES}]  [{p * FRAMES} ; {(p + 1) * FRAMES - 1}]" for p in range(TRAIN + TEST)]
    assert (root / "split.txt").read_text().splitlines() == expected


def test_12scenes_puts_test_sequences_first(scene: Path) -> None:
    data = scene / "12scenes" / "data"
    test_seq = TRAIN + 1  # 7-Scenes numbering: training sequences first
    for i in range(FRAMES):
        stem = data / f"frame-{i:06d}"
        np.testing.assert_allclose(np.loadtxt(f"{stem}.pose.txt"), np.loadtxt(_seq7(scene, test_seq, i, "pose.txt")))
        assert Path(f"{stem}.instance.png").read_bytes() == _seq7(scene, test_seq, i, "instance.png").read_bytes()
        jpg = cv2.imread(f"{stem}.color.jpg").astype(float)
        png = cv2.imread(str(_seq7(scene, test_seq, i, "color.png"))).astype(float)
        assert np.abs(jpg - png).mean() < 6.0
    first_train = data / f"frame-{TEST * FRAMES + 2:06d}.pose.txt"  # frame 2 of sequence 1, not in CORRUPT
    np.testing.assert_allclose(np.loadtxt(first_train), np.loadtxt(_seq7(scene, 1, 2, "pose.txt")))


def test_corrupt_pose_frames_are_inf_in_12scenes_only(scene: Path) -> None:
    for i in range((TRAIN + TEST) * FRAMES):
        pose = np.loadtxt(scene / "12scenes" / "data" / f"frame-{i:06d}.pose.txt")
        assert pose.shape == (4, 4)
        assert np.isinf(pose).all() if i in CORRUPT else np.isfinite(pose).all()
    assert all(np.isfinite(np.loadtxt(p)).all() for p in (scene / "7scenes").rglob("*.pose.txt"))


def test_poses_are_rigid_camera_to_world(scene: Path) -> None:
    spec = ss.build_room(0)
    w, d, h = spec.room_size
    for path in (scene / "7scenes").rglob("*.pose.txt"):
        lines = path.read_text().splitlines()
        assert len(lines) == 4 and all(len(line.split()) == 4 for line in lines)
        pose = np.loadtxt(path)
        np.testing.assert_allclose(pose[3], [0, 0, 0, 1])
        np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-6)
        assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0, abs=1e-6)
        centre = pose[:3, 3]  # camera-to-world: the translation is the camera centre, inside the room
        assert abs(centre[0]) < w / 2 and abs(centre[1]) < d / 2 and 0 < centre[2] < h


def _backproject(depth_mm: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) of the valid pixels (COLMAP convention: pixel (i, j) is at u = j + 0.5) and their mask."""
    i, j = np.nonzero(depth_mm)
    z = depth_mm[i, j] / 1000.0
    cam = np.stack([(j + 0.5 - K[0, 2]) / K[0, 0] * z, (i + 0.5 - K[1, 2]) / K[1, 1] * z, z], -1)
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3], (i, j)


def test_depth_lies_on_the_room_planes(scene: Path) -> None:
    """Back-projected floor pixels land on z = 0 at mm level, which pins down the +0.5 pixel convention."""
    K = np.loadtxt(scene / "7scenes" / "camera-intrinsics.txt")
    spec = ss.build_room(0)
    floor_id = next(i.id for i in spec.instances if i.category == "floor")
    errors = []
    for seq in range(1, TRAIN + TEST + 1):
        for i in range(FRAMES):
            depth, inst = _read16(_seq7(scene, seq, i, "depth.png")), _read16(_seq7(scene, seq, i, "instance.png"))
            pts, (r, c) = _backproject(depth, K, np.loadtxt(_seq7(scene, seq, i, "pose.txt")))
            on_floor = inst[r, c] == floor_id
            errors.append(np.abs(pts[on_floor, 2]))
    errors = np.concatenate(errors)
    assert len(errors) > 1000
    assert np.median(errors) < 1e-3  # a half-pixel error in the convention gives ~9 mm here


def test_depth_and_instances_are_multiview_consistent(scene: Path) -> None:
    """Pixels of frame a, moved into frame b with depth and poses, hit the same instance where visible in b."""
    K = np.loadtxt(scene / "7scenes" / "camera-intrinsics.txt")
    frames = [
        tuple(_read16(_seq7(scene, s, i, suffix)) for suffix in ("depth.png", "instance.png"))
        + (np.loadtxt(_seq7(scene, s, i, "pose.txt")),)
        for s in range(1, TRAIN + TEST + 1)
        for i in range(FRAMES)
    ]
    overlapping = 0
    for a, (depth_a, inst_a, pose_a) in enumerate(frames):
        pts, (r, c) = _backproject(depth_a, K, pose_a)
        for b, (depth_b, inst_b, pose_b) in enumerate(frames):
            if a == b:
                continue
            b_from_world = np.linalg.inv(pose_b)
            cam = pts @ b_from_world[:3, :3].T + b_from_world[:3, 3]
            z = np.maximum(cam[:, 2], 1e-6)
            u, v = K[0, 0] * cam[:, 0] / z + K[0, 2], K[1, 1] * cam[:, 1] / z + K[1, 2]
            inside = (cam[:, 2] > 0.1) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            jb, ib = np.floor(u[inside]).astype(int), np.floor(v[inside]).astype(int)
            visible = np.abs(depth_b[ib, jb] / 1000.0 - cam[inside, 2]) < 0.02 * cam[inside, 2]  # not occluded in b
            if visible.sum() < 0.05 * W * H:
                continue
            overlapping += visible.sum() > 0.2 * W * H
            agree = inst_a[r[inside], c[inside]][visible] == inst_b[ib, jb][visible]
            assert agree.mean() > 0.97, (a, b, agree.mean())
    assert overlapping >= 10


def test_instances_table_and_masks(scene: Path) -> None:
    for layout in ("7scenes", "12scenes"):
        table = json.loads((scene / layout / "instances.json").read_text())
        ids = [e["id"] for e in table]
        assert ids == list(range(1, len(ids) + 1))  # unique, 0 unused
        assert all(set(e) == {"id", "name", "category", "color"} and len(e["color"]) == 3 for e in table)
        assert len({e["name"] for e in table}) == len(table)
        categories = [e["category"] for e in table]
        assert categories.count("wall") == 4 and categories.count("floor") == 1 and categories.count("ceiling") == 1
        assert len(set(categories)) >= 8
    seen: set[int] = set()
    for path in (scene / "7scenes").rglob("*.instance.png"):
        seen |= set(np.unique(_read16(path)).tolist())
    assert 0 not in seen and seen <= set(ids)
    by_id = {e["id"]: e["category"] for e in table}
    assert {"wall", "floor"} <= {by_id[i] for i in seen}
    assert len(seen) >= 12  # furniture instances, not only the shell


def test_images_are_textured(scene: Path) -> None:
    sift = cv2.SIFT_create()
    for path in sorted((scene / "7scenes").rglob("*.color.png")):
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        assert len(sift.detect(grey, None)) >= 80, path
        # local contrast nearly everywhere: the std of most 8x8 blocks is above 2 grey levels
        blocks = grey[: H // 8 * 8, : W // 8 * 8].reshape(H // 8, 8, W // 8, 8).astype(float).std((1, 3))
        assert (blocks > 2.0).mean() > 0.8, path


def test_default_trajectories_are_smooth_clear_and_overlap() -> None:
    spec = ss.build_room(0)
    seqs = ss.make_trajectories(spec, 3, 1, 50, seed=0)
    assert len(seqs) == 4 and all(s.shape == (50, 4, 4) for s in seqs)
    centres = [np.einsum("nji,nj->ni", s[:, :3, :3], -s[:, :3, 3]) for s in seqs]  # -R^T t
    axes = [s[:, 2, :3] for s in seqs]  # optical axes in the world
    for c, z in zip(centres, axes):
        assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() < 0.3
        assert np.degrees(np.arccos(np.clip((z[1:] * z[:-1]).sum(1), -1, 1))).max() < 20
        lo, hi = spec.obstacles[None, :, 0], spec.obstacles[None, :, 1]
        gap = np.maximum(np.maximum(lo - c[:, None], c[:, None] - hi), 0)
        assert np.linalg.norm(gap, axis=-1).min() >= CLEARANCE
    train_c, train_z = np.concatenate(centres[:3]), np.concatenate(axes[:3])
    for c, z in zip(centres[3], axes[3]):  # every test view has a training view nearby, looking similarly
        close = (np.linalg.norm(train_c - c, axis=1) < 0.8) & (train_z @ z > np.cos(np.radians(35)))
        assert close.any()
    # the test loop is not a copy of a training loop
    assert min(np.linalg.norm(train_c - c, axis=1).min() for c in centres[3]) > 1e-3


def test_bad_arguments_raise_input_error(tmp_path: Path, scene: Path) -> None:
    with pytest.raises(InputError, match="layout"):
        ss.main(tmp_path / "x", layout="colmap")
    with pytest.raises(InputError, match="corrupt_pose_frames"):
        ss.main(tmp_path / "x", corrupt_pose_frames=[10_000])
    with pytest.raises(InputError, match="not empty"):
        ss.main(scene, **KW)


def test_overwrite_replaces_old_frames(tmp_path: Path) -> None:
    small = dict(layout="12scenes", num_train_seqs=1, num_test_seqs=1, width=32, height=24)
    ss.main(tmp_path, frames_per_seq=2, **small)
    ss.main(tmp_path, frames_per_seq=1, overwrite=True, **small)
    poses = sorted(p.name for p in (tmp_path / "data").glob("*.pose.txt"))
    assert poses == ["frame-000000.pose.txt", "frame-000001.pose.txt"]
    assert (tmp_path / "split.txt").read_text().splitlines()[-1] == "sequence1 [frames=1]  [1 ; 1]"
