"""Semantic retrieval: network shapes and padding invariance, InfoNCE, 2D instances, training to high recall on
a tiny corridor map, retriever and pairs file, bad input (no segments, empty submaps, no model, bad confs)."""

from __future__ import annotations

import argparse
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
import torch.nn.functional as F

from sgloc_colmap.errors import InputError
from sgloc_colmap.io import parse_retrieval, write_image_list
from sgloc_colmap.pairs_from_semantic_retrieval import add_arguments, run_from_args
from sgloc_colmap.pairs_from_semantic_retrieval import main as pairs_main
from sgloc_colmap.retrieval import (
    DescriptorNetwork,
    Instances2D,
    PointCloudEncoder,
    SemanticRetriever,
    batch_2d,
    batch_3d,
    extract_instances,
    make_encoder,
    make_retrieval_conf,
    symmetric_info_nce,
    train_retrieval,
)
from sgloc_colmap.retrieval.batching import ATTRIBUTES_3D, attributes_2d
from sgloc_colmap.retrieval.encoders import segment_means
from sgloc_colmap.retrieval.instances2d import select_segments
from sgloc_colmap.retrieval.storage import RETRIEVAL_DIR
from sgloc_colmap.retrieval.train import training_targets
from sgloc_colmap.segmentation import make_segmenter
from sgloc_colmap.submaps import MapView, Submap, SubmapInstance, build_submaps, load_submaps

from .scenes.corridor import FOCAL, HEIGHT, WIDTH, camera_pose, corridor, make_map, splat_image

DIM = 64


def small_network(seed: int = 0) -> DescriptorNetwork:
    torch.manual_seed(seed)
    return DescriptorNetwork(attributes_2d(5), ATTRIBUTES_3D, dim=DIM, hidden=32).eval()


def random_2d(rng: np.random.Generator, k: int) -> Instances2D:
    return Instances2D(np.zeros((4, 4), np.int32), rng.random((k, 5), np.float32), rng.random((k, 3), np.float32),
                       rng.random((k, 3), np.float32), rng.normal(size=(k, 2)).astype(np.float32), np.zeros(3))


def random_submap(rng: np.random.Generator, k: int) -> Submap:
    instances = [SubmapInstance(i + 1, rng.normal(size=(int(rng.integers(3, 40)), 3)).astype(np.float32),
                                rng.random((40, 3), np.float32)[:0], rng.random(3, np.float32),
                                int(rng.integers(5, 500)),
                                rng.normal(size=3).astype(np.float32)) for i in range(k)]
    for inst in instances:
        inst.colors = rng.random((len(inst.points), 3)).astype(np.float32)
    return Submap(0, "x", np.eye(4), 1.0, 2.0, instances)


def test_network_shapes_and_empty_sets() -> None:
    rng = np.random.default_rng(0)
    net = small_network()
    sets = [random_2d(rng, k) for k in (3, 7, 0)]
    attributes, mask = batch_2d(sets)
    assert mask.shape == (3, 7) and mask.sum(1).tolist() == [3, 7, 0]
    assert attributes["appearance"].shape == (3, 7, 5) and attributes["uv"].shape == (3, 7, 2)
    with torch.no_grad():
        z = net.encode_2d(attributes, mask)
        attributes3, mask3 = batch_3d([random_submap(rng, 4), random_submap(rng, 0)], max_instances=64, num_points=16)
        z3 = net.encode_3d(attributes3, mask3)
    assert attributes3["points"].shape == (2, 4, 16, 6) and attributes3["centroid"].shape == (2, 4, 6)
    assert z.shape == (3, DIM) and z3.shape == (2, DIM)
    np.testing.assert_allclose(z[:2].norm(dim=1).numpy(), 1.0, atol=1e-5)
    assert torch.all(z[2] == 0) and torch.all(z3[1] == 0)  # an empty set has no descriptor


def test_padding_and_order_invariance() -> None:
    rng = np.random.default_rng(1)
    net = small_network()
    sets = [random_2d(rng, k) for k in (2, 5)]
    with torch.no_grad():
        attributes, mask = batch_2d(sets)
        reference = net.encode_2d(attributes, mask)
        # Pad to 12 with garbage (NaN even): the masks must hide it.
        padded = {k: torch.cat([v, torch.full((2, 7, *v.shape[2:]), float("nan"))], dim=1)
                  for k, v in attributes.items()}
        assert torch.allclose(net.encode_2d(padded, torch.cat([mask, torch.zeros(2, 7, dtype=torch.bool)], 1)),
                              reference, atol=1e-5)
        # Alone in its batch (no padding at all), and with its instances permuted: the same descriptor.
        alone = net.encode_2d(*batch_2d([sets[1]]))
        permuted = Instances2D(sets[1].labels, *(a[::-1].copy() for a in (sets[1].features, sets[1].mean_color,
                                                                         sets[1].size, sets[1].uv)), np.zeros(3))
        assert torch.allclose(alone[0], reference[1], atol=1e-5)
        assert torch.allclose(net.encode_2d(*batch_2d([permuted]))[0], reference[1], atol=1e-5)
        submap = random_submap(rng, 3)
        a3 = net.encode_3d(*batch_3d([submap], 64, 16))
        b3 = net.encode_3d(*batch_3d([submap, random_submap(rng, 9)], 64, 16))[:1]
        assert torch.allclose(a3, b3, atol=1e-5)


def test_point_cloud_encoder_invariances() -> None:
    torch.manual_seed(0)
    encoder = PointCloudEncoder(6, 32).eval()
    points = torch.randn(2, 24, 6)
    with torch.no_grad():
        reference = encoder(points)
        # Farthest-point sampling starts at point 0; given that, neighbours and max-pooling ignore point order.
        shuffled = encoder(torch.cat([points[:, :1], points[:, 1 + torch.randperm(23)]], dim=1))
        moved = encoder(torch.cat([points[..., :3] + 5.0, points[..., 3:]], dim=-1))
    assert reference.shape == (2, 32)
    assert torch.allclose(shuffled, reference, atol=1e-5)
    assert not torch.allclose(moved, reference, atol=1e-3)  # absolute positions matter (they are centroid offsets)


def clip_loss(a: torch.Tensor, b: torch.Tensor, tau: float) -> torch.Tensor:
    logits = a @ b.T / tau
    labels = torch.arange(len(a))
    return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels)) / 2


def test_info_nce_symmetric_and_correct() -> None:
    torch.manual_seed(0)
    a, b = F.normalize(torch.randn(6, 8), dim=1), F.normalize(torch.randn(6, 8), dim=1)
    targets = torch.arange(6)
    loss = symmetric_info_nce(a, b, targets, tau=0.1)
    assert torch.allclose(loss, clip_loss(a, b, 0.1))  # CLIP's loss for one image per submap
    assert torch.allclose(loss, symmetric_info_nce(b, a, targets, tau=0.1))  # symmetric
    # Hand-computed on a 2x2 toy: logits [[s, 0], [0, s]] / tau, each direction log(1 + exp(-s / tau)).
    toy = torch.eye(2)
    assert torch.isclose(symmetric_info_nce(toy, toy, torch.arange(2), tau=0.5), torch.tensor(math.log1p(math.exp(-2))))
    assert symmetric_info_nce(a, a, targets) < symmetric_info_nce(a, b, targets)  # aligned pairs cost less
    # Two images of one submap: the column loss is -log of their summed probability.
    z2d, z3d = F.normalize(torch.randn(3, 8), dim=1), F.normalize(torch.randn(2, 8), dim=1)
    targets = torch.tensor([0, 0, 1])
    logits = z2d @ z3d.T / 0.1
    row = F.cross_entropy(logits, targets)
    col0 = -torch.logsumexp(logits[:2, 0], 0) + torch.logsumexp(logits[:, 0], 0)
    col1 = -logits[2, 1] + torch.logsumexp(logits[:, 1], 0)
    assert torch.allclose(symmetric_info_nce(z2d, z3d, targets), (row + (col0 + col1) / 2) / 2)
    # Ignored pairs are left out of both softmaxes: ignoring submap 2 for every image = removing it from the row
    # softmaxes (it is nobody's positive, so it has no column loss).
    z3d = F.normalize(torch.randn(3, 8), dim=1)
    ignore = torch.zeros(3, 3, dtype=torch.bool)
    ignore[:, 2] = True
    assert torch.allclose(symmetric_info_nce(z2d, z3d, targets, ignore=ignore),
                          symmetric_info_nce(z2d, z3d[:2], targets))


def test_training_targets() -> None:
    camera = pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT, params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2])
    submaps = [Submap(i, "x", camera_pose(x, np.radians(yaw)), 1.0, 2.0)
               for i, (x, yaw) in enumerate([(0.0, 0), (0.1, 60), (0.2, 180), (0.4, 0), (3.0, 0)])]
    views = [MapView("v", camera, camera_pose(x, np.radians(yaw)), False)
             for x, yaw in [(0.04, 50), (0.33, 10), (0.33, 170), (9.0, 0)]]
    targets, membership, alike = training_targets(views, submaps, 90.0)
    # The nearest heading among the cubes holding the centre; on equal headings (0 and 0.4 both face 0) the nearest.
    np.testing.assert_array_equal(targets, [1, 3, 2, -1])
    np.testing.assert_array_equal(membership, [[1, 1, 1, 1, 0]] * 3 + [[0] * 5])
    # Not negatives: in the cube and within 90 degrees of heading; opposite-facing submaps stay negatives.
    np.testing.assert_array_equal(alike, [[1, 1, 0, 1, 0], [1, 1, 0, 1, 0], [0, 0, 1, 0, 0], [0] * 5])
    # Sampled by position only: the nearest centre, and every submap whose cube holds the centre is ignored.
    targets, membership, alike = training_targets(views, submaps, None)
    np.testing.assert_array_equal(targets, [0, 3, 3, -1])
    np.testing.assert_array_equal(alike, membership)


def test_extract_instances_attributes() -> None:
    image = np.full((40, 60, 3), 0.5, np.float32)
    image[10:20, 0:20] = (1.0, 0.0, 0.0)  # 200 px
    image[30:40, 40:60] = (0.0, 0.0, 1.0)  # 200 px
    image[0, 59] = (0.0, 1.0, 0.0)  # one pixel: below min_area
    labels = np.zeros((40, 60), np.int32)
    labels[10:20, 0:20], labels[30:40, 40:60], labels[0, 59] = 1, 2, 3
    camera = pycolmap.Camera(model="PINHOLE", width=60, height=40, params=[50.0, 40.0, 30.0, 20.0])
    instances = extract_instances(image, camera, lambda _: labels, make_encoder("color"), min_area=0.01)
    assert len(instances) == 3  # background (1999 px) first, then the two squares; the single pixel is dropped
    np.testing.assert_allclose(instances.mean_color[1], [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(instances.mean_color[2], [0, 0, 1], atol=1e-6)
    # Centroid of the red square: pixel centres x 0.5..19.5, y 10.5..19.5 -> (10, 15)
    # -> ((10 - 30) / 50, (15 - 20) / 40).
    np.testing.assert_allclose(instances.uv[1], [-0.4, -0.125], atol=1e-6)
    np.testing.assert_allclose(instances.size[1], [math.sqrt(200 / 2400), 20 / 60, 10 / 40], atol=1e-6)
    assert instances.features.shape == (3, 11) and instances.global_feature.shape == (11,)
    assert (instances.labels == -1).sum() == 1
    kept = select_segments(labels, min_area=0.0, max_instances=2)
    assert sorted(np.unique(kept).tolist()) == [-1, 0, 1]  # the two largest


def test_dense_pass_beside_the_segmentation_gives_the_same_instances() -> None:
    """With more than one torch thread the DISK pass runs while the image is segmented; the instances are those of
    the one-after-the-other order, and a segmenter's error still reaches the caller."""
    rng = np.random.default_rng(1)
    image = cv2.resize(rng.random((12, 16, 3), dtype=np.float32), (128, 96), interpolation=cv2.INTER_CUBIC)
    camera = pycolmap.Camera(model="PINHOLE", width=128, height=96, params=[100.0, 100.0, 64.0, 48.0])
    segmenter, encoder = make_segmenter("felzenszwalb"), make_encoder("disk")
    threads = torch.get_num_threads()
    try:
        results = []
        for n in (1, 2):
            torch.set_num_threads(n)
            timings: dict[str, float] = {}
            results.append(extract_instances(image, camera, segmenter, encoder, timings=timings))
            assert set(timings) == {"segment", "encode"}
        for field in ("labels", "features", "mean_color", "uv", "size", "global_feature"):
            np.testing.assert_array_equal(getattr(results[0], field), getattr(results[1], field))

        def broken(_):
            raise InputError("no segments for you")

        with pytest.raises(InputError, match="no segments"):
            extract_instances(image, camera, broken, encoder)
    finally:
        torch.set_num_threads(threads)


def _dense_pass_in_a_forked_child(queue) -> None:
    from sgloc_colmap.retrieval.instances2d import _beside_pool

    queue.put(_beside_pool().submit(lambda: "ran").result(timeout=20))


def test_dense_pass_thread_works_in_a_forked_child() -> None:
    """A thread pool inherited through fork has no live thread: the child must get its own."""
    import multiprocessing

    from sgloc_colmap.retrieval.instances2d import _beside_pool

    assert _beside_pool().submit(lambda: 1).result() == 1  # the parent's thread is running
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_dense_pass_in_a_forked_child, args=(queue,))
    child.start()
    child.join(30)
    assert child.exitcode == 0 and queue.get(timeout=1) == "ran"


def test_disk_encoder_pools_a_downscaled_pass() -> None:
    """``scale``: the dense pass runs on the downscaled image and each segment's mean is taken at that size, the
    colour statistics at full size; the pooled descriptors stay those of the full-resolution pass to within a few
    degrees, at an eighth of the network's pixels (0.35)."""
    rng = np.random.default_rng(3)
    image = cv2.resize(rng.random((24, 32, 3), dtype=np.float32), (256, 192), interpolation=cv2.INTER_CUBIC)
    labels = np.repeat(np.repeat(np.arange(4).reshape(2, 2), 96, axis=0), 128, axis=1)
    labels[:8] = -1
    full, full_global = make_encoder({"name": "disk", "scale": 1.0})(image, labels, 4)
    half, half_global = make_encoder("disk")(image, labels, 4)
    assert make_encoder("disk").conf["scale"] == 0.35 and full.shape == half.shape == (4, 128 + 11)
    np.testing.assert_array_equal(full[:, 128:], half[:, 128:])  # colour statistics: full resolution both
    cosines = (full[:, :128] * half[:, :128]).sum(1)
    assert cosines.min() > 0.9 and float(full_global @ half_global) > 0.9
    assert not np.allclose(full[:, :128], half[:, :128])  # another pass


def test_segment_means_against_a_loop() -> None:
    rng = np.random.default_rng(0)
    values, labels = rng.random((30, 40, 5), dtype=np.float32), rng.integers(-1, 4, (30, 40))
    labels[labels == 2] = 3  # segment 2 empty
    means = segment_means(values, labels, 5)  # segment 4 beyond the labels
    expected = [values[labels == k].mean(0) if (labels == k).any() else np.zeros(5) for k in range(5)]
    np.testing.assert_allclose(means, expected, rtol=1e-5, atol=1e-6)
    assert means.dtype == np.float32


@pytest.fixture(scope="module")
def trained_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The corridor of tests/test_submaps.py, 33 views, 9 submaps, trained with the colour encoder."""
    map_dir = make_map(tmp_path_factory.mktemp("retrieval"), np.linspace(-4.0, 4.0, 33))
    build_submaps(map_dir, {"interval": 1.0, "side": 3.0, "max_points": 32})
    info = train_retrieval(map_dir, {"encoder": "color", "epochs": 60, "min_steps": 0, "batch_size": 64, "lr": 3e-4,
                                     "instance_dropout": 0.1, "dim": DIM, "hidden": 64, "num_points": 16})
    assert info["training"]["num_pairs"] == 33 and info["num_submaps"] == 9
    assert info["training"]["epoch_losses"][-1] < 0.5 * info["training"]["epoch_losses"][0]
    return map_dir


QUERY_XS = np.linspace(-3.9, 3.9, 12) + 0.13  # between the mapping views, never trained on
CAMERA = pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT, params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2])


def query_image(x: float) -> np.ndarray:
    xyz, rgb, _ = corridor(np.random.default_rng(0))
    return splat_image(xyz, rgb, camera_pose(x))


def test_training_reaches_high_recall(trained_map: Path) -> None:
    retriever = SemanticRetriever.load(trained_map)
    hits = {1: 0, 5: 0}
    for x in QUERY_XS:
        result = retriever.retrieve(query_image(x), CAMERA, k=5)
        assert result.method == "semantic" and result.reason is None and len(result) == 5
        scores = [c.score for c in result]
        assert scores == sorted(scores, reverse=True)
        inside = [retriever.submaps[c.submap_id].contains(np.array([[x, 0.0, 0.0]]))[0] for c in result]
        hits[1] += inside[0]
        hits[5] += any(inside)
        best = result[0]
        np.testing.assert_allclose(best.cam_from_world.matrix(), retriever.submaps[best.submap_id].pose.matrix())
    assert hits[5] == len(QUERY_XS) and hits[1] >= 0.8 * len(QUERY_XS)


def test_query_resolution_and_distortion(trained_map: Path) -> None:
    """A query at twice the map's resolution, given with a SIMPLE_RADIAL camera, is resized and undistorted."""
    import cv2

    retriever = SemanticRetriever.load(trained_map)
    image = cv2.resize(query_image(0.13), (2 * WIDTH, 2 * HEIGHT), interpolation=cv2.INTER_NEAREST)
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=2 * WIDTH, height=2 * HEIGHT,
                             params=[2 * FOCAL, WIDTH, HEIGHT, 0.0])
    query = retriever.describe(image, camera)
    assert query.instances.labels.shape[1] <= WIDTH + 2  # undistortion may add a pixel or two
    result = retriever.rank(query)
    assert retriever.submaps[result[0].submap_id].contains(np.array([[0.13, 0.0, 0.0]]))[0]


def test_pairs_file(trained_map: Path, tmp_path: Path) -> None:
    image_dir = tmp_path / "queries"
    from sgloc_colmap.io import write_image

    names = []
    for k, x in enumerate(QUERY_XS[:3]):
        names.append(f"q/{k}.png")
        write_image(image_dir / names[-1], query_image(x))
    write_image_list(tmp_path / "queries.txt", [(n, CAMERA) for n in names])
    output = tmp_path / "pairs.txt"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    pairs = run_from_args(parser.parse_args(["--map", str(trained_map), "--queries", str(tmp_path / "queries.txt"),
                                             "--output", str(output), "--num_matched", "4",
                                             "--images", str(image_dir)]))
    text = output.read_text()
    assert not text.endswith("\n") and len(text.split("\n")) == 12  # hloc: "query db" lines, no trailing newline
    assert parse_retrieval(output) == pairs and list(pairs) == names
    mapping_names = {f"frame-{k:03d}.png" for k in range(33)}
    submaps = load_submaps(trained_map)
    for x, name in zip(QUERY_XS[:3], names):
        assert len(set(pairs[name])) == 4 and set(pairs[name]) <= mapping_names
        first = int(pairs[name][0][6:9])  # the top submap's own view comes first
        assert any(s.image_name == pairs[name][0] for s in submaps) and abs(-4.0 + 0.25 * first - x) < 1.6
    assert pairs_main(trained_map, tmp_path / "g.txt", 2, queries=tmp_path / "queries.txt", images=image_dir,
                      method="global")
    # A missing query image is skipped with an error; the others still get their pairs.
    write_image_list(tmp_path / "with_missing.txt", [(n, CAMERA) for n in ["q/missing.png", *names[:2]]])
    partial = pairs_main(trained_map, tmp_path / "p.txt", 2, queries=tmp_path / "with_missing.txt", images=image_dir)
    assert list(partial) == names[:2]


def test_pairs_take_hlocs_arguments(trained_map: Path, tmp_path: Path) -> None:
    """hloc's pairs_from_retrieval order (descriptors -> map dir, output, num_matched, query_prefix, query_list,
    db_prefix, db_list, db_model), its flag names, and the keyword call."""
    from sgloc_colmap.io import write_image

    image_dir = tmp_path / "queries"
    names = [f"q/{k}.png" for k in range(2)]
    for name, x in zip(names, QUERY_XS):
        write_image(image_dir / name, query_image(x))
    with_intrinsics = tmp_path / "queries.txt"
    write_image_list(with_intrinsics, [(n, CAMERA) for n in names])
    reference = pairs_main(map_dir=trained_map, queries=with_intrinsics, output=tmp_path / "kw.txt", num_matched=3,
                           images=image_dir)
    bare = tmp_path / "names.txt"
    write_image_list(bare, names)  # an hloc image list without intrinsics: COLMAP's camera guess
    by_list = pairs_main(trained_map, tmp_path / "list.txt", 3, None, bare, images=image_dir)
    by_prefix = pairs_main(trained_map, tmp_path / "prefix.txt", 3, "q/", images=image_dir)
    assert list(by_list) == list(by_prefix) == list(reference) == names
    assert by_list == by_prefix and all(len(v) == 3 for v in by_list.values())
    allowed = [f"frame-{k:03d}.png" for k in range(0, 33, 2)]
    restricted = pairs_main(trained_map, tmp_path / "db.txt", 3, query_list=names, db_list=allowed,
                            images=image_dir)
    assert all(set(v) <= set(allowed) for v in restricted.values())
    assert pairs_main(trained_map, tmp_path / "dbp.txt", 2, query_list=names, db_prefix="frame-00",
                      images=image_dir)["q/0.png"][0].startswith("frame-00")
    with pytest.raises(InputError, match="name the queries"):
        pairs_main(trained_map, tmp_path / "none.txt", 3, images=image_dir)
    with pytest.raises(InputError, match="none of the map's mapping images"):
        pairs_main(trained_map, tmp_path / "none.txt", 3, query_list=names, db_prefix="nothing", images=image_dir)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--descriptors", str(trained_map), "--output", str(tmp_path / "cli.txt"),
                              "--num_matched", "3", "--query_prefix", "q/", "--images", str(image_dir)])
    assert run_from_args(args) == by_prefix


def test_no_segments_falls_back_to_global(trained_map: Path) -> None:
    retriever = SemanticRetriever.load(trained_map)
    retriever.segmenter = lambda image: np.full(image.shape[:2], -1, np.int32)
    result = retriever.retrieve(query_image(1.13), CAMERA, k=3)
    assert result.method == "global" and "no segments" in result.reason and len(result) == 3
    assert retriever.submaps[result[0].submap_id].contains(np.array([[1.13, 0.0, 0.0]]))[0]


def test_map_without_model_and_empty_submaps(trained_map: Path, tmp_path: Path,
                                             caplog: pytest.LogCaptureFixture) -> None:
    copy = tmp_path / "map"
    shutil.copytree(trained_map, copy)
    # Submaps rebuilt after training: the model no longer fits them, which is said, and global features rank.
    build_submaps(copy, {"interval": 2.0})
    result = SemanticRetriever.load(copy, conf={"encoder": "color"}).retrieve(query_image(0.5), CAMERA, k=2)
    assert result.method == "global" and "trained on other submaps" in result.reason
    shutil.rmtree(copy / RETRIEVAL_DIR)
    retriever = SemanticRetriever.load(copy, conf={"encoder": "color"})
    assert "no trained retrieval model" in caplog.text
    result = retriever.retrieve(query_image(-2.87), CAMERA, k=2)
    assert result.method == "global" and "no trained retrieval model" in result.reason
    assert retriever.submaps[result[0].submap_id].contains(np.array([[-2.87, 0.0, 0.0]]))[0]
    # ... and without the mapping images either: submaps in id order, said so.
    blind = SemanticRetriever.load(copy, conf={"encoder": "color"}, image_dir=tmp_path / "nowhere")
    result = blind.retrieve(query_image(-2.87), CAMERA, k=3)
    assert result.method == "none" and "mapping images unavailable" in result.reason
    assert [c.submap_id for c in result] == [0, 1, 2] and all(c.score == 0.0 for c in result)
    # A submap with no instances (a view far from everything) ranks last, with score -1.
    far = make_map(tmp_path / "far", np.concatenate([np.linspace(-4.0, 4.0, 9), [30.0]]))
    submaps = build_submaps(far, {"interval": 1.0, "side": 3.0, "max_points": 16})
    assert not submaps[-1].instances and "have no instances" in caplog.text
    train_retrieval(far, {"encoder": "color", "epochs": 1, "min_steps": 0, "dim": DIM, "hidden": 32, "num_points": 8})
    result = SemanticRetriever.load(far).retrieve(query_image(0.0), CAMERA, k=len(submaps))
    assert result.method == "semantic" and result[-1].submap_id == submaps[-1].id and result[-1].score == -1.0


def test_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown instance encoder"):
        make_encoder("resnet")
    with pytest.raises(InputError, match="needs weights"):
        make_encoder("clip")
    fake = tmp_path / "clip.pt"
    fake.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="open_clip|cannot load"):
        make_encoder({"name": "clip", "checkpoint": str(fake)})
    with pytest.raises(InputError, match="unknown retrieval option"):
        make_retrieval_conf({"learning_rate": 1.0})
    with pytest.raises(InputError, match="multiple of heads"):
        make_retrieval_conf(dim=30)
    bare = make_map(tmp_path / "bare", np.array([-1.0, 0.0, 1.0]), with_instances=False)
    with pytest.raises(InputError, match="no submaps"):
        train_retrieval(bare, {"encoder": "color"})
    with pytest.raises(InputError, match="no submaps"):
        SemanticRetriever.load(bare)
    build_submaps(bare, {"interval": 0.9})
    with pytest.raises(InputError, match="nothing to train"):
        train_retrieval(bare, {"encoder": "color"})
