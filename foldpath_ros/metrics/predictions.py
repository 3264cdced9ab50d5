"""
The predictions layout: any planner's output, laid out like the data set, for ``foldpath score``.

::

    <pred>/<category>/<sample>/trajectory.txt    the predicted paths, PaintNet format
    <pred>/<category>/<sample>/confidence.txt    one float per strokeId, in strokeId order

``<category>`` and ``<sample>`` are the data set's folder names (``cuboids/cuboids_0000042``).
``trajectory.txt`` is exactly the data set's format (``;``-separated, header
``X;Y;Z;A;B;C;strokeId``, millimetres, Euler 'yzx' degrees, one ``strokeId`` per predicted
path, ids ``0 .. n-1`` in order; read and written by :mod:`foldpath_ros.data.paintnet`), in the
part's own frame (the frame of its ``.obj``). ``confidence.txt`` holds one number per line
(blank lines and lines starting with ``#`` are ignored), as many as there are stroke ids; the
numbers rank predictions across the whole test set for AP, so any finite scale works (a
network's sigmoid, a planner's own score, or all equal). A planner that predicts nothing for a
sample writes ``confidence.txt`` empty and no ``trajectory.txt``: that sample then has no
predictions (all its GT paths are misses). A test sample without a folder is an error, so a
partial run cannot pass for a complete one.

Write every path the planner produced, not only its confident ones: AP ranks all of them,
while PCD and coverage use those at or above the confidence threshold
(``foldpath score --confidence-threshold``, default 0.5).
"""
from dataclasses import dataclass
from pathlib import Path

import numpy as np

CONFIDENCE_FILE = 'confidence.txt'


@dataclass
class SamplePrediction:
    """One sample's predictions: ``paths`` list of (T_i, 6) metres, ``confidences`` (N,)."""

    paths: list
    confidences: np.ndarray


def sample_folder(pred_root, category, name):
    """Return ``<pred_root>/<category>/<name>``."""
    return Path(pred_root) / category / name


def write_prediction(pred_root, category, name, paths, confidences):
    """
    Write one sample's predicted paths (metres) and confidences in the layout.

    Parameters
    ----------
    pred_root
        the predictions folder.
    category, name
        the sample's category and folder name in the data set.
    paths
        list of (T_i, 6) arrays: deposition points (m) and unit spray directions.
    confidences
        (N,) one finite number per path.

    """
    from foldpath_ros.data import paintnet
    confidences = np.asarray(confidences, dtype=np.float64).reshape(-1)
    if len(confidences) != len(paths):
        raise ValueError(f'{category}/{name}: {len(paths)} paths but {len(confidences)} '
                         'confidences')
    if not np.all(np.isfinite(confidences)):
        raise ValueError(f'{category}/{name}: non-finite confidence')
    folder = sample_folder(pred_root, category, name)
    folder.mkdir(parents=True, exist_ok=True)
    trajectory = folder / paintnet.TRAJECTORY_FILE
    if len(paths):
        paintnet.write_trajectory(trajectory, paths)
    elif trajectory.exists():
        trajectory.unlink()
    text = ''.join(f'{c:.9g}\n' for c in confidences)
    (folder / CONFIDENCE_FILE).write_text(text, encoding='utf-8')


def read_confidences(path):
    """Return the confidences (N,) of a ``confidence.txt``; errors name the file and line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f'{path}: confidence file not found')
    values = []
    for number, line in enumerate(path.read_text(encoding='utf-8').splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith('#'):
            continue
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f'{path}:{number}: not a number: {text!r}') from None
        if not np.isfinite(value):
            raise ValueError(f'{path}:{number}: confidence must be finite, got {text!r}')
        values.append(value)
    return np.asarray(values, dtype=np.float64)


def read_prediction(pred_root, category, name):
    """
    Read one sample's predictions from the layout.

    Returns
    -------
    a :class:`SamplePrediction` (paths in metres).

    Raises FileNotFoundError for a missing sample folder or confidence file, ValueError (the
    reader's ``PaintNetFormatError`` included) naming the file for bad content or a count
    mismatch between strokes and confidences.

    """
    from foldpath_ros.data import paintnet
    folder = sample_folder(pred_root, category, name)
    if not folder.is_dir():
        raise FileNotFoundError(f'{folder}: no predictions for test sample {category}/{name}')
    confidences = read_confidences(folder / CONFIDENCE_FILE)
    trajectory = folder / paintnet.TRAJECTORY_FILE
    if trajectory.exists():
        paths = paintnet.read_trajectory(trajectory)
    elif len(confidences) == 0:
        paths = []
    else:
        raise FileNotFoundError(f'{trajectory}: missing, but {folder / CONFIDENCE_FILE} lists '
                                f'{len(confidences)} confidences')
    if len(paths) != len(confidences):
        raise ValueError(f'{folder / CONFIDENCE_FILE}: {len(confidences)} confidences for '
                         f'{len(paths)} strokes in {trajectory}')
    return SamplePrediction(paths=paths, confidences=confidences)
