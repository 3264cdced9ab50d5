"""AP_DTW: DTW against independent implementations, hand-computed F-scores and APs."""
from foldpath_ros.metrics import ap_dtw
import numpy as np
import pytest


def naive_dtw(a, b):
    """Textbook O(MK) DTW with squared Euclidean local cost, written out cell by cell."""
    m, k = len(a), len(b)
    acc = np.full((m + 1, k + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, m + 1):
        for j in range(1, k + 1):
            local = float(np.sum((a[i - 1] - b[j - 1]) ** 2))
            acc[i, j] = local + min(acc[i - 1, j - 1], acc[i - 1, j], acc[i, j - 1])
    return float(np.sqrt(acc[m, k]))


def line_path(count, spacing=0.01, direction=(0.0, 0.0, -1.0)):
    """Return a straight GT path along x, ``spacing`` apart, spraying along ``direction``."""
    poses = np.zeros((count, 6))
    poses[:, 0] = np.arange(count) * spacing
    poses[:, 3:] = direction
    return poses


@pytest.mark.parametrize('shape', [(1, 5), (6, 1), (7, 7), (12, 31), (64, 40), (200, 150)])
def test_dtw_matches_dtaidistance_and_naive(shape):
    from dtaidistance import dtw, dtw_ndim
    rng = np.random.default_rng(sum(shape))
    a = rng.normal(size=(shape[0], 3))
    b = rng.normal(size=(shape[1], 3))
    path_np, dist_np = ap_dtw.dtw_path(a, b, backend='numpy')
    path_c, dist_c = ap_dtw.dtw_path(a, b, backend='c')
    reference_path = np.asarray(dtw.warping_path(a, b, use_ndim=True))
    reference_dist = dtw_ndim.distance(a, b)
    assert np.array_equal(path_np, reference_path)
    assert np.array_equal(path_c, reference_path)
    assert dist_np == pytest.approx(dist_c, rel=1e-9)
    assert dist_np == pytest.approx(reference_dist, rel=1e-9)
    if shape[0] * shape[1] <= 2600:
        assert dist_np == pytest.approx(naive_dtw(a, b), rel=1e-9)
    # a warping path is monotone with unit steps and spans both lists
    steps = np.diff(path_np, axis=0)
    assert path_np[0].tolist() == [0, 0]
    assert path_np[-1].tolist() == [shape[0] - 1, shape[1] - 1]
    assert np.all((steps >= 0) & (steps <= 1)) and np.all(steps.sum(1) >= 1)
    # the path's summed cost is the DTW distance
    cost = np.sum((a[path_np[:, 0]] - b[path_np[:, 1]]) ** 2)
    assert np.sqrt(cost) == pytest.approx(dist_np, rel=1e-9)
    # the straight-line path is feasible, so it bounds the optimum from above
    assert ap_dtw.diagonal_path_cost(a, b) >= cost * (1 - 1e-12)


def test_early_abandoning_keeps_the_optimal_path_on_aligned_pairs():
    from dtaidistance import dtw
    rng = np.random.default_rng(11)
    t = np.linspace(0, 6, 450)
    gt = np.column_stack([np.cos(t), np.sin(t), t / 10])
    pred = gt[::3] + rng.normal(scale=0.005, size=(150, 3))
    path, distance = ap_dtw.dtw_path(pred, gt, backend='c')
    reference = np.asarray(dtw.warping_path(pred, gt, use_ndim=True))  # no bound
    assert np.array_equal(path, reference)
    assert distance == pytest.approx(ap_dtw.dtw_path(pred, gt, backend='numpy')[1], rel=1e-9)


@pytest.mark.parametrize('backend', ap_dtw.BACKENDS)
def test_identical_and_reversed_score_one(backend):
    gt = line_path(30)
    assert ap_dtw.pair_fscore(gt, gt, backend=backend) == 1.0
    assert ap_dtw.pair_fscore(gt[::-1], gt, backend=backend) == 1.0
    # in its own order only, a reversed path fails almost everywhere
    assert ap_dtw.pair_scores(gt[::-1], gt, backend=backend)[0] < 0.2


def test_offset_beyond_delta_scores_zero():
    gt = line_path(30)
    pred = gt.copy()
    pred[:, 2] += 0.03  # 0.03 > delta = 0.025
    assert ap_dtw.pair_fscore(pred, gt) == 0.0
    pred[:, 2] = gt[:, 2] + 0.02  # within delta
    assert ap_dtw.pair_fscore(pred, gt) == 1.0


def test_orientation_off_on_half_the_points_gives_half():
    gt = line_path(40)
    pred = gt.copy()
    tilt = np.radians(30.0)
    pred[20:, 3:] = (np.sin(tilt), 0.0, -np.cos(tilt))  # 30 deg > theta on the second half
    f, precision, recall = ap_dtw.pair_scores(pred, gt)
    assert (precision, recall) == (0.5, 0.5)
    assert ap_dtw.pair_fscore(pred, gt) == pytest.approx(0.5)
    pred[20:, 3:] = (np.sin(np.radians(9.0)), 0.0, -np.cos(np.radians(9.0)))  # under theta
    assert ap_dtw.pair_fscore(pred, gt) == 1.0


def test_half_length_prediction_known_precision_recall():
    # GT: 20 points 0.01 apart; prediction: exactly its first 10 points. DTW pairs the 10 GT
    # tail points with the prediction's last point, 0.01, 0.02, ... 0.10 away: only the first
    # two pass delta = 0.025. P = 1, R = 12/20, F = 2 * 0.6 / 1.6 = 0.75.
    gt = line_path(20)
    f, precision, recall = ap_dtw.pair_scores(gt[:10], gt)
    assert precision == 1.0
    assert recall == pytest.approx(12 / 20)
    assert f == pytest.approx(0.75)


def test_resolution_independent_for_dense_samplings():
    gt = line_path(101, spacing=0.005)
    pred = gt[::4]  # 0.02 apart: every GT point is within delta of its partner
    assert ap_dtw.pair_fscore(pred, gt) == 1.0


def test_densify_path_keeps_points_and_bounds_gaps():
    path = np.array([[0, 0, 0, 0, 0, -1], [0.035, 0, 0, 0, 0, -1], [0.035, 0.005, 0, 1, 0, 0]],
                    dtype=float)
    dense = ap_dtw.densify_path(path, 0.01)
    gaps = np.linalg.norm(np.diff(dense[:, :3], axis=0), axis=1)
    assert len(dense) == 4 + 1 + 1
    assert np.all(gaps <= 0.01 + 1e-12)
    for row in path[:, :3]:
        assert np.min(np.linalg.norm(dense[:, :3] - row, axis=1)) < 1e-12
    assert np.allclose(np.linalg.norm(dense[:, 3:], axis=1), 1.0)


def test_ap_on_constructed_ranking():
    # sample A has 2 GT paths, sample B one; predictions (confidence, F row):
    fscores = [np.array([[0.8, 0.1],     # A, conf .9: TP on GT0
                         [0.9, 0.6],     # A, conf .7: GT0 taken -> GT1 at tau .5, else FP
                         [0.95, 0.2]]),  # A, conf .6: both taken -> FP
               np.array([[0.3]])]        # B, conf .8: FP
    confidences = [np.array([0.9, 0.7, 0.6]), np.array([0.8])]
    # tau .5: TP FP TP FP, 3 GT. Envelope 1 up to recall 1/3 (34 of 101 recall points), 2/3 up
    # to recall 2/3 (33 points), then nothing.
    assert ap_dtw.average_precision(fscores, confidences, 0.5) == pytest.approx(56 / 101)
    # tau .7: TP FP FP FP: precision 1 up to recall 1/3 only.
    assert ap_dtw.average_precision(fscores, confidences, 0.7) == pytest.approx(34 / 101)
    # tau .96: nothing matches.
    assert ap_dtw.average_precision(fscores, confidences, 0.96) == 0.0


def test_greedy_match_takes_best_f_first():
    fscores = [np.array([[0.6, 0.9], [0.55, 0.0]])]
    confidences = [np.array([0.9, 0.8])]
    # the first prediction takes GT1 (its best), leaving GT0 for the second: perfect AP
    assert ap_dtw.average_precision(fscores, confidences, 0.5) == pytest.approx(1.0)


def test_ranking_is_by_confidence_across_samples():
    fscores = [np.array([[0.0]]), np.array([[1.0]])]
    low_first = ap_dtw.average_precision(fscores, [np.array([0.2]), np.array([0.9])], 0.5)
    high_first = ap_dtw.average_precision(fscores, [np.array([0.9]), np.array([0.2])], 0.5)
    assert low_first == pytest.approx(0.5 * 51 / 101 * 2)  # TP first: recall 0.5 at P 1
    assert high_first == pytest.approx(0.5 * 51 / 101)      # FP first: recall 0.5 at P 0.5


def test_ap_summary_scale_and_keys():
    fscores = [np.array([[1.0, 0.0], [0.0, 0.3]])]
    summary = ap_dtw.ap_summary(fscores, [np.array([0.9, 0.1])])
    assert summary['AP_DTW_50'] == pytest.approx(100 * 51 / 101)  # one of two GT found
    assert summary['AP_DTW'] == pytest.approx(100 * 51 / 101)
    # easy thresholds .05-.30 also accept the 0.3 pair (both found: AP 100) for 6 of 10 taus
    assert summary['AP_DTW_easy'] == pytest.approx((6 * 100 + 4 * 100 * 51 / 101) / 10)
    assert set(summary['AP_per_tau']) >= {'0.50', '0.95', '0.05'}


def test_pruning_changes_no_score_that_matters():
    rng = np.random.default_rng(3)
    gts = [line_path(60) + [0, 0.05 * g, 0, 0, 0, 0] for g in range(4)]
    preds = []
    for n in range(8):
        p = gts[n % 4].copy()
        p[:, :3] += rng.normal(scale=0.01 * (n // 4 + 1), size=(60, 3))
        preds.append(p[::-1] if n % 3 == 0 else p)
    preds.append(gts[0] + [0, 0, 1.0, 0, 0, 0])  # far away: pruned by bounding box
    pruned = ap_dtw.sample_fscores(preds, gts, prune=True)
    full = ap_dtw.sample_fscores(preds, gts, prune=False)
    # both orders of every pair, nothing skipped
    direct = np.array([[ap_dtw.pair_fscore(p, g) for g in gts] for p in preds])
    assert np.array_equal(full, direct)
    keep = full >= ap_dtw.TAUS_EASY[0]
    assert np.array_equal(pruned[keep], full[keep])
    low = pruned[~keep]
    assert np.all((low == 0) | (low == full[~keep]))  # below every tau: exact or skipped
    assert pruned[-1].sum() == 0 and full[:8].max() > 0.5


def test_parallel_equals_serial():
    rng = np.random.default_rng(4)
    samples = []
    for s in range(3):
        gts = [line_path(40) + [0, 0.1 * g, 0, 0, 0, 0] for g in range(3)]
        preds = [g + np.r_[rng.normal(scale=0.01, size=3), 0, 0, 0] for g in gts]
        samples.append((preds, gts))
    serial = ap_dtw.dataset_fscores(samples, workers=1)
    parallel = ap_dtw.dataset_fscores(samples, workers=2)
    for a, b in zip(serial, parallel):
        assert np.array_equal(a, b)


def test_bad_inputs_raise_clear_errors():
    gt = line_path(10)
    with pytest.raises(ValueError, match='backend'):
        ap_dtw.dtw_path(gt[:, :3], gt[:, :3], backend='gpu')
    with pytest.raises(ValueError, match=r'\(n, 6\)'):
        ap_dtw.pair_fscore(gt[:, :3], gt)
    bad = gt.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match='non-finite'):
        ap_dtw.pair_fscore(bad, gt)
    bad = gt.copy()
    bad[2, 3:] = 0
    with pytest.raises(ValueError, match='zero-length'):
        ap_dtw.pair_fscore(gt, bad)
    with pytest.raises(ValueError, match='confidences'):
        ap_dtw.average_precision([np.zeros((2, 1))], [np.zeros(3)], 0.5)
    with pytest.raises(ValueError, match='max_spacing'):
        ap_dtw.densify_path(gt, 0.0)
    assert np.isnan(ap_dtw.average_precision([np.zeros((2, 0))], [np.zeros(2)], 0.5))
