"""Deposition points onto the scanned surface (``foldpath_ros.execution.surface_snap``)."""
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.execution.surface_snap import ScannedSurface, snap_to_surface
import numpy as np
import pytest
import trimesh

DOWN = (0.0, 0.0, -1.0)


def _slab(thickness, size=1.0, points=20000, seed=0):
    """Return a scan of a slab ``size`` x ``size`` x ``thickness`` m whose top is z = 0."""
    mesh = trimesh.creation.box(extents=(size, size, thickness))
    mesh.apply_translation([0.0, 0.0, -thickness / 2.0])
    return sample_surface(mesh.vertices, mesh.faces, points, np.random.default_rng(seed))


def _line(x, height, direction=DOWN, count=50):
    """Return poses over ``x`` (y = 0), ``height`` m above z = 0, spraying ``direction``."""
    direction = np.asarray(direction, dtype=np.float64)
    direction /= np.linalg.norm(direction)
    positions = np.stack([np.asarray(x, dtype=np.float64), np.zeros(count),
                          np.full(count, height)], axis=1)
    return np.concatenate([positions, np.tile(direction, (count, 1))], axis=1)


@pytest.fixture(scope='module')
def board():
    """Return the scan of a 2 cm thick slab, its top face at z = 0."""
    return ScannedSurface(_slab(0.02))


@pytest.mark.parametrize('height', [0.008, -0.006, 0.025])
def test_points_in_front_of_or_behind_a_face_land_on_it(board, height):
    """Poses 8 mm in front of, 6 mm inside and 25 mm in front of the face reach it (< 1 mm)."""
    path = _line(np.linspace(-0.4, 0.4, 50), height)
    snapped = snap_to_surface(path, board, 0.03)
    assert np.abs(snapped[:, 2]).max() < 1e-3
    np.testing.assert_array_equal(snapped[:, :2], path[:, :2])  # never sideways
    np.testing.assert_array_equal(snapped[:, 3:], path[:, 3:])


def test_a_tilted_spray_moves_along_its_own_direction(board):
    """Spraying 20 degrees off the normal, a pose moves along that direction onto the face."""
    tilt = np.radians(20.0)
    path = _line(np.linspace(-0.3, 0.3, 50), 0.01, (np.sin(tilt), 0.0, -np.cos(tilt)))
    snapped = snap_to_surface(path, board, 0.03)
    moves = snapped[:, :3] - path[:, :3]
    assert np.abs(snapped[:, 2]).max() < 1.5e-3
    np.testing.assert_allclose(np.cross(moves, path[:, 3:]), 0.0, atol=1e-12)
    assert np.all(moves @ path[0, 3:] > 0.0)  # forwards, towards the face


def test_overshoot_past_the_edge_and_far_poses_stay(board):
    """Poses past the part's edge (a raster's turn in the air), or beyond max_offset, stay."""
    past_edge = _line(np.linspace(0.55, 0.7, 50), 0.01)
    np.testing.assert_array_equal(snap_to_surface(past_edge, board, 0.03), past_edge)
    far = _line(np.linspace(-0.3, 0.3, 50), 0.05)
    np.testing.assert_array_equal(snap_to_surface(far, board, 0.03), far)
    np.testing.assert_array_equal(snap_to_surface(_line(np.zeros(50), 0.01), board, 0.0),
                                  _line(np.zeros(50), 0.01))


def test_the_face_the_gun_meets_first_wins_on_a_thin_panel():
    """A 7 mm back panel: a pose 5 mm in front lands on the near face, not between faces."""
    panel = ScannedSurface(_slab(0.007))
    snapped = snap_to_surface(_line(np.linspace(-0.4, 0.4, 50), 0.005), panel, 0.03)
    assert np.abs(snapped[:, 2]).max() < 1e-3
    from_below = _line(np.linspace(-0.4, 0.4, 50), -0.012, (0.0, 0.0, 1.0))
    assert np.abs(snap_to_surface(from_below, panel, 0.03)[:, 2] + 0.007).max() < 1e-3


def test_the_line_radius_follows_the_scan_density():
    """A denser scan gets a narrower line; a bad cloud is refused, naming the shape."""
    coarse, dense = ScannedSurface(_slab(0.02, points=5000)), ScannedSurface(_slab(0.02))
    assert dense.radius < coarse.radius
    assert ScannedSurface(_slab(0.02), radius=0.02).radius == 0.02
    with pytest.raises(ValueError, match=r'shape \(M >= 2, 3\)'):
        ScannedSurface(np.zeros((10, 2)))
