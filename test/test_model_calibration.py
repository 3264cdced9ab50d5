"""Confidence calibration: the Platt fit, folding it into the head, AP's matching, the command."""
import json
from pathlib import Path

from checkpoints import write_tiny_checkpoint
from foldpath_ros.metrics.ap_dtw import average_precision, greedy_true_positives, TAUS_EASY
from foldpath_ros.model.calibration import count_shift, fit_calibration, fit_platt
from foldpath_ros.model.calibration import fold_into_head, logit
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


def test_platt_fit_recovers_a_known_scale_and_shift():
    """Labels drawn from sigmoid(2 z - 1) give back a ~ 2, b ~ -1."""
    rng = np.random.default_rng(0)
    z = rng.normal(scale=2.0, size=20000)
    labels = rng.uniform(size=z.size) < 1.0 / (1.0 + np.exp(-(2.0 * z - 1.0)))
    a, b = fit_platt(z, labels)
    assert a == pytest.approx(2.0, abs=0.1) and b == pytest.approx(-1.0, abs=0.1)


def test_platt_fit_refuses_what_it_cannot_calibrate():
    """One class only, non-finite logits, mismatched lengths, a falling relation: errors."""
    z = np.linspace(-3, 3, 50)
    with pytest.raises(ValueError, match='both classes'):
        fit_platt(z, np.zeros(50))
    with pytest.raises(ValueError, match='finite'):
        fit_platt(np.where(z > 0, np.inf, z), z > 0)
    with pytest.raises(ValueError, match='equal-length'):
        fit_platt(z, z[:10] > 0)
    with pytest.raises(ValueError, match='positive slope'):
        fit_platt(z, z < 0.3)  # higher confidence, fewer true strokes


def test_folding_maps_every_logit_and_keeps_the_paths(tmp_path):
    """The folded head's logits are a z + b of the original's; the poses are untouched."""
    import torch

    from foldpath_ros.model.checkpoint import load_checkpoint

    path = write_tiny_checkpoint(tmp_path)
    original, folded = load_checkpoint(path).model, load_checkpoint(path).model
    fold_into_head(folded, 1.7, -0.4)
    points = torch.rand(2, 256, 3) * 2 - 1
    s = torch.linspace(-1, 1, 16)
    with torch.no_grad():
        poses, confidences = original(points, s)
        poses_folded, confidences_folded = folded(points, s)
    torch.testing.assert_close(poses_folded, poses)
    expected = torch.sigmoid(1.7 * torch.logit(confidences.double()) - 0.4)
    torch.testing.assert_close(confidences_folded.double(), expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(logit([0.5, 0.880797]), [0.0, 2.0], atol=1e-5)
    with pytest.raises(ValueError, match='positive slope'):
        fold_into_head(folded, 0.0, 1.0)


def test_count_shift_keeps_the_expert_count_and_the_ranking():
    """Auto tau: the shift makes exactly the expert's paths reach 0.5; a fixed tau: no shift."""
    rng = np.random.default_rng(3)
    fscores, confidences = [], []
    for _ in range(40):  # parts of 3 expert strokes, 8 predictions: 2 good, the rest poor
        matrix = np.zeros((8, 3))
        matrix[0, 0], matrix[1, 1], matrix[2, 2] = 0.9, 0.8, rng.uniform(0.3, 0.6)
        fscores.append(matrix)
        # the third stroke's prediction ranks low, among the poor ones
        poor = rng.uniform(0.02, 0.3, 5)
        confidences.append(np.r_[0.6, 0.55, rng.uniform(0.05, 0.2), poor])
    fit = fit_calibration(fscores, confidences)
    scores = fit['scale'] * logit(np.concatenate(confidences)) + fit['shift']
    assert fit['expert_paths_per_part'] == 3.0
    assert fit['paths_per_part_at_0.5_after'] == (scores >= 0).sum() / 40 == 3.0
    assert fit['paths_per_part_at_0.5_platt'] < 3.0 and fit['count_shift'] > 0
    fixed = fit_calibration(fscores, confidences, tau=fit['tau'])
    assert fixed['count_shift'] == 0.0
    assert fixed['scale'] == fit['scale']
    assert fixed['shift'] == pytest.approx(fit['shift'] - fit['count_shift'])
    assert count_shift([3.0, 1.0, -1.0], 2) == pytest.approx(0.0)
    assert count_shift([3.0, 1.0, -1.0], 3) == pytest.approx(1.0)
    with pytest.raises(ValueError, match='keep must be in'):
        count_shift([1.0], 2)


def test_count_shift_counts_the_paths_the_planner_publishes():
    """
    Flagged duplicates do not count towards the expert's number: the cut moves down past them.

    Parts of 3 strokes, each predicted by a strong query and again by a slightly weaker
    duplicate of it, then poor ones: without the flags 0.5 keeps the three best (two strokes
    and a duplicate), with them it keeps three strokes and their duplicates above them.
    """
    rng = np.random.default_rng(5)
    fscores, confidences, duplicates = [], [], []
    for _ in range(30):
        matrix = np.zeros((8, 3))
        matrix[[0, 1, 2, 3, 4], [0, 0, 1, 1, 2]] = [0.9, 0.88, 0.85, 0.84, 0.7]
        fscores.append(matrix)
        confidences.append(np.r_[0.9, 0.85, 0.8, 0.75, 0.4, rng.uniform(0.05, 0.3, 3)])
        duplicates.append(np.array([0, 1, 0, 1, 0, 0, 0, 0], dtype=bool))
    plain = fit_calibration(fscores, confidences)
    fit = fit_calibration(fscores, confidences, duplicates=duplicates)
    assert plain['paths_per_part_at_0.5_after'] == 3.0 and not plain['counts_without_duplicates']
    assert fit['counts_without_duplicates'] and fit['duplicates_per_part'] == 2.0
    assert fit['paths_per_part_at_0.5_after'] == 3.0  # published: not a duplicate, >= 0.5
    assert fit['paths_per_part_at_0.5_with_duplicates'] == 5.0
    scores = fit['scale'] * logit(np.concatenate(confidences)) + fit['shift']
    above = (scores >= 0).reshape(30, 8)
    assert above[:, :5].all() and not above[:, 5:].any()
    with pytest.raises(ValueError, match='duplicates flag'):
        fit_calibration(fscores, confidences, duplicates=duplicates[:-1])


def test_greedy_matching_counts_a_duplicate_as_false():
    """Two predictions of one stroke: the more confident matches, the other does not."""
    matrix = np.array([[0.9, 0.1], [0.8, 0.0], [0.2, 0.6], [0.1, 0.3]])  # (4 preds, 2 GT)
    flags = greedy_true_positives(matrix, [0.7, 0.9, 0.5, 0.95], tau=0.5)
    np.testing.assert_array_equal(flags, [False, True, True, False])
    assert not greedy_true_positives(np.zeros((3, 0)), [0.1, 0.2, 0.3], 0.5).any()
    # AP's own matching is the same: one sample, recall 2/2 reached at the third prediction.
    assert average_precision([matrix], [[0.7, 0.9, 0.5, 0.95]], 0.5) == pytest.approx(
        average_precision([matrix[[1, 2, 0, 3]]], [[0.9, 0.5, 0.7, 0.95]], 0.5))


@pytest.mark.slow
def test_calibrate_command_keeps_ranking_and_records_its_fit(tmp_path, capsys):
    """``foldpath calibrate`` on the shipped cuboids model: same paths, monotone confidences."""
    import torch

    from foldpath_ros.cli import main
    from foldpath_ros.data import generate
    from foldpath_ros.model.checkpoint import load_checkpoint

    data = tmp_path / 'data'
    generate.generate_dataset(data, ['cuboids'], 6, seed=7, test_fraction=0.34,
                              progress=False)
    shipped = REPO / 'models' / 'foldpath_small_cuboids.safetensors'
    out = tmp_path / 'calibrated'
    assert main(['calibrate', '--checkpoint', str(shipped), '--data', str(data),
                 '--max-samples', '4', '--out', str(out)]) == 0
    record = json.loads(out.with_suffix('.json').read_text())['metadata']
    fit = record['confidence_calibration']
    assert fit['parts'] == 4 and fit['scale'] > 0 and fit['categories'] == ['cuboids']
    assert fit['tau_option'] == 'auto' and fit['tau'] in TAUS_EASY
    assert fit['paths_per_part_at_0.5_after'] == pytest.approx(
        round(fit['expert_paths_per_part'] * 4) / 4)  # the count shift's exact expert count
    assert fit['counts_without_duplicates']  # of the paths the planner publishes
    assert fit['paths_per_part_at_0.5_with_duplicates'] >= fit['paths_per_part_at_0.5_after']
    counts = fit['paths_per_part_at_0.5_by_tau']  # the chosen one is the expert's count's nearest
    assert abs(counts[f"{fit['tau']:g}"] - fit['expert_paths_per_part']) == min(
        abs(count - fit['expert_paths_per_part']) for count in counts.values())
    assert fit['expert_paths_per_part'] == pytest.approx(5.0, abs=1.0)
    assert fit['waypoint_spacing'] == 0.02  # fitted on paths sampled as the planner samples them
    assert record['train_config'] == load_checkpoint(shipped).metadata['train_config']
    before, after = load_checkpoint(shipped).model, load_checkpoint(out).model
    points = torch.rand(1, before.config.num_points, 3) * 2 - 1
    s = torch.linspace(-1, 1, 32)
    with torch.no_grad():
        poses, confidences = before(points, s)
        poses_after, confidences_after = after(points, s)
    torch.testing.assert_close(poses_after, poses)
    # Monotone: ranked by the old confidences, the new ones never decrease (a steep Platt
    # slope can saturate float32 to ties, so the new argsort may order ties either way).
    ranked = confidences_after[0][confidences[0].argsort()]
    assert torch.all(ranked[1:] >= ranked[:-1])
    assert len(torch.unique(confidences_after[0])) > 1  # not all saturated
    # A model set and nonsense arguments are clear errors.
    assert main(['calibrate', '--checkpoint', str(REPO / 'models' / 'foldpath_small.set.json'),
                 '--data', str(data), '--out', str(tmp_path / 'x')]) == 1
    for bad, message in ((['--tau', '0'], 'tau'), (['--tau', 'strict'], 'tau'),
                         (['--waypoint-spacing', '-0.01'], 'waypoint_spacing')):
        assert main(['calibrate', '--checkpoint', str(shipped), '--data', str(data),
                     '--out', str(tmp_path / 'x')] + bad) == 1
        assert message in capsys.readouterr().err
