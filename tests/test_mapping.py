"""Unit tests of the mapping building blocks: .ply layout, initialisation, density control, losses, identities."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from kornia.filters import get_gaussian_kernel1d
from kornia.metrics import ssim as kornia_ssim

from sgloc_colmap.errors import InputError
from sgloc_colmap.mapping import make_conf
from sgloc_colmap.mapping.densify import DensityControl, reset_opacities
from sgloc_colmap.mapping.gaussians import GaussianModel, exponential_lr, init_params, nearest_neighbor_scales
from sgloc_colmap.mapping.identity import IdentityClassifier, identity_loss, knn_kl_loss, predict
from sgloc_colmap.mapping.instances import assign_instances, class_to_instance, clean_instances, instance_table
from sgloc_colmap.mapping.losses import _blur_conv, _blur_opencv, photometric_loss, psnr, sparse_depth_loss, ssim
from sgloc_colmap.mapping.optim import Adam
from sgloc_colmap.mapping.ply import field_names, params_from_fields, read_ply, write_ply
from sgloc_colmap.mapping.rendering import render

INRIA_DEGREE3 = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
                 + [f"f_rest_{i}" for i in range(45)] + ["opacity", "scale_0", "scale_1", "scale_2"]
                 + ["rot_0", "rot_1", "rot_2", "rot_3"])


def random_params(n: int, degree: int = 3, dim: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    quats = torch.nn.functional.normalize(torch.randn(n, 4, generator=g), dim=-1)
    return {"means": torch.randn(n, 3, generator=g), "sh0": torch.randn(n, 1, 3, generator=g),
            "shN": torch.randn(n, (degree + 1) ** 2 - 1, 3, generator=g), "opacities": torch.randn(n, generator=g),
            "scales": torch.randn(n, 3, generator=g) - 3, "quats": quats, "identity": torch.randn(n, dim, generator=g)}


# --- .ply -------------------------------------------------------------------------------------------------

def test_ply_round_trip_and_inria_layout(tmp_path):
    params = random_params(50)
    ids = torch.randint(0, 7, (50,))
    confidence = torch.rand(50)
    path = tmp_path / "splats.ply"
    write_ply(path, params, ids, confidence)
    header = path.read_bytes().split(b"end_header\n")[0].decode().splitlines()
    assert header[:2] == ["ply", "format binary_little_endian 1.0"] and "element vertex 50" in header
    names = [line.split()[2] for line in header if line.startswith("property")]
    assert names[: len(INRIA_DEGREE3)] == INRIA_DEGREE3  # viewers find the 3DGS fields where they expect them
    assert names[len(INRIA_DEGREE3):] == [f"obj_dc_{i}" for i in range(16)] + ["instance_id", "instance_confidence"]
    assert all(line.startswith("property float ") for line in header if line.startswith("property"))
    assert names == field_names(45, 16)

    fields = read_ply(path)
    # f_rest is channel-major (INRIA): f_rest_{c * 15 + k} is coefficient k + 1 of channel c.
    assert np.allclose(fields["f_rest_16"], params["shN"][:, 1, 1].numpy())
    assert np.allclose(fields["f_rest_30"], params["shN"][:, 0, 2].numpy())
    assert np.allclose(fields["nx"], 0)
    back, back_ids, back_conf = params_from_fields(fields, path)
    for name, value in params.items():
        assert torch.allclose(back[name], value), name
    assert torch.equal(back_ids, ids) and torch.allclose(back_conf, confidence)


@pytest.mark.parametrize("degree, dim", [(0, 16), (1, 0)])
def test_ply_round_trip_without_sh_rest_or_identity(tmp_path, degree, dim):
    params = random_params(8, degree=degree, dim=dim)
    write_ply(tmp_path / "s.ply", params, torch.zeros(8, dtype=torch.int64), torch.zeros(8))
    back, _, _ = params_from_fields(read_ply(tmp_path / "s.ply"), tmp_path / "s.ply")
    for name, value in params.items():
        assert back[name].shape == value.shape and torch.allclose(back[name], value), name


def test_ply_reader_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_ply(tmp_path / "none.ply")
    (tmp_path / "a.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n")
    with pytest.raises(InputError, match="binary little-endian"):
        read_ply(tmp_path / "a.ply")
    write_ply(tmp_path / "b.ply", random_params(5, degree=0), torch.zeros(5), torch.zeros(5))
    data = (tmp_path / "b.ply").read_bytes()
    (tmp_path / "b.ply").write_bytes(data[:-8])
    with pytest.raises(InputError, match="truncated"):
        read_ply(tmp_path / "b.ply")
    with pytest.raises(InputError, match="missing properties"):
        params_from_fields({"x": np.zeros(1, np.float32)}, "c.ply")


# --- initialisation and optimiser -------------------------------------------------------------------------

def test_init_from_points_uses_nearest_neighbour_scales():
    grid = np.stack(np.meshgrid(*[np.arange(6) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    dist = nearest_neighbor_scales(grid, k=3)
    assert np.allclose(dist[(grid > 0.05).all(1) & (grid < 0.45).all(1)], 0.1)  # interior: 6 neighbours at 0.1
    rgb = np.random.default_rng(0).random((len(grid), 3))
    conf = make_conf("cpu", sh_degree=2)
    params = init_params(grid, rgb, conf, torch.Generator().manual_seed(0))
    assert torch.allclose(torch.exp(params["scales"]), torch.tensor(dist, dtype=torch.float32)[:, None].expand(-1, 3))
    assert torch.allclose(torch.sigmoid(params["opacities"]), torch.tensor(conf.init_opacity))
    colours = params["sh0"][:, 0] * 0.28209479177387814 + 0.5
    assert torch.allclose(colours, torch.tensor(rgb, dtype=torch.float32), atol=1e-6)
    assert params["shN"].shape == (len(grid), 8, 3) and not params["shN"].any()
    assert torch.equal(params["quats"][:, 0], torch.ones(len(grid))) and params["identity"].shape == (len(grid), 16)


def test_position_learning_rate_decays_exponentially():
    assert exponential_lr(0, 1e-2, 1e-4, 100) == pytest.approx(1e-2)
    assert exponential_lr(50, 1e-2, 1e-4, 100) == pytest.approx(1e-3)
    assert exponential_lr(100, 1e-2, 1e-4, 100) == pytest.approx(1e-4)
    conf = make_conf("gpu", iterations=100)  # the standard 3DGS / Gaussian Grouping learning rates
    model = GaussianModel(random_params(4, degree=1), conf, extent=2.0)
    assert model.optimizer.lr == pytest.approx({"means": 1.6e-4 * 2, "sh0": 2.5e-3, "shN": 2.5e-3 / 20,
                                                "opacities": 0.025, "scales": 5e-3, "quats": 1e-3, "identity": 2.5e-3})
    assert model.update_lr(100) == pytest.approx(1.6e-6 * 2)


def test_adam_takes_torch_adams_steps_and_resumes_from_either_state():
    g = torch.Generator().manual_seed(0)
    start = {"a": torch.randn(50, 3, generator=g), "b": torch.randn(7, generator=g)}
    grads = [{k: torch.randn(v.shape, generator=g) for k, v in start.items()} for _ in range(8)]

    def ours(params):
        return Adam(params, {"a": 0.01, "b": 0.05}, eps=1e-15)

    def torchs(params):
        return torch.optim.Adam([{"params": [params["a"]], "lr": 0.01}, {"params": [params["b"]], "lr": 0.05}],
                                eps=1e-15, foreach=False)

    def run(make, initial, first, last, resume=None):
        params = {k: torch.nn.Parameter(v.clone()) for k, v in initial.items()}
        opt = make(params)
        if resume is not None:
            opt.load_state_dict(resume)
        for i in range(first, last):
            for k, p in params.items():
                p.grad = grads[i][k].clone()
            lr = 0.01 / (i + 1)  # a schedule, as the positions'
            if isinstance(opt, Adam):
                opt.lr["a"] = lr
            else:
                opt.param_groups[0]["lr"] = lr
            opt.step()
        return {k: p.detach() for k, p in params.items()}, opt

    mine, _ = run(ours, start, 0, 8)
    reference, _ = run(torchs, start, 0, 8)
    assert all(torch.equal(mine[k], reference[k]) for k in start)  # the same arithmetic, bit for bit
    # resumed halfway from our state and from torch's (a checkpoint written with torch's optimizer)
    half, ours_half = run(ours, start, 0, 4)
    _, torch_half = run(torchs, start, 0, 4)
    for state in (ours_half.state_dict(), torch_half.state_dict()):
        resumed, opt = run(ours, half, 4, 8, resume=state)
        assert all(torch.equal(resumed[k], reference[k]) for k in start)
        assert opt.state["a"]["step"] == 8 and opt.state["b"]["step"] == 8
    with pytest.raises(ValueError, match="not parameters"):
        Adam({"a": torch.zeros(1)}, {"c": 0.1})


# --- density control ----------------------------------------------------------------------------------------

def _model_for_density(conf) -> GaussianModel:
    """Gaussian 0: small, high gradient (clone); 1: large, high gradient (split); 2: low gradient; 3: transparent."""
    params = random_params(4, degree=1)
    params["scales"] = torch.log(torch.tensor([[0.005] * 3, [0.5, 0.1, 0.1], [0.005] * 3, [0.005] * 3]))
    params["opacities"] = torch.logit(torch.tensor([0.5, 0.5, 0.5, 0.001]))
    params["means"] = torch.tensor([[0.0, 0, 0], [5.0, 0, 0], [0, 5.0, 0], [0, 0, 5.0]])
    return GaussianModel(params, conf, extent=1.0)


def _set_grads(density: DensityControl, grads: list[float]) -> None:
    density.grad_sum = torch.tensor(grads) * 2
    density.count = torch.full((len(grads),), 2.0)


def test_densify_clones_splits_and_prunes():
    conf = make_conf("cpu", densify_grad_threshold=2e-4, percent_dense=0.01, min_opacity=0.005)
    model = _model_for_density(conf)
    # Adam state exists for every row before densification: the kept rows keep theirs.
    model.params["means"].grad = torch.ones(4, 3)
    model.optimizer.step()
    before = model.optimizer.state["means"]["exp_avg"].clone()
    old = {k: v.detach().clone() for k, v in model.params.items()}
    density = DensityControl(4)
    _set_grads(density, [1e-3, 1e-3, 1e-5, 1e-3])  # Gaussian 3 is cloned, then its clone and itself pruned
    stats = density.step(model, conf, prune_large=False, generator=torch.Generator().manual_seed(0))
    assert (stats.cloned, stats.split, stats.pruned) == (2, 1, 2)
    # Kept: 0, 2, clone of 0, two halves of 1.
    assert len(model) == 5
    means = model.params["means"].detach()
    assert torch.equal(means[0], old["means"][0]) and torch.equal(means[1], old["means"][2])
    assert torch.equal(means[2], old["means"][0])
    halves = means[3:]
    assert ((halves - old["means"][1]).norm(dim=1) < 2.0).all() and not torch.equal(halves[0], halves[1])
    assert torch.allclose(torch.exp(model.params["scales"][3:]), torch.exp(old["scales"][1]) / 1.6)
    state = model.optimizer.state["means"]
    assert torch.equal(state["exp_avg"][:2], before[[0, 2]]) and not state["exp_avg"][2:].any()
    assert all(model.params[k].shape[0] == 5 for k in model.params)
    assert len(density.grad_sum) == 5 and not density.grad_sum.any()  # statistics reset


def test_densify_respects_the_budget_and_prunes_large():
    conf = make_conf("cpu", densify_grad_threshold=2e-4, max_gaussians=5, max_screen_size=20, max_world_size=10.0)
    model = _model_for_density(conf)
    density = DensityControl(4)
    _set_grads(density, [1e-3, 2e-3, 1e-5, 1e-5])  # room for one: the split (largest gradient) wins
    stats = density.step(model, conf, prune_large=False, generator=torch.Generator().manual_seed(0))
    assert (stats.cloned, stats.split) == (0, 1) and len(model) == 4  # 5 - 1 pruned
    for _ in range(3):
        _set_grads(density, [1.0] * len(model))
        density.step(model, conf, prune_large=False, generator=torch.Generator().manual_seed(0))
        assert len(model) <= conf.max_gaussians
    density.max_radii = torch.tensor([30.0] + [1.0] * (len(model) - 1))
    n = len(model)
    density.step(model, conf, prune_large=True, generator=torch.Generator().manual_seed(0), densify=False)
    assert len(model) == n - 1


def test_densify_statistics_from_absolute_gradients():
    """absgrad (AbsGS): the statistics sum each pixel's |gradient|, at least the signed sum's norm per Gaussian,
    and more where a Gaussian's pixels pull it apart; a render without absgrad cannot give them."""
    g = torch.Generator().manual_seed(0)
    n = 40
    params = random_params(n, degree=0, seed=1)
    params["means"] = torch.cat([torch.rand(n, 2, generator=g) * 2 - 1, torch.rand(n, 1, generator=g) * 2 + 3], 1)
    params["scales"] = torch.full((n, 3), math.log(0.08))
    model = GaussianModel(params, make_conf("cpu"), extent=1.0)
    K = torch.tensor([[40.0, 0, 24], [0, 40.0, 16], [0, 0, 1]])
    target = torch.rand(32, 48, 3, generator=g)
    stats = {}
    for absgrad in (False, True):
        out = render(model.splats(with_identity=False), torch.eye(4), K, 48, 32, 0, backend="cpu", absgrad=absgrad)
        out["meta"]["means2d"].retain_grad()
        (out["rgb"] - target).abs().mean().backward()
        density = DensityControl(n)
        density.accumulate(out["meta"], out["ids"], absgrad=absgrad)
        stats[absgrad] = density.grad_sum
        if not absgrad:
            with pytest.raises(RuntimeError, match="absgrad=True"):
                density.accumulate(out["meta"], out["ids"], absgrad=True)
    seen = stats[False] > 0
    assert seen.sum() > n // 2
    assert (stats[True][seen] >= stats[False][seen] * (1 - 1e-5)).all()
    assert (stats[True][seen] > stats[False][seen] * 1.01).any()


def test_opacity_reset_caps_opacities_and_zeroes_moments():
    conf = make_conf("cpu")
    model = GaussianModel(random_params(6, degree=0), conf, extent=1.0)
    model.params["opacities"].grad = torch.ones(6)
    model.optimizer.step()
    reset_opacities(model)
    assert float(torch.sigmoid(model.params["opacities"].detach()).max()) <= 0.01 + 1e-6
    assert not model.optimizer.state["opacities"]["exp_avg"].any()


# --- losses -------------------------------------------------------------------------------------------------

def reference_ssim(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The 3DGS reference formula (11x11 Gaussian window, zero padding), differentiated by autograd."""
    k = get_gaussian_kernel1d(11, 1.5, dtype=pred.dtype).reshape(-1)
    window = (k[:, None] * k[None]).expand(3, 1, 11, 11)
    blur = lambda t: torch.nn.functional.conv2d(t, window, padding=5, groups=3)  # noqa: E731
    x, y = pred.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None]
    mx, my = blur(x), blur(y)
    vx, vy, cov = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    return (((2 * mx * my + c1) * (2 * cov + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))).mean()


def test_ssim_matches_the_reference_formula_and_its_gradient():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(7, 9, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(7, 9, 3, generator=g, dtype=torch.float64)
    assert float(ssim(a, b).detach()) == pytest.approx(float(reference_ssim(a, b).detach()), abs=1e-12)
    mine, = torch.autograd.grad(ssim(a, b), a)
    ref, = torch.autograd.grad(reference_ssim(a, b), a)
    assert torch.allclose(mine, ref, atol=1e-12)
    # On natural-ish images kornia's SSIM (reflect padding) differs only at the borders.
    x = torch.rand(40, 50, 3, generator=g)
    y = (x + 0.05 * torch.randn(40, 50, 3, generator=g)).clamp(0, 1)
    theirs = kornia_ssim(x.permute(2, 0, 1)[None], y.permute(2, 0, 1)[None], 11).mean()
    assert float(ssim(x, y)) == pytest.approx(float(theirs), abs=0.02)


def test_ssim_blur_opencv_and_convolution_agree():
    """The CPU's OpenCV blur and the convolution that other devices use, on 3- and 1-channel maps."""
    g = torch.Generator().manual_seed(0)
    maps = [torch.rand(13, 17, 3, generator=g, dtype=torch.float64), torch.rand(13, 17, 1, generator=g,
                                                                                dtype=torch.float64)]
    kernel = get_gaussian_kernel1d(11, 1.5, dtype=torch.float64).reshape(-1)
    for mine, theirs in zip(_blur_opencv(maps, kernel), _blur_conv(maps, kernel)):
        assert mine.shape == theirs.shape and torch.allclose(mine, theirs, atol=1e-12)


def test_losses_and_metrics():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(30, 40, 3, generator=g)
    b = (a + 0.1 * torch.randn(30, 40, 3, generator=g)).clamp(0, 1)
    expected = reference_ssim(a, b)
    assert float(ssim(a, b)) == pytest.approx(float(expected), abs=1e-5)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    assert float(photometric_loss(a, a)) == pytest.approx(0.0, abs=1e-6)
    l1 = float((a - b).abs().mean())
    assert float(photometric_loss(b, a, 0.0)) == pytest.approx(l1)
    assert float(photometric_loss(b, a, 0.2)) == pytest.approx(0.8 * l1 + 0.2 * (1 - float(expected)), rel=1e-4)
    assert psnr(a * 0 + 0.5, a * 0 + 0.6) == pytest.approx(20.0)


# --- identities and instances -------------------------------------------------------------------------------

def test_sparse_depth_loss_samples_at_colmap_pixel_centres_and_has_gradients():
    h, w = 6, 8
    K = torch.tensor([[4.0, 0, 4.0], [0, 4.0, 3.0], [0, 0, 1]], dtype=torch.float64)
    # depth 1 + column index: pixel column j is centred at u = j + 0.5 (COLMAP)
    depth = (1.0 + torch.arange(w, dtype=torch.float64)).expand(h, w).clone().requires_grad_(True)
    alpha = torch.ones(h, w, dtype=torch.float64)
    alpha[:, -1] = 0.0  # transparent last column: its points are skipped
    u = torch.tensor([2.5, 5.0, 7.5], dtype=torch.float64)  # centre of column 2, between 4 and 5, column 7
    z = torch.tensor([2.0, 8.0, 3.0], dtype=torch.float64)
    points = torch.stack([(u - 4.0) / 4.0 * z, torch.zeros(3, dtype=torch.float64), z], dim=1)
    points[1, 1] = 0.25 * z[1]  # v = 4: still inside
    behind = torch.tensor([[0.0, 0.0, -1.0]], dtype=torch.float64)
    loss = sparse_depth_loss(depth, alpha, torch.cat([points, behind]), K)
    expected = (abs(3.0 - 2.0) / 2.0 + abs(5.5 - 8.0) / 8.0) / 2  # bilinear: 5.0 is halfway between 5 and 6
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-9)
    loss.backward()
    assert depth.grad[:, 2].sum() > 0 and depth.grad[:, 4:6].sum() < 0 and depth.grad[:, 7].abs().sum() == 0
    assert sparse_depth_loss(depth.detach(), alpha, behind, K) is None
    assert sparse_depth_loss(depth.detach(), torch.zeros(h, w, dtype=torch.float64), points, K) is None


def test_identity_loss_is_the_cross_entropy_over_labelled_pixels_with_its_gradients():
    g = torch.Generator().manual_seed(0)
    classifier = IdentityClassifier(16, 5).double()
    identity = torch.randn(6, 7, 16, generator=g, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 5, (6, 7), generator=g)
    params = [identity, classifier.linear.weight, classifier.linear.bias]
    mine = identity_loss(identity, labels, classifier)
    logits = classifier(identity).reshape(-1, 5)
    reference = torch.nn.functional.cross_entropy(logits, labels.reshape(-1), ignore_index=0) / math.log(5)
    assert float(mine.detach()) == pytest.approx(float(reference.detach()), abs=1e-12)
    for a, b in zip(torch.autograd.grad(mine, params), torch.autograd.grad(reference, params)):
        assert torch.allclose(a, b, atol=1e-12)


def test_identity_training_separates_two_objects():
    """Two clusters of Gaussians seen in masks as instances 1 and 2: identity CE + 3D KNN KL separate them."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    means = torch.cat([torch.randn(200, 3, generator=g) * 0.1, torch.randn(200, 3, generator=g) * 0.1 + 2.0])
    identity = torch.nn.Parameter(torch.randn(400, 16, generator=g) * 0.1)
    classifier = IdentityClassifier(16, 3)
    optimizer = torch.optim.Adam([{"params": [identity], "lr": 0.01}, {"params": classifier.parameters(), "lr": 0.01}])
    # An 8x16 "rendered identity image": pixels alternate between a Gaussian of object 1 and one of object 2.
    labels = torch.tensor([1, 2]).repeat(64).reshape(8, 16)
    for it in range(80):
        idx = torch.stack([torch.randint(0, 200, (64,), generator=g), torch.randint(200, 400, (64,), generator=g)], 1)
        loss = identity_loss(identity[idx].reshape(8, 16, 16), labels, classifier)
        loss = loss + 2.0 * knn_kl_loss(means, identity, classifier, 5, 100, torch.Generator().manual_seed(it))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    ids, confidence = assign_instances(identity.detach(), classifier, 0.5)
    assert (ids[:200] == 1).float().mean() > 0.95 and (ids[200:] == 2).float().mean() > 0.95
    pred, _ = predict(identity.detach(), classifier)
    assert set(pred.tolist()) <= {1, 2}  # class 0 ("unassigned") is never predicted
    unlabelled = torch.zeros(2, 2, dtype=torch.int64)
    assert float(identity_loss(identity[:4].reshape(2, 2, 16), unlabelled, classifier).detach()) == 0


def test_instances_are_cleaned_and_tabulated():
    g = torch.Generator().manual_seed(0)
    means = torch.cat([torch.randn(100, 3, generator=g) * 0.1, torch.randn(100, 3, generator=g) * 0.1 + 3.0,
                       torch.rand(30, 3, generator=g) * 6.0, torch.rand(400, 3, generator=g) * 6.0])
    # 5: scattered among unlabelled Gaussians (0); 4: a tiny instance inside instance 1.
    ids = torch.cat([torch.full((100,), 1), torch.full((100,), 2), torch.full((30,), 5),
                     torch.zeros(400, dtype=torch.int64)])
    ids[7] = 4
    cleaned = clean_instances(means, ids, k=8, min_gaussians=5, min_cohesion=0.3)
    assert set(cleaned.unique().tolist()) == {0, 1, 2}
    assert (cleaned[:100] == 1).sum() >= 95 and (cleaned[100:200] == 2).sum() >= 95
    lut = class_to_instance(6, cleaned)
    assert lut.tolist() == [0, 1, 2, 0, 0, 0]
    table = instance_table(means, torch.rand(630, 3, generator=g), cleaned)
    assert [row["id"] for row in table] == [1, 2]
    row = table[1]
    assert row["num_gaussians"] == int((cleaned == 2).sum())
    assert np.allclose(row["centroid"], means[cleaned == 2].mean(0).tolist(), atol=1e-5)
    assert all(lo <= c <= hi for lo, c, hi in zip(row["bbox_min"], row["centroid"], row["bbox_max"]))
    assert set(row) == {"id", "num_gaussians", "centroid", "mean_color", "bbox_min", "bbox_max"}


def test_configuration_presets_and_errors():
    cpu, gpu = make_conf("cpu"), make_conf("gpu")
    assert cpu.iterations < gpu.iterations == 30_000 and cpu.max_gaussians < gpu.max_gaussians
    assert gpu.at(gpu.densify_until_fraction) == 15_000 and gpu.every(gpu.opacity_reset_every_fraction) == 3000
    assert make_conf("cpu", iterations=None, seed=4).iterations == cpu.iterations  # None keeps the preset
    with pytest.raises(InputError, match="unknown mapping option"):
        make_conf("cpu", learning_rate=1)
    with pytest.raises(InputError, match="iterations"):
        make_conf("cpu", iterations=0)
    assert math.isclose(make_conf({"iterations": 10}).sh_increase_every_fraction, 1000 / 30_000)


def test_frustum_cull_keeps_every_gaussian_the_rasterizer_draws():
    from sgloc_colmap.mapping.rendering import frustum_cull
    from sgloc_colmap.render import rasterize
    from sgloc_colmap.render.synthetic import random_scene

    scene = random_scene(3000, 64, 48, seed=1)
    viewmat = scene.viewmats[0].clone()
    viewmat[:3, 3] += torch.tensor([1.5, 0.5, -1.0])  # many Gaussians now outside or behind
    _, _, meta = rasterize(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, viewmat[None],
                           scene.Ks, 64, 48)
    drawn = set(torch.nonzero(meta["radii"][0] > 0).squeeze(1).tolist())
    kept = frustum_cull(scene.means, 3 * scene.scales.amax(dim=-1), viewmat, scene.Ks[0], 64, 48)
    assert drawn <= set(kept.tolist()) and len(kept) < 3000


def test_near_fraction_leaves_out_a_floater_in_front_of_the_camera():
    """A large opaque Gaussian 1 m in front of the camera hides a wall 10 m away; with near_fraction it is culled
    and the render shows the wall. Nothing else changes: the wall's Gaussians all lie beyond the cut."""
    from sgloc_colmap.mapping.gaussians import Splats, rgb_to_sh
    from sgloc_colmap.mapping.rendering import frustum_cull, render

    grid = torch.stack(torch.meshgrid(torch.linspace(-6, 6, 25), torch.linspace(-5, 5, 21), indexing="xy"), -1)
    wall = torch.cat([grid.reshape(-1, 2), torch.full((25 * 21, 1), 10.0)], 1)
    means = torch.cat([wall, torch.tensor([[0.0, 0.0, 1.0]])])
    n = len(means)
    scales = torch.full((n, 3), 0.35)
    scales[-1] = 0.8  # the floater: 1.6 m across, 1 m away
    rgb = torch.full((n, 3), 0.8)
    rgb[-1] = 0.1
    splats = Splats(means, torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(n, 1), scales, torch.full((n,), 0.99),
                    rgb_to_sh(rgb)[:, None], None)
    viewmat, K = torch.eye(4), torch.tensor([[40.0, 0.0, 32.0], [0.0, 40.0, 24.0], [0.0, 0.0, 1.0]])
    radii = 3 * scales.amax(-1)
    assert len(frustum_cull(means, radii, viewmat, K, 64, 48)) == n
    culled = frustum_cull(means, radii, viewmat, K, 64, 48, near_fraction=0.2)
    assert (n - 1) not in culled.tolist() and len(culled) == len(frustum_cull(wall, radii[:-1], viewmat, K, 64, 48))
    plain, cut = (render(splats, viewmat, K, 64, 48, 0, near_fraction=f) for f in (0.0, 0.2))
    assert plain["depth"][24, 32] < 2.0 and plain["rgb"][24, 32].mean() < 0.3
    assert abs(float(cut["depth"][24, 32]) - 10.0) < 0.5 and cut["rgb"][24, 32].mean() > 0.6


def test_training_steps_leave_torch_dynamo_unimported():
    """torch's optimizers import torch._dynamo when made; the mapping's own Adam spares every build that."""
    code = ("import sys, torch; from tests.test_mapping import random_params; "
            "from sgloc_colmap.mapping import make_conf; from sgloc_colmap.mapping.gaussians import GaussianModel; "
            "model = GaussianModel(random_params(5, degree=1), make_conf('cpu'), extent=1.0); "
            "model.params['means'].grad = torch.ones(5, 3); model.optimizer.step(); "
            "print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.stdout.strip() == "False"
