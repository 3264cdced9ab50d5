"""
Test-time waypoints by path length: sample each network path as densely as its length needs.

The network's paths are implicit in ``s``, so they can be sampled at any count. The
checkpoint's ``test_waypoints`` (the paper's 384) leaves 7 cm between the poses of a median
27 m container stroke and 20 cm on the longest, 78 m, where the metric's position threshold
is 2.0-3.6 cm and its GT is densified to 1 cm: a GT point between two poses then fails for
want of a pose, not because the path is wrong (issue 12, twenty-seventh session: containers'
AP_DTW 29.3 at 384 against 32.2 at 1,536).

``waypoint_spacing`` asks for at most that mean gap between consecutive poses (``s`` is not
arc length, so single gaps may be longer where the network moves faster along ``s``).
:func:`predict_by_length` runs the network at the base count first; when a path it kept is
longer than ``(base - 1) x spacing`` it runs again at the count the longest of them needs
(at most ``max_waypoints``), and :func:`thin_path` then takes each path down to its own
count, ``ceil(L / spacing) + 1`` poses (never fewer than the base count), evenly in ``s``.
A plan whose paths are all short enough is the base count's, unchanged. No ROS.
"""
import math

import numpy as np

#: Default spacing (m): the smallest position threshold of the metric at the procedural
#: scales (2.0 cm on cuboids), so that a point between two poses is at most 1 cm from one.
DEFAULT_SPACING = 0.02
#: Default cap on the poses of one path (a 78 m container stroke at 2 cm needs 3,900).
DEFAULT_MAX_WAYPOINTS = 4096


def path_lengths(poses):
    """
    Return the polyline length of every path in ``poses`` ``(..., T, 6)`` (torch or numpy).

    Lengths are in the positions' units; a path with a non-finite pose (a query whose path
    head did not run) has a NaN length.
    """
    if isinstance(poses, np.ndarray):
        return np.linalg.norm(np.diff(poses[..., :3], axis=-2), axis=-1).sum(-1)
    return poses[..., :3].diff(dim=-2).norm(dim=-1).sum(-1)


def needed_waypoints(length, spacing, maximum):
    """
    Return the poses a path of ``length`` needs for a mean gap of at most ``spacing``.

    ``ceil(length / spacing) + 1``, at most ``maximum`` (which also bounds a ratio too large
    for an integer); same units for ``length`` and ``spacing`` > 0.
    """
    steps = float(length) / spacing
    return int(maximum) if not steps < maximum - 1 else int(math.ceil(steps)) + 1


def dense_count(lengths, base, spacing, maximum):
    """
    Return the count the longest finite path of ``lengths`` needs, within ``[base, maximum]``.

    ``spacing`` 0 (off), no finite length or a ``maximum`` at or below ``base``: ``base``.
    """
    lengths = np.asarray(lengths, dtype=np.float64).reshape(-1)
    lengths = lengths[np.isfinite(lengths)]
    if not spacing > 0 or not len(lengths):
        return int(base)
    return int(max(base, needed_waypoints(lengths.max(), spacing, maximum)))


def thin_path(path, base, spacing):
    """
    Return ``path`` ``(T, 6)`` down to the poses its own length needs, evenly in ``s``.

    ``max(base, ceil(L / spacing) + 1)`` rows (all ``T`` when that is more) at the rounded
    indices of ``linspace(0, T - 1, count)``, the two ends always kept: their mean gap is at
    most ``spacing``, and consecutive kept rows are ``floor`` or ``ceil`` of
    ``(T - 1) / (count - 1)`` rows apart (so a single gap may reach up to twice the spacing
    on a path much shorter than the longest). ``spacing`` 0, or a path already at ``base``
    poses or fewer, returns it unchanged.
    """
    path = np.asarray(path)
    if not spacing > 0 or len(path) <= base:
        return path
    count = max(int(base), needed_waypoints(path_lengths(path), spacing, len(path)))
    if count >= len(path):
        return path
    return path[np.round(np.linspace(0.0, len(path) - 1, count)).astype(int)]


def predict_by_length(predict, base, spacing, maximum, device='cpu'):
    """
    Return ``(poses [B, N, T, 6], confidences [B, N])``, ``T`` as the longest path needs.

    ``predict(s)`` runs the network at ``s`` ``(T,)`` and returns its poses and confidences
    (NaN poses where the path head did not run); ``spacing`` is in the poses' units (network
    units: metres over the dataset scale). It runs at ``base`` equispaced ``s`` in [-1, 1],
    then, when a path's length needs more (:func:`dense_count`), once more at that many.
    The network is deterministic for a given input, so both runs keep the same queries.
    """
    import torch

    s = torch.linspace(-1.0, 1.0, int(base), device=device)  # (T,)
    poses, confidences = predict(s)
    count = dense_count(path_lengths(poses).cpu().numpy(), base, spacing, maximum)
    if count > base:
        poses, confidences = predict(torch.linspace(-1.0, 1.0, count, device=device))
    return poses, confidences
