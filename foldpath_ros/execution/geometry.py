"""
Retiming step 1-2: the smoothing-spline fit of a path and its arc-length geometry.

:func:`fit_geometry` fits the position and direction splines and tabulates, on a dense grid
of the arc length ``s``, the quantities the speed caps need (curvature, ``|p'''|``, turn
rate of the spray direction); see :mod:`foldpath_ros.execution.retime` for the method.
"""
from dataclasses import dataclass
import math
import warnings

import numpy as np
from scipy.interpolate import BSpline, CubicHermiteSpline, splprep

# Noise below these (m, rad) is not smoothed (interpolation is exact and fast).
NOISE_FLOOR_POSITION = 1e-6
NOISE_FLOOR_DIRECTION = math.radians(0.1)
# FITPACK's knot search slows down sharply when nearly every pose needs a knot; on paths of
# more than CAPPED_KNOTS_ABOVE poses at most this fraction of the poses become knots (then
# the fit is the least-squares spline on them, checked like any other).
MAX_KNOT_FRACTION = 0.5
CAPPED_KNOTS_ABOVE = 1000
# Noisy input vertices lie off the true path themselves: the accepted deviation from them is
# max_deviation plus this many standard deviations of the estimated (smoothed) noise.
NOISE_DEVIATION_SIGMAS = 3.0
# Spline degree: cubic (its interpolant rings less after a curvature step than a quintic).
SPLINE_DEGREE = 3


# --------------------------------------------------------------------------------------------
# Geometry: smoothing spline, arc length, speed-cap ingredients


def polyline_distance(points, point_params, vertices, vertex_params, window):
    """
    Distance of each point to the polyline through ``vertices``, searched near its parameter.

    ``points`` (K, 3) with parameters ``point_params`` (K,), ``vertices`` (M, 3) with
    increasing ``vertex_params`` (M,); the segments within ``window`` of the matching one are
    searched, so the result is an upper bound of the true distance (conservative).
    """
    starts = vertices[:-1]  # (M-1, 3)
    edges = np.diff(vertices, axis=0)
    inverse = 1.0 / np.maximum(np.einsum('ij,ij->i', edges, edges), 1e-300)  # (M-1,)
    segment = np.searchsorted(vertex_params, point_params) - 1  # (K,)
    best = np.full(len(points), np.inf)
    for shift in range(-window, window + 1):
        index = np.clip(segment + shift, 0, len(starts) - 1)
        offset = points - starts[index]
        edge = edges[index]
        along = np.clip(np.einsum('ij,ij->i', offset, edge) * inverse[index], 0.0, 1.0)
        offset -= along[:, None] * edge
        np.minimum(best, np.einsum('ij,ij->i', offset, offset), out=best)
    return np.sqrt(best)


def _curve_distance(spline, points, params):
    """
    Distance of ``points`` (M, 3) to the curve ``spline``, each near its parameter (M,).

    Two Newton steps of the closest-point condition from ``params``; the result is the
    distance to an actual curve point, so never below the true distance.
    """
    u = params.copy()
    for _ in range(2):
        gap = spline(u) - points  # (M, 3)
        tangent = spline(u, 1)
        curvature = spline(u, 2)
        slope = np.einsum('ij,ij->i', tangent, tangent) + np.einsum('ij,ij->i', gap, curvature)
        step = np.einsum('ij,ij->i', gap, tangent) / np.where(slope > 1e-12, slope, np.inf)
        u = np.clip(u - step, 0.0, 1.0)
    gap = spline(u) - points
    return np.sqrt(np.einsum('ij,ij->i', gap, gap))


def row_norms(vectors):
    """Return the Euclidean norms of the rows of ``vectors`` (N, 3), ``(N,)``."""
    return np.sqrt(np.einsum('ij,ij->i', vectors, vectors))


def unit_rows(vectors):
    """Return ``vectors`` (N, 3) divided by their norms, and the norms (N,)."""
    norms = row_norms(vectors)
    return vectors / norms[:, None], norms


@dataclass
class Geometry:
    """The smoothed path: spline, dense arc-length grid and the speed-cap ingredients."""

    spline: BSpline          # u -> (6,) positions and scaled directions
    first: BSpline
    second: BSpline
    direction_scale: float   # directions are stored multiplied by this
    u: np.ndarray            # (G,) dense grid of the spline parameter
    s: np.ndarray            # (G,) arc length (m) at u
    s_of_u: object           # callable, arc length of a parameter
    u_of_s: CubicHermiteSpline
    curvature: np.ndarray    # (G,) 1/m
    third: np.ndarray        # (G,) |d3p/ds3| 1/m^2
    turn: np.ndarray         # (G,) |dn/ds| rad/m
    turn_rate: np.ndarray    # (G,) |d2n/ds2| rad/m^2
    spray_start: float       # arc length (m) where the input path (no overtravel) starts
    spray_end: float
    deviation: float         # max distance (m) of input vertices to the dense curve
    vertex_distances: np.ndarray  # (M,) distance (m) of each input vertex to the curve
    allowance: float         # accepted deviation (m): max_deviation + the noise's share
    # (G,) m/s, lowered by the retimer where a sampled plan broke a limit (None: no such cap)
    local_cap: np.ndarray = None

    @property
    def length(self):
        """Return the arc length of the smoothed path, in metres."""
        return float(self.s[-1])


# Median of the Rayleigh distribution of |e_i - (e_i-1 + e_i+1) / 2| over two dimensions, for
# independent noise of unit standard deviation per coordinate: sqrt(2 ln 2) * sqrt(1.5).
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0)) * math.sqrt(1.5)
# The same for third differences e_i+3 - 3 e_i+2 + 3 e_i+1 - e_i (variance 20 per coordinate).
_RAYLEIGH_MEDIAN_THIRD = math.sqrt(2.0 * math.log(2.0)) * math.sqrt(20.0)


def _noise_estimate(positions, directions):
    """
    Robust noise estimates (m, rad) of a path, per coordinate: ``(sigma_p, sigma_d)``.

    The median distance of each interior deposition point from the chord of its neighbours
    over the Rayleigh median: zero for a clean, mostly straight raster, about the noise for a
    noisy one, larger on curved paths (where the configured noise bound applies instead).
    Directions: the median norm of third differences (one per pose), likewise scaled.
    """
    if len(positions) < 3:
        return 0.0, 0.0
    before, middle, after = positions[:-2], positions[1:-1], positions[2:]
    chord, _ = unit_rows(after - before)  # (M-2, 3)
    offset = middle - before
    perpendicular = offset - np.einsum('ij,ij->i', offset, chord)[:, None] * chord
    sigma_p = float(np.median(row_norms(perpendicular))) / _RAYLEIGH_MEDIAN
    if len(directions) < 4:
        return sigma_p, 0.0
    # Directions (one per pose): third differences, blind to smooth turning of the gun.
    jolt = directions[3:] - 3.0 * directions[2:-1] + 3.0 * directions[1:-2] - directions[:-3]
    sigma_d = float(np.median(row_norms(jolt))) / _RAYLEIGH_MEDIAN_THIRD
    return sigma_p, sigma_d


def _smoothing_spline(values, u, degree, factor, weights=None):
    """Fit a FITPACK smoothing spline to ``values`` (M, D) at ``u`` (M,); None on failure."""
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        try:
            nest = None
            if factor > 0 and len(u) > CAPPED_KNOTS_ABOVE:
                nest = max(2 * degree + 3, int(MAX_KNOT_FRACTION * len(u)) + degree + 1)
            ((knots, coefficients, degree), _), _, ier, _ = splprep(
                list(values.T), w=weights, u=u, k=degree, s=factor, nest=nest, full_output=True,
                quiet=1)
        except (ValueError, TypeError):
            return None
    if ier >= 10:
        return None
    return BSpline(knots, np.asarray(coefficients).T, degree)  # coefficients (n, D)


class _PoseSpline:
    """Position and direction splines of one parameter, evaluated together as (N, 6)."""

    def __init__(self, positions, directions):
        self.positions = positions
        self.directions = directions

    def __call__(self, u):
        """Return ``(len(u), 6)``: positions (m) and (unnormalised) directions at ``u``."""
        return np.concatenate([self.positions(u), self.directions(u)], axis=1)

    def derivative(self, order):
        """Return the ``order``-th derivative with respect to ``u`` (zero past the degree)."""
        return _PoseSpline(_derivative(self.positions, order),
                           _derivative(self.directions, order))


def _derivative(spline, order):
    """Return a BSpline's derivative, or a zero BSpline past its degree."""
    if order <= spline.k:
        return spline.derivative(order)
    return BSpline(spline.t, np.zeros_like(spline.c), spline.k)


def _one_sided_rate(vectors, s):
    """Larger of the backward and forward difference norms of ``vectors`` (G, 3) along ``s``."""
    slopes = row_norms(np.diff(vectors, axis=0)) / np.diff(s)  # (G-1,)
    return np.maximum(np.append(slopes, slopes[-1]), np.insert(slopes, 0, slopes[0]))


def fit_geometry(poses, first_row, last_row, limits, smoothing, weights):
    """
    Fit the smoothing splines to ``poses`` (M, 6); return a ``Geometry`` or None.

    ``smoothing`` scales the noise-derived FITPACK factors (0: interpolate); ``weights``
    (M,) weigh the deposition points' residuals (larger: held closer).
    """
    positions = poses[:, :3]
    count = len(poses)
    chords = row_norms(np.diff(positions, axis=0))  # (M-1,)
    u_in = np.concatenate([[0.0], np.cumsum(chords)])
    u_in /= u_in[-1]
    estimate_p, estimate_d = _noise_estimate(positions, poses[:, 3:])
    # position_smoothing widens the deviation bound like noise: within max_deviation alone the
    # reweighting undoes it (measured, bench/bench_spray_band.py: no coverage gained).
    sigma_p = max(min(limits.position_noise, estimate_p), limits.position_smoothing)
    sigma_d = min(limits.direction_noise, estimate_d)
    sigma_p = sigma_p if sigma_p > NOISE_FLOOR_POSITION else 0.0
    sigma_d = sigma_d if sigma_d > NOISE_FLOOR_DIRECTION else 0.0
    degree = min(SPLINE_DEGREE, count - 1)
    position_spline = _smoothing_spline(positions, u_in, degree,
                                        smoothing * count * 3.0 * sigma_p ** 2, weights)
    direction_spline = _smoothing_spline(poses[:, 3:], u_in, degree,
                                         smoothing * count * 3.0 * sigma_d ** 2)
    if position_spline is None or direction_spline is None:
        return None
    spline = _PoseSpline(position_spline, direction_spline)
    direction_scale = 1.0
    first = spline.derivative(1)
    second = spline.derivative(2) if degree >= 2 else None

    # Dense grid: every knot interval of either spline (FITPACK crowds knots into sharp
    # turns) split into at least 4 pieces and pieces of at most 1 / (4 M), so that one-sided
    # differences see each polynomial piece.
    knots = np.unique(np.concatenate([position_spline.t, direction_spline.t]))
    knots = knots[(knots > 0.0) & (knots < 1.0)]
    knots = np.concatenate([[0.0], knots, [1.0]])
    widths = np.diff(knots)
    pieces = np.maximum(4, np.ceil(widths * 4 * count)).astype(np.int64)  # (I,)
    interval = np.repeat(np.arange(len(widths)), pieces)
    offset = np.arange(len(interval)) - np.repeat(np.cumsum(pieces) - pieces, pieces)
    u = np.append(knots[interval] + widths[interval] * offset / pieces[interval], 1.0)  # (G,)
    values = spline(u)  # (G, 6)
    d1 = first(u)  # (G, 6)
    d2 = second(u) if second is not None else np.zeros_like(d1)  # (G, 6)
    if not (np.all(np.isfinite(values)) and np.all(np.isfinite(d1)) and np.all(np.isfinite(d2))):
        return None
    tangent, speed_u = unit_rows(d1[:, :3])  # (G, 3), (G,) |dp/du|
    if speed_u.min() <= 1e-3 * speed_u.mean():
        return None  # a cusp: the parameterisation stalls
    # Arc length by the trapezoid rule with the Euler-Maclaurin end correction (4th order).
    speed_du = np.einsum('ij,ij->i', tangent, d2[:, :3])  # (G,) d|dp/du|/du
    h = np.diff(u)
    pieces = 0.5 * h * (speed_u[1:] + speed_u[:-1]) + h * h / 12.0 * (speed_du[:-1] - speed_du[1:])
    s = np.concatenate([[0.0], np.cumsum(pieces)])  # (G,)
    if not np.all(np.diff(s) > 0):
        return None
    # d2p/ds2: the normal part of d2p/du2 over |dp/du|^2; d3p/ds3 by differentiating along s.
    tangential = np.einsum('ij,ij->i', d2[:, :3], tangent)[:, None] * tangent
    normal_accel = (d2[:, :3] - tangential) / speed_u[:, None] ** 2  # (G, 3)
    curvature = row_norms(normal_accel)
    third = _one_sided_rate(normal_accel, s)
    direction, direction_norm = unit_rows(values[:, 3:] / direction_scale)  # (G, 3)
    if direction_norm.min() < 0.2:
        return None  # the direction spline collapses: no meaningful direction there
    d_dir = d1[:, 3:] / direction_scale
    dn_du = (d_dir - np.einsum('ij,ij->i', direction, d_dir)[:, None] * direction)
    dn_ds = dn_du / (direction_norm * speed_u)[:, None]  # (G, 3) rad/m
    turn = row_norms(dn_ds)
    turn_rate = _one_sided_rate(dn_ds, s)

    u_of_s = CubicHermiteSpline(s, u, 1.0 / speed_u)
    s_of_u = CubicHermiteSpline(u, s, speed_u)
    # Input vertices to the dense curve (the corner-cutting direction of the deviation).
    vertex_distances = _curve_distance(position_spline, positions, u_in)  # (M,)
    return Geometry(
        spline=spline, first=first, second=second, direction_scale=direction_scale, u=u, s=s,
        s_of_u=s_of_u, u_of_s=u_of_s, curvature=curvature, third=third, turn=turn,
        turn_rate=turn_rate, spray_start=float(s_of_u(u_in[first_row])),
        spray_end=float(s_of_u(u_in[last_row])), deviation=float(vertex_distances.max()),
        vertex_distances=vertex_distances,
        allowance=limits.max_deviation + NOISE_DEVIATION_SIGMAS * smoothing * sigma_p)
