"""``scripts/corrugation_probe.py`` on real procedural containers and a scanned plane."""
import argparse

from foldpath_ros.data import generate
from foldpath_ros.data import paintnet
import numpy as np
import pytest


@pytest.fixture(scope='module')
def script(script_module):
    """Return the script, imported as a module."""
    return script_module('corrugation_probe')


def test_corrugated_strokes_are_the_walls_whose_directions_swing(script, tmp_path):
    """A container's corrugated walls are probed; its flat bottom never is."""
    generate.generate_dataset(tmp_path, ['containers'], 2, seed=3, test_fraction=0.5,
                              progress=False)
    name = paintnet.read_split(tmp_path, 'containers', 'test')[0]
    sample = paintnet.read_sample(tmp_path / 'containers' / name)
    strokes = script.corrugated_strokes(sample, 0.97)
    assert 2 <= len(strokes) < len(sample.paths)  # the long walls at least, not the bottom
    for stroke in strokes:
        assert np.allclose(np.linalg.norm(stroke[:, 3:], axis=1), 1.0)
        mean = stroke[:, 3:].mean(axis=0)
        assert np.linalg.norm(mean) < 0.97 and abs(mean[2]) < 0.5  # horizontal, swinging


def test_reoriented_takes_the_scan_planes_normal_within_the_angle(script):
    """On a scanned plane a pose 30 degrees off square turns square; one 70 degrees off stays."""
    from scipy.spatial import cKDTree

    grid = np.arange(-0.2, 0.2001, 0.01)
    x, y = np.meshgrid(grid, grid)
    scan = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)  # the plane z = 0
    tilt = [np.radians(30.0), np.radians(70.0)]
    path = np.array([[0.0, 0.0, 0.0, np.sin(t), 0.0, -np.cos(t)] for t in tilt])
    args = argparse.Namespace(radius=0.05, planarity=0.3, max_angle=60.0, neighbours=0,
                              min_angle=0.0, centred=None)
    result = script.reoriented(path, scan, cKDTree(scan), args)
    assert np.allclose(result[0, 3:], [0.0, 0.0, -1.0], atol=1e-9)  # towards the surface
    assert np.allclose(result[1], path[1])
    assert np.allclose(result[:, :3], path[:, :3])  # positions never move


def test_direction_cycles_and_rate_of_a_known_swing(script):
    """A direction swinging 5 times along 1 m: 5 cycles; its turn rate at 0.3 m/s as computed."""
    x = np.linspace(0.0, 1.0, 2001)
    angle = np.radians(20.0) * np.sin(2.0 * np.pi * 5.0 * x + 0.3)
    stroke = np.stack([x, np.zeros_like(x), np.zeros_like(x), np.sin(angle), np.zeros_like(x),
                       -np.cos(angle)], axis=1)
    assert script.direction_cycles(stroke) == 5.0
    rate = script.direction_rate(stroke, 0.3)
    peak = np.radians(20.0) * 2.0 * np.pi * 5.0 * 0.3  # |d angle / dx| max times the speed
    assert rate.max() == pytest.approx(peak, rel=1e-3)
    assert len(rate) == len(x) - 1


def test_reorient_options_min_angle_and_neighbours(script):
    """--min-angle keeps a direction already close; --neighbours fits the k nearest."""
    from scipy.spatial import cKDTree

    grid = np.arange(-0.2, 0.2001, 0.01)
    x, y = np.meshgrid(grid, grid)
    scan = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    tilt = np.radians(3.0)
    path = np.array([[0.0, 0.0, 0.0, np.sin(tilt), 0.0, -np.cos(tilt)]])
    args = argparse.Namespace(radius=0.05, planarity=0.1, max_angle=30.0, neighbours=0,
                              min_angle=5.0, centred=None)
    np.testing.assert_array_equal(script.reoriented(path, scan, cKDTree(scan), args), path)
    args.min_angle, args.neighbours = 0.0, 16
    turned = script.reoriented(path, scan, cKDTree(scan), args)
    np.testing.assert_allclose(turned[0, 3:], [0.0, 0.0, -1.0], atol=1e-9)


def test_a_field_of_s_fits_a_slow_swing(script):
    """The fit's field, given a direction swinging twice along s, learns it."""
    s = np.linspace(-1.0, 1.0, 200)
    angle = np.radians(30.0) * np.sin(2.0 * np.pi * s)
    target = np.stack([np.sin(angle), np.zeros_like(s), -np.cos(angle)], axis=1)
    fitted = script.fit_field(s[:, None], target, steps=300, omega0=30.0, hidden=64, seed=0)
    assert np.mean(script.within(fitted, target)) > 0.95
