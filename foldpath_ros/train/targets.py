"""
Ground-truth path targets: GT paths resampled at the prediction's ``s`` values and padded.

The network predicts every path at the same relative positions ``s ∈ [-1, 1]``; the loss needs
each ground-truth path at those positions too. Following the paper, ``s = -1`` is the first
waypoint, ``s = +1`` the last and values in between interpolate linearly **by arc length** of
the positions (so a path recorded with uneven waypoint spacing is still sampled evenly along
its length; index-linear resampling would bunch samples where the recording was dense).
Directions are interpolated linearly on the same arc-length parameter and renormalised to unit
length. This is the torch twin of ``foldpath_ros.data.sampling.resample_path`` (numpy), used
batched inside the training step.
"""
from dataclasses import dataclass

import torch


def resample_path(path, s):
    """
    Resample one path at relative positions ``s`` by arc length.

    Parameters
    ----------
    path
        ``(K, 6)`` float tensor, positions + unit spray directions, K >= 1.
    s
        ``(T,)`` float tensor in ``[-1, 1]``.

    Returns
    -------
        ``(T, 6)`` tensor of the same dtype: interpolated positions, unit directions.

    A path of one waypoint (or of zero length) gives that waypoint at every ``s``.

    """
    if path.ndim != 2 or path.shape[1] != 6 or path.shape[0] < 1:
        raise ValueError(f'resample_path: expected a (K, 6) path with K >= 1, got '
                         f'{tuple(path.shape)}')
    if s.ndim != 1:
        raise ValueError(f'resample_path: expected s of shape (T,), got {tuple(s.shape)}')
    s = s.to(path.dtype)
    positions = path[:, :3]  # (K, 3)
    segment = torch.linalg.vector_norm(positions[1:] - positions[:-1], dim=-1)  # (K-1,)
    total = segment.sum()
    if path.shape[0] == 1 or float(total) <= 0.0:
        out = path[:1].expand(s.shape[0], 6).clone()  # (T, 6)
    else:
        arc = torch.cat([segment.new_zeros(1), torch.cumsum(segment, 0)]) / total  # (K,) 0..1
        u = ((s.clamp(-1.0, 1.0) + 1.0) * 0.5).contiguous()  # (T,) in [0, 1]
        upper = torch.searchsorted(arc, u, right=True).clamp(1, path.shape[0] - 1)  # (T,)
        lower = upper - 1
        span = (arc[upper] - arc[lower]).clamp_min(1e-12)
        weight = ((u - arc[lower]) / span).clamp(0.0, 1.0).unsqueeze(-1)  # (T, 1)
        out = path[lower] * (1.0 - weight) + path[upper] * weight  # (T, 6)
    directions = out[:, 3:]
    norm = torch.linalg.vector_norm(directions, dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.cat([out[:, :3], directions / norm], dim=-1)


def path_length(path):
    """Return the polyline length of a ``(K, 6)`` path's positions (same units as the path)."""
    positions = path[:, :3]
    if positions.shape[0] < 2:
        return 0.0
    return float(torch.linalg.vector_norm(positions[1:] - positions[:-1], dim=-1).sum())


@dataclass
class PathTargets:
    """
    GT paths of a batch resampled at ``s`` and padded to the longest GT count.

    Attributes
    ----------
        paths: ``(B, G, T, 6)`` resampled GT poses (zero rows where padded).
        mask: ``(B, G)`` bool, True for a real GT path.
        counts: list of B ints, the number of real GT paths per sample.

    """

    paths: torch.Tensor
    mask: torch.Tensor
    counts: list


def build_targets(paths, s):
    """
    Resample a batch of GT path lists at ``s``.

    Parameters
    ----------
    paths
        list (len B) of lists of ``(K_i, 6)`` float tensors (normalised space).
    s
        ``(T,)`` or ``(B, T)`` tensor of relative positions in ``[-1, 1]``.

    Returns
    -------
        :class:`PathTargets` with ``paths (B, G, T, 6)``, G = max GT count (at least 1).

    """
    batch = len(paths)
    if s.ndim == 1:
        s = s.unsqueeze(0).expand(batch, -1)  # (B, T)
    if s.ndim != 2 or s.shape[0] != batch:
        raise ValueError(f'build_targets: s must be (T,) or (B={batch}, T), got '
                         f'{tuple(s.shape)}')
    counts = [len(sample_paths) for sample_paths in paths]
    max_count = max([1] + counts)
    dtype = torch.float32
    for sample_paths in paths:
        if sample_paths:
            dtype = sample_paths[0].dtype
            break
    out = torch.zeros(batch, max_count, s.shape[1], 6, dtype=dtype)  # (B, G, T, 6)
    mask = torch.zeros(batch, max_count, dtype=torch.bool)  # (B, G)
    for b, sample_paths in enumerate(paths):
        for g, path in enumerate(sample_paths):
            out[b, g] = resample_path(torch.as_tensor(path), s[b])
            mask[b, g] = True
    return PathTargets(paths=out, mask=mask, counts=counts)
