"""
The ``foldpath`` command: offline data generation, training, evaluation and planning.

Each subcommand lives beside the code it drives; each module in :data:`COMMAND_MODULES`
exposes ``register(subparsers)``, which adds its parsers with ``set_defaults(func=...)``.
Heavy imports (torch, trimesh) happen inside the command functions, so ``foldpath --help``
stays fast.
"""
import argparse
import sys

from foldpath_ros import plan_command
from foldpath_ros.data import commands as data_commands
from foldpath_ros.metrics import commands as metrics_commands
from foldpath_ros.model import commands as model_commands
from foldpath_ros.train import commands as train_commands

COMMAND_MODULES = (
    data_commands,     # gen-data, show-sample
    train_commands,    # train
    metrics_commands,  # eval, score
    model_commands,    # model-set, calibrate, widen
    plan_command,      # plan
)


def build_parser():
    """Return the top-level argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog='foldpath',
        description='FoldPath spray-path generation: data, training, evaluation, planning.')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND')
    for module in COMMAND_MODULES:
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
