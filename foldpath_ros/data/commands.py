"""
The ``gen-data`` and ``show-sample`` subcommands of ``foldpath``.

``foldpath gen-data --category C|all --num N --seed S --out DIR [--workers W]
[--test-fraction F]`` writes a procedural PaintNet-format data set (resumable);
``foldpath show-sample DIR/CATEGORY/SAMPLE --out x.png`` draws a sample's mesh and paths.
"""


def register(subparsers):
    """Add the ``gen-data`` and ``show-sample`` parsers."""
    gen = subparsers.add_parser(
        'gen-data', help='write a procedural data set in the PaintNet format',
        description='Generate procedural parts with expert spray paths in the PaintNet '
                    'format (mm OBJ + trajectory.txt + split JSONs). Re-running with the '
                    'same arguments skips finished samples.')
    gen.add_argument('--category', required=True,
                     help="a category (cuboids, windows, shelves, containers) or 'all'")
    gen.add_argument('--num', type=int, required=True, help='samples per category')
    gen.add_argument('--seed', type=int, default=0, help='first seed (default 0)')
    gen.add_argument('--out', required=True, help='data set root folder')
    gen.add_argument('--workers', type=int, default=1, help='worker processes (default 1)')
    gen.add_argument('--test-fraction', type=float, default=0.1,
                     help='fraction of samples in the test split (default 0.1)')
    gen.add_argument('--no-progress', action='store_true', help='no progress bar')
    gen.set_defaults(func=gen_data)

    show = subparsers.add_parser(
        'show-sample', help='render a sample (mesh + paths) to a PNG',
        description='Draw a PaintNet-format sample: the mesh in light grey, each path in its '
                    'own colour with spray-direction arrows.')
    show.add_argument('sample', help='sample folder, e.g. DIR/cuboids/cuboids_0000000')
    show.add_argument('--out', required=True, help='PNG file to write')
    show.add_argument('--elevation', type=float, default=25.0, help='view elevation, degrees')
    show.add_argument('--azimuth', type=float, default=-60.0, help='view azimuth, degrees')
    show.set_defaults(func=show_sample)


def gen_data(args):
    """Run ``gen-data``; returns the exit status."""
    from foldpath_ros.data import generate
    from foldpath_ros.data import parts
    from foldpath_ros.data.paintnet import dataset_scale_factor

    categories = list(parts.CATEGORIES) if args.category == 'all' else [args.category]
    counts = generate.generate_dataset(args.out, categories, args.num, seed=args.seed,
                                       workers=args.workers, test_fraction=args.test_fraction,
                                       progress=not args.no_progress)
    for category, (train, test) in counts.items():
        print(f'{category}: {train} train, {test} test samples')
    if any(train for train, _ in counts.values()):
        scale = dataset_scale_factor(args.out, [c for c, (t, _) in counts.items() if t])
        print(f'normalisation scale factor (train split): {scale:.6f} m')
    return 0


def show_sample(args):
    """Run ``show-sample``; returns the exit status."""
    from foldpath_ros.data.paintnet import read_sample
    from foldpath_ros.data.render import render_sample

    sample = read_sample(args.sample)
    points = sum(len(p) for p in sample.paths)
    render_sample(sample.mesh.vertices, sample.mesh.faces, sample.paths, args.out,
                  title=f'{sample.name}: {len(sample.paths)} paths, {points} poses',
                  elevation=args.elevation, azimuth=args.azimuth)
    print(f'wrote {args.out}')
    return 0
