"""``scripts/stroke_breakdown.py`` on real procedural parts and predictions written to disk."""

from foldpath_ros.data import generate
from foldpath_ros.data import paintnet
from foldpath_ros.metrics import predictions as layout
import numpy as np
import pytest


@pytest.fixture(scope='module')
def script(script_module):
    """Return the script, imported as a module."""
    return script_module('stroke_breakdown')


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    """Return a procedural PaintNet-format data set: 2 train + 2 test cuboids."""
    root = tmp_path_factory.mktemp('data')
    generate.generate_dataset(root, ['cuboids'], 4, seed=5, test_fraction=0.5, progress=False)
    return root


def test_a_dropped_face_is_found_in_its_direction_group(script, dataset, tmp_path):
    """
    The expert's own paths as predictions, the top face's stroke left out of every part.

    The top stroke (spray -z) gets best F 0 and every other stroke 1; with all the
    confidences equal, ranking by confidence and by best F agree.
    """
    dropped = kept = 0
    top_shares = []  # each part's top stroke length over its stroke length
    names = paintnet.read_split(dataset, 'cuboids', 'test')
    for name in names:
        paths = paintnet.read_sample(dataset / 'cuboids' / name).paths
        chosen = [p for p in paths if script.direction_group(p) != '-z']
        dropped += len(paths) - len(chosen)
        kept += len(chosen)
        lengths = np.array([np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1).sum()
                            for p in paths])
        top = np.array([script.direction_group(p) == '-z' for p in paths])
        top_shares.append(lengths[top].sum() / lengths.sum())
        layout.write_prediction(tmp_path / 'pred', 'cuboids', name, chosen,
                                np.full(len(chosen), 0.9))
    assert dropped >= 2 and kept >= 4  # a top face per part, the walls kept
    result = script.breakdown(tmp_path / 'pred', dataset, 'cuboids', max_samples=10)
    assert result['samples'] == 2
    assert result['all']['strokes'] == dropped + kept
    assert result['by_direction']['-z'] == {'strokes': dropped, 'best_f': 0.0,
                                            'below_0.5': 1.0, 'at_least_0.9': 0.0}
    walls = [values for group, values in result['by_direction'].items() if group != '-z']
    assert sum(values['strokes'] for values in walls) == kept
    assert all(values['best_f'] > 0.95 and values['at_least_0.9'] == 1.0 for values in walls)
    assert sum(values['strokes'] for values in result['by_length'].values()) == dropped + kept
    recall = kept / (kept + dropped)  # every kept prediction a true positive at every tau
    assert result['by_confidence']['AP_DTW'] == pytest.approx(100 * recall, abs=1.0)
    assert result['by_best_f']['AP_DTW'] == pytest.approx(result['by_confidence']['AP_DTW'])
    assert result['unpainted'] == {'published': kept, 'below_threshold': 0, 'duplicate': 0,
                                   'not_predicted': dropped}
    # by length: the top faces' mean share of their part's stroke length is what is lost
    shares = result['unpainted_length']
    assert shares['not_predicted'] == {'-z': pytest.approx(np.mean(top_shares))}
    assert shares['below_threshold'] == {} and shares['duplicate'] == {}
    assert '-z' not in shares['published']
    assert sum(shares['published'].values()) == pytest.approx(1.0 - np.mean(top_shares))
    assert result['published_false'] == {'paths': 0, 'median_confidence': None}
    published = result['published_by_direction']
    assert '-z' not in published and sum(v['paths'] for v in published.values()) == kept
    assert all(v['confidence'] == pytest.approx(0.9) and v['best_f'] > 0.95
               for v in published.values())


def test_ranking_by_best_f_recovers_what_bad_confidences_lose(script, dataset, tmp_path):
    """A wrong path ranked first costs AP by confidence, and none ranked by best F."""
    for name in paintnet.read_split(dataset, 'cuboids', 'test'):
        paths = [np.asarray(p) for p in paintnet.read_sample(dataset / 'cuboids' / name).paths]
        wrong = paths[0].copy()
        wrong[:, :3] += np.array([0.0, 0.0, 5.0])  # 5 m above the part: no stroke's
        layout.write_prediction(tmp_path / 'pred', 'cuboids', name, [wrong] + paths,
                                np.array([0.99] + [0.5] * len(paths)))
    result = script.breakdown(tmp_path / 'pred', dataset, 'cuboids', max_samples=10)
    assert result['all']['best_f'] > 0.95
    assert result['by_best_f']['AP_DTW'] == pytest.approx(100.0)
    assert result['by_confidence']['AP_DTW'] < 95.0
    assert result['unpainted']['published'] == result['all']['strokes']  # 0.5 is published
    # the wrong path is published (0.99) and paints no stroke: one per part
    assert result['published_false'] == {'paths': 2, 'median_confidence': pytest.approx(0.99)}
    # the wrong copy of stroke 0 joins its group: mean confidence up, mean best F down
    group = script.direction_group(paths[0])
    values = result['published_by_direction'][group]
    assert values['best_f'] < 0.9 and values['confidence'] > 0.5


def test_a_good_path_under_a_poorer_copy_counts_as_dropped(script):
    """The reasons a stroke has no published path, in the order the docstring gives."""
    published = np.array([True, False, False])
    duplicates = np.array([False, True, False])
    assert script.unpainted_reason([0.3, 0.9, 0.0], published, duplicates) == 'duplicate'
    assert script.unpainted_reason([0.9, 0.9, 0.0], published, duplicates) == 'published'
    assert script.unpainted_reason([0.3, 0.0, 0.8], published, duplicates) == 'below_threshold'
    assert script.unpainted_reason([0.3, 0.4, 0.1], published, duplicates) == 'not_predicted'


def test_missing_predictions_are_a_clear_error(script, dataset, tmp_path, capsys):
    """An empty predictions folder: exit status 2 and a message, no traceback."""
    (tmp_path / 'empty').mkdir()
    status = script.main(['--pred', str(tmp_path / 'empty'), '--data', str(dataset),
                          '--category', 'cuboids'])
    assert status == 2
    assert 'stroke_breakdown:' in capsys.readouterr().err
