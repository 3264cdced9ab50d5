"""
Small FoldPath checkpoints for tests: the real architecture and file format, random weights.

``write_tiny_checkpoint(folder)`` saves a randomly initialised (seeded) FoldPath with a tiny
configuration through ``checkpoint.save_checkpoint``, so the node and planner tests load it
exactly like a trained model. Import from test modules (``from checkpoints import ...``) or
use the ``tiny_checkpoint`` fixture (session-scoped, registered by importing it in a
conftest or a test module). ``write_tiny_set(folder)`` makes a model set of three of them (a
general model, cuboids and windows) whose selector tells flat plates (cuboids) from tall
columns (windows).
"""
from pathlib import Path

import pytest

# A FoldPath small enough to build and run in milliseconds on one CPU core.
TINY_MODEL = {
    'num_points': 256,
    'num_queries': 8,
    'width': 32,
    'train_waypoints': 16,
    'test_waypoints': 32,
    'encoder': {
        'set_abstraction': [
            {'num_centroids': 64, 'radius': 0.3, 'num_neighbours': 16, 'channels': [16, 32]},
            {'num_centroids': 16, 'radius': 0.6, 'num_neighbours': 16, 'channels': [32, 64]},
        ],
        'propagation': [],
        'norm': 'layer',
    },
    'decoder': {'num_layers': 1, 'num_heads': 2, 'ffn_dim': 32, 'dropout': 0.0},
    'head': {'kind': 'implicit', 'hidden_dim': 32, 'num_layers': 2, 'activation': 'relu',
             'conditioning': 'modulation'},
}

#: Metres per normalised unit stored in the tiny checkpoints.
TINY_SCALE = 0.5


def write_tiny_checkpoint(folder, name='tiny', seed=0, scale=TINY_SCALE, train_config=None):
    """
    Write ``folder/name.safetensors`` + ``.json`` (seeded random init); return the path.

    ``train_config`` (a dict) is stored as the metadata's ``train_config``, as a training run
    stores its settings (``{'canonical_pose': True}`` makes a canonical-yaw model).
    """
    import torch

    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.config import model_config_from_dict
    from foldpath_ros.model.foldpath import build_model

    torch.manual_seed(seed)
    model = build_model(model_config_from_dict(TINY_MODEL))
    metadata = {'purpose': 'tests', 'seed': seed}
    if train_config is not None:
        metadata['train_config'] = dict(train_config)
    path = save_checkpoint(Path(folder) / name, model, normalization_scale=scale,
                           categories=['cuboids'], metadata=metadata)
    return Path(path)


def write_tiny_set(folder):
    """
    Write ``folder/tiny.set.json`` over three tiny checkpoints; return ``(path, plates, columns)``.

    ``plates`` and ``columns`` (12 clouds of 256 points each, normalised units) are what the
    selector was fitted on: plates are cuboids, columns windows. The set has no shelves or
    containers model.
    """
    import numpy as np
    import torch

    from foldpath_ros.model.checkpoint import load_checkpoint
    from foldpath_ros.model.model_set import save_model_set
    from foldpath_ros.model.selector import encoder_features, fit_selector

    folder = Path(folder)
    train_config = {'canonical_pose': True, 'centre': 'surface'}
    general = write_tiny_checkpoint(folder, 'general', seed=0, train_config=train_config)
    cuboids = write_tiny_checkpoint(folder, 'cuboids', seed=1, train_config=train_config)
    windows = write_tiny_checkpoint(folder, 'windows', seed=2, train_config=train_config)
    # Features of two unlike shapes (a flat plate and a tall thin column) label the classes.
    rng = np.random.default_rng(0)
    plates = rng.uniform(-1, 1, size=(12, 256, 3)) * [1.0, 1.0, 0.02]
    columns = rng.uniform(-1, 1, size=(12, 256, 3)) * [0.1, 0.1, 1.0]
    loaded = load_checkpoint(general)
    points = torch.from_numpy(np.concatenate([plates, columns])).float()
    features = encoder_features(loaded.model, points).double().numpy()
    selector = fit_selector(features, np.repeat([0, 1], 12), ('cuboids', 'windows'))
    path = save_model_set(folder / 'tiny.set.json', general,
                          {'cuboids': cuboids, 'windows': windows}, selector,
                          metadata={'purpose': 'tests'})
    return path, plates, columns


@pytest.fixture(scope='session')
def tiny_checkpoint(tmp_path_factory):
    """Return the path of a tiny random-weight checkpoint (written once per session)."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp('tiny_checkpoint'))
