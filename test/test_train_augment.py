"""Tests that training augmentations keep expert paths valid on the transformed part."""
import math

from foldpath_ros.train.augment import augment_item, AugmentConfig, mirror, rotate_z, scale
import numpy as np
import pytest
import trimesh


def box_item():
    """Return a real box mesh and an item with one raster path on its +x face."""
    mesh = trimesh.creation.box(extents=(0.4, 0.6, 0.3))
    points = trimesh.sample.sample_surface(mesh, 256, seed=1)[0]
    ys = np.linspace(-0.25, 0.25, 6)
    zs = np.where(np.arange(6) % 2 == 0, -0.1, 0.1)
    positions = np.stack([np.full(6, 0.2), ys, zs], axis=1)
    directions = np.tile([-1.0, 0.0, 0.0], (6, 1))  # gun -> surface: into the +x face
    path = np.concatenate([positions, directions], axis=1).astype(np.float32)
    item = {'points': np.asarray(points, dtype=np.float32), 'paths': [path],
            'category': 'cuboids', 'name': 'box', 'centre': np.zeros(3), 'scale': 1.0}
    return mesh, item


def assert_valid_on(mesh, item):
    """Every deposition point on the surface, every direction into the nearest face."""
    path = item['paths'][0]
    closest, distance, triangle = trimesh.proximity.closest_point(mesh, path[:, :3])
    assert distance.max() < 1e-5
    normals = mesh.face_normals[triangle]
    assert np.allclose(np.einsum('ij,ij->i', normals, path[:, 3:]), -1.0, atol=1e-5)
    assert np.allclose(np.linalg.norm(path[:, 3:], axis=1), 1.0, atol=1e-6)
    assert trimesh.proximity.closest_point(mesh, item['points'])[1].max() < 1e-5


def test_rotation_about_z_keeps_paths_on_the_rotated_part():
    mesh, item = box_item()
    angle = 0.7
    rotated = rotate_z(item, angle)
    transform = trimesh.transformations.rotation_matrix(angle, [0, 0, 1])
    assert_valid_on(mesh.copy().apply_transform(transform), rotated)
    assert np.allclose(rotated['paths'][0][:, 2], item['paths'][0][:, 2])  # z untouched


def test_mirror_negates_axis_in_positions_and_directions_order_kept():
    mesh, item = box_item()
    mirrored = mirror(item, 0)
    path, original = mirrored['paths'][0], item['paths'][0]
    assert np.allclose(path[:, 0], -original[:, 0]) and np.allclose(path[:, 3], -original[:, 3])
    assert np.allclose(path[:, [1, 2, 4, 5]], original[:, [1, 2, 4, 5]])
    reflection = np.diag([-1.0, 1.0, 1.0, 1.0])
    reflected = mesh.copy().apply_transform(reflection)
    reflected.invert() if reflected.volume < 0 else None
    assert_valid_on(reflected, mirrored)
    with pytest.raises(ValueError, match='axis'):
        mirror(item, 2)


def test_scale_scales_positions_not_directions():
    mesh, item = box_item()
    scaled = scale(item, 1.04)
    assert np.allclose(scaled['paths'][0][:, :3], 1.04 * item['paths'][0][:, :3], atol=1e-6)
    assert np.allclose(scaled['paths'][0][:, 3:], item['paths'][0][:, 3:])
    assert_valid_on(mesh.copy().apply_scale(1.04), scaled)
    with pytest.raises(ValueError, match='factor'):
        scale(item, 0.0)


def test_augment_item_is_a_pure_function_of_the_rng_and_valid():
    mesh, item = box_item()
    config = AugmentConfig(rotate_z=True, mirror_probability=0.5, scale_range=(0.95, 1.05))
    first = augment_item(item, config, np.random.default_rng(5))
    second = augment_item(item, config, np.random.default_rng(5))
    assert np.array_equal(first['points'], second['points'])
    assert np.array_equal(first['paths'][0], second['paths'][0])
    assert not np.allclose(first['points'], item['points'])
    # Recover the linear map from the path and check the augmented part stays valid under it.
    matrix = np.linalg.lstsq(item['points'].astype(np.float64),
                             first['points'].astype(np.float64), rcond=None)[0].T
    factor = abs(np.linalg.det(matrix)) ** (1 / 3)
    assert 0.95 <= factor <= 1.05
    assert np.allclose(matrix[2], [0, 0, matrix[2, 2]], atol=1e-5)  # z stays vertical
    transform = np.eye(4)
    transform[:3, :3] = matrix
    moved = mesh.copy().apply_transform(transform)
    if moved.volume < 0:
        moved.invert()
    assert_valid_on(moved, first)
    assert item['paths'][0][0, 0] == pytest.approx(0.2)  # the input is not modified


def test_bad_augment_config_is_refused():
    with pytest.raises(ValueError, match='scale_range'):
        AugmentConfig(scale_range=(1.2, 1.1))
    with pytest.raises(ValueError, match='mirror_probability'):
        AugmentConfig(mirror_probability=2.0)
    assert not AugmentConfig(rotate_z=False, mirror_probability=0.0,
                             scale_range=(1.0, 1.0)).enabled
    assert math.isclose(AugmentConfig().scale_range[1], 1.05)
