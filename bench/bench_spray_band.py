"""
Benchmark of the retimer's spraying band on network and expert paths, against no smoothing.

The gun fires only within +-2 % of the spray speed (``retime.SPRAY_SPEED_BAND``). A network
path's passes wobble by 1-3 mm in the face's plane over centimetres; at constant speed that
wobble's third derivative alone is jerk (``|p'''| v^3``), so the retimer slows down and the
gun stops. ``RetimeLimits.position_smoothing`` smooths every path at least that much (a
FITPACK smoothing spline, its deviation still bounded). This bench retimes, on a split's
parts, the paths the planner would publish (above 0.5, duplicates out, low-pass filtered and
snapped as the card scores them) at each ``--smoothing`` value, and prints per category:

- band: share of the paths' arc length (between the first and the last spraying sample)
  that is sprayed, network paths and, as the reference, the expert's (retimed as they are);
- spraying and total seconds per part, the largest deviation from the input polyline, the
  retiming wall time, and the paths the retimer refused;
- optionally, paint coverage of the expert's film on the first ``--coverage-samples`` parts;
- the same for the expert's paths planned as if the network had predicted them exactly
  (resampled at ``--waypoints`` poses evenly along their arc length, as the network samples
  its paths, low-pass filtered, then retimed with the value): what the smoothing costs a
  perfect prediction;

and each value's ratio against ``0`` (no smoothing beyond the estimated noise), measured in
the same run. Choose the value on the training split (the default), not on the test parts
the card reports.

Run: ``python bench/bench_spray_band.py --pred PRED`` where ``PRED`` comes from
``foldpath eval --checkpoint models/foldpath_small.set.json --data data/procedural --split
train --max-samples 20 --no-coverage --out runs/train20_set`` (``PRED`` =
``runs/train20_set/predictions``), or ``--checkpoint CKPT`` to predict here first.
"""

import argparse
import dataclasses
import os
import tempfile
import time

import numpy as np


def band_share(trajectories):
    """Return (sprayed m, m between the first and last spraying sample) of ``trajectories``."""
    from foldpath_ros.execution.retime import sprayed_length

    sprayed = window = 0.0
    for trajectory in trajectories:
        s, spraying = trajectory.arc_length, trajectory.spraying
        if not spraying.any():
            continue
        low, high = s[spraying].min(), s[spraying].max()
        steps = np.diff(s)
        inside = ((s[1:] + s[:-1]) / 2 >= low) & ((s[1:] + s[:-1]) / 2 <= high)
        window += float(steps[inside].sum())
        sprayed += sprayed_length(trajectory)  # every spraying step lies in the window
    return sprayed, window


def spraying_seconds(trajectories):
    """Return the seconds the gun fires over ``trajectories``."""
    total = 0.0
    for trajectory in trajectories:
        steps = np.diff(trajectory.t)
        total += float(steps[trajectory.spraying[1:] & trajectory.spraying[:-1]].sum())
    return total


def load_parts(pred_root, data, category, split, count):
    """Return ``[(sample, published paths)]`` for the first ``count`` parts, as scored."""
    from foldpath_ros.data import paintnet
    from foldpath_ros.metrics import scoring

    options = scoring.ScoreOptions()
    scale = paintnet.dataset_scale_factor(data, [category])
    parts = []
    for index, name in enumerate(paintnet.read_split(data, category, split)[:count]):
        sample, prediction, _, _, _ = scoring._ap_input(
            pred_root, data, category, name, index, options, scale)
        keep = scoring._confident(prediction, options.confidence_threshold)
        _, published = scoring._published(prediction, keep, options)
        parts.append((sample, published))
    return parts


def measure(parts, limits, coverage_samples, references):
    """Retime every part's published paths with ``limits``; return a dict of totals."""
    from foldpath_ros.execution import retime_all
    from foldpath_ros.metrics import coverage as paint

    row = {'sprayed': 0.0, 'window': 0.0, 'spray_s': 0.0, 'total_s': 0.0, 'deviation': 0.0,
           'seconds': 0.0, 'skipped': 0, 'coverage': []}
    for index, (sample, published) in enumerate(parts):
        start = time.perf_counter()
        trajectories, skipped = retime_all(published, limits)
        row['seconds'] += time.perf_counter() - start
        sprayed, window = band_share(trajectories)
        row['sprayed'] += sprayed
        row['window'] += window
        row['spray_s'] += spraying_seconds(trajectories)
        row['total_s'] += sum(t.duration for t in trajectories)
        row['deviation'] = max([row['deviation']] + [t.max_deviation for t in trajectories])
        row['skipped'] += skipped
        if index < coverage_samples:
            mesh, reference = references[index]
            film = paint.simulate_thickness(mesh, trajectories)
            row['coverage'].append(paint.coverage(reference, film, mesh.areas).coverage_percent)
    return row


def expert_reference(parts, limits, coverage_samples):
    """Return (the expert's totals, [(paint mesh, film)] of the coverage parts)."""
    from foldpath_ros.execution import retime_all
    from foldpath_ros.metrics import coverage as paint

    references = []
    expert_parts = [(sample, sample.paths) for sample, _ in parts]
    for sample, _ in parts[:coverage_samples]:
        mesh = paint.PaintMesh(sample.mesh)
        references.append((mesh, paint.simulate_thickness(
            mesh, retime_all(sample.paths, limits)[0])))
    return measure(expert_parts, limits, 0, references), references


def line(label, row, parts, base=None):
    """Format one row, with ratios against ``base`` when given."""
    band = row['sprayed'] / max(row['window'], 1e-12)
    text = (f'  {label:<22} band {band:6.3f}  spray {row["spray_s"] / parts:6.1f} s/part  '
            f'total {row["total_s"] / parts:6.1f} s/part  max dev {1e3 * row["deviation"]:5.1f} mm'
            f'  retime {row["seconds"] / parts:5.2f} s/part  refused {row["skipped"]}')
    if row['coverage']:
        text += f'  coverage {np.mean(row["coverage"]):5.1f} %'
    if base is not None:
        base_band = base['sprayed'] / max(base['window'], 1e-12)
        text += (f'  | x{band / base_band:.3f} band, x{row["spray_s"] / base["spray_s"]:.3f} '
                 f'spray s, x{row["total_s"] / base["total_s"]:.3f} total s, '
                 f'x{row["seconds"] / base["seconds"]:.2f} time')
    return text


def main():
    """Run the benchmark; print one block per category."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument('--pred', help='predictions folder (the predictions layout)')
    source.add_argument('--checkpoint', help='checkpoint or model set to predict with first')
    parser.add_argument('--data', default='data/procedural')
    parser.add_argument('--split', default='train', choices=('train', 'test'))
    parser.add_argument('--categories', nargs='+',
                        default=['cuboids', 'windows', 'shelves', 'containers'])
    parser.add_argument('--max-samples', type=int, default=10)
    parser.add_argument('--coverage-samples', type=int, default=5)
    parser.add_argument('--waypoints', type=int, default=384,
                        help="poses per path of the exact predictions (the shipped models' "
                        'test_waypoints)')
    parser.add_argument('--smoothing', default='0,0.0015,0.0025,0.004',
                        help='comma-separated position_smoothing values (m); the first is the '
                             'baseline')
    parser.add_argument('--jerk-fraction', default=None,
                        help="comma-separated shares of max_jerk the retimer's pointwise "
                        'speed cap may take (zones.GEOMETRIC_JERK_FRACTION, set in this '
                        'process for each block; default: its current value only); the '
                        'first is the baseline')
    args = parser.parse_args()
    os.environ.setdefault('OMP_NUM_THREADS', '1')
    from foldpath_ros.data.sampling import resample_path
    from foldpath_ros.execution import RetimeLimits, smooth_path
    from foldpath_ros.execution import zones
    from foldpath_ros.execution.path_filter import DEFAULT_SIGMA

    values = [float(value) for value in args.smoothing.split(',')]
    fractions = ([zones.GEOMETRIC_JERK_FRACTION] if args.jerk_fraction is None
                 else [float(value) for value in args.jerk_fraction.split(',')])
    pred_root = args.pred
    if pred_root is None:
        from foldpath_ros.metrics.commands import predict_checkpoint
        pred_root = tempfile.mkdtemp(prefix='bench_spray_band_')
        predict_checkpoint(args.checkpoint, args.data, args.split, args.categories, pred_root,
                           max_samples=args.max_samples)
    limits = RetimeLimits()
    print(f'{args.split} split, first {args.max_samples} parts per category, coverage on '
          f'{args.coverage_samples}; limits {dataclasses.asdict(limits)}')
    default_fraction = zones.GEOMETRIC_JERK_FRACTION
    for category in args.categories:
        parts = load_parts(pred_root, args.data, category, args.split, args.max_samples)
        coverage_samples = min(args.coverage_samples, len(parts))
        print(f'{category} ({len(parts)} parts, '
              f'{sum(len(p) for _, p in parts) / len(parts):.1f} published paths/part):')
        even = np.linspace(-1.0, 1.0, args.waypoints)
        oracle = [(sample, [smooth_path(resample_path(path, even), DEFAULT_SIGMA)
                            for path in sample.paths]) for sample, _ in parts]
        bases = {}
        for fraction in fractions:
            zones.GEOMETRIC_JERK_FRACTION = fraction
            try:
                # the reference film is the expert's retimed with the same retimer
                expert, references = expert_reference(parts, limits, coverage_samples)
                print(line(f'expert j{fraction:g}', expert, len(parts), bases.get('expert')))
                bases.setdefault('expert', expert)
                for label, planned in (('network', parts), ('exact', oracle)):
                    for value in values:
                        row = measure(planned,
                                      dataclasses.replace(limits, position_smoothing=value),
                                      coverage_samples, references)
                        print(line(f'{label} {1e3 * value:.1f} mm j{fraction:g}', row,
                                   len(parts), bases.get(label)), flush=True)
                        bases.setdefault(label, row)
            finally:
                zones.GEOMETRIC_JERK_FRACTION = default_fraction


if __name__ == '__main__':
    main()
