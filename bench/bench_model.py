"""
Benchmark the FoldPath network on the CPU against baselines timed in the same run.

Reports, for each preset (``configs/<name>.yaml``):

* forward latency at ``T`` waypoints, batch 1 (ms, best of ``--repeats``), its FLOPs (counted
  with ``torch.utils.flop_counter.FlopCounterMode``) and the ratio to a dense fp32 matmul of
  the same FLOP count timed in the same run (1.0 = as fast as the machine multiplies);
* ``predict`` latency when the path head runs for only ``--kept`` queries (the planner's case);
* a training step (forward, backward, Adam) at ``--train-batch`` x ``--train-waypoints`` in
  samples/s.

Then the point-cloud primitives: farthest point sampling (fpsample's QuickFPS, which the model
uses on the CPU, against the vectorised torch loop) and ball query (the KD-tree the model uses
on the CPU and the torch ``topk`` search, against the textbook full sort).

Run: ``python bench/bench_model.py`` (``--help`` for options). On a shared machine add
``--threads 1 --cpu-time`` for figures that other processes' load does not distort.
"""
import argparse
import os
from pathlib import Path
import time

from foldpath_ros.model import pointnet2
from foldpath_ros.model.config import load_config_file
from foldpath_ros.model.foldpath import build_model
import numpy as np
import torch

CONFIGS = Path(__file__).resolve().parents[1] / 'configs'
CLOCK = time.perf_counter


def box_surface(num_points, seed=0, size=(2.0, 1.2, 0.6)):
    """Return ``num_points`` points [1, P, 3] uniform on a box surface (normalised units)."""
    rng = np.random.default_rng(seed)
    half = np.asarray(size) / 2.0
    faces = []
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        faces += [(axis, sign, others, 4 * half[others[0]] * half[others[1]])
                  for sign in (-1.0, 1.0)]
    areas = np.array([face[3] for face in faces])
    choice = rng.choice(len(faces), num_points, p=areas / areas.sum())
    points = rng.uniform(-1.0, 1.0, (num_points, 3)) * half
    for index, (axis, sign, _, _) in enumerate(faces):
        points[choice == index, axis] = sign * half[axis]
    return torch.from_numpy(points.astype(np.float32)).unsqueeze(0)  # (1, P, 3)


def best_ms(function, repeats, clock=None):
    """
    Return the best time of ``function()`` over ``repeats`` runs, in ms (1 warm-up).

    ``clock`` defaults to the module's ``CLOCK``: wall time, or this process's CPU time with
    ``--cpu-time`` (robust when other processes share the cores; use it with 1 thread).
    """
    clock = clock or CLOCK
    function()
    times = []
    for _ in range(repeats):
        start = clock()
        function()
        times.append(clock() - start)
    return min(times) * 1e3


def count_flops(function):
    """Return the FLOPs (matmul/attention, as FlopCounterMode counts them) of ``function()``."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        function()
    return counter.get_total_flops()


def matmul_ms(flops, repeats, width=512):
    """Time a dense fp32 matmul [M, width] @ [width, width] of about ``flops`` FLOPs (ms)."""
    rows = max(1, round(flops / (2 * width * width)))
    left, right = torch.randn(rows, width), torch.randn(width, width)
    out = torch.empty(rows, width)
    return best_ms(lambda: torch.mm(left, right, out=out), repeats)


def bench_preset(name, args):
    """Print forward, predict and training-step figures for ``configs/<name>.yaml``."""
    config, _ = load_config_file(CONFIGS / f'{name}.yaml')
    torch.manual_seed(0)
    model = build_model(config).eval()
    points = box_surface(config.num_points)
    s = torch.linspace(-1.0, 1.0, args.waypoints)  # (T,)
    with torch.inference_mode():
        forward_ms = best_ms(lambda: model(points, s), args.repeats)
        confidences = model(points, s)[1][0]
        kept = min(args.kept, config.num_queries)
        threshold = float(confidences.sort(descending=True).values[kept - 1])
        predict_ms = best_ms(lambda: model.predict(points, s, threshold), args.repeats)
    flops = count_flops(lambda: model(points, s))  # with autograd: the module tracker needs it
    dense_ms = matmul_ms(flops, args.repeats)
    print(f'{name}: forward B=1 T={args.waypoints} N={config.num_queries} '
          f'P={config.num_points}: {forward_ms:.1f} ms, {flops / 1e9:.2f} GFLOP, '
          f'same-FLOP dense matmul {dense_ms:.1f} ms, ratio {forward_ms / dense_ms:.2f}')
    print(f'{name}: predict with {kept} of {config.num_queries} queries kept: '
          f'{predict_ms:.1f} ms')
    if args.train_batch:
        bench_train_step(name, config, args)


def bench_train_step(name, config, args):
    """Print samples/s of forward + backward + Adam step on random clouds and targets."""
    torch.manual_seed(0)
    model = build_model(config).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = args.train_batch
    points = torch.cat([box_surface(config.num_points, seed=i) for i in range(batch)])
    target = torch.randn(batch, config.num_queries, args.train_waypoints, 6)

    def step():
        s = torch.rand(batch, args.train_waypoints).mul_(2.0).sub_(1.0).sort(-1).values
        poses, confidences = model(points, s)  # (B, N, T, 6), (B, N)
        loss = (poses - target).square().mean() + confidences.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    step_ms = best_ms(step, max(3, args.repeats // 4))
    print(f'{name}: train step B={batch} T={args.train_waypoints}: {step_ms:.0f} ms, '
          f'{batch / step_ms * 1e3:.1f} samples/s (model only: no data loading, matching)')


def bench_primitives(args):
    """Print FPS (fpsample vs torch loop) and ball query (topk vs full sort) timings."""
    cloud = box_surface(5120)
    for count in (256, 512):
        torch_ms = best_ms(lambda: pointnet2.farthest_point_sample_torch(cloud, count),
                           args.repeats)
        if pointnet2.fpsample is None:
            print(f'FPS 5120->{count}: torch loop {torch_ms:.2f} ms (fpsample not installed)')
            continue
        quick_ms = best_ms(lambda: pointnet2.farthest_point_sample(cloud, count),
                           args.repeats)
        reference = pointnet2.farthest_point_sample_torch(cloud, count)
        first = pointnet2.farthest_point_sample(cloud, count)
        again = pointnet2.farthest_point_sample(cloud, count)
        print(f'FPS 5120->{count}: fpsample {quick_ms:.2f} ms, torch loop {torch_ms:.2f} ms, '
              f'speed-up {torch_ms / quick_ms:.1f}x; repeatable '
              f'{bool(torch.equal(first, again))}, same indices as torch '
              f'{bool(torch.equal(first, reference))}')
    centroids = pointnet2.gather_points(cloud, pointnet2.farthest_point_sample(cloud, 1024))

    def textbook():
        distance = pointnet2.squared_distances(centroids, cloud)  # (1, S, N)
        index = torch.arange(cloud.shape[1]).expand_as(distance).clone()
        index[distance > 0.1 ** 2] = cloud.shape[1]
        index = index.sort(dim=-1).values[..., :32]
        first = index[..., :1].expand_as(index)
        return torch.where(index == cloud.shape[1], first, index)

    tree_ms = best_ms(lambda: pointnet2.ball_query_kdtree(centroids, cloud, 0.1, 32),
                      args.repeats)
    topk_ms = best_ms(lambda: pointnet2.ball_query_torch(centroids, cloud, 0.1, 32),
                      args.repeats)
    sort_ms = best_ms(textbook, args.repeats)
    print(f'ball query 5120 pts, 1024 centroids, K=32: KD-tree (CPU default) {tree_ms:.2f} ms, '
          f'torch topk {topk_ms:.2f} ms, textbook full sort {sort_ms:.2f} ms; speed-up vs '
          f'textbook {sort_ms / tree_ms:.1f}x (KD-tree), {sort_ms / topk_ms:.1f}x (topk)')


def main(argv=None):
    """Run the benchmark; returns 0."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--presets', nargs='+', default=['small', 'paper'])
    parser.add_argument('--waypoints', type=int, default=384, help='T for latency')
    parser.add_argument('--threads', type=int, default=2, help='torch intra-op threads')
    parser.add_argument('--repeats', type=int, default=20, help='timed runs, best kept')
    parser.add_argument('--kept', type=int, default=10, help='queries predict() keeps')
    parser.add_argument('--train-batch', type=int, default=16, help='0 skips the train step')
    parser.add_argument('--train-waypoints', type=int, default=32)
    parser.add_argument('--skip-primitives', action='store_true')
    parser.add_argument('--cpu-time', action='store_true',
                        help='time with process CPU time instead of wall time')
    args = parser.parse_args(argv)
    global CLOCK
    if args.cpu_time:
        CLOCK = time.process_time
    torch.set_num_threads(args.threads)
    load = ', '.join(f'{value:.1f}' for value in os.getloadavg())
    print(f'torch {torch.__version__}, {torch.get_num_threads()} threads, '
          f'{"CPU" if args.cpu_time else "wall"} time, load average {load} '
          f'on {os.cpu_count()} CPUs')
    for name in args.presets:
        bench_preset(name, args)
    if not args.skip_primitives:
        bench_primitives(args)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
