"""Tests of arc-length path resampling and of the seeded surface sampler."""
from foldpath_ros.data import sampling
from foldpath_ros.data.surface import sample_surface
import numpy as np
import pytest


def _path(points, direction=(0.0, 0.0, -1.0)):
    points = np.asarray(points, dtype=float)
    return np.concatenate([points, np.tile(direction, (len(points), 1))], axis=1)


def test_resampling_follows_arc_length_not_the_point_index():
    # An L: 1 m along x stored with 11 points, then 1 m along y stored with 2 points.
    xs = [[x, 0.0, 0.0] for x in np.linspace(0.0, 1.0, 11)]
    path = _path(xs + [[1.0, 1.0, 0.0]])
    out = sampling.resample_path(path, np.array([-1.0, -0.5, 0.0, 0.5, 1.0]))
    np.testing.assert_allclose(out[:, :3], [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [1, 0.5, 0],
                                            [1, 1, 0]], atol=1e-12)
    # Index-linear resampling would put s = 0.5 at row 8.25, on the first leg (x = 0.825).
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0)


def test_directions_are_interpolated_and_renormalised():
    path = np.array([[0, 0, 0, 1, 0, 0], [1, 0, 0, 0, 1, 0]], dtype=float)
    out = sampling.resample_path(path, np.array([0.0]))
    np.testing.assert_allclose(out[0], [0.5, 0, 0, np.sqrt(0.5), np.sqrt(0.5), 0], atol=1e-12)
    opposite = np.array([[0, 0, 0, 1, 0, 0], [1, 0, 0, -1, 0, 0]], dtype=float)
    out = sampling.resample_path(opposite, np.array([-0.2, 0.2]))
    np.testing.assert_allclose(out[:, 3:], [[1, 0, 0], [-1, 0, 0]], atol=1e-12)


def test_degenerate_paths_and_bad_input():
    single = _path([[1.0, 2.0, 3.0]])
    np.testing.assert_allclose(sampling.resample_path(single, np.linspace(-1, 1, 4)),
                               np.tile(single, (4, 1)))
    with pytest.raises(ValueError, match='shape'):
        sampling.resample_path(np.zeros((3, 5)), np.zeros(2))
    with pytest.raises(ValueError, match=r'\[-1, 1\]'):
        sampling.resample_path(single, np.array([1.5]))
    with pytest.raises(ValueError, match='finite'):
        sampling.resample_path(single, np.array([np.nan]))


def test_surface_sampler_is_uniform_by_area_and_seeded():
    # Two triangles in z = 0: area 1 (unit right triangle x 2) and area 3 (scaled by sqrt 3).
    k = np.sqrt(3.0)
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0],
                         [10, 0, 0], [10 + k, 0, 0], [10, 2 * k, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    a = sample_surface(vertices, faces, 20000, np.random.default_rng(3))
    b = sample_surface(vertices, faces, 20000, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    second = a[:, 0] >= 10
    assert second.mean() == pytest.approx(0.75, abs=0.015)
    x, y = a[~second, 0], a[~second, 1]
    assert np.all((x >= 0) & (y >= 0) & (x + y / 2 <= 1 + 1e-12))  # inside the triangle
    # Uniform in a triangle: the mean is the centroid.
    np.testing.assert_allclose([x.mean(), y.mean()], [1 / 3, 2 / 3], atol=0.02)
    with pytest.raises(ValueError, match='area'):
        sample_surface(np.zeros((3, 3)), np.array([[0, 1, 2]]), 5, np.random.default_rng(0))
