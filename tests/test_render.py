"""Tests of sgloc_colmap.render: the cpu (numba) backend against the torch reference, gradients, edge cases."""

from __future__ import annotations

import math
import sys
import types

import pytest
import torch

from sgloc_colmap.errors import InputError
from sgloc_colmap.render import (
    ENV_VAR,
    apply_smoothing_filter_3d,
    backend_cpu,
    rasterize,
    screen_space_grads,
    select_backend,
    smoothing_filter_3d,
)
from sgloc_colmap.render.projection import project_gaussians
from sgloc_colmap.render.sh import sh_bases
from sgloc_colmap.render.synthetic import Scene, random_scene

PARAMS = ("means", "quats", "scales", "opacities", "colors", "viewmats")


def _render(scene: Scene, backend: str, requires_grad: bool = False, fixed: tuple[str, ...] = (), **kwargs):
    """Render ``scene``; with ``requires_grad`` the returned params (but the ``fixed`` ones) are fresh leaves that
    collect gradients."""
    params = {k: v.detach().clone().requires_grad_(requires_grad and k not in fixed)
              for k, v in scene.params().items()}
    out = rasterize(params["means"], params["quats"], params["scales"], params["opacities"], params["colors"],
                    params["viewmats"], scene.Ks, scene.width, scene.height, backend=backend, **kwargs)
    return out, params


def _grads(scene: Scene, backend: str, seed: int = 1, **kwargs) -> dict[str, torch.Tensor]:
    """Gradients of a random linear loss on colours and alphas, w.r.t. every input (but ``fixed`` ones) and
    means2d."""
    (colors, alphas, meta), params = _render(scene, backend, requires_grad=True, **kwargs)
    meta["means2d"].retain_grad()
    gen = torch.Generator().manual_seed(seed)
    w_c = torch.randn(colors.shape, generator=gen, dtype=colors.dtype).to(colors.device)
    w_a = torch.randn(alphas.shape, generator=gen, dtype=alphas.dtype).to(alphas.device)
    ((colors * w_c).sum() + (alphas * w_a).sum()).backward()
    grads = {k: v.grad for k, v in params.items()}
    grads["means2d"] = meta["means2d"].grad
    return grads


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp(min=1e-12))


# ---------------------------------------------------------------------------------------------- forward parity


@pytest.mark.parametrize(
    "n, width, height, channels, cameras",
    [(40, 17, 13, 3, 1), (400, 64, 48, 3, 1), (1500, 96, 72, 19, 2), (3000, 160, 120, 8, 1)],
)
def test_forward_parity(n, width, height, channels, cameras):
    scene = random_scene(n, width, height, channels=channels, n_cameras=cameras, seed=n)
    (c_ref, a_ref, m_ref), _ = _render(scene, "torch")
    (c_cpu, a_cpu, m_cpu), _ = _render(scene, "cpu")
    assert c_cpu.shape == (cameras, height, width, channels)
    assert a_cpu.shape == (cameras, height, width, 1)
    assert (c_cpu - c_ref).abs().max() < 1e-4
    assert (a_cpu - a_ref).abs().max() < 1e-4
    assert a_cpu.mean() > 0.5  # the scene really covers the image
    assert torch.equal(m_cpu["radii"], m_ref["radii"])
    assert torch.equal(m_cpu["flatten_ids"], m_ref["flatten_ids"])
    assert torch.equal(m_cpu["isect_offsets"], m_ref["isect_offsets"])


@pytest.mark.parametrize("mode", ["classic", "antialiased"])
def test_render_without_gradients_is_the_training_forward(mode):
    # a render without gradients against the same kernel filling the cache the backward pass reads: image sides
    # that are not multiples of the block or the tile, two cameras, 19 channels; float64, since the two also
    # project differently (numba in float64 / autograd in the inputs' dtype)
    scene = random_scene(1500, 97, 71, channels=19, n_cameras=2, seed=5, dtype=torch.float64)
    (c_image, a_image, _), _ = _render(scene, "cpu", rasterize_mode=mode)
    (c_train, a_train, _), _ = _render(scene, "cpu", requires_grad=True, rasterize_mode=mode)
    assert (c_image - c_train.detach()).abs().max() < 1e-6
    assert (a_image - a_train.detach()).abs().max() < 1e-6
    assert a_image.mean() > 0.5


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_projection_without_gradients_matches_the_reference(dtype, tol):
    # the cpu backend's numba projection (renders without a gradient) against the autograd one, culled cases too:
    # behind the camera, beyond the far plane, off-screen, below the radius clip
    scene = random_scene(2000, 96, 72, n_cameras=2, seed=21, dtype=dtype)
    scene.means[:50, 2] = -scene.means[:50, 2]
    scene.means[50:100, 0] += 100.0
    scene.means[100:150, 2] += 1e4
    scene.scales[150:200] *= 1e-3  # radius 2: the low-pass' own
    scene.quats[200:250] *= 7.0  # not normalised
    args = (scene.means, scene.quats, scene.scales, scene.viewmats, scene.Ks, scene.width, scene.height, 0.01, 1e3,
            0.3, 2.0)
    for compensate in (False, True):
        ref = project_gaussians(*args, compensate=compensate)
        fast = backend_cpu.project_gaussians(*args, compensate=compensate)
        assert torch.equal(fast.radii, ref.radii)
        assert (ref.radii[:, :200] == 0).all() and (ref.radii > 0).float().mean() > 0.5
        for name in ("means2d", "conics", "depths", "cam_centres") + (("compensations",) if compensate else ()):
            a, b = getattr(fast, name), getattr(ref, name)
            assert a.dtype == dtype and a.shape == b.shape, name
            assert (a - b).abs().max() <= tol * max(1.0, float(b.abs().max())), name
        assert (fast.compensations is None) == (not compensate)


@pytest.mark.parametrize("mode", ["D", "ED", "RGB+D", "RGB+ED"])
def test_depth_modes_parity(mode):
    scene = random_scene(300, 40, 30, seed=3)
    backgrounds = torch.rand(1, 3)
    (c_ref, a_ref, _), _ = _render(scene, "torch", render_mode=mode, backgrounds=backgrounds)
    (c_cpu, a_cpu, _), _ = _render(scene, "cpu", render_mode=mode, backgrounds=backgrounds)
    assert c_cpu.shape[-1] == (1 if mode in ("D", "ED") else 4)
    assert (c_cpu - c_ref).abs().max() < 1e-4 * max(1.0, float(c_ref.abs().max()))
    if mode.endswith("ED"):  # expected depth lies within the depth range of the scene
        depth = c_cpu[..., -1][a_cpu[..., 0] > 0.5]
        assert depth.min() >= 2.0 and depth.max() <= 8.0


def test_sh_parity_and_convention():
    scene = random_scene(300, 40, 30, seed=4)
    scene.colors = 0.3 * torch.randn(300, 16, 3, generator=torch.Generator().manual_seed(0))
    (c_ref, _, _), _ = _render(scene, "torch", sh_degree=3)
    (c_cpu, _, _), _ = _render(scene, "cpu", sh_degree=3)
    assert (c_cpu - c_ref).abs().max() < 1e-4
    # Degree 0 is the constant basis: colour = C0 * coeff + 0.5 whatever the view direction.
    dirs = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    assert torch.allclose(sh_bases(0, dirs), torch.full((5, 1), 0.28209479177387814))
    # Degree 1 is linear in the direction, (-y, z, -x) * C1, as in 3DGS/gsplat.
    assert torch.allclose(sh_bases(1, dirs)[:, 1:], 0.4886025119029199 * torch.stack(
        [-dirs[:, 1], dirs[:, 2], -dirs[:, 0]], dim=-1))


def test_single_gaussian_analytic():
    """One isotropic Gaussian facing the camera: alpha follows gsplat's formula at COLMAP pixel centres."""
    f, z, s, o = 50.0, 4.0, 0.2, 0.8
    width, height = 21, 15
    scene = Scene(
        means=torch.tensor([[0.0, 0.0, z]]), quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        scales=torch.full((1, 3), s), opacities=torch.tensor([o]), colors=torch.ones(1, 1),
        viewmats=torch.eye(4)[None], Ks=torch.tensor([[[f, 0, 10.5], [0, f, 7.5], [0, 0, 1]]]),
        width=width, height=height,
    )
    var = (f * s / z) ** 2 + 0.3  # projected variance + eps2d low-pass
    cols = torch.arange(width) + 0.5 - 10.5
    rows = torch.arange(height) + 0.5 - 7.5
    d2 = rows[:, None] ** 2 + cols[None, :] ** 2
    expected = torch.clamp(o * torch.exp(-0.5 * d2 / var), max=0.99)
    expected = torch.where(expected >= 1 / 255, expected, torch.zeros_like(expected))
    for backend in ("torch", "cpu"):
        (colors, alphas, meta), _ = _render(scene, backend)
        assert torch.allclose(alphas[0, ..., 0], expected, atol=1e-6)
        assert alphas[0, 7, 10, 0] == pytest.approx(o, abs=1e-6)  # pixel (row 7, col 10) is centred at (10.5, 7.5)
        assert torch.allclose(meta["means2d"][0, 0], torch.tensor([10.5, 7.5]))
        assert int(meta["radii"][0, 0]) == math.ceil(3 * math.sqrt(var))
        (depth, _, _), _ = _render(scene, backend, render_mode="ED")
        assert torch.allclose(depth[alphas > 0], torch.tensor(z), atol=1e-5)


# ---------------------------------------------------------------------------------------------- anti-aliasing


def test_antialiased_mode_parity():
    """The 2D mip filter's opacity compensation: cpu against the torch reference, forward and gradients."""
    scene = random_scene(600, 48, 36, channels=3, seed=23)
    scene.scales = scene.scales * 0.2  # many Gaussians below a pixel, where the compensation matters
    (c_ref, a_ref, m_ref), _ = _render(scene, "torch", rasterize_mode="antialiased")
    (c_cpu, a_cpu, m_cpu), _ = _render(scene, "cpu", rasterize_mode="antialiased")
    (c_classic, _, _), _ = _render(scene, "cpu")
    assert (c_cpu - c_ref).abs().max() < 1e-4 and (a_cpu - a_ref).abs().max() < 1e-4
    assert (c_cpu - c_classic).abs().max() > 0.05  # the mode changes the image
    visible = m_cpu["visible"]
    assert (m_cpu["opacities"][visible] < scene.opacities[None].expand_as(visible)[visible]).all()
    ref = _grads(scene, "torch", rasterize_mode="antialiased")
    cpu = _grads(scene, "cpu", rasterize_mode="antialiased")
    for name in PARAMS:
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name


@pytest.mark.parametrize("sigma_px", [0.25, 0.6, 2.0])
def test_antialiased_mode_keeps_a_gaussians_weight(sigma_px):
    """An isotropic Gaussian's summed alpha is o * 2 pi sigma^2 with the mip filter, whatever the low-pass; without
    it the low-pass adds eps2d to the variance and so inflates the weight of small Gaussians (one Gaussian: alpha
    is its weight; the pixels skipped below 1/255 hold < 3 % of it at this opacity)."""
    f, z, o = 100.0, 5.0, 0.95
    d = torch.float64
    scene = Scene(
        means=torch.tensor([[0.0, 0.0, z]], dtype=d), quats=torch.tensor([[1.0, 0, 0, 0]], dtype=d),
        scales=torch.full((1, 3), sigma_px * z / f, dtype=d), opacities=torch.tensor([o], dtype=d),
        colors=torch.ones(1, 1, dtype=d), viewmats=torch.eye(4, dtype=d)[None],
        Ks=torch.tensor([[[f, 0, 20.0], [0, f, 20.0], [0, 0, 1]]], dtype=d), width=40, height=40)
    for backend in ("torch", "cpu"):
        (_, alphas, meta), _ = _render(scene, backend, rasterize_mode="antialiased")
        assert float(meta["opacities"][0, 0]) == pytest.approx(o * sigma_px ** 2 / (sigma_px ** 2 + 0.3), rel=1e-6)
        assert float(alphas.sum()) == pytest.approx(o * 2 * math.pi * sigma_px ** 2, rel=0.03)
    (_, alphas, _), _ = _render(scene, "torch")
    assert float(alphas.sum()) == pytest.approx(o * 2 * math.pi * (sigma_px ** 2 + 0.3), rel=0.03)


def test_smoothing_filter_3d_against_a_loop():
    """The 3D filter is sqrt(0.2) / (the finest focal / depth of the cameras that see a mean)."""
    gen = torch.Generator().manual_seed(3)
    means = torch.cat([torch.rand(200, 3, generator=gen) * torch.tensor([4.0, 3.0, 6.0]) - torch.tensor([2, 1.5, -1]),
                       torch.tensor([[0.0, 0.0, -5.0]])])  # the last one: behind every camera
    scene = random_scene(1, 64, 48, n_cameras=3, seed=5)
    Ks = scene.Ks.clone()
    Ks[1, :2] *= 1.5  # another focal length
    sizes = torch.tensor([[64, 48], [96, 72], [64, 48]])
    got = smoothing_filter_3d(means, scene.viewmats, Ks, sizes, chunk=2)
    expected = []
    for point in means.tolist():
        best = 0.0
        for viewmat, K, (w, h) in zip(scene.viewmats, Ks, sizes.tolist()):
            x, y, zc = (viewmat[:3, :3] @ torch.tensor(point) + viewmat[:3, 3]).tolist()
            if zc <= 0.2:
                continue
            u, v = K[0, 0] * x / zc + K[0, 2], K[1, 1] * y / zc + K[1, 2]
            if -0.15 * w <= u <= 1.15 * w and -0.15 * h <= v <= 1.15 * h:
                best = max(best, float(max(K[0, 0], K[1, 1])) / zc)
        expected.append(0.2 ** 0.5 / best if best else math.nan)
    expected = torch.tensor(expected)
    seen = ~torch.isnan(expected)
    assert seen[:-1].sum() > 100 and not seen[-1]
    assert torch.allclose(got[seen], expected[seen].to(got), rtol=1e-5)
    assert got[-1] == got[seen].max()  # unseen: the largest filter


def test_apply_smoothing_filter_3d_keeps_the_integral_and_has_gradients():
    gen = torch.Generator().manual_seed(4)
    scales = (torch.rand(20, 3, generator=gen, dtype=torch.float64) + 0.05).requires_grad_()
    opacities = torch.rand(20, generator=gen, dtype=torch.float64).requires_grad_()
    filters = torch.rand(20, generator=gen, dtype=torch.float64) * 0.3
    filtered, faded = apply_smoothing_filter_3d(scales, opacities, filters)
    assert torch.allclose(filtered.prod(-1) * faded, scales.prod(-1) * opacities)  # o * |Sigma|^1/2 kept
    assert (filtered >= scales).all() and (faded <= opacities).all()
    assert torch.autograd.gradcheck(lambda s, o: apply_smoothing_filter_3d(s, o, filters), (scales, opacities))
    same, unchanged = apply_smoothing_filter_3d(scales, opacities, torch.zeros(20, dtype=torch.float64))
    assert torch.equal(same, scales) and torch.allclose(unchanged, opacities)


def test_unknown_rasterize_mode_is_an_input_error():
    scene = random_scene(10, 8, 8, seed=1)
    with pytest.raises(InputError, match="rasterize_mode must be one of"):
        _render(scene, "cpu", rasterize_mode="mip")


# ------------------------------------------------------------------------------------------- gradient parity


@pytest.mark.parametrize(
    "n, width, height, channels, cameras, kwargs",
    [
        (300, 40, 30, 3, 1, {}),
        (1200, 72, 56, 19, 2, {"backgrounds": torch.rand(2, 19, generator=torch.Generator().manual_seed(0))}),
        (400, 48, 32, 1, 1, {"render_mode": "RGB+ED"}),
    ],
)
def test_gradient_parity(n, width, height, channels, cameras, kwargs):
    scene = random_scene(n, width, height, channels=channels, n_cameras=cameras, seed=7)
    ref = _grads(scene, "torch", **kwargs)
    cpu = _grads(scene, "cpu", **kwargs)
    for name in PARAMS + ("means2d",):
        assert torch.isfinite(cpu[name]).all(), name
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name
    assert cpu["viewmats"].abs().sum() > 0  # the camera gradient is really there


def test_gradient_parity_where_pixels_stop_compositing():
    """Opaque layers, many per pixel: the forward stops where the transmittance would fall to 1e-4, clamps alpha at
    0.99, and the backward pass replays exactly those decisions from its cache."""
    scene = random_scene(1500, 40, 30, channels=5, overlap=120.0, seed=10)
    scene.opacities = 0.95 + 0.05 * scene.opacities  # alpha reaches its clamp near the centres
    ref = _grads(scene, "torch")
    cpu = _grads(scene, "cpu")
    (_, alphas, _), _ = _render(scene, "cpu")
    assert (1.0 - alphas).min() < 1e-3  # some pixels stopped
    for name in PARAMS + ("means2d",):
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name


@pytest.mark.parametrize("kwargs", [{}, {"rasterize_mode": "antialiased", "render_mode": "RGB+D"},
                                    {"sh_degree": 1}])
def test_gradient_parity_with_the_cameras_fixed(kwargs):
    """The mapping's case: no gradient to the cameras, so the cpu backend projects with its fused kernel and its
    analytic backward, which must give the reference's gradients to the Gaussians."""
    scene = random_scene(1200, 72, 56, channels=3, n_cameras=2, seed=12)
    if "sh_degree" in kwargs:
        scene.colors = 0.3 * torch.randn(1200, 4, 3, generator=torch.Generator().manual_seed(2))
    ref = _grads(scene, "torch", fixed=("viewmats",), **kwargs)
    cpu = _grads(scene, "cpu", fixed=("viewmats",), **kwargs)
    assert cpu["viewmats"] is None
    for name in ("means", "quats", "scales", "opacities", "colors", "means2d"):
        assert torch.isfinite(cpu[name]).all(), name
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name


def _projection_outputs(projection) -> tuple[torch.Tensor, ...]:
    return projection.means2d, projection.conics, projection.depths, projection.compensations


def test_fused_projection_backward_matches_the_reference():
    """Every output's gradient at once, float64, culled and clamped Gaussians included: behind the camera, off
    screen (a culled Gaussian passes its depth's gradient alone), outside the Jacobian's clamped frustum, quaternions
    not normalised."""
    scene = random_scene(2000, 96, 72, n_cameras=2, seed=22, dtype=torch.float64)
    scene.means[:50, 2] = -scene.means[:50, 2]
    scene.means[50:100, 0] += 100.0
    # off the right edge, beyond the 1.3x frustum the Jacobian's tangent is clamped to, and large enough to be seen
    scene.means[100:150, 0] = 0.7 * scene.means[100:150, 2]
    scene.scales[100:150] = 0.1 * scene.means[100:150, 2:]
    scene.quats[200:250] *= 7.0
    args = (scene.width, scene.height, 0.01, 1e3, 0.3, 0.0)
    gen = torch.Generator().manual_seed(3)
    grads = {}
    for name, project in (("reference", project_gaussians), ("fused", backend_cpu.project_gaussians)):
        leaves = [t.detach().clone().requires_grad_(True) for t in (scene.means, scene.quats, scene.scales)]
        outputs = _projection_outputs(project(*leaves, scene.viewmats, scene.Ks, *args, compensate=True))
        if name == "reference":
            weights = [torch.randn(o.shape, generator=gen, dtype=o.dtype) for o in outputs]
        sum((o * w).sum() for o, w in zip(outputs, weights)).backward()
        grads[name] = [t.grad for t in leaves]
    assert (project_gaussians(scene.means, scene.quats, scene.scales, scene.viewmats, scene.Ks, *args).radii[:, 100:150]
            > 0).any()  # some of the clamped ones are on screen
    for fused, ref, name in zip(grads["fused"], grads["reference"], ("means", "quats", "scales")):
        assert _rel_err(fused, ref) < 1e-9, name
    assert grads["fused"][0][:50].abs().sum() > 0  # behind the camera: the depth's gradient alone


def test_fused_projection_gradcheck():
    scene = random_scene(6, 32, 24, n_cameras=2, seed=23, dtype=torch.float64)

    def project(means, quats, scales):
        return _projection_outputs(backend_cpu.project_gaussians(means, quats, scales, scene.viewmats, scene.Ks,
                                                                 scene.width, scene.height, compensate=True))

    inputs = tuple(t.detach().clone().requires_grad_(True) for t in (scene.means, scene.quats, scene.scales))
    assert (backend_cpu.project_gaussians(*inputs, scene.viewmats, scene.Ks, scene.width, scene.height).radii > 0).any()
    assert torch.autograd.gradcheck(project, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
    with pytest.raises(ValueError, match="no gradient to viewmats"):  # never a silently missing camera gradient
        backend_cpu.project_gaussians(*inputs, scene.viewmats.clone().requires_grad_(True), scene.Ks, scene.width,
                                      scene.height)


def test_gradient_parity_sh():
    scene = random_scene(300, 40, 30, seed=8)
    scene.colors = 0.3 * torch.randn(300, 9, 3, generator=torch.Generator().manual_seed(1))
    ref = _grads(scene, "torch", sh_degree=2)
    cpu = _grads(scene, "cpu", sh_degree=2)
    for name in PARAMS:
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name


def test_absgrad_and_screen_space_grads():
    scene = random_scene(300, 40, 30, seed=9)
    results = {}
    for backend in ("torch", "cpu"):
        (colors, alphas, meta), _ = _render(scene, backend, requires_grad=True, absgrad=True)
        meta["means2d"].retain_grad()
        (colors.sum() + alphas.sum()).backward()
        results[backend] = (meta["means2d"].absgrad, meta["means2d"].grad, screen_space_grads(meta))
    absgrad, grad, ndc = results["cpu"]
    assert _rel_err(absgrad, results["torch"][0]) < 1e-3
    assert (absgrad >= grad.abs() - 1e-6).all()  # sum of |per-pixel| >= |sum|
    assert torch.allclose(ndc, grad * torch.tensor([40 / 2, 30 / 2]))
    assert _rel_err(ndc, results["torch"][2]) < 1e-3


# -------------------------------------------------------------------------------------- finite differences


def _tiny_scene() -> Scene:
    """Three large overlapping Gaussians on an 8x6 image, float64: far from every cut-off of the compositor."""
    scene = random_scene(3, 8, 6, channels=2, seed=11, dtype=torch.float64, overlap=3.0)
    scene.means = torch.tensor([[0.0, 0.0, 3.0], [0.3, -0.2, 4.0], [-0.4, 0.3, 5.0]], dtype=torch.float64)
    scene.scales = torch.tensor([[0.5, 0.6, 0.4], [0.7, 0.5, 0.6], [0.9, 0.8, 0.7]], dtype=torch.float64)
    scene.opacities = torch.tensor([0.5, 0.6, 0.7], dtype=torch.float64)
    return scene


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_finite_differences(backend):
    scene = _tiny_scene()

    def render(means, quats, scales, opacities, colors, viewmats):
        colors_out, alphas, _ = rasterize(means, quats, scales, opacities, colors, viewmats, scene.Ks, scene.width,
                                          scene.height, backgrounds=torch.tensor([[0.2, 0.7]], dtype=torch.float64),
                                          backend=backend)
        return colors_out, alphas

    inputs = tuple(v.detach().clone().requires_grad_(True) for v in scene.params().values())
    # The full Jacobian for the fast backend; random directions for the (slow) reference.
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=backend == "torch")


# ------------------------------------------------------------------------------------------------ edge cases


def test_culled_gaussians_behind_offscreen_and_transparent():
    scene = random_scene(200, 32, 24, seed=12)
    scene.means[:20, 2] = -scene.means[:20, 2]  # behind the camera
    scene.means[20:40, 0] += 100.0  # far off-screen to the right
    scene.opacities[40:60] = 0.0
    reference = None
    for backend in ("torch", "cpu"):
        (colors, alphas, meta), params = _render(scene, backend, requires_grad=True)
        assert not meta["visible"][0, :40].any()
        assert (meta["radii"][0, :40] == 0).all()
        (colors.sum() + alphas.sum()).backward()
        for name, p in params.items():
            assert torch.isfinite(p.grad).all(), name
        assert (params["means"].grad[:40] == 0).all()
        assert (params["opacities"].grad[40:60] == 0).all()  # never composited: alpha < 1/255
        if reference is None:
            reference = colors.detach()
        assert (colors.detach() - reference).abs().max() < 1e-4
    # Removing the culled / transparent Gaussians changes nothing.
    keep = torch.arange(60, 200)
    trimmed = Scene(scene.means[keep], scene.quats[keep], scene.scales[keep], scene.opacities[keep],
                    scene.colors[keep], scene.viewmats, scene.Ks, scene.width, scene.height)
    (colors_trim, _, _), _ = _render(trimmed, "cpu")
    assert (colors_trim - reference).abs().max() < 1e-5


def test_zero_opacity_shows_background():
    scene = random_scene(50, 16, 16, seed=13)
    scene.opacities = torch.zeros(50)
    bg = torch.tensor([[0.1, 0.2, 0.3]])
    for backend in ("torch", "cpu"):
        (colors, alphas, _), _ = _render(scene, backend, backgrounds=bg)
        assert torch.allclose(colors, bg.expand(16, 16, 3)[None])
        assert (alphas == 0).all()


@pytest.mark.parametrize("scale", [1e-6, 50.0])
def test_tiny_and_huge_scales(scale):
    scene = random_scene(60, 32, 24, seed=14)
    scene.scales = scale * torch.tensor([1.0, 0.6, 0.3]).expand(60, 3)  # anisotropic: quats matter
    ref = _grads(scene, "torch")
    cpu = _grads(scene, "cpu")
    (c_ref, _, m_ref), _ = _render(scene, "torch")
    (c_cpu, _, m_cpu), _ = _render(scene, "cpu")
    assert (c_cpu - c_ref).abs().max() < 1e-4
    assert m_cpu["visible"].any()
    for name in PARAMS:
        assert torch.isfinite(cpu[name]).all()
        if ref[name].abs().sum() > 0:
            assert _rel_err(cpu[name], ref[name]) < 1e-3, name


def test_empty_scene():
    scene = random_scene(0, 16, 12, channels=5, n_cameras=2)
    bg = torch.rand(2, 5)
    for backend in ("torch", "cpu"):
        (colors, alphas, meta), params = _render(scene, backend, requires_grad=True, backgrounds=bg)
        assert colors.shape == (2, 12, 16, 5) and alphas.shape == (2, 12, 16, 1)
        assert torch.allclose(colors, bg[:, None, None, :].expand(2, 12, 16, 5))
        assert meta["means2d"].shape == (2, 0, 2) and meta["radii"].shape == (2, 0)
        colors.sum().backward()
        assert params["viewmats"].grad.abs().sum() == 0


def test_one_pixel_image():
    scene = random_scene(30, 1, 1, seed=15)
    (c_ref, a_ref, _), _ = _render(scene, "torch")
    (c_cpu, a_cpu, _), _ = _render(scene, "cpu")
    assert c_cpu.shape == (1, 1, 1, 3)
    assert a_cpu.item() > 0
    assert (c_cpu - c_ref).abs().max() < 1e-4
    ref, cpu = _grads(scene, "torch"), _grads(scene, "cpu")
    assert _rel_err(cpu["means"], ref["means"]) < 1e-3


@pytest.mark.parametrize("channels", [1, 32])
def test_channel_counts(channels):
    scene = random_scene(200, 24, 20, channels=channels, seed=16)
    (c_ref, _, _), _ = _render(scene, "torch")
    (c_cpu, _, _), _ = _render(scene, "cpu")
    assert c_cpu.shape[-1] == channels
    assert (c_cpu - c_ref).abs().max() < 1e-4
    ref, cpu = _grads(scene, "torch"), _grads(scene, "cpu")
    assert _rel_err(cpu["colors"], ref["colors"]) < 1e-3


def test_cameras_render_independently():
    scene = random_scene(300, 32, 24, n_cameras=3, seed=17)
    (colors, alphas, meta), _ = _render(scene, "cpu")
    assert meta["n_cameras"] == 3 and meta["means2d"].shape == (3, 300, 2)
    for i in range(3):
        single = Scene(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                       scene.viewmats[i:i + 1], scene.Ks[i:i + 1], scene.width, scene.height)
        (c_i, a_i, _), _ = _render(single, "cpu")
        assert torch.allclose(c_i[0], colors[i], atol=1e-6)
        assert torch.allclose(a_i[0], alphas[i], atol=1e-6)
    assert not torch.allclose(colors[0], colors[1])


@pytest.mark.parametrize("tile_size, radius_clip", [(8, 0.0), (10, 3.0)])
def test_tile_size_and_radius_clip(tile_size, radius_clip):
    scene = random_scene(400, 45, 31, seed=20)
    kwargs = {"tile_size": tile_size, "radius_clip": radius_clip}
    (c_ref, a_ref, m_ref), _ = _render(scene, "torch", **kwargs)
    (c_cpu, a_cpu, m_cpu), _ = _render(scene, "cpu", **kwargs)
    assert m_cpu["isect_offsets"].shape == (1, math.ceil(31 / tile_size), math.ceil(45 / tile_size))
    assert (c_cpu - c_ref).abs().max() < 1e-4 and (a_cpu - a_ref).abs().max() < 1e-4
    radii = m_cpu["radii"][m_cpu["visible"]]
    assert radii.numel() and (radii > radius_clip).all()


def test_gradient_parity_with_tiles_of_partial_blocks():
    # 10-pixel tiles: each tile's last block row and column is 2 pixels wide, as at every image edge
    scene = random_scene(400, 45, 31, channels=4, seed=21)
    ref = _grads(scene, "torch", tile_size=10)
    cpu = _grads(scene, "cpu", tile_size=10)
    for name in PARAMS + ("means2d",):
        assert _rel_err(cpu[name], ref[name]) < 1e-3, name


def test_block_shortlists_hold_every_box_that_meets_the_block():
    """Against a brute-force test of each box on each block's pixel centres: the same entries in depth order on
    whole blocks, at least those on blocks cut by the image's edge; unbounded and empty boxes included."""
    gen = torch.Generator().manual_seed(3)
    lo = torch.rand(300, 2, generator=gen, dtype=torch.float64) * 30 - 5
    box = torch.stack([lo[:, 0], lo[:, 0] + torch.rand(300, generator=gen, dtype=torch.float64) * 8,
                       lo[:, 1], lo[:, 1] + torch.rand(300, generator=gen, dtype=torch.float64) * 8], 1)
    inf = float("inf")
    box[0] = torch.tensor([-inf, inf, -inf, inf])  # a degenerate conic: everywhere
    box[1] = torch.tensor([inf, -inf, inf, -inf])  # never visible
    box = box.numpy()
    x_start, y_start, x_stop, y_stop = 16, 0, 30, 16  # a tile cut at x = 30 by the image's edge
    starts, entries = backend_cpu._block_lists(box, x_start, y_start, x_stop, y_stop, 16)
    block = backend_cpu.BLOCK
    for by in range(y_start, y_stop, block):
        for bx in range(x_start, x_stop, block):
            b = (by - y_start) // block * backend_cpu.blocks_per_row(16) + (bx - x_start) // block
            listed = list(entries[starts[b]:starts[b + 1]])
            x1, y1 = min(bx + block, x_stop) - 0.5, min(by + block, y_stop) - 0.5
            exact = [j for j in range(len(box)) if box[j, 1] >= bx + 0.5 and box[j, 0] <= x1
                     and box[j, 3] >= by + 0.5 and box[j, 2] <= y1]
            assert listed == sorted(listed) and 0 in listed and 1 not in listed
            if bx + block <= x_stop:
                assert listed == exact
            else:
                assert set(exact) <= set(listed)


def test_float32_stays_float32():
    scene = random_scene(100, 16, 16, seed=18)
    (colors, alphas, meta), _ = _render(scene, "cpu")
    assert colors.dtype == alphas.dtype == meta["means2d"].dtype == torch.float32
    assert meta["radii"].dtype == torch.int32 and meta["visible"].dtype == torch.bool


# ------------------------------------------------------------------------------------------ backend choice


def test_backend_selection(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.delenv(ENV_VAR, raising=False)
    assert select_backend(None, cpu) == "cpu"
    assert select_backend("torch", cpu) == "torch"
    monkeypatch.setenv(ENV_VAR, "torch")
    assert select_backend(None, cpu) == "torch"
    assert select_backend("cpu", cpu) == "cpu"  # the argument wins over the environment
    scene = random_scene(20, 8, 8)
    (_, _, meta), _ = _render(scene, None)
    assert meta["backend"] == "torch"
    monkeypatch.setenv(ENV_VAR, "auto")
    assert select_backend(None, cpu) == "cpu"
    with pytest.raises(ValueError, match="backend"):
        select_backend("opengl", cpu)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="cuda"):
            select_backend("cuda", cpu)


# ----------------------------------------------------------------------------------------------- bad input


def _bad(**changes):
    scene = random_scene(10, 8, 8)
    args = dict(zip(("means", "quats", "scales", "opacities", "colors", "viewmats", "Ks", "width", "height"),
                    scene.args()))
    kwargs = {k: changes.pop(k) for k in list(changes) if k not in args}
    args.update(changes)
    return args, kwargs


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"means": torch.zeros(10, 2)}, r"means must have shape \[N, 3\]"),
        ({"quats": torch.zeros(10, 3)}, r"quats must have shape \[N, 4\]"),
        ({"scales": torch.zeros(9, 3)}, r"scales must have shape \[N, 3\]"),
        ({"opacities": torch.zeros(10, 1)}, r"opacities must have shape \[N\]"),
        ({"colors": torch.zeros(11, 3)}, r"colors must have shape \[N, D\]"),
        ({"viewmats": torch.eye(4)}, r"viewmats must have shape \[C, 4, 4\]"),
        ({"Ks": torch.eye(3)[None].repeat(2, 1, 1)}, r"Ks must have shape \[C, 3, 3\]"),
        ({"means": torch.zeros(10, 3, dtype=torch.float64)}, "dtype"),
        ({"colors": torch.zeros(10, 3, dtype=torch.float64)}, "colors must have the dtype"),
        ({"means": torch.full((10, 3), float("nan"))}, r"means \(shape \[N, 3\]\) contains non-finite"),
        ({"scales": torch.full((10, 3), float("inf"))}, r"scales \(shape \[N, 3\]\) contains non-finite"),
        ({"colors": torch.tensor([[float("inf"), 0.0, float("-inf")]]).repeat(10, 1)}, "colors .* non-finite"),
        ({"viewmats": torch.zeros(1, 4, 4)}, "viewmats .* must be invertible"),
        ({"opacities": torch.full((10,), 2.0)}, r"opacities .* \[0, 1\]"),
        ({"width": 0}, "width must be a positive int"),
        ({"render_mode": "RGBD"}, "render_mode"),
        ({"sh_degree": 4}, "sh_degree"),
        ({"sh_degree": 1}, r"colors must have shape \[N, K, 3\]"),
        ({"backgrounds": torch.zeros(1, 4)}, r"backgrounds must have shape \[C, D\]"),
        ({"means": [[0.0, 0.0, 1.0]]}, "means must be a torch.Tensor"),
    ],
)
def test_bad_input_raises_value_error(changes, match):
    args, kwargs = _bad(**changes)
    with pytest.raises(ValueError, match=match):
        rasterize(**args, **kwargs, backend="cpu")


def test_finite_values_whose_sum_overflows_are_accepted():
    args, _ = _bad(colors=torch.full((10, 3), 3e38))  # the validation's fast test (a float32 sum) overflows here
    colors, _, _ = rasterize(**args, backend="cpu")
    assert torch.isfinite(colors).all() and colors.max() > 1e37


# -------------------------------------------------------------------------------------------- gsplat (CUDA)


def test_cuda_adapter_normalises_meta(monkeypatch):
    """The gsplat adapter, with a stand-in for ``gsplat.rasterization`` (per-axis radii as gsplat >= 1.5)."""
    from sgloc_colmap.render import backend_cuda

    scene = random_scene(50, 16, 12, seed=19)
    scene.means[:5, 2] = -1.0  # behind the camera: culled

    def fake_rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kwargs):
        assert kwargs["packed"] is False and kwargs["eps2d"] == 0.3 and kwargs["rasterize_mode"] == "classic"
        colors_out, alphas, meta = rasterize(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                                             backend="torch")
        radii = torch.stack([meta["radii"], (meta["radii"] - 1).clamp(min=0)], dim=-1)
        return colors_out, alphas, {"radii": radii, "means2d": meta["means2d"], "width": width}

    monkeypatch.setitem(sys.modules, "gsplat", types.SimpleNamespace(rasterization=fake_rasterization))
    _, _, meta = backend_cuda.rasterize(*scene.args(), 0.01, 1e10, None, None, "RGB", 0.3, 0.0, 16, False)
    assert meta["radii"].shape == (1, 50) and meta["radii"].dtype == torch.int32
    assert not meta["visible"][0, :5].any() and meta["visible"][0, 5:].any()
    assert meta["n_cameras"] == 1 and meta["backend"] == "cuda"



def _gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


@pytest.mark.gpu
@pytest.mark.skipif(not _gsplat_available(), reason="needs a CUDA GPU and gsplat")
def test_gsplat_parity():
    """gsplat (CUDA) against the torch reference (CPU), forward and gradients.

    Opacities stay below 0.35: there ``alpha >= 1/255`` implies ``sigma <= 4.5`` (inside 3 sigma), so gsplat's
    alpha clamp (0.999 vs 0.99) and its tighter binning radii cannot make a difference.
    """
    scene = random_scene(3000, 128, 96, channels=3, n_cameras=2, seed=21)
    scene.opacities = 0.05 + 0.3 * scene.opacities
    ref = _grads(scene, "torch")
    (c_ref, a_ref, _), _ = _render(scene, "torch")
    cuda = Scene(*(v.cuda() if isinstance(v, torch.Tensor) else v for v in vars(scene).values()))
    (c_gs, a_gs, meta), _ = _render(cuda, "cuda")
    assert meta["backend"] == "cuda"
    assert (c_gs.cpu() - c_ref).abs().max() < 1e-3
    assert (a_gs.cpu() - a_ref).abs().max() < 1e-3
    gs = _grads(cuda, "cuda")
    for name in ("means", "quats", "scales", "opacities", "colors", "viewmats"):
        assert _rel_err(gs[name].cpu(), ref[name]) < 1e-2, name
