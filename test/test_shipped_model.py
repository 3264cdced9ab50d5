"""
Regression test of the shipped model on three fixed procedural parts.

Loads the shipped general model ``models/foldpath_small.safetensors`` and the shipped model
set ``models/foldpath_small.set.json`` (the node's default: per-category models and their
selector) through the pure planner core, plans the three parts of
``scripts/record_quality_floor.py`` (a cuboid, a window and a shelf from the gen-data test
seeds) with each, and checks the output shapes and the quality floor recorded beside it
(``foldpath_small.floor.json``, ``foldpath_small.set.floor.json``): a change that breaks a
model, the planner or the metric cannot land silently, and a new model cannot land with an old
floor (the floor file names the checkpoint's sha256).

The models are shipped, so a missing model or floor file FAILS. For development only,
``FOLDPATH_TEST_MODEL=/path/X.safetensors`` (or ``X.set.json``) points the test at another
checkpoint instead of both (its floor file is ``X.floor.json`` beside it, written by the
record script).
"""
import importlib.util
import json
import os
from pathlib import Path
import re

from foldpath_ros.data.normalize import Normalization
from foldpath_ros.data.sampling import resample_path
from foldpath_ros.model.checkpoint import checkpoint_paths
from foldpath_ros.model.model_set import is_model_set
from foldpath_ros.planner import SHIPPED_MODEL, SHIPPED_MODEL_SET
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED_PATH = REPO / 'models' / SHIPPED_MODEL
SHIPPED_SET = REPO / 'models' / SHIPPED_MODEL_SET
MODEL_ENV = 'FOLDPATH_TEST_MODEL'
RECORD_SCRIPT = REPO / 'scripts' / 'record_quality_floor.py'


def _load_recorder():
    spec = importlib.util.spec_from_file_location('record_quality_floor', RECORD_SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


recorder = _load_recorder()
PART_IDS = [f'{category}-{seed}' for category, seed in recorder.REGRESSION_PARTS]


def model_paths():
    """Return the checkpoints under test: the shipped two unless ``FOLDPATH_TEST_MODEL``."""
    override = os.environ.get(MODEL_ENV)
    return [Path(override)] if override else [SHIPPED_PATH, SHIPPED_SET]


def _record_command(path):
    return (f'python scripts/record_quality_floor.py --checkpoint {path} '
            f'--out {recorder.floor_path_for(path)}')


@pytest.fixture(scope='module', params=model_paths(), ids=lambda path: path.name)
def model_file(request):
    """Return the checkpoint path; fail (not skip) when the shipped model is missing."""
    path = request.param
    config = path if is_model_set(path) else checkpoint_paths(path)[1]
    if not path.is_file() or not config.is_file():
        pytest.fail(f'{path} (+ {config.name}) not found: the shipped model must be in '
                    f'models/ (train it per issue 8 and commit it with its floor file; '
                    f'{MODEL_ENV} overrides the path for development only)')
    return path


@pytest.fixture(scope='module')
def floor_document(model_file):
    """Return the parsed floor file beside the checkpoint; fail when it is missing."""
    path = recorder.floor_path_for(model_file)
    if not path.is_file():
        pytest.fail(f'{path} not found: record the quality floor of {model_file.name} with '
                    f'`{_record_command(model_file)}` and commit it')
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        pytest.fail(f'{path}: not valid JSON ({error})')


@pytest.fixture(scope='module')
def planner(model_file):
    """Return the CPU planner of the checkpoint under test."""
    return recorder.load_planner(model_file)


@pytest.fixture(scope='module')
def measurements(planner):
    """Plan the regression parts once; ``{(category, seed): (plan, record)}``."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the record script's thread count: the same float sums
    try:
        yield {(category, seed): recorder.measure_part(planner, category, seed)
               for category, seed in recorder.REGRESSION_PARTS}
    finally:
        torch.set_num_threads(threads)


def _sample_record(floor_document, category, seed):
    for sample in floor_document['samples']:
        if sample['category'] == category and sample['seed'] == seed:
            return sample
    pytest.fail(f'floor file has no sample for {category} seed {seed}')


def test_default_model_is_the_shipped_one():
    """Without the development override the test loads the shipped model and model set."""
    assert SHIPPED_PATH == REPO / 'models' / 'foldpath_small.safetensors'
    assert SHIPPED_SET == REPO / 'models' / 'foldpath_small.set.json'
    if MODEL_ENV not in os.environ:
        assert model_paths() == [SHIPPED_PATH, SHIPPED_SET]
    assert recorder.floor_path_for(SHIPPED_PATH) == REPO / 'models' / 'foldpath_small.floor.json'
    assert recorder.floor_path_for(SHIPPED_SET) == (
        REPO / 'models' / 'foldpath_small.set.floor.json')


def test_floor_file_belongs_to_this_checkpoint(model_file, floor_document):
    """The floor names this checkpoint's sha256 and the exact parts and settings measured."""
    hashes = recorder.checkpoint_hashes(model_file)
    command = _record_command(model_file)
    assert floor_document.get('format') == recorder.FLOOR_FORMAT
    assert floor_document.get('checkpoint_sha256') == hashes['checkpoint_sha256'], (
        f'the floor file was recorded for another {model_file.name}; re-record: `{command}`')
    assert floor_document.get('config_sha256') == hashes['config_sha256'], (
        f'the floor file was recorded for other configs of {model_file.name}; '
        f're-record: `{command}`')
    assert [tuple(part) for part in floor_document['parts']] == \
        list(recorder.REGRESSION_PARTS)
    assert floor_document['cloud_points'] == recorder.CLOUD_POINTS
    assert floor_document['confidence_threshold'] == \
        recorder.PLANNER_SETTINGS.confidence_threshold
    assert floor_document['max_paths'] == recorder.PLANNER_SETTINGS.max_paths
    margin = floor_document['margin']
    assert margin >= 0
    for sample in floor_document['samples']:
        assert 0.0 <= sample['matched_fscore'] <= 1.0
        assert sample['floor'] == pytest.approx(max(0.0, sample['matched_fscore'] - margin))


def test_regression_seeds_are_not_training_seeds(planner):
    """The recorded training seed ranges of every model (a set's members) exclude the parts."""
    for metadata in recorder.planner_metadata(planner):
        recorder.check_not_training_seeds(metadata)


def _independent_confidences(planner, cloud, settings, model):
    """
    Re-run normalise + FPS + ``model``'s confidence head by hand: ``(centre, conf (N,))``.

    With ``settings.ensemble_clouds`` K > 1 the mean over K samplings: the farthest points of
    the whole cloud, then of the seeded random halves the planner draws.
    """
    import torch

    from foldpath_ros.model.pointnet2 import farthest_point_sample

    centre = cloud.mean(axis=0)  # (3,)
    normalised = ((cloud - centre) / planner.normalization_scale).astype(np.float32)  # (M, 3)
    count, wanted = len(normalised), settings.input_points
    confidences = []
    with torch.inference_mode():
        for member in range(settings.ensemble_clouds):
            rows = np.arange(count) if member == 0 else np.sort(np.random.default_rng(
                [count, member]).choice(count, max(wanted, count // 2), replace=False))
            points = torch.from_numpy(normalised[rows]).unsqueeze(0)  # (1, H, 3)
            picked = farthest_point_sample(points, wanted)  # (1, P)
            sampled = points[0, picked[0]].unsqueeze(0)  # (1, P, 3)
            confidences.append(model.confidence_head(model.prototypes(sampled)).sigmoid()[0])
    return centre, torch.stack(confidences).mean(0).double().numpy()


@pytest.mark.slow
@pytest.mark.parametrize('category, seed', recorder.REGRESSION_PARTS, ids=PART_IDS)
def test_plan_shapes_and_selection(planner, measurements, category, seed):
    """Ordered (T, 6) finite paths, unit directions, confident top-k queries, trajectories."""
    plan, record = measurements[(category, seed)]
    settings = plan.settings
    steps = planner.config.test_waypoints
    assert settings.num_waypoints == steps
    k = plan.num_paths
    assert k >= 0 and len(plan.trajectories) == k and len(plan.confidences) == k
    assert len(plan.query_indices) == k == len(plan.was_reversed)
    assert len({int(q) for q in plan.query_indices}) == k
    for path in plan.paths:  # more rows where the low-pass splined coarse poses
        assert path.ndim == 2 and path.shape[1] == 6 and len(path) >= steps
        assert np.all(np.isfinite(path))
        np.testing.assert_allclose(np.linalg.norm(path[:, 3:], axis=1), 1.0, atol=1e-6)
    confidences = np.asarray(plan.confidences)
    assert np.all((confidences >= settings.confidence_threshold) & (confidences <= 1.0))

    # Selection policy: the kept queries are the confident ones, most confident first, at
    # most max_paths, less those no trajectory fits; confidences are the network's.
    _, cloud, _ = recorder.regression_sample(category, seed)
    if planner.model_set is not None:  # the set's selector names each part's own category
        assert plan.extras['model'] == record['model'] == category, plan.extras['model_choice']
        model = planner.model_set.model(category)
    else:
        assert plan.extras['model'] == record['model'] == 'general'
        model = planner.model
    centre, network = _independent_confidences(planner, cloud, settings, model)
    np.testing.assert_allclose(plan.centre, centre, rtol=0, atol=1e-9)
    confident = np.flatnonzero(network >= settings.confidence_threshold)
    expected = confident[np.argsort(-network[confident], kind='stable')][:settings.max_paths]
    unretimed = {int(m.group(1)) for m in (re.match(r'query (\d+):', line) for line in
                                           plan.extras.get('unretimed_paths', [])) if m}
    assert {int(q) for q in plan.query_indices} | unretimed == set(expected.tolist())
    np.testing.assert_allclose(confidences, network[plan.query_indices], atol=1e-5)

    period = settings.limits.control_period
    for path, trajectory in zip(plan.paths, plan.trajectories):
        times = np.asarray(trajectory.t)
        assert times[0] == 0.0 and np.all(np.diff(times) > 0)
        np.testing.assert_allclose(np.diff(times), period, rtol=1e-6)
        assert trajectory.duration > 0 and times[-1] >= trajectory.duration - 1e-9
        assert trajectory.positions.shape == (len(times), 3)
        assert np.all(np.isfinite(trajectory.positions))
        np.testing.assert_allclose(np.linalg.norm(trajectory.directions, axis=1), 1.0,
                                   atol=1e-6)
        assert trajectory.spraying.shape == times.shape
        assert trajectory.max_speed <= settings.limits.spray_speed * (1 + 1e-3)
    assert record['num_paths'] == k and record['trajectories'] == k


@pytest.mark.slow
@pytest.mark.parametrize('category, seed', recorder.REGRESSION_PARTS, ids=PART_IDS)
def test_quality_at_least_recorded_floor(measurements, floor_document, category, seed):
    """The matched F-score of each part reaches the floor recorded for this checkpoint."""
    _, record = measurements[(category, seed)]
    recorded = _sample_record(floor_document, category, seed)
    assert record['gt_paths'] == recorded['gt_paths']
    assert record['model'] == recorded['model'], 'another model of the set planned this part'
    assert record['matched_fscore'] >= recorded['floor'], (
        f"{record['name']}: matched F-score {record['matched_fscore']:.4f} fell below its "
        f"floor {recorded['floor']:.4f} (recorded {recorded['matched_fscore']:.4f}, "
        f"{recorded['num_paths']} paths; now {record['num_paths']} paths); "
        f"per GT path now: {record['per_gt_fscore']}")


# The quality figure itself, on hand-made predictions with known answers (no model needed).

def _windows_part():
    part, _, gt_paths = recorder.regression_sample('windows', 19)
    return part, gt_paths, Normalization.for_mesh(part.mesh.vertices, 1.0)


def _resampled(paths, steps=384):
    s = np.linspace(-1.0, 1.0, steps)
    return [resample_path(path, s) for path in paths]


def test_quality_figure_of_the_expert_paths_is_one():
    """Expert paths resampled at T=384 (in either direction) score F = 1 on every GT path."""
    _, gt_paths, normalization = _windows_part()
    predictions = _resampled(gt_paths)
    predictions[::2] = [path[::-1] for path in predictions[::2]]
    per_gt, scores = recorder.matched_fscores(predictions, gt_paths, normalization)
    assert scores.shape == (len(gt_paths), len(gt_paths))
    np.testing.assert_allclose(per_gt, 1.0)


def test_quality_figure_counts_unmatched_gt_as_zero():
    """With the first k expert paths only, one-to-one matching gives exactly k / G."""
    _, gt_paths, normalization = _windows_part()
    k = 7
    per_gt, _ = recorder.matched_fscores(_resampled(gt_paths[:k]), gt_paths, normalization)
    assert per_gt.mean() == pytest.approx(k / len(gt_paths))
    per_gt, scores = recorder.matched_fscores([], gt_paths, normalization)
    assert scores.shape == (0, len(gt_paths)) and np.all(per_gt == 0)
    # One path repeated cannot be matched to several GT paths.
    per_gt, _ = recorder.matched_fscores(_resampled(gt_paths[:1]) * len(gt_paths), gt_paths,
                                         normalization)
    assert per_gt.max() == 1.0 and np.sum(per_gt == 1.0) < len(gt_paths)


def test_quality_figure_applies_the_paper_thresholds():
    """A 2-delta offset (positions) or a 15 degree tilt (directions) scores 0; 0.5 delta not."""
    _, gt_paths, normalization = _windows_part()
    delta_m = recorder.ap_dtw.DELTA * normalization.scale
    predictions = _resampled(gt_paths)
    offset = np.array([0.6, 0.8, 0.0])  # unit vector

    def shifted(distance):
        return [np.concatenate([p[:, :3] + distance * offset, p[:, 3:]], axis=1)
                for p in predictions]

    far, _ = recorder.matched_fscores(shifted(2.0 * delta_m), gt_paths, normalization)
    assert np.all(far == 0.0)
    near, _ = recorder.matched_fscores(shifted(0.5 * delta_m), gt_paths, normalization)
    assert np.all(near > 0.9)

    def tilted(path, angle):
        directions = path[:, 3:]
        side = np.cross(directions, [0.0, 0.0, 1.0])
        side[np.linalg.norm(side, axis=1) < 1e-6] = [1.0, 0.0, 0.0]
        side -= (side * directions).sum(axis=1, keepdims=True) * directions
        side /= np.linalg.norm(side, axis=1, keepdims=True)  # (T, 3) unit, normal to it
        rotated = np.cos(angle) * directions + np.sin(angle) * side
        return np.concatenate([path[:, :3], rotated], axis=1)

    tilt, _ = recorder.matched_fscores([tilted(p, np.radians(15.0)) for p in predictions],
                                       gt_paths, normalization)
    assert np.all(tilt == 0.0)
    slight, _ = recorder.matched_fscores([tilted(p, np.radians(5.0)) for p in predictions],
                                         gt_paths, normalization)
    np.testing.assert_allclose(slight, 1.0)


def test_record_script_refuses_bad_input(tmp_path):
    """A missing checkpoint and a negative margin are clear errors, not crashes."""
    missing = tmp_path / 'absent.safetensors'
    assert recorder.main(['--checkpoint', str(missing)]) == 2
    with pytest.raises(FileNotFoundError, match='absent.safetensors'):
        recorder.record_floor(missing)
    with pytest.raises(ValueError, match='margin'):
        recorder.record_floor(missing, margin=-0.1)
    with pytest.raises(ValueError, match='training stream seeds'):
        recorder.check_not_training_seeds(
            {'samples_seen': 400, 'train_config': {'stream_seed_start': 0,
                                                   'categories': ['windows']}})
