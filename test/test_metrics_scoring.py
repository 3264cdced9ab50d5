"""End-to-end scoring: predictions layout, ``foldpath score``/``eval``, retrieval baseline."""
import json

from foldpath_ros.cli import main
from foldpath_ros.data import generate
from foldpath_ros.data import paintnet
from foldpath_ros.metrics import ap_dtw
from foldpath_ros.metrics import predictions as layout
from foldpath_ros.metrics import retrieval
from foldpath_ros.metrics.scoring import fscore_matrices, ScoreOptions
from foldpath_ros.model.density import path_lengths
import numpy as np
import pytest
import trimesh


@pytest.fixture(scope='module')
def dataset(tmp_path_factory):
    """Return a real procedural PaintNet-format data set: 2 train + 2 test cuboids."""
    root = tmp_path_factory.mktemp('data')
    generate.generate_dataset(root, ['cuboids'], 4, seed=3, test_fraction=0.5, progress=False)
    return root


def write_gt_as_predictions(root, out, keep=lambda k: True, confidence=0.9):
    """Write each test sample's own GT paths (those ``keep`` selects) as its predictions."""
    kept = total = 0
    for name in paintnet.read_split(root, 'cuboids', 'test'):
        paths = paintnet.read_sample(root / 'cuboids' / name).paths
        chosen = [p for k, p in enumerate(paths) if keep(k)]
        layout.write_prediction(out, 'cuboids', name, chosen, np.full(len(chosen), confidence))
        kept += len(chosen)
        total += len(paths)
    return kept, total


def read_report(folder):
    """Return the cuboids summary of a report folder's report.json."""
    return json.loads((folder / 'report.json').read_text())['categories']['cuboids']


def test_oracle_predictions_score_perfectly(dataset, tmp_path):
    write_gt_as_predictions(dataset, tmp_path / 'pred')
    assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                 '--out', str(tmp_path / 'report'), '--no-progress', '--no-figures',
                 '--path-smoothing', '0', '--surface-snap', '0', '--position-smoothing',
                 '0']) == 0
    summary = read_report(tmp_path / 'report')
    assert summary['AP_DTW'] == pytest.approx(100.0)
    assert summary['AP_DTW_50'] == pytest.approx(100.0)
    assert summary['AP_DTW_easy'] == pytest.approx(100.0)
    # executed as the planner orders them, some strokes run the other way round: their
    # spray's start and stop fall at the other ends, which the expert's film does not share
    assert 99.5 < summary['coverage'] <= 100.0
    assert summary['retime_skipped'] == 0
    assert summary['PCD'] < 1.0  # full-resolution GT against itself resampled
    assert summary['samples'] == 2 and summary['samples_without_prediction'] == 0
    assert summary['paths_per_part'] == summary['gt_paths_per_part'] == summary['gt_paths'] / 2
    assert (tmp_path / 'report' / 'report.md').read_text().count('| cuboids |') == 1


def test_surface_snap_brings_offset_predictions_back_and_keeps_perfect_ones(dataset,
                                                                            tmp_path):
    """
    The expert's paths 25 mm in front of the faces score low; snapped onto a scan, high.

    Snapped as they are, the perfect (unshifted) ones keep AP 100 and, with the planner's
    low-pass, their coverage (the few poses at edges move by millimetres). Their coverage is
    scored without ``position_smoothing``, which is for the network's wobble and costs these
    exact rasters a few points (94.7 % with its default here), to see the snap alone.
    """
    write_gt_as_predictions(dataset, tmp_path / 'perfect')
    for name in paintnet.read_split(dataset, 'cuboids', 'test'):
        paths = [np.asarray(p, dtype=np.float64) for p in
                 paintnet.read_sample(dataset / 'cuboids' / name).paths]
        shifted = [np.concatenate([p[:, :3] - 0.025 * p[:, 3:], p[:, 3:]], axis=1)
                   for p in paths]
        layout.write_prediction(tmp_path / 'shifted', 'cuboids', name, shifted,
                                np.full(len(shifted), 0.9))
    summaries = {}
    for pred, snap, coverage in (('shifted', '0', False), ('shifted', '0.03', False),
                                 ('perfect', '0.03', True)):
        out = tmp_path / f'{pred}_{snap}'
        assert main(['score', '--pred', str(tmp_path / pred), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures', '--surface-snap',
                     snap] + (['--position-smoothing', '0'] if coverage else
                              ['--no-coverage'])) == 0
        summaries[pred, snap] = read_report(out)
        settings = json.loads((out / 'report.json').read_text())['settings']
        assert settings['surface_snap_m'] == float(snap)
    # on the faces the poses land back (F >= 0.5 for every path); the raster's turns in the
    # air past the edges have no surface to land on and stay 25 mm out (hence not AP 100)
    assert summaries['shifted', '0']['AP_DTW_50'] < 10.0
    assert summaries['shifted', '0.03']['AP_DTW_50'] == pytest.approx(100.0)
    assert summaries['shifted', '0.03']['AP_DTW'] > summaries['shifted', '0']['AP_DTW'] + 40.0
    assert summaries['perfect', '0.03']['AP_DTW'] == pytest.approx(100.0)
    assert summaries['perfect', '0.03']['coverage'] > 98.0


def test_surface_directions_turn_tilted_sprays_back_to_the_faces(dataset, tmp_path):
    """
    Tilted sprays score low, and the scan's planes turn them back.

    The expert's paths with every spray direction tilted 20 degrees fail the metric's
    10 degrees; with ``--surface-directions 30`` they are turned to the faces' normals.
    """
    tilt = np.radians(20.0)
    for name in paintnet.read_split(dataset, 'cuboids', 'test'):
        tilted = []
        for path in paintnet.read_sample(dataset / 'cuboids' / name).paths:
            path = np.asarray(path, dtype=np.float64)
            direction = path[:, 3:] / np.linalg.norm(path[:, 3:], axis=1, keepdims=True)
            side = np.cross(direction, [0.3, 0.5, 0.8])  # any direction across the spray
            side /= np.linalg.norm(side, axis=1, keepdims=True)
            turned = np.cos(tilt) * direction + np.sin(tilt) * side
            tilted.append(np.concatenate([path[:, :3], turned], axis=1))
        layout.write_prediction(tmp_path / 'tilted', 'cuboids', name, tilted,
                                np.full(len(tilted), 0.9))
    summaries = {}
    for angle, snap in (('0', '0.03'), ('30', '0.03'), ('30', '0')):
        out = tmp_path / f'tilted_{angle}_{snap}'
        assert main(['score', '--pred', str(tmp_path / 'tilted'), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures', '--no-coverage',
                     '--surface-directions', angle, '--surface-snap', snap]) == 0
        summaries[angle, snap] = read_report(out)
        settings = json.loads((out / 'report.json').read_text())['settings']
        assert settings['surface_directions_deg'] == float(angle)
    assert summaries['0', '0.03']['AP_DTW_50'] < 10.0
    # the turns past the edges have no surface under them and keep their tilt; the turn
    # needs no snap (the expert's points are on the faces already)
    for snap in ('0.03', '0'):
        assert summaries['30', snap]['AP_DTW_50'] == pytest.approx(100.0)
        assert summaries['30', snap]['AP_DTW'] > summaries['0', '0.03']['AP_DTW'] + 40.0


def test_coverage_retimes_predictions_through_the_planner_low_pass(dataset, tmp_path):
    """
    Zigzagged GT paints little when retimed raw, much more through the planner's smoothing.

    The expert's poses with 2 mm of white noise: retimed as they are (``--path-smoothing 0
    --position-smoothing 0``) the retimer crawls along the zigzag, off the spraying band, and
    paints almost nothing (0.0 % on this cuboid when measured). With the planner's defaults
    (the 1.5 cm path low-pass and the 2.5 mm position smoothing) it paints about 70 %.
    """
    rng = np.random.default_rng(0)
    for name in paintnet.read_split(dataset, 'cuboids', 'test'):
        paths = []
        for path in paintnet.read_sample(dataset / 'cuboids' / name).paths:
            noisy = np.asarray(path, dtype=np.float64).copy()
            noisy[:, :3] += rng.normal(scale=2e-3, size=(len(noisy), 3))
            paths.append(noisy)
        layout.write_prediction(tmp_path / 'pred', 'cuboids', name, paths,
                                np.full(len(paths), 0.9))
    coverage = {}
    for label, flags in (('raw', ['--path-smoothing', '0', '--position-smoothing', '0']),
                         ('planner', [])):
        out = tmp_path / f'report_{label}'
        assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures', '--max-samples', '1',
                     *flags]) == 0
        coverage[label] = read_report(out)['coverage']
        settings = json.loads((out / 'report.json').read_text())['settings']
        if label == 'raw':
            assert settings['path_smoothing_m'] == 0.0
            assert settings['position_smoothing_m'] == 0.0
        else:
            assert settings['path_smoothing_m'] > 0.0
            assert settings['position_smoothing_m'] > 0.0
    assert coverage['planner'] > coverage['raw'] + 20.0, coverage


def test_coverage_retimes_with_the_limits_given(dataset, tmp_path, capsys):
    """
    A wobble the low-pass keeps slows the gun below its band at the default jerk limit.

    The expert's paths with a 3 mm, 6 cm sideways wobble (in the face, about 0.9 mm after the
    planner's low-pass) need about 1,000 m/s^3 of jerk per (m/s)^3: retimed as they are
    (``--position-smoothing 0``), at 20 m/s^3 the retimer slows them to about 0.24 m/s, off the
    spraying band, at 100 it keeps 0.3 m/s. The planner's default position smoothing (2.5
    mm) straightens the wobble at 20 m/s^3 too.
    """
    for name in paintnet.read_split(dataset, 'cuboids', 'test'):
        paths = []
        for path in paintnet.read_sample(dataset / 'cuboids' / name).paths:
            path = np.asarray(path, dtype=np.float64)
            dense = ap_dtw.densify_path(path, 0.004)  # a network-like 4 mm spacing
            tangent = np.gradient(dense[:, :3], axis=0)
            tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
            side = np.cross(dense[:, 3:], tangent)  # in the face, across the pass
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(
                np.diff(dense[:, :3], axis=0), axis=1))])
            dense[:, :3] += 3e-3 * np.sin(2 * np.pi * arc / 0.06)[:, None] * side
            paths.append(dense)
        layout.write_prediction(tmp_path / 'pred', 'cuboids', name, paths,
                                np.full(len(paths), 0.9))
    coverage = {}
    raw = ['--position-smoothing', '0']
    for limits in (raw, raw + ['--retime', 'max_jerk=100'], []):
        out = tmp_path / f'report_{len(limits)}'
        assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures', '--max-samples', '1']
                    + limits) == 0
        coverage[len(limits)] = read_report(out)['coverage']
        settings = json.loads((out / 'report.json').read_text())['settings']
        assert settings['retime_limits']['max_jerk'] == (100.0 if len(limits) == 4 else 20.0)
        assert settings['retime_limits']['spray_speed'] == 0.3
        assert settings['position_smoothing_m'] == (0.0 if limits else 0.0025)
    assert coverage[4] > coverage[2] + 10.0, coverage
    assert coverage[0] > coverage[2] + 10.0, coverage
    for bad, message in (('max_jerks=1', 'KEY one of'), ('max_jerk', 'KEY=VALUE'),
                         ('max_jerk=fast', 'not a number'), ('max_jerk=-1', 'max_jerk'),
                         ('position_smoothing=0', '--position-smoothing')):
        assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                     '--out', str(tmp_path / 'bad'), '--no-progress', '--retime', bad]) == 1
        assert message in capsys.readouterr().err


def test_dropping_paths_lowers_ap_and_coverage_as_predicted(dataset, tmp_path):
    kept, total = write_gt_as_predictions(dataset, tmp_path / 'pred', keep=lambda k: k % 2 == 0)
    assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                 '--out', str(tmp_path / 'report'), '--no-progress']) == 0
    summary = read_report(tmp_path / 'report')
    # every prediction is a true positive with F = 1, recall stops at kept / total: the
    # 101-point AP is 100 x (the recall points <= kept / total) / 101 at every tau
    reached = sum(1 for k in range(101) if k / 100 <= kept / total + 1e-12)
    assert summary['AP_DTW'] == pytest.approx(100.0 * reached / 101)
    assert summary['AP_DTW_50'] == pytest.approx(100.0 * reached / 101)
    assert 5.0 < summary['coverage'] < 95.0
    assert summary['paths_per_part'] == pytest.approx(kept / 2)  # two samples
    assert summary['gt_paths_per_part'] == pytest.approx(total / 2)
    figures = sorted(p.name for p in (tmp_path / 'report' / 'figures').iterdir())
    assert figures == ['coverage_cuboids.png', 'paths_cuboids.png']


def test_eval_runs_a_checkpoint_through_the_same_scoring(dataset, tmp_path, tiny_checkpoint):
    out = tmp_path / 'eval'
    assert main(['eval', '--checkpoint', str(tiny_checkpoint), '--data', str(dataset),
                 '--out', str(out), '--no-progress', '--no-coverage', '--max-samples', '1',
                 '--no-figures', '--waypoint-spacing', '0']) == 0
    name = paintnet.read_split(dataset, 'cuboids', 'test')[0]
    written = layout.read_prediction(out / 'predictions', 'cuboids', name)
    assert len(written.paths) == 8 and all(p.shape == (32, 6) for p in written.paths)
    assert np.all((written.confidences >= 0) & (written.confidences <= 1))
    summary = read_report(out)
    assert summary['samples'] == 1 and summary['predictions'] == 8
    assert 0.0 <= summary['AP_DTW_easy'] <= 100.0


def test_eval_asks_the_network_for_the_waypoints_given(dataset, tmp_path, tiny_checkpoint,
                                                       capsys):
    out = tmp_path / 'dense'
    common = ['--data', str(dataset), '--no-progress', '--no-coverage', '--max-samples', '1',
              '--no-figures']
    assert main(['eval', '--checkpoint', str(tiny_checkpoint), '--out', str(out),
                 '--num-waypoints', '75', '--waypoint-spacing', '0'] + common) == 0
    name = paintnet.read_split(dataset, 'cuboids', 'test')[0]
    written = layout.read_prediction(out / 'predictions', 'cuboids', name)
    assert all(p.shape == (75, 6) for p in written.paths)  # the checkpoint's own: 32
    settings = json.loads((out / 'report.json').read_text())['settings']
    assert settings['num_waypoints'] == 75 and settings['waypoint_spacing'] == 0.0
    # By length: each path at its length over the spacing, +1, never fewer than 32.
    spaced = tmp_path / 'spaced'
    lengths = [path_lengths(path) for path in written.paths]  # m
    spacing = max(lengths) / 100.0
    assert main(['eval', '--checkpoint', str(tiny_checkpoint), '--out', str(spaced),
                 '--waypoint-spacing', str(spacing)] + common) == 0
    by_length = layout.read_prediction(spaced / 'predictions', 'cuboids', name)
    counts = [len(path) for path in by_length.paths]
    assert max(counts) >= 100 and min(counts) >= 32
    for path, count in zip(by_length.paths, counts):
        assert path_lengths(path) / (count - 1) <= spacing * 1.05
    np.testing.assert_allclose(by_length.confidences, written.confidences, atol=1e-6)
    assert json.loads((spaced / 'report.json').read_text())['settings'][
        'waypoint_spacing'] == pytest.approx(spacing)
    for bad, message in ((['--checkpoint', str(tiny_checkpoint), '--num-waypoints', '1'],
                          'num_waypoints'),
                         (['--checkpoint', str(tiny_checkpoint), '--waypoint-spacing', '-1'],
                          'waypoint_spacing'),
                         (['--method', 'retrieval', '--num-waypoints', '75'], '--checkpoint'),
                         (['--method', 'retrieval', '--waypoint-spacing', '0.01'],
                          '--checkpoint')):
        assert main(['eval', '--out', str(tmp_path / 'bad')] + bad + common) == 1
        assert message in capsys.readouterr().err


def test_retrieval_baseline_scores_through_eval(dataset, tmp_path):
    out = tmp_path / 'retrieval'
    assert main(['eval', '--method', 'retrieval', '--data', str(dataset), '--out', str(out),
                 '--no-progress', '--coverage-samples', '1', '--no-figures']) == 0
    summary = read_report(out)
    assert summary['samples'] == 2 and summary['coverage_samples'] == 1
    assert summary['predictions'] > 0


def test_compare_reports_puts_methods_side_by_side(dataset, tmp_path, capsys):
    write_gt_as_predictions(dataset, tmp_path / 'oracle')
    write_gt_as_predictions(dataset, tmp_path / 'half', keep=lambda k: k % 2 == 0)
    for name in ('oracle', 'half'):
        assert main(['score', '--pred', str(tmp_path / name), '--data', str(dataset),
                     '--out', str(tmp_path / f'r_{name}'), '--no-progress', '--no-coverage',
                     '--no-figures']) == 0
    capsys.readouterr()
    assert main(['compare-reports', str(tmp_path / 'r_oracle'), str(tmp_path / 'r_half'),
                 '--out', str(tmp_path / 'table.md')]) == 0
    table = (tmp_path / 'table.md').read_text()
    assert '**CUBOIDS**' in table
    rows = [line for line in table.splitlines() if line.startswith('| oracle') or
            line.startswith('| half')]
    assert len(rows) == 2 and '| 100.0 | 100.0 | 100.0 |' in rows[0]
    assert main(['compare-reports', str(tmp_path / 'nowhere')]) == 1


def test_transfer_paths_maps_box_onto_box():
    donor = trimesh.creation.box(bounds=[[0, 0, 0], [1, 1, 1]])
    target = trimesh.creation.box(bounds=[[0, 0, 0], [2, 1, 1]])
    path = np.array([[1.0, 0.5, 0.5, 1 / np.sqrt(2), 1 / np.sqrt(2), 0.0]])
    moved = retrieval.transfer_paths([path], donor, target)[0]
    assert np.allclose(moved[0, :3], [2.0, 0.5, 0.5])
    assert np.allclose(moved[0, 3:], np.array([0.5, 1.0, 0.0]) / np.hypot(0.5, 1.0))


def test_cloud_chamfer_by_hand():
    a = np.zeros((1, 3))
    b = np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.2]])
    # a -> b: 0.01; b -> a: (0.01 + 0.04) / 2
    assert retrieval.cloud_chamfer(a, b) == pytest.approx(0.01 + 0.025)


def test_layout_round_trip_and_bad_inputs(tmp_path):
    path = np.column_stack([np.linspace(0, 1, 5), np.zeros((5, 2)), np.tile([0, 0, -1.0], (5, 1))])
    layout.write_prediction(tmp_path, 'cuboids', 's', [path, path[::-1]], [0.7, 0.2])
    back = layout.read_prediction(tmp_path, 'cuboids', 's')
    assert np.allclose(back.paths[1], path[::-1], atol=1e-6)
    assert back.confidences.tolist() == [0.7, 0.2]
    layout.write_prediction(tmp_path, 'cuboids', 'empty', [], [])
    assert layout.read_prediction(tmp_path, 'cuboids', 'empty').paths == []
    with pytest.raises(FileNotFoundError, match='no predictions for test sample'):
        layout.read_prediction(tmp_path, 'cuboids', 'missing')
    (tmp_path / 'cuboids' / 's' / 'confidence.txt').write_text('0.7\n')
    with pytest.raises(ValueError, match='1 confidences for 2 strokes'):
        layout.read_prediction(tmp_path, 'cuboids', 's')
    (tmp_path / 'cuboids' / 's' / 'confidence.txt').write_text('0.7\nhigh\n')
    with pytest.raises(ValueError, match=r'confidence.txt:2: not a number'):
        layout.read_prediction(tmp_path, 'cuboids', 's')
    with pytest.raises(ValueError, match='2 paths but 1 confidences'):
        layout.write_prediction(tmp_path, 'cuboids', 's', [path, path], [0.5])


def test_score_reports_a_missing_sample_clearly(dataset, tmp_path, capsys):
    write_gt_as_predictions(dataset, tmp_path / 'pred')
    name = paintnet.read_split(dataset, 'cuboids', 'test')[1]
    for file in (tmp_path / 'pred' / 'cuboids' / name).iterdir():
        file.unlink()
    (tmp_path / 'pred' / 'cuboids' / name).rmdir()
    assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                 '--out', str(tmp_path / 'r'), '--no-progress', '--no-coverage']) == 1
    assert f'no predictions for test sample cuboids/{name}' in capsys.readouterr().err
    assert main(['score', '--pred', str(tmp_path / 'nowhere'), '--data', str(dataset),
                 '--no-progress']) == 1
    assert main(['score', '--pred', str(tmp_path / 'pred'), '--data', str(dataset),
                 '--categories', 'windows', '--no-progress']) == 1
    assert 'no test split for windows' in capsys.readouterr().err


def test_duplicates_count_as_paths_but_paint_no_coverage(dataset, tmp_path):
    """
    A second, less confident prediction of a stroke paints nothing, as the planner drops it.

    Every other expert path, plus each of them again reversed (the same stroke): the paths at
    the threshold count both; coverage paints what the half alone paints, as the node would
    publish it. With the duplicate test off both copies paint.
    """
    def write(out, duplicates):
        for name in paintnet.read_split(dataset, 'cuboids', 'test'):
            paths = [np.asarray(p, dtype=np.float64) for k, p in
                     enumerate(paintnet.read_sample(dataset / 'cuboids' / name).paths)
                     if k % 2 == 0]
            copies = [p[::-1].copy() for p in paths] if duplicates else []
            confidences = [0.9] * len(paths) + [0.8] * len(copies)
            layout.write_prediction(out, 'cuboids', name, paths + copies, confidences)
        return len(paths)

    kept = write(tmp_path / 'half', False)
    write(tmp_path / 'twice', True)
    summaries = {}
    for pred, extra in (('half', []), ('twice', []), ('twice', ['--duplicate-distance', '0'])):
        out = tmp_path / f'report_{pred}_{len(extra)}'
        assert main(['score', '--pred', str(tmp_path / pred), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures', '--max-samples', '1']
                    + extra) == 0
        summaries[pred, len(extra)] = read_report(out)
        settings = json.loads((out / 'report.json').read_text())['settings']
        assert settings['duplicate_distance_m'] == (0.0 if extra else 0.03)
    half, twice, both = summaries['half', 0], summaries['twice', 0], summaries['twice', 2]
    assert half['published_per_part'] == half['paths_per_part'] == kept
    assert twice['paths_per_part'] == both['paths_per_part'] == 2 * kept
    assert twice['published_per_part'] == kept
    assert both['published_per_part'] == 2 * kept
    assert twice['coverage'] == pytest.approx(half['coverage'])
    assert 5.0 < half['coverage'] < 95.0
    # twice the film on the same strokes lifts their thin edges over the painted threshold
    assert both['coverage'] > half['coverage']
    # the same test for calibration, over every prediction: the reversed copies are flagged
    *_, flags = fscore_matrices(tmp_path / 'twice', dataset, 'cuboids', 'test',
                                with_duplicates=True)
    assert [flag.tolist() for flag in flags] == [[False] * kept + [True] * kept] * len(flags)
    *_, off = fscore_matrices(tmp_path / 'twice', dataset, 'cuboids', 'test',
                              ScoreOptions(duplicate_distance=0.0), with_duplicates=True)
    assert not any(flag.any() for flag in off)


def test_coverage_executes_a_two_face_prediction_as_the_planner_splits_it(dataset, tmp_path):
    """
    One prediction that sprays two opposite faces paints both, as the planner executes it.

    The retimer refuses a path whose spray direction turns over; the planner splits it there
    into two strokes (``order_and_retime``), so scoring does too: the joined prediction paints
    what its two halves written apart paint, and nothing is skipped.
    """
    name = paintnet.read_split(dataset, 'cuboids', 'test')[0]
    paths = [np.asarray(p, dtype=np.float64)
             for p in paintnet.read_sample(dataset / 'cuboids' / name).paths]
    sprays = [np.mean(p[:, 3:], axis=0) for p in paths]
    first, second = next((i, j) for i in range(len(paths)) for j in range(i + 1, len(paths))
                         if sprays[i] @ sprays[j] < -0.9)  # a box's opposite sides
    joined = np.concatenate([paths[first], paths[second]])
    summaries = {}
    for label, predicted in (('joined', [joined]), ('apart', [paths[first], paths[second]])):
        layout.write_prediction(tmp_path / label, 'cuboids', name, predicted,
                                np.full(len(predicted), 0.9))
        out = tmp_path / f'report_{label}'
        assert main(['score', '--pred', str(tmp_path / label), '--data', str(dataset),
                     '--out', str(out), '--no-progress', '--no-figures',
                     '--max-samples', '1']) == 0
        summaries[label] = read_report(out)
    joined, apart = summaries['joined'], summaries['apart']
    assert joined['retime_skipped'] == apart['retime_skipped'] == 0
    assert 5.0 < apart['coverage'] < 95.0
    assert joined['coverage'] == pytest.approx(apart['coverage'], abs=1.0)
