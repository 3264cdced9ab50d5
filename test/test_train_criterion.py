"""Tests of the FoldPath loss terms."""
import math

from foldpath_ros.metrics.ap_dtw import DELTA
from foldpath_ros.train.criterion import (focal_loss, LossWeights, polyline_distance,
                                          SetCriterion, shape_quality)
from foldpath_ros.train.matcher import hungarian_match
from foldpath_ros.train.targets import PathTargets
import pytest
import torch


def test_focal_loss_hand_values():
    p = torch.tensor([0.8, 0.3])
    t = torch.tensor([1.0, 0.0])
    expected = [0.2 ** 2 * -math.log(0.8), 0.3 ** 2 * -math.log(0.7)]
    assert focal_loss(p, t).tolist() == pytest.approx(expected, rel=1e-5)
    weighted = focal_loss(p, t, alpha=0.25).tolist()
    assert weighted == pytest.approx([0.25 * expected[0], 0.75 * expected[1]], rel=1e-5)
    # Quality target 0.6 at p = 0.8: |0.6-0.8|^2 * BCE(0.6, 0.8).
    bce = -(0.6 * math.log(0.8) + 0.4 * math.log(0.2))
    assert focal_loss(torch.tensor([0.8]), torch.tensor([0.6])).item() == \
        pytest.approx(0.04 * bce, rel=1e-5)


def make_case():
    """Two samples, N=3 queries, T=4: sample 0 has 2 GT paths, sample 1 one."""
    torch.manual_seed(0)
    poses = torch.randn(2, 3, 4, 6)
    poses[..., 3:] = torch.nn.functional.normalize(poses[..., 3:], dim=-1)
    gt = torch.randn(2, 2, 4, 6)
    gt[..., 3:] = torch.nn.functional.normalize(gt[..., 3:], dim=-1)
    mask = torch.tensor([[True, True], [True, False]])
    targets = PathTargets(paths=gt, mask=mask, counts=[2, 1])
    confidences = torch.tensor([[0.9, 0.2, 0.6], [0.1, 0.7, 0.4]])
    return poses, confidences, targets


def test_terms_against_hand_computation():
    poses, confidences, targets = make_case()
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    terms = SetCriterion()(poses, confidences, targets, match)
    pairs = list(zip(*[t.tolist() for t in match.batch_indices()]))
    assert len(pairs) == 3 and terms.num_matched == 3
    position = orientation = 0.0
    for b, q, g in pairs:
        for t in range(4):
            position += float((poses[b, q, t, :3] - targets.paths[b, g, t, :3]).norm()) / 4
            orientation += (1 - float(poses[b, q, t, 3:] @ targets.paths[b, g, t, 3:])) / 4
    positives = {(b, q) for b, q, _ in pairs}
    conf = 0.0
    for b in range(2):
        for q in range(3):
            p = float(confidences[b, q])
            conf += (1 - p) ** 2 * -math.log(p) if (b, q) in positives \
                else p ** 2 * -math.log(1 - p)
    assert terms.position.item() == pytest.approx(position / 3, rel=1e-5)
    assert terms.orientation.item() == pytest.approx(orientation / 3, rel=1e-5)
    assert terms.confidence.item() == pytest.approx(conf / 3, rel=1e-5)
    assert terms.total.item() == pytest.approx((position + orientation + conf) / 3, rel=1e-5)
    weighted = SetCriterion(LossWeights(points=2.0, confidence=0.5))(
        poses, confidences, targets, match)
    assert weighted.total.item() == pytest.approx(
        (2 * (position + orientation) + 0.5 * conf) / 3, rel=1e-5)


def test_gradients_reach_only_matched_path_outputs():
    poses, confidences, targets = make_case()
    poses.requires_grad_(True)
    confidences.requires_grad_(True)
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    SetCriterion()(poses, confidences, targets, match).total.backward()
    matched = torch.zeros(2, 3, dtype=torch.bool)
    b, q, _ = match.batch_indices()
    matched[b, q] = True
    per_query = poses.grad.abs().sum(dim=(-1, -2))  # (B, N)
    assert (per_query[matched] > 0).all()
    assert (per_query[~matched] == 0).all()
    assert (confidences.grad != 0).all()  # every query gets a confidence target


@pytest.mark.parametrize('target', ['quality', 'shape', 'blend'])
def test_quality_targets_binary_limits_and_detached(target):
    poses, confidences, targets = make_case()
    exact = poses.clone()
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    b, q, g = match.batch_indices()
    exact[b, q] = targets.paths[b, g]  # perfect predictions: quality 1 everywhere
    binary = SetCriterion()(exact, confidences, targets, match)
    quality = SetCriterion(confidence_target=target)(exact, confidences, targets, match)
    assert quality.confidence.item() == pytest.approx(binary.confidence.item(), rel=1e-6)
    # Far-off predictions: quality 0, so matched queries are pushed down like negatives.
    far = poses.clone()
    far[..., :3] += 10.0
    match = hungarian_match(far[..., :3], targets.paths[..., :3], targets.mask)
    terms = SetCriterion(confidence_target=target)(far, confidences, targets, match)
    all_negative = sum(float(p) ** 2 * -math.log(1 - float(p)) for p in confidences.flatten())
    assert terms.confidence.item() == pytest.approx(all_negative / 3, rel=1e-5)


def _raster(s, passes=12, width=1.5, gap=0.12):
    """Return a boustrophedon raster (positions, spray direction +y) at ``s`` in [-1, 1]."""
    x = (s + 1.0) / 2.0 * passes * width
    row = torch.clamp(x // width, max=passes - 1)
    along = x - row * width
    position = torch.stack([torch.where(row % 2 == 0, along, width - along),
                            torch.zeros_like(x), row * gap], dim=-1)
    return torch.cat([position, torch.tensor([0.0, 1.0, 0.0]).expand_as(position)], dim=-1)


def test_shape_quality_ignores_phase_along_a_long_raster():
    s = torch.linspace(-1.0, 1.0, 64)
    gt = _raster(s)[None]  # 18 m of raster at 64 samples
    ahead = _raster((s + 0.004).clamp(-1.0, 1.0))[None]  # the same raster, 3.6 cm ahead
    assert shape_quality(gt, gt).item() == pytest.approx(1.0)
    # at equal s the two are more than the 2.5 cm tolerance apart almost everywhere ...
    pointwise = (torch.linalg.vector_norm(ahead[..., :3] - gt[..., :3], dim=-1) < DELTA)
    assert pointwise.float().mean().item() < 0.05
    # ... yet they trace one shape (only the U-turns' chords differ)
    assert shape_quality(ahead, gt).item() > 0.8
    offset = gt.clone()
    offset[..., 2] += 0.05  # 5 cm off the surface everywhere: only crossings are near
    assert shape_quality(offset, gt).item() < 0.1
    turned = gt.clone()
    turned[..., 3:] = torch.tensor([0.0, 0.9, 0.45])  # 27 degrees off the spray direction
    assert shape_quality(turned, gt).item() == 0.0
    half = _raster(torch.linspace(-1.0, 0.0, 64))[None]  # precision 1, recall ~1/2
    assert 0.55 < shape_quality(half, gt).item() < 0.75
    assert shape_quality(half, gt).item() == pytest.approx(shape_quality(gt, half).item(),
                                                           abs=0.05)


def test_shape_quality_chunks_give_the_same_scores(monkeypatch):
    from foldpath_ros.train import criterion
    torch.manual_seed(0)
    gt = _raster(torch.linspace(-1.0, 1.0, 32))[None].repeat(5, 1, 1)
    pred = gt + torch.cat([0.02 * torch.randn(5, 32, 3), torch.zeros(5, 32, 3)], dim=-1)
    whole = shape_quality(pred, gt)
    monkeypatch.setattr(criterion, 'SHAPE_CHUNK_ELEMENTS', 32 * 32 * 2)  # two paths a chunk
    assert torch.equal(shape_quality(pred, gt), whole)
    assert 0.0 < whole.min() and whole.max() < 1.0


def test_shape_quality_other_sample_counts_repeats_and_empty_batches():
    # the GT at 64 samples, the prediction at 200 along the same raster: the same shape (0.91:
    # only where the coarse polyline cuts a U-turn's corner do they part)
    gt = _raster(torch.linspace(-1.0, 1.0, 64))[None]
    dense = _raster(torch.linspace(-1.0, 1.0, 200))[None]
    assert shape_quality(dense, gt).item() > 0.85
    assert shape_quality(gt, dense).item() > 0.85
    # a GT that dwells (repeated samples: zero-length segments) scores as without the repeats
    dwelling = torch.cat([gt[:, :1].repeat(1, 5, 1), gt], dim=1)
    assert shape_quality(gt, dwelling).item() == pytest.approx(1.0)
    assert shape_quality(torch.zeros(0, 8, 6), torch.zeros(0, 8, 6)).shape == (0,)
    with pytest.raises(ValueError, match='at least 2 samples'):
        shape_quality(gt[:, :1], gt)


def test_blend_target_is_the_mean_of_quality_and_shape():
    # one sample, one GT raster, one query that traces it 3.6 cm ahead
    s = torch.linspace(-1.0, 1.0, 64)
    gt = _raster(s)
    ahead = _raster((s + 0.004).clamp(-1.0, 1.0))
    targets = PathTargets(paths=gt[None, None], mask=torch.ones(1, 1, dtype=bool), counts=[1])
    poses = ahead[None, None]
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    confidence = torch.tensor([[0.6]])
    pointwise = (torch.linalg.vector_norm(ahead[:, :3] - gt[:, :3], dim=-1) < DELTA).float()
    expected = 0.5 * (pointwise.mean() + shape_quality(ahead[None], gt[None])[0])
    terms = SetCriterion(confidence_target='blend')(poses, confidence, targets, match)
    assert terms.confidence.item() == pytest.approx(
        focal_loss(confidence, expected.reshape(1, 1)).item(), rel=1e-6)
    for name in ('quality', 'shape'):  # and differs from either alone here
        other = SetCriterion(confidence_target=name)(poses, confidence, targets, match)
        assert abs(other.confidence.item() - terms.confidence.item()) > 1e-3


def test_polyline_distance_hand_values_and_gradient():
    line = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]])  # an L
    points = torch.tensor([[[0.5, 0.2, 0.0], [2.0, 0.5, 0.0], [-1.0, 0.0, 0.0],
                            [0.9, 0.5, 0.3]]], requires_grad=True)
    # to the first leg, to the second leg's side, past the start, off the plane near the corner
    expected = [0.2, 1.0, 1.0, math.hypot(0.1, 0.3)]
    distance = polyline_distance(points, line)
    assert distance[0].tolist() == pytest.approx(expected, rel=1e-6)
    distance.sum().backward()
    # the gradient of a distance is the unit vector from the closest point to the sample
    assert points.grad[0, 0].tolist() == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)
    assert points.grad[0, 1].tolist() == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    on_line = torch.tensor([[[0.5, 0.0, 0.0]]], requires_grad=True)
    polyline_distance(on_line, line).sum().backward()  # exactly on it: finite, no NaN
    assert torch.isfinite(on_line.grad).all()
    with pytest.raises(ValueError, match='at least 2 samples'):
        polyline_distance(points, line[:, :1])


def _shape_case(pred, gt):
    targets = PathTargets(paths=gt[None, None], mask=torch.ones(1, 1, dtype=bool), counts=[1])
    poses = pred[None, None]
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    return poses, torch.tensor([[0.6]]), targets, match


def test_shape_term_charges_the_shape_not_the_phase():
    s = torch.linspace(-1.0, 1.0, 64)
    gt = _raster(s)
    ahead = _raster((s + 0.004).clamp(-1.0, 1.0))  # the same raster, 3.6 cm ahead
    lifted = gt.clone()
    lifted[:, 1] += 0.036  # 3.6 cm off it everywhere, along the spray direction
    shaped = SetCriterion(LossWeights(shape=2.0))
    plain = SetCriterion()
    ahead_terms = shaped(*_shape_case(ahead, gt))
    lifted_terms = shaped(*_shape_case(lifted, gt))
    # the point terms see 3.6 cm in both; the shape term only where a U-turn's chord differs
    assert ahead_terms.position.item() == pytest.approx(0.036, rel=0.05)
    assert ahead_terms.shape.item() < 0.2 * lifted_terms.shape.item()
    assert lifted_terms.shape.item() == pytest.approx(0.036, rel=1e-4)
    # total = the paper's terms + weight * shape; weight 0 computes no shape term at all
    base = plain(*_shape_case(lifted, gt))
    assert base.shape is None and 'shape' not in base.as_floats()
    assert lifted_terms.total.item() == pytest.approx(base.total.item()
                                                      + 2.0 * lifted_terms.shape.item(), rel=1e-6)
    assert lifted_terms.as_floats()['shape'] == pytest.approx(lifted_terms.shape.item())


def test_shape_term_gradient_reaches_the_prediction():
    s = torch.linspace(-1.0, 1.0, 16)
    gt = _raster(s, passes=3)
    pred = (gt + torch.cat([torch.full((16, 3), 0.01), torch.zeros(16, 3)], dim=-1))
    pred.requires_grad_(True)
    terms = SetCriterion(LossWeights(points=0.0, confidence=0.0, shape=1.0))(
        *_shape_case(pred, gt))
    terms.total.backward()
    assert terms.shape.item() > 0.0
    # descending the shape term alone moves the prediction towards its GT's curve
    moved = (pred - 0.01 * pred.grad).detach()
    again = SetCriterion(LossWeights(points=0.0, confidence=0.0, shape=1.0))(
        *_shape_case(moved, gt))
    assert again.shape.item() < terms.shape.item()


def test_empty_batch_gives_confidence_only():
    poses = torch.randn(1, 2, 3, 6, requires_grad=True)
    targets = PathTargets(paths=torch.zeros(1, 1, 3, 6), mask=torch.zeros(1, 1, dtype=bool),
                          counts=[0])
    match = hungarian_match(poses[..., :3], targets.paths[..., :3], targets.mask)
    terms = SetCriterion()(poses, torch.tensor([[0.5, 0.1]]), targets, match)
    assert terms.position.item() == 0.0 and terms.num_matched == 0
    assert terms.confidence.item() == pytest.approx(
        0.25 * -math.log(0.5) + 0.01 * -math.log(0.9), rel=1e-5)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match='confidence_target'):
        SetCriterion(confidence_target='iou')
    with pytest.raises(ValueError, match='alpha'):
        SetCriterion(alpha=1.5)
    with pytest.raises(ValueError, match='points'):
        LossWeights(points=-1.0)
    with pytest.raises(ValueError, match='shape'):
        LossWeights(shape=float('nan'))


def test_focal_from_logits_equals_probabilities():
    logits = torch.tensor([-3.0, 0.2, 2.5])
    targets = torch.tensor([1.0, 0.0, 0.7])
    assert torch.allclose(focal_loss(logits, targets, from_logits=True),
                          focal_loss(logits.sigmoid(), targets), rtol=1e-5)
    # Stable where the probability form saturates: a confident, wrong logit stays finite.
    assert torch.isfinite(focal_loss(torch.tensor([-80.0]), torch.tensor([1.0]),
                                     from_logits=True)).all()
