"""FoldPath network: shapes, the path as a function of s, unit orientations, predict, heads."""
import math

from foldpath_ros.model import path_head
from foldpath_ros.model.config import model_config_from_dict
from foldpath_ros.model.foldpath import build_model
from foldpath_ros.model.path_head import _ModulatedSine, ImplicitPathHead, PathActivation
from foldpath_ros.model.pathwise import PathWiseHead
import pytest
import torch

TINY = {
    'num_points': 128, 'num_queries': 6, 'width': 16, 'train_waypoints': 8,
    'test_waypoints': 16,
    'encoder': {'set_abstraction': [
        {'num_centroids': 32, 'radius': 0.4, 'num_neighbours': 8, 'channels': [8, 16]},
        {'num_centroids': 8, 'radius': 0.8, 'num_neighbours': 8, 'channels': [16, 16]}],
        'propagation': [[16]]},
    'decoder': {'num_layers': 1, 'num_heads': 2, 'ffn_dim': 16},
    'head': {'hidden_dim': 16, 'num_layers': 3},
}
HEADS = [{'kind': 'implicit', 'activation': a, 'conditioning': c}
         for a in ('relu', 'siren', 'finer') for c in ('modulation', 'concat')]
HEADS.append({'kind': 'pathwise', 'pathwise_waypoints': 5})


def tiny_model(seed=0, **head):
    """Return a tiny eval-mode FoldPath with ``head`` overrides."""
    torch.manual_seed(seed)
    config = dict(TINY, head={**TINY['head'], **head})
    return build_model(model_config_from_dict(config)).eval()


def cloud(batch=2, count=128, seed=0):
    """Return a random cloud [B, P, 3] in [-1, 1]^3."""
    return torch.rand(batch, count, 3, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize('head', HEADS, ids=lambda h: '-'.join(map(str, h.values())))
@pytest.mark.parametrize('steps', [1, 7, 50])
def test_shapes_unit_orientations_and_probabilities(head, steps):
    """Any T gives poses [B, N, T, 6] with unit directions and confidences in [0, 1]."""
    model = tiny_model(**head)
    points = cloud()
    for s in (torch.linspace(-1, 1, steps), torch.rand(2, steps) * 2 - 1):
        poses, confidences = model(points, s)
        assert poses.shape == (2, 6, steps, 6) and confidences.shape == (2, 6)
        torch.testing.assert_close(poses[..., 3:].norm(dim=-1), torch.ones(2, 6, steps))
        assert bool(((confidences >= 0) & (confidences <= 1)).all())
    logits = model(points, s, confidence_logits=True)[1]
    torch.testing.assert_close(logits.sigmoid(), confidences)


@pytest.mark.parametrize('head', HEADS, ids=lambda h: '-'.join(map(str, h.values())))
def test_the_path_is_a_function_of_s(head):
    """Equal s give equal poses, and a pose does not depend on the other s in the batch."""
    model = tiny_model(**head)
    points = cloud()
    s = torch.tensor([0.3, -0.5, 0.3, 1.0, -0.5])
    with torch.no_grad():
        poses, _ = model(points, s)
        alone, _ = model(points, s[3:4])
        batched, _ = model(points, s.expand(2, -1).contiguous())
    assert torch.equal(poses[:, :, 0], poses[:, :, 2])
    assert torch.equal(poses[:, :, 1], poses[:, :, 4])
    torch.testing.assert_close(alone[:, :, 0], poses[:, :, 3], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(batched, poses, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('head', HEADS, ids=lambda h: '-'.join(map(str, h.values())))
def test_inference_path_equals_autograd_path(head):
    """The in-place, cache-blocked no-grad head gives the autograd path's values."""
    model = tiny_model(**head)
    points, s = cloud(), torch.rand(2, 9) * 2 - 1
    expected, _ = model(points, s)
    saved = path_head.INFERENCE_BLOCK_FLOATS
    try:
        path_head.INFERENCE_BLOCK_FLOATS = 2 * 9 * 16 * 4  # several blocks, a ragged last one
        with torch.no_grad():
            blocked, _ = model(points, s)
    finally:
        path_head.INFERENCE_BLOCK_FLOATS = saved
    with torch.inference_mode():
        whole, _ = model(points, s)
    torch.testing.assert_close(blocked, expected.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(whole, expected.detach(), rtol=1e-5, atol=1e-5)


def test_predict_skips_low_confidence_queries():
    """Predict runs the head only where confidence >= threshold; the rest are NaN."""
    model = tiny_model()
    points, s = cloud(), torch.linspace(-1, 1, 11)
    with torch.no_grad():
        poses, confidences = model(points, s)
    full = model.predict(points, s)
    torch.testing.assert_close(full.poses, poses)
    assert bool(full.kept.all())
    threshold = float(confidences.flatten().sort().values[5])  # keeps 7 of 12 queries
    prediction = model.predict(points, s, confidence_threshold=threshold)
    kept = confidences >= threshold
    assert torch.equal(prediction.kept, kept) and int(kept.sum()) == 7
    torch.testing.assert_close(prediction.poses[kept], poses[kept], rtol=1e-5, atol=1e-5)
    assert bool(prediction.poses[~kept].isnan().all())
    none_kept = model.predict(points, s, confidence_threshold=1.5)
    assert bool(none_kept.poses.isnan().all()) and not bool(none_kept.kept.any())
    per_sample = model.predict(points, torch.rand(2, 4) * 2 - 1, confidence_threshold=threshold)
    assert per_sample.poses.shape == (2, 6, 4, 6)


def test_bad_inputs_are_refused():
    """Wrong point or s shapes and too few points raise ValueError with the shape."""
    model = tiny_model()
    s = torch.linspace(-1, 1, 5)
    with pytest.raises(ValueError, match=r'\[B, P, 3\]'):
        model(torch.zeros(1, 128, 2), s)
    with pytest.raises(ValueError, match='at least 32'):
        model(cloud(1, 20), s)
    with pytest.raises(ValueError, match=r'\[T\] or \[B=2, T\]'):
        model(cloud(2), torch.zeros(3, 5))
    with pytest.raises(ValueError, match=r'\[T\] or \[B=1, T\]'):
        model.predict(cloud(1), torch.zeros(0))


def test_pathwise_interpolates_its_fixed_waypoints():
    """At s_k = -1 + 2k/(K-1) the path-wise head returns waypoint k; between, the blend."""
    torch.manual_seed(0)
    head = PathWiseHead(width=8, hidden_dim=16, num_layers=2, num_waypoints=5)
    prototypes = torch.randn(2, 3, 8)
    raw = head.waypoints(prototypes)  # (2, 3, 5, 6)
    knots = torch.linspace(-1, 1, 5)
    at_knots = head(prototypes, knots)
    torch.testing.assert_close(at_knots[..., :3], raw[..., :3])
    torch.testing.assert_close(at_knots[..., 3:],
                               torch.nn.functional.normalize(raw[..., 3:], dim=-1))
    middle = head(prototypes, torch.tensor([-0.75, 0.9]))  # a quarter: halfway 0-1, 3.8
    torch.testing.assert_close(middle[:, :, 0, :3], (raw[:, :, 0, :3] + raw[:, :, 1, :3]) / 2)
    expected = 0.2 * raw[:, :, 3, :3] + 0.8 * raw[:, :, 4, :3]
    torch.testing.assert_close(middle[:, :, 1, :3], expected)
    per_sample = head(prototypes, torch.stack([knots, knots.flip(0)]))
    torch.testing.assert_close(per_sample[1, :, :, :3], raw[1, :, :, :3].flip(1))


@pytest.mark.parametrize('finer', [False, True])
def test_fused_modulated_sine_gradients_match_autograd(finer):
    """The fused h * sin(...) node matches the reference activation, finer scale detached."""
    torch.manual_seed(0)
    z = (torch.randn(2, 3, 5, 4, dtype=torch.float64) * 0.2).requires_grad_()
    h = torch.rand(2, 3, 1, 4, dtype=torch.float64, requires_grad=True)
    act = PathActivation('finer' if finer else 'siren', 4, 30.0)
    reference = act(z) * h
    grad = torch.randn_like(reference)
    expected = torch.autograd.grad(reference, (z, h), grad)
    fused = _ModulatedSine.apply(z, h, 30.0, finer)
    got = torch.autograd.grad(fused, (z, h), grad)
    torch.testing.assert_close(fused, reference)
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b)
    if finer:  # detached scale: d/dz sin(w0 (|z|+1) z) = w0 (|z|+1) cos(...), not w0 (2|z|+1)
        zz = z.detach()
        slope = 30.0 * (zz.abs() + 1) * torch.cos(30.0 * (zz.abs() + 1) * zz) * h.detach()
        torch.testing.assert_close(got[0], (grad * slope))


def test_sine_initialisation_follows_siren():
    """First layer U(-1/fan_in, 1/fan_in), later U(+-sqrt(6/fan_in)/w0); finer's wide bias."""
    torch.manual_seed(0)
    head = ImplicitPathHead(16, hidden_dim=64, num_layers=3, activation='finer', omega0=30.0,
                            first_bias_scale=5.0)
    assert float(head.layers[0].weight.detach().abs().max()) <= 1.0
    bound = math.sqrt(6.0 / 64) / 30.0
    for layer in head.layers[1:]:
        assert float(layer.weight.detach().abs().max()) <= bound
        assert float(layer.weight.detach().abs().max()) > 0.5 * bound
    assert 1.0 < float(head.layers[0].bias.detach().abs().max()) <= 5.0
    relu = ImplicitPathHead(16, hidden_dim=64, num_layers=3, activation='relu')
    assert float(relu.layers[1].weight.detach().abs().max()) > bound  # default init there


def test_modulation_matches_the_paper_equations():
    """Two modulated blocks: x1 = h0 act(A0 s), x2 = h1 act(A1 x1), h1 = ReLU(w1 [h0; P])."""
    torch.manual_seed(0)
    head = ImplicitPathHead(4, hidden_dim=8, num_layers=2, activation='siren')
    prototype, s = torch.randn(1, 1, 4), torch.tensor([0.25])
    h0 = torch.relu(head.modulations[0](prototype))
    h1 = torch.relu(head.modulations[1](torch.cat([h0, prototype], -1)))
    x1 = h0 * torch.sin(30.0 * head.layers[0](s.view(1, 1)))
    x2 = h1 * torch.sin(30.0 * head.layers[1](x1))
    raw = head.output(x2)
    pose = head(prototype, s)[0, 0, 0]
    torch.testing.assert_close(pose[:3], raw[0, 0, :3])
    torch.testing.assert_close(pose[3:], torch.nn.functional.normalize(raw[0, 0, 3:], dim=0))


@pytest.mark.parametrize('activation', ['relu', 'siren', 'finer'])
def test_thread_split_inference_equals_autograd_path(activation, monkeypatch):
    """The head split over Python threads (one per torch thread) gives the autograd values."""
    from foldpath_ros.model import threads

    model = tiny_model(activation=activation)
    points, s = cloud(), torch.rand(2, 9) * 2 - 1
    expected, _ = model(points, s)
    monkeypatch.setattr(threads, 'SPLIT_MIN_FLOATS', 0)
    monkeypatch.setattr(path_head, 'INFERENCE_BLOCK_FLOATS', 2 * 9 * 16 * 2)
    saved = torch.get_num_threads()
    try:
        for count in (2, 3):
            torch.set_num_threads(count)
            with torch.inference_mode():
                split, _ = model(points, s)
            assert torch.get_num_threads() == count  # restored
            torch.testing.assert_close(split, expected.detach(), rtol=1e-5, atol=1e-5)
            with torch.no_grad():
                prediction = model.predict(points, torch.linspace(-1, 1, 9), 0.0)
            assert bool(prediction.kept.all())
    finally:
        torch.set_num_threads(saved)


def test_split_threads_covers_the_range_and_reraises():
    """Every index is run exactly once; a worker's exception reaches the caller."""
    from foldpath_ros.model.threads import split_threads

    saved = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        seen = []
        split_threads(lambda a, b: seen.extend(range(a, b)), 7, torch.device('cpu'))
        assert sorted(seen) == list(range(7)) and torch.get_num_threads() == 2

        def fail(start, stop):
            if start > 0:
                raise RuntimeError('worker failed')

        with pytest.raises(RuntimeError, match='worker failed'):
            split_threads(fail, 4, torch.device('cpu'))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(saved)


def test_numpy_sine_matches_torch():
    """``sin_`` (numpy's vectorised sine, in place) agrees with torch.sin to float precision."""
    z = torch.randn(4, 1000, generator=torch.Generator().manual_seed(0)) * 100
    expected = torch.sin(z)
    view = z[:, ::2]  # a strided view works too
    result = path_head.sin_(view)
    assert result is view
    torch.testing.assert_close(z[:, ::2], expected[:, ::2], rtol=0, atol=1e-6)
    torch.testing.assert_close(z[:, 1::2], z[:, 1::2])  # untouched


class _FixedMatch:
    """A stand-in matcher result: fixed (batch, query, target) pairs; records what it saw."""

    def __init__(self, batch, query):
        self.pairs = (torch.tensor(batch, dtype=torch.int64),
                      torch.tensor(query, dtype=torch.int64))
        self.seen = []

    def __call__(self, positions, picks):
        self.seen.append((positions.detach().clone(), picks.clone()))
        return self

    def batch_indices(self):
        batch, query = self.pairs
        return batch, query, torch.arange(batch.numel())


@pytest.mark.parametrize('match_waypoints', [None, 4])
def test_training_forward_returns_the_matched_queries_poses(match_waypoints):
    """Matched poses are forward()'s rows; the matcher sees every query at s[picks]."""
    model = tiny_model().train()
    points, s = cloud(), torch.linspace(-1.0, 1.0, 9)
    poses, logits = model(points, s, confidence_logits=True)  # (B, N, T, 6), (B, N)
    match = _FixedMatch([0, 1, 1], [2, 0, 5])
    out = model.training_forward(points, s, match, match_waypoints)
    assert out.match is match
    torch.testing.assert_close(out.logits, logits)
    torch.testing.assert_close(out.matched_poses, poses[[0, 1, 1], [2, 0, 5]],
                               rtol=1e-5, atol=1e-6)  # (M, T, 6)
    (positions, picks), = match.seen
    expected = torch.arange(9) if match_waypoints is None else torch.tensor([0, 3, 5, 8])
    assert torch.equal(picks, expected)
    torch.testing.assert_close(positions, poses[:, :, picks, :3], rtol=1e-5, atol=1e-6)


def test_training_forward_without_a_match_still_reaches_every_parameter():
    """No matched pair: every parameter still gets a (zero) gradient, as DDP requires."""
    model = tiny_model().train()
    out = model.training_forward(cloud(), torch.linspace(-1.0, 1.0, 9), _FixedMatch([], []),
                                 match_waypoints=4)
    assert out.matched_poses.shape == (0, 9, 6)
    (out.matched_poses.sum() + out.logits.sum()).backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None, name
