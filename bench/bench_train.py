"""
Benchmark FoldPath training throughput (samples/s) against a straightforward baseline.

Both sides run the same ``configs/small.yaml`` network, the same procedural parts (generated
before timing, so data generation is not measured) and the whole optimizer step: augmentation,
collation, GT resampling, Hungarian matching, forward, backward, gradient clipping, Adam.

* ``ours``: :class:`foldpath_ros.train.trainer.Trainer` as ``foldpath train`` runs it: batched
  matching cost, path head with gradient for matched queries only (``match_waypoints``), the
  model's QuickFPS + KD-tree ball query, fused ReLU + max-pool in the set abstraction, and on
  one process the batch split into one single-threaded share per torch thread.
* ``baseline``: the straightforward pure-PyTorch version of the same step: the path head for
  every query at every ``s`` (``match_waypoints: null``), a matching cost filled pair by pair in
  Python, farthest point sampling as a torch loop, the textbook ball query that sorts the
  full ``[B, S, N]`` distance tensor, ReLU then ``max(dim=2)``, and the whole batch in one pass
  on torch's threads.

The issue's reference for a plain pure-PyTorch version is 16 samples/s (2048 points, C=128,
H=256, N=24, T=32, batch 16, 2 cores); target: ours >= 2x that. The defaults are that workload
(``configs/small.yaml`` with N overridden to the issue's 24; ``--queries 32`` runs the
preset's own N). Run on an otherwise idle
machine: ``python bench/bench_train.py`` (``--help`` for options). Prints both throughputs
and their ratio, each the best of ``--repeats`` timed windows, alternating the two sides.
"""
import argparse
import contextlib
from dataclasses import replace
from pathlib import Path
import tempfile
import time

from foldpath_ros.data.streaming import procedural_scale_factor, StreamingParts
from foldpath_ros.model import path_head, pointnet2, threads
from foldpath_ros.model.config import load_config_file
from foldpath_ros.train import criterion
from foldpath_ros.train.config import TrainConfig
from foldpath_ros.train.matcher import Match
from foldpath_ros.train.sources import MapData
from foldpath_ros.train.trainer import Trainer
import numpy as np
from scipy.optimize import linear_sum_assignment
import torch

CONFIGS = Path(__file__).resolve().parents[1] / 'configs'
CATEGORIES = ('cuboids', 'windows', 'shelves', 'containers')


def textbook_ball_query(centroids, points, radius, num_neighbours):
    """Return ball-query indices [B, S, K] the textbook way: sort every distance row."""
    distance = ((centroids.unsqueeze(2) - points.unsqueeze(1)) ** 2).sum(-1)  # (B, S, N)
    order = distance.argsort(dim=-1)  # (B, S, N) full sort
    indices = order[..., :num_neighbours]  # (B, S, K)
    nearest = torch.gather(distance, -1, indices)
    return torch.where(nearest > radius * radius, indices[..., :1].expand_as(indices), indices)


@torch.no_grad()
def loop_matcher(pred_positions, target_positions, target_mask):
    """Return a Match with the cost filled pair by pair in Python (the straightforward way)."""
    query_index, target_index = [], []
    for b in range(pred_positions.shape[0]):
        real = torch.nonzero(target_mask[b]).flatten().tolist()
        cost = np.zeros((pred_positions.shape[1], len(real)))
        for n in range(pred_positions.shape[1]):
            for column, g in enumerate(real):
                cost[n, column] = float((pred_positions[b, n] - target_positions[b, g])
                                        .norm(dim=-1).mean())
        rows, cols = linear_sum_assignment(cost)
        query_index.append(torch.as_tensor(rows, dtype=torch.int64))
        target_index.append(torch.as_tensor(np.asarray(real, dtype=np.int64)[cols]))
    return Match(query_index=query_index, target_index=target_index)


def relu_then_max(y):
    """Return ``ReLU(y).max(dim=2)`` values the straightforward way (two autograd nodes)."""
    return torch.relu(y).max(dim=2).values


def one_pass(run, items, device, floats=None):
    """Run the whole batch in one pass on torch's own threads (no per-thread shares)."""
    run(0, items)


@contextlib.contextmanager
def straightforward():
    """Swap in the baseline's FPS, ball query, pooling, matcher, threading for the block."""
    saved = (pointnet2.farthest_point_sample, pointnet2.ball_query, pointnet2.relu_max_pool,
             criterion.hungarian_match, threads.split_threads, path_head.split_threads)
    pointnet2.farthest_point_sample = pointnet2.farthest_point_sample_torch
    pointnet2.ball_query = textbook_ball_query
    pointnet2.relu_max_pool = relu_then_max
    criterion.hungarian_match = loop_matcher
    threads.split_threads = path_head.split_threads = one_pass
    try:
        yield
    finally:
        (pointnet2.farthest_point_sample, pointnet2.ball_query, pointnet2.relu_max_pool,
         criterion.hungarian_match, threads.split_threads, path_head.split_threads) = saved


def make_trainer(model_config, train_config, items, out_dir):
    """Return a Trainer on ``items`` writing into ``out_dir`` (no held-out set)."""
    data = MapData(items, train_config, 0, 1)
    return Trainer(model_config, train_config, out_dir, data, [], 1.0, list(CATEGORIES),
                   progress=False)


def samples_per_second(trainer, batches, steps):
    """Return samples/s of ``steps`` optimizer steps over ``batches`` (lists of items)."""
    start = time.perf_counter()
    for index in range(steps):
        trainer.train_step(batches[index % len(batches)])
    elapsed = time.perf_counter() - start
    return steps * len(batches[0]) / elapsed


def main(argv=None):
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--config', default=str(CONFIGS / 'small.yaml'))
    parser.add_argument('--threads', type=int, default=2)
    parser.add_argument('--batch', type=int, default=16)
    parser.add_argument('--waypoints', type=int, default=32, help='T of every step')
    parser.add_argument('--queries', type=int, default=24,
                        help="N (the issue's workload: 24; 0 keeps the config's, 32 in small)")
    parser.add_argument('--steps', type=int, default=4, help='steps per timed window')
    parser.add_argument('--repeats', type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    model_config, _ = load_config_file(args.config)
    model_config = replace(model_config, train_waypoints=args.waypoints,
                           num_queries=args.queries or model_config.num_queries)
    stream = StreamingParts(CATEGORIES, seed_start=30_000_000,
                            num_points=model_config.num_points,
                            scale=procedural_scale_factor(CATEGORIES), length=10 ** 6)
    items = [stream.item(i) for i in range(args.batch * 2)]
    batches = [items[:args.batch], items[args.batch:]]
    common = {'batch_size': args.batch, 'epochs': 1, 'workers': 0, 'checkpoint_minutes': 0.0,
              'waypoint_spacing_m': None, 'max_steps': 10 ** 6}
    ours_config = TrainConfig(**common)
    base_config = TrainConfig(match_waypoints=None, **common)
    results = {'ours': [], 'baseline': []}
    with tempfile.TemporaryDirectory() as tmp:
        ours = make_trainer(model_config, ours_config, items, Path(tmp) / 'ours')
        base = make_trainer(model_config, base_config, items, Path(tmp) / 'base')
        samples_per_second(ours, batches, 1)  # warm-up
        with straightforward():
            samples_per_second(base, batches, 1)
        for _ in range(args.repeats):
            results['ours'].append(samples_per_second(ours, batches, args.steps))
            with straightforward():
                results['baseline'].append(samples_per_second(base, batches, args.steps))
    best = {name: max(values) for name, values in results.items()}
    print(f'training throughput, {Path(args.config).name}: P={model_config.num_points} '
          f'C={model_config.width} H={model_config.head.hidden_dim} '
          f'N={model_config.num_queries} T={args.waypoints} batch {args.batch}, '
          f'{args.threads} threads')
    for name in ('baseline', 'ours'):
        print(f'  {name:9s} {best[name]:7.2f} samples/s   (windows: '
              + ', '.join(f'{v:.2f}' for v in results[name]) + ')')
    print(f'  ratio ours / baseline: {best["ours"] / best["baseline"]:.2f}x   '
          f'ours / issue reference (16 samples/s): {best["ours"] / 16.0:.2f}x')


if __name__ == '__main__':
    main()
