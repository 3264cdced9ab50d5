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


def test_surface_centroid_weights_by_area_not_by_vertex():
    from foldpath_ros.data.normalize import centre_of

    # A 1 x 1 square (2 triangles, 4 vertices) at x in [0, 1] and a 2 x 2 square at x in
    # [10, 12], split into 8 triangles with 9 vertices: areas 1 and 4.
    small = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    big = [[10 + i, j, 0] for j in range(3) for i in range(3)]
    vertices = np.array(small + big, dtype=float)
    faces = [[0, 1, 2], [0, 2, 3]]
    for j in range(2):
        for i in range(2):
            a = 4 + j * 3 + i
            faces += [[a, a + 1, a + 4], [a, a + 4, a + 3]]
    faces = np.array(faces)
    expected = (np.array([0.5, 0.5, 0]) * 1 + np.array([11, 1, 0]) * 4) / 5
    np.testing.assert_allclose(centre_of(vertices, faces, 'surface'), expected)
    np.testing.assert_allclose(centre_of(vertices, faces, 'vertices'), vertices.mean(axis=0))
    with pytest.raises(ValueError, match='centre must be one of'):
        centre_of(vertices, faces, 'middle')
