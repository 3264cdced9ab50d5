#!/usr/bin/env python3
"""
Record the quality floor of a FoldPath checkpoint on three fixed procedural parts.

Usage::

    python scripts/record_quality_floor.py --checkpoint models/foldpath_small.safetensors \
        [--out models/foldpath_small.floor.json] [--margin 0.1]

Each of :data:`REGRESSION_PARTS` (one cuboid, one window, one shelf: the paper's three
categories) is built with ``parts.make_part(category, seed)``, its surface is sampled
uniformly (:data:`CLOUD_POINTS` points, metres, a seeded generator) and the cloud goes
through the pure planner core ``foldpath_ros.planner.Planner`` with
:data:`PLANNER_SETTINGS` (the node's defaults, less the retiming time budgets), exactly as a
scanned part would.

Seeds. ``foldpath gen-data`` with its defaults (``--seed 0 --test-fraction 0.1``) puts
sample index ``i`` in the test split when ``floor((i + 1) / 10) > floor(i / 10)``: seeds 9, 19,
29, ... are test parts. Streamed training draws seeds from ``train.stream_seed_start``
(10,000,000 by default) and the held-out set from ``train.heldout_seed_start`` (500,000,000);
the calibration set of the scale factor uses 1,000,000,000 on. Seeds 9, 19 and 29 are
therefore never trained on; :func:`check_not_training_seeds` also refuses a checkpoint whose
recorded training configuration says otherwise.

Quality figure per part (``matched_fscore``): the mean over the expert (GT) paths of the
F-score of the kept predicted path matched to it, one-to-one, by an optimal assignment
maximising the summed F (``scipy.optimize.linear_sum_assignment``); a GT path left
unmatched counts 0. The F-score is the paper's (``foldpath_ros.metrics.ap_dtw``: DTW
alignment, delta = 0.025 normalised units, theta = 10 degrees, the better of both path
directions), on positions normalised by the checkpoint's scale factor around the mesh-vertex
mean, with the GT densified to gaps of at most 1 cm (the evaluation's resolution). Pairs
whose points never come within delta of each other score exactly 0 without DTW; every other
pair runs DTW, so the figure is exact.

The JSON written holds the measured values, ``floor = max(0, measured - margin)``, the
sha256 of the weights and of the JSON config, the command and the UTC date. The numbers
are deterministic for a given checkpoint: every random draw is seeded, farthest-point
sampling is deterministic and torch runs on one CPU thread.
"""
import argparse
import datetime
import hashlib
import json
import math
from pathlib import Path
import shlex
import sys

from foldpath_ros.data import expert
from foldpath_ros.data import parts
from foldpath_ros.data.normalize import Normalization
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.metrics import ap_dtw
from foldpath_ros.planner import Planner
from foldpath_ros.planner import PlannerSettings
import numpy as np
from scipy.optimize import linear_sum_assignment

#: The three fixed parts ``(category, seed)``: gen-data test-split seeds, never trained on.
REGRESSION_PARTS = (('cuboids', 9), ('windows', 19), ('shelves', 29))
#: Points sampled on each part's surface (PaintNet's cloud size); the planner FPS-es them.
CLOUD_POINTS = 5120
#: Salt of the surface sample's generator, ``default_rng([category index, seed, salt])``.
CLOUD_SALT = 7
#: The planner settings of the measurement: the node's defaults without the retiming time
#: budgets (``retime_path_budget``, ``retime_plan_budget``), which cut paths by wall-clock time:
#: on a loaded machine (two training runs on both cores) the general model's cuboids_9 plan
#: lost all five paths to them and the floor test read F 0. The floor measures the paths.
PLANNER_SETTINGS = PlannerSettings(retime_path_budget=0.0, retime_plan_budget=0.0)
#: Default margin subtracted from each measured figure to give its floor.
DEFAULT_MARGIN = 0.1
#: Pairs whose F cannot reach this are reported as 0 without DTW: only provably-zero pairs.
EXACT_MIN_FSCORE = 1e-12
#: Format tag of the floor file.
FLOOR_FORMAT = 'foldpath_ros.quality_floor'
FLOOR_FORMAT_VERSION = 1
#: gen-data's default first seed and test fraction, which make the seeds above test parts.
GEN_DATA_SEED = 0
GEN_DATA_TEST_FRACTION = 0.1


def floor_path_for(checkpoint):
    """Return the floor file beside ``checkpoint``: ``X.safetensors`` -> ``X.floor.json``."""
    checkpoint = Path(checkpoint)
    stem = checkpoint.with_suffix('') if checkpoint.suffix in ('.safetensors', '.json') \
        else checkpoint
    return stem.with_name(stem.name + '.floor.json')


def sha256_of(path):
    """Return the hex sha256 of the file at ``path``."""
    digest = hashlib.sha256()
    with open(path, 'rb') as stream:
        for block in iter(lambda: stream.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def checkpoint_hashes(checkpoint):
    """
    Return ``{'checkpoint_sha256': weights hash, 'config_sha256': JSON config hash}``.

    For a model set (``X.set.json``) the first hashes its members' weights (their hashes, in
    the set's order, one per line) and the second the set's JSON and its members' configs.
    """
    from foldpath_ros.model.checkpoint import checkpoint_paths
    from foldpath_ros.model.model_set import is_model_set, member_paths

    if is_model_set(checkpoint):
        pairs = [checkpoint_paths(member) for member in member_paths(checkpoint).values()]
        weights = [sha256_of(pair[0]) for pair in pairs]
        configs = [sha256_of(checkpoint)] + [sha256_of(pair[1]) for pair in pairs]
        return {'checkpoint_sha256': hashlib.sha256('\n'.join(weights).encode()).hexdigest(),
                'config_sha256': hashlib.sha256('\n'.join(configs).encode()).hexdigest()}
    weights, config = checkpoint_paths(checkpoint)
    for path in (weights, config):
        if not path.is_file():
            raise FileNotFoundError(f'{path}: checkpoint file not found')
    return {'checkpoint_sha256': sha256_of(weights), 'config_sha256': sha256_of(config)}


def planner_metadata(planner):
    """Return the metadata of every model the planner may run (a set's members too)."""
    if planner.model_set is None:
        return [planner.metadata]
    return [loaded.metadata for loaded in planner.model_set.members.values()]


def check_not_training_seeds(metadata, regression_parts=REGRESSION_PARTS):
    """
    Raise ValueError when a checkpoint's metadata says it trained on a regression seed.

    ``metadata`` is ``LoadedCheckpoint.metadata``. The streamed training seeds are
    ``stream_seed_start .. stream_seed_start + ceil(samples_seen / C)`` and the held-out ones
    ``heldout_seed_start .. + heldout_size`` (C categories); a checkpoint without a training
    configuration (tests, hand-made) passes. Also checks that every seed is a test-split
    index of the default ``gen-data`` layout.
    """
    from foldpath_ros.data.generate import is_test_index

    for category, seed in regression_parts:
        if not is_test_index(seed - GEN_DATA_SEED, GEN_DATA_TEST_FRACTION):
            raise ValueError(f'regression part {category} seed {seed} is not a test-split '
                             f'index of gen-data --seed {GEN_DATA_SEED} --test-fraction '
                             f'{GEN_DATA_TEST_FRACTION}')
    train = (metadata or {}).get('train_config')
    if not isinstance(train, dict):
        return
    categories = train.get('categories') or parts.CATEGORIES
    seen = int((metadata or {}).get('samples_seen') or 0)
    ranges = []
    if 'stream_seed_start' in train:
        start = int(train['stream_seed_start'])
        ranges.append(('training stream', start, start + math.ceil(seen / len(categories))))
    if 'heldout_seed_start' in train:
        start = int(train['heldout_seed_start'])
        ranges.append(('held-out', start, start + int(train.get('heldout_size', 0))))
    for category, seed in regression_parts:
        for name, low, high in ranges:
            if category in categories and low <= seed <= high:
                raise ValueError(f'regression part {category} seed {seed} lies in the '
                                 f"checkpoint's {name} seeds {low}..{high}; pick other seeds")


def surface_cloud(part, count=CLOUD_POINTS):
    """Return ``count`` points ``(count, 3)`` in metres sampled uniformly on ``part.mesh``."""
    rng = np.random.default_rng([parts.CATEGORIES.index(part.category), int(part.seed),
                                 CLOUD_SALT])
    return sample_surface(part.mesh.vertices, part.mesh.faces, count, rng)  # (count, 3) m


def matched_fscores(paths, gt_paths, normalization):
    """
    Return the per-GT F-scores of a one-to-one optimal matching and the full F matrix.

    ``paths``: list of predicted ``(T, 6)`` poses in metres; ``gt_paths``: list of expert
    ``(K_g, 6)`` poses in metres; ``normalization``: the
    ``foldpath_ros.data.normalize.Normalization`` whose units delta is measured in. GT paths
    are densified to gaps <= ``ap_dtw.GT_MAX_SPACING_M`` metres before normalising. Returns
    ``(per_gt (G,), scores (K, G))``; a GT path matched to no prediction has F = 0.
    """
    predictions = [normalization.to_model(np.asarray(path, dtype=np.float64))
                   for path in paths]  # K x (T, 6) normalised
    ground_truth = [normalization.to_model(ap_dtw.densify_path(path, ap_dtw.GT_MAX_SPACING_M))
                    for path in gt_paths]  # G x (K_g', 6) normalised
    scores = ap_dtw.sample_fscores(predictions, ground_truth, delta=ap_dtw.DELTA,
                                   theta_deg=ap_dtw.THETA_DEG,
                                   min_fscore=EXACT_MIN_FSCORE)  # (K, G)
    per_gt = np.zeros(len(ground_truth))
    if scores.size:
        rows, cols = linear_sum_assignment(scores, maximize=True)
        per_gt[cols] = scores[rows, cols]
    return per_gt, scores


def regression_sample(category, seed):
    """Return ``(part, cloud (CLOUD_POINTS, 3) m, expert paths list of (K, 6) m)``."""
    part = parts.make_part(category, seed)
    return part, surface_cloud(part), expert.expert_paths(part)


def measure_part(planner, category, seed, settings=PLANNER_SETTINGS):
    """
    Plan one regression part and measure it; return ``(plan, record dict)``.

    The record holds the part, the number of kept paths, the output shapes and the quality
    figure ``matched_fscore`` (see the module docstring) with its per-GT values.
    """
    part, cloud, gt_paths = regression_sample(category, seed)
    plan = planner.plan(cloud, settings, plan_id=part.name)
    normalization = Normalization.for_mesh(part.mesh.vertices, planner.normalization_scale)
    per_gt, _ = matched_fscores(plan.paths, gt_paths, normalization)
    record = {
        'category': category,
        'seed': int(seed),
        'name': part.name,
        'cloud_points': int(len(cloud)),
        'gt_paths': len(gt_paths),
        'num_paths': plan.num_paths,
        'path_shapes': [list(shape) for shape in sorted({path.shape for path in plan.paths})],
        'trajectories': len(plan.trajectories),
        'confidences': [round(float(c), 6) for c in plan.confidences],
        'per_gt_fscore': [round(float(f), 6) for f in per_gt],
        'matched_fscore': float(per_gt.mean()) if len(per_gt) else 0.0,
        'model': plan.extras['model'],
    }
    return plan, record


def load_planner(checkpoint):
    """Return the CPU :class:`Planner` of ``checkpoint`` with :data:`PLANNER_SETTINGS`."""
    return Planner.from_checkpoint(checkpoint, device='cpu', settings=PLANNER_SETTINGS)


def seed_everything():
    """Fix torch's thread count and every global generator (the numbers are then repeatable)."""
    import random

    import torch

    torch.set_num_threads(1)
    torch.manual_seed(0)
    np.random.seed(0)
    random.seed(0)


def record_floor(checkpoint, margin=DEFAULT_MARGIN, command=None):
    """
    Measure ``checkpoint`` on the regression parts; return the floor document (a dict).

    ``margin`` (>= 0, F units) is subtracted from each measured figure; floors never go
    below 0. Raises FileNotFoundError / ``CheckpointError`` naming the file.
    """
    if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
        raise ValueError(f'--margin must be a finite number >= 0, got {margin!r}')
    hashes = checkpoint_hashes(checkpoint)
    seed_everything()
    planner = load_planner(checkpoint)
    for metadata in planner_metadata(planner):
        check_not_training_seeds(metadata)
    settings = planner.resolved()
    samples = []
    for category, seed in REGRESSION_PARTS:
        _, record = measure_part(planner, category, seed)
        record['floor'] = max(0.0, record['matched_fscore'] - margin)
        samples.append(record)
    return {
        'format': FLOOR_FORMAT,
        'format_version': FLOOR_FORMAT_VERSION,
        'checkpoint': str(checkpoint),
        **hashes,
        'normalization_scale_m': planner.normalization_scale,
        'margin': float(margin),
        'quality_figure': 'matched_fscore: mean over GT paths of the F-score (ap_dtw, '
                          f'delta={ap_dtw.DELTA}, theta={ap_dtw.THETA_DEG} deg) of the '
                          'one-to-one optimally matched kept path; unmatched GT counts 0',
        'cloud_points': CLOUD_POINTS,
        'num_waypoints': settings.num_waypoints,
        'input_points': settings.input_points,
        'confidence_threshold': settings.confidence_threshold,
        'max_paths': settings.max_paths,
        'parts': [[category, seed] for category, seed in REGRESSION_PARTS],
        'samples': samples,
        'command': command,
        'date': datetime.datetime.now(datetime.timezone.utc).isoformat(timespec='seconds'),
    }


def main(argv=None):
    """Parse the command line, record the floor, write the JSON; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--checkpoint', required=True,
                        help='X.safetensors (with X.json beside it)')
    parser.add_argument('--out', help='floor JSON to write (default: X.floor.json beside it)')
    parser.add_argument('--margin', type=float, default=DEFAULT_MARGIN,
                        help=f'floor = measured - margin, >= 0 (default {DEFAULT_MARGIN})')
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else list(argv)
    command = shlex.join(['python', 'scripts/record_quality_floor.py', *argv])
    try:
        document = record_floor(args.checkpoint, args.margin, command)
    except (ValueError, FileNotFoundError) as error:
        print(f'record_quality_floor: error: {error}', file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else floor_path_for(args.checkpoint)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, indent=2) + '\n')
    for sample in document['samples']:
        print(f"{sample['name']}: {sample['num_paths']} paths (GT {sample['gt_paths']}), "
              f"matched F {sample['matched_fscore']:.4f}, floor {sample['floor']:.4f}")
    print(f'wrote {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
