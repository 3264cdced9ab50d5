"""Tests of the normalisation (hand-computed centre, factor and round trip)."""
from foldpath_ros.data.normalize import max_vertex_distance
from foldpath_ros.data.normalize import Normalization
from foldpath_ros.data.normalize import scale_factor
import numpy as np
import pytest
import torch


def test_factor_is_the_mean_of_max_vertex_distances():
    a = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]], dtype=float)  # mean (.5,.5,.5)
    b = np.array([[-1, 0, 0], [1, 0, 0], [0, 3, 0]], dtype=float)  # mean (0, 1, 0)
    assert max_vertex_distance(a) == pytest.approx(np.sqrt(1.5 ** 2 + 0.25 + 0.25))
    assert max_vertex_distance(b) == pytest.approx(2.0)
    assert scale_factor([a, b]) == pytest.approx((np.sqrt(2.75) + 2.0) / 2)
    with pytest.raises(ValueError):
        scale_factor([])


def test_positions_are_centred_and_scaled_directions_untouched():
    norm = Normalization.for_mesh(np.array([[0, 0, 0], [2, 4, 6]], dtype=float), 2.0)
    np.testing.assert_allclose(norm.centre, [1, 2, 3])
    pose = np.array([[3.0, 2.0, 1.0, 0.0, 0.6, 0.8]])
    model = norm.to_model(pose)
    np.testing.assert_allclose(model, [[1.0, 0.0, -1.0, 0.0, 0.6, 0.8]])
    np.testing.assert_allclose(norm.to_metres(model), pose)
    assert norm.to_model(pose.astype(np.float32)).dtype == np.float32
    t = norm.to_model(torch.tensor(pose, dtype=torch.float32))
    np.testing.assert_allclose(t.numpy(), model, rtol=1e-6)


def test_bad_normalisations_are_rejected():
    with pytest.raises(ValueError, match='scale'):
        Normalization(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match='centre'):
        Normalization(np.zeros(2), 1.0)
    with pytest.raises(ValueError, match='points'):
        Normalization(np.zeros(3), 1.0).to_model(np.zeros((2, 4)))
