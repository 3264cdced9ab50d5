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
#: The shipped model set (per-category models and their selector), preferred when present.
SHIPPED_MODEL_SET = 'foldpath_small.set.json'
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


def shipped_model_path(first=(), names=(SHIPPED_MODEL_SET, SHIPPED_MODEL)):
    """
    Return the path of the shipped model: its model set when there is one, else the model.

    ``first`` (folders) are searched before :func:`model_folders`; the first folder holding
    one of ``names`` wins (the earlier name first), else the path of the last name in the
    first candidate folder is returned (so the error names where it was expected).
    """
    candidates = [Path(folder) for folder in first] + model_folders()
    for folder in candidates:
        for name in names:
            if (folder / name).is_file():
                return str(folder / name)
    return str(candidates[0] / names[-1])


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
