"""
Low-pass filtering of network paths along their arc length, before ordering and retiming.

A network path is a list of poses ``(T, 6)`` (deposition points in metres and unit spray
directions) whose positions carry millimetre-scale zigzag between consecutive poses: 10-20
degree turns every 3 mm on the shipped model's paths. The retimer follows the poses it is given
within its deviation bound, so that zigzag becomes curvature, the curvature caps the speed far
below the spray speed, and the trajectory is slow, long and never sprays at constant speed (and
it is expensive to plan: one ruckig zone per speed change). A spray fan is ~15 cm wide;
structure below a centimetre is noise to it.

:func:`smooth_path` applies a Gaussian filter of standard deviation ``sigma`` metres along the
arc length:

1. resample the poses uniformly in arc length, at a spacing of ``sigma / 4`` (finer when the
   path is short; at most :data:`MAX_GRID` samples);
2. extend both ends by point reflection (``2 p_0 - p_k``), which keeps the end points and the
   end tangents, so the filter neither shortens the path nor bends its ends;
3. filter positions and directions (``scipy.ndimage.gaussian_filter1d``, truncated at 4
   sigma), renormalise the directions;
4. resample back to the ``T`` input poses' arc-length fractions along the filtered curve
   (a uniformly sampled network path stays uniform; a sparse expert path keeps its vertices
   at its corners).

The filter's effect on a clean path is second order in ``sigma``: a semicircular U-turn of
radius ``r`` is cut by about ``sigma**2 / (2 r)`` (1 mm for ``sigma`` = 1 cm, ``r`` = 5 cm);
straight segments are unchanged.
"""

import math

import numpy as np
from scipy.ndimage import gaussian_filter1d

# Grid spacing of the filter, as a fraction of sigma.
GRID_FRACTION = 0.25
# At most this many grid samples per path (longer paths get a coarser grid).
MAX_GRID = 20_000
# Gaussian support, in standard deviations.
TRUNCATE = 4.0
# Directions whose filtered norm falls below this (opposite directions averaged away) keep
# their unfiltered value.
MIN_DIRECTION_NORM = 1e-3


def _arc_length(positions):
    """Return the cumulative arc length ``(T,)`` of a polyline ``(T, 3)``."""
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)  # (T-1,)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _resample(values, arc, grid):
    """Linearly interpolate ``values`` ``(T, D)`` given at ``arc`` ``(T,)`` onto ``grid``."""
    return np.stack([np.interp(grid, arc, values[:, k]) for k in range(values.shape[1])],
                    axis=1)  # (G, D)


def check_sigma(sigma):
    """Return ``sigma`` as a float after checking it is a finite number >= 0 (metres)."""
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.integer, np.floating)):
        raise ValueError(f'path smoothing must be a number of metres, got {sigma!r}')
    sigma = float(sigma)
    if not math.isfinite(sigma) or sigma < 0:
        raise ValueError(f'path smoothing must be finite and >= 0 m, got {sigma!r}')
    return sigma


def smooth_path(path, sigma):
    """
    Return ``path`` ``(T, 6)`` low-pass filtered along its arc length, still ``(T, 6)``.

    ``sigma`` (m) is the Gaussian's standard deviation; 0 returns the path unchanged (as
    float64). Positions are metres, directions unit vectors (renormalised after filtering).
    Raises ValueError for a path that is not ``(T, 6)`` with T >= 2 finite rows.
    """
    sigma = check_sigma(sigma)
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 6 or len(path) < 2:
        raise ValueError(f'a path must be (T, 6) with T >= 2, got shape {path.shape}')
    if not np.all(np.isfinite(path)):
        raise ValueError('a path must be finite')
    arc = _arc_length(path[:, :3])
    length = float(arc[-1])
    if sigma == 0.0 or length <= 0.0:
        return path.copy()
    original = path
    # Drop repeated poses (zero-length steps) so the arc length is strictly increasing.
    keep = np.concatenate([[True], np.diff(arc) > 1e-12])
    path, arc = path[keep], arc[keep]
    spacing = max(GRID_FRACTION * sigma, length / (MAX_GRID - 1))
    count = max(int(math.ceil(length / spacing)) + 1, 2)
    grid = np.linspace(0.0, length, count)  # (G,)
    values = _resample(path, arc, grid)  # (G, 6)
    step = length / (count - 1)
    width = sigma / step  # sigma in grid samples
    pad = min(int(math.ceil(TRUNCATE * width)) + 1, count - 1)
    # Point reflection about each end: keeps the end poses and the end tangents.
    head = 2.0 * values[0] - values[pad:0:-1]  # (pad, 6)
    tail = 2.0 * values[-1] - values[-2:-pad - 2:-1]  # (pad, 6)
    extended = np.concatenate([head, values, tail])  # (G + 2 pad, 6)
    filtered = gaussian_filter1d(extended, width, axis=0, mode='nearest',
                                 truncate=TRUNCATE)[pad:pad + count]  # (G, 6)
    # Unit directions; where they averaged away, the nearest input pose's direction.
    nearest = np.clip(np.searchsorted(arc, grid), 0, len(arc) - 1)  # (G,)
    filtered[:, 3:] = _unit_or(filtered[:, 3:], path[nearest, 3:])
    # Back to T poses, at the input poses' arc-length fractions along the filtered curve (a
    # sparse path keeps its vertices where they were: its corners stay corners).
    smooth_arc = _arc_length(filtered[:, :3])
    samples = _arc_length(original[:, :3]) / length * smooth_arc[-1]  # (T,)
    out = _resample(filtered, smooth_arc, samples)  # (T, 6)
    nearest = np.clip(np.searchsorted(smooth_arc, samples), 0, count - 1)  # (T,)
    out[:, 3:] = _unit_or(out[:, 3:], filtered[nearest, 3:])
    return out


def _unit_or(vectors, fallback):
    """Return ``vectors`` (N, 3) normalised; rows of norm < MIN_DIRECTION_NORM: ``fallback``."""
    norms = np.linalg.norm(vectors, axis=1, keepdims=True)  # (N, 1)
    collapsed = norms[:, 0] < MIN_DIRECTION_NORM
    out = vectors / np.maximum(norms, MIN_DIRECTION_NORM)
    if collapsed.any():
        out[collapsed] = fallback[collapsed] / np.linalg.norm(fallback[collapsed], axis=1,
                                                              keepdims=True)
    return out


__all__ = ['smooth_path', 'check_sigma']
