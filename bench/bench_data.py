"""
Benchmark: procedural samples per second on one core, per category.

Per sample, the work of ``gen-data`` plus the point cloud a data set draws: make the part,
plan its expert paths, sample 5120 surface points, write the PaintNet files. Baselines
measured in the same run on the same meshes: ``trimesh.sample.sample_surface`` for the
5120 points (our seeded sampler should be at least as fast), and the cost of writing the
same files alone. Target: >= 20 samples/s per core for every category.

Times are process CPU seconds (``time.process_time``) of this single-threaded process: the
cost on one core, not inflated when other jobs share the machine.

Run: ``python bench/bench_data.py [--samples N]``.
"""
import argparse
import os
from pathlib import Path
import tempfile
import time

os.environ.setdefault('OMP_NUM_THREADS', '1')

from foldpath_ros.data import expert  # noqa: E402
from foldpath_ros.data import paintnet  # noqa: E402
from foldpath_ros.data import parts  # noqa: E402
from foldpath_ros.data.streaming import make_item  # noqa: E402
from foldpath_ros.data.surface import sample_surface  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

TARGET = 20.0


def _sample_work(category, seed, out):
    part = parts.make_part(category, seed)
    paths = expert.expert_paths(part)
    rng = np.random.default_rng(seed)
    sample_surface(part.mesh.vertices, part.mesh.faces, 5120, rng)
    paintnet.write_sample(out / part.name, part.mesh.vertices, part.mesh.faces, paths)
    return part, paths


def main():
    """Print samples/s per category and the ratios against the same-run baselines."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    parser.add_argument('--samples', type=int, default=60, help='samples per category')
    args = parser.parse_args()
    print(f'{"category":<11} {"samples/s":>9} {"ms/sample":>9} {"part+exp ms":>11} '
          f'{"write ms":>8} {"sampler":>15} {"target":>7} {"wall samples/s":>14}')
    worst = np.inf
    with tempfile.TemporaryDirectory() as tmp:
        for category in parts.CATEGORIES:
            out = Path(tmp) / category
            seeds = range(100, 100 + args.samples)
            _sample_work(category, 99, out)  # warm-up (imports, caches)
            start, wall_start = time.process_time(), time.perf_counter()
            made = [_sample_work(category, s, out) for s in seeds]
            total = time.process_time() - start
            wall = time.perf_counter() - wall_start
            # Part + expert alone.
            start = time.process_time()
            for s in seeds:
                expert.expert_paths(parts.make_part(category, s))
            generate = time.process_time() - start
            # Baseline 1: writing the same files alone.
            start = time.process_time()
            for part, paths in made:
                paintnet.write_sample(out / ('w' + part.name), part.mesh.vertices,
                                      part.mesh.faces, paths)
            write = time.process_time() - start
            # Baseline 2: trimesh's sampler vs ours on the same meshes.
            start = time.process_time()
            for part, _ in made:
                trimesh.sample.sample_surface(part.mesh, 5120)
            t_trimesh = time.process_time() - start
            start = time.process_time()
            for part, _ in made:
                sample_surface(part.mesh.vertices, part.mesh.faces, 5120,
                               np.random.default_rng(0))
            t_ours = time.process_time() - start
            rate = args.samples / total
            worst = min(worst, rate)
            n = args.samples
            print(f'{category:<11} {rate:>9.1f} {1e3 * total / n:>9.2f} '
                  f'{1e3 * generate / n:>11.2f} {1e3 * write / n:>8.2f} '
                  f'{t_trimesh / t_ours:>8.2f}x trimesh {rate / TARGET:>6.2f}x '
                  f'{n / wall:>14.1f}')
    print('streaming items (StreamingParts: part + expert + 5120 points + normalise), CPU:')
    for category in parts.CATEGORIES:
        make_item(category, 0, 5120, 1.0)
        start = time.process_time()
        for s in range(200, 200 + args.samples):
            make_item(category, s, 5120, 1.0)
        rate = args.samples / (time.process_time() - start)
        print(f'  {category:<11} {rate:>7.1f} items/s per core')
    print('columns: CPU ms per sample for the whole work, for part + expert alone, for the '
          'write-only baseline; our sampler vs trimesh (same meshes, x faster); the whole work '
          'against the target; wall-clock rate (lower when the machine is shared)')
    print(f'slowest category {worst:.1f} samples/s per core = {worst / TARGET:.2f}x the '
          f'{TARGET:.0f}/s target')


if __name__ == '__main__':
    main()
