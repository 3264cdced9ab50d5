"""
The ``plan`` subcommand of ``foldpath``: the planner offline, without ROS.

``foldpath plan --checkpoint X.safetensors --input part.obj|.stl|.ply|.npy --out plan.json
[--png plan.png]`` reads a mesh (surface-sampled) or a point cloud (``.npy`` ``(M, 3)``, a
``.ply`` without faces, or ``.xyz`` text), runs :class:`foldpath_ros.planner.Planner` and
writes the plan as JSON (paths in execution order, confidences, retimed trajectories, stage
timings), printing a table of the paths.
"""
from pathlib import Path

MESH_SUFFIXES = ('.obj', '.stl', '.ply', '.off', '.glb', '.gltf')
CLOUD_SUFFIXES = ('.npy', '.xyz', '.ply')
UNIT_SCALE = {'m': 1.0, 'mm': 1e-3}


def register(subparsers):
    """Add the ``plan`` parser."""
    parser = subparsers.add_parser(
        'plan', help='plan spray paths for a part (mesh or point cloud) offline',
        description='Run the FoldPath planner on a mesh (sampled on its surface) or a point '
                    'cloud and write the ordered, retimed paths as JSON.')
    parser.add_argument('--checkpoint', default=None,
                        help='X.safetensors (X.json beside it); default: the shipped '
                             'models/foldpath_small.safetensors')
    parser.add_argument('--input', required=True,
                        help='part: mesh (.obj .stl .ply .off .glb) or cloud (.npy (M,3), '
                             '.xyz, .ply without faces)')
    parser.add_argument('--out', required=True, help='plan JSON to write')
    parser.add_argument('--png', default=None, help='also draw the part and paths here')
    parser.add_argument('--units', choices=sorted(UNIT_SCALE), default='m',
                        help='length unit of the input (PaintNet meshes are mm; default m)')
    parser.add_argument('--surface-points', type=int, default=20000,
                        help='points sampled on a mesh surface (default 20000)')
    parser.add_argument('--seed', type=int, default=0, help='surface sampling seed')
    parser.add_argument('--device', default='cpu', help="'cpu', 'cuda' or 'auto'")
    parser.add_argument('--threshold', type=float, default=None,
                        help='confidence threshold (default 0.5)')
    parser.add_argument('--max-paths', type=int, default=None, help='at most this many paths')
    parser.add_argument('--num-waypoints', type=int, default=None,
                        help="waypoints per path (default: the checkpoint's test_waypoints)")
    parser.add_argument('--spray-speed', type=float, default=None, help='m/s (default 0.3)')
    parser.add_argument('--control-period', type=float, default=None,
                        help='trajectory sample period, s (default 0.01)')
    parser.add_argument('--path-smoothing', type=float, default=None,
                        help='Gaussian low-pass of each path along its arc length before '
                        'retiming, m (default 0.015; 0: the raw network poses)')
    parser.add_argument('--retime-workers', type=int, default=0,
                        help='processes retiming the paths in parallel (default 0: one per '
                        'CPU core, at most 4; 1: in this process)')
    parser.add_argument('--no-trajectories', action='store_true',
                        help='leave the sampled trajectories out of the JSON')
    parser.set_defaults(func=plan_command)


def load_part_points(path, units='m', surface_points=20000, seed=0):
    """
    Return ``(points (M, 3) metres, mesh or None)`` read from a mesh or cloud file.

    Meshes are sampled uniformly on their surface (``surface_points``, seeded). Raises
    FileNotFoundError / ValueError naming the file.
    """
    import numpy as np

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'input not found: {path}')
    scale = UNIT_SCALE[units]
    suffix = path.suffix.lower()
    if suffix == '.npy':
        try:
            points = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as error:
            raise ValueError(f'{path}: not a readable .npy array: {error}') from None
        numeric = np.issubdtype(points.dtype, np.number)
        if points.ndim != 2 or points.shape[1] != 3 or not numeric:
            raise ValueError(f'{path}: expected a numeric (M, 3) array, got {points.dtype} '
                             f'{points.shape}')
        return points.astype(np.float64) * scale, None
    if suffix == '.xyz':
        try:
            points = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except ValueError as error:
            raise ValueError(f'{path}: not an x y z text file: {error}') from None
        if points.shape[1] < 3:
            raise ValueError(f'{path}: expected at least 3 columns, got {points.shape[1]}')
        return points[:, :3] * scale, None
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f'{path}: unsupported input type {suffix!r}; use one of '
                         f'{sorted(set(MESH_SUFFIXES + CLOUD_SUFFIXES))}')
    import trimesh

    from foldpath_ros.data.surface import sample_surface

    try:
        loaded = trimesh.load(str(path), process=False)
    except Exception as error:  # noqa: B902 - trimesh raises many types for bad files
        raise ValueError(f'{path}: cannot read: {error}') from None
    if isinstance(loaded, trimesh.Scene):
        loaded = loaded.to_geometry() if hasattr(loaded, 'to_geometry') else loaded.dump(
            concatenate=True)
    if isinstance(loaded, trimesh.PointCloud):
        return np.asarray(loaded.vertices, dtype=np.float64) * scale, None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f'{path}: no triangles and no points in the file')
    loaded.apply_scale(scale)
    try:
        points = sample_surface(loaded.vertices, loaded.faces, int(surface_points),
                                np.random.default_rng(seed))
    except ValueError as error:
        raise ValueError(f'{path}: {error}') from None
    return points, loaded


def format_table(rows):
    """Return a text table of ``rows`` (path, confidence, length m, duration s, gun on s)."""
    lines = [f'{"path":>4}  {"confidence":>10}  {"length m":>9}  {"duration s":>10}  '
             f'{"gun on s":>8}']
    for row in rows:
        lines.append(f'{row["path"]:>4}  {row["confidence"]:>10.3f}  {row["length"]:>9.3f}  '
                     f'{row["duration"]:>10.2f}  {row["firing"]:>8.2f}')
    return '\n'.join(lines)


def plan_table(plan):
    """Return the table rows of a :class:`~foldpath_ros.planner.Plan`."""
    lengths, durations = plan.path_lengths(), plan.durations()
    firing = [float(t.spraying[:-1].sum() * t.limits.control_period) for t in plan.trajectories]
    return [{'path': k, 'confidence': float(plan.confidences[k]), 'length': float(lengths[k]),
             'duration': float(durations[k]), 'firing': firing[k]}
            for k in range(plan.num_paths)]


def plan_command(args):
    """Run ``foldpath plan``; returns the exit status."""
    import json
    import os

    # On shared CPUs OpenMP's default spin-waiting made the network ~6x slower on the main
    # thread (measured: 1.2-1.5 s vs 0.19 s); it must be set before torch starts its pool.
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    import torch

    from foldpath_ros.planner import Planner, PlannerSettings, shipped_model_path

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))
    checkpoint = args.checkpoint or shipped_model_path()
    changes = {key: value for key, value in (
        ('confidence_threshold', args.threshold), ('max_paths', args.max_paths),
        ('num_waypoints', args.num_waypoints), ('spray_speed', args.spray_speed),
        ('control_period', args.control_period), ('path_smoothing', args.path_smoothing),
        ('retime_workers', args.retime_workers)) if value is not None}
    settings = PlannerSettings(**changes)
    points, mesh = load_part_points(args.input, args.units, args.surface_points, args.seed)
    planner = Planner.from_checkpoint(checkpoint, device=args.device, settings=settings)
    plan = planner.plan(points)
    document = plan.to_dict(include_trajectories=not args.no_trajectories)
    document['input'] = str(args.input)
    document['checkpoint'] = str(checkpoint)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(document, indent=1) + '\n')
    print(format_table(plan_table(plan)))
    print(f'{plan.num_paths} paths, cell time {plan.cell_time:.1f} s (transit '
          f'{plan.transit_distance:.2f} m), planned in {plan.timings["total"]:.0f} ms; '
          f'wrote {out}')
    for reason in plan.extras.get('unretimed_paths', []):
        print(f'dropped (cannot be retimed): {reason}')
    if args.png:
        from foldpath_ros.plan_figure import render_plan

        render_plan(args.png, plan.paths, plan.confidences, points=points,
                    vertices=None if mesh is None else mesh.vertices,
                    faces=None if mesh is None else mesh.faces,
                    title=f'{Path(args.input).name}: {plan.num_paths} paths')
        print(f'wrote {args.png}')
    return 0
