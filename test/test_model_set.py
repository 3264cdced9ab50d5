"""Model sets: the category selector, the X.set.json file, and the planner and eval using one."""
import json
from pathlib import Path

from checkpoints import write_tiny_checkpoint, write_tiny_set
from foldpath_ros.model.checkpoint import CheckpointError
from foldpath_ros.model.model_set import GENERAL, load_model_set, save_model_set
from foldpath_ros.model.selector import CategorySelector, fit_selector
import numpy as np
import pytest


def _clusters(seed=0, per_class=40, features=8):
    """Three Gaussian clusters in ``features`` dimensions, 3 apart: an easy problem."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(3, features)) * 3.0
    x = np.concatenate([centre + rng.normal(size=(per_class, features)) for centre in centres])
    return x, np.repeat(np.arange(3), per_class)


def test_selector_fits_separable_clusters_and_round_trips():
    """Three separable clusters are told apart, also after a JSON round trip."""
    x, y = _clusters()
    selector = fit_selector(x, y, ('a', 'b', 'c'))
    probabilities = selector.probabilities(x)
    assert probabilities.shape == (120, 3)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0)
    assert selector.fit['accuracy'] == 1.0 and selector.fit['samples'] == {
        'a': 40, 'b': 40, 'c': 40}
    held_out, labels = _clusters(seed=0, per_class=10)  # same centres, fresh noise
    assert (selector.probabilities(held_out[1::2]).argmax(axis=1) == labels[1::2]).mean() > 0.9
    again = CategorySelector.from_dict(json.loads(json.dumps(selector.to_dict())))
    np.testing.assert_allclose(again.probabilities(x), probabilities)
    assert again.categories == ('a', 'b', 'c')


def test_selector_refuses_bad_input():
    """Missing classes, NaN features, wrong shapes and malformed documents are errors."""
    x, y = _clusters()
    with pytest.raises(ValueError, match='every category needs samples'):
        fit_selector(x[y < 2], y[y < 2], ('a', 'b', 'c'))
    with pytest.raises(ValueError, match='non-finite'):
        fit_selector(np.where(x > 2, np.nan, x), y, ('a', 'b', 'c'))
    document = fit_selector(x, y, ('a', 'b', 'c')).to_dict()
    with pytest.raises(ValueError, match=r'shape \(B, 8\)'):
        CategorySelector.from_dict(document).probabilities(x[:, :5])
    for change, message in (({'feature': 'pixels'}, 'feature must be'),
                            ({'categories': ['a', 'a', 'b']}, 'distinct'),
                            ({'bias': [0.0, 1.0]}, r'bias \(3,\)'),
                            ({'std': [0.0] * 8}, 'std must be positive'),
                            ({'weight': 'heavy'}, 'not an array')):
        with pytest.raises(ValueError, match=message):
            CategorySelector.from_dict(dict(document, **change))


@pytest.fixture(scope='module')
def tiny_set(tmp_path_factory):
    """Return a set of three tiny random checkpoints and a selector on their features."""
    return write_tiny_set(tmp_path_factory.mktemp('tiny_set'))


def test_model_set_loads_and_chooses(tiny_set):
    """The selector picks a specialist when sure, the general model when not, or the named one."""
    import torch

    path, plates, columns = tiny_set
    document = json.loads(path.read_text())
    assert document['general'] == 'general.safetensors'  # relative to the set's folder
    model_set = load_model_set(path)
    assert model_set.names == (GENERAL, 'cuboids', 'windows')
    plate = torch.from_numpy(plates[:1]).float()
    column = torch.from_numpy(columns[:1]).float()
    chosen = model_set.choose(plate, 'auto', 0.5)
    assert chosen.name == 'cuboids' and chosen.model is model_set.model('cuboids')
    assert chosen.probabilities['cuboids'] > 0.5 and 'selector: cuboids' in chosen.reason
    assert model_set.choose(column, 'auto', 0.5).name == 'windows'
    unsure = model_set.choose(plate, 'auto', 1.0 + 1e-9)  # no probability reaches it
    assert unsure.name == GENERAL and 'unsure' in unsure.reason
    assert unsure.model is model_set.general.model
    named = model_set.choose(plate, 'windows')
    assert named.name == 'windows' and named.probabilities is None
    with pytest.raises(ValueError, match="category 'shelves'.*has models"):
        model_set.choose(plate, 'shelves')


def _rewrite(path, tmp_path, **changes):
    """Copy the set beside its checkpoints with ``changes`` to its JSON; return the copy."""
    document = json.loads(path.read_text())
    document.update(changes)
    copy = path.parent / f'changed_{len(list(path.parent.glob("changed_*")))}.set.json'
    copy.write_text(json.dumps(document))
    return copy


def test_model_set_errors_name_the_file(tiny_set, tmp_path):
    """Missing, corrupt and mismatched sets are CheckpointErrors naming what is wrong."""
    path, _, _ = tiny_set
    with pytest.raises(CheckpointError, match=r'model set \(JSON\) not found'):
        load_model_set(tmp_path / 'nothing.set.json')
    broken = tmp_path / 'broken.set.json'
    broken.write_text('{"format": ')
    with pytest.raises(CheckpointError, match='not valid JSON'):
        load_model_set(broken)
    with pytest.raises(CheckpointError, match='not a foldpath_ros model set'):
        load_model_set(_rewrite(path, tmp_path, format='something'))
    with pytest.raises(CheckpointError, match='windows model: .*not found'):
        load_model_set(_rewrite(path, tmp_path, specialists={
            'cuboids': 'cuboids.safetensors', 'windows': 'gone.safetensors'}))
    with pytest.raises(CheckpointError, match='selector chooses among'):
        load_model_set(_rewrite(path, tmp_path, specialists={
            'cuboids': 'cuboids.safetensors', 'shelves': 'windows.safetensors'}))
    selector = json.loads(path.read_text())['selector']
    with pytest.raises(CheckpointError, match='bad selector'):
        load_model_set(_rewrite(path, tmp_path, selector=dict(selector, bias=[1.0])))
    # A specialist trained at another scale takes other input: refused, naming it.
    write_tiny_checkpoint(path.parent, 'rescaled', seed=3, scale=0.7,
                          train_config={'canonical_pose': True, 'centre': 'surface'})
    with pytest.raises(CheckpointError, match='windows model takes other input'):
        load_model_set(_rewrite(path, tmp_path, specialists={
            'cuboids': 'cuboids.safetensors', 'windows': 'rescaled.safetensors'}))
    with pytest.raises(ValueError, match='must lie in'):
        save_model_set(tmp_path / 'elsewhere.set.json', path.parent / 'general.safetensors',
                       {'cuboids': path.parent / 'cuboids.safetensors'},
                       CategorySelector.from_dict(selector))


def test_planner_plans_with_the_chosen_model(tiny_set, part_points):
    """A planner on a set records its choice; a named model plans as that model alone."""
    import torch

    from foldpath_ros.planner import Planner, PlannerSettings

    path, _, _ = tiny_set
    settings = PlannerSettings(confidence_threshold=0.0, max_paths=3, retime_workers=1,
                               surface_snap=0.0)
    planner = Planner.from_checkpoint(path, settings=settings)
    assert planner.model_set is not None and planner.model is planner.model_set.general.model
    plan = planner.plan(part_points)
    assert plan.extras['model'] in ('cuboids', 'windows', GENERAL)
    assert set(plan.extras['category_probabilities']) == {'cuboids', 'windows'}
    # Naming a model plans with it: the general one plans as its checkpoint alone does.
    general = planner.plan(part_points, settings.replace(category='general'))
    alone = Planner.from_checkpoint(Path(path).parent / 'general.safetensors',
                                    settings=settings)
    reference = alone.plan(part_points)
    assert general.extras['model'] == GENERAL and general.num_paths == reference.num_paths
    for ours, theirs in zip(general.paths, reference.paths):
        np.testing.assert_allclose(ours, theirs)
    windows = planner.plan(part_points, settings.replace(category='windows'))
    assert windows.extras['model'] == 'windows' and windows.extras['model_choice'] == (
        'named by the category setting')
    cloud = torch.zeros(1, 256, 3).uniform_(-1, 1)
    assert planner.choose_model(cloud, settings.replace(category='windows')).model is (
        planner.model_set.model('windows'))
    with pytest.raises(ValueError, match="category 'shelves'"):
        planner.plan(part_points, settings.replace(category='shelves'))
    # check_settings (what the node runs on a parameter change) refuses it before any plan.
    with pytest.raises(ValueError, match=r"category 'shelves'.*has models \['general', "
                       r"'cuboids', 'windows'\]"):
        planner.check_settings(settings.replace(category='shelves'))
    for category in ('auto', 'general', 'windows'):
        planner.check_settings(settings.replace(category=category))
    alone.check_settings(settings.replace(category='shelves'))  # one checkpoint plans all
    with pytest.raises(ValueError, match='category must be one of'):
        settings.replace(category='boats')


def test_model_set_and_eval_commands_end_to_end(tmp_path):
    """``foldpath model-set`` fits on real generated parts; ``foldpath eval`` counts choices."""
    from foldpath_ros.cli import main
    from foldpath_ros.data import generate

    data = tmp_path / 'data'
    generate.generate_dataset(data, ['cuboids', 'windows'], 6, seed=5, test_fraction=0.34,
                              progress=False)
    train_config = {'canonical_pose': True, 'centre': 'surface'}
    for name, seed in (('general', 0), ('cuboids', 1), ('windows', 2)):
        write_tiny_checkpoint(tmp_path, name, seed=seed, train_config=train_config)
    out = tmp_path / 'tiny.set.json'
    assert main(['model-set', '--general', str(tmp_path / 'general.safetensors'),
                 '--specialist', f'cuboids={tmp_path / "cuboids.safetensors"}',
                 '--specialist', f'windows={tmp_path / "windows.safetensors"}',
                 '--data', str(data), '--scan-draws', '1', '--out', str(out)]) == 0
    fit = json.loads(out.read_text())['selector']['fit']
    assert sum(fit['samples'].values()) == 2 * 3 * 4  # 2 categories x 3 clouds x 4 train parts
    report = tmp_path / 'report'
    # A spacing every path is longer than: each batch runs twice, each part counted once.
    assert main(['eval', '--checkpoint', str(out), '--data', str(data), '--no-coverage',
                 '--no-figures', '--no-progress', '--waypoint-spacing', '1e-4',
                 '--max-waypoints', '64', '--out', str(report)]) == 0
    settings = json.loads((report / 'report.json').read_text())['settings']
    choices = settings['model_choices']
    assert set(choices) == {'cuboids', 'windows'}
    assert sum(sum(row.values()) for row in choices.values()) == 4  # 2 test parts each
    right = sum(row.get(true, 0) for true, row in choices.items()) / 4
    assert settings['category_accuracy'] == pytest.approx(right)
    assert settings['model_category'] == 'auto'
    # Bad arguments are clear errors.
    assert main(['model-set', '--general', str(tmp_path / 'general.safetensors'),
                 '--specialist', 'cuboids', '--data', str(data), '--out', str(out)]) == 1
    assert main(['model-set', '--general', str(tmp_path / 'general.safetensors'),
                 '--specialist', f'cuboids={tmp_path / "cuboids.safetensors"}',
                 '--specialist', f'windows={tmp_path / "windows.safetensors"}',
                 '--data', str(data), '--out', str(tmp_path / 'set.json')]) == 1
