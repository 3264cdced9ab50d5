"""Spray directions from the scanned surface (``foldpath_ros.execution.surface_directions``)."""
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.execution.surface_directions import (local_planes, needs_surface,
                                                       onto_surface, turn_to_surface)
from foldpath_ros.execution.surface_snap import ScannedSurface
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


def test_an_edge_is_kept_by_the_planarity_test_even_at_the_widest_angle(box):
    """On the top/side edge no turn is within 89 degrees' reach: the points are not planar."""
    edge = _top_poses(np.full(40, 0.3), 10.0)
    edge[:, 1] = np.linspace(-0.1, 0.1, 40)
    np.testing.assert_array_equal(turn_to_surface(edge, box, 89.0), edge)


def test_a_plane_is_fitted_to_the_points_found_only():
    """Past a square's corner and edges a few of the 16 nearest are within 5 cm: only they fit."""
    rng = np.random.default_rng(0)
    points = np.c_[rng.uniform(0.0, 0.2, (400, 2)), np.zeros(400)]  # 20 cm square, z = 0
    surface = ScannedSurface(points)
    positions = np.array([[-0.02, -0.02, 0.0], [0.235, 0.1, 0.0], [0.1, 0.24, 0.0]])
    normals, values, counts = local_planes(points, surface.tree, positions)
    assert np.all((counts > 3) & (counts < 16)), counts
    for position, normal, value in zip(positions, normals, values):
        distance = np.linalg.norm(points - position, axis=1)
        rows = np.argsort(distance)[:16]
        rows = rows[distance[rows] <= 0.05]
        centred = points[rows] - points[rows].mean(axis=0)
        np.testing.assert_allclose(value, np.linalg.eigvalsh(centred.T @ centred / len(rows)),
                                   atol=1e-12)
        assert abs(normal[2]) == pytest.approx(1.0, abs=1e-9)


def test_too_few_points_or_points_on_a_line_keep_the_direction():
    """Five coplanar points (fewer than MIN_POINTS), or twelve on a line: no plane, no turn."""
    path = np.array([[0.0, 0.0, 0.0, 0.2, 0.0, -1.0]])
    few = ScannedSurface(np.array([[0.01, 0, 0], [-0.01, 0, 0], [0, 0.01, 0], [0, -0.01, 0],
                                   [0.01, 0.01, 0]], dtype=float))
    np.testing.assert_array_equal(turn_to_surface(path, few, 30.0), path)
    line = ScannedSurface(np.c_[np.zeros(12), np.linspace(-0.02, 0.02, 12), np.zeros(12)])
    np.testing.assert_array_equal(turn_to_surface(path, line, 89.0), path)


def test_the_normal_keeps_the_network_side(box):
    """A direction pointing away from the face turns to +z, not to -z."""
    away = _top_poses(np.linspace(-0.2, 0.2, 40), 0.0)
    away[:, 3:] = [0.2, 0.0, 1.0]
    turned = turn_to_surface(away, box, 30.0)
    np.testing.assert_allclose(turned[:, 3:], np.tile([0.0, 0.0, 1.0], (40, 1)), atol=1e-9)


@pytest.mark.parametrize('keyword,value', [('max_angle', 90.0), ('max_angle', -1.0),
                                           ('neighbours', 5)])
def test_turn_to_surface_refuses_bad_arguments(box, keyword, value):
    """An angle outside [0, 90) degrees or fewer neighbours than MIN_POINTS is refused."""
    arguments = {'max_angle': 30.0, keyword: value}
    with pytest.raises(ValueError, match=keyword):
        turn_to_surface(_top_poses(np.zeros(40), 0.0), box, **arguments)


def test_onto_surface_snaps_then_turns(box):
    """2 cm above the top along a tilted spray: snapped along that spray, then turned."""
    tilt = np.radians(20.0)
    path = _top_poses(np.linspace(-0.2, 0.2, 40), 20.0)
    path[:, :3] -= 0.02 * path[:, 3:]  # 2 cm back along the spray: z = 0.3 + 0.02 cos(20)
    moved = onto_surface(path, box, 0.03, 30.0)
    np.testing.assert_allclose(moved[:, 2], 0.3, atol=1.5e-3)
    # along the tilted spray, not the turned one: x moved by 2 cm x sin(20 degrees)
    np.testing.assert_allclose(moved[:, 0] - path[:, 0], 0.02 * np.sin(tilt), atol=1.5e-3)
    np.testing.assert_allclose(moved[:, 3:], np.tile([0.0, 0.0, -1.0], (40, 1)), atol=1e-9)
    assert needs_surface(0.0, 30.0) and needs_surface(0.03, 0.0) and not needs_surface(0, 0)
