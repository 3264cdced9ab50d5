"""
The ``foldpath train`` command: train FoldPath on a PaintNet-format folder or the stream.

::

    foldpath train --config configs/small.yaml --data stream --out runs/small
    foldpath train --config configs/small.yaml --data data/procedural --out runs/small
    foldpath train --out runs/small --resume --max-minutes 60
    foldpath train --config configs/small.yaml --data stream --out runs/more \
        --init models/foldpath_small.safetensors          # warm start, fresh schedule
    torchrun --nproc-per-node 2 -m foldpath_ros.cli train --config ... --data ... --out ...

The preset's ``model:`` section builds the network, its ``train:`` section (optional) sets the
:class:`~foldpath_ros.train.config.TrainConfig`; command-line options and ``--set key=value``
override it. ``--resume`` reads both from ``RUN_DIR/run_config.json`` instead, so a resumed run
cannot silently change its settings.
"""
import json
from pathlib import Path


def register(subparsers):
    """Add the ``train`` subcommand."""
    parser = subparsers.add_parser(
        'train', help='train a FoldPath model (one process, or many under torchrun)',
        description='Train FoldPath with Hungarian-matched path loss and focal confidence '
                    'loss; checkpoints, held-out evaluation and exact resume in RUN_DIR.')
    parser.add_argument('--config', type=Path,
                        help='YAML preset with model: and optional train: sections '
                             '(not needed with --resume)')
    parser.add_argument('--data', help="'stream' (fresh procedural parts every step) or a "
                                       'PaintNet-format folder (train/test splits)')
    parser.add_argument('--out', type=Path, required=True, help='run folder (RUN_DIR)')
    parser.add_argument('--resume', action='store_true',
                        help='continue the run in RUN_DIR exactly where it stopped')
    parser.add_argument('--init', type=Path, default=None, metavar='CKPT',
                        help='start a new run from the weights of CKPT (X.safetensors, same '
                        'architecture and normalisation scale), with a fresh optimizer and '
                        'learning-rate schedule')
    parser.add_argument('--init-optimizer', type=Path, default=None, metavar='RUN_DIR',
                        help="with --init: start Adam from the moment estimates of RUN_DIR's "
                        'training state (the run CKPT came from, same trainable parameters) '
                        'instead of zero; the learning-rate schedule is still new')
    parser.add_argument('--max-minutes', type=float, default=None,
                        help='stop with a checkpoint after this many minutes (resume later)')
    parser.add_argument('--stop-at-step', type=int, default=None,
                        help='stop with a checkpoint at this global step (resume later)')
    parser.add_argument('--epochs', type=int, help='override train.epochs')
    parser.add_argument('--max-steps', type=int, help='override train.max_steps')
    parser.add_argument('--batch-size', type=int, help='override train.batch_size (global)')
    parser.add_argument('--lr', type=float, help='override train.lr')
    parser.add_argument('--workers', type=int, help='override train.workers (data processes)')
    parser.add_argument('--seed', type=int, help='override train.seed')
    parser.add_argument('--categories', nargs='+', help='override train.categories')
    parser.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                        help='override any train.<KEY> (VALUE parsed as YAML), repeatable')
    parser.add_argument('--threads', type=int, default=None,
                        help='torch intra-op threads per process (default: torch default)')
    parser.add_argument('--device', default='auto', help="'auto', 'cpu' or 'cuda'")
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')
    parser.set_defaults(func=run_train)


def _overrides(args):
    import yaml

    from foldpath_ros.model.config import load_yaml

    values = {}
    for name, key in (('epochs', 'epochs'), ('max_steps', 'max_steps'),
                      ('batch_size', 'batch_size'), ('lr', 'lr'), ('workers', 'workers'),
                      ('seed', 'seed')):
        value = getattr(args, name)
        if value is not None:
            values[key] = value
    if args.categories:
        values['categories'] = list(args.categories)
    for assignment in args.set:
        key, sep, text = assignment.partition('=')
        if not sep or not key.strip():
            raise ValueError(f'--set expects KEY=VALUE, got {assignment!r}')
        try:
            values[key.strip()] = load_yaml(text)
        except yaml.YAMLError as error:
            raise ValueError(f'--set {assignment!r}: VALUE is not valid YAML: {error}') from None
    return values


def _configs(args):
    """
    Return ``(model_config, train_config, data_spec, scale)`` for a new or resumed run.

    ``scale`` is the normalisation scale the run is tied to, or None for a new run from
    scratch (its data's own): a resumed run's recorded one, a warm start's checkpoint's (its
    weights are tied to it, so a one-category fine-tune of an all-category model keeps it).
    """
    from foldpath_ros.model.checkpoint import read_normalization_scale
    from foldpath_ros.model.config import load_config_file, model_config_from_dict

    from .config import RESUME_FREE, TrainConfig

    overrides = _overrides(args)
    if args.resume:
        run_config = args.out / 'run_config.json'
        if not run_config.is_file():
            raise FileNotFoundError(f'--resume: {run_config} not found (not a run folder)')
        document = json.loads(run_config.read_text())
        model_config = model_config_from_dict(document['model'])
        train = dict(document['train'])
        for key, value in overrides.items():
            if key not in RESUME_FREE and train.get(key) != value:
                raise ValueError(f'--resume: train.{key} was {train.get(key)!r} in '
                                 f'{run_config}; a resumed run keeps its settings')
            train[key] = value
        data = args.data or document.get('data')
        stored = document.get('data')
        # a folder may move (another machine); switching between stream and folder may not
        if args.data and stored and args.data != stored and 'stream' in (args.data, stored):
            raise ValueError(f'--resume: the run trained on --data {document["data"]}, '
                             f'not {args.data}')
        return (model_config, TrainConfig.from_dict(train, f'{run_config}: train'), data,
                document.get('normalization_scale'))
    if args.config is None or args.data is None:
        raise ValueError('train: --config and --data are required (unless --resume)')
    model_config, rest = load_config_file(args.config)
    train = dict(rest.get('train') or {})
    train.update(overrides)
    scale = None if args.init is None else read_normalization_scale(args.init)
    return model_config, TrainConfig.from_dict(train, f'{args.config}: train'), args.data, scale


def _stream_data(config, model_config, dist_info, total_samples, scale=None):
    """
    Return ``(train_data, heldout_items, scale, categories)`` for ``--data stream``.

    ``scale`` (m per normalised unit, from :func:`_configs`) defaults to the categories'
    procedural factor.
    """
    from foldpath_ros.data.streaming import procedural_scale_factor, StreamingParts

    from .sources import StreamData

    categories = list(config.categories)
    if scale is None:
        scale = procedural_scale_factor(categories)
    stream = StreamingParts(categories, seed_start=config.stream_seed_start,
                            num_points=model_config.num_points, scale=scale,
                            length=max(total_samples, 1), centre=config.centre)
    heldout = []
    if dist_info.is_main:
        heldout_stream = StreamingParts(categories, seed_start=config.heldout_seed_start,
                                        num_points=model_config.num_points, scale=scale,
                                        length=config.heldout_size, centre=config.centre)
        train_last = config.stream_seed_start + total_samples // len(categories)
        if config.heldout_seed_start <= train_last and \
                config.stream_seed_start <= config.heldout_seed_start + config.heldout_size:
            raise ValueError(f'train.heldout_seed_start ({config.heldout_seed_start}) lies inside '
                             f'the training seeds {config.stream_seed_start}..{train_last}')
        heldout = [heldout_stream.item(i) for i in range(config.heldout_size)]
    return StreamData(stream, config, dist_info.rank, dist_info.world), heldout, scale, \
        categories


def _folder_data(root, config, model_config, dist_info):
    """Return ``(train_data, heldout_items, scale, categories)`` for a PaintNet folder."""
    from foldpath_ros.data.paintnet import dataset_scale_factor
    from foldpath_ros.data.paintnet_dataset import PaintNetDataset

    from .sources import MapData

    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f'--data {root}: not a folder (and not "stream")')
    categories = [c for c in config.categories if (root / c).is_dir()]
    if not categories:
        raise ValueError(f'--data {root}: none of the categories {list(config.categories)} '
                         'has a folder there')
    scale = dataset_scale_factor(root, categories)
    train_set = PaintNetDataset(root, categories, 'train', num_points=model_config.num_points,
                                scale=scale, resample_each_epoch=True, centre=config.centre)
    heldout = []
    if dist_info.is_main:
        test_set = PaintNetDataset(root, categories, 'test', num_points=model_config.num_points,
                                   scale=scale, centre=config.centre)
        count = min(config.heldout_size, len(test_set))
        # evenly spread over the test split (which lists categories one after another)
        picks = sorted({int(i) for i in
                        (j * len(test_set) // max(count, 1) for j in range(count))})
        heldout = [test_set[i] for i in picks]
    return MapData(train_set, config, dist_info.rank, dist_info.world), heldout, scale, \
        categories


def run_train(args):
    """Run ``foldpath train``; returns the exit status."""
    import torch

    from .distributed import init_distributed
    from .trainer import Trainer

    if args.threads is not None:
        if args.threads < 1:
            raise ValueError(f'--threads must be >= 1, got {args.threads}')
        torch.set_num_threads(args.threads)
    if args.max_minutes is not None and not args.max_minutes > 0:
        raise ValueError(f'--max-minutes must be > 0, got {args.max_minutes}')
    if args.init is not None and args.resume:
        raise ValueError('--init starts a new run from a checkpoint; --resume continues one '
                         '(its weights are in its state): use one of them')
    if args.init_optimizer is not None and args.init is None:
        raise ValueError("--init-optimizer carries a run's Adam moments into a warm start: "
                         'give --init CHECKPOINT too')
    model_config, config, data, scale = _configs(args)
    dist_info = init_distributed(args.device)
    try:
        steps_per_epoch = (config.stream_epoch_size // config.batch_size
                           if data == 'stream' else None)
        if data == 'stream':
            total = (config.max_steps or config.epochs * steps_per_epoch) * config.batch_size
            train_data, heldout, scale, categories = _stream_data(config, model_config,
                                                                  dist_info, total, scale)
        else:
            train_data, heldout, scale, categories = _folder_data(data, config, model_config,
                                                                  dist_info)
        trainer = Trainer(model_config, config, args.out, train_data, heldout, scale,
                          categories, dist_info=dist_info, resume=args.resume,
                          max_minutes=args.max_minutes, progress=not args.no_progress,
                          data_spec=str(data), stop_at_step=args.stop_at_step,
                          init_from=args.init, init_optimizer=args.init_optimizer)
        summary = trainer.run()
        if dist_info.initialised_here:
            import torch.distributed as dist

            # Every rank past its last collective before any tears the group down (a rank
            # that destroyed it while a peer's gloo threads still ran aborted the peer).
            dist.barrier()
    finally:
        if dist_info.initialised_here:
            import torch.distributed as dist

            dist.destroy_process_group()
    if dist_info.is_main:
        print(f'train: stopped at step {summary["step"]} ({summary["reason"]}); best held-out '
              f'loss {summary["best_heldout"]:.4f}; run folder {args.out}')
        if summary['reason'] in ('max_minutes', 'signal', 'stop_at_step'):
            print(f'train: continue with: foldpath train --out {args.out} --resume')
    return 0
