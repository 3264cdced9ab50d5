"""
The ``plan`` subcommand of ``foldpath``: the planner offline, without ROS.

``foldpath plan --checkpoint X.safetensors --input part.obj|.stl|.ply|.npy --out plan.json
[--png plan.png]`` reads a mesh (surface-sampled) or a point cloud (``.npy`` ``(M, 3)``, a
``.ply`` without faces, or ``.xyz`` text), runs :class:`foldpath_ros.planner.Planner` and
writes the plan as JSON (paths in execution order, confidences, retimed trajectories, stage
timings), printing a table of the paths.
"""
from pathlib import Path

from foldpath_ros.data.part_files import UNIT_SCALE


#: The planner settings that say where along ``s`` the network is asked for its paths.
WAYPOINT_SETTINGS = ('num_waypoints', 'waypoint_spacing', 'max_waypoints')


def add_waypoint_arguments(parser):
    """Add ``--num-waypoints``, ``--waypoint-spacing``, ``--max-waypoints`` (the planner's)."""
    parser.add_argument('--num-waypoints', type=int, default=None,
                        help="waypoints per path asked of the network, as the planner's "
                        "num_waypoints (default: the checkpoint's test_waypoints, the "
                        "paper's 384)")
    parser.add_argument('--waypoint-spacing', type=float, default=None,
                        help="largest mean gap (m) between a path's network poses: longer "
                        "paths are asked of the network at more waypoints, as the planner's "
                        'waypoint_spacing (default 0.02; 0: every path at --num-waypoints)')
    parser.add_argument('--max-waypoints', type=int, default=None,
                        help='at most this many network poses per path under '
                        "--waypoint-spacing, as the planner's max_waypoints (default 4096)")


def waypoint_changes(args):
    """Return the :data:`WAYPOINT_SETTINGS` ``args`` gives, ``{setting: value}``."""
    return {name: getattr(args, name) for name in WAYPOINT_SETTINGS
            if getattr(args, name) is not None}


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
    add_waypoint_arguments(parser)
    parser.add_argument('--spray-speed', type=float, default=None, help='m/s (default 0.3)')
    parser.add_argument('--control-period', type=float, default=None,
                        help='trajectory sample period, s (default 0.01)')
    parser.add_argument('--surface-snap', type=float, default=None,
                        help='move each deposition point along its spray direction onto the '
                        'part surface, by at most this, m (default 0.03; 0: off)')
    parser.add_argument('--surface-directions', type=float, default=None,
                        help="turn each spray direction to the scanned surface's local normal "
                        'where that is within this many degrees of it, after --surface-snap '
                        '(0-89 degrees; default 0: off)')
    parser.add_argument('--path-smoothing', type=float, default=None,
                        help='Gaussian low-pass of each path along its arc length before '
                        'retiming, m (default 0.015; 0: the raw network poses)')
    parser.add_argument('--ensemble-clouds', type=int, default=None,
                        help='samplings of the cloud the network plans, its paths averaged '
                        'per query (default 8; 1: one)')
    parser.add_argument('--retime-workers', type=int, default=None,
                        help='processes retiming the paths in parallel (default 0: one per '
                        'CPU core, at most 4; 1: in this process)')
    parser.add_argument('--no-trajectories', action='store_true',
                        help='leave the sampled trajectories out of the JSON')
    parser.set_defaults(func=plan_command)


def plan_command(args):
    """Run ``foldpath plan``; returns the exit status."""
    import json
    import os

    # On shared CPUs OpenMP's default spin-waiting made the network ~6x slower on the main
    # thread (measured: 1.2-1.5 s vs 0.19 s); it must be set before torch starts its pool.
    os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
    import torch

    from foldpath_ros.data.part_files import load_part_points
    from foldpath_ros.planner import format_table, plan_table, Planner, PlannerSettings
    from foldpath_ros.planner import shipped_model_path

    torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))
    checkpoint = args.checkpoint or shipped_model_path()
    changes = {key: value for key, value in (
        ('confidence_threshold', args.threshold), ('max_paths', args.max_paths),
        ('spray_speed', args.spray_speed),
        ('control_period', args.control_period), ('path_smoothing', args.path_smoothing),
        ('surface_snap', args.surface_snap),
        ('surface_directions', args.surface_directions), ('retime_workers', args.retime_workers),
        ('ensemble_clouds', args.ensemble_clouds))
        if value is not None}
    changes.update(waypoint_changes(args))
    settings = PlannerSettings().replace(**changes)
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
        from foldpath_ros.planner.figure import render_plan

        render_plan(args.png, plan.paths, plan.confidences, points=points,
                    vertices=None if mesh is None else mesh.vertices,
                    faces=None if mesh is None else mesh.faces,
                    title=f'{Path(args.input).name}: {plan.num_paths} paths')
        print(f'wrote {args.png}')
    return 0
