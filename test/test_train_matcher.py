"""Tests of the Hungarian matcher and the GT resampling it is fed with."""
import itertools

from foldpath_ros.train.matcher import hungarian_match, matching_cost, MatchingError
from foldpath_ros.train.targets import build_targets, path_length, resample_path
import numpy as np
import pytest
import torch


def constant_paths(centres, steps):
    """Return ``(1, len(centres), T, 3)`` paths that sit at one point each."""
    centres = torch.as_tensor(centres, dtype=torch.float32)
    return centres[None, :, None, :].expand(1, len(centres), steps, 3).clone()


def brute_force(cost):
    """Return the minimum-sum assignment of an (N, G) cost with N >= G by enumeration."""
    queries, gts = cost.shape
    best, best_rows = np.inf, None
    for rows in itertools.permutations(range(queries), gts):
        total = sum(cost[r, g] for g, r in enumerate(rows))
        if total < best:
            best, best_rows = total, rows
    return best, best_rows


def test_cost_is_mean_point_distance():
    pred = torch.zeros(1, 1, 2, 3)
    target = torch.tensor([[[[3.0, 4.0, 0.0], [0.0, 0.0, 1.0]]]])  # distances 5 and 1
    assert matching_cost(pred, target).item() == pytest.approx(3.0)


def test_optimal_not_greedy_assignment():
    # Greedy would take the cheapest pair (pred 0 -> GT 1, 0.4) and pay 1.9 for the other.
    pred = constant_paths([[0.6, 0, 0], [1.9, 0, 0]], 4)
    target = constant_paths([[0.0, 0, 0], [1.0, 0, 0]], 4)
    match = hungarian_match(pred, target, torch.ones(1, 2, dtype=torch.bool))
    assert match.query_index[0].tolist() == [0, 1]
    assert match.target_index[0].tolist() == [0, 1]


def test_known_permutation_recovered():
    rng = np.random.default_rng(3)
    centres = rng.normal(size=(6, 3)) * 2.0
    permutation = [4, 0, 5, 2, 1, 3]  # query q predicts GT permutation[q]
    pred = constant_paths(centres[permutation] + rng.normal(size=(6, 3)) * 0.01, 5)
    target = constant_paths(centres, 5)
    match = hungarian_match(pred, target, torch.ones(1, 6, dtype=torch.bool))
    assert match.query_index[0].tolist() == list(range(6))
    assert match.target_index[0].tolist() == permutation


def test_matches_brute_force_on_random_costs():
    rng = np.random.default_rng(7)
    for _ in range(10):
        pred = torch.as_tensor(rng.normal(size=(1, 5, 3, 3)), dtype=torch.float32)
        target = torch.as_tensor(rng.normal(size=(1, 3, 3, 3)), dtype=torch.float32)
        match = hungarian_match(pred, target, torch.ones(1, 3, dtype=torch.bool))
        cost = matching_cost(pred, target)[0].numpy()
        best, _ = brute_force(cost)
        got = cost[match.query_index[0].numpy(), match.target_index[0].numpy()].sum()
        assert got == pytest.approx(best, rel=1e-6)
        assert len(set(match.query_index[0].tolist())) == 3


def test_batched_equals_per_sample():
    rng = np.random.default_rng(11)
    counts = [3, 0, 5, 1]
    gts, steps = max(counts), 7
    pred = torch.as_tensor(rng.normal(size=(4, 6, steps, 3)), dtype=torch.float32)
    target = torch.as_tensor(rng.normal(size=(4, gts, steps, 3)), dtype=torch.float32)
    mask = torch.zeros(4, gts, dtype=torch.bool)
    for b, count in enumerate(counts):
        mask[b, :count] = True
    batched = hungarian_match(pred, target, mask)
    for b, count in enumerate(counts):
        alone = hungarian_match(pred[b:b + 1], target[b:b + 1, :count],
                                torch.ones(1, count, dtype=torch.bool))
        assert torch.equal(batched.query_index[b], alone.query_index[0])
        assert torch.equal(batched.target_index[b], alone.target_index[0])


def test_empty_ground_truth_gives_no_pairs():
    pred = torch.randn(2, 4, 3, 3)
    target = torch.zeros(2, 1, 3, 3)
    match = hungarian_match(pred, target, torch.zeros(2, 1, dtype=torch.bool))
    assert [q.numel() for q in match.query_index] == [0, 0]
    batch_idx, query_idx, target_idx = match.batch_indices()
    assert batch_idx.numel() == query_idx.numel() == target_idx.numel() == 0


def test_padding_rows_are_ignored_even_when_garbage():
    pred = constant_paths([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]], 3)
    target = constant_paths([[1.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]], 3)
    target[0, 2] = float('nan')  # a padded row: must not matter
    mask = torch.tensor([[True, True, False]])
    match = hungarian_match(pred, target, mask)
    assert match.query_index[0].tolist() == [0, 1]
    assert match.target_index[0].tolist() == [1, 0]


def test_non_finite_prediction_is_refused():
    pred = torch.zeros(2, 3, 4, 3)
    pred[1, 2, 0, 1] = float('inf')
    target = torch.ones(2, 1, 4, 3)
    with pytest.raises(MatchingError, match='sample 1'):
        hungarian_match(pred, target, torch.ones(2, 1, dtype=torch.bool))


def test_more_ground_truth_than_queries_counts_unmatched():
    pred = constant_paths([[0.0, 0, 0], [2.0, 0, 0]], 3)
    target = constant_paths([[0.1, 0, 0], [9.0, 0, 0], [2.1, 0, 0]], 3)
    match = hungarian_match(pred, target, torch.ones(1, 3, dtype=torch.bool))
    assert match.unmatched_gt == 1
    assert match.target_index[0].tolist() == [0, 2]


def test_resample_is_by_arc_length_not_index():
    # Waypoints at x = 0, 0.1, 1: the arc-length midpoint is x = 0.5 (index-linear: 0.1).
    path = torch.tensor([[0.0, 0, 0, 0, 0, -1], [0.1, 0, 0, 0, 0, -1], [1.0, 0, 0, 1, 0, 0]])
    out = resample_path(path, torch.tensor([-1.0, 0.0, 1.0]))
    assert out[:, 0].tolist() == pytest.approx([0.0, 0.5, 1.0])
    assert torch.allclose(out[0], path[0]) and torch.allclose(out[2], path[2])
    # Halfway between (0, 0, -1) and (1, 0, 0) at weight 4/9, renormalised to unit length.
    direction = torch.tensor([4 / 9, 0.0, -5 / 9])
    assert torch.allclose(out[1, 3:], direction / direction.norm(), atol=1e-6)
    assert torch.allclose(out[:, 3:].norm(dim=-1), torch.ones(3))


def test_resample_degenerate_and_bad_paths():
    single = torch.tensor([[1.0, 2, 3, 0, 0, 1]])
    out = resample_path(single, torch.linspace(-1, 1, 4))
    assert torch.allclose(out, single.expand(4, 6))
    with pytest.raises(ValueError, match='K, 6'):
        resample_path(torch.zeros(3, 5), torch.zeros(2))


def test_build_targets_pads_and_masks():
    s = torch.linspace(-1, 1, 5)
    paths = [[torch.tensor([[0.0, 0, 0, 0, 0, 1], [2.0, 0, 0, 0, 0, 1]])], []]
    targets = build_targets(paths, s)
    assert targets.paths.shape == (2, 1, 5, 6)
    assert targets.mask.tolist() == [[True], [False]]
    assert targets.paths[0, 0, :, 0].tolist() == pytest.approx([0, 0.5, 1, 1.5, 2])
    assert path_length(paths[0][0]) == pytest.approx(2.0)


def test_torch_resample_agrees_with_data_sampling():
    from foldpath_ros.data.sampling import resample_path as numpy_resample

    rng = np.random.default_rng(2)
    positions = np.cumsum(rng.uniform(0.0, 0.2, size=(9, 3)), axis=0)
    directions = rng.normal(size=(9, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    path = np.concatenate([positions, directions], axis=1)
    s = np.sort(rng.uniform(-1, 1, size=17))
    ours = resample_path(torch.as_tensor(path), torch.as_tensor(s)).numpy()
    assert np.allclose(ours, numpy_resample(path, s), atol=1e-9)
