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
   path is short; at most :data:`MAX_GRID` samples): linearly between the poses, or, for a
   *coarsely sampled curve* (below), with a modified Akima spline (``scipy``'s ``makima``:
   no overshoot, straight where three poses are collinear);
2. extend both ends by point reflection (``2 p_0 - p_k``), which keeps the end points and the
   end tangents, so the filter neither shortens the path nor bends its ends;
3. filter positions and directions (``scipy.ndimage.gaussian_filter1d``, truncated at 4
   sigma), renormalise the directions;
4. resample back to the ``T`` input poses' arc-length fractions along the filtered curve
   (a uniformly sampled network path stays uniform; a sparse expert path keeps its vertices
   at its corners); a coarsely sampled curve comes back uniformly in arc length at a spacing
   of ``sigma`` instead, so with more poses than it came with.

A *coarsely sampled curve* is a path of evenly spaced poses (the 10th percentile of its steps
at least :data:`EVEN_STEPS` times the 90th) whose mean step exceeds :data:`COARSE_STEPS` x
``sigma``: a network's poses along a long stroke (384 poses along a container's 17-45 m
strokes are 3-12 cm apart). Linear interpolation puts a kink at each of its poses that a
Gaussian narrower than the step only rounds into a tight bend, and the retimer slows down for
every one of them (and refuses some at its 5 mm deviation bound). Issue
12, tenth session: on the card's ten coverage containers the shipped model's paths painted
90.0 % of the expert's area with linear interpolation, three paths refused by the retimer,
and 95.9 % with the spline, none refused (``foldpath score ... --categories containers
--max-samples 10 --coverage-samples 10`` on the set's predictions). Sparse polylines with uneven
steps (an expert raster's corners) keep linear interpolation, where it is the right curve.

The filter's effect on a clean path is second order in ``sigma``: a semicircular U-turn of
radius ``r`` is cut by about ``sigma**2 / (2 r)`` (1 mm for ``sigma`` = 1 cm, ``r`` = 5 cm);
straight segments are unchanged.
"""

import math

from foldpath_ros.checks import check, Rule
from foldpath_ros.data.sampling import arc_length, resample_path, unit_directions
import numpy as np
from scipy.interpolate import Akima1DInterpolator
from scipy.ndimage import gaussian_filter1d

# The planner's default sigma (m): expert cuboid paths filtered so keep 99 % of their paint
# coverage (94 % at 2 cm). The planner and the coverage scoring both start from it.
# Re-measured with the retimer's 2.5 mm position smoothing (issue 12, twelfth session; the
# shipped set's predictions on 20 training parts per category, coverage on 10, `foldpath
# score --path-smoothing S --position-smoothing 0.0025`) at S = 0 / 0.75 / 1.5 cm: cuboids
# 87.8 / 87.8 / 90.1 %, windows 95.9 / 95.8 / 95.9, shelves 73.0 / 75.1 / 74.3, containers
# 75.1 / 85.8 / 87.3: the two smoothings add up, and 1.5 cm stays.
DEFAULT_SIGMA = 0.015
# Grid spacing of the filter, as a fraction of sigma.
GRID_FRACTION = 0.25
# At most this many grid samples per path (longer paths get a coarser grid).
MAX_GRID = 20_000
# Gaussian support, in standard deviations.
TRUNCATE = 4.0
# A path whose mean step exceeds this times sigma, with even steps, is a coarsely sampled curve.
COARSE_STEPS = 2.0
# Even steps: the 10th percentile step at least this share of the 90th.
EVEN_STEPS = 1.0 / 3.0
#: What a filter width accepts (its check: ``checks.check(name, sigma, SIGMA)``).
SIGMA = Rule('Gaussian low-pass standard deviation along the arc length (m)', 'double', 0.0)


def smooth_path(path, sigma):
    """
    Return ``path`` ``(T, 6)`` low-pass filtered along its arc length.

    Still ``(T, 6)``, except for a coarsely sampled curve (:func:`coarsely_sampled`), which
    comes back with poses ``sigma`` apart, ``(max(T, L / sigma + 1), 6)`` for a length ``L``.

    ``sigma`` (m) is the Gaussian's standard deviation; 0 returns the path unchanged (as
    float64). Positions are metres, directions unit vectors (renormalised after filtering).
    Raises ValueError for a path that is not ``(T, 6)`` with T >= 2 finite rows.
    """
    sigma = check('path smoothing', sigma, SIGMA)
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 6 or len(path) < 2:
        raise ValueError(f'a path must be (T, 6) with T >= 2, got shape {path.shape}')
    if not np.all(np.isfinite(path)):
        raise ValueError('a path must be finite')
    arc = arc_length(path[:, :3])  # (T,)
    length = float(arc[-1])
    if sigma == 0.0 or length <= 0.0:
        return path.copy()
    spacing = max(GRID_FRACTION * sigma, length / (MAX_GRID - 1))
    count = max(int(math.ceil(length / spacing)) + 1, 2)
    coarse = coarsely_sampled(arc, sigma)
    if coarse:
        values = _spline_resample(path, arc, count)  # (G, 6) uniform in arc length
    else:
        values = resample_path(path, np.linspace(-1.0, 1.0, count))  # (G, 6) likewise
    width = sigma / (length / (count - 1))  # sigma in grid samples
    pad = min(int(math.ceil(TRUNCATE * width)) + 1, count - 1)
    # Point reflection about each end: keeps the end poses and the end tangents.
    head = 2.0 * values[0] - values[pad:0:-1]  # (pad, 6)
    tail = 2.0 * values[-1] - values[-2:-pad - 2:-1]  # (pad, 6)
    extended = np.concatenate([head, values, tail])  # (G + 2 pad, 6)
    filtered = gaussian_filter1d(extended, width, axis=0, mode='nearest',
                                 truncate=TRUNCATE)[pad:pad + count]  # (G, 6)
    # Unit directions; where opposite ones averaged away, the unfiltered grid direction.
    filtered[:, 3:] = unit_directions(filtered[:, 3:], values[:, 3:])
    if coarse:  # evenly at sigma or finer: (max(T, L / sigma + 1), 6)
        return resample_path(filtered, np.linspace(
            -1.0, 1.0, max(len(path), int(math.ceil(length / sigma)) + 1)))
    # Back to T poses, at the input poses' arc-length fractions along the filtered curve (a
    # sparse path keeps its vertices where they were: its corners stay corners).
    return resample_path(filtered, 2.0 * arc / length - 1.0)  # (T, 6)


def coarsely_sampled(arc, sigma):
    """
    Whether poses at cumulative arc lengths ``arc`` (T,) m are a coarsely sampled curve.

    True when their steps are even (10th percentile >= :data:`EVEN_STEPS` x the 90th) and
    their mean exceeds :data:`COARSE_STEPS` x ``sigma`` (m); needs at least 4 poses.
    """
    steps = np.diff(np.asarray(arc, dtype=np.float64))
    if len(steps) < 3 or sigma <= 0.0 or arc[-1] <= COARSE_STEPS * sigma * len(steps):
        return False
    low, high = np.percentile(steps, [10.0, 90.0])
    return bool(low >= EVEN_STEPS * high)


def _spline_resample(path, arc, count):
    """Return ``path`` (T, 6) at ``count`` poses uniform in arc length, through a makima spline."""
    distinct = np.concatenate([[True], np.diff(arc) > 0.0])  # repeated poses once
    spline = Akima1DInterpolator(arc[distinct], path[distinct], axis=0, method='makima')
    grid = np.linspace(0.0, arc[-1], count)  # (G,)
    values = spline(grid)  # (G, 6)
    nearest = path[np.minimum(np.searchsorted(arc, grid), len(path) - 1), 3:]
    values[:, 3:] = unit_directions(values[:, 3:], nearest)
    return values


__all__ = ['coarsely_sampled', 'smooth_path', 'SIGMA']
