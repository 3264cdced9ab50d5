"""
The arc-length low-pass applied to network paths before retiming (execution.path_filter).

Checked on constructed paths with known answers: a straight line is left alone, a clean
raster loses at most the predicted ``sigma**2 / (2 r)`` at its U-turns, millimetre zigzag (the
shipped model's failure mode) is removed and the real retimer then drives the path faster.
"""
import math

from foldpath_ros.data.sampling import arc_length, resample_path
from foldpath_ros.execution import path_filter
from foldpath_ros.execution import retime_path, RetimeError, RetimeLimits, smooth_path
import numpy as np
import pytest


def _with_directions(positions, direction=(0.0, 0.0, -1.0)):
    directions = np.tile(np.asarray(direction, dtype=np.float64), (len(positions), 1))
    return np.concatenate([positions, directions], axis=1)  # (T, 6)


def _raster(passes=3, width=0.6, spacing=0.1, poses=384):
    """Return a boustrophedon (T, 6) with semicircular U-turns of radius spacing / 2."""
    radius = spacing / 2.0
    pieces = []
    for k in range(passes):
        y = k * spacing
        xs = np.linspace(0.0, width, 200)
        line = np.stack([xs if k % 2 == 0 else xs[::-1], np.full(200, y), np.zeros(200)], 1)
        pieces.append(line)
        if k < passes - 1:
            angles = np.linspace(-math.pi / 2, math.pi / 2, 60)[1:-1]
            side = 1.0 if k % 2 == 0 else -1.0
            centre_x = width if k % 2 == 0 else 0.0
            arc = np.stack([centre_x + side * radius * np.cos(angles),
                            y + radius + radius * np.sin(angles), np.zeros(len(angles))], 1)
            pieces.append(arc)
    dense = np.concatenate(pieces)
    arc_length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0),
                                                                 axis=1))])
    grid = np.linspace(0.0, arc_length[-1], poses)
    positions = np.stack([np.interp(grid, arc_length, dense[:, k]) for k in range(3)], 1)
    return _with_directions(positions), radius


def _distance_to_polyline(points, vertices):
    """Return each point's distance (m) to the polyline through ``vertices``."""
    a, b = vertices[:-1], vertices[1:]  # (S, 3)
    ab = b - a
    t = np.clip(np.einsum('psk,sk->ps', points[:, None] - a[None], ab)
                / np.einsum('sk,sk->s', ab, ab), 0.0, 1.0)  # (P, S)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=2).min(axis=1)  # (P,)


def test_zero_sigma_is_the_identity():
    """A sigma of 0 returns the poses unchanged (a float64 copy)."""
    path, _ = _raster()
    out = smooth_path(path.astype(np.float32), 0.0)
    assert out.dtype == np.float64 and out is not path
    np.testing.assert_allclose(out, path, atol=1e-6)


def test_straight_line_is_unchanged():
    """Point reflection at the ends keeps a straight line exactly, ends included."""
    positions = np.stack([np.linspace(0.0, 1.0, 100) ** 1.5, np.zeros(100), np.zeros(100)], 1)
    path = _with_directions(positions)
    out = smooth_path(path, 0.05)
    assert out.shape == path.shape
    np.testing.assert_allclose(out[[0, -1], :3], path[[0, -1], :3], atol=1e-12)
    np.testing.assert_allclose(out[:, 1:], path[:, 1:], atol=1e-12)
    # The poses keep their arc-length positions (here non-uniform).
    np.testing.assert_allclose(out[:, 0], path[:, 0], atol=1e-12)


def test_clean_raster_moves_by_the_predicted_corner_cut():
    """A 5 cm U-turn is cut by about sigma^2 / 2r; the straight passes stay on the path."""
    path, radius = _raster()
    sigma = 0.01
    out = smooth_path(path, sigma)
    assert out.shape == path.shape
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-12)
    deviation = _distance_to_polyline(out[:, :3], path[:, :3])
    predicted = sigma ** 2 / (2.0 * radius)  # 1 mm
    assert deviation.max() < 2.0 * predicted
    assert deviation.max() > 0.3 * predicted  # it does filter
    np.testing.assert_allclose(out[[0, -1], :3], path[[0, -1], :3], atol=1e-9)


def test_zigzag_is_removed_and_the_path_retimes_faster():
    """Millimetre zigzag on a line: gone after filtering, and ruckig then drives it faster."""
    rng = np.random.default_rng(0)
    count = 384
    positions = np.stack([np.linspace(0.0, 1.2, count), np.zeros(count), np.zeros(count)], 1)
    noisy = positions.copy()
    noisy[:, 1] += rng.normal(scale=1.5e-3, size=count)  # lateral zigzag, 3 mm steps
    path = _with_directions(noisy)
    out = smooth_path(path, 0.02)
    # Averaging ~2 sqrt(pi) sigma / 3.1 mm = 23 poses: RMS down by about sqrt(23) = 4.8.
    rms = np.sqrt(np.mean(out[:, 1] ** 2))
    assert rms < 0.3 * np.sqrt(np.mean(noisy[:, 1] ** 2))
    limits = RetimeLimits(control_period=0.01)
    raw, smoothed = retime_path(path, limits), retime_path(out, limits)
    assert smoothed.duration < 0.75 * raw.duration
    assert smoothed.spraying.mean() > raw.spraying.mean() + 0.2


def test_opposite_directions_do_not_collapse():
    """Where filtering averages a direction to ~zero, the raw direction is kept: still unit."""
    positions = np.stack([np.linspace(0.0, 1.0, 50), np.zeros(50), np.zeros(50)], 1)
    path = _with_directions(positions)
    path[25:, 3:] = [0.0, 0.0, 1.0]  # a 180 degree flip half way
    out = smooth_path(path, 0.05)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-9)
    assert np.isfinite(out).all()


@pytest.mark.parametrize('sigma', [-0.01, float('nan'), float('inf'), True, '0.01', None])
def test_bad_sigma_is_refused(sigma):
    """A negative, non-finite or non-numeric sigma raises ValueError."""
    path, _ = _raster(passes=1)
    with pytest.raises(ValueError, match='path smoothing'):
        smooth_path(path, sigma)


@pytest.mark.parametrize('path', [np.zeros((1, 6)), np.zeros((10, 3)), np.zeros(6),
                                  np.full((4, 6), np.nan)])
def test_bad_paths_are_refused(path):
    """Paths that are not (T >= 2, 6) and finite raise ValueError."""
    with pytest.raises(ValueError, match='path'):
        smooth_path(path, 0.01)


def test_repeated_poses_are_tolerated():
    """Consecutive identical poses (zero-length steps) do not break the arc length."""
    path, _ = _raster(passes=1, poses=50)
    path = np.repeat(path, 2, axis=0)  # every pose twice
    out = smooth_path(path, 0.01)
    assert out.shape == path.shape and np.isfinite(out).all()


def test_a_sparse_raster_keeps_its_corners():
    """Few vertices (a pass = 2 poses): the output keeps them where they were, near corners."""
    corners = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.0, 0.1, 0.0],
                        [0.0, 0.2, 0.0], [1.0, 0.2, 0.0]])
    path = _with_directions(corners)
    out = smooth_path(path, 0.02)
    assert out.shape == path.shape
    # Each vertex moves by about the corner cut of a 0.1 m turn, far less than the spacing.
    assert np.linalg.norm(out[:, :3] - corners, axis=1).max() < 0.03


def _coarse_raster(spacing=0.1, step=0.08):
    """Return a raster with 5 cm U-turns sampled every ``step`` m, and the curve densely."""
    dense, _ = _raster(passes=4, width=2.0, spacing=spacing, poses=6000)
    length = arc_length(dense[:, :3])[-1]
    return resample_path(dense, np.linspace(-1.0, 1.0, int(length / step) + 1)), dense


def test_coarse_curves_are_told_from_sparse_polylines():
    """Even steps over twice sigma: a sampled curve; uneven (corners) or fine steps: not."""
    coarse, dense = _coarse_raster()
    assert path_filter.coarsely_sampled(arc_length(coarse[:, :3]), 0.015)
    # 8 cm steps are fine for a 5 cm sigma.
    assert not path_filter.coarsely_sampled(arc_length(coarse[:, :3]), 0.05)
    assert not path_filter.coarsely_sampled(arc_length(dense[:, :3]), 0.015)
    corners = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.0, 0.1, 0.0],
                        [0.0, 0.2, 0.0], [1.0, 0.2, 0.0]])
    assert not path_filter.coarsely_sampled(arc_length(corners), 0.015)


def test_a_coarsely_sampled_curve_comes_back_dense_on_the_curve_and_retimes_faster(
        monkeypatch):
    """
    Spline 8 cm poses of a raster with 5 cm U-turns onto the curve they sample, sigma apart.

    Linear interpolation cuts every U-turn into a polygon; the retimer takes the splined
    poses, where it refuses the linear filter's at its 5 mm deviation bound and, at 2 cm,
    sprays less of it.
    """
    coarse, dense = _coarse_raster()
    sigma = 0.015
    out = smooth_path(coarse, sigma)
    steps = np.linalg.norm(np.diff(out[:, :3], axis=0), axis=1)
    assert len(out) > len(coarse) and steps.max() <= sigma * (1 + 1e-6)
    np.testing.assert_allclose(out[[0, -1], :3], coarse[[0, -1], :3], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-12)
    # The old way, linear between the poses, for comparison: a polygon through them.
    linear = resample_path(coarse, np.linspace(-1.0, 1.0, 4000))
    on_curve = _distance_to_polyline(out[:, :3], dense[:, :3]).max()
    polygon = _distance_to_polyline(linear[:, :3], dense[:, :3]).max()
    assert on_curve < 0.5 * polygon
    limits = RetimeLimits(control_period=0.01)
    splined = retime_path(out, limits)
    # The filter as it was before coarse curves were splined: linear grid, T poses back.
    monkeypatch.setattr(path_filter, 'coarsely_sampled', lambda arc, width: False)
    linear_filtered = smooth_path(coarse, sigma)
    with pytest.raises(RetimeError, match='deviation'):  # the containers' refused paths
        retime_path(linear_filtered, limits)
    looser = retime_path(linear_filtered, RetimeLimits(control_period=0.01, max_deviation=0.02))
    assert splined.spraying.mean() > looser.spraying.mean()
