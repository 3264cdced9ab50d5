"""
FoldPath training loss: matched point loss and focal confidence loss, reported per term.

``L = w_points * (L_position + L_orientation) + w_shape * L_shape + w_conf * L_conf``
(weights live in :class:`LossWeights`, outside the terms; ``w_shape`` is 0 by default, the
paper's loss):

- ``L_position``: Euclidean distance between matched predicted and GT positions, averaged over
  the ``T`` samples of a path (normalised units).
- ``L_orientation``: ``1 - cos`` between matched predicted and GT spray directions, averaged
  over ``T``.
- ``L_shape``: the symmetric mean distance between the two paths as curves, with no common
  parametrisation: each predicted sample's distance to the GT's polyline and each GT sample's
  distance to the prediction's, averaged over both (:func:`polyline_distance`). The point
  terms compare the paths at equal ``s``, so a long raster traced a few cm ahead of its GT
  along the path pays the phase error everywhere while its shape is right; this term pays
  only for the shape, which is what the metric's DTW alignment scores.
- ``L_conf``: focal loss (Lin et al. 2017) with ``γ = 2`` in its standard form,
  ``-(1-p)^γ log p`` on positives (queries matched to a real GT path) and ``-p^γ log(1-p)`` on
  negatives. ``alpha`` defaults to ``None``: no class weighting, exactly the paper's equation;
  a float ``alpha`` weights positives by ``alpha`` and negatives by ``1 - alpha``.

Normalisation follows the paper's sums over paths: the path terms are summed over matched
paths and the focal term over all queries, and both are divided by the number of matched GT
paths in the (global) batch, so their ratio is the paper's ``L_points + L_conf``. Under DDP the
divisor is the all-reduced count scaled by the world size, so averaged gradients equal the
single-process gradients of the same global batch.

Quality-aware confidence (``confidence_target='quality'``, off by default): the positive
target is the matched prediction's detached quality ``q ∈ [0, 1]`` (the fraction of its
samples within ``quality_distance`` and ``quality_angle_deg`` of the GT, the point-wise
analogue of the F-score the metric uses) and the focal loss becomes the Quality Focal Loss of
Li et al. 2020, ``-|q - p|^γ (q log p + (1 - q) log(1 - p))``, which equals the standard form
for ``q ∈ {0, 1}``. Confidence then ranks paths by how good they are, not by whether a query
was matched, which is what AP rewards and what resists the confidence head's overfitting.

That quality compares the two paths at equal ``s``: a prediction that traces the GT's shape but
runs a little ahead or behind along it fails the point-wise test, and the longer the path the
less phase it takes (on a 19 m raster, 0.13 % of its length is the 2.5 cm tolerance), so long
paths are scored low whatever their shape: the shelves' outer back rasters, the largest panel,
fell under the node's threshold at F 0.56-0.87 (issue 12, nineteenth session).
``confidence_target='shape'`` scores the shape instead, with no common parametrisation:
:func:`shape_quality`, the F-score of the share of each path's samples within
``quality_distance`` of the other path's polyline, with directions within
``quality_angle_deg``. It is order-free (any segment may be a sample's partner), where the
metric's F-score pairs samples along a monotone DTW alignment, so a path that retraces one row
scores higher here than there; ``'blend'``, the mean of the two targets, keeps the equal-s
term's sense of order.

:class:`TrainingLoss` puts the pieces together for one batch: the model's training forward,
the Hungarian matching it asks for, the terms of the matched pairs.
"""
from dataclasses import dataclass
import math

from foldpath_ros.metrics.ap_dtw import DELTA, THETA_DEG
import torch
import torch.nn.functional as F

from .matcher import hungarian_match

CONFIDENCE_TARGETS = ('binary', 'quality', 'shape', 'blend')
# Point-segment pairs per chunk of rows (bounds the point-segment tables to some 100 MB).
SHAPE_CHUNK_ELEMENTS = 2_000_000


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms in the total (the paper uses 1 for both)."""

    points: float = 1.0
    confidence: float = 1.0
    shape: float = 0.0

    def __post_init__(self):
        """Validate the weights."""
        for name in ('points', 'confidence', 'shape'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f'LossWeights.{name} must be finite and >= 0, got {value}')


@dataclass
class LossTerms:
    """Named loss terms of one batch (0-d tensors); ``total`` is the weighted sum."""

    position: torch.Tensor
    orientation: torch.Tensor
    confidence: torch.Tensor
    total: torch.Tensor
    num_matched: int
    shape: torch.Tensor = None  # None when its weight is 0 (not computed)

    @property
    def points(self):
        """Return ``L_points = L_position + L_orientation``."""
        return self.position + self.orientation

    def as_floats(self):
        """Return the terms as a plain dict of Python floats (for logging)."""
        out = {'loss': float(self.total.detach()), 'points': float(self.points.detach()),
               'position': float(self.position.detach()),
               'orientation': float(self.orientation.detach()),
               'conf': float(self.confidence.detach())}
        if self.shape is not None:
            out['shape'] = float(self.shape.detach())
        return out


def focal_loss(probabilities, targets, gamma=2.0, alpha=None, eps=1e-6, from_logits=False):
    """
    Return the element-wise focal loss of probabilities against (soft) targets.

    Parameters
    ----------
    probabilities
        predicted confidences in ``(0, 1)``, any shape (logits when
        ``from_logits``: then ``log p`` is computed as ``logsigmoid``, stable at any value).
    targets
        same shape, in ``[0, 1]``; 1 = positive, 0 = negative, fractional values
        give the Quality Focal Loss ``-|t - p|^γ (t log p + (1 - t) log(1 - p))``.
    gamma
        focusing parameter γ.
    alpha
        ``None`` (no class weighting) or the positive-class weight in ``[0, 1]``.
    eps
        probabilities are clamped to ``[eps, 1 - eps]`` before the logarithms.
    from_logits
        ``probabilities`` holds logits.

    Returns
    -------
        Element-wise loss, same shape as ``probabilities``.

    """
    if from_logits:
        p = torch.sigmoid(probabilities)
        log_p, log_not_p = F.logsigmoid(probabilities), F.logsigmoid(-probabilities)
    else:
        p = probabilities.clamp(eps, 1.0 - eps)
        log_p, log_not_p = torch.log(p), torch.log1p(-p)
    targets = targets.to(p.dtype)
    cross_entropy = -(targets * log_p + (1.0 - targets) * log_not_p)
    loss = (targets - p).abs().pow(gamma) * cross_entropy
    if alpha is not None:
        loss = loss * (alpha * targets + (1.0 - alpha) * (1.0 - targets))
    return loss


def _closest_on_polyline(points, line):
    """
    Return ``(gap (M, T, S-1), u (M, T, S-1))`` of points ``(M, T, 3)`` to segments of ``line``.

    ``line`` is ``(M, S, 3)`` (S >= 2); ``gap`` is the distance from sample ``t`` of path
    ``m`` to segment ``k`` of polyline ``m``, ``u`` in ``[0, 1]`` where along the segment the
    closest point lies. Differentiable in both arguments.
    """
    start, end = line[:, :-1], line[:, 1:]  # (M, S-1, 3)
    chord = end - start
    length2 = (chord * chord).sum(dim=-1).clamp_min(1e-12)  # (M, S-1)
    offset = points[:, :, None, :] - start[:, None]  # (M, T, S-1, 3)
    u = ((offset * chord[:, None]).sum(dim=-1) / length2[:, None]).clamp(0.0, 1.0)  # (M, T, S-1)
    closest = offset - u[..., None] * chord[:, None]
    # the norm's gradient at 0 is NaN; a sample exactly on the line gets a tiny floor instead
    gap = (closest * closest).sum(dim=-1).clamp_min(1e-18).sqrt()
    return gap, u


def _row_chunks(points, line):
    """Yield slices of rows whose ``(rows, T, S)`` point-segment tables stay within bounds."""
    chunk = max(1, SHAPE_CHUNK_ELEMENTS // max(points.shape[1] * line.shape[1], 1))
    for first in range(0, points.shape[0], chunk):
        yield slice(first, first + chunk)


def polyline_distance(points, line):
    """
    Return ``(M, T)``: each point's distance to the polyline of the same row of ``line``.

    ``points`` ``(M, T, 3)``, ``line`` ``(M, S, 3)`` with S >= 2; the minimum over the
    polyline's segments, differentiable in both (the gradient flows through the closest
    segment), computed in chunks of rows to bound the point-segment table's memory.
    """
    if line.shape[-2] < 2:
        raise ValueError(f'polyline_distance needs a line of at least 2 samples, got '
                         f'{line.shape[-2]}')
    parts = [_closest_on_polyline(points[rows], line[rows])[0].amin(dim=-1)
             for rows in _row_chunks(points, line)]
    return torch.cat(parts) if parts else points.new_zeros(0, points.shape[1])


def _near_polyline(points, directions, line, line_directions, distance, min_cosine):
    """
    Return ``(M, T)`` bool: sample ``t`` of path ``m`` lies near path ``m`` of ``line``.

    Near: within ``distance`` of one of ``line``'s segments ``(M, S, 3)`` (S >= 2 samples),
    with its direction within ``acos(min_cosine)`` of the line's direction there (the
    segment's end directions interpolated at the closest point).
    """
    gap, u = _closest_on_polyline(points, line)
    along = torch.lerp(line_directions[:, None, :-1], line_directions[:, None, 1:], u[..., None])
    cosine = F.cosine_similarity(directions[:, :, None], along, dim=-1, eps=1e-8)
    return ((gap < distance) & (cosine > min_cosine)).any(dim=-1)


def shape_quality(pred, gt, distance=DELTA, angle_deg=THETA_DEG):
    """
    Return ``(M,)``: how well each predicted path ``(M, T, 6)`` traces its GT ``(M, S, 6)``.

    The F-score of precision (the share of the prediction's samples near the GT's polyline)
    and recall (the share of the GT's samples near the prediction's), near meaning within
    ``distance`` with directions within ``angle_deg`` (:func:`_near_polyline`). Unlike the
    equal-``s`` comparison of ``confidence_target='quality'`` it does not depend on where
    along the path each sample falls; like the metric's F-score it needs both paths to cover
    each other. Computed without gradient. Both paths need at least 2 samples (a polyline).
    """
    if pred.shape[-2] < 2 or gt.shape[-2] < 2:
        raise ValueError(f'shape_quality needs paths of at least 2 samples, got '
                         f'{pred.shape[-2]} and {gt.shape[-2]}')
    with torch.no_grad():
        min_cosine = math.cos(math.radians(angle_deg))
        directions = F.normalize(pred[..., 3:], dim=-1, eps=1e-8)
        gt_directions = F.normalize(gt[..., 3:], dim=-1, eps=1e-8)
        scores = []
        for rows in _row_chunks(pred, gt):  # the point-segment tables are (rows, T, S)
            precision = _near_polyline(pred[rows, :, :3], directions[rows], gt[rows, :, :3],
                                       gt_directions[rows], distance, min_cosine)
            recall = _near_polyline(gt[rows, :, :3], gt_directions[rows], pred[rows, :, :3],
                                    directions[rows], distance, min_cosine)
            precision, recall = precision.float().mean(dim=-1), recall.float().mean(dim=-1)
            scores.append(2.0 * precision * recall / (precision + recall).clamp_min(1e-12))
        return torch.cat(scores) if scores else pred.new_zeros(0)


class SetCriterion:
    """
    Matched-path loss of FoldPath (see the module docstring for the terms).

    Parameters
    ----------
    weights
        :class:`LossWeights`.
    gamma
        focal γ (paper: 2).
    alpha
        focal α or ``None`` (paper: none).
    confidence_target
        ``'binary'`` (paper), ``'quality'``, ``'shape'`` or ``'blend'``.
    quality_distance
        position tolerance of the quality target (normalised units; default
        the F-score's δ, ``foldpath_ros.metrics.ap_dtw.DELTA``).
    quality_angle_deg
        orientation tolerance of the quality target (default the F-score's θ,
        ``THETA_DEG``).

    """

    def __init__(self, weights=LossWeights(), gamma=2.0, alpha=None,
                 confidence_target='binary', quality_distance=DELTA,
                 quality_angle_deg=THETA_DEG):
        """Validate and store the loss settings."""
        if confidence_target not in CONFIDENCE_TARGETS:
            raise ValueError(f'confidence_target must be one of {CONFIDENCE_TARGETS}, '
                             f'got {confidence_target!r}')
        if not gamma >= 0.0:
            raise ValueError(f'focal gamma must be >= 0, got {gamma}')
        if alpha is not None and not 0.0 <= alpha <= 1.0:
            raise ValueError(f'focal alpha must be None or in [0, 1], got {alpha}')
        if not (quality_distance > 0.0 and 0.0 < quality_angle_deg < 180.0):
            raise ValueError('quality_distance must be > 0 and quality_angle_deg in (0, 180)')
        self.weights = weights
        self.gamma = gamma
        self.alpha = alpha
        self.confidence_target = confidence_target
        self.quality_distance = quality_distance
        self.quality_angle_deg = quality_angle_deg
        self.quality_cos = math.cos(math.radians(quality_angle_deg))

    def __call__(self, poses, confidences, targets, match, normalizer=None, logits=False):
        """
        Return :class:`LossTerms` for one batch.

        Parameters
        ----------
        poses
            ``(B, N, T, 6)`` predicted poses (positions + unit directions).
        confidences
            ``(B, N)`` predicted confidences in ``(0, 1)`` (logits if ``logits``).
        targets
            :class:`foldpath_ros.train.targets.PathTargets` with ``paths (B, G, T, 6)``.
        match
            :class:`foldpath_ros.train.matcher.Match` for these poses and targets.
        normalizer
            divisor of the summed terms; default the number of matched paths
            (at least 1). DDP passes the global count divided by the world size.
        logits
            ``confidences`` are logits (numerically stable focal loss).

        """
        batch_idx, query_idx, _ = match.batch_indices()
        return self.matched(poses[batch_idx, query_idx], confidences, targets, match,
                            normalizer, logits)  # (M, T, 6) matched poses

    def matched(self, matched_pred, confidences, targets, match, normalizer=None,
                logits=False):
        """
        Return :class:`LossTerms` given only the matched queries' poses.

        ``matched_pred`` is ``(M, T, 6)``, row ``k`` the poses of pair ``k`` of
        ``match.batch_indices()``; the other arguments are those of :meth:`__call__`. The
        training loop uses this to run the path head for matched queries only: the unmatched
        ones get no path loss, so their poses are never needed for the gradient.
        """
        batch_idx, query_idx, target_idx = match.batch_indices()
        num_matched = int(batch_idx.numel())
        if normalizer is None:
            normalizer = float(max(num_matched, 1))
        poses = matched_pred
        matched_gt = targets.paths[batch_idx, target_idx].to(poses.dtype)  # (M, T, 6)
        distance = torch.linalg.vector_norm(
            matched_pred[..., :3] - matched_gt[..., :3], dim=-1)  # (M, T)
        cosine = F.cosine_similarity(matched_pred[..., 3:], matched_gt[..., 3:], dim=-1,
                                     eps=1e-8)  # (M, T)
        position = distance.mean(dim=-1).sum() / normalizer
        orientation = (1.0 - cosine).mean(dim=-1).sum() / normalizer

        conf_target = torch.zeros_like(confidences)  # (B, N)
        if self.confidence_target == 'binary':
            conf_target[batch_idx, query_idx] = 1.0
        else:
            with torch.no_grad():
                good = (distance < self.quality_distance) & (cosine > self.quality_cos)
                pointwise = good.to(conf_target.dtype).mean(dim=-1)  # (M,)
            quality = pointwise
            if self.confidence_target != 'quality':
                shape = shape_quality(matched_pred.detach(), matched_gt, self.quality_distance,
                                      self.quality_angle_deg).to(conf_target.dtype)
                quality = shape if self.confidence_target == 'shape' else 0.5 * (pointwise + shape)
            conf_target[batch_idx, query_idx] = quality
        confidence = focal_loss(confidences, conf_target, self.gamma, self.alpha,
                                from_logits=logits).sum() \
            / normalizer
        total = self.weights.points * (position + orientation) \
            + self.weights.confidence * confidence
        shape = None
        if self.weights.shape > 0.0:
            pred_xyz, gt_xyz = matched_pred[..., :3], matched_gt[..., :3]
            both = polyline_distance(pred_xyz, gt_xyz).mean(dim=-1) \
                + polyline_distance(gt_xyz, pred_xyz).mean(dim=-1)  # (M,)
            shape = 0.5 * both.sum() / normalizer
            total = total + self.weights.shape * shape
        return LossTerms(position=position, orientation=orientation, confidence=confidence,
                         total=total, num_matched=num_matched, shape=shape)


class TrainingLoss(torch.nn.Module):
    """
    The model's training forward (:meth:`FoldPath.training_forward`) and its loss terms.

    This is what ``DistributedDataParallel`` wraps (it hooks ``forward``); the model runs the
    network and asks the Hungarian matcher here which queries pair with which GT paths, the
    criterion scores the matched pairs. ``match_waypoints`` is ``train.match_waypoints`` (None:
    the head at all ``T`` for every query, as the held-out evaluation runs it).
    """

    def __init__(self, model, criterion, match_waypoints=None):
        """Wrap ``model`` (a FoldPath) and ``criterion`` (a SetCriterion)."""
        super().__init__()
        self.model = model
        self.criterion = criterion
        self.match_waypoints = match_waypoints

    def forward(self, points, s, targets, normalizer=None):
        """
        Return ``(LossTerms, TrainingOutput)`` for ``points (B, P, 3)``, ``s (T,)``, targets.

        ``targets`` is a PathTargets with ``paths (B, G, T, 6)`` at the same ``s``.
        """
        def match(positions, picks):  # (B, N, Tm, 3) at s[picks]
            return hungarian_match(positions, targets.paths[:, :, picks, :3], targets.mask)

        out = self.model.training_forward(points, s, match, self.match_waypoints)
        terms = self.criterion.matched(out.matched_poses, out.logits, targets, out.match,
                                       normalizer, logits=True)
        return terms, out
