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
   pose noise into curvature noise that pins the speed low. ``position_smoothing`` raises the
   position level to at least its value whatever the estimate says (the planner's network
   paths: their passes wobble by millimetres over centimetres, which the estimate, built for
   pose-to-pose noise, misses), and the deviation bound with it. If the smoothed curve strays more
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
   :class:`RetimeError` -- a violating trajectory is never returned. A path refused because
   the scaled-down limits would make it last longer than ``MAX_SAMPLES`` samples (one sharp
   bend, such as a near-cusp where a coarsely sampled network raster turns, scaling the
   whole path down to a crawl) is retried once with local speed caps instead: the speed is
   capped only around the samples that broke a limit by more than ``LOCAL_RATIO``
   (:func:`_local_caps`), before any limit is scaled. A path that retimed only with its
   limits scaled down is planned with local caps too, since the scaled plan may be a crawl
   below the spraying band that still fits ``MAX_SAMPLES``; the local plan is kept when it
   sprays more of the path and is no slower, or when the scaled one sprays less than
   ``CRAWL_SHARE`` of it (:func:`sprayed_length`).

The gun sprays (``Trajectory.spraying``) where the speed is within ``SPRAY_SPEED_BAND``
(+-2 %) of ``spray_speed`` and the sample lies on the input path, not on its ``overtravel``
extensions (straight extensions along the end tangents, so that ramps happen off the part).
"""
import math

from foldpath_ros.execution.geometry import (fit_geometry, polyline_distance, row_norms,
                                             unit_rows)
from foldpath_ros.execution.limits import (RetimeError, RetimeLimits, Trajectory,
                                           validated_poses, with_overtravel)
from foldpath_ros.execution.zones import evaluate_phases, plan_s, speed_caps
import numpy as np

# The verified quantities, in the order of the planning limits.
LIMIT_NAMES = ('speed', 'acceleration', 'jerk', 'angular velocity', 'angular acceleration')
# The gun fires where the speed is within this fraction of spray_speed.
SPRAY_SPEED_BAND = 0.02
# Bounded re-planning after a failed verification (scale the offending limit down each time).
MAX_REPLANS = 5
# Relative tolerance of the verification (the arc-length map is accurate to ~1e-5).
VERIFY_TOLERANCE = 1e-4
# Refuse trajectories with more samples than this (a path that would take hours).
MAX_SAMPLES = 250_000
# Reweighting never raises a deposition point's weight above this.
MAX_WEIGHT = 10.0
# Spline fits tried: the noise-derived smoothing, reweighted where the fit strays too far
# from the input, and finally interpolation.
FIT_ATTEMPTS = 4
# Local re-planning, the second try for a path the first refuses as too slow (its limits,
# scaled down for the whole path to fix a few samples, made it last hours): where the
# sampled plan breaks a limit at a few places (a bend sharper than the arc-length grid
# resolves, such as the near-cusps of a coarsely sampled network raster's U-turns), the speed
# is capped around those samples only -- at LOCAL_MARGIN times the speed that would have
# complied there (acceleration ~ v^2, jerk ~ v^3, angular velocity ~ v, angular acceleration
# ~ v^2 on a fixed curve), LOCAL_REACH m either side -- at most MAX_LOCAL_ROUNDS times,
# before the limits are scaled down for the whole path. A path the first try retimes
# without scaling a limit is retimed exactly as before (one it retimes only scaled down:
# CRAWL_SHARE). Violations spread over more than LOCAL_SHARE of the path's
# length are not local: they scale the limits at once.
# Only samples over a limit by more than LOCAL_RATIO are capped; a plan whose worst excess is
# smaller is scaled as a whole, as before (a few per cent costs a few per cent of the time,
# and a cap at a ramp's end, where the tangential jerk is spent, only moves the ramp).
LOCAL_RATIO = 1.1
LOCAL_MARGIN = 0.9
LOCAL_REACH = 0.01
MAX_LOCAL_ROUNDS = 4
LOCAL_SHARE = 0.1
# A plan whose limits were scaled down for the whole path is planned again with local caps,
# and the local plan kept if it sprays more of the path and is no slower, or if the scaled
# one sprays less than this share of the path (a crawl: seen on a 10.8 m shelves raster,
# 615 s with the gun never in its band, against 55 s and 81 % sprayed with local caps).
CRAWL_SHARE = 0.25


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
    speed_u = row_norms(p_u)  # (K,)
    u_s = 1.0 / speed_u
    u_ss = -np.einsum('ij,ij->i', p_u, p_uu) * u_s ** 4
    u_dot = u_s * ds
    u_ddot = u_s * dds + u_ss * ds * ds
    velocities = p_u * u_dot[:, None]
    accelerations = p_u * u_ddot[:, None] + p_uu * (u_dot * u_dot)[:, None]
    raw = values[:, 3:] / geometry.direction_scale
    directions, norms = unit_rows(raw)
    d_raw = d1[:, 3:] / geometry.direction_scale
    dn_du = (d_raw - np.einsum('ij,ij->i', directions, d_raw)[:, None] * directions)
    dn_dt = dn_du * (u_dot / norms)[:, None]
    angular_velocities = np.cross(directions, dn_dt)
    return values[:, :3], directions, velocities, accelerations, angular_velocities


def _finite_differences(positions, directions, angular_velocities, dt):
    """
    Return the sampled rates between samples, each a (K - n,) array.

    ``(speed, acceleration, jerk, angular velocity, angular acceleration of the sampled
    rotations, of the analytic angular velocities)``: ``n`` = 1, 2, 3, 1, 2, 1 (a value
    between samples ``k`` and ``k + n``).
    """
    d1 = np.diff(positions, axis=0)  # (K-1, 3)
    d2 = np.diff(d1, axis=0)
    d3 = np.diff(d2, axis=0)
    chord = row_norms(np.diff(directions, axis=0))  # (K-1,)
    angle = 2.0 * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))  # (K-1,) rad per sample
    # The rotation between consecutive samples as a vector (axis times angle): its change is
    # what the robot is asked to do, whatever the exactness of the arc-length map. The
    # analytic rates at the samples assume an exact map; where |dp/du| varies fast inside one
    # grid interval the map's slope is a few per cent off (a slow, sharp turn of direction),
    # so both are checked.
    cross = np.cross(directions[:-1], directions[1:])  # (K-1, 3), |.| = sin(angle)
    sine = row_norms(cross)
    ratio = np.where(sine > 1e-12, angle / np.maximum(sine, 1e-300), 1.0)
    sampled_rates = cross * (ratio / dt)[:, None]  # (K-1, 3) rad/s
    return (row_norms(d1) / dt, row_norms(d2) / dt ** 2, row_norms(d3) / dt ** 3, angle / dt,
            row_norms(np.diff(sampled_rates, axis=0)) / dt,
            row_norms(np.diff(angular_velocities, axis=0)) / dt)


def _finite_difference_maxima(positions, directions, angular_velocities, dt):
    """Return sampled maxima (speed, accel, jerk, angular velocity, angular acceleration)."""
    if len(positions) < 4:
        positions = np.concatenate([positions, np.repeat(positions[-1:], 4, axis=0)])
    speed, accel, jerk, omega, alpha_sampled, alpha = _finite_differences(
        positions, directions, angular_velocities, dt)
    return (float(speed.max()), float(accel.max()), float(jerk.max()),
            float(omega.max(initial=0.0)),
            float(max(alpha.max(initial=0.0), alpha_sampled.max(initial=0.0))))


def _local_caps(geometry, s, speed, samples, dt, limit_values):
    """
    Return ``geometry``'s speed caps lowered around samples far over a limit (speed aside).

    ``s``, ``speed`` (K,) the plan's arc length and speed at the samples, ``samples`` the
    sampled ``(positions, directions, accelerations, angular velocities)``, each (K, 3). A
    sample over the acceleration, jerk, angular velocity or angular acceleration limit by a
    ratio ``r`` above :data:`LOCAL_RATIO` (finite differences or analytic, as
    :func:`_finite_difference_maxima` checks) would comply at ``r^-1/2``, ``r^-1/3``,
    ``r^-1``, ``r^-1/2`` times its speed on the same curve. Returns the new ``(G,)`` cap
    array, or None when the violations are not local (at rest, or spread over more than
    :data:`LOCAL_SHARE` of the length).
    """
    positions, directions, accelerations, omegas = samples
    count = len(s)
    _, accel, jerk, omega, alpha_sampled, alpha = _finite_differences(
        positions, directions, omegas, dt)

    def at_samples(values, offsets):
        """Spread (K - n,) values between samples onto the samples they involve: (K,)."""
        out = np.zeros(count)
        for offset in offsets:
            out[offset:offset + len(values)] = np.maximum(out[offset:offset + len(values)],
                                                          values)
        return out

    accel = np.maximum(at_samples(accel, (1,)), row_norms(accelerations))
    jerk = at_samples(jerk, (1, 2))
    omega = np.maximum(at_samples(omega, (0, 1)), row_norms(omegas))
    alpha = np.maximum(at_samples(alpha_sampled, (1,)), at_samples(alpha, (0, 1)))
    factor = np.ones(count)
    for values, limit, power in ((accel, limit_values[1], 0.5), (jerk, limit_values[2], 1 / 3),
                                 (omega, limit_values[3], 1.0), (alpha, limit_values[4], 0.5)):
        over = values > limit * LOCAL_RATIO
        factor[over] = np.minimum(factor[over], (limit / values[over]) ** power)
    bad = np.flatnonzero(factor < 1.0)
    if bad.size == 0 or np.any(speed[bad] <= 1e-6):
        return None
    if np.sum(np.diff(s[bad]).clip(max=2 * LOCAL_REACH)) > LOCAL_SHARE * geometry.length:
        return None
    cap = (np.full(len(geometry.s), np.inf) if geometry.local_cap is None
           else geometry.local_cap.copy())
    target = LOCAL_MARGIN * factor[bad] * speed[bad]  # (B,) m/s
    low = np.searchsorted(geometry.s, s[bad] - LOCAL_REACH, side='left')
    high = np.searchsorted(geometry.s, s[bad] + LOCAL_REACH, side='right')
    for start, stop, value in zip(low, high, target):
        stop = max(stop, start + 1)
        cap[start:stop] = np.minimum(cap[start:stop], value)
    return cap


class _Evaluator:
    """Exact poses of a planned trajectory at given times (picklable, unlike a closure)."""

    def __init__(self, geometry, phases, duration):
        self.geometry, self.phases, self.duration = geometry, phases, duration

    def __call__(self, query):
        """Return poses ``(6,)`` for a scalar time, ``query.shape + (6,)`` otherwise."""
        flat = np.atleast_1d(query).ravel()
        arc, rate, accel = evaluate_phases(self.phases, self.duration, flat)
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
    poses, length = validated_poses(path)
    poses, first_row, last_row = with_overtravel(poses, length, limits.overtravel)
    try:
        trajectory, localisable = _retime_poses(poses, first_row, last_row, limits, 0)
    except RetimeError as error:
        if MAX_LOCAL_ROUNDS <= 0 or not getattr(error, 'retry_locally', False):
            raise
        try:
            return _retime_poses(poses, first_row, last_row, limits, MAX_LOCAL_ROUNDS)[0]
        except RetimeError as local_error:
            raise RetimeError(f'{error}; with local speed caps: '
                              f'{str(local_error).split(": ", 1)[-1]}') from None
    if MAX_LOCAL_ROUNDS <= 0 or trajectory.replans == 0 or not localisable:
        return trajectory  # no limit scaled down, or local caps would plan the same
    # Scaled down for the whole path, it may spray little or nothing (a crawl below the
    # spraying band); local caps slow it only where it broke a limit.
    try:
        local, _ = _retime_poses(poses, first_row, last_row, limits, MAX_LOCAL_ROUNDS)
    except RetimeError:
        return trajectory
    first, other = sprayed_length(trajectory), sprayed_length(local)
    if other > first and (local.duration <= trajectory.duration
                          or first < CRAWL_SHARE * trajectory.path_length):
        return local
    return trajectory


def sprayed_length(trajectory):
    """Return the length (m) of ``trajectory``'s path along which the gun fires."""
    steps = np.diff(trajectory.arc_length)
    return float(np.sum(steps[trajectory.spraying[1:] & trajectory.spraying[:-1]]))


def _retime_poses(poses, first_row, last_row, limits, local_limit):
    """
    Retime validated ``poses`` (with overtravel rows); raise :class:`RetimeError` on failure.

    Returns ``(trajectory, localisable)``: ``localisable`` says whether some plan broke a
    limit by more than :data:`LOCAL_RATIO` (without that, a plan with local rounds would be
    exactly the same). ``local_limit`` rounds of :func:`_local_caps` come before the limits
    are scaled down. The error's ``retry_locally`` says whether local caps could change the
    outcome of a failure: some fit was refused as too long and some plan was localisable.
    """
    limit_values = (limits.spray_speed, limits.max_acceleration, limits.max_jerk,
                    limits.max_angular_velocity, limits.max_angular_acceleration)
    dt = limits.control_period
    failures = []
    replans = 0
    weights = np.ones(len(poses))
    attempt = 0
    any_too_long = localisable = False
    while attempt < FIT_ATTEMPTS:
        smoothing = 1.0 if attempt < FIT_ATTEMPTS - 1 else 0.0
        attempt += 1
        geometry = fit_geometry(poses, first_row, last_row, limits, smoothing, weights)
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
        cap = speed_caps(geometry, planning)
        fastest = float(np.sum(np.diff(geometry.s) / np.minimum(cap[:-1], cap[1:])))
        if fastest > MAX_SAMPLES * dt:
            failures.append(f'fit {attempt}: the trajectory would last at least {fastest:.0f} s '
                            f'(more than {MAX_SAMPLES} samples)')
            any_too_long = True
            break
        local_rounds = 0
        for _ in range(MAX_REPLANS + local_limit + 1):
            phases, duration = plan_s(geometry, planning, MAX_SAMPLES * dt)
            samples = int(math.ceil(duration / dt - 1e-9)) + 1
            if samples > MAX_SAMPLES:
                failures.append(f'fit {attempt}: the trajectory would last {duration:.0f} s '
                                f'({samples} samples, more than {MAX_SAMPLES})')
                finite, too_long = False, True
                break
            times = np.arange(samples) * dt  # (K,)
            s, ds, dds = evaluate_phases(phases, duration, times)
            positions, directions, velocities, accelerations, omegas = _poses_at(
                geometry, s, ds, dds)
            fd = _finite_difference_maxima(positions, directions, omegas, dt)
            analytic = (row_norms(velocities).max(),
                        row_norms(accelerations).max(), 0.0,
                        row_norms(omegas).max(), 0.0)
            measured = [float(max(a, b)) for a, b in zip(fd, analytic)]
            finite = np.all(np.isfinite(positions)) and np.all(np.isfinite(measured))
            ratios = [m / limit for m, limit in zip(measured, limit_values)]
            if finite and max(ratios) <= 1.0 + VERIFY_TOLERANCE:
                break
            if not finite:
                failures.append(f'fit {attempt}: non-finite samples')
                break
            localisable = localisable or max(ratios[1:]) > LOCAL_RATIO
            if local_rounds < local_limit and max(ratios[1:]) > LOCAL_RATIO:
                cap = _local_caps(geometry, s, ds, (positions, directions, accelerations, omegas),
                                  dt, limit_values)
                if cap is not None:
                    geometry.local_cap = cap
                    local_rounds += 1
                    replans += 1
                    if ratios[0] > 1.0 + VERIFY_TOLERANCE:
                        planning[0] *= (1.0 - 1e-5) / ratios[0]
                    continue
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
            any_too_long = True
            break  # fits with less smoothing would only be slower
        if not finite:
            attempt = max(attempt, FIT_ATTEMPTS - 1)  # reweighting would refit the same
            continue
        # Trajectory to input polyline (the samples), input vertices to the curve (the fit).
        window = 1
        u_samples = geometry.u_of_s(np.clip(s, 0.0, geometry.length))
        chords = row_norms(np.diff(poses[:, :3], axis=0))
        u_in = np.concatenate([[0.0], np.cumsum(chords)]) / chords.sum()
        sample_deviation = float(polyline_distance(positions, u_samples, poses[:, :3], u_in,
                                                   window).max())
        deviation = max(sample_deviation, geometry.deviation)
        if deviation > geometry.allowance:
            failures.append(f'fit {attempt}: sampled deviation {deviation:.3g} m')
            weights = _reweighted(weights, geometry.vertex_distances, geometry.allowance)
            continue
        speed = row_norms(velocities)
        spraying = ((np.abs(speed - limits.spray_speed) <= SPRAY_SPEED_BAND * limits.spray_speed)
                    & (s >= geometry.spray_start - 1e-9) & (s <= geometry.spray_end + 1e-9))

        return Trajectory(
            t=times, positions=positions, directions=directions, velocities=velocities,
            accelerations=accelerations, angular_velocities=omegas, arc_length=s,
            spraying=spraying, duration=float(duration), path_length=geometry.length,
            max_speed=measured[0], max_acceleration=measured[1], max_jerk=measured[2],
            max_angular_velocity=measured[3], max_angular_acceleration=measured[4],
            max_deviation=deviation, limits=limits, replans=replans,
            _evaluate=_Evaluator(geometry, phases, duration)), localisable
    error = RetimeError('no trajectory within the limits: ' + '; '.join(failures))
    error.retry_locally = any_too_long and localisable
    raise error


__all__ = ['RetimeError', 'RetimeLimits', 'Trajectory', 'retime_path', 'SPRAY_SPEED_BAND',
           'sprayed_length']
