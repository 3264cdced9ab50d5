"""
The run folder ``RUN_DIR``: what a training run writes there and reads back to resume.

- ``last.safetensors`` + ``last.json``: the model (``foldpath_ros.model.checkpoint``), with
  the step in its metadata;
- ``train_state.pt``: optimizer and scheduler state, step, epoch, best held-out loss, RNG
  states; a plain dict of tensors and numbers, loaded with ``torch.load(weights_only=True)``
  (no pickled code), tagged ``"format": STATE_FORMAT``;
- ``best.safetensors`` + ``best.json``: the model with the lowest held-out loss so far;
- ``metrics.jsonl``: one JSON object per line, ``{"kind": "train" | "eval", "step": ...}``
  (read back with :func:`foldpath_ros.train.curves.read_metrics`);
- ``loss_curve.png`` at the end; ``run_config.json``: the configs the run was started with.

The :class:`~foldpath_ros.train.trainer.Trainer` decides what goes in; this module only knows
the files.
"""
import json
import os
from pathlib import Path

import torch

from .config import RESUME_FREE

STATE_FORMAT = 'foldpath_ros.train_state/1'
STATE_NAME = 'train_state.pt'


def start_run_folder(out_dir, run_config):
    """Create ``out_dir`` for a new run: write ``run_config.json``, an empty log."""
    out_dir = Path(out_dir)
    if (out_dir / STATE_NAME).exists():
        raise ValueError(f'{out_dir} already holds a run ({STATE_NAME}); pass --resume to '
                         'continue it or choose another --out')
    (out_dir / 'run_config.json').write_text(json.dumps(run_config, indent=2) + '\n')
    (out_dir / 'metrics.jsonl').write_text('')


def read_resumable(out_dir, config):
    """
    Return ``(train_state, run_config)`` of the run in ``out_dir``, checked for resuming.

    Refuses a folder without ``train_state.pt`` and ``last.*`` (FileNotFoundError), an
    unreadable or foreign state file, and a ``config`` (TrainConfig) that differs from the
    stored one outside the fields free to change on resume (ValueError; a field the stored one
    lacks counts as its default).
    """
    out_dir = Path(out_dir)
    state_path = out_dir / STATE_NAME
    for path in (state_path, out_dir / 'last.safetensors', out_dir / 'last.json'):
        if not path.exists():
            raise FileNotFoundError(f'--resume: {path} not found (no checkpoint to resume)')
    state = read_state(state_path)
    run_config = json.loads((out_dir / 'run_config.json').read_text())
    stored = run_config.get('train', {})
    # A field the stored config lacks was added after the run started: the run had its
    # default behaviour (each new field's default is the behaviour from before it existed).
    defaults = type(config)().to_dict()
    changed = sorted(k for k, v in config.to_dict().items()
                     if k not in RESUME_FREE and stored.get(k, defaults[k]) != v)
    if changed:
        raise ValueError(f'--resume: training config differs from {out_dir}/run_config.json '
                         f'in {changed}; resume with the same settings')
    return state, run_config


def read_state(path):
    """
    Return the training state dict in ``path`` (a ``train_state.pt``).

    ValueError for an unreadable file or one that is not a :data:`STATE_FORMAT` state.
    """
    try:
        state = torch.load(path, map_location='cpu', weights_only=True)
    except Exception as error:  # noqa: B902 - torch raises many types for a bad file
        raise ValueError(f'{path}: not a readable training state: {error}') from None
    if not isinstance(state, dict) or state.get('format') != STATE_FORMAT:
        raise ValueError(f'{path}: not a {STATE_FORMAT} file')
    return state


def write_state(out_dir, state):
    """Write ``train_state.pt`` (``state`` plus the format tag) through a temporary name."""
    tmp = Path(out_dir) / (STATE_NAME + '.tmp')
    torch.save({'format': STATE_FORMAT, **state}, tmp)
    os.replace(tmp, Path(out_dir) / STATE_NAME)


def append_record(out_dir, record):
    """Append one record to ``metrics.jsonl``."""
    with open(Path(out_dir) / 'metrics.jsonl', 'a') as stream:
        stream.write(json.dumps(record) + '\n')


def drop_records_after(out_dir, step):
    """Drop the log lines of steps after ``step`` (written after the checkpoint)."""
    metrics = Path(out_dir) / 'metrics.jsonl'
    kept = [line for line in metrics.read_text().splitlines()
            if line.strip() and json.loads(line).get('step', 0) <= step]
    metrics.write_text(''.join(line + '\n' for line in kept))
