"""
Benchmark test-time waypoints by length: the planner's cost of ``waypoint_spacing``.

For the first test part of each category (``--data``, a 20,000-point scan of its mesh), plans
with the shipped model set at ``waypoint_spacing`` 0 (every path at the checkpoint's 384
waypoints, the baseline) and at ``--spacing``, alternating, ``--repeats`` times each, and
prints per category the median network and total plan times (ms), their ratios against the
baseline timed in the same run, the paths published and the most poses of one published path.
The retiming runs in the planning process (``retime_workers`` 1) so that both settings see
the same machine.

Run: ``python bench/bench_waypoint_spacing.py --data data/procedural`` (``--help``).
"""
import argparse
import json
import os
from pathlib import Path
import statistics

import numpy as np


def scan(data, category, points):
    """Return the first test part's name and a seeded ``(points, 3)`` scan of its mesh (m)."""
    from foldpath_ros.data import paintnet
    from foldpath_ros.data.surface import sample_surface

    name = paintnet.read_split(data, category, 'test')[0]
    sample = paintnet.read_sample(Path(data) / category / name)
    return name, sample_surface(sample.mesh.vertices, sample.mesh.faces, points,
                                np.random.default_rng(0))


def main(argv=None):
    """Run the benchmark; print one JSON line per category."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[1])
    parser.add_argument('--data', required=True, help='PaintNet-format data set folder')
    parser.add_argument('--checkpoint', default=None, help='default: the shipped model set')
    parser.add_argument('--categories', nargs='+',
                        default=['cuboids', 'windows', 'shelves', 'containers'])
    parser.add_argument('--spacing', type=float, default=0.02, help='m (default 0.02)')
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--points', type=int, default=20000, help='scan points per part')
    args = parser.parse_args(argv)
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

    from foldpath_ros.planner import Planner, PlannerSettings, shipped_model_path

    planner = Planner.from_checkpoint(args.checkpoint or shipped_model_path())
    for category in args.categories:
        name, cloud = scan(args.data, category, args.points)
        times = {0.0: [], args.spacing: []}
        last = {}
        planner.plan(cloud, PlannerSettings(retime_workers=1))  # warm-up
        for _ in range(args.repeats):
            for spacing in times:
                plan = planner.plan(cloud, PlannerSettings(waypoint_spacing=spacing,
                                                           retime_workers=1))
                times[spacing].append((plan.timings['network'], plan.timings['total']))
                last[spacing] = plan
        row = {'category': category, 'part': name}
        for spacing, values in times.items():
            key = 'baseline' if spacing == 0.0 else f'spacing_{spacing:g}'
            row[key] = {
                'network_ms': round(statistics.median(v[0] for v in values)),
                'total_ms': round(statistics.median(v[1] for v in values)),
                'paths': last[spacing].num_paths,
                'published_poses_max': int(max(
                    (len(path) for path in last[spacing].paths), default=0))}
        base, dense = row['baseline'], row[f'spacing_{args.spacing:g}']
        row['network_ratio'] = round(dense['network_ms'] / base['network_ms'], 2)
        row['total_ratio'] = round(dense['total_ms'] / base['total_ms'], 2)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
