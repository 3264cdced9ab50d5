"""
FoldPath checkpoints: ``X.safetensors`` (weights) plus ``X.json`` (everything else) beside it.

The JSON holds the architecture (:func:`~foldpath_ros.model.config.model_config_to_dict`), the
normalisation scale in metres, the categories the model was trained on, free-form training
metadata and the library versions that wrote it. Loading rebuilds the model from these two
files alone (``json`` + ``safetensors.torch.load_file``): nothing is unpickled, so a checkpoint
cannot run code. Any missing, corrupt or mismatched file raises :class:`CheckpointError` naming
the path.
"""
from dataclasses import dataclass
import json
import math
from pathlib import Path

FORMAT = 'foldpath_ros.checkpoint'
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is missing, corrupt or does not match the architecture it declares."""


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A loaded checkpoint: the model in eval mode and what it was trained with."""

    # The rebuilt FoldPath in eval mode, on the requested device.
    model: object
    # Its FoldPathConfig.
    config: object
    # Metres per normalised unit (the dataset scale factor the model was trained with).
    normalization_scale: float
    # Part categories the model was trained on.
    categories: tuple
    # Training metadata as saved (epoch, metrics, ...), plus 'versions' of the writing libraries.
    metadata: dict

    @property
    def canonical_pose(self):
        """Return True when the model was trained in the canonical yaw (its input must be)."""
        return input_conventions(self.metadata)[0]

    @property
    def centre(self):
        """Return how its training centred the clouds ('vertices' or 'surface')."""
        return input_conventions(self.metadata)[1]


def input_conventions(metadata):
    """
    Return ``(canonical_pose, centre)`` of a checkpoint's ``metadata``: its input conventions.

    From the recorded ``train_config``; a checkpoint without one ran unturned on clouds centred
    on the mesh-vertex mean (PaintNet's convention).
    """
    train_config = (metadata or {}).get('train_config') or {}
    return (bool(train_config.get('canonical_pose', False)),
            train_config.get('centre', 'vertices'))


def checkpoint_paths(path):
    """Return ``(weights_path, json_path)`` for a stem, ``X.safetensors`` or ``X.json``."""
    path = Path(path)
    if path.suffix in ('.safetensors', '.json'):
        path = path.with_suffix('')
    return path.with_name(path.name + '.safetensors'), path.with_name(path.name + '.json')


def _versions():
    import numpy
    import torch

    import foldpath_ros

    return {'torch': torch.__version__, 'numpy': numpy.__version__,
            'foldpath_ros': foldpath_ros.__version__}


def save_checkpoint(path, model, *, normalization_scale, categories, metadata=None):
    """
    Write ``model`` to ``X.safetensors`` + ``X.json``; return the weights path.

    ``path`` is a stem or either file name. ``normalization_scale`` is in metres (positive);
    ``categories`` a sequence of category names; ``metadata`` a JSON-serialisable mapping.
    Both files are written to temporary names and renamed, so a crash never leaves a torn
    checkpoint under the final names.
    """
    from safetensors.torch import save_file

    from .config import model_config_to_dict

    weights_path, json_path = checkpoint_paths(path)
    scale = float(normalization_scale)
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f'normalization_scale must be a positive number of metres, got '
                         f'{normalization_scale!r}')
    if isinstance(categories, str):
        raise ValueError('categories must be a sequence of names, not a single string')
    document = {
        'format': FORMAT,
        'format_version': FORMAT_VERSION,
        'model': model_config_to_dict(model.config),
        'normalization_scale': scale,
        'categories': [str(name) for name in categories],
        'metadata': dict(metadata or {}),
        'versions': _versions(),
    }
    try:
        text = json.dumps(document, indent=2, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f'{json_path}: metadata is not JSON-serialisable: {error}') from None
    tensors = {name: tensor.detach().to('cpu').contiguous()
               for name, tensor in model.state_dict().items()}
    weights_path.parent.mkdir(parents=True, exist_ok=True)
    weights_tmp = weights_path.with_name(weights_path.name + '.tmp')
    json_tmp = json_path.with_name(json_path.name + '.tmp')
    save_file(tensors, str(weights_tmp), metadata={'format': FORMAT})
    json_tmp.write_text(text + '\n')
    weights_tmp.replace(weights_path)
    json_tmp.replace(json_path)
    return weights_path


def read_versioned_json(path, format_name, version, required, noun):
    """
    Return the JSON mapping at ``path`` written in ``format_name`` ``version``.

    ``required``: keys it must hold; ``noun``: what the file is, for the messages ("checkpoint
    config", "model set"). Raises :class:`CheckpointError` naming ``path`` when the file is
    missing, not JSON, of another format or version, or lacks a key.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f'{path}: {noun} (JSON) not found')
    try:
        document = json.loads(path.read_text(encoding='utf-8'))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CheckpointError(f'{path}: not valid JSON: {error}') from None
    if not isinstance(document, dict) or document.get('format') != format_name:
        raise CheckpointError(f'{path}: not a foldpath_ros {noun} '
                              f'(expected "format": "{format_name}")')
    if document.get('format_version') != version:
        raise CheckpointError(f'{path}: unsupported format_version '
                              f'{document.get("format_version")!r} (this code reads '
                              f'{version})')
    for key in required:
        if key not in document:
            raise CheckpointError(f'{path}: missing field "{key}"')
    return document


def _read_document(json_path):
    return read_versioned_json(json_path, FORMAT, FORMAT_VERSION,
                               ('model', 'normalization_scale', 'categories'),
                               'checkpoint config')


def _scale(document, json_path):
    scale = document['normalization_scale']
    if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not (
            math.isfinite(scale) and scale > 0):
        raise CheckpointError(f'{json_path}: normalization_scale must be a positive number of '
                              f'metres, got {scale!r}')
    return float(scale)


def read_normalization_scale(path):
    """
    Return a checkpoint's normalisation scale (m) from its JSON alone, weights not loaded.

    ``path``: stem or either file name. Raises :class:`CheckpointError` as
    :func:`load_checkpoint` does for the JSON.
    """
    _, json_path = checkpoint_paths(path)
    return _scale(_read_document(json_path), json_path)


def load_checkpoint(path, device='cpu'):
    """
    Load ``X.safetensors`` + ``X.json`` (``path``: stem or either name) into a LoadedCheckpoint.

    The model is rebuilt from the JSON architecture, its weights are loaded strictly (every
    tensor present with the expected shape, none extra) and it is put in eval mode on
    ``device``. Raises :class:`CheckpointError` naming the offending file otherwise.
    """
    import torch

    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from .config import model_config_from_dict
    from .foldpath import build_model

    weights_path, json_path = checkpoint_paths(path)
    document = _read_document(json_path)
    try:
        config = model_config_from_dict(document['model'])
    except ValueError as error:
        raise CheckpointError(f'{json_path}: bad architecture: {error}') from None
    scale = _scale(document, json_path)
    categories = document['categories']
    if not isinstance(categories, list) or not all(isinstance(c, str) for c in categories):
        raise CheckpointError(f'{json_path}: categories must be a list of names')
    metadata = document.get('metadata', {})
    if not isinstance(metadata, dict):
        raise CheckpointError(f'{json_path}: metadata must be a mapping')

    if not weights_path.is_file():
        raise CheckpointError(f'{weights_path}: checkpoint weights not found')
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as error:
        raise CheckpointError(f'{weights_path}: unreadable safetensors file: {error}') from None

    model = build_model(config)
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f'{weights_path}: weights do not match the architecture in {json_path.name}: '
            f'missing {missing[:5]}{"..." if len(missing) > 5 else ""}, '
            f'unexpected {unexpected[:5]}{"..." if len(unexpected) > 5 else ""}')
    for name, tensor in tensors.items():
        if tensor.shape != expected[name].shape:
            raise CheckpointError(
                f'{weights_path}: tensor {name} has shape {list(tensor.shape)}, the '
                f'architecture in {json_path.name} needs {list(expected[name].shape)}')
        if tensor.dtype != expected[name].dtype:
            raise CheckpointError(f'{weights_path}: tensor {name} has dtype {tensor.dtype}, '
                                  f'expected {expected[name].dtype}')
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f'{weights_path}: tensor {name} holds non-finite values')
    model.load_state_dict(tensors, strict=True)
    model.to(device).eval()
    metadata = dict(metadata)
    metadata.setdefault('versions', document.get('versions', {}))
    return LoadedCheckpoint(model=model, config=config, normalization_scale=scale,
                            categories=tuple(categories), metadata=metadata)
