#!/usr/bin/env python3
"""
Compare training runs by their held-out learning curves: a table and one PNG.

    python scripts/learning_curves.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] --out curves.png

Reads each run's ``metrics.jsonl`` (``foldpath train``'s log). For every held-out evaluation
it prints the step, the parts seen, the training minutes (the logged windows' samples over
their samples/s, i.e. time in training steps, evaluations excluded), and the held-out
position error, orientation error (1 - cos), F-score proxy and recall at F >= 0.5. The PNG
plots position error and F-proxy against parts seen and against training minutes, so runs of
different speed (model sizes) compare at equal CPU time as well as at equal data.

A run warm-started (``foldpath train --init``) from another run's checkpoint at step S is put
after it with ``--continues LABEL=BASE_LABEL@S``: its parts and minutes start at the base
run's at step S (the base's evaluation there), so a second schedule continues the first's
curve.
"""
import argparse
from pathlib import Path
import sys


def curve(run_dir):
    """Return the run's held-out records, each with ``samples`` and ``minutes`` added."""
    import json

    from foldpath_ros.train.curves import read_metrics

    run_dir = Path(run_dir)
    batch = int(json.loads((run_dir / 'run_config.json').read_text())['train']['batch_size'])
    seconds, last_samples = 0.0, 0
    out = []
    for record in read_metrics(run_dir / 'metrics.jsonl'):
        if record.get('kind') == 'train':
            samples = int(record['samples_seen'])
            if record.get('samples_per_s'):
                seconds += max(samples - last_samples, 0) / float(record['samples_per_s'])
            last_samples = samples
        elif record.get('kind') == 'eval':
            out.append(dict(record, samples=int(record['step']) * batch,
                            minutes=seconds / 60.0))
    return out


def main(argv=None):
    """Print the table and write the PNG; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[1])
    parser.add_argument('runs', nargs='+', metavar='LABEL=RUN_DIR')
    parser.add_argument('--out', type=Path, help='PNG to write')
    parser.add_argument('--max-minutes', type=float, default=None,
                        help='only the evaluations within this many training minutes')
    parser.add_argument('--continues', action='append', default=[],
                        metavar='LABEL=BASE_LABEL@STEP',
                        help="run LABEL was warm-started from BASE_LABEL's step STEP: offset "
                        'its parts and minutes by the base run at that step (repeatable)')
    args = parser.parse_args(argv)
    curves = {}
    for spec in args.runs:
        label, sep, folder = spec.rpartition('=')
        if not sep:
            label, folder = Path(spec).name, spec
        needed = ('metrics.jsonl', 'run_config.json')
        if not all((Path(folder) / name).is_file() for name in needed):
            print(f'{folder}: no metrics.jsonl and run_config.json (not a run folder)',
                  file=sys.stderr)
            return 2
        curves[label] = [r for r in curve(folder)
                         if args.max_minutes is None or r['minutes'] <= args.max_minutes]
    for spec in args.continues:
        label, _, rest = spec.partition('=')
        base, _, step = rest.rpartition('@')
        if label not in curves or base not in curves or not step.isdigit():
            print(f'--continues {spec}: expected LABEL=BASE_LABEL@STEP with both labels among '
                  'the runs', file=sys.stderr)
            return 2
        at = [r for r in curves[base] if r['step'] == int(step)]
        if not at:
            print(f'--continues {spec}: {base} has no evaluation at step {step}',
                  file=sys.stderr)
            return 2
        curves[label] = [dict(r, samples=r['samples'] + at[0]['samples'],
                              minutes=r['minutes'] + at[0]['minutes']) for r in curves[label]]
    print('| run | step | parts seen | train min | position | orientation | F-proxy | '
          'recall@0.5 |')
    print('|---|---|---|---|---|---|---|---|')
    for label, records in curves.items():
        for r in records:
            print(f"| {label} | {r['step']} | {r['samples']} | {r['minutes']:.1f} | "
                  f"{r['position']:.3f} | {r['orientation']:.4f} | {r.get('fproxy', 0):.3f} | "
                  f"{r.get('recall50', 0):.3f} |")
    if args.out:
        import matplotlib

        matplotlib.use('Agg')
        import matplotlib.pyplot as plt

        figure, axes = plt.subplots(2, 2, figsize=(11, 7))
        for label, records in curves.items():
            for column, x_key in enumerate(('samples', 'minutes')):
                xs = [r[x_key] for r in records]
                axes[0, column].plot(xs, [r['position'] for r in records], marker='o',
                                     markersize=3, label=label)
                axes[1, column].plot(xs, [r.get('fproxy', 0.0) for r in records], marker='o',
                                     markersize=3, label=label)
        for column, x_label in enumerate(('parts seen', 'training minutes (2 CPU cores)')):
            axes[0, column].set_ylabel('held-out position error (normalised)')
            axes[1, column].set_ylabel('held-out F-score proxy')
            axes[1, column].set_xlabel(x_label)
            axes[0, column].legend(fontsize=7)
        figure.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(args.out, dpi=90)
        print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
