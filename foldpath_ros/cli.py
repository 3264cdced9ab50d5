"""
The ``foldpath`` command: offline data generation, training, evaluation and planning.

Each subcommand lives beside the code it drives; a module listed in :data:`COMMAND_MODULES`
exposes ``register(subparsers)``, which adds its parsers with ``set_defaults(func=...)``.
Heavy imports (torch, trimesh) happen inside the command functions, so ``foldpath --help``
stays fast.
"""
import argparse
import importlib
import sys

COMMAND_MODULES = (
    'foldpath_ros.data.commands',     # gen-data, show-sample
    'foldpath_ros.train.commands',    # train
    'foldpath_ros.metrics.commands',  # eval, score
    'foldpath_ros.plan_command',      # plan
)


def build_parser():
    """Return the top-level argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog='foldpath',
        description='FoldPath spray-path generation: data, training, evaluation, planning.')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND')
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name != name:
                raise
            continue  # that capability has not landed yet
        module.register(subparsers)
    return parser


def main(argv=None):
    """Run the ``foldpath`` command; returns the process exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, 'func', None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print('foldpath: interrupted', file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, OSError) as error:
        print(f'foldpath {args.command}: error: {error}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
