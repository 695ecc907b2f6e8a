"""The descriptor network: sets of instances (2D or 3D) -> L2-normalised scene descriptors.

Per modality (:class:`SceneEncoder`): one 3-layer MLP per attribute (a PointNet++-style point-cloud encoder for
point attributes), concatenation and a 3-layer MLP to the instance descriptor, a 2-layer, 4-head self-attention
encoder (FFN, residuals), then attention pooling (3-layer MLP score, softmax over the valid instances) to the
scene descriptor. Padding masks make the output independent of padding and of the order of the instances.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import InputError, user_checkpoint


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers dims[0] -> ... -> dims[-1], with LayerNorm and ReLU between them (none after the last).

    The LayerNorms keep the hidden features centred: plain ReLU stacks at initialisation map all inputs to
    nearly parallel outputs, and every scene descriptor would start (and, on small data, stay) the same.
    """
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers += [nn.LayerNorm(dims[i + 1]), nn.ReLU()]
    return nn.Sequential(*layers)


def farthest_point_sampling(xyz: Tensor, num: int) -> Tensor:
    """[N, num] indices of farthest-point samples of point sets ``xyz`` [N, P, 3], starting at point 0."""
    n, p, _ = xyz.shape
    chosen = torch.zeros(n, num, dtype=torch.long, device=xyz.device)
    distance = torch.full((n, p), float("inf"), device=xyz.device)
    last = torch.zeros(n, dtype=torch.long, device=xyz.device)
    rows = torch.arange(n, device=xyz.device)
    for i in range(1, num):
        distance = torch.minimum(distance, (xyz - xyz[rows, last][:, None]).square().sum(-1))
        last = distance.argmax(-1)
        chosen[:, i] = last
    return chosen


class SetAbstraction(nn.Module):
    """PointNet++ set abstraction: farthest-point centroids, k nearest neighbours, shared MLP, max-pool.

    Args:
        num_centroids: S; k: neighbours per centroid; in_dim: point feature size C; dims: MLP sizes after the input
        (3 + C: neighbour offsets and features).
    """

    def __init__(self, num_centroids: int, k: int, in_dim: int, dims: list[int]):
        super().__init__()
        self.num_centroids, self.k = num_centroids, k
        self.mlp = mlp([3 + in_dim, *dims])

    def forward(self, xyz: Tensor, features: Tensor) -> tuple[Tensor, Tensor]:
        """xyz [N, P, 3], features [N, P, C] -> centroids [N, S, 3], features [N, S, dims[-1]]."""
        n, p, _ = xyz.shape
        s, k = min(self.num_centroids, p), min(self.k, p)
        rows = torch.arange(n, device=xyz.device)[:, None]
        centroids = xyz[rows, farthest_point_sampling(xyz, s)]
        neighbours = torch.cdist(centroids, xyz).topk(k, dim=-1, largest=False).indices  # [N, S, k]
        grouped = torch.cat([xyz[rows[..., None], neighbours] - centroids[:, :, None],
                             features[rows[..., None], neighbours]], dim=-1)
        return centroids, F.relu(self.mlp(grouped)).max(dim=2).values


class PointCloudEncoder(nn.Module):
    """PointNet++-style encoder of small point clouds: one set abstraction, then a global PointNet layer.

    Input [N, P, 3 + C] (xyz first); output [N, out_dim]. Every cloud has P points (batching resamples smaller
    ones with repetition); the output does not depend on the order of points 1..P-1 (sampling starts at point 0).
    """

    def __init__(self, in_dim: int, out_dim: int, num_centroids: int = 16, k: int = 8):
        super().__init__()
        self.abstraction = SetAbstraction(num_centroids, k, in_dim - 3, [32, 32, 64])
        self.pointnet = mlp([3 + 64, 128, 128, out_dim])

    def forward(self, points: Tensor) -> Tensor:
        centroids, features = self.abstraction(points[..., :3], points[..., 3:])
        return self.pointnet(torch.cat([centroids, features], dim=-1)).max(dim=1).values


class SceneEncoder(nn.Module):
    """A set of instances with named attributes -> one L2-normalised scene descriptor.

    Args:
        attributes: attribute name -> size of its per-instance vector; ``points`` names the attributes that are
            point clouds [P, C] (encoded by :class:`PointCloudEncoder`, C = their size).
        dim: instance and scene descriptor size; hidden: attribute encodings' size; heads, layers: self-attention.
    """

    def __init__(self, attributes: dict[str, int], points: tuple[str, ...] = (), dim: int = 256, hidden: int = 128,
                 heads: int = 4, layers: int = 2):
        super().__init__()
        self.names = sorted(attributes)
        self.encoders = nn.ModuleDict({
            name: PointCloudEncoder(size, hidden) if name in points else mlp([size, hidden, hidden, hidden])
            for name, size in attributes.items()})
        self.fuse = mlp([hidden * len(attributes), dim, dim, dim])
        layer = nn.TransformerEncoderLayer(dim, heads, dim_feedforward=2 * dim, dropout=0.0, batch_first=True,
                                           norm_first=True)  # pre-norm: stabler at these learning rates
        self.attention = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.score = mlp([dim, dim, dim // 2, 1])

    def forward(self, attributes: dict[str, Tensor], mask: Tensor) -> Tensor:
        """
        Args:
            attributes: name -> [B, K, size] (point attributes [B, K, P, C]); padded entries are ignored.
            mask: [B, K] bool, True for real instances.
        Returns:
            [B, dim] L2-normalised descriptors; all zeros for a set without any instance.
        """
        b, k = mask.shape
        rows = mask.reshape(-1)  # only real instances are encoded: padding costs nothing and cannot leak in
        encoded = [self.encoders[name](attributes[name].reshape(b * k, *attributes[name].shape[2:])[rows])
                   for name in self.names]
        fused = self.fuse(torch.cat(encoded, dim=-1))
        x = fused.new_zeros(b * k, fused.shape[-1]).index_put((rows.nonzero()[:, 0],), fused).reshape(b, k, -1)
        empty = ~mask.any(dim=1)
        valid = mask | (empty[:, None] & (torch.arange(k, device=mask.device) == 0))  # no all-masked rows (NaN)
        x = self.attention(x, src_key_padding_mask=~valid)
        weights = self.score(x)[..., 0].masked_fill(~valid, float("-inf")).softmax(dim=1)
        pooled = F.normalize((weights[..., None] * x).sum(dim=1), dim=-1)
        return pooled.masked_fill(empty[:, None], 0.0)


class DescriptorNetwork(nn.Module):
    """Two scene encoders into one descriptor space: ``encode_2d`` for images, ``encode_3d`` for submaps.

    Args:
        attributes_2d / attributes_3d: attribute sizes (see :mod:`.batching`); point_attributes: point-cloud ones.
        dim, hidden, heads, layers: see :class:`SceneEncoder`.
        point_checkpoint: a state dict file for the 3D point-cloud encoder (instead of training it from scratch).
    """

    def __init__(self, attributes_2d: dict[str, int], attributes_3d: dict[str, int],
                 point_attributes: tuple[str, ...] = ("points",), dim: int = 256, hidden: int = 128, heads: int = 4,
                 layers: int = 2, point_checkpoint: str | Path | None = None):
        super().__init__()
        self.dim = dim
        self.image = SceneEncoder(attributes_2d, (), dim, hidden, heads, layers)
        self.scene = SceneEncoder(attributes_3d, point_attributes, dim, hidden, heads, layers)
        if point_checkpoint is not None:
            self.load_point_encoder(point_checkpoint, point_attributes)

    def load_point_encoder(self, path: str | Path, names: tuple[str, ...]) -> None:
        """Load a :class:`PointCloudEncoder` state dict into the point attributes' encoders."""
        path = user_checkpoint(path, "point-cloud encoder", "no point-cloud encoder checkpoint given")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
            for name in names:
                self.scene.encoders[name].load_state_dict(state)
        except (RuntimeError, KeyError, OSError) as e:
            raise InputError(f"not a point-cloud encoder checkpoint of this architecture: {e}", path) from None

    def encode_2d(self, attributes: dict[str, Tensor], mask: Tensor) -> Tensor:
        return self.image(attributes, mask)

    def encode_3d(self, attributes: dict[str, Tensor], mask: Tensor) -> Tensor:
        return self.scene(attributes, mask)
