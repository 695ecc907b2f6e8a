"""Training of the descriptor network on a map's own views: each view against its submap (see
:func:`training_targets`), with symmetric InfoNCE; then the submap index.

Each batch pairs up to ``batch_size`` views (an epoch is split into batches of near-equal size) with their
positive submaps, topped up with random other submaps to ``batch_size`` submaps. Adam with a cosine decay of the
learning rate, for ``epochs`` epochs or at least ``min_steps`` updates. Writes ``MAP_DIR/retrieval/`` (see
:mod:`.storage`).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from .. import logger
from ..errors import InputError
from ..mapping.splat_map import record_files
from ..segmentation import Segmenter, make_segmenter, resolve_segmenter_conf
from ..submaps import (
    MapView,
    MapViews,
    Submap,
    alike_membership,
    assign_to_cubes,
    assign_to_submaps,
    cube_membership,
    load_submaps,
    read_submaps_info,
    viewing_direction,
)
from ..threads import limit_threads, resolve_threads
from .batching import ATTRIBUTES_3D, POINT_ATTRIBUTES, Augmentation, attributes_2d, batch_2d, batch_3d
from .config import RetrievalConf, make_retrieval_conf
from .encoders import InstanceEncoder, make_encoder, resolve_encoder_conf
from .instances2d import Instances2D, extract_instances
from .loss import symmetric_info_nce
from .network import DescriptorNetwork
from .storage import INDEX, INFO, MODEL, RETRIEVAL_DIR, GlobalIndex, write_model

# the retrieval model's files, relative to the map directory (as the map's manifest names them)
RETRIEVAL_FILES = tuple(f"{RETRIEVAL_DIR}/{name}" for name in (MODEL, INDEX, INFO))

def segmenter_conf(conf: RetrievalConf, map_info: dict[str, Any]) -> dict[str, Any]:
    """The segmenter of ``conf``, else the one the map was built with (its "default" is our default)."""
    choice = conf.segmenter or map_info.get("configuration", {}).get("segmenter")
    try:
        return resolve_segmenter_conf(None if choice == "default" else choice)
    except ValueError as e:
        raise InputError(f"retrieval segmenter: {e}") from None


def describe_views(views: MapViews, segmenter: Segmenter, encoder: InstanceEncoder, conf: RetrievalConf
                   ) -> list[Instances2D]:
    """2D instances of every mapping view."""
    return [extract_instances(views.load(v), v.camera, segmenter, encoder, conf.min_area, conf.max_instances_2d)
            for v in tqdm(views.views, desc="2D instances", unit="view", mininterval=1.0)]


def network_arguments(conf: RetrievalConf, appearance_dim: int) -> dict[str, Any]:
    return {"attributes_2d": attributes_2d(appearance_dim), "attributes_3d": dict(ATTRIBUTES_3D),
            "point_attributes": POINT_ATTRIBUTES, "dim": conf.dim, "hidden": conf.hidden, "heads": conf.heads,
            "layers": conf.layers, "point_checkpoint": conf.point_checkpoint}


def describe_submaps(network: DescriptorNetwork, submaps: list[Submap], conf: RetrievalConf,
                     chunk: int = 64) -> np.ndarray:
    """[S, dim] descriptors of submaps (no augmentation; zeros for empty submaps)."""
    network.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(submaps), chunk):
            attributes, mask = batch_3d(submaps[i:i + chunk], conf.max_instances_3d, conf.num_points)
            out.append(network.encode_3d(attributes, mask).numpy())
    return np.concatenate(out) if out else np.zeros((0, conf.dim), np.float32)


def describe_images(network: DescriptorNetwork, sets: list[Instances2D], chunk: int = 64) -> np.ndarray:
    """[N, dim] descriptors of 2D instance sets (zeros for sets without instances)."""
    network.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(sets), chunk):
            out.append(network.encode_2d(*batch_2d(sets[i:i + chunk])).numpy())
    return np.concatenate(out) if out else np.zeros((0, network.dim), np.float32)


def training_targets(views: list[MapView], submaps: list[Submap],
                     heading_interval: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positive submap of each view, and which submaps are correct for it or only not wrong.

    A view's positive is, among the submaps whose cube holds its camera centre, the one with the nearest viewing
    direction (nearest centre on ties); with ``heading_interval`` None (submaps sampled by position only) the
    nearest centre. The other submaps whose cube holds the centre and whose heading is within
    ``heading_interval`` see about what the view sees: not negatives (opposite-facing ones stay negatives).

    Returns:
        (targets [N] int64, -1 for none; membership [N, S] bool, cubes holding the centre (the correct submaps);
        alike [N, S] bool, the submaps not to use as negatives).
    """
    centres = np.array([v.center for v in views]).reshape(-1, 3)
    directions = np.array([viewing_direction(v.cam_from_world) for v in views]).reshape(-1, 3)
    submap_centres = np.array([s.center for s in submaps]).reshape(-1, 3)
    submap_directions = np.array([s.direction for s in submaps]).reshape(-1, 3)
    side = submaps[0].side if submaps else 0.0
    membership = cube_membership(centres, submap_centres, side)
    if heading_interval is None:
        return assign_to_cubes(centres, submap_centres, side), membership, membership
    return (assign_to_submaps(centres, directions, submap_centres, submap_directions, side), membership,
            alike_membership(centres, directions, submap_centres, submap_directions, side, heading_interval))


def fit(network: DescriptorNetwork, sets: list[Instances2D], submaps: list[Submap], targets: np.ndarray,
        membership: np.ndarray, conf: RetrievalConf) -> list[float]:
    """Train ``network`` in place on (2D set i, submap targets[i]) pairs; returns the mean loss of each epoch.

    Args:
        targets: [N] positive submap index per set; membership: [N, S] bool, the submaps that are not negatives of
            each set (with ``conf.ignore_overlaps``; see :func:`training_targets`).
    """
    rng = np.random.default_rng(conf.seed)
    augment = Augmentation(conf.instance_dropout, conf.color_jitter, rng)
    optimizer = torch.optim.Adam(network.parameters(), lr=conf.lr)
    batches_per_epoch = -(-len(sets) // conf.batch_size)
    epochs = max(conf.epochs, -(-conf.min_steps // batches_per_epoch))
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, epochs * batches_per_epoch)
    candidates = np.flatnonzero([bool(s.instances) for s in submaps])
    losses = []
    for _ in tqdm(range(epochs), desc="retrieval training", unit="epoch", mininterval=1.0):
        network.train()
        order, total = rng.permutation(len(sets)), 0.0
        # Batches of near-equal size: a last batch of one or two views makes a noisy step that can collapse training.
        for batch in np.array_split(order, batches_per_epoch):
            positives = np.unique(targets[batch])
            others = np.setdiff1d(candidates, positives)
            extra = rng.choice(others, min(len(others), max(conf.batch_size - len(positives), 0)), replace=False)
            columns = np.concatenate([positives, extra])
            z2d = network.encode_2d(*batch_2d([sets[i] for i in batch], augment))
            z3d = network.encode_3d(*batch_3d([submaps[j] for j in columns], conf.max_instances_3d,
                                              conf.num_points, augment))
            ignore = torch.from_numpy(membership[np.ix_(batch, columns)]) if conf.ignore_overlaps else None
            local = torch.from_numpy(np.searchsorted(positives, targets[batch]))  # positives come first, sorted
            loss = symmetric_info_nce(z2d, z3d, local, conf.tau, ignore)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            total += float(loss.detach()) * len(batch)
        losses.append(total / max(len(order), 1))
    network.eval()
    return losses


def recall_at(scores: np.ndarray, correct: np.ndarray, ks: tuple[int, ...] = (1, 5)) -> dict[int, float]:
    """Fraction of rows of ``scores`` [N, S] whose top-k holds a ``correct`` [N, S] column, per k."""
    order = np.argsort(-scores, axis=1, kind="stable")
    hits = np.take_along_axis(correct, order, axis=1)
    return {k: float(hits[:, :k].any(axis=1).mean()) if len(hits) else float("nan") for k in ks}


def train_retrieval(map_dir: str | Path, conf: RetrievalConf | dict | None = None,
                    image_dir: str | Path | None = None) -> dict[str, Any]:
    """Train the semantic retrieval model of a map directory that has submaps, and index its submaps.

    Args:
        map_dir: a map directory with ``submaps/`` (see :func:`sgloc_colmap.submaps.build_submaps`).
        conf: a :class:`RetrievalConf`, a dict of its fields, or None for the defaults.
        image_dir: the mapping images (default: the source folder recorded in ``map.json``).
    Returns:
        The contents of ``MAP_DIR/retrieval/retrieval.json`` (configuration and training statistics).
    Raises:
        InputError: no map or submaps, a map without identities, missing images, unusable configuration, or no
            view/submap pair to train on.
    """
    start = time.perf_counter()
    conf = make_retrieval_conf(conf)
    map_dir = Path(map_dir)
    views = MapViews(map_dir, image_dir)
    if not views.info.get("configuration", {}).get("identity", True):
        raise InputError("the map was trained without identities, the instances this model learns from (`sgloc map` "
                         "leaves them out where it trains no model): build it again with --overwrite "
                         "--train-retrieval", map_dir)
    submaps = load_submaps(map_dir)
    segmenter_full, encoder_full = segmenter_conf(conf, views.info), resolve_encoder_conf(conf.encoder)
    encoder = make_encoder(encoder_full)
    with limit_threads(resolve_threads(conf.num_threads)):
        sets = describe_views(views, make_segmenter(segmenter_full), encoder, conf)
        described = time.perf_counter()
        heading_interval = read_submaps_info(map_dir).get("configuration", {}).get("heading_interval")
        targets, membership, alike = training_targets(views.views, submaps, heading_interval)
        empty = np.array([not s.instances for s in submaps], bool)
        usable = np.flatnonzero((targets >= 0) & np.array([len(s) > 0 for s in sets]) & ~empty[np.maximum(targets, 0)])
        if len(usable) == 0:
            raise InputError("no mapping view has both 2D instances and a submap with instances: nothing to train "
                             "the retrieval model on (does the map have instances?)", map_dir)
        if len(usable) < len(sets):
            logger.warning(f"{len(sets) - len(usable)} of {len(sets)} mapping views are left out of retrieval "
                           "training (no 2D instance, or their submap has no instance)")
        arguments = network_arguments(conf, encoder.dim)
        torch.manual_seed(conf.seed)  # here: describing the views draws from torch's generator too
        network = DescriptorNetwork(**arguments)
        losses = fit(network, [sets[i] for i in usable], submaps, targets[usable], alike[usable], conf)
        trained = time.perf_counter()
        descriptors = describe_submaps(network, submaps, conf)
        scores = describe_images(network, [sets[i] for i in usable]) @ descriptors.T
        train_recall = recall_at(np.where(empty, -2.0, scores), membership[usable])
    index = GlobalIndex([v.name for v in views.views], np.stack([s.global_feature for s in sets]), membership)
    info = {
        "configuration": dataclasses.asdict(conf), "segmenter": segmenter_full, "encoder": encoder_full,
        "max_side": views.max_side, "num_submaps": len(submaps), "num_empty_submaps": int(empty.sum()),
        "training": {"num_pairs": int(len(usable)), "epoch_losses": [round(x, 4) for x in losses],
                     "describe_seconds": round(described - start, 2), "train_seconds": round(trained - described, 2),
                     "total_seconds": round(time.perf_counter() - start, 2),
                     "train_recall@1": train_recall[1], "train_recall@5": train_recall[5]},
    }
    write_model(map_dir, network, arguments, descriptors, empty, index, info)
    record_files(map_dir, RETRIEVAL_FILES)
    logger.info(f"Trained semantic retrieval on {len(usable)} view/submap pairs in "
                f"{info['training']['train_seconds']} s "
                f"(training recall@1 {train_recall[1]:.2f}, @5 {train_recall[5]:.2f})")
    return info
