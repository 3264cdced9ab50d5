"""PointNet++ primitives against hand-computed cases and brute-force numpy references."""
from foldpath_ros.model import pointnet2
import numpy as np
import pytest
import torch


def reference_fps(points, count):
    """Textbook greedy FPS in numpy: start at 0, then the point farthest from the chosen set."""
    chosen = [0]
    nearest = np.full(len(points), np.inf)
    for _ in range(count - 1):
        nearest = np.minimum(nearest, ((points - points[chosen[-1]]) ** 2).sum(1))
        chosen.append(int(np.argmax(nearest)))
    return np.array(chosen)


def reference_ball_query(centroids, points, radius, k):
    """Per centroid: the k nearest points inside the ball, nearest first, padded with nearest."""
    out = np.empty((len(centroids), k), dtype=np.int64)
    for row, centre in enumerate(centroids):
        distance = ((points - centre) ** 2).sum(1)
        order = np.argsort(distance, kind='stable')
        inside = [int(i) for i in order if distance[i] <= radius * radius][:k]
        nearest = int(order[0])
        out[row] = inside + [nearest] * (k - len(inside))
    return out


def random_cloud(batch, count, seed):
    """Return a float32 cloud [B, N, 3] uniform in the unit cube (no distance ties)."""
    generator = np.random.default_rng(seed)
    return torch.from_numpy(generator.uniform(-1, 1, (batch, count, 3)).astype(np.float32))


def test_fps_hand_computed_line():
    """On a line 0, 1, 2, 10: start 0, then 10 (farthest), then 2 (distance 2 beats 1)."""
    points = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [10, 0, 0]]])
    assert pointnet2.farthest_point_sample_torch(points, 3).tolist() == [[0, 3, 2]]
    assert pointnet2.farthest_point_sample(points, 3).tolist() == [[0, 3, 2]]


def reference_fps_from(points, count, start):
    """Greedy FPS in numpy from index ``start``."""
    order = np.r_[start, np.delete(np.arange(len(points)), start)]
    return order[reference_fps(points[order], count)]


@pytest.mark.parametrize('count', [1, 17, 64])
def test_fps_matches_greedy_reference(count):
    """The torch loop is greedy FPS from index 0; the fpsample path greedy FPS from its start."""
    cloud = random_cloud(3, 300, seed=count)
    torch_index = pointnet2.farthest_point_sample_torch(cloud, count)
    fast_index = pointnet2.farthest_point_sample(cloud, count)
    for b in range(3):
        points = cloud[b].numpy().astype(np.float64)
        np.testing.assert_array_equal(torch_index[b].numpy(), reference_fps(points, count))
        start = int(fast_index[b, 0])
        np.testing.assert_array_equal(fast_index[b].numpy(),
                                      reference_fps_from(points, count, start))
    assert torch.equal(fast_index, pointnet2.farthest_point_sample(cloud, count))  # repeatable
    assert torch.equal(fast_index, pointnet2.farthest_point_sample(cloud.clone(), count))


def test_fps_refuses_more_samples_than_points():
    """Asking for more centroids than points is a clear ValueError on both backends."""
    cloud = random_cloud(1, 5, seed=0)
    with pytest.raises(ValueError, match='cannot sample 6 of 5'):
        pointnet2.farthest_point_sample(cloud, 6)
    with pytest.raises(ValueError, match='cannot sample 6 of 5'):
        pointnet2.farthest_point_sample_torch(cloud, 6)


def test_squared_distances_and_gather_match_brute_force():
    """The matmul form of squared distances and the flat gather equal direct numpy."""
    cloud = random_cloud(2, 50, seed=1)
    queries = cloud[:, :7] + 0.01
    distance = pointnet2.squared_distances(queries, cloud).numpy()
    expected = ((queries.numpy()[:, :, None] - cloud.numpy()[:, None]) ** 2).sum(-1)
    np.testing.assert_allclose(distance, expected, atol=1e-5)
    index = torch.tensor([[[3, 4], [0, 49]], [[1, 1], [2, 7]]])
    gathered = pointnet2.gather_points(cloud, index)
    assert gathered.shape == (2, 2, 2, 3)
    for b in range(2):
        np.testing.assert_array_equal(gathered[b].numpy(), cloud[b].numpy()[index[b].numpy()])


def test_ball_query_hand_computed():
    """Points at x = 0, 0.1, 0.25, 1: radius 0.2 around 0 holds {0, 0.1}; the rest pads."""
    points = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.25, 0, 0], [1.0, 0, 0]]])
    centroids = points[:, :1]
    for query in (pointnet2.ball_query_torch, pointnet2.ball_query_kdtree):
        assert query(centroids, points, 0.2, 3).tolist() == [[[0, 1, 0]]]
        assert query(centroids, points, 0.3, 3).tolist() == [[[0, 1, 2]]]
        assert query(centroids, points, 0.3, 10).shape == (1, 1, 4)  # K capped at N


@pytest.mark.parametrize('radius,k', [(0.2, 8), (0.5, 16), (3.0, 4)])
def test_ball_query_matches_reference(radius, k):
    """Both backends give the reference's nearest-k-inside-the-ball indices, padded."""
    cloud = random_cloud(2, 200, seed=int(radius * 10) + k)
    centroids = pointnet2.gather_points(cloud, pointnet2.farthest_point_sample(cloud, 20))
    torch_index = pointnet2.ball_query_torch(centroids, cloud, radius, k)
    tree_index = pointnet2.ball_query_kdtree(centroids, cloud, radius, k)
    for b in range(2):
        expected = reference_ball_query(centroids[b].numpy().astype(np.float64),
                                        cloud[b].numpy().astype(np.float64), radius, k)
        np.testing.assert_array_equal(torch_index[b].numpy(), expected)
        np.testing.assert_array_equal(tree_index[b].numpy(), expected)


def test_three_nn_interpolation_matches_inverse_distance_reference():
    """3-NN inverse-distance weights equal a numpy reference; a coincident point copies."""
    source = random_cloud(1, 30, seed=3)
    features = torch.randn(1, 30, 5, generator=torch.Generator().manual_seed(0))
    targets = torch.cat([source[:, :1], random_cloud(1, 10, seed=4)], dim=1)  # (1, 11, 3)
    out = pointnet2.three_nn_interpolate(targets, source, features)[0].numpy()
    np.testing.assert_allclose(out[0], features[0, 0].numpy(), atol=1e-4)
    src, feat = source[0].numpy().astype(np.float64), features[0].numpy().astype(np.float64)
    for row, target in enumerate(targets[0].numpy().astype(np.float64)):
        distance = np.sqrt(((src - target) ** 2).sum(1))
        nearest = np.argsort(distance)[:3]
        weight = 1.0 / (distance[nearest] + 1e-8)
        expected = (feat[nearest] * weight[:, None]).sum(0) / weight.sum()
        np.testing.assert_allclose(out[row], expected, rtol=1e-4, atol=1e-4)


def test_set_abstraction_equals_textbook_concatenation():
    """The per-point first-layer split equals Linear([(p - c) / r; f]) on grouped neighbours."""
    torch.manual_seed(0)
    level = pointnet2.SetAbstraction(16, 0.5, 8, in_channels=4, channels=(12, 10), norm='layer')
    points = random_cloud(2, 64, seed=5)
    features = torch.randn(2, 64, 4)
    centroids, pooled = level(points, features)
    index = pointnet2.farthest_point_sample(points, 16)
    expected_centroids = pointnet2.gather_points(points, index)
    neighbours = pointnet2.ball_query(expected_centroids, points, 0.5, 8)
    offsets = (pointnet2.gather_points(points, neighbours)
               - expected_centroids.unsqueeze(2)) / 0.5  # (B, S, K, 3)
    grouped = torch.cat([offsets, pointnet2.gather_points(features, neighbours)], dim=-1)
    weight = torch.cat([level.offset_proj.weight, level.feature_proj.weight], dim=1)
    hidden = torch.nn.functional.linear(grouped, weight, level.offset_proj.bias)
    expected = level.mlp(level.first_tail(hidden)).amax(dim=2)
    assert torch.equal(centroids, expected_centroids)
    torch.testing.assert_close(pooled, expected, rtol=1e-5, atol=1e-5)


def test_encoder_tokens_sit_on_input_points():
    """The encoder gives [B, Z, C] tokens whose positions are input points (FPS picks)."""
    torch.manual_seed(0)
    encoder = pointnet2.PointNet2Encoder(
        [(64, 0.4, 8, (8, 16)), (32, 0.6, 8, (16, 32)), (8, 1.0, 8, (32, 32))],
        propagation=[(24,)], width=20)
    points = random_cloud(2, 128, seed=6)
    tokens, token_points = encoder(points)
    assert tokens.shape == (2, 32, 20) and token_points.shape == (2, 32, 3)
    for b in range(2):
        difference = (token_points[b, :, None] - points[b, None]).abs().sum(-1)  # (Z, P)
        assert float(difference.min(dim=1).values.max()) == 0.0


def test_relu_max_pool_values_and_gradient():
    """Fused ReLU + max over K: ReLU-then-max values; gradient to the maxima, ties split."""
    relu_max_pool = pointnet2.relu_max_pool
    y = torch.randn(2, 5, 6, 7, generator=torch.Generator().manual_seed(0))
    y[:, :, 3:] = y[:, :, :1]  # ball-query padding: copies of the first neighbour
    y[0, 0, :, 0] = -1.0  # a column without a positive entry
    grad = torch.randn(2, 5, 7, generator=torch.Generator().manual_seed(1))
    fused_input = y.clone().requires_grad_()
    fused = relu_max_pool(fused_input)
    fused.backward(grad)
    plain_input = y.clone().requires_grad_()
    plain = torch.relu(plain_input).amax(dim=2)
    plain.backward(grad)
    assert torch.equal(fused, torch.relu(y).max(dim=2).values)
    with torch.no_grad():
        assert torch.equal(relu_max_pool(y), fused)
    torch.testing.assert_close(fused_input.grad, plain_input.grad)
    # The winner copies share the gradient; summed over K it is max's.
    reference_input = y.clone().requires_grad_()
    torch.relu(reference_input).max(dim=2).values.backward(grad)
    torch.testing.assert_close(fused_input.grad.sum(2), reference_input.grad.sum(2))
    assert bool((fused_input.grad[0, 0, :, 0] == 0).all())


def test_set_abstraction_gradient_equals_relu_then_max(monkeypatch):
    """A level's parameter gradients with the fused pool equal ReLU then max(dim=2)'s."""
    torch.manual_seed(0)
    # float64, so that only a real difference (not rounding) shows; small ball: padding
    level = pointnet2.SetAbstraction(16, 0.3, 8, 0, [8, 16], 'layer').double()
    points = torch.rand(2, 64, 3, generator=torch.Generator().manual_seed(2)).double()
    weight = torch.randn(2, 16, 16, generator=torch.Generator().manual_seed(3)).double()

    def grads():
        level.zero_grad()
        (level(points, None)[1] * weight).sum().backward()
        return {n: p.grad.clone() for n, p in level.named_parameters()}

    fused = grads()
    monkeypatch.setattr(pointnet2, 'relu_max_pool',
                        lambda y: torch.relu(y).max(dim=2).values)
    plain = grads()
    for name, grad in plain.items():
        torch.testing.assert_close(fused[name], grad, rtol=1e-10, atol=1e-12)
