"""
Where the shipped model lies, and why a given model path cannot be a checkpoint.

No ament here: :func:`shipped_model_path` searches the folders it is given (the ROS side
passes the package's share directory from the ament index) and then the places an install
puts ``models/`` relative to this file: the source tree's ``models/`` and an install
prefix's ``share/foldpath_ros/models`` (pip into a venv, colcon's ``install/``).
"""
from pathlib import Path

#: File name of the model shipped in ``models/`` (installed to ``share/foldpath_ros/models``).
SHIPPED_MODEL = 'foldpath_small.safetensors'
#: Model file formats people try that are not a foldpath_ros checkpoint.
FOREIGN_MODEL_SUFFIXES = ('.pt', '.pth', '.ckpt', '.bin', '.onnx', '.pkl', '.pickle', '.h5',
                          '.tar', '.zip', '.npz')


def model_folders():
    """Return the ``models/`` folders an install or the source tree may hold, nearest first."""
    here = Path(__file__).resolve()
    package_root = here.parents[2]  # the folder holding foldpath_ros/
    folders = [package_root / 'models']
    for parent in here.parents[2:]:
        folders.append(parent / 'share' / 'foldpath_ros' / 'models')
    return folders


def shipped_model_path(first=()):
    """
    Return the path of the shipped model.

    ``first`` (folders) are searched before :func:`model_folders`; the first folder holding
    the model wins, else the path in the first candidate folder is returned (so the error
    names where it was expected).
    """
    candidates = [Path(folder) for folder in first] + model_folders()
    for folder in candidates:
        if (folder / SHIPPED_MODEL).is_file():
            return str(folder / SHIPPED_MODEL)
    return str(candidates[0] / SHIPPED_MODEL)


def check_model_files(path):
    """Raise CheckpointError naming ``path`` when it cannot be a checkpoint on disk."""
    from foldpath_ros.model.checkpoint import checkpoint_paths, CheckpointError

    given = Path(path)
    expected = 'a foldpath_ros checkpoint is X.safetensors with its config X.json beside it'
    if given.suffix.lower() in FOREIGN_MODEL_SUFFIXES:
        raise CheckpointError(f"{given}: '{given.suffix}' is not a supported model format "
                              f'({expected}, as written by foldpath train)')
    weights, config = checkpoint_paths(given)
    if not weights.is_file():
        also = '' if config.is_file() else f' (nor its config {config.name})'
        raise CheckpointError(f'{given}: model weights {weights} not found{also}; {expected}')
    if not config.is_file():
        raise CheckpointError(f'{given}: the weights exist but their config {config} is '
                              f'missing; {expected}')
