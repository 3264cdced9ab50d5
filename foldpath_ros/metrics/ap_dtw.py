"""
AP_DTW: the FoldPath paper's path-level average precision built on DTW-aligned F-scores.

Definitions (the paper's Metric section, ``../shared/DESIGN.md`` section 4):

DTW alignment
    Classic dynamic time warping (Sakoe and Chiba, 1978) of two 3-D point lists ``a`` (M, 3)
    and ``b`` (K, 3) of any lengths: a monotone warping path from ``(0, 0)`` to ``(M-1, K-1)``
    with steps (1, 1), (1, 0), (0, 1) that minimises the sum of the local costs. The local cost
    is the *squared* Euclidean distance, as in ``dtaidistance`` and ``tslearn`` (the reported
    DTW distance is the square root of the summed cost, as they report it). Ties in back-tracking
    prefer the diagonal step, then the step that decreases the index into ``a``.

Closest DTW partner
    The warping path assigns every point of one list one or more partners in the other. A
    point's *closest DTW partner* is, among the partners the warping path assigns to it, the one
    nearest in 3-D position (the first along the path on an exact tie). Its orientation is the
    one compared with the point's orientation.

F-score of a (prediction, GT) pair
    A prediction point counts for precision, and a GT point for recall, when its closest DTW
    partner lies closer than ``delta`` (0.025, normalised units) *and* their spray directions
    differ by less than ``theta`` (10 degrees); ``P`` and ``R`` are those fractions of the
    prediction's M and the GT's K points, ``F = 2PR / (P + R)`` (0 when both are 0). The
    prediction is scored in its own order and reversed (painting has no preferred direction);
    the larger F is kept.

AP at threshold tau
    All predictions of the whole test set (all N of every sample, whatever their confidence)
    are ranked by confidence, highest first (a stable sort: ties keep sample order, then query
    order). Walking down the ranking, a prediction is a true positive when some GT path of its
    own sample that no earlier prediction has matched has ``F >= tau``; it then takes the one
    with the best F. The AP is the area under the interpolated precision-recall curve sampled at
    the 101 recall points 0, 0.01, ..., 1 (COCO's ``accumulate``). ``AP_DTW`` is the mean over
    tau = 0.50:0.05:0.95, ``AP_DTW^50`` the AP at 0.5 and ``AP_DTW^easy`` the mean over
    tau = 0.05:0.05:0.50; all are reported on the paper's 0-100 scale.

Ground truth resolution
    GT paths enter at their full recorded resolution, densified by :func:`densify_path` so that
    consecutive points are at most 1 cm apart (in metres, before normalisation); never at the
    training's sparse T (a perfect prediction of a long raster would otherwise fail ``delta``
    against a GT that cuts its corners).

Speed
    Pairs whose bounding boxes are at least ``delta`` apart cannot have a single point within
    ``delta`` of the other path, so their F is exactly 0 and DTW is skipped. A second, exact
    bound skips DTW when even the nearest-neighbour fractions (any partner, not only DTW ones)
    cannot reach ``min_fscore`` (default 0.05, the smallest tau used): such pairs are reported
    as F = 0, which changes no AP at any tau >= ``min_fscore``. The order whose end points lie
    nearer the GT's is scored first; the other order is skipped when the first already reaches
    the nearest-neighbour bound (it cannot do better). DTW itself runs in ``dtaidistance``'s C
    implementation (``backend='c'``) with exact early abandoning (:func:`_dtw_path_c`);
    ``backend='numpy'`` is our own anti-diagonal wavefront implementation, kept as the
    reference the tests compare with.
"""
import multiprocessing

import numpy as np
from scipy.spatial import cKDTree

DELTA = 0.025
"""Position threshold, normalised units (the paper)."""
THETA_DEG = 10.0
"""Orientation threshold, degrees (the paper)."""
GT_MAX_SPACING_M = 0.01
"""Largest gap between consecutive GT points fed to the metric, metres (the issue)."""
TAUS = tuple(round(0.50 + 0.05 * k, 2) for k in range(10))
"""F thresholds averaged into AP_DTW: 0.50, 0.55, ..., 0.95."""
TAUS_EASY = tuple(round(0.05 + 0.05 * k, 2) for k in range(10))
"""F thresholds averaged into AP_DTW^easy: 0.05, 0.10, ..., 0.50."""
RECALL_POINTS = np.linspace(0.0, 1.0, 101)
"""COCO's 101 recall sample points."""
BACKENDS = ('c', 'numpy')


def _as_rows(values, width, what, name):
    """Return ``values`` as a finite, non-empty (n, width) float64 array or raise."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != width or array.shape[0] == 0:
        raise ValueError(f'{name}: expected a non-empty (n, {width}) {what}, got shape '
                         f'{array.shape}')
    if not np.all(np.isfinite(array)):
        raise ValueError(f'{name}: contains non-finite values')
    return array


def _as_points(points, name):
    return np.ascontiguousarray(_as_rows(points, 3, 'point list', name))


def _as_poses(poses, name):
    array = _as_rows(poses, 6, 'pose list (x, y, z, dx, dy, dz)', name)
    norms = np.linalg.norm(array[:, 3:], axis=1)
    if np.any(norms < 1e-9):
        raise ValueError(f'{name}: has a zero-length spray direction')
    out = array.copy()
    out[:, 3:] /= norms[:, None]
    return out


def dtw_path(a, b, backend='c'):
    """
    Align two 3-D point lists by DTW.

    Parameters
    ----------
    a
        (M, 3) points.
    b
        (K, 3) points.
    backend
        ``'c'`` (dtaidistance's compiled DTW) or ``'numpy'`` (our wavefront).

    Returns
    -------
        ``(path, distance)``: ``path`` an (L, 2) int array of index pairs ``(i into a, j into
        b)`` from ``(0, 0)`` to ``(M-1, K-1)``; ``distance`` the square root of the summed
        squared Euclidean distances along it.

    """
    a = _as_points(a, 'a')
    b = _as_points(b, 'b')
    if backend == 'c':
        return _dtw_path_c(a, b)
    if backend == 'numpy':
        return _dtw_path_numpy(a, b)
    raise ValueError(f'unknown DTW backend {backend!r}; expected one of {BACKENDS}')


def diagonal_path_cost(a, b):
    """
    Return the summed squared distance along the straight-line warping path of ``a``, ``b``.

    The path pairs each index of the longer list with the proportionally placed index of the
    shorter one (``round(i (n-1) / (m-1))``), whose increments are 0 or 1: a valid warping
    path, so its cost bounds the DTW optimum from above.
    """
    m, k = len(a), len(b)
    if m >= k:
        i = np.arange(m)
        j = np.round(i * ((k - 1) / max(m - 1, 1))).astype(np.intp)
    else:
        j = np.arange(k)
        i = np.round(j * ((m - 1) / max(k - 1, 1))).astype(np.intp)
    return float(((a[i] - b[j]) ** 2).sum())


def _dtw_path_c(a, b):
    """
    Compiled DTW with exact early abandoning.

    dtaidistance abandons cells whose accumulated cost exceeds ``max_dist``; the straight-line
    path's cost (:func:`diagonal_path_cost`) is an upper bound on the optimum, so every cell
    of the optimal path survives and the result is unchanged, while well-aligned pairs (the
    ones that matter) skip most of the matrix (about 9x faster on a 384 x 3000 pair).
    """
    from dtaidistance import dtw
    bound = np.sqrt(diagonal_path_cost(a, b)) * (1 + 1e-7) + 1e-12
    path, distance = dtw.warping_path(a, b, use_ndim=True, use_c=True, include_distance=True,
                                      max_dist=bound)
    path = np.asarray(path, dtype=np.intp).reshape(-1, 2)
    if len(path) == 0 or not np.isfinite(distance):  # never expected; fall back to no bound
        path, distance = dtw.warping_path(a, b, use_ndim=True, use_c=True,
                                          include_distance=True)
        path = np.asarray(path, dtype=np.intp).reshape(-1, 2)
    return path, float(distance)


def _dtw_path_numpy(a, b):
    """Wavefront DTW: one vectorised update per anti-diagonal, then back-tracking."""
    m, k = len(a), len(b)
    cost = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)  # (M, K)
    # accumulated cost with an inf border row/column: acc[i + 1, j + 1] is cell (i, j)
    acc = np.full((m + 1, k + 1), np.inf)
    acc[0, 0] = 0.0
    flat = acc.reshape(-1)  # (M+1)*(K+1) view
    width = k + 1
    for diagonal in range(m + k - 1):
        i = np.arange(max(0, diagonal - k + 1), min(diagonal, m - 1) + 1)
        j = diagonal - i
        here = (i + 1) * width + (j + 1)
        best = np.minimum(np.minimum(flat[here - width - 1], flat[here - width]), flat[here - 1])
        flat[here] = cost[i, j] + best
    # back-track: prefer the diagonal, then the step back in a, then the step back in b
    i, j = m, k
    steps = [(m - 1, k - 1)]
    while i > 1 or j > 1:
        diag, up, left = acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1]
        if diag <= up and diag <= left:
            i, j = i - 1, j - 1
        elif up <= left:
            i -= 1
        else:
            j -= 1
        steps.append((i - 1, j - 1))
    path = np.asarray(steps[::-1], dtype=np.intp)  # (L, 2)
    return path, float(np.sqrt(acc[m, k]))


def densify_path(path, max_spacing):
    """
    Insert evenly spaced points so no two consecutive poses are farther apart than a limit.

    Recorded points are kept; a segment of length ``d`` gains ``ceil(d / max_spacing) - 1``
    interior points on the straight line between its ends, with directions interpolated
    linearly and re-normalised.

    Parameters
    ----------
    path
        (K, 6) poses (positions in any unit, unit spray directions).
    max_spacing
        largest allowed gap, in the positions' unit (> 0).

    Returns
    -------
        (K', 6) poses, K' >= K.

    """
    poses = _as_poses(path, 'path')
    if not max_spacing > 0:
        raise ValueError(f'max_spacing must be positive, got {max_spacing}')
    if len(poses) < 2:
        return poses
    gaps = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)  # (K-1,)
    pieces = np.maximum(1, np.ceil(gaps / max_spacing - 1e-9).astype(int))  # (K-1,)
    segment = np.repeat(np.arange(len(gaps)), pieces)  # (K'-1,)
    first = np.repeat(np.cumsum(pieces) - pieces, pieces)
    fraction = (np.arange(len(segment)) - first) / pieces[segment]  # in [0, 1)
    start, end = poses[segment], poses[segment + 1]
    dense = start + fraction[:, None] * (end - start)  # (K'-1, 6)
    dense = np.vstack([dense, poses[-1:]])
    norms = np.linalg.norm(dense[:, 3:], axis=1)
    if np.any(norms < 1e-9):
        raise ValueError('path: consecutive spray directions are opposite; cannot interpolate')
    dense[:, 3:] /= norms[:, None]
    return dense


def _closest_partner_ok(owner, partner_ok, distance):
    """For each owner index (sorted along the path), whether its nearest partner passes."""
    order = np.lexsort((distance, owner))
    owner_sorted = owner[order]
    first = np.flatnonzero(np.r_[True, owner_sorted[1:] != owner_sorted[:-1]])
    return partner_ok[order[first]]


def _aligned_fscore(pred, gt, path, delta, cos_theta):
    i, j = path[:, 0], path[:, 1]
    distance = np.linalg.norm(pred[i, :3] - gt[j, :3], axis=1)  # (L,)
    cosine = np.einsum('ld,ld->l', pred[i, 3:], gt[j, 3:])
    passes = (distance < delta) & (cosine > cos_theta)
    precision = _closest_partner_ok(i, passes, distance).mean()
    recall = _closest_partner_ok(j, passes, distance).mean()
    if precision + recall == 0:
        return 0.0, precision, recall
    return 2 * precision * recall / (precision + recall), precision, recall


def pair_scores(pred, gt, delta=DELTA, theta_deg=THETA_DEG, backend='c'):
    """
    Precision, recall and F-score of one (prediction, GT) pair in the prediction's order.

    Parameters
    ----------
    pred
        (M, 6) predicted poses, normalised positions, spray directions.
    gt
        (K, 6) ground-truth poses, same units.
    delta
        position threshold (same units as the positions).
    theta_deg
        orientation threshold, degrees.
    backend
        DTW backend, see :func:`dtw_path`.

    Returns
    -------
        ``(f, precision, recall)`` floats in [0, 1], no reversal.

    """
    pred = _as_poses(pred, 'pred')
    gt = _as_poses(gt, 'gt')
    path, _ = dtw_path(pred[:, :3], gt[:, :3], backend)
    return _aligned_fscore(pred, gt, path, delta, np.cos(np.radians(theta_deg)))


def pair_fscore(pred, gt, delta=DELTA, theta_deg=THETA_DEG, backend='c'):
    """
    F-score of one (prediction, GT) pair: the max over the prediction's order and reverse.

    Args as :func:`pair_scores`. Returns a float in [0, 1].
    """
    pred = _as_poses(pred, 'pred')
    forward = pair_scores(pred, gt, delta, theta_deg, backend)[0]
    backward = pair_scores(pred[::-1], gt, delta, theta_deg, backend)[0]
    return max(forward, backward)


def _bbox_gap(lo_a, hi_a, lo_b, hi_b):
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(lo_b - hi_a, lo_a - hi_b))))


def _within_fraction(points, tree, delta):
    distance, _ = tree.query(points, k=1, distance_upper_bound=delta * 1.000001)
    return float(np.mean(distance < delta))


def sample_fscores(predictions, gt_paths, delta=DELTA, theta_deg=THETA_DEG, backend='c',
                   min_fscore=TAUS_EASY[0], prune=True):
    """
    F-score matrix of every prediction of one sample against every GT path of it.

    Parameters
    ----------
    predictions
        (N, T, 6) array or list of (M_n, 6) predicted poses, normalised.
    gt_paths
        list of (K_g, 6) GT poses, normalised, at full (densified) resolution.
    delta, theta_deg, backend
        see :func:`pair_scores`.
    min_fscore
        with ``prune``, pairs whose exact nearest-neighbour upper bound on F is
        below this are reported as 0 without running DTW (see the module docstring).
    prune
        skip DTW for pairs that provably score 0 (bounding boxes ``delta`` apart) or
        below ``min_fscore``; ``False`` runs DTW on every pair.

    Returns
    -------
        (N, G) float array, F in [0, 1].

    """
    preds = [_as_poses(p, f'prediction {n}') for n, p in enumerate(predictions)]
    gts = [_as_poses(g, f'GT path {k}') for k, g in enumerate(gt_paths)]
    cos_theta = np.cos(np.radians(theta_deg))
    scores = np.zeros((len(preds), len(gts)))
    if not preds or not gts:
        return scores
    gt_boxes = [(g[:, :3].min(0), g[:, :3].max(0)) for g in gts]
    gt_trees = [cKDTree(g[:, :3]) for g in gts] if prune else None
    for n, pred in enumerate(preds):
        lo, hi = pred[:, :3].min(0), pred[:, :3].max(0)
        pred_tree = None
        reversed_pred = pred[::-1]
        for k, gt in enumerate(gts):
            if prune:
                if _bbox_gap(lo, hi, *gt_boxes[k]) >= delta:
                    continue
                if pred_tree is None:
                    pred_tree = cKDTree(pred[:, :3])
                precision_bound = _within_fraction(pred[:, :3], gt_trees[k], delta)
                if 2 * precision_bound / (precision_bound + 1) < min_fscore:
                    continue  # even a perfect recall could not lift F to min_fscore
                recall_bound = _within_fraction(gt[:, :3], pred_tree, delta)
                total = precision_bound + recall_bound
                if total == 0 or 2 * precision_bound * recall_bound / total < min_fscore:
                    continue
                bound = 2 * precision_bound * recall_bound / total
            else:
                bound = 1.0
            # try first the order whose ends lie nearer the GT's ends; the other order cannot
            # beat the nearest-neighbour bound, so it is skipped when the first one reaches it
            same = (np.linalg.norm(pred[0, :3] - gt[0, :3]) +
                    np.linalg.norm(pred[-1, :3] - gt[-1, :3]))
            swapped = (np.linalg.norm(pred[-1, :3] - gt[0, :3]) +
                       np.linalg.norm(pred[0, :3] - gt[-1, :3]))
            orders = (pred, reversed_pred) if same <= swapped else (reversed_pred, pred)
            best = 0.0
            for candidate in orders:
                path, _ = dtw_path(candidate[:, :3], gt[:, :3], backend)
                best = max(best, _aligned_fscore(candidate, gt, path, delta, cos_theta)[0])
                if best >= bound:
                    break
            scores[n, k] = best
    return scores


def _sample_fscores_star(job):
    predictions, gt_paths, kwargs = job
    return sample_fscores(predictions, gt_paths, **kwargs)


def dataset_fscores(samples, workers=1, progress=None, **kwargs):
    """
    F-score matrices for many samples, optionally in parallel worker processes.

    Parameters
    ----------
    samples
        iterable of ``(predictions, gt_paths)`` as :func:`sample_fscores` takes.
    workers
        number of processes (1: in this process).
    progress
        optional callable wrapping an iterable (e.g. ``tqdm``) for a progress bar.
    **kwargs
        passed to :func:`sample_fscores`.

    Returns
    -------
        list of (N_s, G_s) arrays, in sample order.

    """
    jobs = [(p, g, kwargs) for p, g in samples]
    wrap = progress if progress is not None else (lambda iterable, **_: iterable)
    if workers <= 1 or len(jobs) <= 1:
        return [_sample_fscores_star(job) for job in wrap(jobs, total=len(jobs))]
    context = multiprocessing.get_context('fork')
    with context.Pool(workers) as pool:
        return list(wrap(pool.imap(_sample_fscores_star, jobs), total=len(jobs)))


def average_precision(fscores, confidences, tau):
    """
    COCO 101-point interpolated AP of a ranked test set at one F threshold.

    Parameters
    ----------
    fscores
        list (one per sample) of (N_s, G_s) F-score matrices.
    confidences
        list (one per sample) of (N_s,) prediction confidences.
    tau
        F threshold for a true positive.

    Returns
    -------
        AP in [0, 1]; NaN when the test set has no GT path.

    """
    if len(fscores) != len(confidences):
        raise ValueError(f'{len(fscores)} F-score matrices but {len(confidences)} '
                         'confidence vectors')
    scores = []
    total_gt = 0
    for s, (matrix, confidence) in enumerate(zip(fscores, confidences)):
        matrix = np.asarray(matrix, dtype=np.float64)
        confidence = np.asarray(confidence, dtype=np.float64).reshape(-1)
        if matrix.ndim != 2 or matrix.shape[0] != len(confidence):
            raise ValueError(f'sample {s}: F-score matrix shape {matrix.shape} does not match '
                             f'{len(confidence)} confidences')
        if not np.all(np.isfinite(confidence)):
            raise ValueError(f'sample {s}: non-finite confidence')
        total_gt += matrix.shape[1]
        scores.extend(confidence.tolist())
    if total_gt == 0:
        return float('nan')
    order = np.argsort(-np.asarray(scores), kind='mergesort')
    # A sample's matches depend only on its own predictions' order, which the global
    # ranking keeps (stable sort), so each sample is matched on its own.
    flags = [greedy_true_positives(m, c, tau) for m, c in zip(fscores, confidences)]
    return _interpolated_ap(np.concatenate(flags)[order], total_gt)


def greedy_true_positives(matrix, confidence, tau):
    """
    Return which of one sample's predictions are true positives at F threshold ``tau``, (N,).

    AP's matching: predictions in decreasing confidence (ties in query order) each take the
    unmatched GT path they score best against, a true positive when that F is at least
    ``tau``; a prediction of a stroke already matched (a duplicate) is a false positive.
    ``matrix`` (N, G) F-scores, ``confidence`` (N,).
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    confidence = np.asarray(confidence, dtype=np.float64).reshape(-1)
    true_positive = np.zeros(len(confidence), dtype=bool)
    if matrix.ndim != 2 or matrix.shape[1] == 0:
        return true_positive
    matched = np.zeros(matrix.shape[1], dtype=bool)
    for n in np.argsort(-confidence, kind='mergesort'):
        row = np.where(matched, -1.0, matrix[n])
        best = int(np.argmax(row))
        if row[best] >= tau:
            matched[best] = True
            true_positive[n] = True
    return true_positive


def _interpolated_ap(true_positive, total_gt):
    """COCO ``accumulate``: precision envelope sampled at :data:`RECALL_POINTS`."""
    if len(true_positive) == 0:
        return 0.0
    tp = np.cumsum(true_positive)
    fp = np.cumsum(~true_positive)
    recall = tp / total_gt
    precision = tp / (tp + fp)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    index = np.searchsorted(recall, RECALL_POINTS, side='left')
    sampled = np.where(index < len(envelope), envelope[np.minimum(index, len(envelope) - 1)],
                       0.0)
    return float(sampled.mean())


def ap_summary(fscores, confidences):
    """
    Return the paper's AP numbers on its 0-100 scale.

    Returns
    -------
        dict with ``'AP_DTW'`` (mean over :data:`TAUS`), ``'AP_DTW_50'`` (tau 0.5) and
        ``'AP_DTW_easy'`` (mean over :data:`TAUS_EASY`), plus ``'AP_per_tau'`` mapping each
        tau to its AP; values 0-100 (NaN without GT).

    """
    per_tau = {tau: 100.0 * average_precision(fscores, confidences, tau)
               for tau in sorted(set(TAUS) | set(TAUS_EASY))}
    return {
        'AP_DTW': float(np.mean([per_tau[t] for t in TAUS])),
        'AP_DTW_50': per_tau[0.5],
        'AP_DTW_easy': float(np.mean([per_tau[t] for t in TAUS_EASY])),
        'AP_per_tau': {f'{t:.2f}': v for t, v in per_tau.items()},
    }
