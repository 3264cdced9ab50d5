#!/usr/bin/env python3
"""
Where a category's AP is lost: each expert stroke's best F, by spray direction and length.

    python scripts/stroke_breakdown.py --pred reports/set/predictions --data data/procedural \
        --category shelves --max-samples 50

It scores the predictions as ``foldpath score`` ranks them for AP
(:func:`foldpath_ros.metrics.scoring.fscore_matrices`: the same surface snap, normalisation
and tolerances) and prints:

- AP<sub>DTW</sub> and AP<sup>50</sup> ranked by the predictions' confidences, as the card
  reports them, and ranked instead by each prediction's own best F against the part's expert
  strokes: when the two agree, the confidence head ranks as well as the paths allow and only
  better paths raise AP (a duplicate gets its original's best F too, so this ranking is not
  an upper bound, only the ranking's share of the loss);
- for every expert stroke its best F over the part's predictions (whatever their confidence),
  summarised over all strokes and grouped by the stroke's spray direction (the axis and sign
  of its mean gun direction, in the data's frame: for the procedural shelves -y is the outer
  back, +y the compartments' back walls, +-x the side walls, +-z tops, ceilings and floors)
  and by its length: the mean, and the shares below 0.5 (missed at AP<sup>50</sup>) and at or
  above 0.9;
- why a stroke has no path the node would publish at F >= 0.5: every stroke counted once as
  ``published`` (one at or above the confidence threshold that the node keeps), else
  ``below_threshold`` (a good one only under the threshold), ``duplicate`` (a good one the
  node drops as a repeat of a more confident path, :func:`scoring.fscore_matrices`'
  ``with_duplicates``) or ``not_predicted`` (none at F >= 0.5); and the same classes weighed by
  length, per spray direction: each stroke's share of its part's stroke length, averaged over
  the parts (what coverage loses is area, and one long raster can be a quarter of a part);
- the published false positives: how many paths the node would publish have no stroke at
  F >= 0.5, and their median confidence (how much a lower threshold would buy of them);
- the paths the node would publish grouped by their own spray direction: how many, their
  mean confidence and their mean best F (which groups the confidence head ranks too high).

No retiming or coverage: under a minute on 50 parts with ``--workers 2``.
"""
import argparse
from pathlib import Path
import sys

import numpy as np

LENGTH_BINS_M = (0.0, 0.5, 1.0, 2.0, 5.0, np.inf)
UNPAINTED = ('published', 'below_threshold', 'duplicate', 'not_predicted')
GOOD_F = 0.5
"""F at which a path counts as painting a stroke (AP_DTW's lowest tau)."""


def unpainted_reason(column, published, duplicates):
    """
    Return one of :data:`UNPAINTED` for a stroke.

    ``column`` (N,) the predictions' F on it, ``published`` (N,) bool the predictions the node
    publishes, ``duplicates`` (N,) bool those it drops as repeats.
    """
    good = np.asarray(column) >= GOOD_F
    if np.any(good & published):
        return 'published'
    if np.any(good & ~duplicates):
        return 'below_threshold'
    return 'duplicate' if np.any(good) else 'not_predicted'


def direction_group(poses):
    """Return ``'+x'`` ... ``'-z'``: the dominant axis and sign of a path's mean direction."""
    mean = np.asarray(poses, dtype=np.float64)[:, 3:6].mean(axis=0)
    axis = int(np.argmax(np.abs(mean)))
    return ('+' if mean[axis] >= 0 else '-') + 'xyz'[axis]


def summary(best):
    """Return ``{'strokes', 'best_f', 'below_0.5', 'at_least_0.9'}`` of best-F values."""
    best = np.asarray(best, dtype=np.float64)
    return {'strokes': int(best.size), 'best_f': float(best.mean()),
            'below_0.5': float(np.mean(best < 0.5)), 'at_least_0.9': float(np.mean(best >= 0.9))}


def breakdown(pred_root, data_root, category, split='test', max_samples=50, workers=1):
    """
    Return the breakdown the module docstring describes, as a dict.

    Keys: ``'by_confidence'`` and ``'by_best_f'`` (:func:`ap_dtw.ap_summary` of each ranking),
    ``'all'``, ``'by_direction'`` and ``'by_length'`` (:func:`summary` of the strokes' best F;
    length groups named ``'0.5-1 m'``), ``'unpainted'`` (stroke counts by
    :data:`UNPAINTED`), ``'unpainted_length'`` (``{reason: {direction: share}}``, the strokes'
    mean share of their part's stroke length, 0-1, summing to 1), ``'published_false'``
    (``{'paths', 'median_confidence'}``), ``'published_by_direction'`` (``{group: {'paths',
    'confidence', 'best_f'}}`` of the published paths by their own spray direction),
    ``'samples'``.
    """
    from foldpath_ros.data import paintnet
    from foldpath_ros.data.sampling import arc_length
    from foldpath_ros.metrics import ap_dtw, scoring
    from foldpath_ros.metrics.predictions import read_prediction

    options = scoring.ScoreOptions(max_samples=max_samples, workers=workers)
    fscores, confidences, duplicates = scoring.fscore_matrices(
        pred_root, data_root, category, split=split, options=options, with_duplicates=True)
    names = paintnet.read_split(data_root, category, split)[:max_samples]
    # each prediction's best F over its part's strokes, and each stroke's over the predictions
    own_best = [f.max(axis=1) if f.size else np.zeros(f.shape[0]) for f in fscores]
    best, groups, lengths = [], [], []
    unpainted = dict.fromkeys(UNPAINTED, 0)
    unpainted_length = {reason: {} for reason in UNPAINTED}
    false_confidences = []
    by_prediction = {}  # spray group -> [(confidence, best F)] of the published paths
    for matrix, conf, dup, own, name in zip(fscores, confidences, duplicates, own_best, names):
        published = (conf >= options.confidence_threshold) & ~dup
        false_confidences.extend(conf[published & (own < GOOD_F)].tolist())
        predicted = read_prediction(pred_root, category, name).paths
        for index in np.flatnonzero(published):
            by_prediction.setdefault(direction_group(predicted[index]), []).append(
                (float(conf[index]), float(own[index])))
        # the strokes only: fscore_matrices has read the meshes it needed for the snap
        paths = paintnet.read_trajectory(Path(data_root) / category / name
                                         / paintnet.TRAJECTORY_FILE)
        part_groups = [direction_group(poses) for poses in paths]
        part_lengths = [float(arc_length(poses[:, :3])[-1]) for poses in paths]
        weight = 1.0 / (sum(part_lengths) * len(names))  # a stroke's share, averaged over parts
        for g, (group, length) in enumerate(zip(part_groups, part_lengths)):
            reason = unpainted_reason(matrix[:, g], published, dup)
            unpainted[reason] += 1
            shares = unpainted_length[reason]
            shares[group] = shares.get(group, 0.0) + length * weight
        best.append(matrix.max(axis=0) if matrix.size else np.zeros(matrix.shape[1]))
        groups.extend(part_groups)
        lengths.extend(part_lengths)
    best, groups, lengths = np.concatenate(best), np.asarray(groups), np.asarray(lengths)
    by_length = {}
    for low, high in zip(LENGTH_BINS_M[:-1], LENGTH_BINS_M[1:]):
        inside = (lengths >= low) & (lengths < high)
        if inside.any():
            label = f'{low:g}-{high:g} m' if np.isfinite(high) else f'{low:g} m or more'
            by_length[label] = summary(best[inside])
    return {'samples': len(names),
            'by_confidence': ap_dtw.ap_summary(fscores, confidences),
            'by_best_f': ap_dtw.ap_summary(fscores, own_best),
            'all': summary(best),
            'by_direction': {group: summary(best[groups == group])
                             for group in sorted(set(groups.tolist()))},
            'by_length': by_length,
            'unpainted': unpainted,
            'unpainted_length': {reason: dict(sorted(shares.items()))
                                 for reason, shares in unpainted_length.items()},
            'published_by_direction': {
                group: {'paths': len(pairs),
                        'confidence': float(np.mean([c for c, _ in pairs])),
                        'best_f': float(np.mean([f for _, f in pairs]))}
                for group, pairs in sorted(by_prediction.items())},
            'published_false': {'paths': len(false_confidences),
                                'median_confidence': (float(np.median(false_confidences))
                                                      if false_confidences else None)}}


def _row(label, values):
    return (f'| {label} | {values["strokes"]} | {values["best_f"]:.3f} | '
            f'{100 * values["below_0.5"]:.1f} | {100 * values["at_least_0.9"]:.1f} |')


def main(argv=None):
    """Print the breakdown as Markdown; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--pred', required=True, help='predictions folder (foldpath eval/score)')
    parser.add_argument('--data', required=True, help='PaintNet-format data set')
    parser.add_argument('--category', required=True)
    parser.add_argument('--split', default='test')
    parser.add_argument('--max-samples', type=int, default=50)
    parser.add_argument('--workers', type=int, default=1)
    args = parser.parse_args(argv)
    try:
        result = breakdown(args.pred, args.data, args.category, args.split, args.max_samples,
                           args.workers)
    except (OSError, ValueError) as error:
        print(f'stroke_breakdown: {error}', file=sys.stderr)
        return 2
    conf, own = result['by_confidence'], result['by_best_f']
    print(f'{args.category}, {result["samples"]} {args.split} parts: AP_DTW '
          f'{conf["AP_DTW"]:.1f} (AP50 {conf["AP_DTW_50"]:.1f}) ranked by confidence, '
          f"{own['AP_DTW']:.1f} ({own['AP_DTW_50']:.1f}) ranked by each prediction's best F")
    print('\n| strokes | number | mean best F | % below 0.5 | % at least 0.9 |\n'
          '|---|---|---|---|---|')
    print(_row('all', result['all']))
    for group, values in result['by_direction'].items():
        print(_row(f'spray {group}', values))
    for label, values in result['by_length'].items():
        print(_row(label, values))
    print('\nstrokes by their best path the node would publish (F >= 0.5): '
          + ', '.join(f'{key} {count}' for key, count in result['unpainted'].items()))
    for reason, shares in result['unpainted_length'].items():
        if reason != 'published' and shares:
            print(f"{reason}, % of a part's stroke length (mean over parts): "
                  + ', '.join(f'spray {group} {100 * share:.2f}'
                              for group, share in shares.items()))
    print('\n| published paths | number | mean confidence | mean best F |\n|---|---|---|---|')
    for group, values in result['published_by_direction'].items():
        print(f"| spray {group} | {values['paths']} | {values['confidence']:.2f} | "
              f"{values['best_f']:.2f} |")
    false = result['published_false']
    if false['paths']:
        print(f"published paths with no stroke at F >= 0.5: {false['paths']}, median "
              f"confidence {false['median_confidence']:.2f}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
