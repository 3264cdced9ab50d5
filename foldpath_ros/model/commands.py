"""
The ``model-set`` subcommand of ``foldpath``: bundle per-category models with their selector.

``foldpath model-set --general G.safetensors --specialist cuboids=C.safetensors ...
--data DIR --out X.set.json`` fits a :class:`~.selector.CategorySelector` on the general
model's encoder features of the data set's training parts (each category's folder is its
label) and writes the model set (:mod:`.model_set`). Each part gives ``--draws`` clouds
prepared as ``foldpath eval`` prepares them (a fresh surface sample each) and ``--scan-draws``
clouds as a scanner gives them to the node (:func:`scan_clouds`: 20,000 surface points, up
to 3 mm of noise, half of them only the faces one camera sees, turned by a random yaw),
prepared by the planner's own :meth:`~foldpath_ros.planner.Planner.network_input`. Its
accuracy on the test split is ``foldpath eval --checkpoint X.set.json``'s
``category_accuracy``; on scanner-like test clouds, ``scripts/selector_check.py``.
"""


def register(subparsers):
    """Add the ``model-set``, ``calibrate`` and ``widen`` parsers."""
    widen = subparsers.add_parser(
        'widen', help='copy a checkpoint into a wider architecture that computes the same',
        description="Write a checkpoint of --config's architecture (widths that stay or "
                    "double, everything else equal) whose network computes what --checkpoint's "
                    'does, to warm-start a larger model (foldpath train --init); '
                    'foldpath_ros/model/widen.py.')
    widen.add_argument('--checkpoint', required=True, help='X.safetensors to widen')
    widen.add_argument('--config', required=True, help='YAML preset of the wider architecture')
    widen.add_argument('--seed', type=int, default=0,
                       help="seed of the random split of copied inputs' weights (default 0)")
    widen.add_argument('--out', required=True, help='widened checkpoint to write')
    widen.set_defaults(func=run_widen)

    calibrate = subparsers.add_parser(
        'calibrate', help="Platt-scale a checkpoint's confidences (its paths and ranking kept)",
        description="Fit p = sigmoid(a z + b) on the confidence logits z of a checkpoint's "
                    "predictions on a split, labelled by AP's greedy matching at F >= --tau, "
                    'and write the checkpoint with a and b folded into its confidence head '
                    '(foldpath_ros/model/calibration.py).')
    calibrate.add_argument('--checkpoint', required=True, help='X.safetensors to calibrate')
    calibrate.add_argument('--data', required=True, help='PaintNet-format data set folder')
    calibrate.add_argument('--split', default='train', choices=('train', 'test'),
                           help='split fitted on (default train)')
    calibrate.add_argument('--categories', nargs='+', default=None,
                           help="categories fitted on (default: the checkpoint's)")
    calibrate.add_argument('--max-samples', type=int, default=100,
                           help='at most K parts per category (default 100)')
    calibrate.add_argument('--tau', default='auto',
                           help="F-score at which a prediction is a true stroke, or 'auto' "
                           "(default): of AP_DTW_easy's thresholds 0.05 ... 0.5, the one whose "
                           "calibrated confidences keep the expert's number of paths per part "
                           'at 0.5 on the fitting parts; its shift is then moved so that '
                           'exactly that many reach 0.5')
    calibrate.add_argument('--waypoint-spacing', type=float, default=None,
                           help="largest mean gap (m) between a path's poses, longer paths "
                           "asked of the network at more waypoints, as the planner's "
                           "waypoint_spacing (default: the planner's; 0: every path at "
                           'test_waypoints)')
    calibrate.add_argument('--out', required=True, help='calibrated checkpoint to write')
    calibrate.set_defaults(func=run_calibrate)

    bundle = subparsers.add_parser(
        'model-set', help='bundle per-category checkpoints and a fitted category selector',
        description="Fit a category selector on the general checkpoint's encoder features "
                    "of a data set's training parts and write a model set (X.set.json) the "
                    'planner, the node and foldpath eval load like a checkpoint.')
    bundle.add_argument('--general', required=True,
                        help='checkpoint trained on every category (its encoder feeds the '
                        'selector; it plans parts the selector is unsure of)')
    bundle.add_argument('--specialist', action='append', required=True, metavar='CAT=CKPT',
                        help='a category and its checkpoint; repeat for each category')
    bundle.add_argument('--data', required=True, help='PaintNet-format data set folder')
    bundle.add_argument('--split', default='train', choices=('train', 'test'),
                        help='split the selector is fitted on (default train)')
    bundle.add_argument('--max-samples', type=int, default=200,
                        help='at most K parts per category (default 200)')
    bundle.add_argument('--draws', type=int, default=2,
                        help="clouds per part prepared as foldpath eval's (default 2)")
    bundle.add_argument('--scan-draws', type=int, default=2,
                        help='scanner-like clouds per part (noise, partial views, any yaw) '
                        "prepared as the planner's (default 2)")
    bundle.add_argument('--out', required=True, help='model set to write (X.set.json); the '
                        'checkpoints must lie in its folder or below')
    bundle.set_defaults(func=run_model_set)


def _specialists(items):
    specialists = {}
    for item in items:
        category, separator, path = item.partition('=')
        if not separator or not category or not path:
            raise ValueError(f'--specialist {item!r}: expected CATEGORY=CHECKPOINT')
        if category in specialists:
            raise ValueError(f'--specialist: {category} given twice')
        specialists[category] = path
    if len(specialists) < 2:
        raise ValueError('a model set needs specialists for two or more categories')
    return specialists


#: Points of a scanner-like cloud, its largest noise (m) and the camera elevations (degrees).
SCAN_POINTS = 20000
SCAN_NOISE_M = 0.003
VIEW_ELEVATIONS_DEG = (15.0, 65.0)


def scan_clouds(mesh, count, rng):
    """
    Return ``count`` scanner-like clouds ``(M, 3)`` (metres) of a trimesh ``mesh``.

    Each: :data:`SCAN_POINTS` points uniform on the surface, Gaussian noise of a standard
    deviation uniform in [0, :data:`SCAN_NOISE_M`], every other one only the points on faces
    turned towards a camera at a random azimuth and elevation (a partial view, no occlusion),
    turned about the vertical by a random yaw.
    """
    import math

    import numpy as np
    import trimesh

    from foldpath_ros.data.canonical import rotation_z

    clouds = []
    for index in range(count):
        points, faces = trimesh.sample.sample_surface(mesh, SCAN_POINTS,
                                                      seed=int(rng.integers(2**31)))
        points = points + rng.normal(scale=rng.uniform(0.0, SCAN_NOISE_M), size=points.shape)
        if index % 2:
            azimuth = rng.uniform(0.0, 2.0 * math.pi)
            elevation = math.radians(rng.uniform(*VIEW_ELEVATIONS_DEG))
            view = np.array([math.cos(azimuth) * math.cos(elevation),
                             math.sin(azimuth) * math.cos(elevation), math.sin(elevation)])
            facing = mesh.face_normals[faces] @ view > 0.0
            if facing.sum() >= SCAN_POINTS // 10:
                points = points[facing]
        clouds.append(points @ rotation_z(rng.uniform(0.0, 2.0 * math.pi)).T)
    return clouds


def selector_features(loaded, data, split, categories, max_samples, draws, scan_draws=0,
                      batch_size=16, seed=0):
    """
    Return ``(features (S, 2C), labels (S,))`` of a split's parts for the selector.

    Each part's cloud is prepared as ``foldpath eval`` prepares it for ``loaded`` (its scale,
    centring and canonical yaw), ``draws`` times with fresh surface samples; and
    ``scan_draws`` :func:`scan_clouds` of it are prepared as the planner prepares a scan.
    """
    import numpy as np
    import torch

    from foldpath_ros.data.paintnet_dataset import network_batches, PaintNetDataset
    from foldpath_ros.planner import Planner

    from .selector import encoder_features

    planner = Planner(loaded.model, loaded.config, loaded.normalization_scale,
                      metadata=loaded.metadata)
    rng = np.random.default_rng(seed)
    features, labels = [], []
    for label, category in enumerate(categories):
        dataset = PaintNetDataset(data, [category], split=split,
                                  num_points=loaded.config.num_points,
                                  resample_each_epoch=True,
                                  scale=loaded.normalization_scale,
                                  centre=loaded.centre)
        indices = list(range(len(dataset)))[:max_samples]
        for draw in range(draws):
            dataset.set_epoch(draw)
            for items, batch in network_batches(dataset, indices, batch_size,
                                                loaded.canonical_pose):
                with torch.no_grad():
                    features.append(
                        encoder_features(loaded.model, batch['points']).double().numpy())
                labels += [label] * len(items)
        for index in indices if scan_draws else ():
            mesh = dataset.sample(index).mesh
            for cloud in scan_clouds(mesh, scan_draws, rng):
                _, _, sampled = planner.network_input(cloud)
                features.append(encoder_features(loaded.model, sampled).double().numpy())
                labels.append(label)
    return np.concatenate(features), np.asarray(labels)


def run_model_set(args):
    """Run ``foldpath model-set``; returns the exit status."""
    from foldpath_ros.model.checkpoint import load_checkpoint

    from .model_set import is_model_set, save_model_set, SUFFIX
    from .selector import fit_selector

    if not is_model_set(args.out):
        raise ValueError(f'--out {args.out}: a model set file name ends with {SUFFIX}')
    if args.max_samples < 1 or args.draws < 0 or args.scan_draws < 0 or not (
            args.draws + args.scan_draws):
        raise ValueError('--max-samples must be at least 1, --draws and --scan-draws at least '
                         '0 and one of them positive')
    specialists = _specialists(args.specialist)
    general = load_checkpoint(args.general)
    categories = list(specialists)
    features, labels = selector_features(general, args.data, args.split, categories,
                                         args.max_samples, args.draws, args.scan_draws)
    selector = fit_selector(features, labels, categories)
    metadata = {'selector_data': str(args.data), 'selector_split': args.split,
                'selector_max_samples': args.max_samples, 'selector_draws': args.draws,
                'selector_scan_draws': args.scan_draws}
    path = save_model_set(args.out, args.general, specialists, selector, metadata)
    print(f'selector fitted on {len(labels)} clouds ({selector.fit["samples"]}): accuracy '
          f'{selector.fit["accuracy"]:.3f} on them')
    print(f'wrote {path}')
    return 0


def run_calibrate(args):
    """Run ``foldpath calibrate``; returns the exit status."""
    import tempfile

    from foldpath_ros.metrics.commands import predict_checkpoint
    from foldpath_ros.metrics.scoring import fscore_matrices, ScoreOptions
    from foldpath_ros.model.checkpoint import load_checkpoint, save_checkpoint
    from foldpath_ros.planner.settings import PlannerSettings

    from .calibration import fit_calibration, fold_into_head
    from .model_set import is_model_set

    if is_model_set(args.checkpoint):
        raise ValueError(f'--checkpoint {args.checkpoint}: calibrate each checkpoint of a model '
                         'set, then rebuild the set (foldpath model-set)')
    tau = _tau_option(args.tau)
    if args.max_samples < 1:
        raise ValueError('--max-samples must be at least 1')
    spacing = PlannerSettings(**({} if args.waypoint_spacing is None else {
        'waypoint_spacing': args.waypoint_spacing})).waypoint_spacing
    loaded = load_checkpoint(args.checkpoint)
    categories = list(args.categories or loaded.categories)
    fscores, confidences, duplicates = [], [], []
    options = ScoreOptions(max_samples=args.max_samples)
    with tempfile.TemporaryDirectory() as predictions:
        predict_checkpoint(args.checkpoint, args.data, args.split, categories, predictions,
                           max_samples=args.max_samples, waypoint_spacing=spacing)
        for category in categories:
            matrices, values, flags = fscore_matrices(predictions, args.data, category,
                                                      args.split, options, with_duplicates=True)
            fscores += matrices
            confidences += values
            duplicates += flags
    fit = fit_calibration(fscores, confidences, tau, duplicates)
    summary = dict(fit, tau_option=args.tau, data=str(args.data), split=args.split,
                   categories=categories, calibrated_from=str(args.checkpoint),
                   waypoint_spacing=spacing)
    if 'confidence_calibration' in loaded.metadata:  # calibrating a calibrated model: keep it
        summary['previous'] = loaded.metadata['confidence_calibration']
    a, b = fit['scale'], fit['shift']
    fold_into_head(loaded.model, a, b)
    metadata = dict(loaded.metadata, confidence_calibration=summary)
    path = save_checkpoint(args.out, loaded.model, normalization_scale=loaded.normalization_scale,
                           categories=loaded.categories, metadata=metadata)
    print(f'calibrated on {fit["parts"]} {args.split} parts ({fit["predictions"]} predictions, '
          f'{fit["true_strokes_per_part"]:.1f} true strokes at F >= {fit["tau"]:g} per part, '
          f'expert {summary["expert_paths_per_part"]:.1f}): logit -> {a:.3f} z + {b:.3f} '
          f'(count shift {fit["count_shift"]:+.3f}); paths per part at 0.5 '
          f'{summary["paths_per_part_at_0.5_before"]:.1f} -> Platt '
          f'{fit["paths_per_part_at_0.5_platt"]:.1f} -> {fit["paths_per_part_at_0.5_after"]:.1f} '
          f'(duplicates the planner drops left out: '
          f'{fit["paths_per_part_at_0.5_with_duplicates"]:.1f} with them)')
    print(f'wrote {path}')
    return 0


def run_widen(args):
    """Run ``foldpath widen``; returns the exit status."""
    import torch

    from foldpath_ros.model.checkpoint import load_checkpoint, save_checkpoint

    from .config import load_config_file
    from .model_set import is_model_set
    from .widen import widen_model, WidenError, WIDEN_TOLERANCE

    if is_model_set(args.checkpoint):
        raise ValueError(f'--checkpoint {args.checkpoint}: a model set holds several '
                         'checkpoints; widen one of them')
    loaded = load_checkpoint(args.checkpoint)
    config, _ = load_config_file(args.config)
    wide = widen_model(loaded.model, config, seed=args.seed)
    check = torch.Generator().manual_seed(args.seed)
    points = torch.rand(1, config.num_points, 3, generator=check) - 0.5
    s = torch.linspace(-1.0, 1.0, 32)
    with torch.no_grad():
        old_poses, old_confidences = loaded.model(points, s)
        new_poses, new_confidences = wide(points, s)
    gap = max(float((old_poses - new_poses).abs().max()),
              float((old_confidences - new_confidences).abs().max()))
    if not gap <= WIDEN_TOLERANCE:
        raise WidenError(f'the widened network differs from {args.checkpoint} by {gap:.3g} on a '
                         f'random cloud (more than {WIDEN_TOLERANCE:g}); nothing written')
    metadata = dict(loaded.metadata, widened_from={
        'path': str(args.checkpoint), 'config': str(args.config), 'seed': args.seed,
        'max_output_change': gap})
    path = save_checkpoint(args.out, wide, normalization_scale=loaded.normalization_scale,
                           categories=loaded.categories, metadata=metadata)
    count = sum(parameter.numel() for parameter in loaded.model.parameters())
    wide_count = sum(parameter.numel() for parameter in wide.parameters())
    print(f'widened {count:,} -> {wide_count:,} parameters; largest change of a pose or '
          f'confidence on a random cloud {gap:.2e}')
    print(f'wrote {path}')
    return 0


def _tau_option(value):
    """Return ``--tau`` as a float in (0, 1], or None for 'auto'."""
    if value == 'auto':
        return None
    try:
        tau = float(value)
    except ValueError:
        raise ValueError(f"--tau must be 'auto' or a number in (0, 1], got {value!r}") from None
    if not 0.0 < tau <= 1.0:
        raise ValueError(f"--tau must be 'auto' or a number in (0, 1], got {value!r}")
    return tau
