"""Gaussian Grouping identities: a linear classifier over rendered identity encodings, the 2D identity
cross-entropy against instance masks, and the 3D regulariser (KL divergence to the k nearest neighbours).

Class c of the classifier is global instance id c of the masks; id 0 ("unassigned") is never a target.
"""

from __future__ import annotations

import math

import torch
from scipy.spatial import cKDTree
from torch import Tensor


class IdentityClassifier(torch.nn.Module):
    """Linear map from D-d identity encodings to ``num_classes`` logits (Gaussian Grouping's 1x1 conv)."""

    def __init__(self, dim: int, num_classes: int):
        super().__init__()
        self.linear = torch.nn.Linear(dim, num_classes)

    @property
    def num_classes(self) -> int:
        return self.linear.out_features

    def forward(self, identity: Tensor) -> Tensor:
        """[..., D] encodings -> [..., num_classes] logits."""
        return self.linear(identity)


class _CrossEntropy(torch.autograd.Function):
    """Mean cross-entropy of a linear classifier's logits, ``identity @ weight.T + bias``, with one exp pass and the
    softmax kept for the backward: autograd's log-softmax, its backward and the one-hot of the NLL's backward are
    four passes over the [N, C] logits, most of the 2D identity loss on a CPU. Backward runs once (no
    ``retain_graph``): it overwrites the saved softmax."""

    @staticmethod
    def forward(ctx, identity: Tensor, labels: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        logits = torch.addmm(bias, identity, weight.T)
        picked = logits.gather(1, labels[:, None])[:, 0]
        peak = logits.amax(dim=1, keepdim=True)
        prob = logits.sub_(peak).exp_()
        total = prob.sum(dim=1, keepdim=True)
        prob.div_(total)
        ctx.save_for_backward(identity, labels, weight, prob)
        return (peak[:, 0] + total[:, 0].log() - picked).mean()

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor, None, Tensor, Tensor]:
        identity, labels, weight, d_logits = ctx.saved_tensors  # the softmax, turned into its gradient in place:
        d_logits[torch.arange(len(labels)), labels] -= 1.0
        d_logits.mul_(grad / len(labels))
        return d_logits @ weight, None, d_logits.T @ identity, d_logits.sum(dim=0)


def identity_loss(identity: Tensor, labels: Tensor, classifier: IdentityClassifier) -> Tensor:
    """2D identity cross-entropy over the labelled pixels, normalised by log(num_classes) as Gaussian Grouping.

    Args:
        identity: [H, W, D] rendered encodings.
        labels: [H, W] int64 global instance ids, 0 = unassigned (ignored).
    Returns:
        scalar loss (0 when no pixel is labelled).
    """
    labelled = labels.reshape(-1) > 0
    if not bool(labelled.any()):
        return identity.sum() * 0.0
    linear = classifier.linear
    loss = _CrossEntropy.apply(identity.reshape(-1, identity.shape[-1])[labelled], labels.reshape(-1)[labelled],
                               linear.weight, linear.bias)
    return loss / math.log(max(classifier.num_classes, 2))


def knn_kl_loss(means: Tensor, identity: Tensor, classifier: IdentityClassifier, k: int, sample: int,
                generator: torch.Generator, max_points: int = 200_000) -> Tensor:
    """3D regulariser: KL(p_i || p_j) between the class distribution of sampled Gaussians and of their k
    nearest neighbours, averaged and divided by the number of classes (Gaussian Grouping's ``loss_cls_3d``).

    Neighbours are searched among a random subset of at most ``max_points`` Gaussians (positions detached: the
    gradient reaches the identities only).

    Args:
        means: [N, 3]; identity: [N, D].
        generator: draws the subset and the sample.
    Returns:
        scalar loss.
    """
    n = means.shape[0]
    if n <= k:
        return identity.sum() * 0.0
    subset = torch.randperm(n, generator=generator)[:max_points] if n > max_points else torch.arange(n)
    points = means.detach()[subset].cpu().numpy()
    picked = torch.randperm(len(subset), generator=generator)[:sample]
    _, nn_idx = cKDTree(points).query(points[picked.numpy()], k=k + 1)
    neighbours = torch.as_tensor(nn_idx[:, 1:], dtype=torch.int64)  # [S, k], self excluded
    p = torch.softmax(classifier(identity[subset[picked]]), dim=-1)[:, None, :]  # [S, 1, C]
    q = torch.softmax(classifier(identity[subset[neighbours]]), dim=-1)  # [S, k, C]
    kl = (p * (torch.log(p + 1e-10) - torch.log(q + 1e-10))).sum(-1)
    return kl.mean() / classifier.num_classes


def predict(identity: Tensor, classifier: IdentityClassifier) -> tuple[Tensor, Tensor]:
    """Instance id (argmax over classes >= 1) and its probability.

    Args:
        identity: [..., D] encodings (rendered or per Gaussian).
    Returns:
        (ids [...] int64, confidence [...] float) — class 0 ("unassigned") is never predicted.
    """
    probs = torch.softmax(classifier(identity), dim=-1)
    if probs.shape[-1] < 2:
        return torch.zeros(probs.shape[:-1], dtype=torch.int64), probs[..., 0]
    conf, idx = probs[..., 1:].max(dim=-1)
    return idx + 1, conf
