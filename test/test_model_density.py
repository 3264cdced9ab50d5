"""
Test-time waypoints by path length (``foldpath_ros.model.density``).

The counting and thinning on paths whose length is known, then the two-pass prediction with
the real (tiny, random-weight) network: the dense pass is the network at that many ``s``,
and a plan's paths are as dense as ``waypoint_spacing`` asks.
"""
from checkpoints import TINY_MODEL
from foldpath_ros.model.density import (dense_count, needed_waypoints, path_lengths,
                                        predict_by_length, thin_path)
from foldpath_ros.planner import Planner, PlannerSettings
import numpy as np
import pytest
import torch


def _line(length, count):
    """Return a straight path ``(count, 6)`` of ``length`` m along x, spraying down."""
    path = np.zeros((count, 6))
    path[:, 0] = np.linspace(0.0, length, count)
    path[:, 5] = -1.0
    return path


def test_lengths_and_counts():
    """A path's length over the spacing, +1; the longest finite path; the base and the cap."""
    paths = np.stack([_line(1.0, 11), _line(3.0, 11)])  # (2, 11, 6)
    np.testing.assert_allclose(path_lengths(paths), [1.0, 3.0])
    np.testing.assert_allclose(path_lengths(torch.from_numpy(paths)).numpy(), [1.0, 3.0])
    assert needed_waypoints(3.0, 0.01, 4096) == 301
    assert needed_waypoints(3.0, 1e-320, 4096) == 4096  # a ratio past any integer: the cap
    assert dense_count([1.0, np.nan, 3.0], 100, 0.01, 4096) == 301
    assert dense_count([1.0, 3.0], 100, 0.01, 200) == 200  # capped
    assert dense_count([0.5], 100, 0.01, 4096) == 100  # short enough at the base count
    assert dense_count([np.nan], 100, 0.01, 4096) == 100  # no path head ran
    assert dense_count([3.0], 100, 0.0, 4096) == 100  # spacing 0: off
    assert dense_count([3.0], 100, 0.01, 50) == 100  # a cap below the base: the base


def test_thin_path_keeps_the_ends_and_its_own_count():
    """Evenly in s, ends kept, mean gap within the spacing on an evenly sampled line."""
    dense = _line(10.0, 1001)  # 1 cm steps
    thinned = thin_path(dense, 100, 0.05)
    assert len(thinned) == 201  # every 5th
    np.testing.assert_array_equal(thinned[[0, -1]], dense[[0, -1]])
    for spacing in (0.0125, 0.03, 0.05, 0.07, 0.2):  # counts that do not divide 1000 too
        path = thin_path(dense, 20, spacing)
        gaps = np.diff(path[:, 0])
        assert len(path) == int(np.ceil(path_lengths(dense) / spacing)) + 1
        assert gaps.mean() <= spacing + 1e-12 and gaps.min() > 0
        assert gaps.max() <= 2 * spacing  # a rounded index is at most one row off
    assert len(thin_path(dense, 400, 0.05)) == 400  # never fewer than the base count
    assert thin_path(dense, 100, 0.0) is dense  # off
    assert thin_path(dense, 100, 0.001) is dense  # needs more than it has: all of it
    short = _line(0.1, 100)
    assert thin_path(short, 100, 0.05) is short  # at the base count already


@pytest.fixture(scope='module')
def network():
    """Return the tiny random-weight network and one cloud ``(1, 256, 3)`` for it."""
    from foldpath_ros.model.config import model_config_from_dict
    from foldpath_ros.model.foldpath import build_model

    torch.manual_seed(0)
    model = build_model(model_config_from_dict(TINY_MODEL)).eval()
    points = torch.rand(1, TINY_MODEL['num_points'], 3, generator=torch.Generator().manual_seed(1))
    return model, points - 0.5


def test_predict_by_length_is_the_network_at_the_count_needed(network):
    """The second pass runs the network at the longest kept path's count, same confidences."""
    model, points = network

    def predict(s):
        return model.predict(points, s, confidence_threshold=0.3)

    base = 16
    coarse, coarse_confidences = predict(torch.linspace(-1.0, 1.0, base))
    lengths = path_lengths(coarse[0]).numpy()  # (N,) NaN where skipped
    assert np.isfinite(lengths).any(), 'the seeded network keeps no query at 0.3'
    spacing = float(np.nanmax(lengths)) / 50.0
    poses, confidences = predict_by_length(predict, base, spacing, 4096)
    count = dense_count(lengths, base, spacing, 4096)
    assert count > base and poses.shape[2] == count
    direct, _ = predict(torch.linspace(-1.0, 1.0, count))
    torch.testing.assert_close(poses, direct, equal_nan=True)
    torch.testing.assert_close(confidences, coarse_confidences)
    # A spacing the paths already meet at the base count: the base pass itself.
    same, _ = predict_by_length(predict, base, float(np.nanmax(lengths)), 4096)
    torch.testing.assert_close(same, coarse, equal_nan=True)


@pytest.mark.parametrize('clouds', [1, 2])
def test_plan_paths_are_as_dense_as_the_spacing_asks(tiny_checkpoint, part_points, clouds):
    """Each raw path (no snap, no low-pass) has mean gaps within waypoint_spacing."""
    planner = Planner.from_checkpoint(tiny_checkpoint)
    settings = PlannerSettings(confidence_threshold=0.0, max_paths=4, surface_snap=0.0,
                               path_smoothing=0.0, ensemble_clouds=clouds, retime_workers=1)
    base = planner.resolved(settings).num_waypoints
    coarse = planner.plan(part_points, settings.replace(waypoint_spacing=0.0))
    assert {len(path) for path in coarse.paths} == {base}
    longest = max(path_lengths(path) for path in coarse.paths)
    spacing = longest / (3 * base)
    plan = planner.plan(part_points, settings.replace(waypoint_spacing=spacing))
    assert plan.num_paths == coarse.num_paths
    counts = [len(path) for path in plan.paths]
    assert max(counts) > 2 * base
    for path in plan.paths:
        # The dense pass's count comes from the base pass's polyline, a little shorter than
        # the dense one: the longest path may come out a hair over the spacing.
        assert len(path) >= base
        assert path_lengths(path) / (len(path) - 1) <= spacing * 1.05
    capped = planner.plan(part_points, settings.replace(waypoint_spacing=spacing,
                                                        max_waypoints=base + 5))
    assert max(len(path) for path in capped.paths) <= base + 5
    below = planner.plan(part_points, settings.replace(waypoint_spacing=spacing,
                                                       max_waypoints=base // 2))
    assert {len(path) for path in below.paths} == {base}  # never fewer than num_waypoints


@pytest.mark.parametrize('field, value, message', [
    ('waypoint_spacing', -0.01, 'waypoint_spacing must be a finite number in'),
    ('max_waypoints', 1, 'max_waypoints must be an integer'),
])
def test_density_settings_are_validated(field, value, message):
    """Out-of-range spacing and caps are refused, naming the setting."""
    with pytest.raises(ValueError, match=message):
        PlannerSettings(**{field: value})
