"""
PointNet++ in plain PyTorch, channels-last: FPS, ball query, grouping, SA and FP layers.

All tensors are channels-last: points ``[B, N, 3]``, features ``[B, N, C]``. Distances are in
the network's normalised units. Nothing here sorts a ``[B, S, N]`` tensor: neighbour searches
use ``topk`` and every step except the inherently sequential FPS recurrence is vectorised over
batch and points.
"""
import numpy as np
import torch
from torch import nn

try:  # QuickFPS (C++), exact farthest point sampling, far faster than a torch loop on a CPU.
    import fpsample
except ImportError:  # pragma: no cover - fpsample is pinned in requirements.txt
    fpsample = None


def farthest_point_sample_torch(points, num_samples):
    """
    Return farthest-point-sampling indices ``[B, S]`` of ``points`` ``[B, N, 3]``.

    Deterministic: starts at index 0 and, on ties, takes the lowest index (``argmax``
    semantics). Vectorised over the batch; the S steps of the recurrence are sequential.
    """
    batch, num_points, _ = points.shape
    if num_samples > num_points:
        raise ValueError(f'cannot sample {num_samples} of {num_points} points')
    indices = torch.zeros(batch, num_samples, dtype=torch.long, device=points.device)
    nearest = torch.full((batch, num_points), float('inf'), dtype=points.dtype,
                         device=points.device)  # (B, N) squared distance to the chosen set
    rows = torch.arange(batch, device=points.device)
    farthest = torch.zeros(batch, dtype=torch.long, device=points.device)
    for step in range(num_samples):
        indices[:, step] = farthest
        centroid = points[rows, farthest].unsqueeze(1)  # (B, 1, 3)
        distance = (points - centroid).square().sum(-1)  # (B, N)
        torch.minimum(nearest, distance, out=nearest)
        farthest = nearest.argmax(-1)  # (B,)
    return indices


def farthest_point_sample(points, num_samples):
    """
    Return FPS indices [B, S] of ``points`` [B, N, 3]; deterministic (same cloud, same picks).

    On the CPU (no autograd, N >= 8) this runs fpsample's exact bucket FPS (QuickFPS,
    ``bucket_fps_kdline_sampling``) per cloud: 5-10x faster than the torch loop. Its start
    point is fpsample's own deterministic choice (fpsample 1.0.2 ignores ``start_idx`` for
    this method: it indexes its internal KD ordering), after which the picks are exactly
    greedy FPS from that start. Elsewhere (GPU, tiny clouds, fpsample missing) the
    vectorised torch loop, which starts at index 0. Both give equally valid FPS subsets; they
    differ only in where the greedy recurrence starts.
    """
    batch, num_points, _ = points.shape
    if (fpsample is None or points.device.type != 'cpu' or points.requires_grad
            or num_points < 8 or num_samples < 1):
        return farthest_point_sample_torch(points, num_samples)
    if num_samples > num_points:
        raise ValueError(f'cannot sample {num_samples} of {num_points} points')
    cloud = points.detach().numpy()
    # bucket-tree height per fpsample's guidance (small: 3, medium: 5); it needs 2**h <= N
    height = 3 if num_points <= 4096 else 5
    out = np.empty((batch, num_samples), dtype=np.int64)
    for b in range(batch):
        out[b] = fpsample.bucket_fps_kdline_sampling(cloud[b], num_samples, h=height,
                                                     start_idx=0)
    return torch.from_numpy(out)


def gather_points(values, indices):
    """
    Gather rows of ``values`` [B, N, C] at ``indices`` [B, ...] -> [B, ..., C].

    One ``index_select`` on the flattened batch (cheaper forward and backward than
    ``torch.gather`` with an expanded index).
    """
    batch, num_points, channels = values.shape
    offsets = torch.arange(batch, device=indices.device).view(batch, *([1] * (indices.dim() - 1)))
    flat = (indices + offsets * num_points).reshape(-1)  # (B * M,)
    gathered = values.reshape(batch * num_points, channels).index_select(0, flat)
    return gathered.view(*indices.shape, channels)  # (B, ..., C)


def squared_distances(queries, points):
    """
    Return squared distances ``[B, S, N]`` between ``queries`` [B,S,3] and ``points`` [B,N,3].

    Computed as ``|q|^2 - 2 q.p + |p|^2`` (one batched matmul) and clamped at zero.
    """
    inner = torch.baddbmm(points.square().sum(-1).unsqueeze(1), queries, points.transpose(1, 2),
                          alpha=-2.0)  # (B, S, N)
    return (inner + queries.square().sum(-1, keepdim=True)).clamp_min_(0.0)


def ball_query_torch(centroids, points, radius, num_neighbours):
    """
    Return neighbour indices [B, S, K] of each centroid among ``points`` [B, N, 3] (torch).

    The K nearest points within ``radius`` (``topk`` on the distance row, no full sort),
    nearest first; slots with no point inside the ball repeat the nearest point (the centroid
    itself when it belongs to ``points``). K is capped at N.
    """
    distance = squared_distances(centroids, points)  # (B, S, N)
    k = min(num_neighbours, points.shape[1])
    nearest_distance, indices = distance.topk(k, dim=-1, largest=False, sorted=True)  # (B,S,K)
    outside = nearest_distance > radius * radius
    return torch.where(outside, indices[..., :1].expand_as(indices), indices)


def ball_query_kdtree(centroids, points, radius, num_neighbours):
    """
    Return the same neighbour indices as :func:`ball_query_torch`, from a KD-tree per cloud.

    ``scipy.spatial.cKDTree`` visits only nearby points instead of all S x N pairs; CPU only.
    """
    from scipy.spatial import cKDTree

    batch, num_points, _ = points.shape
    k = min(num_neighbours, num_points)
    centroid_array = centroids.detach().numpy()
    point_array = points.detach().numpy()
    out = np.empty((batch, centroids.shape[1], k), dtype=np.int64)
    for b in range(batch):
        _, found = cKDTree(point_array[b]).query(centroid_array[b], k=k,
                                                 distance_upper_bound=radius)
        found = found.reshape(centroids.shape[1], k)  # (S, K); N marks "no point in the ball"
        out[b] = np.where(found == num_points, found[:, :1], found)
    return torch.from_numpy(out)


def ball_query(centroids, points, radius, num_neighbours):
    """
    Return neighbour indices [B, S, K]: the K nearest ``points`` within ``radius``.

    Nearest first, empty slots repeat the nearest point. Uses the KD-tree on the CPU and the
    ``topk`` search elsewhere; both give the same indices up to exact distance ties.
    """
    if points.device.type == 'cpu':
        return ball_query_kdtree(centroids, points, radius, num_neighbours)
    return ball_query_torch(centroids, points, radius, num_neighbours)


def three_nn_interpolate(target_points, source_points, source_features):
    """
    Interpolate ``source_features`` [B, M, C] onto ``target_points`` [B, S, 3].

    Inverse-distance weights over the 3 nearest source points (fewer when M < 3); returns
    ``[B, S, C]``.
    """
    distance = squared_distances(target_points, source_points)  # (B, S, M)
    k = min(3, source_points.shape[1])
    nearest_distance, indices = distance.topk(k, dim=-1, largest=False)  # (B, S, k)
    weights = 1.0 / (nearest_distance.sqrt() + 1e-8)
    weights = weights / weights.sum(-1, keepdim=True)  # (B, S, k)
    neighbours = gather_points(source_features, indices)  # (B, S, k, C)
    return (neighbours * weights.unsqueeze(-1)).sum(2)  # (B, S, C)


class _ReluMaxPool(torch.autograd.Function):
    """
    ``max_k ReLU(y[:, :, k])`` for ``y`` [B, S, K, C], computed as ``ReLU(amax_k y)``.

    Same values as ReLU then ``max(dim=2)`` (ReLU is monotone), without writing the ReLU
    output or finding argmax indices (``max(dim=2)`` with indices is ~20x slower than
    ``amax`` on a middle dimension). The gradient goes to the maximal entries, split evenly
    among exact ties, as ``amax``'s does; ``max(dim=2)`` gives it all to one of them. The
    ties that occur are ball-query padding (copies of the first neighbour: the same row
    through the same layers, so the split parts add up to the same parameter gradient) and
    all-non-positive columns (zero gradient either way, through the ReLU).
    """

    @staticmethod
    def forward(ctx, y):
        peak = y.amax(dim=2)  # (B, S, C)
        ctx.save_for_backward(y, peak)
        return peak.clamp_min(0.0)

    @staticmethod
    def backward(ctx, grad):
        y, peak = ctx.saved_tensors
        winners = torch.eq(y, peak.unsqueeze(2), out=torch.empty_like(y))  # 1.0 at the max
        share = (grad / winners.sum(dim=2)).masked_fill_(peak <= 0.0, 0.0)  # (B, S, C)
        return winners.mul_(share.unsqueeze(2))  # (B, S, K, C)


def relu_max_pool(y):
    """Return ``ReLU(y).max(dim=2)`` values [B, S, C] for ``y`` [B, S, K, C], any grad mode."""
    if torch.is_grad_enabled() and y.requires_grad:
        return _ReluMaxPool.apply(y)
    return y.amax(dim=2).clamp_min_(0.0)


def _mlp(in_channels, channels, norm):
    layers = []
    for width in channels:
        layers.append(nn.Linear(in_channels, width))
        if norm == 'layer':
            layers.append(nn.LayerNorm(width))
        layers.append(nn.ReLU(inplace=True))
        in_channels = width
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """
    FPS centroids, ball-query grouping, shared MLP on [offset / radius; feature], max-pool.

    The first linear layer ``W [(p_j - c) / r; f_j] + b`` is computed as
    ``(W_p p_j / r + W_f f_j)`` once per source point, gathered per neighbour, minus
    ``W_p c / r`` once per centroid: the textbook result at ``N`` rows of matmul instead of
    ``S * K``, and no offset tensor.
    """

    def __init__(self, num_centroids, radius, num_neighbours, in_channels, channels, norm):
        """Build a level with ``in_channels`` input features (0: coordinates only)."""
        super().__init__()
        self.num_centroids = num_centroids
        self.radius = float(radius)
        self.num_neighbours = num_neighbours
        first = channels[0]
        self.offset_proj = nn.Linear(3, first)
        self.feature_proj = nn.Linear(in_channels, first, bias=False) if in_channels else None
        tail = [nn.LayerNorm(first)] if norm == 'layer' else []
        tail.append(nn.ReLU(inplace=True))
        self.first_tail = nn.Sequential(*tail)
        self.mlp = _mlp(first, channels[1:], norm)
        self.out_channels = channels[-1]

    def forward(self, points, features):
        """Map ``points`` [B,N,3], ``features`` [B,N,Cin] or None to [B,S,3], [B,S,Cout]."""
        centre_index = farthest_point_sample(points, self.num_centroids)  # (B, S)
        centroids = gather_points(points, centre_index)  # (B, S, 3)
        neighbour_index = ball_query(centroids, points, self.radius,
                                     self.num_neighbours)  # (B, S, K)
        weight = self.offset_proj.weight / self.radius  # (C1, 3)
        per_point = points @ weight.t()  # (B, N, C1)
        if self.feature_proj is not None:
            per_point = per_point + self.feature_proj(features)  # (B, N, C1)
        per_centroid = self.offset_proj.bias - centroids @ weight.t()  # (B, S, C1)
        hidden = gather_points(per_point, neighbour_index) + per_centroid.unsqueeze(2)
        *layers, last = [*self.first_tail, *self.mlp]
        for layer in layers:
            hidden = layer(hidden)  # (B, S, K, C)
        if isinstance(last, nn.ReLU):  # max over K of ReLU(hidden), one fused step
            return centroids, relu_max_pool(hidden)  # (B, S, 3), (B, S, Cout)
        return centroids, last(hidden).amax(dim=2)  # (B, S, 3), (B, S, Cout)


class FeaturePropagation(nn.Module):
    """3-NN interpolation from a coarse level onto a finer one, concat skip features, MLP."""

    def __init__(self, coarse_channels, fine_channels, channels, norm):
        """Build an FP layer producing ``channels[-1]`` features on the finer level."""
        super().__init__()
        self.mlp = _mlp(coarse_channels + fine_channels, channels, norm)
        self.out_channels = channels[-1]

    def forward(self, fine_points, fine_features, coarse_points, coarse_features):
        """Return features ``[B, S_fine, Cout]`` on ``fine_points`` [B, S_fine, 3]."""
        interpolated = three_nn_interpolate(fine_points, coarse_points,
                                            coarse_features)  # (B, S_fine, C_coarse)
        if fine_features is not None:
            interpolated = torch.cat([interpolated, fine_features], dim=-1)
        return self.mlp(interpolated)  # (B, S_fine, Cout)


class PointNet2Encoder(nn.Module):
    """
    PointNet++ encoder giving visual tokens ``z`` [B, Z, C] and their positions [B, Z, 3].

    Set abstraction runs down all levels; feature propagation runs back up for
    ``len(propagation)`` layers only (the paper drops the last FP layer), then a linear layer
    maps the token features to the model width.
    """

    def __init__(self, levels, propagation, width, norm='layer'):
        """
        Build from SA level tuples ``(num_centroids, radius, num_neighbours, channels)``.

        ``propagation`` lists FP MLP widths, coarsest first; ``width`` is the output width C.
        """
        super().__init__()
        self.levels = nn.ModuleList()
        in_channels = 0
        level_channels = []
        for num_centroids, radius, num_neighbours, channels in levels:
            level = SetAbstraction(num_centroids, radius, num_neighbours, in_channels,
                                   channels, norm)
            self.levels.append(level)
            in_channels = level.out_channels
            level_channels.append(in_channels)
        self.propagation = nn.ModuleList()
        coarse = level_channels[-1]
        for step, channels in enumerate(propagation):
            fine = level_channels[-2 - step]
            layer = FeaturePropagation(coarse, fine, channels, norm)
            self.propagation.append(layer)
            coarse = layer.out_channels
        self.output_proj = nn.Linear(coarse, width)

    def forward(self, points):
        """Encode ``points`` [B, P, 3] -> tokens ``z`` [B, Z, C], token positions [B, Z, 3]."""
        level_points, level_features = [], []
        xyz, features = points, None
        for level in self.levels:
            xyz, features = level(xyz, features)  # (B, S_l, 3), (B, S_l, C_l)
            level_points.append(xyz)
            level_features.append(features)
        for step, layer in enumerate(self.propagation):
            fine = len(self.levels) - 2 - step
            features = layer(level_points[fine], level_features[fine], xyz, features)
            xyz = level_points[fine]  # (B, S_fine, 3)
        return self.output_proj(features), xyz  # (B, Z, C), (B, Z, 3)
