"""
Retiming steps 2-3: speed caps, zones of constant cap, and the 1-DoF ruckig plan of ``s(t)``.

:func:`plan_s` plans the arc length over time zone by zone on a fitted
:class:`~foldpath_ros.execution.geometry.Geometry`; see :mod:`foldpath_ros.execution.retime`
for the method and the Cartesian bounds it keeps.
"""
import math

from foldpath_ros.execution.limits import RetimeError
import numpy as np
from ruckig import InputParameter, Result, Ruckig, RuckigError
from ruckig import Trajectory as RuckigTrajectory

# Budget fractions of the pointwise speed caps (the rest is left to tangential ramps).
LATERAL_ACCELERATION_FRACTION = 0.8
# The share of max_jerk the path's own third derivative may take at the capped speed
# (|p'''| v^3); the rest is the ramps'. 0.4, not 0.7 (issue 12, twelfth session,
# `python bench/bench_spray_band.py --pred PRED --smoothing 0.0025 --jerk-fraction
# 0.7,0.5,0.4`, 10 training parts per category, coverage on 5): a lower cruise cap on wobbly
# stretches leaves the ramps the jerk to get back to the spray speed, so the gun stays in its
# band longer. Coverage 0.7 -> 0.4: network cuboids 92.8 -> 96.0 %, shelves 70.0 -> 77.5,
# containers 83.9 -> 86.0; the expert's paths as a perfect prediction 95.8 -> 98.9, 92.5 ->
# 98.4, 97.9 -> 99.3; the expert's cell time +2.4 / +3.5 / +3.3 %.
GEOMETRIC_JERK_FRACTION = 0.4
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


# --------------------------------------------------------------------------------------------
# 1-D planning along s


def _safe_ratio(numerator, denominator):
    """Return ``numerator / denominator`` with ``inf`` where the denominator is ~0."""
    out = np.full(np.shape(denominator), np.inf)
    np.divide(numerator, denominator, out=out, where=denominator > 1e-12)
    return out


def speed_caps(geometry, planning):
    """Return the pointwise speed cap (m/s) on the dense grid, ``(G,)``."""
    speed, accel, jerk, omega, alpha = planning
    cap = np.full(len(geometry.s), speed)
    cap = np.minimum(cap, np.sqrt(_safe_ratio(LATERAL_ACCELERATION_FRACTION * accel,
                                              geometry.curvature)))
    cap = np.minimum(cap, np.cbrt(_safe_ratio(GEOMETRIC_JERK_FRACTION * jerk, geometry.third)))
    cap = np.minimum(cap, _safe_ratio(ANGULAR_VELOCITY_FRACTION * omega, geometry.turn))
    cap = np.minimum(cap, np.sqrt(_safe_ratio(ANGULAR_ACCELERATION_FRACTION * alpha,
                                              geometry.turn_rate)))
    if geometry.local_cap is not None:
        cap = np.minimum(cap, geometry.local_cap)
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
    cap = speed_caps(geometry, planning)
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


def plan_s(geometry, planning, max_duration=math.inf):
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
        at_s, at_v, at_a = evaluate_phases(phases, duration, times)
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


def evaluate_phases(phases, duration, times):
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
