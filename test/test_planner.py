"""
The planner core (no ROS): validation, normalisation, selection, ordering, retiming, CLI.

A tiny random-weight checkpoint of the real architecture stands in for a trained model, so
the tests check what the planner does around the network, through properties that hold for
any weights: translation and scale equivariance of the metre mapping, selection by
confidence, the ordering's transit distance recomputed from the returned paths.
"""
import json

from checkpoints import TINY_MODEL, write_tiny_checkpoint
from foldpath_ros import cli
from foldpath_ros.data.parts import make_part
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.execution import RetimeLimits
from foldpath_ros.execution.geometry import NOISE_DEVIATION_SIGMAS
from foldpath_ros.execution.limits import NETWORK_POSITION_SMOOTHING
from foldpath_ros.model.checkpoint import CheckpointError
from foldpath_ros.planner import Plan, PlanInputError, Planner, PlannerSettings
import numpy as np
import pytest


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    """Return the path of a tiny random-weight model (scale 0.5 m)."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp('planner_ckpt'))


@pytest.fixture(scope='module')
def planner(checkpoint):
    """Return a Planner on the tiny checkpoint with threshold 0 (every path)."""
    return Planner.from_checkpoint(checkpoint,
                                   settings=PlannerSettings(confidence_threshold=0.0))


@pytest.fixture(scope='module')
def part():
    """Return a procedural shelf."""
    return make_part('shelves', 2)


@pytest.fixture(scope='module')
def points(part):
    """Return 3000 points sampled on the shelf's surface (metres)."""
    return sample_surface(part.mesh.vertices, part.mesh.faces, 3000, np.random.default_rng(1))


@pytest.fixture(scope='module')
def plan(planner, points):
    """Return the threshold-0 plan of the shelf."""
    return planner.plan(points)


@pytest.mark.parametrize('field,value,message', [
    ('confidence_threshold', 1.5, 'confidence_threshold must be a finite number in'),
    ('confidence_threshold', -0.1, 'confidence_threshold must be a finite number in'),
    ('max_paths', 0, 'max_paths must be an integer'),
    ('num_waypoints', 1, 'num_waypoints must be an integer'),
    ('spray_speed', -0.3, 'spray_speed must be a positive'),
    ('spray_speed', float('nan'), 'spray_speed must be a positive'),
    ('max_jerk', 0.0, 'max_jerk must be a positive'),
    ('control_period', True, 'control_period must be a positive'),
    ('home', (0.0, 1.0), 'home must be 3 finite'),
    ('path_smoothing', -0.01, 'path_smoothing must be'),
    ('path_smoothing', float('inf'), 'path_smoothing must be'),
    ('surface_snap', -0.01, 'surface_snap must be'),
    ('surface_snap', 0.6, 'surface_snap must be'),
    ('surface_directions', -1.0, 'surface_directions must be'),
    ('surface_directions', 90.0, 'surface_directions must be'),
    ('surface_directions', float('nan'), 'surface_directions must be'),
    ('duplicate_overlap', 1.5, 'duplicate_overlap must be'),
    ('retime_workers', -1, 'retime_workers must be an integer'),
    ('retime_workers', 1.5, 'retime_workers must be an integer'),
])
def test_settings_validation(field, value, message):
    """Every bad setting raises ValueError naming the field."""
    with pytest.raises(ValueError, match=message):
        PlannerSettings().replace(**{field: value})


def test_settings_map_to_retime_limits():
    """The retime limits carry the settings' values."""
    limits = PlannerSettings().replace(spray_speed=0.4, max_jerk=15.0, control_period=0.02)\
        .limits
    assert (limits.spray_speed, limits.max_jerk, limits.control_period) == (0.4, 15.0, 0.02)


def test_network_paths_are_retimed_with_position_smoothing():
    """The planner smooths its (network) paths in the retimer; the retimer alone does not."""
    assert PlannerSettings().limits.position_smoothing == NETWORK_POSITION_SMOOTHING > 0
    assert RetimeLimits().position_smoothing == 0.0
    assert PlannerSettings().replace(position_smoothing=0.0).limits.position_smoothing == 0.0
    with pytest.raises(ValueError, match='position_smoothing'):
        PlannerSettings().replace(position_smoothing=-1e-3)


def test_prepare_points_validation(planner, points):
    """Wrong shape, too few finite points and degenerate clouds are refused clearly."""
    with pytest.raises(PlanInputError, match=r'shape \(M, 3\)'):
        planner.prepare_points(points[:, :2])
    with pytest.raises(PlanInputError, match='not a numeric array'):
        planner.prepare_points([['a', 'b', 'c']])
    dirty = points.copy()
    dirty[::2] = np.nan
    kept = planner.prepare_points(dirty)
    np.testing.assert_array_equal(kept.points, points[1::2])
    assert kept.num_input == len(dirty)
    dirty[:2900] = np.inf
    needs = '50 finite points of 3000; the model needs at least 256'
    with pytest.raises(PlanInputError, match=needs):
        planner.prepare_points(dirty)
    with pytest.raises(PlanInputError, match='degenerate'):
        planner.prepare_points(np.ones((1000, 3)))
    with pytest.raises(PlanInputError):
        planner.plan(np.ones((1000, 3)))


def test_prepared_cloud_is_not_prepared_again(planner, points, monkeypatch):
    """A cloud prepared once (the node, on arrival) plans like the raw one, unvalidated."""
    dirty = points.copy()
    dirty[::3] = np.nan
    raw = planner.plan(dirty)
    prepared = planner.prepare_points(dirty)
    calls = []
    monkeypatch.setattr(planner, 'prepare_points', lambda *args: calls.append(args))
    once = planner.plan(prepared)
    assert not calls
    assert once.num_input_points == raw.num_input_points == len(dirty)
    assert once.query_indices.tolist() == raw.query_indices.tolist()
    for path, other in zip(once.paths, raw.paths):
        np.testing.assert_array_equal(path, other)


def test_plan_json_settings_rebuild_the_settings(plan):
    """The plan JSON holds every core setting (retiming limits inline) and nothing ROS-only."""
    settings = json.loads(json.dumps(plan.to_dict()['settings']))
    assert {'confidence_threshold', 'spray_speed', 'control_period', 'max_deviation',
            'path_smoothing', 'retime_workers'} <= set(settings)
    assert not {'nozzle_axis', 'tcp_standoff'} & set(settings)  # the node's, not the plan's
    assert PlannerSettings().replace(**settings) == plan.settings


def test_plan_structure(plan, checkpoint):
    """Counts agree, confidences in [0, 1], poses finite with unit directions, timings."""
    assert isinstance(plan, Plan)
    count = plan.num_paths
    assert 0 < count <= TINY_MODEL['num_queries']
    assert len(plan.trajectories) == len(plan.confidences) == len(plan.query_indices) == count
    assert len(set(plan.query_indices.tolist())) == count
    assert ((plan.confidences >= 0) & (plan.confidences <= 1)).all()
    for path in plan.paths:
        assert path.shape == (TINY_MODEL['test_waypoints'], 6)
        assert np.isfinite(path).all()
        np.testing.assert_allclose(np.linalg.norm(path[:, 3:], axis=1), 1.0, atol=1e-9)
    for stage in ('decode', 'normalise', 'fps', 'network', 'order', 'retime', 'total'):
        assert plan.timings[stage] >= 0.0, stage
    stages = sum(plan.timings[s] for s in ('decode', 'normalise', 'fps', 'network', 'order',
                                           'retime'))
    assert plan.timings['total'] >= stages - 1e-6
    assert plan.scale == 0.5 and len(plan.plan_id) == 12


def test_execution_order_and_transit(plan):
    """Transit = home -> first start + each end -> next start, recomputed from the paths."""
    home = np.zeros(3)
    expected = np.linalg.norm(plan.paths[0][0, :3] - home)
    for before, after in zip(plan.paths, plan.paths[1:]):
        expected += np.linalg.norm(before[-1, :3] - after[0, :3])
    assert plan.transit_distance == pytest.approx(expected, rel=1e-9)
    durations = plan.durations()
    assert plan.cell_time == pytest.approx(durations.sum() + expected / 0.5, rel=1e-9)


def test_trajectories_follow_their_paths(plan):
    """
    Each retimed trajectory starts/ends at its path's ends, within the retimer's limits.

    The deviation bound: ``max_deviation`` plus 3 standard deviations of the smoothing the
    retimer applies (at most the larger of ``position_noise`` and ``position_smoothing``).
    """
    settings = plan.settings
    limits = settings.limits
    bound = limits.max_deviation + NOISE_DEVIATION_SIGMAS * max(limits.position_noise,
                                                                limits.position_smoothing)
    for path, trajectory in zip(plan.paths, plan.trajectories):
        assert np.linalg.norm(trajectory.positions[0] - path[0, :3]) < bound
        assert np.linalg.norm(trajectory.positions[-1] - path[-1, :3]) < bound
        assert trajectory.max_speed <= settings.limits.spray_speed * (1 + 1e-6)
        np.testing.assert_allclose(np.diff(trajectory.t), settings.limits.control_period,
                                   atol=1e-9)


def _by_query(plan):
    return {int(q): path for q, path in zip(plan.query_indices, plan.paths)}


def test_translation_equivariance(planner, points, plan):
    """Shifting the cloud shifts every path by the same offset (centring on the centroid)."""
    offset = np.array([2.0, -1.0, 0.5])
    shifted = planner.plan(points + offset)
    original, moved = _by_query(plan), _by_query(shifted)
    common = set(original) & set(moved)
    assert len(common) >= max(1, plan.num_paths - 1)
    for query in common:
        a, b = original[query], moved[query]
        if not np.allclose(a[0, :3] + offset, b[0, :3], atol=1e-3):
            b = b[::-1]  # the ordering may run it the other way round from elsewhere
        np.testing.assert_allclose(b[:, :3], a[:, :3] + offset, atol=1e-4)
        np.testing.assert_allclose(b[:, 3:], a[:, 3:], atol=1e-4)


def test_scale_factor_maps_back_to_metres(tmp_path, points, plan):
    """
    Same weights, scale 1.0 m and a cloud twice as big: paths twice as big.

    The low-pass and the waypoint spacing are in metres, so they are doubled too (they then
    scale with the geometry).
    """
    doubled_ckpt = write_tiny_checkpoint(tmp_path, name='doubled', scale=1.0)
    settings = plan.settings.replace(path_smoothing=2 * plan.settings.path_smoothing,
                                     waypoint_spacing=2 * plan.settings.waypoint_spacing)
    doubled = Planner.from_checkpoint(doubled_ckpt, settings=settings).plan(points * 2)
    original, bigger = _by_query(plan), _by_query(doubled)
    # A path retimed only after relaxing (smoothed more) is not the scaled original.
    relaxed = {entry['query'] for p in (plan, doubled) for entry in p.extras['relaxed_paths']}
    common = (set(original) & set(bigger)) - relaxed
    assert common
    for query in common:
        a, b = original[query], bigger[query]
        if not np.allclose(2 * a[0, :3], b[0, :3], atol=1e-3):
            b = b[::-1]
        np.testing.assert_allclose(b[:, :3], 2 * a[:, :3], atol=2e-4)


def test_threshold_and_max_paths_select_by_confidence(planner, points, plan):
    """max_paths keeps the most confident; a threshold keeps exactly those above it."""
    values = np.sort(plan.confidences)[::-1]
    top = planner.plan(points, plan.settings.replace(max_paths=2))
    np.testing.assert_allclose(np.sort(top.confidences)[::-1], values[:2], atol=1e-6)
    threshold = float(0.5 * (values[2] + values[3])) if len(values) > 3 else float(values[0])
    above = planner.plan(points, plan.settings.replace(confidence_threshold=threshold))
    assert above.num_paths == int((values >= threshold).sum())
    assert (above.confidences >= threshold).all()
    nothing = planner.plan(points, plan.settings.replace(confidence_threshold=1.0))
    assert nothing.num_paths == 0 and nothing.transit_distance == 0.0


def test_num_waypoints_setting(planner, points):
    """num_waypoints changes T of every path (with waypoint_spacing off)."""
    plan = planner.plan(points, planner.settings.replace(num_waypoints=20, max_paths=2,
                                                         waypoint_spacing=0.0))
    assert {path.shape for path in plan.paths} == {(20, 6)}


def test_large_cloud_is_thinned_deterministically(planner, points):
    """Above max_fps_input the cloud is thinned with a seeded subset: same plan twice."""
    settings = planner.settings.replace(max_fps_input=1000, max_paths=2)
    first, second = planner.plan(points, settings), planner.plan(points, settings)
    assert first.num_paths == second.num_paths
    for a, b in zip(first.paths, second.paths):
        np.testing.assert_array_equal(a, b)


def test_from_checkpoint_errors(tmp_path, checkpoint):
    """Missing checkpoint names the path; unavailable CUDA and unknown devices refused."""
    with pytest.raises(CheckpointError, match='missing.json'):
        Planner.from_checkpoint(tmp_path / 'missing.safetensors')
    with pytest.raises(ValueError, match="device must be 'cpu', 'cuda' or 'auto'"):
        Planner.from_checkpoint(checkpoint, device='tpu')
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match='CUDA is not available'):
            Planner.from_checkpoint(checkpoint, device='cuda')
        assert Planner.from_checkpoint(checkpoint, device='auto').device == 'cpu'


def test_plan_command_writes_json_and_png(tmp_path, checkpoint, part, points, capsys):
    """`foldpath plan` on a mesh (.obj) and on a cloud (.npy) writes JSON, PNG and a table."""
    mesh_path = tmp_path / 'part.obj'
    part.mesh.export(mesh_path)
    cloud_path = tmp_path / 'part.npy'
    np.save(cloud_path, points)
    for source in (mesh_path, cloud_path):
        out, png = tmp_path / f'{source.stem}{source.suffix}.json', tmp_path / 'plan.png'
        code = cli.main(['plan', '--checkpoint', str(checkpoint), '--input', str(source),
                         '--out', str(out), '--png', str(png), '--threshold', '0.0',
                         '--max-paths', '3', '--surface-snap', '0.02',
                         '--ensemble-clouds', '2', '--waypoint-spacing', '0.05'])
        assert code == 0
        document = json.loads(out.read_text())
        assert document['settings']['surface_snap'] == 0.02
        assert document['settings']['waypoint_spacing'] == 0.05
        assert document['settings']['ensemble_clouds'] == 2
        assert document['num_paths'] == len(document['paths']) <= 3
        first = document['paths'][0]
        assert len(first['poses'][0]) == 6 and len(first['trajectory']['t']) > 1
        assert len(first['trajectory']['spraying']) == len(first['trajectory']['t'])
        assert png.stat().st_size > 10_000
        assert 'confidence' in capsys.readouterr().out


def test_plan_command_bad_inputs(tmp_path, checkpoint, capsys):
    """Missing file, wrong array shape and unknown type: exit 1 with the file named."""
    bad = tmp_path / 'flat.npy'
    np.save(bad, np.zeros((10, 2)))
    text = tmp_path / 'part.txt'
    text.write_text('1 2 3\n')
    for source, message in ((tmp_path / 'nope.obj', 'input not found'),
                            (bad, 'expected a numeric (M, 3) array'),
                            (text, "unsupported input type '.txt'")):
        code = cli.main(['plan', '--checkpoint', str(checkpoint), '--input', str(source),
                         '--out', str(tmp_path / 'x.json')])
        error = capsys.readouterr().err
        assert code == 1 and message in error and str(source) in error


def test_parallel_retiming_equals_in_process(planner, points):
    """Two worker processes give the same paths and trajectories as one, in the same order."""
    settings = planner.settings.replace(max_paths=6)
    one = planner.plan(points, settings.replace(retime_workers=1))
    two = planner.plan(points, settings.replace(retime_workers=2))
    assert one.num_paths == two.num_paths >= 2
    np.testing.assert_array_equal(one.query_indices, two.query_indices)
    for a, b in zip(one.trajectories, two.trajectories):
        np.testing.assert_array_equal(a.t, b.t)
        np.testing.assert_allclose(a.positions, b.positions, atol=1e-12)
        # The exact evaluator survives the trip through the worker process.
        np.testing.assert_allclose(b.at(b.t[len(b.t) // 2]), a.at(a.t[len(a.t) // 2]),
                                   atol=1e-12)


def test_a_killed_retime_worker_does_not_lose_the_plan(planner, points):
    """A pool whose worker died: the plan is retimed in-process, the next one gets a new pool."""
    import contextlib
    import os
    import signal

    from foldpath_ros.execution import parallel

    settings = planner.settings.replace(max_paths=4, retime_workers=2)
    reference = planner.plan(points, settings)
    pool = parallel._POOLS[2]
    processes = list(pool._processes.values())
    for process in processes:
        # The pool's manager thread reaps its other workers as soon as it sees one die, so
        # a later one may already be gone: that is the state this test wants.
        with contextlib.suppress(ProcessLookupError):
            os.kill(process.pid, signal.SIGKILL)
    for process in processes:
        process.join(timeout=10)
    plan = planner.plan(points, settings)
    assert plan.num_paths == reference.num_paths
    assert 2 not in parallel._POOLS or parallel._POOLS[2] is not pool
    again = planner.plan(points, settings)
    assert again.num_paths == reference.num_paths and parallel._POOLS[2] is not pool


def test_smoothing_setting_changes_the_paths(planner, points):
    """path_smoothing 0 keeps the network poses; > 0 changes them but keeps T and the ends."""
    settings = planner.settings.replace(max_paths=3)
    raw = planner.plan(points, settings.replace(path_smoothing=0.0))
    smooth = planner.plan(points, settings.replace(path_smoothing=0.05))
    for a, b in zip(raw.paths, smooth.paths):
        assert a.shape == b.shape
        assert np.abs(a - b).max() > 1e-4
        np.testing.assert_allclose(b[[0, -1], :3], a[[0, -1], :3], atol=0.05)


def test_surface_directions_turn_only_the_spray_directions(planner, part):
    """surface_directions > 0 keeps every deposition point and turns directions to the cloud."""
    from foldpath_ros.execution.surface_directions import local_planes
    from foldpath_ros.execution.surface_snap import ScannedSurface

    # the random weights' poses lie anywhere: a dense scan and the widest turn reach some
    points = sample_surface(part.mesh.vertices, part.mesh.faces, 20000,
                            np.random.default_rng(2))
    settings = planner.settings.replace(max_paths=3, path_smoothing=0.0, surface_snap=0.0)
    kept = planner.plan(points, settings)  # surface_directions alone turns, unsnapped
    turned = planner.plan(points, settings.replace(surface_directions=89.0))
    assert len(kept.paths) == len(turned.paths) > 0
    surface = ScannedSurface(points)
    changed = 0
    for a, b in zip(kept.paths, turned.paths):
        np.testing.assert_array_equal(a[:, :3], b[:, :3])
        np.testing.assert_allclose(np.linalg.norm(b[:, 3:], axis=1), 1.0, atol=1e-9)
        moved = np.linalg.norm(a[:, 3:] - b[:, 3:], axis=1) > 1e-9
        normals, _, _ = local_planes(surface.points, surface.tree, b[moved, :3])
        # a turned direction is its plane's normal (either sign)
        np.testing.assert_allclose(np.abs(np.einsum('ij,ij->i', normals, b[moved, 3:])), 1.0,
                                   atol=1e-9)
        changed += int(moved.sum())
    assert changed > 0


# ------------------------------------------------------- issue 14: bad clouds, bounded plans
def test_clouds_far_outside_metres_refused_or_warned(planner, points):
    """A part at 1e30 or 1e38 m is refused; a part in millimetres plans with a units warning."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter('error')  # no numpy RuntimeWarning on absurd values either
        for factor in (1e30, 3e38 / np.abs(points).max()):
            with pytest.raises(PlanInputError, match='not a part in metres'):
                planner.prepare_points(points * factor)
        shifted = points + 1e8
        with pytest.raises(PlanInputError, match='coordinate of 1e\\+08 m'):
            planner.prepare_points(shifted)
    assert planner.size_warning(planner.prepare_points(points)) is None
    millimetres = planner.prepare_points(points * 1000.0)
    warning = planner.size_warning(millimetres)
    kept = millimetres.points
    extent = float(np.linalg.norm(kept - kept.mean(axis=0), axis=1).max())
    assert warning and 'millimetres' in warning and f'{extent:.3g} m' in warning
    tiny = planner.size_warning(planner.prepare_points(points * 0.01))
    assert tiny and 'larger unit' in tiny


def _stroke(offset=0.0, noise=0.0, count=64, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, count)
    positions = np.stack([0.5 * t, np.full(count, offset), np.zeros(count)], axis=1)
    positions += rng.normal(scale=noise, size=positions.shape) if noise else 0.0
    return np.concatenate([positions, np.tile([0.0, 0.0, 1.0], (count, 1))], axis=1)


def test_duplicate_strokes_suppressed_before_retiming():
    """Two predictions of one stroke (reversed, 3 mm noise): the less confident is dropped."""
    from foldpath_ros.execution.plan_retime import suppress_duplicates

    first = _stroke()
    again = _stroke(noise=0.003, seed=1)[::-1]
    neighbour = _stroke(offset=0.08)  # the next raster pass, 8 cm away: kept
    kept, duplicates = suppress_duplicates([first, again, neighbour], 0.02)
    assert kept == [0, 2]
    ((index, of, reason),) = duplicates
    assert (index, of) == (1, 0)
    gap = float(reason.split('mean distance ')[1].split(' mm')[0])
    assert 0.0 < gap < 10.0, reason
    assert suppress_duplicates([first, again, neighbour], 0.0)[0] == [0, 1, 2]


def _raster(passes, width=0.5, length=0.8, x=0.0, spray=(-1.0, 0.0, 0.0)):
    """Return a boustrophedon on the plane x = ``x``: ``passes`` vertical passes, ``width`` m."""
    pieces = []
    for k, y in enumerate((np.arange(passes) + 0.5) * width / passes):
        z = np.linspace(0.0, length, 81)
        pieces.append(np.stack([np.full_like(z, x), np.full_like(z, y),
                                z if k % 2 == 0 else z[::-1]], axis=1))
    positions = np.concatenate(pieces)
    return np.concatenate([positions, np.tile(spray, (len(positions), 1))], axis=1)


def test_two_rasters_of_one_face_are_one_stroke():
    """
    Rasters of one face out of phase (5 vs 6 passes): the overlap test drops the second.

    Its mean distance in arc-length order is far above duplicate_distance.
    """
    from foldpath_ros.execution.plan_retime import suppress_duplicates

    five, six = _raster(5), _raster(6)
    kept, duplicates = suppress_duplicates([five, six], 0.03, overlap=0.5)
    assert kept == [0]
    ((index, of, reason),) = duplicates
    assert (index, of) == (1, 0) and 'duplicate_overlap 0.5' in reason, reason
    share = float(reason.split('%')[0]) / 100.0
    assert 0.5 < share < 1.0, reason
    assert suppress_duplicates([five, six], 0.03, overlap=1.0)[0] == [0, 1]  # test off
    assert suppress_duplicates([five, six], 0.03, overlap=share + 0.01)[0] == [0, 1]


def test_overlap_needs_the_same_spray_side_and_the_same_band():
    """
    A thin board's other side and the neighbouring face's raster are different strokes.

    The other side lies 2 cm away, spraying the other way; the neighbour 0.5 m along.
    """
    from foldpath_ros.execution.plan_retime import suppress_duplicates

    front = _raster(5)
    back = _raster(5, x=0.02, spray=(1.0, 0.0, 0.0))[::-1]
    beside = _raster(5)
    beside[:, 1] += 0.5  # the next face of a wall, 0.5 m along
    kept, duplicates = suppress_duplicates([front, back, beside], 0.03, overlap=0.5)
    assert kept == [0, 1, 2] and not duplicates


@pytest.mark.parametrize('category', ['cuboids', 'windows', 'shelves', 'containers'])
def test_no_expert_path_is_a_duplicate_of_another(category):
    """
    The expert's strokes of generated parts all survive the default duplicate tests.

    So the tests cannot drop a stroke the expert paints (windows: bars a few cm apart).
    """
    from foldpath_ros.data.expert import expert_paths
    from foldpath_ros.execution.plan_retime import suppress_duplicates

    defaults = PlannerSettings()
    for seed in range(3):
        paths = expert_paths(make_part(category, seed))
        kept, duplicates = suppress_duplicates(paths, defaults.duplicate_distance,
                                               defaults.duplicate_overlap)
        assert not duplicates and len(kept) == len(paths), (seed, duplicates)


def test_retime_budgets_bound_the_work_and_say_what_was_cut():
    """A per-path budget cuts a slow path; a plan budget cuts what is left; reasons named."""
    import time

    from foldpath_ros.execution import retime_many, RetimeLimits

    limits = RetimeLimits(control_period=0.01)
    slow = [_stroke(noise=0.004, count=1500, seed=seed) for seed in range(6)]
    started = time.monotonic()
    (cut,) = retime_many(slow[:1], limits, workers=1, path_budget=0.05)
    assert cut.trajectory is None and 'retime_path_budget' in cut.reason
    assert time.monotonic() - started < 5.0
    started = time.monotonic()
    outcomes = retime_many(slow, limits, workers=1, path_budget=30.0, plan_budget=0.3)
    elapsed = time.monotonic() - started
    assert elapsed < 1.5, elapsed
    reasons = [outcome.reason for outcome in outcomes if outcome.trajectory is None]
    assert sum('retime_plan_budget' in reason for reason in reasons) >= 2, reasons


def test_a_refused_path_is_relaxed_rather_than_dropped():
    """A noisy wave the retimer refuses as it comes retimes once smoothed (reported)."""
    from foldpath_ros.execution import retime_many, retime_path, RetimeError, RetimeLimits

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 400)
    positions = np.stack([0.6 * t, 0.05 * np.sin(40 * t), np.zeros_like(t)], axis=1)
    positions += rng.normal(scale=0.002, size=positions.shape)
    path = np.concatenate([positions, np.tile([0.0, 0.0, 1.0], (400, 1))], axis=1)
    limits = RetimeLimits(control_period=0.01)
    with pytest.raises(RetimeError):
        retime_path(path, limits)
    (outcome,) = retime_many([path], limits, relax_sigma=0.03)
    assert outcome.trajectory is not None and 'smoothed 30 mm' in outcome.relaxed
    assert np.abs(outcome.path - path).max() > 1e-3  # the trajectory follows the relaxed path
    (refused,) = retime_many([path], limits)
    assert refused.trajectory is None and 'no trajectory within the limits' in refused.reason


def test_plan_reports_every_dropped_query(planner, points):
    """Dropped queries (duplicates, retiming) are listed with reasons, never executed."""
    loose = planner.plan(points, planner.settings.replace(duplicate_distance=1.0))
    dropped = loose.extras['dropped_paths']
    assert dropped and all(entry['reason'].startswith('duplicate of query') for entry in dropped)
    executed = {int(q) for q in loose.query_indices}
    assert not executed & {entry['query'] for entry in dropped}
    assert loose.num_paths + len(dropped) == planner.plan(points).num_paths + len(
        planner.plan(points).extras['dropped_paths'])


def test_model_file_errors_name_the_file(tmp_path, checkpoint):
    """A .pt path, missing weights, missing config: each says which file and what is wrong."""
    torch_file = tmp_path / 'model.pt'
    torch_file.write_bytes(b'not really')
    with pytest.raises(CheckpointError, match=r"model.pt: '\.pt' is not a supported model format"):
        Planner.from_checkpoint(torch_file)
    lonely = tmp_path / 'lonely.json'
    lonely.write_text(checkpoint.with_suffix('.json').read_text())
    with pytest.raises(CheckpointError, match=r'model weights .*lonely\.safetensors not found'):
        Planner.from_checkpoint(lonely)
    weights = tmp_path / 'nojson.safetensors'
    weights.write_bytes(checkpoint.read_bytes())
    with pytest.raises(CheckpointError, match=r'config .*nojson\.json is missing'):
        Planner.from_checkpoint(weights)


def test_a_path_whose_spray_direction_flips_is_split_not_dropped():
    """Two faces in one prediction (direction +z, then -z): retimed as two strokes."""
    from foldpath_ros.execution.plan_retime import order_and_retime, split_at_flips
    from foldpath_ros.execution import retime_path

    path = _stroke(count=80)
    path[40:, 5] = -1.0  # the second half sprays the other face
    with pytest.raises(ValueError, match='spray direction turns 180 deg'):
        retime_path(path)
    pieces = split_at_flips(path, np.radians(135.0))
    assert [len(piece) for piece in pieces] == [40, 40]
    settings = PlannerSettings().replace(control_period=0.01)
    other = _stroke(offset=0.1)
    result = order_and_retime([other, path], [0, 1], settings, workers=1)
    assert sorted(result.origins.tolist()) == [0, 1, 1] and result.split == [(1, 2)]
    assert not result.dropped and all(t is not None for t in result.trajectories)
    for piece in result.paths:
        assert np.ptp(piece[:, 5]) == 0.0  # each piece sprays one face
    expected = np.linalg.norm(result.paths[0][0, :3] - np.zeros(3)) + sum(
        np.linalg.norm(a[-1, :3] - b[0, :3]) for a, b in zip(result.paths, result.paths[1:]))
    assert result.transit == pytest.approx(expected)


def test_a_path_refused_one_way_is_turned_round_in_its_place(saved_path):
    """A network raster the retimer refuses as the order runs it retimes the other way round."""
    from foldpath_ros.execution import retime_path, RetimeError
    from foldpath_ros.execution.ordering import order_paths
    from foldpath_ros.execution.plan_retime import order_and_retime

    path = saved_path('shelves_raster_one_way')  # test/fixtures/README.md
    # home at its start, so the order runs it the way it was predicted, then a short stroke
    # beyond its end; no relaxed retry
    stroke = _stroke(count=40)
    stroke[:, :3] += path[-1, :3] + np.array([0.0, 0.0, -0.3]) - stroke[0, :3]
    settings = PlannerSettings().replace(home=tuple(path[0, :3]), relax_retime=False,
                                         retime_plan_budget=0.0, retime_path_budget=0.0)
    with pytest.raises(RetimeError):
        retime_path(path, settings.limits)
    order = order_paths([path, stroke], home=settings.home)
    planned = [(int(i), bool(flip)) for i, flip in zip(order.indices, order.reversed)]
    assert (0, False) in planned  # the order runs the raster as predicted
    result = order_and_retime([path, stroke], [0, 1], settings, workers=1)
    assert not result.dropped and result.relaxed == [(0, 'the other way round')]
    # the raster turned round in its place; the stroke as the order had it
    assert list(zip(result.indices.tolist(), result.flipped.tolist())) == [
        (i, not flip) if i == 0 else (i, flip) for i, flip in planned]
    np.testing.assert_array_equal(result.paths[planned.index((0, False))], path[::-1])
    assert all(trajectory is not None for trajectory in result.trajectories)
    ends = [np.asarray(settings.home)] + [piece[-1, :3] for piece in result.paths[:-1]]
    expected = sum(np.linalg.norm(piece[0, :3] - end) for piece, end in zip(result.paths, ends))
    assert result.transit == pytest.approx(expected)


def test_a_path_refused_both_ways_is_dropped_with_both_reasons_and_its_spare_tried(saved_path):
    """Refused as it comes either way round: dropped with both reasons, its duplicate tried."""
    from foldpath_ros.execution.plan_retime import order_and_retime

    # The last-resort raster (test/fixtures/README.md) and its mirror image through the plane
    # across its end, joined there: run backwards, the path is (to 1 cm) its own mirror image,
    # so turning it round does not help.
    raster = saved_path('shelves_raster_last_resort')
    normal = raster[-1, :3] - raster[-2, :3]
    normal /= np.linalg.norm(normal)
    mirrored = raster[::-1].copy()
    mirrored[:, :3] -= 2 * ((mirrored[:, :3] - raster[-1, :3]) @ normal)[:, None] * normal
    mirrored[:, 3:] -= 2 * (mirrored[:, 3:] @ normal)[:, None] * normal
    path = np.concatenate([raster, mirrored[1:]])
    spare = _stroke(count=40)
    settings = PlannerSettings().replace(home=tuple(path[0, :3]), relax_retime=False,
                                         retime_plan_budget=0.0, retime_path_budget=0.0)
    result = order_and_retime([path, spare], [0], settings, workers=1, alternates={0: [1]})
    ((dropped, reason),) = result.dropped
    assert dropped == 0 and reason.startswith('no trajectory within the limits')
    assert '; the other way round: no trajectory within the limits' in reason
    assert result.promoted == [1] and result.indices.tolist() == [1]
    assert result.trajectories[0] is not None and not result.relaxed


def test_the_relaxed_retries_come_before_turning_a_path_round(saved_path):
    """A raster refused as it comes takes the last resort in its direction; unrelaxed, turned."""
    from foldpath_ros.execution.plan_retime import order_and_retime

    path = saved_path('shelves_raster_last_resort')  # test/fixtures/README.md
    settings = PlannerSettings().replace(home=tuple(path[0, :3]), retime_plan_budget=0.0,
                                         retime_path_budget=0.0)
    result = order_and_retime([path], [0], settings, workers=1)
    assert not result.dropped and result.flipped.tolist() == [False]
    ((query, note),) = result.relaxed
    assert query == 0 and note.endswith('max_deviation 20 mm, last resort')
    assert result.trajectories[0].path_length > 17.0
    strict = order_and_retime([path], [0], settings.replace(relax_retime=False), workers=1)
    assert not strict.dropped and strict.flipped.tolist() == [True]
    assert strict.relaxed == [(0, 'the other way round')]
    np.testing.assert_allclose(strict.trajectories[0].positions[0], path[-1, :3], atol=0.02)
