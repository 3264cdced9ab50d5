"""
The paper's Path-wise baseline head: each query regresses a fixed-length path directly.

Each prototype P_j goes through an MLP that outputs ``K`` poses at the fixed relative positions
``s_k = -1 + 2 k / (K - 1)``. To share FoldPath's interface, :meth:`PathWiseHead.forward`
accepts any ``s`` and linearly interpolates the fixed waypoints at it; orientations are
normalised to unit vectors after interpolation.
"""
import torch
from torch import nn

from .path_head import split_pose


class PathWiseHead(nn.Module):
    """MLP regressing ``num_waypoints`` poses per prototype, sampled at arbitrary ``s``."""

    def __init__(self, width, hidden_dim=512, num_layers=4, num_waypoints=64):
        """Build an MLP C -> H (ReLU) x ``num_layers`` -> ``num_waypoints`` * 6."""
        super().__init__()
        layers = []
        in_features = width
        for _ in range(num_layers):
            layers += [nn.Linear(in_features, hidden_dim), nn.ReLU(inplace=True)]
            in_features = hidden_dim
        layers.append(nn.Linear(in_features, num_waypoints * 6))
        self.mlp = nn.Sequential(*layers)
        self.num_waypoints = num_waypoints

    def waypoints(self, prototypes):
        """Return the raw fixed waypoints [B, N, K, 6] (orientations not yet normalised)."""
        batch, queries, _ = prototypes.shape
        return self.mlp(prototypes).view(batch, queries, self.num_waypoints, 6)  # (B, N, K, 6)

    def forward(self, prototypes, s):
        """Return poses [B, N, T, 6] (unit orientations) at ``s`` [T] or [B, T] in [-1, 1]."""
        raw = self.waypoints(prototypes)  # (B, N, K, 6)
        batch, queries = raw.shape[:2]
        last = self.num_waypoints - 1
        position = ((s.to(raw.dtype) + 1.0) * 0.5 * last).clamp(0.0, last)  # (T,) or (B, T)
        lower = position.floor().clamp(max=last - 1).long()
        fraction = (position - lower).unsqueeze(-1)  # (T, 1) or (B, T, 1)
        if s.dim() == 1:
            below = raw[:, :, lower]  # (B, N, T, 6)
            above = raw[:, :, lower + 1]
        else:
            index = lower[:, None, :, None].expand(batch, queries, -1, 6)  # (B, N, T, 6)
            below = torch.gather(raw, 2, index)
            above = torch.gather(raw, 2, index + 1)
            fraction = fraction.unsqueeze(1)  # (B, 1, T, 1)
        return split_pose(below + fraction * (above - below))  # (B, N, T, 6)
