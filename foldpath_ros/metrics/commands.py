"""
The ``eval``, ``score`` and ``baseline-retrieval`` subcommands of ``foldpath``.

``foldpath eval --checkpoint CKPT --data DIR [--split test] [--out REPORT_DIR]
[--save-predictions DIR] [--max-samples K]`` runs the network on the split, writes its
predictions in the predictions layout (``docs/PREDICTIONS.md``, :mod:`.predictions`), then
scores them exactly as ``foldpath score`` does: one scoring path for every planner.
``--method retrieval`` evaluates the retrieval baseline instead of a checkpoint.

``foldpath score --pred DIR --data DIR [--split test] [--out REPORT_DIR]`` scores any
planner's predictions; ``foldpath baseline-retrieval --data DIR --out PRED_DIR`` writes the
retrieval baseline's predictions; ``foldpath compare-reports R1 R2 ...`` tabulates several
reports side by side (FoldPath beside its baselines).

Both ``eval`` and ``score`` write ``report.md``, ``report.json`` and ``figures/*.png``
(:mod:`.report`).
"""
import dataclasses
import math
from pathlib import Path

from foldpath_ros.plan_command import add_waypoint_arguments, waypoint_changes


def _add_scoring_arguments(parser):
    parser.add_argument('--data', required=True, help='PaintNet-format data set folder')
    parser.add_argument('--split', default='test', choices=('test', 'train'),
                        help='split to evaluate (default test)')
    parser.add_argument('--categories', nargs='+', default=None,
                        help='categories to evaluate (default: all with the split)')
    parser.add_argument('--max-samples', type=int, default=None,
                        help='at most K samples per category (default: all)')
    parser.add_argument('--confidence-threshold', type=float, default=0.5,
                        help='predictions at/above it enter PCD and coverage (default 0.5); '
                             'AP always ranks all predictions')
    parser.add_argument('--no-coverage', action='store_true',
                        help='skip the paint-coverage simulation (the slow part)')
    parser.add_argument('--coverage-samples', type=int, default=None,
                        help='simulate coverage on at most K samples per category')
    parser.add_argument('--path-smoothing', type=float, default=None,
                        help='low-pass (m) of the predicted paths before they are retimed for '
                        "coverage, as the planner does (default 0.015, the planner's; 0: raw)")
    parser.add_argument('--surface-snap', type=float, default=None,
                        help='move every predicted deposition point along its spray direction '
                        'onto a 20,000-point scan of the part, by at most this (m), before '
                        "scoring, as the planner does (default 0.03, the planner's; 0: score "
                        'the predictions as they are, the paper)')
    parser.add_argument('--surface-directions', type=float, default=None,
                        help="then turn each spray direction to the normal of that scan's "
                        'local plane where it is within this many degrees, as the planner '
                        "does with surface_directions (default 0, the planner's: off)")
    parser.add_argument('--duplicate-distance', type=float, default=None,
                        help='a prediction above the threshold whose mean distance to a more '
                        'confident one is below this (m) is left out of PCD and coverage, as '
                        "the planner drops it (default 0.03, the planner's; 0: keep all)")
    parser.add_argument('--duplicate-overlap', type=float, default=None,
                        help='likewise one with more than this share of its points within '
                        '--duplicate-distance of a more confident one (default 0.5, the '
                        "planner's; 1: off)")
    parser.add_argument('--position-smoothing', type=float, default=None,
                        help='smoothing (m, standard deviation) the retimer applies to the '
                        'predicted deposition points however clean they look, for coverage, '
                        "as the planner does (default 0.0025, the planner's; 0: only the "
                        'estimated noise); the expert paths are retimed as they are')
    parser.add_argument('--retime', action='append', default=[], metavar='KEY=VALUE',
                        help='a retimer limit for the coverage simulation, for the expert '
                        'paths and the predictions alike (a RetimeLimits field, e.g. '
                        "max_jerk=60; default: RetimeLimits' own, the planner's limits at a "
                        '4 ms sample period), repeatable')
    parser.add_argument('--workers', type=int, default=1,
                        help='processes for the DTW F-scores (default 1)')
    parser.add_argument('--no-figures', action='store_true', help='write no PNG figures')
    parser.add_argument('--no-progress', action='store_true', help='no progress bars')


def register(subparsers):
    """Add the ``eval``, ``score``, ``baseline-retrieval`` and ``compare-reports`` parsers."""
    evaluate = subparsers.add_parser(
        'eval', help='evaluate a checkpoint (or the retrieval baseline) on a data set',
        description='Run a FoldPath checkpoint on a PaintNet-format split, write its '
                    'predictions in the predictions layout, and score them: PCD, AP_DTW^50, '
                    'AP_DTW, AP_DTW^easy, paint coverage; Markdown + JSON table, figures.')
    source = evaluate.add_mutually_exclusive_group(required=True)
    source.add_argument('--checkpoint', help='checkpoint (X.safetensors, X.json or stem X) or '
                        'model set (X.set.json: each sample planned by the model its selector '
                        'chooses)')
    source.add_argument('--method', choices=('retrieval',),
                        help='evaluate a baseline instead of a checkpoint')
    _add_scoring_arguments(evaluate)
    evaluate.add_argument('--out', default='eval_report', help='report folder')
    evaluate.add_argument('--save-predictions', default=None,
                          help='predictions folder (default: <out>/predictions)')
    evaluate.add_argument('--batch-size', type=int, default=4, help='clouds per forward pass')
    evaluate.add_argument('--device', default='cpu', help="torch device (default 'cpu')")
    evaluate.add_argument('--category', default='auto',
                          help="a model set's model: 'auto' (its selector, the default), "
                          "'general' or a category, as the planner's category setting")
    evaluate.add_argument('--category-min-probability', type=float, default=None,
                          help="below it the set's general model plans (default: the "
                          "planner's category_min_probability)")
    evaluate.add_argument('--ensemble', type=int, default=None,
                          help='clouds drawn per sample and planned together, the paths '
                          "combined per query, as the planner's ensemble_clouds (default: "
                          "the planner's; 1: one cloud, the paper's protocol)")
    add_waypoint_arguments(evaluate)
    evaluate.set_defaults(func=run_eval)

    score = subparsers.add_parser(
        'score', help="score any planner's predictions folder against a data set",
        description='Score predictions laid out as <pred>/<category>/<sample>/trajectory.txt '
                    '(PaintNet format, mm) + confidence.txt (one float per strokeId); see '
                    'docs/PREDICTIONS.md.')
    score.add_argument('--pred', required=True, help='predictions folder')
    _add_scoring_arguments(score)
    score.add_argument('--out', default='score_report', help='report folder')
    score.add_argument('--name', default=None, help='method name in the table (default: '
                       'the predictions folder name)')
    score.set_defaults(func=run_score)

    retrieval = subparsers.add_parser(
        'baseline-retrieval', help="write the retrieval baseline's predictions",
        description='For each sample of a split, the training part nearest in chamfer '
                    "distance donates its paths, mapped onto the sample's bounding box.")
    retrieval.add_argument('--data', required=True, help='PaintNet-format data set folder')
    retrieval.add_argument('--out', required=True, help='predictions folder to write')
    retrieval.add_argument('--split', default='test', choices=('test', 'train'))
    retrieval.add_argument('--categories', nargs='+', default=None)
    retrieval.add_argument('--max-samples', type=int, default=None)
    retrieval.add_argument('--no-progress', action='store_true')
    retrieval.set_defaults(func=run_baseline_retrieval)

    compare = subparsers.add_parser(
        'compare-reports', help='put several eval/score reports side by side',
        description='Print (and optionally write) a Markdown table in the paper layout: one '
                    'block per category, one row per report (method).')
    compare.add_argument('reports', nargs='+', help='report folders (each with report.json)')
    compare.add_argument('--out', default=None, help='Markdown file to write')
    compare.set_defaults(func=run_compare)


def run_compare(args):
    """Run ``foldpath compare-reports``; returns the exit status."""
    from foldpath_ros.metrics.report import comparison_table
    table = comparison_table(args.reports)
    print(table)
    if args.out:
        Path(args.out).write_text(table, encoding='utf-8')
    return 0


def _progress(args):
    if args.no_progress:
        return None
    from tqdm import tqdm
    return tqdm


def _check_counts(args):
    for name in ('max_samples', 'coverage_samples'):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise ValueError(f'--{name.replace("_", "-")} must be >= 1, got {value}')
    if getattr(args, 'workers', 1) < 1:
        raise ValueError(f'--workers must be >= 1, got {args.workers}')
    if getattr(args, 'batch_size', 1) < 1:
        raise ValueError(f'--batch-size must be >= 1, got {args.batch_size}')


def _retime_limits(args):
    """Return the RetimeLimits of the ``--retime KEY=VALUE`` options (defaults elsewhere)."""
    from foldpath_ros.execution import RetimeLimits

    names = [f.name for f in dataclasses.fields(RetimeLimits) if f.name != 'position_smoothing']
    values = {}
    for assignment in args.retime:
        key, sep, text = assignment.partition('=')
        key = key.strip()
        if key == 'position_smoothing':
            raise ValueError('--retime position_smoothing: the predictions get it with '
                             '--position-smoothing, the expert paths none')
        if not sep or key not in names:
            raise ValueError(f'--retime expects KEY=VALUE with KEY one of {", ".join(names)}, '
                             f'got {assignment!r}')
        try:
            values[key] = float(text)
        except ValueError:
            raise ValueError(f'--retime {assignment!r}: {text!r} is not a number') from None
    return RetimeLimits(**values)


def _categories(args):
    from foldpath_ros.metrics.scoring import categories_present
    present = categories_present(args.data, args.split)
    if args.categories is None:
        return present
    missing = [c for c in args.categories if c not in present]
    if missing:
        raise ValueError(f'{args.data}: no {args.split} split for {", ".join(missing)} '
                         f'(present: {", ".join(present)})')
    return list(args.categories)


def _score_and_report(args, pred_dir, method, extra_settings):
    from foldpath_ros.metrics.report import markdown_table, write_report
    from foldpath_ros.metrics.scoring import score_predictions, ScoreOptions

    # the planner's path_smoothing, surface_snap, surface_directions etc. unless given
    # (ScoreOptions' defaults)
    planner_like = {key: value for key, value in (
        ('path_smoothing', args.path_smoothing), ('surface_snap', args.surface_snap),
        ('surface_directions', args.surface_directions),
        ('duplicate_distance', args.duplicate_distance),
        ('duplicate_overlap', args.duplicate_overlap),
        ('position_smoothing', args.position_smoothing)) if value is not None}
    options = ScoreOptions(confidence_threshold=args.confidence_threshold,
                           coverage=not args.no_coverage,
                           coverage_samples=args.coverage_samples, workers=args.workers,
                           max_samples=args.max_samples, retime_limits=_retime_limits(args),
                           **planner_like)
    categories = _categories(args)
    summaries, samples = score_predictions(pred_dir, args.data, args.split, categories,
                                           options, _progress(args))
    settings = dict(extra_settings, data=str(args.data), split=args.split,
                    predictions=str(pred_dir), delta=options.delta,
                    theta_deg=options.theta_deg, gt_max_spacing_m=options.gt_max_spacing,
                    confidence_threshold=options.confidence_threshold,
                    coverage=options.coverage, coverage_samples=options.coverage_samples,
                    max_samples=options.max_samples, path_smoothing_m=options.path_smoothing,
                    surface_snap_m=options.surface_snap,
                    surface_directions_deg=options.surface_directions,
                    duplicate_distance_m=options.duplicate_distance,
                    duplicate_overlap=options.duplicate_overlap,
                    position_smoothing_m=options.position_smoothing,
                    retime_limits=dataclasses.asdict(options.retime_limits))
    files = write_report(args.out, summaries, samples, method, settings,
                         figures=not args.no_figures)
    print(markdown_table(summaries, method))
    print(f'report: {files[0]} (+ {len(files) - 1} files)')
    return 0


def run_score(args):
    """Run ``foldpath score``; returns the exit status."""
    _check_counts(args)
    pred_dir = Path(args.pred)
    if not pred_dir.is_dir():
        raise FileNotFoundError(f'{pred_dir}: predictions folder not found')
    return _score_and_report(args, pred_dir, args.name or pred_dir.name, {})


def _write_retrieval(data, out, split, categories, max_samples, progress):
    from foldpath_ros.metrics.predictions import write_prediction
    from foldpath_ros.metrics.retrieval import retrieval_predictions
    count = 0
    for category in categories:
        for name, paths, confidences in retrieval_predictions(data, category, split,
                                                              max_samples, progress):
            write_prediction(out, category, name, paths, confidences)
            count += 1
    return count


def run_baseline_retrieval(args):
    """Run ``foldpath baseline-retrieval``; returns the exit status."""
    _check_counts(args)
    count = _write_retrieval(args.data, args.out, args.split, _categories(args),
                             args.max_samples, _progress(args))
    print(f'wrote retrieval predictions for {count} samples to {args.out}')
    return 0


def predict_checkpoint(checkpoint, data, split, categories, out, max_samples=None,
                       batch_size=4, device='cpu', progress=None, selection=None,
                       model_category='auto', min_probability=0.8, ensemble=1,
                       num_waypoints=None, waypoint_spacing=0.0, max_waypoints=None):
    """
    Run a checkpoint on a split and write every query's path in the predictions layout.

    Inputs are the data set's normalised clouds (``checkpoint.normalization_scale``, each
    centred as the checkpoint's ``train_config.centre`` says, mesh-vertex mean by default) at
    ``config.num_points`` points; the paths are sampled at
    ``s = linspace(-1, 1, num_waypoints)`` (default ``config.test_waypoints``) and mapped
    back to metres. ``waypoint_spacing`` (m) > 0 samples the paths as the planner's setting
    of that name does (the default 0 does not: ``foldpath eval`` and ``calibrate`` pass the
    planner's): a batch whose longest path (of every query: none is left out by confidence
    here) needs more poses for a mean gap of at most that runs again at that many (at most
    ``max_waypoints``, default the planner's), and each path is thinned to its own length's
    count (:mod:`foldpath_ros.model.density`).

    ``checkpoint`` may be a model set (``X.set.json``): each sample is then planned by the
    model its selector chooses (``model_category``, ``min_probability`` as the planner's
    ``category``, ``category_min_probability``), never by the sample's known category, and
    ``selection`` (a dict, when given) receives ``{true category: {chosen model: count}}``.

    ``ensemble`` > 1 plans each sample as the planner's ``ensemble_clouds`` does: that many
    clouds of it (draws 0, 1, ... of ``PaintNetDataset.clouds``, all turned by draw 0's
    canonical yaw), the model chosen on draw 0, the paths combined per query
    (:func:`foldpath_ros.model.ensemble.part_decoder`).

    Returns
    -------
    the number of samples written.

    """
    import torch

    from foldpath_ros.data.canonical import from_canonical
    from foldpath_ros.data.normalize import Normalization
    from foldpath_ros.data.paintnet_dataset import network_batches, PaintNetDataset
    from foldpath_ros.metrics.predictions import write_prediction
    from foldpath_ros.model.checkpoint import load_checkpoint
    from foldpath_ros.model.density import DEFAULT_MAX_WAYPOINTS, predict_by_length, thin_path
    from foldpath_ros.model.model_set import is_model_set, load_model_set

    max_waypoints = DEFAULT_MAX_WAYPOINTS if max_waypoints is None else max_waypoints
    model_set = load_model_set(checkpoint, device=device) if is_model_set(checkpoint) else None
    loaded = model_set.general if model_set else load_checkpoint(checkpoint, device=device)
    config = loaded.config
    base = int(num_waypoints or config.test_waypoints)
    spacing = waypoint_spacing / loaded.normalization_scale  # network units
    # centred and turned as the model was trained (its train_config)
    canonical = loaded.canonical_pose
    count = 0
    for category in categories:
        dataset = PaintNetDataset(data, [category], split=split,
                                  num_points=config.num_points,
                                  scale=loaded.normalization_scale, centre=loaded.centre)
        indices = list(range(len(dataset)))[:max_samples]
        wrap = progress or (lambda iterable, **_: iterable)
        batches = network_batches(dataset, indices, batch_size, canonical)
        for start, (items, batch) in zip(range(0, len(indices), batch_size),
                                         wrap(batches, total=math.ceil(len(indices) / batch_size),
                                              desc=f'{category}: predicting', unit='batch')):
            points = batch['points'].to(device)  # (B, P, 3)
            draws = [dataset.clouds(index, range(1, ensemble))
                     for index in indices[start:start + batch_size]] if ensemble > 1 else None
            with torch.no_grad():
                predict = _batch_decoder(loaded.model, model_set, points, items, draws,
                                         category, selection, model_category, min_probability)
                poses, confidences = predict_by_length(predict, base, spacing, max_waypoints,
                                                       device)
            poses = poses.double().cpu().numpy()  # (B, N, T, 6) normalised
            confidences = confidences.double().cpu().numpy()  # (B, N)
            for b, name in enumerate(batch['name']):
                norm = Normalization(batch['centre'][b], batch['scale'][b])
                sample_poses = poses[b]  # (N, T, 6) normalised, network frame
                if canonical:
                    sample_poses = from_canonical(sample_poses, items[b]['rotation'])
                paths = [thin_path(norm.to_metres(path), base, waypoint_spacing)
                         for path in sample_poses]  # N x (T_i, 6) metres
                write_prediction(out, category, name, paths, confidences[b])
                count += 1
    return count


def _batch_decoder(model, model_set, points, items, draws, true_category, selection,
                   model_category, min_probability):
    """
    Return ``decode(s) -> (poses [B, N, T, 6], confidences [B, N])`` of one batch.

    The models are chosen (and counted in ``selection``) and the prototypes computed here,
    once, whatever ``s`` the caller asks for. ``points`` [B, P, 3]; ``draws[b]`` (None: one
    cloud per sample): sample ``b``'s other clouds (normalised, as drawn), turned here by
    ``items[b]``'s canonical rotation and planned with it as one ensemble
    (:func:`foldpath_ros.model.ensemble.part_decoder`); ``model`` plans unless
    ``model_set`` chooses on ``points[b]``.
    """
    import numpy as np
    import torch

    from foldpath_ros.data.canonical import rotate_poses
    from foldpath_ros.model.ensemble import part_decoder

    if draws is None and model_set is None:  # the whole batch through one network
        prototypes = model.prototypes(points)  # (B, N, C)
        return lambda s: tuple(model.decode(prototypes, s))
    decoders = []
    for b, item in enumerate(items):
        clouds = points[b:b + 1]  # (1, P, 3)
        if draws is not None:
            rotation = item.get('rotation', np.eye(3))
            clouds = torch.cat([clouds] + [torch.from_numpy(rotate_poses(
                cloud, rotation)).float().to(points.device).unsqueeze(0) for cloud in draws[b]])
        chosen = model if model_set is None else _choose_in_set(
            model_set, points[b:b + 1], true_category, selection, model_category,
            min_probability)
        decoders.append(part_decoder(chosen, chosen.prototypes(clouds)))

    def decode(s):
        parts = [decoder(s) for decoder in decoders]  # B x ([1, N, T, 6], [1, N])
        return torch.cat([part[0] for part in parts]), torch.cat([part[1] for part in parts])
    return decode


def _choose_in_set(model_set, points, true_category, selection, model_category,
                   min_probability):
    """Return the set's model for one cloud ``points`` [1, P, 3]; count the choice."""
    choice = model_set.choose(points, model_category, min_probability)
    if selection is not None:
        row = selection.setdefault(true_category, {})
        row[choice.name] = row.get(choice.name, 0) + 1
    return choice.model


def run_eval(args):
    """Run ``foldpath eval``: predict, write the predictions layout, score it."""
    _check_counts(args)
    categories = _categories(args)
    pred_dir = Path(args.save_predictions or Path(args.out) / 'predictions')
    progress = _progress(args)
    if args.method == 'retrieval':
        given = waypoint_changes(args)
        if given:
            raise ValueError(f"--{next(iter(given)).replace('_', '-')} asks the network for "
                             'its paths: it needs --checkpoint (the retrieval baseline copies '
                             'training paths)')
        count = _write_retrieval(args.data, pred_dir, args.split, categories,
                                 args.max_samples, progress)
        method, extra = 'retrieval', {'method': 'retrieval'}
    else:
        from foldpath_ros.model.model_set import is_model_set, SUFFIX
        from foldpath_ros.planner.settings import PlannerSettings

        settings = PlannerSettings(category=args.category, **(
            {} if args.category_min_probability is None
            else {'category_min_probability': args.category_min_probability}), **(
            {} if args.ensemble is None else {'ensemble_clouds': args.ensemble}),
            **waypoint_changes(args))
        selection = {}
        count = predict_checkpoint(args.checkpoint, args.data, args.split, categories,
                                   pred_dir, args.max_samples, args.batch_size, args.device,
                                   progress, selection, settings.category,
                                   settings.category_min_probability, settings.ensemble_clouds,
                                   settings.num_waypoints, settings.waypoint_spacing,
                                   settings.max_waypoints)
        name = Path(args.checkpoint).name
        method = name[:-len(SUFFIX)] + '_set' if is_model_set(name) else Path(name).stem
        extra = {'checkpoint': str(args.checkpoint), 'ensemble': settings.ensemble_clouds,
                 'num_waypoints': settings.num_waypoints,
                 'waypoint_spacing': settings.waypoint_spacing,
                 'max_waypoints': settings.max_waypoints}
        if selection:
            right = sum(row.get(true, 0) for true, row in selection.items())
            extra.update(model_category=settings.category,
                         category_min_probability=settings.category_min_probability,
                         model_choices=selection,
                         category_accuracy=right / sum(sum(row.values())
                                                       for row in selection.values()))
            print(f'model choices (true category: chosen model counts): {selection}; '
                  f'right {extra["category_accuracy"]:.3f}')
    print(f'wrote predictions for {count} samples to {pred_dir}')
    args.categories = categories
    return _score_and_report(args, pred_dir, method, extra)
