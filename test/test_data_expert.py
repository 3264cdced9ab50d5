"""Tests of the expert paths: on the surface, spraying into it, hand-computed rasters."""
from foldpath_ros.data import expert
from foldpath_ros.data import parts
import numpy as np
import pytest
import trimesh

SEEDS = (0, 1, 2, 3, 4, 5)


def _panel(length_u, length_v, overshoot=(True, True)):
    return parts.Panel(name='p', origin=np.zeros(3), u_axis=np.array([1.0, 0, 0]),
                       v_axis=np.array([0.0, 1, 0]), normal=np.array([0.0, 0, 1]),
                       length_u=length_u, length_v=length_v, overshoot=overshoot)


# Containers: one part of each corrugation kind, every 2nd pose (closest-point queries on
# corrugated meshes cost ~0.3 ms a point); every pose of the others.
ON_SURFACE_CASES = [(c, s, 1) for c in ('cuboids', 'windows', 'shelves') for s in SEEDS[:4]]
ON_SURFACE_CASES += [('containers', 0, 2), ('containers', 1, 2)]


@pytest.mark.parametrize('category,seed,stride', ON_SURFACE_CASES)
def test_on_part_points_lie_on_the_mesh_and_spray_into_it(category, seed, stride):
    part = parts.make_part(category, seed)
    strokes = expert.expert_strokes(part)
    interior = []  # on the face and >= 2 mm from its edges, where the nearest face is unique
    for panel, stroke in zip(part.panels, strokes):
        rel = stroke.poses[:, :3] - panel.origin
        a, b = rel @ panel.u_axis, rel @ panel.v_axis
        interior.append((a > 2e-3) & (a < panel.length_u - 2e-3)
                        & (b > 2e-3) & (b < panel.length_v - 2e-3))
    poses = np.concatenate([s.poses for s in strokes])[::stride]  # (R, 6)
    on_part = np.concatenate([s.on_part for s in strokes])[::stride]
    interior = np.concatenate(interior)[::stride]
    assert on_part.mean() > 0.5
    np.testing.assert_allclose(np.linalg.norm(poses[:, 3:], axis=1), 1.0, atol=1e-12)
    points, directions = poses[on_part, :3], poses[on_part, 3:]
    _, distance, triangle = trimesh.proximity.closest_point(part.mesh, points)
    assert distance.max() < 1e-3, f'{part.name}: {distance.max()} m off the surface'
    # Into the surface: against the outward normal of the nearest face ...
    dots = np.einsum('ij,ij->i', directions, part.mesh.face_normals[triangle])
    assert np.all(dots[interior[on_part]] < 0)
    # ... and, independently, 2 mm along the spray direction is inside the solid, 2 mm
    # back towards the gun is outside (a subset: containment tests cost rays).
    pick = np.random.default_rng(seed).choice(len(points), size=150, replace=False)
    ahead = points[pick] + 0.002 * directions[pick]
    behind = points[pick] - 0.002 * directions[pick]
    assert part.mesh.contains(ahead).all(), part.name
    assert not part.mesh.contains(behind).any(), part.name


@pytest.mark.parametrize('category', parts.CATEGORIES)
def test_off_part_points_lie_in_the_panel_plane_outside_the_face(category):
    for seed in SEEDS[:3]:
        part = parts.make_part(category, seed)
        for panel, stroke in zip(part.panels, expert.expert_strokes(part)):
            off = stroke.poses[~stroke.on_part, :3] - panel.origin
            if not len(off):
                continue
            a, b = off @ panel.u_axis, off @ panel.v_axis
            assert np.all((a < 0) | (a > panel.length_u)), panel.name
            assert np.all((b >= 0) & (b <= panel.length_v)), panel.name
            if panel.corrugation is None:
                np.testing.assert_allclose(off @ panel.normal, 0.0, atol=1e-12)


@pytest.mark.parametrize('category', ['cuboids', 'shelves', 'containers'])
def test_standing_parts_are_never_sprayed_from_below_the_floor(category):
    for seed in SEEDS:
        poses = np.concatenate(expert.expert_paths(parts.make_part(category, seed)))
        assert poses[:, 2].min() >= 0.0


def test_paths_are_deterministic_and_evenly_sampled():
    part = parts.make_part('containers', 11)
    first, second = expert.expert_paths(part), expert.expert_paths(parts.make_part(
        'containers', 11))
    for p, q in zip(first, second):
        np.testing.assert_array_equal(p, q)
        steps = np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1)
        assert steps.min() > 1e-4  # no repeated points
        assert steps.max() <= expert.POINT_STEP * 1.5  # corrugation stretches a little


def test_raster_of_a_flat_face_matches_hand_computation():
    # 1.0 x 0.25 m face: ceil(0.25 / 0.1) = 3 passes, spacing 0.25 / 3, U-turn radius 1/24.
    stroke = expert.plan_panel(_panel(1.0, 0.25))
    assert stroke.passes == 3
    p = stroke.poses[:, :3]
    r = 0.25 / 6
    np.testing.assert_allclose(p[0], [-0.05, r, 0.0], atol=1e-12)   # overshoot start
    np.testing.assert_allclose(p[-1], [1.05, 5 * r, 0.0], atol=1e-12)  # 3rd pass ends right
    np.testing.assert_allclose(np.unique(np.round(p[np.abs(p[:, 0] - 0.5) < 1e-9, 1], 12)),
                               [r, 3 * r, 5 * r])
    assert p[:, 0].max() == pytest.approx(1.05 + r, abs=1e-3)  # U-turn apex
    assert p[:, 0].min() == pytest.approx(-0.05 - r, abs=1e-3)
    length = np.linalg.norm(np.diff(p, axis=0), axis=1).sum()
    assert length == pytest.approx(3 * 1.1 + 2 * np.pi * r, rel=2e-3)
    np.testing.assert_array_equal(stroke.poses[:, 3:], np.tile([0.0, 0, -1], (len(p), 1)))
    on = stroke.on_part
    np.testing.assert_array_equal(on, (p[:, 0] >= 0) & (p[:, 0] <= 1.0))


def test_narrow_face_gets_one_straight_pass_and_walls_stop_it_short():
    single = expert.plan_panel(_panel(0.6, 0.08))
    assert single.passes == 1
    np.testing.assert_allclose(single.poses[[0, -1], 0], [-0.05, 0.65])
    np.testing.assert_allclose(single.poses[:, 1], 0.04)
    walled = expert.plan_panel(_panel(0.6, 0.3, overshoot=(False, False)))
    assert walled.on_part.all()
    r = 0.05
    assert walled.poses[:, 0].min() == pytest.approx(expert.WALL_CLEARANCE, abs=1e-3)
    assert walled.poses[:, 0].max() == pytest.approx(0.6 - expert.WALL_CLEARANCE, abs=1e-3)
    assert walled.poses[0, 0] == pytest.approx(expert.WALL_CLEARANCE + r)


def test_corrugated_wall_direction_follows_the_wave_normal():
    part = parts.make_part('containers', 3)
    panel = next(p for p in part.panels if p.corrugation is not None)
    stroke = expert.plan_panel(panel)
    corr = panel.corrugation
    rel = stroke.poses[:, :3] - panel.origin
    axis = panel.u_axis if corr.axis == 0 else panel.v_axis
    c = rel @ axis
    inside = stroke.on_part
    slope = corr.slope(c[inside])
    expected = -(panel.normal[None, :] - slope[:, None] * axis[None, :])
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(stroke.poses[inside, 3:], expected, atol=1e-12)
    assert np.ptp(rel[inside] @ panel.normal) > corr.amplitude  # points follow the wave
