"""
Benchmark of the metrics: AP_DTW over a test-set-sized workload, and paint coverage of a part.

Run: ``python bench/bench_metrics.py [--samples 100] [--workers 2]``.

1. AP_DTW: ``--samples`` procedural parts (the four categories in turn), their expert paths as
   GT (normalised, densified to 1 cm), 40 predictions per sample at T = 384: each a GT path of
   its sample resampled by arc length, with 5 mm (normalised) position noise, half of them
   reversed, random confidences. Timed: F-score matrices with pruning and the compiled DTW
   over ``--workers`` processes, then the APs. Baseline, measured in the same run: the same
   F-scores on a subset of samples with no pruning and the pure-numpy wavefront DTW in one
   process, scaled to the whole set by its pair count; the ratio is printed. Target: < 30 s.
2. Coverage: one cuboid, 10 paths x 384 poses (its expert paths resampled), retimed, then
   simulated (deposition + Embree ray casting). Baseline in the same run: the same film
   without occlusion rays, to show what the ray casting costs. Target: < 5 s.
"""
import argparse
import os
import time

os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np  # noqa: E402


def build_ap_workload(samples, predictions=40, steps=384, seed=0):
    """Return ``[(predictions, gt_paths)]`` and confidences for the AP benchmark."""
    from foldpath_ros.data import expert, parts
    from foldpath_ros.data.normalize import Normalization, scale_factor
    from foldpath_ros.data.sampling import resample_path
    from foldpath_ros.metrics.ap_dtw import densify_path

    rng = np.random.default_rng(seed)
    made = [parts.make_part(parts.CATEGORIES[i % 4], 1000 + i) for i in range(samples)]
    scale = scale_factor([p.mesh.vertices for p in made])
    s = np.linspace(-1.0, 1.0, steps)
    workload, confidences = [], []
    for part in made:
        norm = Normalization.for_mesh(part.mesh.vertices, scale)
        gts = [norm.to_model(p) for p in expert.expert_paths(part)]
        gts = [densify_path(g, 0.01 / scale) for g in gts]
        preds = []
        for n in range(predictions):
            pred = resample_path(gts[n % len(gts)], s)
            pred[:, :3] += rng.normal(scale=0.005, size=(steps, 3))
            preds.append(pred[::-1] if n % 2 else pred)
        workload.append((preds, gts))
        confidences.append(rng.random(predictions))
    return workload, confidences


def bench_ap(samples, workers, subset):
    """Time AP_DTW with pruning + compiled DTW; baseline: unpruned numpy DTW on a subset."""
    from foldpath_ros.metrics import ap_dtw

    start = time.perf_counter()
    workload, confidences = build_ap_workload(samples)
    built = time.perf_counter() - start
    pairs = sum(len(p) * len(g) for p, g in workload)
    start, cpu_start = time.perf_counter(), os.times()
    fscores = ap_dtw.dataset_fscores(workload, workers=workers)
    summary = ap_dtw.ap_summary(fscores, confidences)
    fast = time.perf_counter() - start
    cpu_end = os.times()
    cpu = sum(getattr(cpu_end, f) - getattr(cpu_start, f)
              for f in ('user', 'system', 'children_user', 'children_system'))

    picked = list(range(0, samples, max(1, samples // subset)))[:subset]
    subset_pairs = sum(len(workload[i][0]) * len(workload[i][1]) for i in picked)
    start = time.perf_counter()
    for i in picked:
        ap_dtw.sample_fscores(*workload[i], backend='numpy', prune=False)
    baseline_subset = time.perf_counter() - start
    baseline = baseline_subset * pairs / subset_pairs
    check = ap_dtw.dataset_fscores([workload[i] for i in picked[:2]], prune=False)
    for i, matrix in zip(picked[:2], check):
        keep = matrix >= ap_dtw.TAUS_EASY[0]
        assert np.array_equal(fscores[i][keep], matrix[keep]), 'pruned scores differ'
    gt_points = sum(len(g) for _, gts in workload for g in gts)
    print(f'AP_DTW: {samples} samples x 40 predictions (T=384) x {pairs // samples / 40:.1f} '
          f'GT paths/sample ({gt_points / max(1, pairs // 40):.0f} points each on average)')
    print(f'  workload built in {built:.1f} s (not timed below)')
    print(f'  pruned + compiled DTW, {workers} workers: {fast:.2f} s   (target < 30 s)  '
          f'AP_DTW {summary["AP_DTW"]:.1f}, AP50 {summary["AP_DTW_50"]:.1f}')
    print(f'  CPU time of all processes: {cpu:.1f} s (on an otherwise idle machine the wall '
          f'time is about CPU / {workers}; load average now {os.getloadavg()[0]:.1f})')
    print(f'  baseline unpruned numpy DTW, 1 process: {baseline_subset:.2f} s on {len(picked)} '
          f'samples ({subset_pairs} pairs) -> {baseline:.0f} s for all {pairs} pairs')
    print(f'  speed-up: {baseline / fast:.1f}x')
    return fast


def bench_coverage():
    """Time the coverage of one part at 10 paths x 384 poses."""
    from foldpath_ros.data import expert, parts
    from foldpath_ros.data.sampling import resample_path
    from foldpath_ros.execution import retime_all
    from foldpath_ros.metrics import coverage

    part = parts.make_part('cuboids', 7)
    gts = expert.expert_paths(part)
    s = np.linspace(-1.0, 1.0, 384)
    paths = [resample_path(gts[k % len(gts)], s) for k in range(10)]
    start = time.perf_counter()
    mesh = coverage.PaintMesh(part.mesh)
    trajectories, skipped = retime_all(paths)
    retimed = time.perf_counter() - start
    start = time.perf_counter()
    film = coverage.simulate_thickness(mesh, trajectories)
    simulated = time.perf_counter() - start
    start = time.perf_counter()
    coverage.simulate_thickness(mesh, trajectories, occlusion=False)
    no_rays = time.perf_counter() - start
    samples = sum(len(t.t) for t in trajectories)
    print(f'coverage: cuboid, 10 paths x 384 poses ({samples} retimed samples, '
          f'{len(mesh)} faces, {skipped} paths skipped)')
    print(f'  mesh + retiming {retimed:.2f} s, simulation {simulated:.2f} s, total '
          f'{retimed + simulated:.2f} s   (target < 5 s); painted '
          f'{100 * mesh.areas[film > 0].sum() / mesh.areas.sum():.0f} % of the area')
    print(f'  same film without occlusion rays: {no_rays:.2f} s '
          f'(ray casting costs {simulated / max(no_rays, 1e-9):.1f}x)')
    return retimed + simulated


def main():
    """Run both benchmarks and print their timings and ratios."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--samples', type=int, default=100)
    parser.add_argument('--workers', type=int, default=2)
    parser.add_argument('--subset', type=int, default=4,
                        help='samples the slow baseline runs on (default 4)')
    args = parser.parse_args()
    bench_ap(args.samples, args.workers, args.subset)
    bench_coverage()


if __name__ == '__main__':
    main()
