"""Tests of the procedural parts: determinism, watertight meshes, documented size ranges."""
from foldpath_ros.data import expert
from foldpath_ros.data import parts
import numpy as np
import pytest

SEEDS = range(12)


@pytest.mark.parametrize('category', parts.CATEGORIES)
def test_same_seed_same_part_and_different_seeds_differ(category):
    a, b, c = (parts.make_part(category, s) for s in (7, 7, 8))
    np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
    np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
    assert [p.name for p in a.panels] == [p.name for p in b.panels]
    assert a.mesh.vertices.shape != c.mesh.vertices.shape or not np.allclose(
        a.mesh.vertices, c.mesh.vertices)


@pytest.mark.parametrize('category', parts.CATEGORIES)
def test_meshes_are_watertight_modest_and_stand_on_the_floor(category):
    for seed in SEEDS:
        mesh = parts.make_part(category, seed).mesh
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward winding
        assert len(mesh.faces) < 4000
        assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)


def test_cuboid_sizes_lie_in_the_documented_range():
    sizes = np.array([parts.make_part('cuboids', s).mesh.extents for s in range(60)])
    assert sizes.min() >= 0.2 and sizes.max() <= 1.5
    assert sizes.max() - sizes.min() > 1.0  # varied, not one box


@pytest.mark.parametrize('category,low,high', [('cuboids', 5, 5), ('windows', 8, 26),
                                               ('shelves', 13, 29), ('containers', 5, 5)])
def test_path_counts_match_the_documented_ranges(category, low, high):
    counts = [len(parts.make_part(category, s).panels) for s in range(40)]
    assert min(counts) >= low and max(counts) <= high <= expert.MAX_PATHS
    if low != high:
        assert len(set(counts)) >= 4  # the count varies with the geometry


def test_boxes_mesh_of_touching_boxes_has_no_internal_faces():
    # Two unit cubes sharing the face x = 1: a 2 x 1 x 1 block, area 10, volume 2.
    mesh = parts.boxes_mesh([(np.zeros(3), np.ones(3)),
                             (np.array([1.0, 0, 0]), np.array([2.0, 1, 1]))])
    assert mesh.is_watertight
    assert mesh.area == pytest.approx(10.0)
    assert mesh.volume == pytest.approx(2.0)
    # An L of three cubes: area 14, volume 3.
    mesh = parts.boxes_mesh([(np.zeros(3), np.array([2.0, 1, 1])),
                             (np.zeros(3), np.array([1.0, 2, 1]))])
    assert mesh.is_watertight
    assert mesh.area == pytest.approx(14.0)
    assert mesh.volume == pytest.approx(3.0)


def test_window_members_follow_the_drawn_counts():
    for seed in range(10):
        part = parts.make_part('windows', seed)
        m, t = part.dimensions['mullions'], part.dimensions['transoms']
        assert len(part.panels) == 2 * ((2 + m) + (2 + t)) + 4


def test_bad_arguments():
    with pytest.raises(ValueError, match='unknown category'):
        parts.make_part('boats', 0)
    with pytest.raises(ValueError, match='seed'):
        parts.make_part('cuboids', -1)
