"""
Benchmark of retiming and execution ordering, with baselines measured in the same run.

Retiming a 384-pose raster (6 passes over 0.6 m, 25 mm U-turns) and a noisy copy
(sigma 0.5 mm, 1 deg): median wall time against (a) the scipy smoothing-spline fit of the
same poses alone and (b) one bare 1-DoF ruckig call; plus the trajectory's verified maxima,
its deviation from the input polyline and the speed uniformity on the passes. Ordering 40
paths: median time against nearest neighbour alone, and the transit each gives.

Run: ``python bench/bench_retime.py`` (targets: retiming <= 10 ms, ordering <= 5 ms median on
2 cores).
"""

import argparse
import math
import os
import statistics
import time

import numpy as np


def raster(passes=6, width=0.6, pitch=0.025, count=384):
    """Return a raster ``(count, 6)``: passes along x joined by semicircular U-turns."""
    radius = pitch / 2
    piece = width + math.pi * radius
    total = passes * width + (passes - 1) * math.pi * radius
    rows = []
    for s in np.linspace(0.0, total, count):
        index = min(int(s // piece), passes - 1)
        along = s - index * piece
        forward = index % 2 == 0
        y = index * pitch
        if along <= width or index == passes - 1:
            along = min(along, width)
            rows.append((along if forward else width - along, y, 0.0))
        else:
            angle = (along - width) / radius
            x = width + radius * math.sin(angle) if forward else -radius * math.sin(angle)
            rows.append((x, y + radius - radius * math.cos(angle), 0.0))
    positions = np.asarray(rows)
    return np.concatenate([positions, np.tile([0.0, 0.0, -1.0], (count, 1))], axis=1)


def noisy(path, seed=0):
    """Return ``path`` with 0.5 mm position and 1 deg direction noise."""
    generator = np.random.default_rng(seed)
    out = path.copy()
    out[:, :3] += generator.normal(0.0, 0.5e-3, (len(path), 3))
    out[:, 3:] += generator.normal(0.0, math.radians(1.0), (len(path), 3))
    out[:, 3:] /= np.linalg.norm(out[:, 3:], axis=1, keepdims=True)
    return out


def median_ms(function, repeats, clock=time.perf_counter):
    """Median time (ms, ``clock``) of ``function()`` over ``repeats`` runs after a warm-up."""
    function()
    times = []
    for _ in range(repeats):
        start = clock()
        function()
        times.append(clock() - start)
    return 1e3 * statistics.median(times)


def pass_uniformity(trajectory, width, pitch, passes, spray_speed):
    """Fraction of pass length within +-2 % of the spray speed, and the speed std there."""
    positions = trajectory.positions
    index = np.rint(positions[:, 1] / pitch)
    on = (positions[:, 0] >= 0) & (positions[:, 0] <= width) & (index >= 0) & (
        index < passes) & (np.abs(positions[:, 1] - index * pitch) < 0.25 * pitch)
    steps = np.append(np.linalg.norm(np.diff(positions, axis=0), axis=1), 0.0)
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    band = np.abs(speed - spray_speed) <= 0.02 * spray_speed
    fraction = (steps * (on & band)).sum() / (steps * on).sum()
    return fraction, float(np.std(speed[trajectory.spraying]))


def bench_retime(repeats):
    """Print the retiming benchmark."""
    from ruckig import InputParameter, Ruckig, Trajectory
    from scipy.interpolate import splprep

    from foldpath_ros.execution import RetimeLimits, retime_path

    limits = RetimeLimits()
    clean = raster()
    for name, path in (('clean', clean), ('noisy', noisy(clean))):
        trajectory = retime_path(path, limits)
        ours = median_ms(lambda: retime_path(path, limits), repeats)
        ours_cpu = median_ms(lambda: retime_path(path, limits), repeats, time.process_time)
        positions = path[:, :3]
        chords = np.linalg.norm(np.diff(positions, axis=0), axis=1)
        u = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
        budget = len(path) * 3 * (0.5e-3) ** 2

        def fit():
            splprep(list(positions.T), u=u, k=3, s=budget, quiet=1)

        fit_ms = median_ms(fit, repeats)
        fit_cpu = median_ms(fit, repeats, time.process_time)
        otg, request, result = Ruckig(1), InputParameter(1), Trajectory(1)
        request.current_position, request.target_position = [0.0], [float(chords.sum())]
        request.max_velocity = [limits.spray_speed]
        request.max_acceleration = [limits.max_acceleration]
        request.max_jerk = [limits.max_jerk]
        ruckig_ms = median_ms(lambda: otg.calculate(request, result), repeats)
        fraction, spread = pass_uniformity(trajectory, 0.6, 0.025, 6, limits.spray_speed)
        print(f'retime {name:5s} 384 poses: {ours:7.2f} ms median wall, {ours_cpu:.2f} ms CPU '
              f'(x{ours / fit_ms:.1f} / x{ours_cpu / fit_cpu:.1f} the spline fit of the '
              f'positions alone, {fit_ms:.2f} / {fit_cpu:.2f} ms; one bare 1-DoF ruckig call '
              f'{1e3 * ruckig_ms:.1f} us)')
        print(f'    duration {trajectory.duration:.2f} s ({len(trajectory.t)} samples), '
              f'max speed {trajectory.max_speed:.4f} m/s, acc {trajectory.max_acceleration:.3f}'
              f' m/s^2, jerk {trajectory.max_jerk:.2f} m/s^3, angular '
              f'{trajectory.max_angular_velocity:.3f} rad/s')
        print(f'    max deviation {1e3 * trajectory.max_deviation:.2f} mm; pass length at '
              f'spray speed +-2 %: {100 * fraction:.1f} %; speed std while spraying '
              f'{1e3 * spread:.3f} mm/s')


def bench_ordering(repeats):
    """Print the ordering benchmark."""
    from foldpath_ros.execution.ordering import _legs, _nearest_neighbour, order_paths

    generator = np.random.default_rng(3)
    paths = []
    for _ in range(40):
        start = generator.uniform(-0.5, 0.5, 3)
        end = start + generator.normal(0.0, 0.2, 3)
        paths.append(np.stack([np.r_[start, 0, 0, -1], np.r_[end, 0, 0, -1]]))
    starts = np.array([p[0, :3] for p in paths])
    ends = np.array([p[-1, :3] for p in paths])
    home = np.zeros(3)
    ours = median_ms(lambda: order_paths(paths), repeats)
    greedy = median_ms(lambda: _nearest_neighbour(starts, ends, home), repeats)
    ours_cpu = median_ms(lambda: order_paths(paths), repeats, time.process_time)
    greedy_cpu = median_ms(lambda: _nearest_neighbour(starts, ends, home), repeats,
                           time.process_time)
    order = order_paths(paths)
    nn_transit = _legs(*_nearest_neighbour(starts, ends, home), starts, ends, home,
                       False).sum()
    print(f'order 40 paths: {ours:.2f} ms median wall, {ours_cpu:.2f} ms CPU '
          f'(x{ours / greedy:.1f} / x{ours_cpu / greedy_cpu:.1f} nearest neighbour alone, '
          f'{greedy:.2f} / {greedy_cpu:.2f} ms); transit {order.transit_distance:.3f} m vs '
          f'nearest neighbour {nn_transit:.3f} m, query order '
          f'{order.query_transit_distance:.3f} m')


def main():
    """Run both benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--repeats', type=int, default=30)
    args = parser.parse_args()
    print(f'{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} (wall times on a '
          f"loaded machine inflate; CPU times are this process's own)")
    bench_retime(args.repeats)
    bench_ordering(args.repeats)


if __name__ == '__main__':
    main()
