#!/usr/bin/env python3
"""
Why the containers' corrugated walls score low: how their spray directions can be known.

    python scripts/corrugation_probe.py directions --data data/procedural --max-samples 10
    python scripts/corrugation_probe.py bandwidth --checkpoint models/foldpath_small_containers \
        --data data/procedural
    python scripts/corrugation_probe.py reorient --pred reports/containers27/predictions \
        --data data/procedural --max-samples 10 --radius 0.05

The procedural containers' walls are corrugated (``foldpath_ros.data.parts``: a sine or
rounded square wave, 1.5-4 cm amplitude, 12-35 cm period); the expert's spray direction on
them follows the wave's analytic normal (``foldpath_ros.data.expert.panel_poses``), while the
mesh is the wave sampled 8 times per period. Only corrugated strokes are probed: those whose
spray directions vary (the mean unit direction shorter than ``--min-spread``; a flat face's
is 1).

``directions`` prints (for the parts as generated, or made again with ``--samples-per-period``
mesh rows per wave period), over the probed strokes' poses that lie on the mesh, the share whose
spray direction is within the metric's 10 degrees of the normal of the mesh facet under it
(what a perfect scan could know at best), and of the normal of a plane fitted to the
``--scan-points`` nearest scan points (``--neighbours``) of a seeded surface scan of that many
points, for each scan size given.

``bandwidth`` compares how fast the probed strokes' spray directions swing along ``s`` (the
head's relative position, -1 to 1 over a path's length) with how fast the path head's
first layer can vary: a stroke's swing frequency is pi times its count of direction cycles
(half the sign changes of the direction's component across the wall, about its mean), in
radians per unit of ``s``; the head's fastest first-layer unit is
``omega0 * |a| * (2 |a| + 2 |b| + 1)`` for its weight ``a`` and bias ``b`` (the FINER
activation ``sin(omega0 (|z| + 1) z)`` at the largest ``|z|`` over ``s`` in [-1, 1]). It also
prints how fast the expert's spray directions turn at the retimer's spray speed, against its
``max_angular_velocity`` (``RetimeLimits``' defaults): what a gun that follows them must do.

``reorient`` scores a category's predictions for AP as ``foldpath score`` does (the same
seeded 20,000-point scan, snap, normalisation and tolerances), once as they are and once
with each snapped pose's spray direction replaced by the normal of the plane fitted to the
scan points within ``--radius`` of it, where that fit is planar (smallest eigenvalue at most
``--planarity`` times the middle one), has at least 6 points, and lies within
``--max-angle`` degrees of the predicted direction (and at least ``--min-angle`` from it,
default 0: a direction already that close is kept; with ``--neighbours`` k, the plane is fitted
to the k nearest scan points within ``--radius``): whether the scan can give the network's
paths the directions it cannot see in its 2048-point input.
"""
import argparse
import json
from pathlib import Path
import sys

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

THETA_DEG = 10.0


def corrugated_strokes(sample, min_spread):
    """Return the (K, 6) strokes of ``sample`` whose spray directions vary (corrugated)."""
    strokes = []
    for path in sample.paths:
        path = np.asarray(path, dtype=np.float64)
        unit = path[:, 3:] / np.linalg.norm(path[:, 3:], axis=1, keepdims=True)
        if np.linalg.norm(unit.mean(axis=0)) < min_spread:
            strokes.append(np.concatenate([path[:, :3], unit], axis=1))
    return strokes


def plane_normal(points):
    """Return the unit normal (3,) and the eigenvalues (3,) of the plane fitted to points."""
    centred = points - points.mean(axis=0)
    values, vectors = np.linalg.eigh(centred.T @ centred / len(points))
    return vectors[:, 0], values


def within(normals, directions):
    """Return (K,) bool: ``normals`` within THETA_DEG of ``directions``, either sign."""
    cosine = np.abs(np.einsum('ij,ij->i', normals, directions))
    return cosine > np.cos(np.radians(THETA_DEG))


def regenerated(name, samples_per_period):
    """
    Return test part ``name`` made again with its waves meshed more finely.

    ``samples_per_period`` mesh rows a wave period (the generator's 8 otherwise); the result
    has the part's ``mesh`` and expert ``paths`` (metres), as a read sample has.
    """
    import functools
    from types import SimpleNamespace

    from foldpath_ros.data import expert, parts

    original = parts._corrugation
    parts._corrugation = functools.partial(original, samples_per_period=samples_per_period)
    try:
        part = parts.make_part('containers', int(name.rsplit('_', 1)[1]))
    finally:
        parts._corrugation = original
    return SimpleNamespace(mesh=part.mesh, paths=expert.expert_paths(part))


def run_directions(args):
    """Print the shares of corrugated strokes' directions a mesh or scan can know."""
    from scipy.spatial import cKDTree
    import trimesh

    from foldpath_ros.data import paintnet
    from foldpath_ros.data.surface import sample_surface
    from foldpath_ros.execution.surface_directions import local_planes

    names = paintnet.read_split(args.data, 'containers', 'test')[:args.max_samples]
    facet, scans, total = 0, dict.fromkeys(args.scan_points, 0), 0
    for index, name in enumerate(names):
        if args.samples_per_period:
            sample = regenerated(name, args.samples_per_period)
        else:
            sample = paintnet.read_sample(Path(args.data) / 'containers' / name)
        mesh = trimesh.Trimesh(sample.mesh.vertices, sample.mesh.faces, process=False)
        poses = [stroke[::args.stride] for stroke in corrugated_strokes(sample, args.min_spread)]
        if not poses:
            continue
        poses = np.concatenate(poses)
        _, distance, triangle = trimesh.proximity.closest_point(mesh, poses[:, :3])
        poses, triangle = poses[distance < 1e-4], triangle[distance < 1e-4]
        total += len(poses)
        facet += int(within(mesh.face_normals[triangle], poses[:, 3:]).sum())
        for count in args.scan_points:
            scan = sample_surface(sample.mesh.vertices, sample.mesh.faces, count,
                                  np.random.default_rng(index))
            normals, _, _ = local_planes(scan, cKDTree(scan), poses[:, :3], args.neighbours,
                                         radius=np.inf)
            scans[count] += int(within(normals, poses[:, 3:]).sum())
    if not total:
        raise SystemExit('no corrugated stroke found')
    print(f'{len(names)} test containers, {total} corrugated-stroke poses on the mesh: '
          f'within {THETA_DEG:g} degrees of the facet normal {facet / total:.2f}')
    for count, hits in scans.items():
        print(f'  of a plane through the {args.neighbours} nearest of a {count}-point scan: '
              f'{hits / total:.2f}')
    return 0


def reoriented(path, scan, tree, args):
    """Return ``path`` (T, 6) with spray directions from the scan's planes where they fit."""
    path = np.array(path, dtype=np.float64)
    directions = path[:, 3:] / np.linalg.norm(path[:, 3:], axis=1, keepdims=True)
    if args.neighbours:
        distance, rows = tree.query(path[:, :3], args.neighbours)
        groups = [row[d <= args.radius] for row, d in zip(rows, distance)]
    else:
        groups = tree.query_ball_point(path[:, :3], args.radius)
    for i, rows in enumerate(groups):
        if len(rows) < 6:
            continue
        normal, values = plane_normal(scan[rows])
        if values[0] > args.planarity * values[1]:
            continue
        if args.centred is not None:
            offset = scan[rows].mean(axis=0) - path[i, :3]
            offset -= (offset @ normal) * normal  # in the plane
            if np.linalg.norm(offset) > args.centred * np.sqrt(values[1] + values[2]):
                continue  # the points lie to one side: an edge, or past the part
        normal = normal if normal @ directions[i] >= 0 else -normal
        cosine = normal @ directions[i]
        if np.cos(np.radians(args.max_angle)) <= cosine <= np.cos(np.radians(args.min_angle)):
            path[i, 3:] = normal
    return path


def direction_cycles(stroke):
    """
    Return the number of direction cycles of a corrugated ``stroke`` (K, 6), unit directions.

    Half the sign changes of the swing's main component: for noise-free paths (the
    generator's expert); jitter about a crossing would count twice.
    """
    directions = stroke[:, 3:]
    mean = directions.mean(axis=0)
    mean /= np.linalg.norm(mean)
    across = directions - np.outer(directions @ mean, mean)  # (K, 3) the swing
    axis = np.linalg.eigh(across.T @ across)[1][:, -1]  # its main direction
    component = across @ axis
    signs = np.sign(component[np.abs(component) > 1e-6])
    return int(np.count_nonzero(np.diff(signs))) / 2.0


def direction_rate(stroke, speed):
    """Return the spray direction's turn rate (rad/s) between poses of ``stroke`` at ``speed``."""
    step = np.linalg.norm(np.diff(stroke[:, :3], axis=0), axis=1)
    cosine = np.clip(np.einsum('ij,ij->i', stroke[1:, 3:], stroke[:-1, 3:]), -1.0, 1.0)
    moving = step > 1e-6
    return np.arccos(cosine[moving]) / step[moving] * speed


def run_bandwidth(args):
    """Print the corrugated strokes' swing frequencies along s against the head's fastest."""
    from safetensors.torch import load_file

    from foldpath_ros.data import paintnet
    from foldpath_ros.execution import RetimeLimits
    from foldpath_ros.model import checkpoint as checkpoint_io

    weights_path, json_path = checkpoint_io.checkpoint_paths(args.checkpoint)
    head = json.loads(Path(json_path).read_text())['model']['head']
    if (head.get('activation'), head.get('conditioning')) != ('finer', 'modulation'):
        raise SystemExit('bandwidth knows the finer head with modulation conditioning only, '
                         f'got {head.get("activation")} / {head.get("conditioning")}')
    weights = load_file(str(weights_path))
    a = weights['head.layers.0.weight'].flatten().double().numpy()
    b = weights['head.layers.0.bias'].flatten().double().numpy()
    omega0 = float(head['omega0'])
    fastest = omega0 * np.abs(a) * (2.0 * (np.abs(a) + np.abs(b)) + 1.0)
    names = paintnet.read_split(args.data, 'containers', 'test')[:args.max_samples]
    limits = RetimeLimits()
    frequencies, rates, fast = [], [], []
    for name in names:
        sample = paintnet.read_sample(Path(args.data) / 'containers' / name)
        for stroke in corrugated_strokes(sample, args.min_spread):
            frequencies.append(np.pi * direction_cycles(stroke))
            rate = direction_rate(stroke, limits.spray_speed)
            rates.append(rate)
            fast.append(np.mean(rate > limits.max_angular_velocity))
    if not frequencies:
        raise SystemExit('no corrugated stroke found')
    frequencies = np.array(frequencies)
    print(f'{len(names)} test containers, {len(frequencies)} corrugated strokes: direction '
          f'swing along s (rad per unit s) median {np.median(frequencies):.0f}, 10th '
          f'percentile {np.percentile(frequencies, 10):.0f}, largest {frequencies.max():.0f}')
    rates = np.concatenate(rates)
    print(f'their spray directions turn at {limits.spray_speed:g} m/s (rad/s): median '
          f'{np.median(rates):.1f}, 90th percentile {np.percentile(rates, 90):.1f}, largest '
          f'{rates.max():.1f}; a mean {np.mean(fast):.0%} of a stroke faster than the '
          f"retimer's max_angular_velocity {limits.max_angular_velocity:g}")
    print(f'{args.checkpoint}: head omega0 {omega0:g}, fastest first-layer unit '
          f'{fastest.max():.0f} rad per unit s (median unit {np.median(fastest):.0f}); '
          f'strokes swinging faster than the fastest unit: '
          f'{np.mean(frequencies > fastest.max()):.0%}')
    return 0


def fit_field(inputs, targets, steps, omega0, hidden, seed):
    """
    Fit a FINER field (``inputs`` (M, D) -> unit directions (M, 3)) by full-batch Adam.

    The path head's activation and initialisation (``foldpath_ros.model.path_head``: ``sin(w0
    (|z| + 1) z)``, Siren bounds), three hidden layers of ``hidden``, no conditioning; returns
    the fitted directions (M, 3).
    """
    import torch

    from foldpath_ros.model.path_head import PathActivation, _sine_init

    torch.manual_seed(seed)
    x = torch.as_tensor(inputs, dtype=torch.float32)
    y = torch.as_tensor(targets, dtype=torch.float32)
    layers = [torch.nn.Linear(x.shape[1], hidden)]
    layers += [torch.nn.Linear(hidden, hidden) for _ in range(2)]
    for index, layer in enumerate(layers):
        _sine_init(layer, layer.in_features, omega0, is_first=index == 0)
    output = torch.nn.Linear(hidden, 3)
    _sine_init(output, hidden, omega0, is_first=False)
    act = PathActivation('finer', hidden, omega0)
    modules = torch.nn.ModuleList(layers + [output])
    optimizer = torch.optim.Adam(modules.parameters(), lr=1e-4)

    def forward():
        h = x
        for layer in layers:
            h = act(layer(h))
        return torch.nn.functional.normalize(output(h), dim=-1)

    for _ in range(steps):
        optimizer.zero_grad()
        loss = (1.0 - (forward() * y).sum(dim=-1)).mean()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        return forward().double().numpy()


def run_fit(args):
    """Print how well one field fits a corrugated stroke's directions along s and over x."""
    from foldpath_ros.data import paintnet
    from foldpath_ros.data.sampling import arc_length

    names = paintnet.read_split(args.data, 'containers', 'test')[:args.max_samples]
    shares = {'s': [], 'x': []}
    for name in names:
        sample = paintnet.read_sample(Path(args.data) / 'containers' / name)
        strokes = corrugated_strokes(sample, args.min_spread)
        if not strokes:
            continue
        stroke = max(strokes, key=len)[::args.stride]  # its longest corrugated stroke
        along = arc_length(stroke[:, :3])
        s = 2.0 * along / along[-1] - 1.0  # relative position, as the path head's s
        centre = sample.mesh.vertices.mean(axis=0)
        x = (stroke[:, :3] - centre) / args.scale
        for key, inputs in (('s', s[:, None]), ('x', x)):
            fitted = fit_field(inputs, stroke[:, 3:], args.steps, args.omega0, args.hidden,
                               args.seed)
            share = float(np.mean(within(fitted, stroke[:, 3:])))
            shares[key].append(share)
        print(f'{name}: {len(stroke)} poses over {along[-1]:.1f} m, {direction_cycles(stroke):g}'
              f' direction cycles; within {THETA_DEG:g} degrees after {args.steps} steps: '
              f'field of s {shares["s"][-1]:.2f}, field of x {shares["x"][-1]:.2f}')
    if not shares['s']:
        raise SystemExit('no corrugated stroke found')
    print(f'mean over {len(shares["s"])} strokes: field of s {np.mean(shares["s"]):.2f}, '
          f'field of x {np.mean(shares["x"]):.2f}')
    return 0


def run_reorient(args):
    """Print AP of the predictions as scored, then with directions from the scan."""
    from foldpath_ros.data import paintnet
    from foldpath_ros.metrics import ap_dtw, scoring

    options = scoring.ScoreOptions()
    scale = paintnet.dataset_scale_factor(args.data, [args.category])
    names = paintnet.read_split(args.data, args.category, 'test')[:args.max_samples]
    inputs = {'as scored': [], 'directions from the scan': []}
    confidences = []
    for index, name in enumerate(names):
        # read, snapped, normalised and densified exactly as foldpath score does
        sample, snapped, norm, pred_norm, gt = scoring._ap_input(
            args.pred, args.data, args.category, name, index, options, scale)
        surface = scoring.seeded_scan(sample.mesh, index)  # the scan it snapped onto
        turned = [norm.to_model(reoriented(p, surface.points, surface.tree, args))
                  for p in snapped.paths]
        inputs['as scored'].append((pred_norm, gt))
        inputs['directions from the scan'].append((turned, gt))
        confidences.append(np.asarray(snapped.confidences, dtype=np.float64))
    for key, samples in inputs.items():
        summary = ap_dtw.ap_summary(ap_dtw.dataset_fscores(samples, workers=args.workers),
                                    confidences)
        print(f'{args.category}, {len(names)} test parts, {key}: AP_DTW '
              f'{summary["AP_DTW"]:.1f}, AP50 {summary["AP_DTW_50"]:.1f}, easy '
              f'{summary["AP_DTW_easy"]:.1f}')
    return 0


def main(argv=None):
    """Parse the command line and run the probe; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    commands = parser.add_subparsers(dest='command', required=True)
    directions = commands.add_parser('directions', help='what a mesh or a scan can know')
    directions.add_argument('--data', required=True)
    directions.add_argument('--max-samples', type=int, default=10)
    directions.add_argument('--scan-points', type=int, nargs='+', default=[20_000, 200_000])
    directions.add_argument('--neighbours', type=int, default=12)
    directions.add_argument('--stride', type=int, default=5, help='every k-th pose')
    directions.add_argument('--min-spread', type=float, default=0.97)
    directions.add_argument('--samples-per-period', type=int, default=None,
                            help='make the parts again with their waves meshed this many '
                            'times a period (the generator: 8) instead of reading them')
    directions.set_defaults(func=run_directions)
    bandwidth = commands.add_parser('bandwidth', help='direction swings vs the head')
    bandwidth.add_argument('--checkpoint', required=True)
    bandwidth.add_argument('--data', required=True)
    bandwidth.add_argument('--max-samples', type=int, default=50)
    bandwidth.add_argument('--min-spread', type=float, default=0.97)
    bandwidth.set_defaults(func=run_bandwidth)
    fit = commands.add_parser('fit', help='a field of s against a field of x')
    fit.add_argument('--data', required=True)
    fit.add_argument('--max-samples', type=int, default=3)
    fit.add_argument('--min-spread', type=float, default=0.97)
    fit.add_argument('--stride', type=int, default=2, help='every k-th pose of the stroke')
    fit.add_argument('--steps', type=int, default=1500)
    fit.add_argument('--omega0', type=float, default=30.0)
    fit.add_argument('--hidden', type=int, default=256)
    fit.add_argument('--scale', type=float, default=1.0069,
                     help='metres per network unit (the procedural scale)')
    fit.add_argument('--seed', type=int, default=0)
    fit.set_defaults(func=run_fit)
    reorient = commands.add_parser('reorient', help='AP with directions from the scan')
    reorient.add_argument('--pred', required=True)
    reorient.add_argument('--data', required=True)
    reorient.add_argument('--category', default='containers')
    reorient.add_argument('--max-samples', type=int, default=10)
    reorient.add_argument('--radius', type=float, default=0.05)
    reorient.add_argument('--planarity', type=float, default=0.3)
    reorient.add_argument('--max-angle', type=float, default=60.0)
    reorient.add_argument('--neighbours', type=int, default=0,
                          help='fit the plane to this many nearest points within --radius')
    reorient.add_argument('--centred', type=float, default=None,
                          help='skip a pose farther than this many RMS spreads from its '
                          "points' centroid, in the plane")
    reorient.add_argument('--min-angle', type=float, default=0.0,
                          help='keep the predicted direction where the plane is closer')
    reorient.add_argument('--workers', type=int, default=1)
    reorient.set_defaults(func=run_reorient)
    args = parser.parse_args(argv)
    if args.max_samples < 1:
        parser.error('--max-samples must be at least 1')
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
