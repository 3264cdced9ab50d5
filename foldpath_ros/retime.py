"""
Retiming of one spray path into a jerk-limited trajectory at constant spray speed.

A network path is a list of poses ``(T, 6)``: deposition points (m) and unit spray directions.
:func:`retime_path` turns it into a trajectory sampled at the controller period:

1. **Smooth.** FITPACK smoothing splines (``scipy.interpolate.splprep``, cubic) over the
   positions and, separately, the directions, parameterised by the chord length of the input.
   The smoothing factor follows from the noise level, no per-path search: the smaller of the
   configured bound (``RetimeLimits.position_noise``/``direction_noise``) and a robust
   estimate from the data (median distance of each deposition point from its neighbours'
   chord; median third difference of the directions), so a
   clean path is interpolated and a noisy one smoothed -- an interpolating spline would turn
   pose noise into curvature noise that pins the speed low. If the smoothed curve strays more
   than ``max_deviation`` from the input polyline, the deposition points it strays from are
   reweighted and the fit repeated; the last attempt interpolates. A degenerate fit (a cusp,
   a direction collapsing to zero) is refitted likewise.
2. **Arc length and speed caps.** On a dense grid the curve is parameterised by arc length
   ``s``; with ``p(s)`` the curve, ``kappa = |p''|`` its curvature and ``n(s)`` the unit spray
   direction, a traversal with speed ``v = ds/dt`` and tangential acceleration
   ``a_t = d2s/dt2`` and jerk ``j_t`` has::

       acceleration = p' a_t + p'' v^2                      |.| = sqrt(a_t^2 + kappa^2 v^4)
       jerk         = p' j_t + 3 p'' v a_t + p''' v^3       |.| <= |j_t| + 3 kappa v |a_t|
                                                                   + |p'''| v^3
       angular velocity      |n' v|                         (n' in rad/m)
       angular acceleration  |n'' v^2 + n' a_t| <= |n''| v^2 + |n'| |a_t|

   where ``|p'''| = sqrt(kappa'^2 + kappa^4 + kappa^2 tau^2)`` (``tau`` the torsion): the
   ``v^3 kappa'`` and ``v^3 kappa^2`` jerk terms of a curve driven at constant speed. The
   pointwise speed cap is the smallest of ``spray_speed``, ``sqrt(0.8 a_max / kappa)``,
   ``(0.7 j_max / |p'''|)^(1/3)``, ``0.95 w_max / |n'|`` and ``sqrt(0.5 alpha_max / |n''|)``
   (``|p'''|`` and ``|n''|`` by one-sided differences on a grid that resolves every knot).
   The cap is quantised down to a ladder (``spray_speed``, ``0.985 spray_speed`` -- still
   within the spraying band --, then steps of 10 %) and split into zones of constant cap.
   Short zones faster than both neighbours are lowered into a neighbour (conservative).
3. **Plan ``s(t)`` with 1-DoF ruckig, zone by zone.** Each zone has *guaranteed* tangential
   limits, those the remaining budget leaves at the zone's cap ``c`` and worst geometry:
   ``a_z = min(sqrt(a_max^2 - (kappa c^2)^2), (alpha_max - |n''| c^2) / |n'|,
   R / (6 kappa c))`` with ``R = j_max - |p'''| c^3``, and ``j_z = R - 3 kappa c a_z``; with
   them the Cartesian bounds above hold everywhere in the zone. They are pessimistic (the
   worst geometry of a long zone rarely meets its top speed), so planning starts from the
   full limits and refines: the plan is checked pointwise with the local geometry and the
   planned ``v, a_t, j_t``; zones that break a bound get their limits cut by the excess
   and the plan is redone (at most ``REFINE_ROUNDS``, falling back to the guaranteed
   limits). Zone boundaries are passed with zero tangential
   acceleration at velocities ``w_i <= min(caps of both zones)`` that a backward and a forward
   pass make reachable: the shortest jerk-limited change ``w0 -> w1`` with zero end
   accelerations covers ``(w0 + w1) / 2 * T`` with ``T = dw/a + a/j`` (``dw >= a^2/j``) or
   ``T = 2 sqrt(dw/j)``, solved in closed form for the largest admissible ``w``. Then one
   ruckig state-to-state call per zone (``min_velocity = 0``, so it never backs up) from
   ``(s_i, w_i, 0)`` to ``(s_i+1, w_i+1, 0)`` with ``max_velocity = c``: the time-optimal
   profile cruises at exactly ``c`` -- exactly ``spray_speed`` on straight passes -- and
   ramps only where the caps or the start/stop at rest require it. Ruckig's
   ``intermediate_positions`` (waypoints) are never used: the community build sends them to
   a remote service.
4. **Map back and verify.** ``s(t)`` is sampled at ``control_period``; ``u(s)`` comes from a
   cubic Hermite inverse of the arc-length table (exact slopes ``1/|dp/du|``); positions from
   the spline, directions by renormalising the direction spline. The sampled result is
   verified by finite differences (speed, acceleration, jerk, angular velocity and
   acceleration) and by its deviation from the input polyline. If a limit is exceeded (to a
   relative ``1e-4``) the offending planning limit is scaled down and the path replanned, at
   most ``MAX_REPLANS`` times; a trajectory that cannot be made to comply raises
   :class:`RetimeError` -- a violating trajectory is never returned.

The gun sprays (``Trajectory.spraying``) where the speed is within ``SPRAY_SPEED_BAND``
(+-2 %) of ``spray_speed`` and the sample lies on the input path, not on its ``overtravel``
extensions (straight extensions along the end tangents, so that ramps happen off the part).
"""

from dataclasses import dataclass, field
import math
import warnings

import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError
from ruckig import Trajectory as RuckigTrajectory
from scipy.interpolate import BSpline, CubicHermiteSpline, splprep

# The verified quantities, in the order of the planning limits.
LIMIT_NAMES = ('speed', 'acceleration', 'jerk', 'angular velocity', 'angular acceleration')
# The gun fires where the speed is within this fraction of spray_speed.
SPRAY_SPEED_BAND = 0.02
# Bounded re-planning after a failed verification (scale the offending limit down each time).
MAX_REPLANS = 5
# Relative tolerance of the verification (the arc-length map is accurate to ~1e-5).
VERIFY_TOLERANCE = 1e-4
# Budget fractions of the pointwise speed caps (the rest is left to tangential ramps).
LATERAL_ACCELERATION_FRACTION = 0.8
GEOMETRIC_JERK_FRACTION = 0.7
ANGULAR_VELOCITY_FRACTION = 0.95
ANGULAR_ACCELERATION_FRACTION = 0.5
# Cap ladder: spray_speed, then this (still spraying), then steps of SPEED_STEP.
SPEED_LADDER_TOP = 0.985
SPEED_STEP = 0.9
# No zone is capped below this fraction of spray_speed (0.1 % of it).
MIN_SPEED_FRACTION = 1e-3
# Pointwise refinement of the zones' tangential limits: rounds, and the share of each limit
# the pointwise check allows (the rest absorbs sampling between check points).
REFINE_ROUNDS = 4
REFINE_MARGIN = 0.97
# Time step (s) of the pointwise check samples.
CHECK_STEP = 0.01
# Positions closer than this (m) to the previous kept pose are merged into it.
DUPLICATE_DISTANCE = 1e-6
# Paths shorter than this (m) are refused.
MIN_PATH_LENGTH = 1e-4
# Input directions must have a norm within this of 1.
UNIT_TOLERANCE = 1e-3
# Consecutive input directions turning more than this (rad) are refused as a flip.
MAX_DIRECTION_STEP = math.radians(135.0)
# Refuse trajectories with more samples than this (a path that would take hours).
MAX_SAMPLES = 250_000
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
# Reweighting never raises a deposition point's weight above this.
MAX_WEIGHT = 10.0
# Spline fits tried: the noise-derived smoothing, reweighted where the fit strays too far
# from the input, and finally interpolation.
FIT_ATTEMPTS = 4
# Spline degree: cubic (its interpolant rings less after a curvature step than a quintic).
SPLINE_DEGREE = 3


class RetimeError(ValueError):
    """A path that cannot be retimed within the limits (or whose fit degenerated)."""


def _check_number(name, value, minimum=0.0, strict=True):
    """Return ``value`` as a float after checking it is finite and above ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f'RetimeLimits.{name} must be a number, got {value!r}')
    value = float(value)
    if not math.isfinite(value) or (value <= minimum if strict else value < minimum):
        relation = '>' if strict else '>='
        raise ValueError(f'RetimeLimits.{name} must be finite and {relation} {minimum:g}, '
                         f'got {value!r}')
    return value


@dataclass(frozen=True)
class RetimeLimits:
    """
    Limits and settings for :func:`retime_path` (SI units), validated on construction.

    The defaults suit an industrial spray gun on a 6-axis arm: 0.3 m/s spray speed (typical
    for air spray guns, 0.2-0.5 m/s), 2 m/s^2 and 20 m/s^3 at the TCP (well inside what the
    arm delivers, gentle enough for a uniform film), 3 rad/s and 30 rad/s^2 for the spray
    direction, and a 4 ms controller period (ABB EGM, KUKA RSI).
    """

    # TCP speed (m/s) while spraying; also the overall speed limit.
    spray_speed: float = 0.3
    # Cartesian acceleration limit (m/s^2) of the deposition point.
    max_acceleration: float = 2.0
    # Cartesian jerk limit (m/s^3).
    max_jerk: float = 20.0
    # Angular velocity limit (rad/s) of the spray direction.
    max_angular_velocity: float = 3.0
    # Angular acceleration limit (rad/s^2) of the spray direction.
    max_angular_acceleration: float = 30.0
    # Sample period (s) of the output, the robot controller's period.
    control_period: float = 0.004
    # Straight extension (m) along each end tangent, not sprayed, for ramps off the part.
    overtravel: float = 0.0
    # Largest noise (m, standard deviation per coordinate) of the input deposition points
    # that is smoothed away; the level smoothed is the smaller of this and the level
    # estimated from the path itself. 0: interpolate the poses.
    position_noise: float = 0.5e-3
    # The same for the spray directions (rad, standard deviation per component).
    direction_noise: float = math.radians(1.0)
    # Largest accepted distance (m) between the trajectory and the input polyline, beyond the
    # 3 standard deviations of pose noise the smoothing removes (noisy vertices lie off the
    # true path themselves).
    max_deviation: float = 5e-3

    def __post_init__(self):
        """Validate every field; raise ValueError naming the field."""
        for name in ('spray_speed', 'max_acceleration', 'max_jerk', 'max_angular_velocity',
                     'max_angular_acceleration', 'control_period', 'max_deviation'):
            object.__setattr__(self, name, _check_number(name, getattr(self, name)))
        for name in ('overtravel', 'position_noise', 'direction_noise'):
            object.__setattr__(self, name, _check_number(name, getattr(self, name),
                                                         strict=False))
        if self.control_period > 1.0:
            raise ValueError(f'RetimeLimits.control_period must be <= 1 s, '
                             f'got {self.control_period!r}')


@dataclass
class Trajectory:
    """
    A retimed spray path sampled every ``control_period`` seconds (``K`` samples).

    ``t`` (K,) s from 0 in steps of the control period; the last sample is the first at or
    after ``duration`` (the robot holds the final pose). ``positions`` (K, 3) m deposition
    points, ``directions`` (K, 3) unit spray directions, ``velocities`` and ``accelerations``
    (K, 3) m/s and m/s^2, ``angular_velocities`` (K, 3) rad/s of the spray direction,
    ``arc_length`` (K,) m along the smoothed path (overtravel included), ``spraying`` (K,)
    bool. The ``max_*`` fields are the verified maxima of the sampled result (finite
    differences at the control period, and the analytic values at the samples), each within
    its limit; ``max_deviation`` (m) is the largest distance between the trajectory and the
    input polyline (both ways, overtravel extensions included).
    """

    t: np.ndarray
    positions: np.ndarray
    directions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    angular_velocities: np.ndarray
    arc_length: np.ndarray
    spraying: np.ndarray
    duration: float
    path_length: float
    max_speed: float
    max_acceleration: float
    max_jerk: float
    max_angular_velocity: float
    max_angular_acceleration: float
    max_deviation: float
    limits: RetimeLimits
    replans: int = 0
    _evaluate: object = field(default=None, repr=False, compare=False)

    @property
    def speeds(self):
        """Return the TCP speed (m/s) at each sample, ``(K,)``."""
        return np.linalg.norm(self.velocities, axis=1)

    @property
    def poses(self):
        """Return the sampled poses ``(K, 6)``: positions (m) and unit directions."""
        return np.concatenate([self.positions, self.directions], axis=1)  # (K, 6)

    def at(self, t):
        """
        Evaluate the trajectory at time(s) ``t`` (s); return poses ``(6,)`` or ``(len(t), 6)``.

        Exact evaluation of the planned ``s(t)`` and the smoothed path (not interpolation
        between samples); times are clamped to ``[0, duration]``.
        """
        times = np.asarray(t, dtype=np.float64)
        if not np.all(np.isfinite(times)):
            raise ValueError('Trajectory.at: times must be finite')
        return self._evaluate(times)


# --------------------------------------------------------------------------------------------
# Input validation


def _validated_poses(path):
    """Return the path as a float64 ``(M, 6)`` array without consecutive duplicates."""
    try:
        poses = np.array(path, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f'path must be a (T, 6) array of numbers: {error}') from None
    if poses.ndim != 2 or poses.shape[1] != 6:
        raise ValueError(f'path must have shape (T, 6), got {poses.shape}')
    if len(poses) < 2:
        raise ValueError(f'path needs at least 2 poses, got {len(poses)}')
    bad = ~np.all(np.isfinite(poses), axis=1)
    if bad.any():
        raise ValueError(f'path row {int(np.flatnonzero(bad)[0])} is not finite: '
                         f'{poses[bad][0].tolist()}')
    norms = np.linalg.norm(poses[:, 3:], axis=1)  # (T,)
    bad = np.abs(norms - 1.0) > UNIT_TOLERANCE
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        kind = 'zero' if norms[row] < 1e-9 else 'not a unit vector'
        raise ValueError(f'path row {row}: spray direction {poses[row, 3:].tolist()} is {kind} '
                         f'(norm {norms[row]:.6g})')
    poses[:, 3:] /= norms[:, None]
    steps = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)  # (T-1,)
    keep = np.concatenate([[0], np.flatnonzero(steps > DUPLICATE_DISTANCE) + 1])
    if len(keep) < len(poses):
        # Merge runs of near-duplicates into the first pose of each run (rare: walk them).
        kept = [0]
        for row in range(1, len(poses)):
            if np.linalg.norm(poses[row, :3] - poses[kept[-1], :3]) > DUPLICATE_DISTANCE:
                kept.append(row)
        keep = np.asarray(kept)
    poses = poses[keep]
    if len(poses) < 2:
        raise ValueError('path has fewer than 2 distinct deposition points')
    length = float(np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1).sum())
    if length < MIN_PATH_LENGTH:
        raise ValueError(f'path length {length:.3g} m is below {MIN_PATH_LENGTH:g} m')
    cosines = np.einsum('ij,ij->i', poses[1:, 3:], poses[:-1, 3:])  # (M-1,)
    flips = cosines < math.cos(MAX_DIRECTION_STEP)
    if flips.any():
        row = int(np.flatnonzero(flips)[0]) + 1
        angle = math.degrees(math.acos(max(-1.0, float(cosines[row - 1]))))
        raise ValueError(f'path row {row}: spray direction turns {angle:.0f} deg from the '
                         f'previous pose (more than {math.degrees(MAX_DIRECTION_STEP):.0f})')
    return poses, length


def _end_tangent(positions, length):
    """Return the unit tangent leaving ``positions[0]`` along a chord of up to 20 mm."""
    distances = np.linalg.norm(positions - positions[0], axis=1)  # (M,)
    reach = min(0.25 * length, 0.02)
    far = np.flatnonzero(distances >= reach)
    chord = positions[far[0] if len(far) else -1] - positions[0]
    return chord / np.linalg.norm(chord)


def _with_overtravel(poses, length, overtravel):
    """Extend ``poses`` straight along both end tangents; return (poses, first, last row)."""
    if overtravel <= 0:
        return poses, 0, len(poses) - 1
    spacing = length / (len(poses) - 1)
    count = min(1000, max(2, int(math.ceil(overtravel / spacing))))
    steps = np.linspace(overtravel, overtravel / count, count)  # (C,) far to near
    head_tangent = _end_tangent(poses[:, :3], length)
    tail_tangent = _end_tangent(poses[::-1, :3], length)
    head = np.empty((count, 6))
    head[:, :3] = poses[0, :3] - steps[:, None] * head_tangent
    head[:, 3:] = poses[0, 3:]
    tail = np.empty((count, 6))
    tail[:, :3] = poses[-1, :3] - steps[::-1, None] * tail_tangent
    tail[:, 3:] = poses[-1, 3:]
    return np.concatenate([head, poses, tail]), count, count + len(poses) - 1


# --------------------------------------------------------------------------------------------
# Geometry: smoothing spline, arc length, speed-cap ingredients


def _polyline_distance(points, point_params, vertices, vertex_params, window):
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


def _norms(vectors):
    """Return the Euclidean norms of the rows of ``vectors`` (N, 3), ``(N,)``."""
    return np.sqrt(np.einsum('ij,ij->i', vectors, vectors))


def _unit_rows(vectors):
    """Return ``vectors`` (N, 3) divided by their norms, and the norms (N,)."""
    norms = _norms(vectors)
    return vectors / norms[:, None], norms


@dataclass
class _Geometry:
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
    chord, _ = _unit_rows(after - before)  # (M-2, 3)
    offset = middle - before
    perpendicular = offset - np.einsum('ij,ij->i', offset, chord)[:, None] * chord
    sigma_p = float(np.median(_norms(perpendicular))) / _RAYLEIGH_MEDIAN
    if len(directions) < 4:
        return sigma_p, 0.0
    # Directions (one per pose): third differences, blind to smooth turning of the gun.
    jolt = directions[3:] - 3.0 * directions[2:-1] + 3.0 * directions[1:-2] - directions[:-3]
    sigma_d = float(np.median(_norms(jolt))) / _RAYLEIGH_MEDIAN_THIRD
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
    slopes = _norms(np.diff(vectors, axis=0)) / np.diff(s)  # (G-1,)
    return np.maximum(np.append(slopes, slopes[-1]), np.insert(slopes, 0, slopes[0]))


def _fit_geometry(poses, first_row, last_row, limits, smoothing, weights):
    """
    Fit the smoothing splines to ``poses`` (M, 6); return a ``_Geometry`` or None.

    ``smoothing`` scales the noise-derived FITPACK factors (0: interpolate); ``weights``
    (M,) weigh the deposition points' residuals (larger: held closer).
    """
    positions = poses[:, :3]
    count = len(poses)
    chords = _norms(np.diff(positions, axis=0))  # (M-1,)
    u_in = np.concatenate([[0.0], np.cumsum(chords)])
    u_in /= u_in[-1]
    estimate_p, estimate_d = _noise_estimate(positions, poses[:, 3:])
    sigma_p = min(limits.position_noise, estimate_p)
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
    tangent, speed_u = _unit_rows(d1[:, :3])  # (G, 3), (G,) |dp/du|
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
    curvature = _norms(normal_accel)
    third = _one_sided_rate(normal_accel, s)
    direction, direction_norm = _unit_rows(values[:, 3:] / direction_scale)  # (G, 3)
    if direction_norm.min() < 0.2:
        return None  # the direction spline collapses: no meaningful direction there
    d_dir = d1[:, 3:] / direction_scale
    dn_du = (d_dir - np.einsum('ij,ij->i', direction, d_dir)[:, None] * direction)
    dn_ds = dn_du / (direction_norm * speed_u)[:, None]  # (G, 3) rad/m
    turn = _norms(dn_ds)
    turn_rate = _one_sided_rate(dn_ds, s)

    u_of_s = CubicHermiteSpline(s, u, 1.0 / speed_u)
    s_of_u = CubicHermiteSpline(u, s, speed_u)
    # Input vertices to the dense curve (the corner-cutting direction of the deviation).
    vertex_distances = _curve_distance(position_spline, positions, u_in)  # (M,)
    return _Geometry(
        spline=spline, first=first, second=second, direction_scale=direction_scale, u=u, s=s,
        s_of_u=s_of_u, u_of_s=u_of_s, curvature=curvature, third=third, turn=turn,
        turn_rate=turn_rate, spray_start=float(s_of_u(u_in[first_row])),
        spray_end=float(s_of_u(u_in[last_row])), deviation=float(vertex_distances.max()),
        vertex_distances=vertex_distances,
        allowance=limits.max_deviation + NOISE_DEVIATION_SIGMAS * smoothing * sigma_p)


# --------------------------------------------------------------------------------------------
# 1-D planning along s


def _safe_ratio(numerator, denominator):
    """Return ``numerator / denominator`` with ``inf`` where the denominator is ~0."""
    out = np.full(np.shape(denominator), np.inf)
    np.divide(numerator, denominator, out=out, where=denominator > 1e-12)
    return out


def _speed_caps(geometry, planning):
    """Return the pointwise speed cap (m/s) on the dense grid, ``(G,)``."""
    speed, accel, jerk, omega, alpha = planning
    cap = np.full(len(geometry.s), speed)
    cap = np.minimum(cap, np.sqrt(_safe_ratio(LATERAL_ACCELERATION_FRACTION * accel,
                                              geometry.curvature)))
    cap = np.minimum(cap, np.cbrt(_safe_ratio(GEOMETRIC_JERK_FRACTION * jerk, geometry.third)))
    cap = np.minimum(cap, _safe_ratio(ANGULAR_VELOCITY_FRACTION * omega, geometry.turn))
    cap = np.minimum(cap, np.sqrt(_safe_ratio(ANGULAR_ACCELERATION_FRACTION * alpha,
                                              geometry.turn_rate)))
    return np.maximum(cap, MIN_SPEED_FRACTION * speed)


def _ladder_levels(cap, speed):
    """Quantise caps (m/s) down to ladder indices: 0 = ``speed``, 1 = 0.985 speed, ..."""
    ratio = np.minimum(cap / (SPEED_LADDER_TOP * speed), 1.0)
    steps = np.ceil(np.log(ratio) / math.log(SPEED_STEP) - 1e-9)
    levels = np.where(cap >= speed * (1 - 1e-12), 0, 1 + np.maximum(steps, 0)).astype(np.int64)
    return levels


def _ladder_speed(level, speed):
    """Return the speed (m/s) of ladder index ``level``."""
    if level == 0:
        return speed
    return SPEED_LADDER_TOP * speed * SPEED_STEP ** (level - 1) * (1 - 1e-12)


def _zones(geometry, planning):
    """Split the grid into zones of constant cap; return boundaries (Z+1,) and levels (Z,)."""
    cap = _speed_caps(geometry, planning)
    interval_cap = np.minimum(cap[:-1], cap[1:])  # (G-1,) conservative between grid points
    levels = _ladder_levels(interval_cap, planning[0])
    change = np.flatnonzero(np.diff(levels)) + 1
    starts = np.concatenate([[0], change])  # interval index where each zone starts
    zone_levels = levels[starts].tolist()
    bounds = np.concatenate([starts, [len(levels)]]).tolist()  # grid indices (Z+1)
    # Lower short zones that are faster than both neighbours into the faster neighbour.
    speed = planning[0]
    shortest = 0.5 * speed * speed / planning[1]
    s = geometry.s
    changed = True
    while changed and len(zone_levels) > 2:
        changed = False
        for z in range(1, len(zone_levels) - 1):
            if (s[bounds[z + 1]] - s[bounds[z]] < shortest
                    and zone_levels[z] < zone_levels[z - 1]
                    and zone_levels[z] < zone_levels[z + 1]):
                zone_levels[z] = min(zone_levels[z - 1], zone_levels[z + 1])
                changed = True
        if changed:
            merged_levels, merged_bounds = [zone_levels[0]], [bounds[0]]
            for z in range(1, len(zone_levels)):
                if zone_levels[z] != merged_levels[-1]:
                    merged_levels.append(zone_levels[z])
                    merged_bounds.append(bounds[z])
            merged_bounds.append(bounds[-1])
            zone_levels, bounds = merged_levels, merged_bounds
    return np.asarray(bounds, dtype=np.int64), zone_levels


def _reach(v_end, length, accel, jerk):
    """
    Largest start velocity from which ``v_end`` is reached within ``length`` (m).

    Monotone jerk-limited change with zero acceleration at both ends: distance
    ``(v0 + v1) / 2 * T`` with ``T = dv/a + a/j`` if ``dv >= a^2/j`` else ``2 sqrt(dv/j)``.
    Symmetric in the two velocities, so it serves the forward pass too.
    """
    if length <= 0:
        return v_end
    # dv <= a^2/j: with x = sqrt(dv), x^3 + 2 v_end x - length sqrt(j) = 0 (one real root).
    p, q = 2.0 * v_end, -length * math.sqrt(jerk)
    root = math.sqrt(q * q / 4.0 + p ** 3 / 27.0)
    x = math.cbrt(-q / 2.0 + root) + math.cbrt(-q / 2.0 - root)
    for _ in range(2):  # polish (Cardano cancels digits when p dominates)
        x -= (x ** 3 + p * x + q) / (3.0 * x * x + p)
    if x * x <= accel * accel / jerk:
        return v_end + x * x
    # dv >= a^2/j: dv^2/a + dv (2 v_end/a + a/j) + 2 v_end a/j - 2 length = 0.
    a2 = 1.0 / accel
    b2 = 2.0 * v_end / accel + accel / jerk
    c2 = 2.0 * v_end * accel / jerk - 2.0 * length
    return v_end + (-b2 + math.sqrt(b2 * b2 - 4.0 * a2 * c2)) / (2.0 * a2)


def _ruckig_zones(s, bounds, w, caps, zone_accel, zone_jerk, cache):
    """
    One 1-DoF ruckig call per zone; return phase arrays, the duration and each phase's zone.

    ``cache`` (dict) keeps each zone's phases by its inputs, so replanning after a
    refinement only calls ruckig for the zones whose inputs changed.
    """
    otg = Ruckig(1)
    request = InputParameter(1)
    request.current_acceleration = [0.0]
    request.target_acceleration = [0.0]
    request.min_velocity = [0.0]  # never back up along the path
    result = RuckigTrajectory(1)
    count = len(caps)
    pieces = []
    for z in range(count):
        key = (w[z], w[z + 1], caps[z], zone_accel[z], zone_jerk[z])
        cached = cache.get(z)
        if cached is not None and cached[0] == key:
            pieces.append(cached[1])
            continue
        request.current_position = [float(s[bounds[z]])]
        request.current_velocity = [w[z]]
        request.target_position = [float(s[bounds[z + 1]])]
        request.target_velocity = [w[z + 1]]
        request.max_velocity = [caps[z]]
        request.max_acceleration = [zone_accel[z]]
        request.max_jerk = [zone_jerk[z]]
        try:
            status = otg.calculate(request, result)
        except RuckigError as error:
            raise RetimeError(f'ruckig refused zone {z} of {count}: {error}') from None
        if status not in (Result.Working, Result.Finished):
            raise RetimeError(f'ruckig returned {status} for zone {z} of {count}')
        profile = result.profiles[0][0]
        brake = profile.brake
        rows = []
        if brake.duration > 0:
            rows.extend(zip(brake.t, brake.p, brake.v, brake.a, brake.j))
        rows.extend(zip(profile.t, profile.p, profile.v, profile.a, profile.j))
        phases = np.array([row for row in rows if row[0] > 0], dtype=np.float64)  # (P, 5)
        phases = phases.reshape(-1, 5)
        cache[z] = (key, phases)
        pieces.append(phases)
    table = np.concatenate(pieces)  # (P, 5): duration, s, v, a, jerk at each phase start
    ends = np.cumsum(table[:, 0])
    starts = ends - table[:, 0]
    zones = np.repeat(np.arange(count), [len(piece) for piece in pieces])
    phases = (starts, table[:, 1], table[:, 2], table[:, 3], table[:, 4])
    return phases, float(ends[-1]), zones


def _plan(geometry, planning, max_duration=math.inf):
    """
    Plan ``s(t)``; return phase arrays (start time, s, v, a, jerk) and the duration.

    Each zone starts with optimistic tangential limits (the full acceleration left by the
    lateral part, the full jerk). The plan is sampled and checked pointwise against the
    Cartesian bounds of the module docstring with the local geometry and the planned
    ``v, a_t, j_t``; zones that violate them have their limits scaled down and everything is
    replanned, never below the zone's guaranteed limits (those that hold for any speed up to
    the zone's cap, with the zone's worst geometry), at which no violation is possible.
    """
    speed, accel, jerk, omega, alpha = planning
    bounds, zone_levels = _zones(geometry, planning)
    s = geometry.s
    count = len(zone_levels)
    # Maxima over each zone's grid points, both ends included: (Z,) each.
    starts, ends = bounds[:-1], bounds[1:]

    def zone_max(values):
        return np.maximum(np.maximum.reduceat(values, starts), values[ends])

    kappa, third = zone_max(geometry.curvature), zone_max(geometry.third)
    turn, turn_rate = zone_max(geometry.turn), zone_max(geometry.turn_rate)
    caps = np.array([_ladder_speed(level, speed) for level in zone_levels])  # (Z,)
    lateral = kappa * caps * caps
    lateral_room = np.sqrt(np.maximum(accel * accel - lateral * lateral, 0.0))
    # Guaranteed limits (the module docstring's budget split).
    guaranteed_accel = lateral_room.copy()
    turning = turn > 1e-12
    guaranteed_accel[turning] = np.minimum(
        guaranteed_accel[turning],
        (alpha - turn_rate[turning] * caps[turning] ** 2) / turn[turning])
    remaining = jerk - third * caps ** 3
    curved = kappa * caps > 1e-12
    guaranteed_accel[curved] = np.minimum(guaranteed_accel[curved],
                                          remaining[curved] / (6.0 * kappa[curved] * caps[curved]))
    guaranteed_accel = np.maximum(guaranteed_accel, 1e-3 * accel)
    guaranteed_jerk = np.maximum(remaining - 3.0 * kappa * caps * guaranteed_accel, 1e-3 * jerk)
    zone_accel = np.maximum(lateral_room, guaranteed_accel)
    zone_jerk = np.full(count, float(jerk))
    lengths = (s[ends] - s[starts]) * (1.0 - 1e-7)
    check_step = CHECK_STEP

    cache = {}
    cap_list, length_list = caps.tolist(), lengths.tolist()
    for refinement in range(REFINE_ROUNDS):
        # Boundary velocities: below both zones' caps, reachable backwards and forwards.
        w = [0.0] + np.minimum(caps[:-1], caps[1:]).tolist() + [0.0]
        a_list, j_list = zone_accel.tolist(), zone_jerk.tolist()
        for z in range(count - 1, -1, -1):
            w[z] = min(w[z], _reach(w[z + 1], length_list[z], a_list[z], j_list[z]))
        for z in range(count):
            w[z + 1] = min(w[z + 1], _reach(w[z], length_list[z], a_list[z], j_list[z]))
        phases, duration, phase_zone = _ruckig_zones(s, bounds, w, cap_list, a_list, j_list,
                                                     cache)
        optimistic = (zone_accel > guaranteed_accel) | (zone_jerk > guaranteed_jerk)
        if not optimistic.any() or duration > max_duration:
            break  # (refining only lowers limits: a too-long plan would grow longer)
        # Check samples: every phase at its start, middle and end (the bounds are smooth
        # within a phase), plus a time grid.
        phase_middles = phases[0] + 0.5 * np.diff(np.append(phases[0], duration))
        times = np.sort(np.concatenate([phases[0], phase_middles,
                                        np.arange(0.0, duration, check_step), [duration]]))
        at_s, at_v, at_a = _evaluate_phases(phases, duration, times)
        index = np.clip(np.searchsorted(phases[0], np.clip(times, 0.0, duration),
                                        side='right') - 1, 0, len(phases[0]) - 1)
        at_j = np.abs(phases[4][index])
        zone = phase_zone[index]
        grid_kappa = np.interp(at_s, s, geometry.curvature)
        grid_third = np.interp(at_s, s, geometry.third)
        grid_turn = np.interp(at_s, s, geometry.turn)
        grid_rate = np.interp(at_s, s, geometry.turn_rate)
        at_a = np.abs(at_a)
        need_accel = np.hypot(at_a, grid_kappa * at_v * at_v) / accel
        need_jerk = (at_j + 3.0 * grid_kappa * at_v * at_a + grid_third * at_v ** 3) / jerk
        need_alpha = (grid_rate * at_v * at_v + grid_turn * at_a) / alpha
        # Samples are in time order, so zones come in runs: maxima per run.
        present, first = np.unique(zone, return_index=True)
        worst = np.zeros((3, count))
        worst[:, present] = np.maximum.reduceat(
            np.stack([need_accel, need_jerk, need_alpha]), first, axis=1)  # (3, Z)
        # Shrink by the measured excess (jumping, not creeping, towards compliance), only
        # what can still shrink.
        accel_ratio = np.maximum(worst[0], worst[2]) / REFINE_MARGIN  # (Z,)
        jerk_excess = (worst[1] - REFINE_MARGIN) * jerk  # (Z,) m/s^3 over the allowance
        shrink_accel = (accel_ratio > 1.0) & (zone_accel > guaranteed_accel)
        shrink_jerk = (jerk_excess > 0) & optimistic
        if not (shrink_accel.any() or shrink_jerk.any()):
            break
        if refinement >= REFINE_ROUNDS - 2:
            # Last chance: zones still violating fall back to their guaranteed limits.
            zone_accel[shrink_accel | shrink_jerk] = guaranteed_accel[shrink_accel | shrink_jerk]
            zone_jerk[shrink_jerk] = guaranteed_jerk[shrink_jerk]
        zone_accel[shrink_accel] /= 1.05 * accel_ratio[shrink_accel]
        zone_jerk[shrink_jerk] -= 1.2 * jerk_excess[shrink_jerk]
        # Jerk also grows with 3 kappa v a_t: trim the acceleration of curved zones; a zone
        # whose jerk limit is already at its floor gets its guaranteed acceleration.
        zone_accel[shrink_jerk & curved] *= 0.85
        floor = shrink_jerk & (zone_jerk <= guaranteed_jerk)
        zone_accel[floor] = guaranteed_accel[floor]
        zone_accel = np.maximum(zone_accel, guaranteed_accel)
        zone_jerk = np.maximum(zone_jerk, guaranteed_jerk)
    return phases, duration


def _evaluate_phases(phases, duration, times):
    """Return ``s``, ``ds/dt``, ``d2s/dt2`` at ``times`` (clamped to ``[0, duration]``)."""
    starts, p0, v0, a0, j = phases
    times = np.clip(times, 0.0, duration)
    index = np.clip(np.searchsorted(starts, times, side='right') - 1, 0, len(starts) - 1)
    tau = times - starts[index]
    jerk = j[index]
    s = p0[index] + tau * (v0[index] + tau * (a0[index] / 2.0 + tau * jerk / 6.0))
    v = v0[index] + tau * (a0[index] + tau * jerk / 2.0)
    a = a0[index] + tau * jerk
    return s, v, a


# --------------------------------------------------------------------------------------------
# Mapping back to poses


def _poses_at(geometry, s, ds, dds):
    """Positions, directions, velocities, accelerations, angular velocities at arc lengths."""
    u = np.clip(geometry.u_of_s(np.clip(s, 0.0, geometry.length)), 0.0, 1.0)  # (K,)
    values = geometry.spline(u)  # (K, 6)
    d1 = geometry.first(u)  # (K, 6)
    p_u = d1[:, :3]
    if geometry.second is not None:
        p_uu = geometry.second.positions(u)  # (K, 3): directions need no second derivative
    else:
        p_uu = np.zeros_like(p_u)
    speed_u = _norms(p_u)  # (K,)
    u_s = 1.0 / speed_u
    u_ss = -np.einsum('ij,ij->i', p_u, p_uu) * u_s ** 4
    u_dot = u_s * ds
    u_ddot = u_s * dds + u_ss * ds * ds
    velocities = p_u * u_dot[:, None]
    accelerations = p_u * u_ddot[:, None] + p_uu * (u_dot * u_dot)[:, None]
    raw = values[:, 3:] / geometry.direction_scale
    directions, norms = _unit_rows(raw)
    d_raw = d1[:, 3:] / geometry.direction_scale
    dn_du = (d_raw - np.einsum('ij,ij->i', directions, d_raw)[:, None] * directions)
    dn_dt = dn_du * (u_dot / norms)[:, None]
    angular_velocities = np.cross(directions, dn_dt)
    return values[:, :3], directions, velocities, accelerations, angular_velocities


def _finite_difference_maxima(positions, directions, angular_velocities, dt):
    """Return sampled maxima (speed, accel, jerk, angular velocity, angular acceleration)."""
    if len(positions) < 4:
        positions = np.concatenate([positions, np.repeat(positions[-1:], 4, axis=0)])
    d1 = np.diff(positions, axis=0)  # (K-1, 3)
    d2 = np.diff(d1, axis=0)
    d3 = np.diff(d2, axis=0)
    speed = _norms(d1).max() / dt
    accel = _norms(d2).max() / dt ** 2
    jerk = _norms(d3).max() / dt ** 3
    chord = _norms(np.diff(directions, axis=0))
    omega = (2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))).max(initial=0.0) / dt
    alpha = _norms(np.diff(angular_velocities, axis=0)).max(initial=0.0) / dt
    return float(speed), float(accel), float(jerk), float(omega), float(alpha)


class _Evaluator:
    """Exact poses of a planned trajectory at given times (picklable, unlike a closure)."""

    def __init__(self, geometry, phases, duration):
        self.geometry, self.phases, self.duration = geometry, phases, duration

    def __call__(self, query):
        """Return poses ``(6,)`` for a scalar time, ``query.shape + (6,)`` otherwise."""
        flat = np.atleast_1d(query).ravel()
        arc, rate, accel = _evaluate_phases(self.phases, self.duration, flat)
        points, units = _poses_at(self.geometry, arc, rate, accel)[:2]
        out = np.concatenate([points, units], axis=1)  # (Q, 6)
        return out[0] if np.ndim(query) == 0 else out.reshape(np.shape(query) + (6,))


def _reweighted(weights, vertex_distances, allowance):
    """Raise the weights of deposition points farther than half the allowance from the fit."""
    excess = np.maximum(1.0, vertex_distances / (0.5 * allowance))
    return np.minimum(weights * excess, MAX_WEIGHT)


# --------------------------------------------------------------------------------------------
# Public entry point


def retime_path(path, limits=None):
    """
    Retime ``path`` ``(T, 6)`` (deposition points in m + unit spray directions).

    Returns a verified :class:`Trajectory` sampled every ``limits.control_period`` s, cruising
    at exactly ``limits.spray_speed`` wherever the path allows, at rest at both ends. Raises
    ``ValueError`` for bad input (fewer than 2 distinct poses, non-finite values, zero length,
    zero or non-unit directions, directions flipping between consecutive poses) and
    :class:`RetimeError` if no trajectory within the limits is found.
    """
    if limits is None:
        limits = RetimeLimits()
    if not isinstance(limits, RetimeLimits):
        raise ValueError(f'limits must be a RetimeLimits, got {type(limits).__name__}')
    poses, length = _validated_poses(path)
    poses, first_row, last_row = _with_overtravel(poses, length, limits.overtravel)
    limit_values = (limits.spray_speed, limits.max_acceleration, limits.max_jerk,
                    limits.max_angular_velocity, limits.max_angular_acceleration)
    dt = limits.control_period
    failures = []
    replans = 0
    weights = np.ones(len(poses))
    attempt = 0
    while attempt < FIT_ATTEMPTS:
        smoothing = 1.0 if attempt < FIT_ATTEMPTS - 1 else 0.0
        attempt += 1
        geometry = _fit_geometry(poses, first_row, last_row, limits, smoothing, weights)
        if geometry is None:
            failures.append(f'fit {attempt}: degenerate fit')
            weights = weights * 4.0
            continue
        if geometry.deviation > geometry.allowance:
            failures.append(f'fit {attempt}: deviation {geometry.deviation:.3g} m')
            weights = _reweighted(weights, geometry.vertex_distances, geometry.allowance)
            continue
        planning = list(limit_values)
        too_long = False
        previous_worst = math.inf
        # Driving at the caps everywhere is a lower bound of the duration: refuse hour-long
        # trajectories before planning them (less smoothing would only be slower).
        cap = _speed_caps(geometry, planning)
        fastest = float(np.sum(np.diff(geometry.s) / np.minimum(cap[:-1], cap[1:])))
        if fastest > MAX_SAMPLES * dt:
            failures.append(f'fit {attempt}: the trajectory would last at least {fastest:.0f} s '
                            f'(more than {MAX_SAMPLES} samples)')
            break
        for _ in range(MAX_REPLANS + 1):
            phases, duration = _plan(geometry, planning, MAX_SAMPLES * dt)
            samples = int(math.ceil(duration / dt - 1e-9)) + 1
            if samples > MAX_SAMPLES:
                failures.append(f'fit {attempt}: the trajectory would last {duration:.0f} s '
                                f'({samples} samples, more than {MAX_SAMPLES})')
                finite, too_long = False, True
                break
            times = np.arange(samples) * dt  # (K,)
            s, ds, dds = _evaluate_phases(phases, duration, times)
            positions, directions, velocities, accelerations, omegas = _poses_at(
                geometry, s, ds, dds)
            fd = _finite_difference_maxima(positions, directions, omegas, dt)
            analytic = (_norms(velocities).max(),
                        _norms(accelerations).max(), 0.0,
                        _norms(omegas).max(), 0.0)
            measured = [float(max(a, b)) for a, b in zip(fd, analytic)]
            finite = np.all(np.isfinite(positions)) and np.all(np.isfinite(measured))
            ratios = [m / limit for m, limit in zip(measured, limit_values)]
            if finite and max(ratios) <= 1.0 + VERIFY_TOLERANCE:
                break
            if not finite:
                failures.append(f'fit {attempt}: non-finite samples')
                break
            if max(ratios) > 0.99 * previous_worst:
                # Tightening does not help (e.g. a cusp at the lowest speed cap): reject.
                worst = int(np.argmax(ratios))
                failures.append(f'fit {attempt}: {LIMIT_NAMES[worst]} {measured[worst]:.4g} '
                                f'stays over its limit {limit_values[worst]:.4g}')
                finite = False
                break
            previous_worst = max(ratios)
            replans += 1
            for index, ratio in enumerate(ratios):
                if ratio > 1.0 + VERIFY_TOLERANCE:
                    # The speed only overshoots by the arc-length map's error: trim exactly
                    # that, so the cruise stays in the spraying band; the rest by 3 % more.
                    planning[index] *= (1.0 - 1e-5) / ratio if index == 0 else 0.97 / ratio
        else:
            worst = int(np.argmax(ratios))
            failures.append(f'fit {attempt}: {LIMIT_NAMES[worst]} {measured[worst]:.4g} '
                            f'over its limit {limit_values[worst]:.4g} after {MAX_REPLANS} '
                            f'replans')
            attempt = max(attempt, FIT_ATTEMPTS - 1)  # reweighting would refit the same
            continue
        if too_long:
            break  # fits with less smoothing would only be slower
        if not finite:
            attempt = max(attempt, FIT_ATTEMPTS - 1)  # reweighting would refit the same
            continue
        # Trajectory to input polyline (the samples), input vertices to the curve (the fit).
        window = 1
        u_samples = geometry.u_of_s(np.clip(s, 0.0, geometry.length))
        chords = _norms(np.diff(poses[:, :3], axis=0))
        u_in = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
        sample_deviation = float(_polyline_distance(positions, u_samples, poses[:, :3], u_in,
                                                    window).max())
        deviation = max(sample_deviation, geometry.deviation)
        if deviation > geometry.allowance:
            failures.append(f'fit {attempt}: sampled deviation {deviation:.3g} m')
            weights = _reweighted(weights, geometry.vertex_distances, geometry.allowance)
            continue
        speed = _norms(velocities)
        spraying = ((np.abs(speed - limits.spray_speed) <= SPRAY_SPEED_BAND * limits.spray_speed)
                    & (s >= geometry.spray_start - 1e-9) & (s <= geometry.spray_end + 1e-9))

        return Trajectory(
            t=times, positions=positions, directions=directions, velocities=velocities,
            accelerations=accelerations, angular_velocities=omegas, arc_length=s,
            spraying=spraying, duration=float(duration), path_length=geometry.length,
            max_speed=measured[0], max_acceleration=measured[1], max_jerk=measured[2],
            max_angular_velocity=measured[3], max_angular_acceleration=measured[4],
            max_deviation=deviation, limits=limits, replans=replans,
            _evaluate=_Evaluator(geometry, phases, duration))
    raise RetimeError('no trajectory within the limits: ' + '; '.join(failures))


__all__ = ['RetimeError', 'RetimeLimits', 'Trajectory', 'retime_path', 'SPRAY_SPEED_BAND']
