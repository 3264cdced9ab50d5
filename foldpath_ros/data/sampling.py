"""
Resampling a path at relative positions ``s`` in [-1, 1] by arc length.

``s = -1`` is the first pose, ``s = +1`` the last, and ``s`` maps linearly to the distance
travelled along the path's 3-D points. This differs from index-linear resampling (``s``
mapped to the row index), which follows the original point density: where the stored points
are denser (slow segments, turns sampled finely) index-linear resampling crowds its samples
and elsewhere it skips ahead. Arc-length resampling gives equally spaced samples along the
path whatever the stored density, so two recordings of the same stroke resample alike.
"""
import numpy as np


def arc_length(positions):
    """Return the cumulative arc length (K,) of points (K, 3), starting at 0."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)  # (K-1,)
    return np.concatenate([[0.0], np.cumsum(steps)])


def resample_path(path, s):
    """
    Return ``path`` (K, 6) resampled at ``s`` (T,) in [-1, 1] by arc length: (T, 6).

    Positions are interpolated linearly between the two stored points around each target
    distance; directions likewise and then renormalised to unit length (a zero interpolated
    direction, between exactly opposite ones, falls back to the nearer stored direction).
    A path of one point, or of zero length, returns that first pose at every ``s``.
    """
    path = np.asarray(path, dtype=np.float64)
    s = np.asarray(s, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 6 or len(path) == 0:
        raise ValueError(f'path must have shape (K, 6) with K >= 1, got {path.shape}')
    if s.ndim != 1:
        raise ValueError(f's must have shape (T,), got {s.shape}')
    if not np.all(np.isfinite(s)) or s.min(initial=0.0) < -1.0 or s.max(initial=0.0) > 1.0:
        raise ValueError('s must be finite and lie in [-1, 1]')
    cumulative = arc_length(path[:, :3])  # (K,)
    total = cumulative[-1]
    if len(path) == 1 or total <= 0.0:
        out = np.repeat(path[:1], len(s), axis=0)
        out[:, 3:] = unit_directions(out[:, 3:], path[:1, 3:])
        return out
    target = (s + 1.0) * 0.5 * total  # (T,)
    upper = np.clip(np.searchsorted(cumulative, target, side='right'), 1, len(path) - 1)
    lower = upper - 1
    span = cumulative[upper] - cumulative[lower]
    w = np.where(span > 0, (target - cumulative[lower]) / np.where(span > 0, span, 1.0), 0.0)
    w = np.clip(w, 0.0, 1.0)[:, None]  # (T, 1)
    out = (1.0 - w) * path[lower] + w * path[upper]  # (T, 6)
    nearer = np.where(w < 0.5, path[lower, 3:], path[upper, 3:]) if len(s) else path[:0, 3:]
    out[:, 3:] = unit_directions(out[:, 3:], nearer)
    return out


def unit_directions(vectors, fallback):
    """Return ``vectors`` (N, 3) normalised; rows of (near) zero norm take ``fallback``'s."""
    norm = np.linalg.norm(vectors, axis=1, keepdims=True)
    fb = np.asarray(fallback, dtype=np.float64)
    fb = fb / np.maximum(np.linalg.norm(fb, axis=1, keepdims=True), 1e-12)
    return np.where(norm > 1e-9, vectors / np.maximum(norm, 1e-12), fb)
