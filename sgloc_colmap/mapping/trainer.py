"""The training loop: photometric 3DGS with adaptive density control, then Gaussian Grouping identities.

One view per iteration, in a per-epoch permutation; every random draw of iteration ``it`` comes from a generator
seeded with (seed, it), so a run resumed from a checkpoint takes exactly the steps of an uninterrupted one
(the CPU renderer is deterministic for a fixed thread count). Identity training starts at ``identity_from_fraction``:
the instance masks are built then (so that views without tracks can use the splats' rendered depth), saved to
``MAP_DIR/masks/`` and read back on resume.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from .. import logger
from ..conf import renamed_fields
from ..errors import InputError
from ..io import atomic_output, resize_image
from ..render import smoothing_filter_3d
from ..segmentation import Segmenter
from .config import MappingConf
from .dataset import View
from .densify import DensityControl, reset_opacities
from .gaussians import GaussianModel, init_params, scene_extent, sh_to_rgb0
from .identity import IdentityClassifier, identity_loss, knn_kl_loss
from .instances import assign_instances, class_to_instance, clean_instances, instance_table
from .losses import dense_depth_errors, depth_errors, photometric_loss, psnr, sparse_depth_loss, ssim
from .masks import build_instance_masks, load_masks, save_masks
from .optim import Adam
from .rendering import frustum_cull, render

CHECKPOINT = "checkpoints/last.pt"
# may change between a run and its resume
RUN_ONLY_FIELDS = ("checkpoint_every_iterations", "eval_every_iterations", "log_every_iterations")


def observed_points(reconstruction: pycolmap.Reconstruction, views: list[View]) -> dict[str, torch.Tensor]:
    """[P, 3] float32 world positions of the 3D points each view observes, by view name (views without any are
    left out)."""
    out = {}
    for view in views:
        image = reconstruction.images[view.image_id]
        ids = [p.point3D_id for p in image.get_observation_points2D()]
        if ids:
            out[view.name] = torch.tensor(np.array([reconstruction.points3D[i].xyz for i in ids]), dtype=torch.float32)
    return out


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class Trainer:
    """Trains the Gaussians of one map from its views.

    Args:
        conf: the configuration (its run sized to the training views, ``MappingConf.for_views``).
        views: training and held-out views (``View.heldout``).
        reconstruction: the COLMAP model (initial points, tracks for the masks).
        map_dir: where checkpoints and masks go.
        fingerprint: what a resumed run must agree with (configuration, images, source), JSON-like.
        segmenter: makes the instance masks (``sgloc_colmap.segmentation.make_segmenter``); None: no identities.
    """

    def __init__(self, conf: MappingConf, views: list[View], reconstruction: pycolmap.Reconstruction,
                 map_dir: Path, fingerprint: dict[str, Any], segmenter: Segmenter | None = None):
        self.train_views = [v for v in views if not v.heldout]
        self.heldout_views = [v for v in views if v.heldout]
        conf = conf.for_views(len(self.train_views))
        self.conf, self.reconstruction, self.map_dir = conf, reconstruction, Path(map_dir)
        self.fingerprint = fingerprint
        self.segmenter = segmenter
        self.device = resolve_device(conf.device)
        xyz = np.array([p.xyz for p in reconstruction.points3D.values()], dtype=np.float64).reshape(-1, 3)
        rgb = np.array([p.color for p in reconstruction.points3D.values()], dtype=np.float64).reshape(-1, 3) / 255.0
        if conf.max_init_points is not None and len(xyz) > conf.max_init_points:
            keep = np.sort(np.random.default_rng(conf.seed).choice(len(xyz), conf.max_init_points, replace=False))
            xyz, rgb = xyz[keep], rgb[keep]
        centres = np.array([-v.cam_from_world[:3, :3].T @ v.cam_from_world[:3, 3] for v in self.train_views])
        params = init_params(xyz, rgb, conf, torch.Generator().manual_seed(conf.seed))
        self.model = GaussianModel({k: v.to(self.device) for k, v in params.items()}, conf, scene_extent(centres))
        self.rasterize_mode = "antialiased" if conf.antialiased else "classic"
        self.update_filter()
        self.density = DensityControl(len(self.model), self.device)
        self.observed = observed_points(reconstruction, self.train_views) if conf.lambda_depth > 0 else {}
        # the training views at coarse_scale, for the iterations before coarse_until_fraction
        self.coarse_views = ({v.name: v.downscaled(conf.coarse_scale) for v in self.train_views}
                             if conf.at(conf.coarse_until_fraction) > 0 else {})
        self.classifier: IdentityClassifier | None = None
        self.classifier_optimizer: Adam | None = None
        self.masks: dict[str, torch.Tensor] | None = None
        self.iteration = 0  # completed iterations
        self.elapsed = 0.0  # training seconds, over every run of this map (resumed ones included)
        self.running = {"loss": math.nan, "psnr": math.nan}
        self.densify_totals = {"cloned": 0, "split": 0, "pruned": 0}
        self.profile = Profile()  # of this process's iterations

    # --- schedule -------------------------------------------------------------------------------------------
    def generator(self, it: int) -> torch.Generator:
        return torch.Generator().manual_seed(self.conf.seed * 1_000_003 + it)

    def view_at(self, it: int) -> View:
        n = len(self.train_views)
        epoch, k = divmod(it, n)
        order = torch.randperm(n, generator=torch.Generator().manual_seed(self.conf.seed * 7919 + epoch))
        return self.train_views[int(order[k])]

    def sh_degree_at(self, it: int) -> int:
        return min(self.conf.sh_degree, it // self.conf.every(self.conf.sh_increase_every_fraction))

    # --- training -------------------------------------------------------------------------------------------
    def train(self) -> None:
        """Run (or continue) the loop up to ``conf.iterations``.

        Ctrl-C (SIGINT) is deferred to the end of the current iteration, which is then checkpointed before
        KeyboardInterrupt is raised; a second Ctrl-C, or an interrupt from elsewhere, stops at once and leaves
        the last periodic checkpoint (a half-done iteration is never saved).
        """
        c = self.conf
        bar = tqdm(total=c.iterations, initial=self.iteration, desc="map", unit="it", dynamic_ncols=True,
                   mininterval=1.0)
        start = time.perf_counter()
        with _DeferredInterrupt() as interrupt:
            try:
                while self.iteration < c.iterations:
                    self.iterate(bar)
                    done = self.iteration == c.iterations
                    if interrupt.requested or done or self.iteration % c.checkpoint_every_iterations == 0:
                        self.elapsed += time.perf_counter() - start
                        start = time.perf_counter()
                        self.save_checkpoint()
                    if interrupt.requested:
                        logger.warning(f"Interrupted after {self.iteration} iterations; checkpoint saved: "
                                       "continue with --resume")
                        raise KeyboardInterrupt
            finally:
                bar.close()

    def iterate(self, bar: tqdm) -> None:
        """One iteration with its bookkeeping: identities start, running averages, progress, evaluation."""
        c, it = self.conf, self.iteration
        if self.segmenter is not None and self.masks is None and it >= c.at(c.identity_from_fraction):
            self.start_identity()
        loss, value = self.step(it)
        self.iteration = it + 1
        for key, new in (("loss", loss), ("psnr", value)):
            old = self.running[key]
            self.running[key] = new if math.isnan(old) else 0.9 * old + 0.1 * new
        bar.update(1)
        if self.iteration % c.log_every_iterations == 0 or self.iteration == c.iterations:
            bar.set_postfix(loss=f"{self.running['loss']:.4f}", psnr=f"{self.running['psnr']:.2f}",
                            n=len(self.model), refresh=False)
        if c.eval_every_iterations and self.iteration % c.eval_every_iterations == 0 and self.heldout_views:
            bar.write(f"[{self.iteration}] held-out PSNR {self.evaluate()['psnr']:.2f} dB")

    def step(self, it: int) -> tuple[float, float]:
        """One iteration (0-based ``it``); returns (loss, training-view PSNR).

        Each loss is differentiated on its own down to the rendered images, then the renderer once from their
        summed gradients: the same gradient as one backward pass of the total, with each part's cost measured
        (``profile``)."""
        c, i, clock = self.conf, it + 1, self.profile
        clock.start()
        gen = self.generator(it)
        view = self.view_at(it)
        full_width = view.width
        if it < c.at(c.coarse_until_fraction):
            view = self.coarse_views[view.name]
        self.model.update_lr(it)
        with_identity = self.classifier is not None
        densifying = c.densifying_at(i)
        background = torch.rand(3, generator=gen).to(self.device) if c.random_background else None
        viewmat, K = view.viewmat(), view.K()
        target = view.rgb().to(self.device)
        clock.lap("data")
        ids = self.visible(viewmat, K, view)
        splats = self.model.splats(with_identity, ids)
        clock.lap("cull")
        out = render(splats, viewmat, K, view.width, view.height, self.sh_degree_at(it), background,
                     with_identity, c.backend, ids, self.rasterize_mode, absgrad=c.absgrad and densifying)
        out["meta"]["means2d"].retain_grad()
        clock.lap("render forward")
        rendered = {k: out[k] for k in ("rgb", "depth", "alpha", "identity") if out[k] is not None}
        images = {k: v.detach().requires_grad_() for k, v in rendered.items()}
        total = photometric_loss(images["rgb"], target, c.lambda_dssim)
        total.backward()
        clock.lap("photometric (L1 + SSIM)")
        points = self.observed.get(view.name)
        if points is not None:
            points_cam = points.to(self.device) @ viewmat[:3, :3].T.to(self.device) + viewmat[:3, 3].to(self.device)
            depth_loss = sparse_depth_loss(images["depth"], images["alpha"], points_cam, K.to(self.device))
            if depth_loss is not None:
                (c.lambda_depth * depth_loss).backward()
                total = total + c.lambda_depth * depth_loss.detach()
            clock.lap("depth")
        if view.depth is not None and c.lambda_dense_depth > 0:
            errors = dense_depth_errors(images["depth"], images["alpha"], view.depth.to(self.device))
            if errors is not None:
                loss = c.lambda_dense_depth * errors.mean()
                loss.backward()
                total = total + loss.detach()
            clock.lap("dense depth")
        if with_identity:
            labels = self.masks[view.name]
            if labels.shape != (view.height, view.width):  # a coarse iteration
                labels = torch.from_numpy(resize_image(labels.numpy(), None, view.width, view.height,
                                                       cv2.INTER_NEAREST)[0])
            labels = labels.to(self.device, torch.int64)
            loss = c.lambda_identity * identity_loss(images["identity"], labels, self.classifier)
            loss.backward()
            total = total + loss.detach()
            clock.lap("identity 2D")
            if i % c.reg3d_every_iterations == 0:
                p = self.model.params
                loss = c.lambda_3d * knn_kl_loss(p["means"], p["identity"], self.classifier, c.reg3d_k,
                                                 c.reg3d_sample, gen)
                loss.backward()
                total = total + loss.detach()
                clock.lap("identity 3D")
        used = [k for k in rendered if images[k].grad is not None]
        torch.autograd.backward([rendered[k] for k in used], [images[k].grad for k in used])
        clock.lap("render backward")
        self.model.optimizer.step()
        self.model.optimizer.zero_grad()
        if with_identity:
            self.classifier_optimizer.step()
            self.classifier_optimizer.zero_grad()
        clock.lap("optimizer")
        if densifying:  # the screen-space gradients (means2d is no parameter: the optimizer left it alone)
            self.density.accumulate(out["meta"], out["ids"], c.absgrad, full_width / view.width)
        if c.densifies_after(i):
            stats = self.density.step(self.model, c, prune_large=i > c.every(c.opacity_reset_every_fraction),
                                      generator=gen)
            for key, value in dataclasses.asdict(stats).items():
                self.densify_totals[key] += value
            self.update_filter()
        if c.resets_opacity_after(i):
            reset_opacities(self.model)
        clock.lap("densification")
        clock.iterations += 1
        return float(total.detach()), psnr(out["rgb"], target)

    def update_filter(self) -> None:
        """Mip-Splatting's 3D filter of every Gaussian from the training views (``conf.antialiased``)."""
        if not self.conf.antialiased:
            return
        views = self.train_views
        self.model.filter_3d = smoothing_filter_3d(
            self.model.params["means"].detach(), torch.stack([v.viewmat() for v in views]),
            torch.stack([v.K() for v in views]), torch.tensor([[v.width, v.height] for v in views]))

    def visible(self, viewmat: torch.Tensor, K: torch.Tensor, view: View) -> torch.Tensor:
        """[M] indices of the Gaussians that may reach a view (3-sigma spheres, see ``frustum_cull``)."""
        p = self.model.params
        with torch.no_grad():
            radii = 3.0 * torch.exp(p["scales"].amax(dim=-1))
        return frustum_cull(p["means"], radii, viewmat, K, view.width, view.height)

    # --- identities -----------------------------------------------------------------------------------------
    def render_view(self, view: View, with_identity: bool = False) -> dict[str, Any]:
        viewmat, K = view.viewmat(), view.K()
        with torch.no_grad():
            ids = self.visible(viewmat, K, view)
            return render(self.model.splats(with_identity, ids), viewmat, K, view.width, view.height,
                          self.sh_degree_at(max(self.iteration - 1, 0)), None, with_identity, self.conf.backend, ids,
                          self.rasterize_mode)

    def start_identity(self, masks: dict[str, np.ndarray] | None = None) -> None:
        """Build (or take) the training views' instance masks and create the classifier (none without instances)."""
        c = self.conf
        if masks is None:
            logger.info("Building instance masks of the training views...")
            masks = build_instance_masks(self.train_views, self.reconstruction, self.segmenter,
                                         lambda v: self.render_view(v)["depth"].cpu().numpy(), c.min_track_observations,
                                         c.association)
            save_masks(self.map_dir / "masks", masks, self.train_views)
        num_classes = max((int(m.max()) for m in masks.values()), default=0) + 1
        self.masks = {name: torch.from_numpy(m) for name, m in masks.items()}
        if num_classes < 2:
            logger.warning("The segmenter found no instance in any training view: the map gets no identities")
            return
        logger.info(f"{num_classes - 1} instances in the masks; training identities")
        with torch.random.fork_rng():
            torch.manual_seed(c.seed)
            self.classifier = IdentityClassifier(c.identity_dim, num_classes).to(self.device)
        weights = dict(self.classifier.named_parameters())
        self.classifier_optimizer = Adam(weights, dict.fromkeys(weights, c.classifier_lr))

    # --- evaluation and results -----------------------------------------------------------------------------
    def evaluate(self, views: list[View] | None = None) -> dict[str, Any]:
        """Mean PSNR / SSIM of (by default the held-out) views, the median relative error of their rendered depth
        at the COLMAP points they observe ("depth_error": what lifting a keypoint with the render's depth
        inherits; None without points) and against their depth maps ("dense_depth_error"; None without), and
        the same per view."""
        views = self.heldout_views if views is None else views
        points = observed_points(self.reconstruction, views)
        rows, errors, dense = [], [], []
        for view in views:
            out = self.render_view(view)
            pred = out["rgb"].clamp(0, 1)
            target = view.rgb().to(pred.device)
            row = {"name": view.name, "psnr": psnr(pred, target), "ssim": float(ssim(pred, target)),
                   "depth_error": None, "dense_depth_error": None}
            view_dense = None if view.depth is None else dense_depth_errors(
                out["depth"], out["alpha"], view.depth.to(pred.device))
            if view_dense is not None:
                row["dense_depth_error"] = float(view_dense.median())
                dense.append(view_dense)
            if view.name in points:
                viewmat = view.viewmat().to(pred.device)
                cam = points[view.name].to(pred.device) @ viewmat[:3, :3].T + viewmat[:3, 3]
                view_errors = depth_errors(out["depth"], out["alpha"], cam, view.K().to(pred.device))
                if view_errors is not None:
                    row["depth_error"] = float(view_errors.median())
                    errors.append(view_errors)
            rows.append(row)
        mean = (lambda k: float(np.mean([r[k] for r in rows]))) if rows else (lambda k: None)
        depth_error, dense_error = (float(torch.cat(parts).median()) if parts else None for parts in (errors, dense))
        return {"psnr": mean("psnr"), "ssim": mean("ssim"), "depth_error": depth_error,
                "dense_depth_error": dense_error, "num_views": len(rows), "per_view": rows}

    def instances(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[dict]]:
        """(instance ids [N], confidence [N], class_to_instance [C], instance table) of the trained Gaussians."""
        n = len(self.model)
        p = self.model.params
        if self.classifier is None:
            return torch.zeros(n, dtype=torch.int64), torch.zeros(n), torch.zeros(1, dtype=torch.int64), []
        c = self.conf
        identity, means = p["identity"].detach().cpu(), p["means"].detach().cpu()
        ids, confidence = assign_instances(identity, self.classifier.cpu(), c.min_confidence)
        self.classifier.to(self.device)
        ids = clean_instances(means, ids, c.clean_k, c.min_instance_gaussians, c.min_instance_cohesion)
        table = instance_table(means, sh_to_rgb0(p["sh0"].detach().cpu()[:, 0]), ids)
        return ids, confidence, class_to_instance(self.classifier.num_classes, ids), table

    # --- checkpoints ----------------------------------------------------------------------------------------
    def save_checkpoint(self) -> None:
        """Write ``MAP_DIR/checkpoints/last.pt`` atomically.

        Raises:
            OutputError: it could not be written (the previous checkpoint is unchanged).
        """
        path = self.map_dir / CHECKPOINT
        state = {
            "iteration": self.iteration, "elapsed": self.elapsed, "running": self.running,
            "densify_totals": self.densify_totals, "fingerprint": self.fingerprint,
            "model": self.model.state_dict(), "density": self.density.state_dict(),
            # the filter of the last densification, not of the Gaussians' current positions: a resumed run
            # renders exactly as the uninterrupted one
            "filter_3d": self.model.filter_3d,
            "identity_started": self.masks is not None,
            "classifier": None if self.classifier is None else {
                "num_classes": self.classifier.num_classes, "state": self.classifier.state_dict(),
                "optimizer": self.classifier_optimizer.state_dict()},
        }
        with atomic_output(path) as f:  # a kill or a full disk leaves the previous checkpoint
            torch.save(state, f)

    def load_checkpoint(self) -> None:
        """Restore the state of ``MAP_DIR/checkpoints/last.pt``.

        Raises:
            InputError: unreadable checkpoint, or one made with another configuration, images or source.
        """
        path = self.map_dir / CHECKPOINT
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as e:  # any failure to unpickle means the same thing to the user
            raise InputError(f"cannot read the checkpoint: {e}", path)
        differing = fingerprint_differences(state.get("fingerprint", {}), self.fingerprint)
        if differing:
            raise InputError("the checkpoint was made with different settings (" + "; ".join(differing)
                             + "): resume with the original ones or start again with --overwrite", path)
        self.model = GaussianModel.from_state_dict(state["model"], self.conf)
        self.model.filter_3d = state["filter_3d"]
        self.density.load_state_dict(state["density"])
        if state["identity_started"]:
            masks = load_masks(self.map_dir / "masks", [v.name for v in self.train_views])
            if masks is None:
                raise InputError("the checkpoint has identities but masks/ is incomplete: start again with --overwrite",
                                 self.map_dir / "masks")
            self.start_identity(masks)
        if state["classifier"] is not None:
            self.classifier.load_state_dict(state["classifier"]["state"])
            self.classifier_optimizer.load_state_dict(state["classifier"]["optimizer"])
        self.iteration, self.elapsed = state["iteration"], state["elapsed"]
        self.running, self.densify_totals = state["running"], state["densify_totals"]
        logger.info(f"Resumed from {path} at iteration {self.iteration}")


def fingerprint_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """Human-readable differences between two run fingerprints (run-only configuration fields ignored)."""
    out = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if key == "configuration" and isinstance(a, dict) and isinstance(b, dict):
            a = renamed_fields(MappingConf, a, "mapping", warn=False)  # a checkpoint written before a rename
            out += [f"{k}: {a.get(k)!r} then, {b.get(k)!r} now" for k in sorted(set(a) | set(b))
                    if k not in RUN_ONLY_FIELDS and a.get(k) != b.get(k)]
        elif a != b:
            out.append(f"{key} differs" if isinstance(a, (list, dict)) else f"{key}: {a!r} then, {b!r} now")
    return out


class Profile:
    """Seconds spent in each part of the training iterations: :meth:`lap` charges the time since the previous lap
    (or :meth:`start`) to a part."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.iterations = 0
        self._last = time.perf_counter()

    def start(self) -> None:
        self._last = time.perf_counter()

    def lap(self, part: str) -> None:
        now = time.perf_counter()
        self.seconds[part] = self.seconds.get(part, 0.0) + now - self._last
        self._last = now

    def per_iteration(self) -> dict[str, float]:
        """Mean seconds per iteration of each part, in the order the parts first ran."""
        return {part: round(s / max(self.iterations, 1), 5) for part, s in self.seconds.items()}


class _DeferredInterrupt:
    """Context in which the first SIGINT only sets ``requested`` (main thread only; a no-op elsewhere)."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        self.requested = True
        signal.signal(signal.SIGINT, self._previous)  # a second Ctrl-C interrupts at once

    def __enter__(self) -> _DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
