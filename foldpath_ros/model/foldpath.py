"""
FoldPath: PointNet++ encoder -> transformer decoder over learned queries -> path heads.

Reads top-down: :func:`build_parts` is the only place that knows the configuration tree (the
component constructors take plain arguments); :class:`FoldPath` wires the parts; :meth:`predict`
is the inference entry point that skips the path head for low-confidence queries, and
:meth:`~FoldPath.training_forward` the training one, which runs the path head with gradient for
the matched queries only.

Inputs are in the network's normalised space (centred, divided by the dataset scale factor);
a pose row is (x, y, z, dx, dy, dz): deposition point and unit spray direction.
"""
import contextlib
from typing import NamedTuple

import torch
from torch import nn

from .config import FoldPathConfig
from .path_head import ImplicitPathHead
from .pathwise import PathWiseHead
from .pointnet2 import PointNet2Encoder
from .threads import torch_threads


class QueryDecoder(nn.Module):
    """
    N learned queries attend to the visual tokens: self-attention, cross-attention, FFN.

    Pre-norm ``nn.TransformerDecoderLayer`` blocks; a learned embedding of each token's
    position (an MLP on its xyz) is added to the tokens before cross-attention.
    """

    def __init__(self, width, num_queries, num_layers=4, num_heads=4, ffn_dim=1024,
                 dropout=0.0):
        """Build ``num_layers`` decoder layers of width C over ``num_queries`` queries."""
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_queries, width))  # Q_j, learned
        self.position_embedding = nn.Sequential(
            nn.Linear(3, width), nn.ReLU(inplace=True), nn.Linear(width, width))
        layer = nn.TransformerDecoderLayer(width, num_heads, dim_feedforward=ffn_dim,
                                           dropout=dropout, batch_first=True, norm_first=True)
        self.layers = nn.TransformerDecoder(layer, num_layers, norm=nn.LayerNorm(width))

    def forward(self, tokens, token_points):
        """Return path prototypes [B, N, C] from tokens [B, Z, C] at positions [B, Z, 3]."""
        memory = tokens + self.position_embedding(token_points)  # (B, Z, C)
        queries = self.queries.unsqueeze(0).expand(tokens.shape[0], -1, -1)  # (B, N, C)
        return self.layers(queries, memory)  # (B, N, C)


class ConfidenceHead(nn.Module):
    """Two-layer FFN on a prototype; its logit's sigmoid is the path's confidence f_j."""

    def __init__(self, width):
        """Build Linear(C, C), ReLU, Linear(C, 1)."""
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.ReLU(inplace=True),
                                 nn.Linear(width, 1))

    def forward(self, prototypes):
        """Return confidence logits [B, N] for prototypes [B, N, C]."""
        return self.mlp(prototypes).squeeze(-1)  # (B, N)


class Prediction(NamedTuple):
    """
    Output of :meth:`FoldPath.predict`.

    A 2-tuple, so ``poses, confidences = model.predict(...)`` works: ``poses`` [B, N, T, 6]
    normalised positions + unit directions, all NaN for queries that were skipped;
    ``confidences`` [B, N] in [0, 1] for every query.
    """

    poses: torch.Tensor
    confidences: torch.Tensor

    @property
    def kept(self):
        """Return [B, N] bool: True where the path head ran (poses are finite)."""
        return ~self.poses[:, :, 0, 0].isnan()


class TrainingOutput(NamedTuple):
    """
    Output of :meth:`FoldPath.training_forward`.

    ``matched_poses`` [M, T, 6]: row ``k`` the poses of pair ``k`` of
    ``match.batch_indices()``; ``logits`` [B, N] confidence logits of every query; ``match``
    what the ``match`` callable returned.
    """

    matched_poses: torch.Tensor
    logits: torch.Tensor
    match: object


def build_parts(config):
    """Return ``(encoder, decoder, head, confidence_head)`` built from a FoldPathConfig."""
    encoder_config = config.encoder
    encoder = PointNet2Encoder(
        levels=[(level.num_centroids, level.radius, level.num_neighbours, level.channels)
                for level in encoder_config.set_abstraction],
        propagation=encoder_config.propagation, width=config.width, norm=encoder_config.norm)
    decoder = QueryDecoder(config.width, config.num_queries,
                           num_layers=config.decoder.num_layers,
                           num_heads=config.decoder.num_heads, ffn_dim=config.decoder.ffn_dim,
                           dropout=config.decoder.dropout)
    head_config = config.head
    if head_config.kind == 'implicit':
        head = ImplicitPathHead(config.width, hidden_dim=head_config.hidden_dim,
                                num_layers=head_config.num_layers,
                                activation=head_config.activation,
                                conditioning=head_config.conditioning,
                                omega0=head_config.omega0,
                                first_bias_scale=head_config.first_bias_scale,
                                concat_code_dim=head_config.concat_code_dim)
    else:
        head = PathWiseHead(config.width, hidden_dim=head_config.hidden_dim,
                            num_layers=head_config.num_layers,
                            num_waypoints=head_config.pathwise_waypoints)
    return encoder, decoder, head, ConfidenceHead(config.width)


def _check_s(s, batch):
    """Refuse relative positions ``s`` that are not [T] or [``batch``, T] with T >= 1."""
    if s.dim() not in (1, 2) or s.shape[-1] == 0 or (s.dim() == 2 and s.shape[0] != batch):
        raise ValueError(f's must have shape [T] or [B={batch}, T], got {list(s.shape)}')


class FoldPath(nn.Module):
    """The FoldPath network (or the Path-wise baseline, by ``config.head.kind``)."""

    def __init__(self, config):
        """Build the network described by ``config`` (a :class:`FoldPathConfig`)."""
        super().__init__()
        if not isinstance(config, FoldPathConfig):
            raise TypeError(f'FoldPath needs a FoldPathConfig, got {type(config).__name__}')
        self.config = config
        self.encoder, self.decoder, self.head, self.confidence_head = build_parts(config)

    def _check_points(self, points):
        if points.dim() != 3 or points.shape[-1] != 3:
            raise ValueError(f'points must have shape [B, P, 3], got {list(points.shape)}')
        minimum = self.config.encoder.set_abstraction[0].num_centroids
        if points.shape[1] < minimum:
            raise ValueError(f'points has {points.shape[1]} points; this model needs at '
                             f'least {minimum} (it was built for {self.config.num_points})')

    def _check_inputs(self, points, s):
        self._check_points(points)
        _check_s(s, points.shape[0])

    def prototypes(self, points):
        """
        Return path prototypes P_j [B, N, C] for normalised ``points`` [B, P, 3].

        A single cloud without autograd (the planner's case) runs on one torch thread: its
        ops are too small to gain from more (measured 2-3x slower per op on 2 threads).
        """
        self._check_points(points)
        single = points.shape[0] == 1 and not torch.is_grad_enabled()
        with torch_threads(1) if single else contextlib.nullcontext():
            tokens, token_points = self.encoder(points)  # (B, Z, C), (B, Z, 3)
            return self.decoder(tokens, token_points)  # (B, N, C)

    def forward(self, points, s, confidence_logits=False):
        """
        Return ``(poses [B, N, T, 6], confidences [B, N])`` for every query.

        ``points`` [B, P, 3] normalised cloud; ``s`` [T] or [B, T] relative positions in
        [-1, 1]. Pose orientations are unit vectors (normalised with ``F.normalize``).
        Confidences are probabilities in [0, 1], or raw logits when ``confidence_logits`` (for a
        numerically stable focal loss).
        """
        self._check_inputs(points, s)
        prototypes = self.prototypes(points)  # (B, N, C)
        logits = self.confidence_head(prototypes)  # (B, N)
        poses = self.head(prototypes, s)  # (B, N, T, 6)
        return poses, (logits if confidence_logits else logits.sigmoid())

    def training_forward(self, points, s, match, match_waypoints=None):
        """
        Return a :class:`TrainingOutput`: the training forward pass, matching included.

        ``points`` [B, P, 3] normalised clouds; ``s`` [T] the step's relative positions;
        ``match(positions, picks)`` the matcher (the loss side's): given predicted positions
        [B, N, Tm, 3] of every query at ``s[picks]`` (``picks`` [Tm] indices into ``s``) it
        returns an object whose ``batch_indices()`` gives ``(batch, query, target)`` index
        tensors of the matched pairs.

        With ``match_waypoints`` None or >= T, the path head runs with gradient for every query
        at all T and the matching sees all T. Otherwise it first runs without gradient for
        every query at ``match_waypoints`` evenly picked ``s`` (ends included), the matching uses
        those, and the head then runs with gradient for the matched queries only, at all T:
        the gradient of a loss on matched paths is the full computation's for the same
        matching; only the matching cost is computed on fewer samples.
        """
        self._check_inputs(points, s)
        prototypes = self.prototypes(points)  # (B, N, C)
        logits = self.confidence_head(prototypes)  # (B, N)
        steps = s.shape[-1]
        if match_waypoints is None or steps <= match_waypoints:
            poses = self.head(prototypes, s)  # (B, N, T, 6)
            found = match(poses[..., :3], torch.arange(steps))
            batch_idx, query_idx, _ = found.batch_indices()
            return TrainingOutput(poses[batch_idx, query_idx], logits, found)  # (M, T, 6)
        picks = torch.linspace(0, steps - 1, match_waypoints).round().long()  # (Tm,)
        with torch.no_grad():
            coarse = self.head(prototypes, s[picks])  # (B, N, Tm, 6)
        found = match(coarse[..., :3], picks)
        batch_idx, query_idx, _ = found.batch_indices()
        count = int(batch_idx.numel())
        if count:
            selected = prototypes[batch_idx, query_idx].unsqueeze(1)  # (M, 1, C)
            matched = self.head(selected, s.expand(count, steps))[:, 0]  # (M, T, 6)
        else:
            # Nothing matched: still touch the head (zero weight) so every parameter takes
            # part in the backward pass, as DistributedDataParallel requires.
            unused = self.head(prototypes[:1, :1], s[:2]).sum() * 0.0
            matched = prototypes.new_zeros(0, steps, 6) + unused  # (0, T, 6)
        return TrainingOutput(matched, logits, found)

    @torch.no_grad()
    def predict(self, points, s, confidence_threshold=None):
        """
        Return a :class:`Prediction`, running the path head only for confident queries.

        Confidences are computed first; the path head runs only for queries whose confidence
        is >= ``confidence_threshold`` (all queries when it is None). Skipped queries' poses are
        NaN (``Prediction.kept`` is False for them).
        """
        self._check_inputs(points, s)
        return self.decode(self.prototypes(points), s, confidence_threshold)

    @torch.no_grad()
    def decode(self, prototypes, s, confidence_threshold=None):
        """
        Return :meth:`predict`'s :class:`Prediction` from the prototypes [B, N, C] it computes.

        For a caller that samples the same paths at more than one ``s`` (``model.density``):
        the encoder and decoder then run once.
        """
        _check_s(s, prototypes.shape[0])
        confidences = self.confidence_head(prototypes).sigmoid()  # (B, N)
        if confidence_threshold is None:
            return Prediction(self.head(prototypes, s), confidences)
        kept = confidences >= confidence_threshold  # (B, N)
        batch, queries, _ = prototypes.shape
        steps = s.shape[-1]
        poses = prototypes.new_full((batch, queries, steps, 6), float('nan'))
        batch_index, query_index = kept.nonzero(as_tuple=True)  # (K,), (K,)
        if batch_index.numel() and s.dim() == 1:  # shared s: the K queries as one sample
            selected = prototypes[batch_index, query_index].unsqueeze(0)  # (1, K, C)
            poses[batch_index, query_index] = self.head(selected, s)[0]  # (K, T, 6)
        elif batch_index.numel():
            selected = prototypes[batch_index, query_index].unsqueeze(1)  # (K, 1, C)
            s_selected = s.expand(batch, steps)[batch_index]  # (K, T)
            poses[batch_index, query_index] = self.head(selected, s_selected)[:, 0]  # (K, T, 6)
        return Prediction(poses, confidences)


def build_model(config):
    """Return a freshly initialised :class:`FoldPath` for ``config``."""
    return FoldPath(config)
