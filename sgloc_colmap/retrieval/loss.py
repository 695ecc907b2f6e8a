"""Symmetric InfoNCE between image descriptors and submap descriptors."""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor


def symmetric_info_nce(z2d: Tensor, z3d: Tensor, targets: Tensor, tau: float = 0.1,
                       ignore: Tensor | None = None) -> Tensor:
    """CLIP-style symmetric InfoNCE, allowing several images per submap.

    Image i's positive is submap ``targets[i]``; a submap's positives are all images that target it (the loss of
    its column is -log of their total probability), and submaps no image targets only serve as negatives. With one
    image per submap (``targets = arange(B)``, B = M) this is exactly CLIP's loss.

    Args:
        z2d: [B, D] L2-normalised image descriptors; z3d: [M, D] L2-normalised submap descriptors.
        targets: [B] int64 in [0, M).
        tau: temperature.
        ignore: [B, M] bool, pairs left out of both softmaxes (e.g. other submaps whose cube also holds the image's
            pose: not wrong, so not negatives); a positive pair is never ignored.
    Returns:
        scalar: the mean of the image->submap and submap->image losses.
    """
    logits = z2d @ z3d.T / tau
    positive = F.one_hot(targets, z3d.shape[0]).bool()
    if ignore is not None:
        logits = logits.masked_fill(ignore & ~positive, float("-inf"))
    loss_2d = F.cross_entropy(logits, targets)
    columns = positive.any(dim=0)
    log_prob = logits.T[columns].log_softmax(dim=1)  # [M', B] over images
    loss_3d = -log_prob.masked_fill(~positive.T[columns], float("-inf")).logsumexp(dim=1).mean()
    return (loss_2d + loss_3d) / 2
