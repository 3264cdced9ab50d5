"""Spray directions from the scanned surface (``foldpath_ros.execution.surface_directions``)."""
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.execution.surface_directions import local_planes, turn_to_surface
from foldpath_ros.execution.surface_snap import ScannedSurface
from foldpath_ros.planner import PlannerSettings
import numpy as np
import pytest
import trimesh


def _angles(a, b):
    """Return the angles (degrees) between the rows of two direction arrays."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum('ij,ij->i', a, b), -1.0, 1.0)))


@pytest.fixture(scope='module')
def box():
    """Return the scan of a 0.6 x 0.4 x 0.3 m box on the floor (top face at z = 0.3)."""
    mesh = trimesh.creation.box(extents=(0.6, 0.4, 0.3))
    mesh.apply_translation([0.0, 0.0, 0.15])
    return ScannedSurface(sample_surface(mesh.vertices, mesh.faces, 20000,
                                         np.random.default_rng(0)))


def _top_poses(x, tilt_deg, count=40):
    """Return poses on the box's top face along x (y = 0) spraying ``tilt_deg`` off -z."""
    tilt = np.radians(tilt_deg)
    positions = np.stack([x, np.zeros(count), np.full(count, 0.3)], axis=1)
    direction = np.array([np.sin(tilt), 0.0, -np.cos(tilt)])
    return np.concatenate([positions, np.tile(direction, (count, 1))], axis=1)


def test_a_tilted_spray_on_a_face_turns_to_its_normal(box):
    """20 degrees off square on the top face: within 30 degrees, turned to -z exactly."""
    path = _top_poses(np.linspace(-0.2, 0.2, 40), 20.0)
    turned = turn_to_surface(path, box, 30.0)
    np.testing.assert_allclose(turned[:, 3:], np.tile([0.0, 0.0, -1.0], (40, 1)), atol=1e-9)
    np.testing.assert_array_equal(turned[:, :3], path[:, :3])  # positions kept
    assert np.array_equal(path, _top_poses(np.linspace(-0.2, 0.2, 40), 20.0))  # input kept


def test_a_wider_turn_than_max_angle_and_off_keep_the_network_direction(box):
    """Beyond max_angle (a face met at a wide angle) or with max_angle 0, nothing turns."""
    path = _top_poses(np.linspace(-0.2, 0.2, 40), 40.0)
    np.testing.assert_array_equal(turn_to_surface(path, box, 30.0), path)
    np.testing.assert_array_equal(turn_to_surface(path, box, 0.0), path)
    assert turn_to_surface(np.zeros((0, 6)), box, 30.0).shape == (0, 6)


def test_past_the_edge_and_across_an_edge_directions_stay(box):
    """Poses in the air past the part, and on a 90 degree edge (not planar), keep theirs."""
    air = _top_poses(np.linspace(0.42, 0.6, 40), 10.0)  # > 5 cm past the x = 0.3 edge
    np.testing.assert_array_equal(turn_to_surface(air, box, 30.0), air)
    edge = _top_poses(np.full(40, 0.3), 10.0)  # on the top/side edge itself
    edge[:, 1] = np.linspace(-0.1, 0.1, 40)
    _, values, counts = local_planes(box.points, box.tree, edge[:, :3])
    assert np.all(counts >= 6) and np.all(values[:, 0] > 0.1 * values[:, 1])
    np.testing.assert_array_equal(turn_to_surface(edge, box, 30.0), edge)


def _corrugated_sheet(period=0.3, amplitude=0.02, size=1.2, rows=40):
    """Return (mesh, wave) of a sine-corrugated 1.2 m sheet, z = wave(x), finely meshed."""
    x = np.linspace(-size / 2, size / 2, int(64 * size / period) + 1)  # 64 rows a period
    y = np.linspace(-size / 2, size / 2, rows + 1)

    def wave(u):
        return amplitude * np.sin(2.0 * np.pi * u / period)

    grid_x, grid_y = np.meshgrid(x, y, indexing='ij')
    vertices = np.stack([grid_x, grid_y, wave(grid_x)], axis=-1).reshape(-1, 3)
    index = np.arange(len(vertices)).reshape(len(x), len(y))
    a, b = index[:-1, :-1].ravel(), index[1:, :-1].ravel()
    c, d = index[1:, 1:].ravel(), index[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return trimesh.Trimesh(vertices, faces, process=False), wave


def test_directions_follow_a_corrugated_sheet_where_a_flat_direction_cannot():
    """On a 2 cm, 30 cm-period sine sheet the turned directions follow the wave's normal."""
    mesh, wave = _corrugated_sheet()
    scan = ScannedSurface(sample_surface(mesh.vertices, mesh.faces, 20000,
                                         np.random.default_rng(1)))
    x = np.linspace(-0.4, 0.4, 200)
    slope = 0.02 * 2.0 * np.pi / 0.3 * np.cos(2.0 * np.pi * x / 0.3)
    truth = -np.stack([-slope, np.zeros_like(x), np.ones_like(x)], axis=1)  # spray into it
    flat = np.stack([x, np.zeros_like(x), wave(x), np.zeros_like(x), np.zeros_like(x),
                     -np.ones_like(x)], axis=1)  # the sheet's mean normal, as a network's
    turned = turn_to_surface(flat, scan, 45.0)
    before, after = _angles(flat[:, 3:], truth), _angles(turned[:, 3:], truth)
    assert np.mean(before < 10.0) < 0.5  # the wave swings by up to 23 degrees
    assert np.mean(after < 10.0) > 0.95
    assert np.median(after) < 0.25 * np.median(before)


@pytest.mark.parametrize('value', [-1.0, 90.0, float('nan')])
def test_planner_setting_is_validated(value):
    """surface_directions outside 0 ... 89 degrees is refused, naming the field."""
    with pytest.raises(ValueError, match='surface_directions'):
        PlannerSettings(surface_directions=value)
