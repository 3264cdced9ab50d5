"""
Confidence calibration: make a checkpoint's confidences mean what the default threshold assumes.

A confidence head trained on a quality-aware target (``train.confidence_target: quality``,
``shape`` or ``blend``)
ranks a model's paths by how good they are, which is what AP rewards, but its values are
expected qualities (the share of a path's samples within tolerance, a shape F-score, or their
mean), not probabilities that
a path is a true stroke: at the planner's threshold 0.5 it keeps about half of the paths the
expert paints. Platt scaling fixes that without touching the ranking:

1. run the checkpoint on a split's parts (``foldpath_ros.metrics.commands.predict_checkpoint``)
   and score every prediction against the part's expert paths as ``foldpath eval`` does
   (surface snap, F-scores: :func:`foldpath_ros.metrics.scoring.fscore_matrices`);
2. label each prediction a true stroke when AP's greedy matching at F threshold ``tau`` gives
   it a GT path of its own (:func:`foldpath_ros.metrics.ap_dtw.greedy_true_positives`: a
   duplicate of a stroke already matched is a false one, as in AP). ``foldpath calibrate
   --tau auto`` (the default) tries AP_DTW_easy's thresholds 0.05 ... 0.5 and keeps the one
   whose calibrated confidences keep the expert's number of paths per part at 0.5 on the
   fitting parts: what the planner's default threshold assumes. A fixed ``tau`` trades paths
   for precision: on shelves (model card) 0.5 kept 14.9 paths per part of the expert's 21.1
   and painted 53.6 %, 0.25 kept 18.9 and painted 63.7 %, AP 54.2 either way;
3. fit ``p = sigmoid(a z + b)`` on the confidence logits ``z`` (:func:`fit_platt`, ``a > 0``);
   with ``--tau auto`` then shift ``b`` so that exactly the expert's number of paths reaches
   0.5 on the fitting parts (:func:`count_shift`), counting only the paths the planner would
   publish (a duplicate of a more confident path is dropped before retiming,
   :func:`foldpath_ros.metrics.scoring.fscore_matrices`; the ninth session's shelves model
   kept 19.4 paths per part on the test parts, of which the planner published 15.2, for the
   expert's 21.1). On windows and containers even the loosest label (0.05) left the Platt fit
   keeping fewer paths than the expert (16.3 of 17.0, 4.0 of 5.0 per part), because the
   quality head scores some true strokes low; the shift moves the cut down the same ranking,
   so AP is unchanged and the node keeps the count the expert paints;
4. fold ``a`` and ``b`` into the confidence head's last linear layer
   (:func:`fold_into_head`), so the calibrated checkpoint is an ordinary checkpoint: the
   planner, the node and ``foldpath eval`` need nothing new, and its paths and ranking (hence
   every AP) are those of the input checkpoint.
"""
import math

import numpy as np
from scipy.special import expit, logit as scipy_logit

# L2 penalty of the Platt fit (on a and b): keeps a separable toy problem finite.
RIDGE = 1e-6
# Newton iterations of the Platt fit.
MAX_ITERATIONS = 100


def fit_platt(logits, labels):
    """
    Return ``(a, b)`` maximising the likelihood of ``labels`` under ``sigmoid(a z + b)``.

    ``logits`` ``z`` (S,) finite, ``labels`` (S,) 0/1 with both values present. Raises
    ValueError for bad input or a fit whose slope ``a`` is not positive (confidences that do
    not rank true strokes above false ones cannot be calibrated by a monotone map).
    """
    z = np.asarray(logits, dtype=np.float64).reshape(-1)
    y = np.asarray(labels, dtype=np.float64).reshape(-1)
    if z.shape != y.shape or z.size == 0:
        raise ValueError(f'logits and labels must be equal-length vectors, got {z.shape}, '
                         f'{y.shape}')
    if not np.all(np.isfinite(z)):
        raise ValueError('logits must be finite')
    if not np.all((y == 0) | (y == 1)) or y.min() == y.max():
        raise ValueError('labels must be 0/1 with both classes present')
    features = np.stack([z, np.ones_like(z)], axis=1)  # (S, 2)
    weights = np.array([1.0, 0.0])
    for _ in range(MAX_ITERATIONS):
        p = expit(features @ weights)
        gradient = features.T @ (p - y) + RIDGE * weights
        hessian = (features * (p * (1.0 - p))[:, None]).T @ features + RIDGE * np.eye(2)
        step = np.linalg.solve(hessian, gradient)
        weights = weights - step
        if np.abs(step).max() < 1e-10:
            break
    a, b = float(weights[0]), float(weights[1])
    if not (math.isfinite(a) and math.isfinite(b)) or a <= 0.0:
        raise ValueError(f'the confidences do not rank true strokes above false ones (Platt '
                         f'slope {a:.3g}); calibration needs a positive slope')
    return a, b


def count_shift(scores, keep):
    """
    Return the ``shift`` after which exactly ``keep`` of ``scores`` are at or above 0.

    ``scores`` (S,) finite logits, ``keep`` an integer in [1, S]: the cut goes half-way between
    the ``keep``-th and the next highest score (ties there keep them all).
    """
    ordered = np.sort(np.asarray(scores, dtype=np.float64).reshape(-1))[::-1]
    if not 1 <= keep <= ordered.size:
        raise ValueError(f'keep must be in [1, {ordered.size}], got {keep}')
    if keep == ordered.size:
        return float(-ordered[-1])
    return float(-(ordered[keep - 1] + ordered[keep]) / 2.0)


def fit_calibration(fscores, confidences, tau=None, duplicates=None):
    """
    Fit the calibration of predictions scored against their parts' expert paths.

    ``fscores`` (one (N, G) F-score matrix per part) and ``confidences`` (one (N,) vector per
    part) are what AP ranks. ``tau`` (None: auto, see the module docstring) labels the true
    strokes (:func:`~foldpath_ros.metrics.ap_dtw.greedy_true_positives`); with auto ``tau``
    :func:`count_shift` is added to ``b`` so that the expert's number of paths reaches 0.5 on
    these parts (a given ``tau`` keeps Platt's own ``b``). Returns a dict:
    ``scale`` and ``shift`` (``a``, ``b``, the count shift included), the ``tau`` used, paths
    per part at 0.5 for each ``tau`` tried and before/after calibration, the count shift and
    the Platt fit's own count, true strokes and expert paths per part, the counts of parts and
    predictions. ValueError when no ``tau`` gives both classes.

    ``duplicates`` (one (N,) bool vector per part, None: none) flags the predictions the
    planner drops as repeats of more confident ones
    (:func:`foldpath_ros.metrics.scoring.fscore_matrices`): every count above (the one ``tau``
    is chosen by, the count shift's, before and after) is then of the paths the planner would
    publish, so that 0.5 keeps the expert's number of distinct strokes; duplicates still enter
    the Platt fit, as the false strokes AP counts them as.
    """
    from foldpath_ros.metrics.ap_dtw import greedy_true_positives, TAUS_EASY

    z = logit(np.concatenate(confidences))
    parts = len(confidences)
    counted = (np.ones(z.size, dtype=bool) if duplicates is None else
               ~np.concatenate([np.asarray(d, dtype=bool).reshape(-1) for d in duplicates]))
    if counted.size != z.size:
        raise ValueError(f'duplicates flag {counted.size} predictions, confidences {z.size}')
    expert = sum(np.shape(m)[1] for m in fscores) / parts
    fits = {}  # tau -> (a, b, true strokes, paths per part kept at 0.5)
    for candidate in (TAUS_EASY if tau is None else (tau,)):
        labels = np.concatenate([greedy_true_positives(m, c, candidate)
                                 for m, c in zip(fscores, confidences)])
        try:
            a, b = fit_platt(z, labels)
        except ValueError:
            if tau is not None:
                raise
            continue  # no true stroke (or no false one) at this threshold
        fits[candidate] = (a, b, int(labels.sum()),
                           float((a * z + b >= 0.0)[counted].sum() / parts))
    if not fits:
        raise ValueError('no F threshold of 0.05 ... 0.5 gives both true and false strokes to '
                         'fit on')
    # auto: the count closest to the expert's; a tie goes to the stricter threshold
    chosen = min(fits, key=lambda t: (abs(fits[t][3] - expert), -t))
    a, b, true_strokes, kept_platt = fits[chosen]
    shift = 0.0
    if tau is None:
        keep = min(max(int(round(expert * parts)), 1), int(counted.sum()))
        shift = count_shift((a * z + b)[counted], keep)
    kept = float((a * z + b + shift >= 0.0)[counted].sum() / parts)
    return {
        'scale': a, 'shift': b + shift, 'tau': chosen,
        'count_shift': shift, 'paths_per_part_at_0.5_platt': kept_platt,
        'paths_per_part_at_0.5_by_tau': {f'{t:g}': fit[3] for t, fit in fits.items()},
        'parts': parts, 'predictions': int(z.size),
        'true_strokes_per_part': true_strokes / parts,
        'expert_paths_per_part': float(expert),
        'paths_per_part_at_0.5_before': float((z >= 0.0)[counted].sum() / parts),
        'paths_per_part_at_0.5_after': kept,
        # the counts above leave out the planner's duplicates (these many per part)
        'counts_without_duplicates': duplicates is not None,
        'duplicates_per_part': float((~counted).sum() / parts),
        'paths_per_part_at_0.5_with_duplicates': float((a * z + b + shift >= 0.0).sum() / parts),
    }


def fold_into_head(model, a, b):
    """Scale and shift ``model``'s confidence logits in place: ``z -> a z + b`` (``a > 0``)."""
    import torch

    if not (a > 0.0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f'calibration needs a finite positive slope and a finite shift, got '
                         f'{a}, {b}')
    last = model.confidence_head.mlp[-1]
    with torch.no_grad():
        last.weight.mul_(a)
        last.bias.mul_(a).add_(b)
    return model


def logit(confidences):
    """Return ``log(p / (1 - p))`` of confidences in (0, 1), clipped away from 0 and 1."""
    return scipy_logit(np.clip(np.asarray(confidences, dtype=np.float64), 1e-12, 1.0 - 1e-12))


__all__ = ['count_shift', 'fit_calibration', 'fit_platt', 'fold_into_head', 'logit']
