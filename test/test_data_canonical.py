"""
Canonical yaw (foldpath_ros.data.canonical): the same part at any yaw lands in one pose.

Measured on real procedural parts and their surface samples: the procedural generator builds
its parts in the canonical pose, an asymmetric part (a shelf) turns back to it from any yaw,
a symmetric one (a box) to it or to a symmetry of it, and noise or a one-sided scan keeps the
axes. The planner test runs a real checkpoint marked as trained in the canonical pose.
"""
import math

from checkpoints import write_tiny_checkpoint
from foldpath_ros.data import canonical
from foldpath_ros.data.parts import CATEGORIES, make_part
from foldpath_ros.data.streaming import make_item
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.planner import Planner, PlannerSettings
import numpy as np
import pytest


def _cloud(category, seed, count=2048, rng_seed=0):
    part = make_part(category, seed)
    points = sample_surface(part.mesh.vertices, part.mesh.faces, count,
                            np.random.default_rng(rng_seed))
    return points - points.mean(axis=0)


def _turned(points, degrees):
    return points @ canonical.rotation_z(math.radians(degrees)).T


def _residual_deg(points, degrees):
    """Return the total yaw (input turn + canonical yaw) in degrees, wrapped to (-180, 180]."""
    total = degrees + math.degrees(canonical.canonical_yaw(_turned(points, degrees)))
    return (total + 180.0) % 360.0 - 180.0


def _off_multiple(value, period):
    """Return the distance in degrees of ``value`` from the nearest multiple of ``period``."""
    return abs((value + period / 2.0) % period - period / 2.0)


@pytest.mark.parametrize('category', CATEGORIES)
def test_procedural_parts_are_built_in_the_canonical_pose(category):
    """Training parts are left as generated (so the expert's conventions keep one frame)."""
    for seed in range(8):
        item = make_item(category, seed, 2048, 1.0, centre='surface')
        assert abs(math.degrees(canonical.canonical_yaw(item['points']))) < 0.5, seed


@pytest.mark.parametrize('seed', [0, 2, 5])
def test_an_asymmetric_part_turns_back_from_any_yaw(seed):
    """A shelf (open front, back panel) returns to its own pose: the total turn is 0."""
    points = _cloud('shelves', seed)
    for degrees in (0.0, 17.0, 90.0, 135.0, 180.0, 233.0, 301.0):
        assert abs(_residual_deg(points, degrees)) < 0.5, degrees


@pytest.mark.parametrize('category,seed', [('cuboids', 1), ('cuboids', 4), ('containers', 3),
                                           ('windows', 2)])
def test_a_symmetric_part_turns_back_up_to_its_symmetry(category, seed):
    """A box-like part returns to its pose or to the pose turned by 180° (the same footprint)."""
    points = _cloud(category, seed)
    for degrees in (0.0, 33.0, 90.0, 150.0, 212.0, 275.0):
        assert _off_multiple(_residual_deg(points, degrees), 180.0) < 0.5, degrees
    canon = _turned(points, math.degrees(canonical.canonical_yaw(points)))
    extent = np.ptp(canon, axis=0)
    assert extent[0] >= extent[1]  # the longer side along x


def test_a_square_footprint_gets_edge_aligned_axes():
    """A cube's axes are ambiguous by 90°: any pick is edge-aligned, the cloud keeps its size."""
    rng = np.random.default_rng(3)
    cube = rng.uniform(-0.3, 0.3, size=(3000, 3))
    faces = rng.integers(0, 3, size=3000)
    cube[np.arange(3000), faces] = np.sign(rng.normal(size=3000)) * 0.3  # points on the faces
    for degrees in (0.0, 20.0, 45.0, 71.0, 160.0):
        residual = _residual_deg(cube, degrees)
        assert _off_multiple(residual, 90.0) < 0.5, degrees
        canon = _turned(_turned(cube, degrees), residual - degrees)
        np.testing.assert_allclose(np.ptp(canon[:, :2], axis=0), [0.6, 0.6], atol=0.01)


def test_scanner_noise_and_a_one_sided_view_keep_the_yaw():
    """3 mm noise keeps a shelf's full yaw; the faces seen from one side keep a box's axes."""
    rng = np.random.default_rng(7)
    shelf = _cloud('shelves', 3, count=6000)
    noisy = shelf + rng.normal(scale=0.003, size=shelf.shape)
    for degrees in (0.0, 50.0, 200.0):
        assert abs(_residual_deg(noisy, degrees)) < 1.0, degrees
    box = _cloud('cuboids', 6, count=6000)
    seen = box[box[:, 1] < 0.02]  # the front, and the halves of the sides and top facing it
    seen = seen + rng.normal(scale=0.003, size=seen.shape)
    for degrees in (0.0, 25.0, 110.0, 250.0):
        assert _off_multiple(_residual_deg(seen, degrees), 90.0) < 1.0, degrees


def test_degenerate_footprints_and_bad_input():
    """A flat vertical sheet uses its line; a vertical line gives 0; bad arrays are refused."""
    rng = np.random.default_rng(0)
    sheet = np.stack([rng.uniform(-1, 1, 500), np.zeros(500), rng.uniform(0, 1, 500)], axis=1)
    sheet = _turned(sheet, 30.0)
    assert _off_multiple(30.0 + math.degrees(canonical.canonical_yaw(sheet)), 180.0) < 1e-6
    line = np.stack([np.zeros(50), np.zeros(50), np.linspace(0, 1, 50)], axis=1)
    assert canonical.canonical_yaw(line) == 0.0
    with pytest.raises(ValueError, match='shape'):
        canonical.canonical_yaw(np.zeros((10, 2)))
    with pytest.raises(ValueError, match='finite'):
        canonical.canonical_yaw(np.full((10, 3), np.nan))


def test_item_round_trip():
    """to_canonical turns the cloud and the paths alike; from_canonical turns paths back."""
    item = make_item('shelves', 4, 1024, 1.0, centre='surface')
    turned = dict(item)
    rotation = canonical.rotation_z(math.radians(123.0))
    turned['points'] = canonical.rotate_poses(item['points'], rotation)
    turned['paths'] = [canonical.rotate_poses(p, rotation) for p in item['paths']]
    canon = canonical.to_canonical(turned)
    np.testing.assert_allclose(canon['points'], item['points'], atol=1e-5)
    for a, b in zip(canon['paths'], item['paths']):
        np.testing.assert_allclose(a, b, atol=1e-5)
    for a, b in zip(canon['paths'], turned['paths']):
        np.testing.assert_allclose(canonical.from_canonical(a, canon['rotation']), b, atol=1e-5)


@pytest.fixture(scope='module')
def canonical_planner(tmp_path_factory):
    """Return a Planner on a tiny random-weight checkpoint trained (marked) canonical."""
    path = write_tiny_checkpoint(tmp_path_factory.mktemp('canonical_ckpt'), seed=3,
                                 train_config={'canonical_pose': True, 'centre': 'surface'})
    # generous retiming budgets: the random weights' paths are squiggles, and the test
    # compares geometry, not how fast a loaded machine retimes them
    settings = PlannerSettings(confidence_threshold=0.0, max_paths=4, retime_path_budget=60.0,
                               retime_plan_budget=120.0)
    return Planner.from_checkpoint(path, settings=settings)


def _match(paths_a, paths_b):
    """Return the largest distance (m) from a path of ``paths_a`` to its twin in ``paths_b``."""
    worst = 0.0
    for a in paths_a:
        best = math.inf
        for b in paths_b:
            for candidate in (b, b[::-1]):
                if len(candidate) == len(a):
                    best = min(best, float(np.abs(candidate[:, :3] - a[:, :3]).max()))
        worst = max(worst, best)
    return worst


def test_planner_paths_turn_with_the_part(canonical_planner):
    """The same shelf at 0° and at 70°: the 70° plan is the 0° plan turned by 70° (2 mm)."""
    points = _cloud('shelves', 2, count=4000) + np.array([0.4, -0.2, 0.0])
    plan = canonical_planner.plan(points)
    assert plan.num_paths > 0
    rotation = canonical.rotation_z(math.radians(70.0))
    turned = canonical_planner.plan(points @ rotation.T)
    assert turned.num_paths == plan.num_paths
    expected = [canonical.rotate_poses(p, rotation) for p in plan.paths]
    assert _match(turned.paths, expected) < 2e-3
    assert abs(plan.extras['canonical_yaw_deg']) < 0.5
    assert abs(((turned.extras['canonical_yaw_deg'] + 70.0 + 180.0) % 360.0) - 180.0) < 0.5


def test_planner_plans_a_square_footprint(canonical_planner):
    """A cube (no preferred axis) still gets a complete, finite plan."""
    rng = np.random.default_rng(5)
    cube = rng.uniform(-0.3, 0.3, size=(4000, 3))
    cube[np.arange(4000), rng.integers(0, 3, size=4000)] = \
        np.sign(rng.normal(size=4000)) * 0.3
    plan = canonical_planner.plan(_turned(cube, 37.0))
    assert plan.num_paths > 0
    assert all(np.isfinite(p).all() for p in plan.paths)
    assert _off_multiple(plan.extras['canonical_yaw_deg'] + 37.0, 90.0) < 0.5
