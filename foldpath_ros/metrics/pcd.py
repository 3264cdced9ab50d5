"""
PaintNet's pose-wise chamfer distance (PCD) between predicted and ground-truth poses.

PCD (Tiboni et al., PaintNet 2023; MaskPlanner 2025) compares the *sets* of 6-D poses of a
sample, ignoring path identity and order:

    PCD = 10^4 * ( mean_{x in X} min_{y in Y} d(x, y)^2 + mean_{y in Y} min_{x in X} d(x, y)^2 )

with ``d`` the Euclidean distance between 6-D vectors ``(p, w * v)``: the position ``p`` in
normalised units and the unit spray direction ``v`` scaled by ``w = 0.25`` (the orientation
weight PaintNet uses). The two means are summed, as pytorch3d's ``chamfer_distance`` (which
PaintNet calls) does with its default mean point reduction; 10^4 is PaintNet's reporting
scale. Nearest neighbours come from a k-d tree, exact (no approximation).
"""
import numpy as np
from scipy.spatial import cKDTree

ORIENTATION_WEIGHT = 0.25
"""Scale applied to spray directions before 6-D distances (PaintNet)."""
PCD_SCALE = 1e4
"""Reporting factor (PaintNet)."""


def _stack_poses(paths, name):
    if isinstance(paths, np.ndarray) and paths.ndim == 2:
        paths = [paths]
    arrays = [np.asarray(p, dtype=np.float64) for p in paths]
    arrays = [a.reshape(-1, a.shape[-1]) if a.ndim == 3 else a for a in arrays]
    if not arrays or any(a.ndim != 2 or a.shape[1] != 6 for a in arrays):
        raise ValueError(f'{name}: expected one or more (n, 6) pose arrays')
    poses = np.concatenate(arrays, axis=0)  # (sum n, 6)
    if len(poses) == 0:
        raise ValueError(f'{name}: no poses')
    if not np.all(np.isfinite(poses)):
        raise ValueError(f'{name}: contains non-finite values')
    return poses


def weighted_poses(poses, orientation_weight=ORIENTATION_WEIGHT):
    """
    Return poses with their direction part scaled, the space PCD measures distances in.

    Parameters
    ----------
    poses
        (n, 6) poses: normalised positions, spray directions.
    orientation_weight
        scale for the direction components.

    Returns
    -------
    (n, 6) float64 array.

    """
    out = np.array(poses, dtype=np.float64)
    out[:, 3:] *= orientation_weight
    return out


def pose_chamfer(pred_paths, gt_paths, orientation_weight=ORIENTATION_WEIGHT):
    """
    Return PaintNet's PCD between two pose sets (already x 10^4).

    Parameters
    ----------
    pred_paths
        (n, 6) array, (N, T, 6) array or list of (n_i, 6) arrays of predicted poses
        (normalised positions, spray directions); all poses form one set.
    gt_paths
        the ground-truth poses, same forms and units.
    orientation_weight
        direction scale (default 0.25).

    Returns
    -------
    float, 10^4 x the symmetric chamfer of squared 6-D distances.

    """
    pred = weighted_poses(_stack_poses(pred_paths, 'predicted poses'), orientation_weight)
    gt = weighted_poses(_stack_poses(gt_paths, 'GT poses'), orientation_weight)
    pred_to_gt, _ = cKDTree(gt).query(pred, k=1)
    gt_to_pred, _ = cKDTree(pred).query(gt, k=1)
    return PCD_SCALE * float(np.mean(pred_to_gt ** 2) + np.mean(gt_to_pred ** 2))
