"""Tests for foldpath_ros.execution.retime: limits, straight line, rasters, random paths, input."""

import math

from foldpath_ros.execution import retime_path, RetimeError, RetimeLimits, SPRAY_SPEED_BAND
from foldpath_ros.execution.retime import sprayed_length
from hypothesis import example, given, HealthCheck, settings, strategies as st
import numpy as np
import pytest

DOWN = np.array([0.0, 0.0, -1.0])


def straight_path(start, end, count, direction=DOWN):
    """Return a straight path ``(count, 6)`` from ``start`` to ``end`` (m)."""
    s = np.linspace(0.0, 1.0, count)[:, None]
    positions = (1 - s) * np.asarray(start, float) + s * np.asarray(end, float)
    return np.concatenate([positions, np.tile(direction, (count, 1))], axis=1)


def raster_path(passes, width, pitch, spacing):
    """
    Raster of ``passes`` straight passes of ``width`` (m) along x, ``pitch`` apart in y.

    Consecutive passes are joined by semicircular U-turns of diameter ``pitch`` beyond the
    pass ends; poses every ``spacing`` m of arc length (the last pose ends the last pass).
    """
    radius = pitch / 2
    piece = width + math.pi * radius
    total = passes * width + (passes - 1) * math.pi * radius
    rows = []
    for s in np.append(np.arange(0.0, total, spacing), total):
        index = min(int(s // piece), passes - 1)
        along = s - index * piece
        forward = index % 2 == 0
        y = index * pitch
        if along <= width or index == passes - 1:
            along = min(along, width)
            x = along if forward else width - along
            rows.append((x, y, 0.0))
        else:
            angle = (along - width) / radius
            x = width + radius * math.sin(angle) if forward else -radius * math.sin(angle)
            rows.append((x, y + radius - radius * math.cos(angle), 0.0))
    positions = np.asarray(rows)
    return np.concatenate([positions, np.tile(DOWN, (len(positions), 1))], axis=1)


def sampled_maxima(trajectory):
    """Independent finite-difference maxima of a trajectory's samples."""
    dt = trajectory.limits.control_period
    x = trajectory.positions
    d1 = np.diff(x, axis=0) / dt
    d2 = np.diff(x, 2, axis=0) / dt ** 2
    d3 = np.diff(x, 3, axis=0) / dt ** 3
    cosines = np.clip(np.einsum('ij,ij->i', trajectory.directions[1:],
                                trajectory.directions[:-1]), -1.0, 1.0)
    omega = np.arccos(cosines) / dt
    alpha = np.abs(np.diff(omega)) / dt
    return {
        'speed': np.linalg.norm(d1, axis=1).max(),
        'acceleration': np.linalg.norm(d2, axis=1).max(),
        'jerk': np.linalg.norm(d3, axis=1).max(),
        'angular_velocity': omega.max(initial=0.0),
        'angular_acceleration': alpha.max(initial=0.0),
    }


def assert_within_limits(trajectory, limits):
    """Check a trajectory's samples against ``limits`` independently of the module."""
    assert np.all(np.isfinite(trajectory.positions))
    assert np.all(np.isfinite(trajectory.directions))
    np.testing.assert_allclose(np.linalg.norm(trajectory.directions, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(trajectory.t), limits.control_period, rtol=1e-9)
    measured = sampled_maxima(trajectory)
    allowed = {
        'speed': limits.spray_speed, 'acceleration': limits.max_acceleration,
        'jerk': limits.max_jerk, 'angular_velocity': limits.max_angular_velocity,
        # The scalar rate of the angle is a lower bound of |alpha|; still must hold.
        'angular_acceleration': limits.max_angular_acceleration,
    }
    for name, value in measured.items():
        assert value <= allowed[name] * (1 + 1e-4), (name, value, allowed[name])
    assert trajectory.max_speed <= limits.spray_speed * (1 + 1e-4)
    assert trajectory.max_acceleration <= limits.max_acceleration * (1 + 1e-4)
    assert trajectory.max_jerk <= limits.max_jerk * (1 + 1e-4)
    assert trajectory.max_angular_velocity <= limits.max_angular_velocity * (1 + 1e-4)
    assert trajectory.max_angular_acceleration <= limits.max_angular_acceleration * (1 + 1e-4)
    # The module's own maxima are at least the independent ones (it reports, not hides).
    assert trajectory.max_jerk >= measured['jerk'] * (1 - 1e-9)
    assert trajectory.max_acceleration >= measured['acceleration'] * (1 - 1e-9)
    # Starts and ends at rest.
    assert np.linalg.norm(trajectory.velocities[0]) < 1e-9
    assert np.linalg.norm(trajectory.velocities[-1]) < 1e-9


def ramp_time(speed, accel, jerk):
    """Rest-to-speed time (s) of a jerk-limited ramp with zero end accelerations."""
    if speed >= accel * accel / jerk:
        return speed / accel + accel / jerk
    return 2.0 * math.sqrt(speed / jerk)


# ------------------------------------------------------------------------------------------
# Limits


def test_default_limits_are_valid_and_documented_values():
    limits = RetimeLimits()
    assert limits.spray_speed == 0.3
    assert limits.max_acceleration == 2.0
    assert limits.max_jerk == 20.0
    assert limits.overtravel == 0.0


@pytest.mark.parametrize('name', ['spray_speed', 'max_acceleration', 'max_jerk',
                                  'max_angular_velocity', 'max_angular_acceleration',
                                  'control_period', 'max_deviation'])
@pytest.mark.parametrize('value', [0.0, -1.0, math.nan, math.inf, True, '0.3'])
def test_limits_reject_non_positive_or_non_finite(name, value):
    with pytest.raises(ValueError, match=name):
        RetimeLimits(**{name: value})


@pytest.mark.parametrize('name', ['overtravel', 'position_noise', 'direction_noise',
                                  'position_smoothing'])
def test_limits_reject_negative_extras(name):
    with pytest.raises(ValueError, match=name):
        RetimeLimits(**{name: -0.01})
    RetimeLimits(**{name: 0.0})


# ------------------------------------------------------------------------------------------
# Straight line


@pytest.mark.parametrize('accel, jerk', [(2.0, 20.0), (4.0, 20.0)])
def test_straight_line_cruises_at_spray_speed_with_analytic_duration(accel, jerk):
    limits = RetimeLimits(max_acceleration=accel, max_jerk=jerk)
    start, end = np.array([0.1, -0.2, 0.3]), np.array([0.7, 0.4, 0.6])
    length = float(np.linalg.norm(end - start))
    trajectory = retime_path(straight_path(start, end, 40), limits)
    ramp = ramp_time(limits.spray_speed, accel, jerk)
    expected = length / limits.spray_speed + ramp
    assert abs(trajectory.duration - expected) <= 0.01 * expected
    assert abs(trajectory.duration - expected) <= 1e-6 * expected  # in fact exact
    # Cruise: between the ramps the sampled speed is exactly the spray speed.
    speed = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1) / limits.control_period
    middle = (trajectory.t[:-1] > ramp + 0.01) & (trajectory.t[1:] < expected - ramp - 0.01)
    assert middle.sum() > 100
    np.testing.assert_allclose(speed[middle], limits.spray_speed, rtol=1e-6)
    assert trajectory.spraying[1:][middle].all()
    assert not trajectory.spraying[0] and not trajectory.spraying[-1]
    # Ends at rest, exactly at the path's ends.
    np.testing.assert_allclose(trajectory.positions[0], start, atol=1e-9)
    np.testing.assert_allclose(trajectory.positions[-1], end, atol=1e-9)
    np.testing.assert_allclose(trajectory.at(trajectory.duration)[:3], end, atol=1e-9)
    assert_within_limits(trajectory, limits)
    assert trajectory.max_deviation < 1e-6


def test_at_evaluates_the_samples_and_clamps():
    limits = RetimeLimits()
    trajectory = retime_path(raster_path(2, 0.3, 0.025, 0.01), limits)
    np.testing.assert_allclose(trajectory.at(trajectory.t), trajectory.poses, atol=1e-9)
    middle = trajectory.at(0.5 * trajectory.duration)
    assert middle.shape == (6,)
    assert abs(np.linalg.norm(middle[3:]) - 1.0) < 1e-12
    np.testing.assert_allclose(trajectory.at(-1.0), trajectory.poses[0], atol=1e-12)
    np.testing.assert_allclose(trajectory.at(1e6), trajectory.at(trajectory.duration))
    assert trajectory.at(np.zeros((2, 3))).shape == (2, 3, 6)
    with pytest.raises(ValueError, match='finite'):
        trajectory.at(math.nan)


def test_overtravel_moves_the_ramps_off_the_path():
    limits = RetimeLimits(overtravel=0.05)
    start, end = np.zeros(3), np.array([0.5, 0.0, 0.0])
    trajectory = retime_path(straight_path(start, end, 30), limits)
    x = trajectory.positions[:, 0]
    assert x.min() == pytest.approx(-0.05, abs=1e-6)
    assert x.max() == pytest.approx(0.55, abs=1e-6)
    # The 37.5 mm ramps fit in the 50 mm extensions: all of the input line is sprayed at
    # the spray speed, none of the extensions is.
    on_path = (x >= 0.0) & (x <= 0.5)
    assert trajectory.spraying[on_path].all()
    assert not trajectory.spraying[~on_path].any()
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    np.testing.assert_allclose(speed[on_path], limits.spray_speed, rtol=1e-6)
    assert_within_limits(trajectory, limits)


# ------------------------------------------------------------------------------------------
# Rasters


PASSES, WIDTH, PITCH = 4, 1.5, 0.025


def pass_mask(positions):
    """Return which samples lie on the straight passes, and their pass index."""
    index = np.rint(positions[:, 1] / PITCH)
    on = (positions[:, 0] >= 0.0) & (positions[:, 0] <= WIDTH) & (index >= 0) & (
        index < PASSES) & (np.abs(positions[:, 1] - index * PITCH) < 0.25 * PITCH)
    return on, index


def length_fraction(positions, selected, within):
    """Fraction of the sampled arc length of ``selected`` samples that is also ``within``."""
    steps = np.append(np.linalg.norm(np.diff(positions, axis=0), axis=1), 0.0)
    return (steps * (selected & within)).sum() / (steps * selected).sum()


def test_raster_fraction_bound_is_achievable():
    # The test below is meaningful: physics allows > 90 % spraying on these passes. Each
    # pass end must ramp from the band's edge down to the U-turn's steady speed, at most
    # min(sqrt(a kappa^-1), (j kappa^-2)^(1/3)) on the 12.5 mm radius.
    limits = RetimeLimits()
    kappa = 2.0 / PITCH
    turn_speed = min(math.sqrt(limits.max_acceleration / kappa),
                     (limits.max_jerk / kappa ** 2) ** (1 / 3))
    band = (1 - SPRAY_SPEED_BAND) * limits.spray_speed
    change = band - turn_speed
    ramp = (2 * math.sqrt(change / limits.max_jerk) if change < limits.max_acceleration ** 2
            / limits.max_jerk else change / limits.max_acceleration
            + limits.max_acceleration / limits.max_jerk)
    ramp_length = 0.5 * (band + turn_speed) * ramp
    best = 1 - (2 * (PASSES - 1) * ramp_length) / (PASSES * WIDTH)
    assert 0.9 < best < 0.97


def test_raster_with_u_turns_keeps_limits_path_and_spray_speed():
    limits = RetimeLimits()
    trajectory = retime_path(raster_path(PASSES, WIDTH, PITCH, 0.01), limits)
    assert_within_limits(trajectory, limits)
    positions = trajectory.positions
    on, index = pass_mask(positions)
    # Within 1 mm of the straight passes.
    off_line = np.hypot(positions[on, 1] - index[on] * PITCH, positions[on, 2])
    assert off_line.max() < 1e-3
    assert length_fraction(positions, on, trajectory.spraying) >= 0.9
    # Every U-turn is slowed: the speed at the apex is at most the curvature bound.
    apex = positions[:, 0] > WIDTH + 0.5 * PITCH - 1e-3
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    assert apex.any()
    assert speed[apex].max() <= math.sqrt(limits.max_acceleration * PITCH / 2)
    assert trajectory.max_deviation < limits.max_deviation


def test_noisy_raster_keeps_limits_and_spray_speed():
    limits = RetimeLimits()
    generator = np.random.default_rng(7)
    path = raster_path(PASSES, WIDTH, PITCH, 0.01)
    path[:, :3] += generator.normal(0.0, 0.5e-3, (len(path), 3))
    path[:, 3:] += generator.normal(0.0, math.radians(1.0), (len(path), 3))
    path[:, 3:] /= np.linalg.norm(path[:, 3:], axis=1, keepdims=True)
    trajectory = retime_path(path, limits)
    assert_within_limits(trajectory, limits)
    on, _ = pass_mask(trajectory.positions)
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    in_band = np.abs(speed - limits.spray_speed) <= SPRAY_SPEED_BAND * limits.spray_speed
    assert length_fraction(trajectory.positions, on, in_band) >= 0.9
    assert length_fraction(trajectory.positions, on, trajectory.spraying) >= 0.9


def test_position_smoothing_straightens_a_wobbling_raster_within_its_allowance():
    # A network raster's passes wobble by a millimetre in the face's plane over centimetres:
    # smooth enough that the noise estimate sees nothing, yet its third derivative at the
    # spray speed is jerk (|p'''| v^3 = 1 mm (2 pi / 6 cm)^3 (0.3 m/s)^3 ~ 31 m/s^3 > 20).
    path = raster_path(PASSES, WIDTH, PITCH, 0.004)
    on_pass = (path[:, 0] >= 0.0) & (path[:, 0] <= WIDTH)
    x = path[on_pass, 0]
    path[on_pass, 1] += 1e-3 * np.sin(2 * math.pi * x / 0.06) * np.sin(math.pi * x / WIDTH)
    sprayed = {}
    for smoothing in (0.0, 2.5e-3):
        limits = RetimeLimits(position_smoothing=smoothing)
        trajectory = retime_path(path, limits)
        assert_within_limits(trajectory, limits)
        assert trajectory.max_deviation <= limits.max_deviation + 3 * smoothing + 1e-9
        on, _ = pass_mask(trajectory.positions)
        sprayed[smoothing] = length_fraction(trajectory.positions, on, trajectory.spraying)
    assert sprayed[0.0] < 0.3  # the gun fires on a few stretches between the wobbles
    assert sprayed[2.5e-3] >= 0.9  # as on the clean raster
    # A clean raster loses nothing to the smoothing.
    clean = retime_path(raster_path(PASSES, WIDTH, PITCH, 0.004),
                        RetimeLimits(position_smoothing=2.5e-3))
    on, _ = pass_mask(clean.positions)
    assert length_fraction(clean.positions, on, clean.spraying) >= 0.9


def test_spraying_flag_is_the_speed_band():
    limits = RetimeLimits()
    trajectory = retime_path(raster_path(2, 0.4, PITCH, 0.01), limits)
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    in_band = np.abs(speed - limits.spray_speed) <= SPRAY_SPEED_BAND * limits.spray_speed
    np.testing.assert_array_equal(trajectory.spraying, in_band)
    assert trajectory.spraying.any() and not trajectory.spraying.all()


def test_turning_spray_direction_respects_angular_limits():
    # A quarter circle of 50 mm radius whose spray direction turns 90 degrees with it.
    angles = np.linspace(0.0, math.pi / 2, 40)
    positions = np.stack([0.05 * np.cos(angles), 0.05 * np.sin(angles), 0 * angles], axis=1)
    directions = np.stack([-np.cos(angles), -np.sin(angles), 0 * angles], axis=1)
    limits = RetimeLimits(max_angular_velocity=1.0, max_angular_acceleration=5.0)
    trajectory = retime_path(np.concatenate([positions, directions], axis=1), limits)
    assert_within_limits(trajectory, limits)
    assert trajectory.max_angular_velocity > 0.5  # the limit binds, not idles
    # The direction follows the input: radial, inward.
    radial = -trajectory.positions / np.linalg.norm(trajectory.positions, axis=1,
                                                    keepdims=True)
    assert np.einsum('ij,ij->i', radial, trajectory.directions).min() > math.cos(
        math.radians(2))


# ------------------------------------------------------------------------------------------
# Random paths


def random_path(generator, count, largest_bend, largest_turn, shortest, longest):
    """
    Return a random spray-like path of ``count`` poses.

    Steps of ``shortest``..``longest`` m whose heading bends by up to ``largest_bend`` rad a
    step; spray directions turning by up to ``largest_turn`` rad a step.
    """
    def rotated(vector, largest):
        axis = np.cross(vector, generator.normal(size=3))
        axis /= np.linalg.norm(axis)
        angle = generator.uniform(0.0, largest)
        return math.cos(angle) * vector + math.sin(angle) * axis

    heading = generator.normal(size=3)
    heading /= np.linalg.norm(heading)
    direction = generator.normal(size=3)
    direction /= np.linalg.norm(direction)
    positions, directions = [np.zeros(3)], [direction]
    for _ in range(count - 1):
        heading = rotated(heading, largest_bend)
        positions.append(positions[-1] + heading * generator.uniform(shortest, longest))
        directions.append(rotated(directions[-1], largest_turn))
    return np.concatenate([np.asarray(positions), np.asarray(directions)], axis=1)


# Hypothesis found this one: a slow, sharp turn of the spray direction, where the arc-length
# map's slope is 4 % off inside one grid interval; the sampled angular acceleration was
# 31.9 rad/s^2 while the rates at the samples said 28.8.
SLOW_SHARP_TURN = np.array([
    [0, 0, 0, -0.0901676617, -0.984286057, -0.151824736],
    [-0.00134803238, -0.00330762567, -0.00629645963, -0.0716296809, -0.989116253, 0.128523253],
    [-0.000210950503, -0.0117559654, -0.0258124604, -0.0608103794, -0.949646201, -0.30736654],
    [-0.00531786222, -0.0162510247, -0.037267705, -0.0222737197, -0.91748913, 0.397136723],
    [-0.0218887365, -0.0423015814, -0.0253865534, -0.236210607, -0.965828023, -0.106680738],
    [-0.0476705656, -0.0498920297, -0.000897390699, -0.354428074, -0.934181033, 0.0410674866],
    [-0.0660830738, -0.077191892, -0.0194119422, -0.135643748, -0.984761956, -0.108833195],
    [-0.0752232309, -0.0876019611, -0.0316101915, -0.168620552, -0.981623885, 0.0893401196],
    [-0.0861093854, -0.0715764844, -0.0533498852, -0.696232019, -0.702923934, 0.145461055],
    [-0.0725219405, -0.0692947023, -0.0604062961, -0.779034658, -0.624229665, 0.0586713492],
    [-0.0764986578, -0.0672451126, -0.0543099323, -0.280153681, -0.778751099, 0.561302629],
    [-0.0900803582, -0.0582403507, -0.0609886952, -0.298802988, -0.697087851, 0.651755554],
    [-0.0915306299, -0.0584095995, -0.0615229572, 0.109195282, -0.977952813, 0.178001928],
    [-0.0865016499, -0.0778294116, -0.045012189, 0.0239406532, -0.993962518, -0.107076408],
    [-0.110599737, -0.0680308592, -0.0193142172, 0.307329692, -0.809712161, -0.49991467],
    [-0.119767461, -0.0911196683, -0.00170972255, -0.120634298, -0.972574268, -0.198863419],
    [-0.116275204, -0.0618121921, 0.0236358068, 0.485113569, -0.864340178, 0.132592922],
    [-0.112660918, -0.0324715604, 0.0444685489, 0.269328926, -0.960052515, 0.0759018932],
    [-0.111536578, -0.0282683124, 0.0452424847, 0.497610775, -0.867372272, 0.0069899003],
    [-0.0950760278, -0.00672817006, 0.0454907411, 0.0904816125, -0.85523844, -0.510274719],
    [-0.098587321, -0.00264334792, 0.0550343036, -0.425819904, -0.461757467, -0.778111464],
])


@st.composite
def random_paths(draw):
    """Random paths: 2-40 poses, 1-40 mm steps, bends and direction turns up to 150/45 deg."""
    generator = np.random.default_rng(draw(st.integers(0, 2 ** 32 - 1)))
    return random_path(generator, draw(st.integers(2, 40)),
                       math.radians(draw(st.sampled_from([0.0, 10.0, 40.0, 150.0]))),
                       math.radians(draw(st.sampled_from([0.0, 5.0, 45.0]))),
                       1e-3, draw(st.sampled_from([2e-3, 1e-2, 4e-2])))


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=random_paths(), speed=st.sampled_from([0.1, 0.3, 0.6]),
       overtravel=st.sampled_from([0.0, 0.02]))
@example(path=SLOW_SHARP_TURN, speed=0.3, overtravel=0.0)
def test_random_paths_never_give_a_violating_or_non_finite_trajectory(path, speed, overtravel):
    limits = RetimeLimits(spray_speed=speed, overtravel=overtravel)
    try:
        trajectory = retime_path(path, limits)
    except RetimeError:
        return  # refusing is allowed; returning a violating trajectory is not
    assert_within_limits(trajectory, limits)
    # Beyond max_deviation only the share of the (at most position_noise) noise smoothed away.
    assert trajectory.max_deviation <= limits.max_deviation + 3 * limits.position_noise
    assert np.isfinite(trajectory.duration) and trajectory.duration > 0


def test_spray_like_random_paths_are_retimed():
    # Paths bending up to 20 degrees every 5-15 mm (a radius of ~15 mm and up): all retimed.
    generator = np.random.default_rng(11)
    limits = RetimeLimits()
    for _ in range(10):
        path = random_path(generator, 60, math.radians(20.0), math.radians(3.0), 5e-3, 1.5e-2)
        trajectory = retime_path(path, limits)
        assert_within_limits(trajectory, limits)
        assert trajectory.max_deviation <= limits.max_deviation + 3 * limits.position_noise


@pytest.mark.timeout(60)
def test_jumbled_points_are_refused_not_hung_on():
    # 200 poses scattered in a 1 m cube: sharp corners everywhere, a trajectory of hours.
    generator = np.random.default_rng(2)
    path = np.concatenate([generator.uniform(-0.5, 0.5, (200, 3)), np.tile(DOWN, (200, 1))],
                          axis=1)
    with pytest.raises(RetimeError, match='would last'):
        retime_path(path, RetimeLimits())


def test_impossible_deviation_raises_retime_error():
    # An arc's interpolating spline leaves its chords by the sagitta, more than 1 nm.
    angles = np.linspace(0.0, math.pi, 12)
    positions = np.stack([0.1 * np.cos(angles), 0.1 * np.sin(angles), 0 * angles], axis=1)
    path = np.concatenate([positions, np.tile(DOWN, (12, 1))], axis=1)
    with pytest.raises(RetimeError, match='deviation'):
        retime_path(path, RetimeLimits(max_deviation=1e-9))
    assert issubclass(RetimeError, ValueError)


# ------------------------------------------------------------------------------------------
# Bad input


def bad(path, match):
    with pytest.raises(ValueError, match=match):
        retime_path(path, RetimeLimits())


def test_bad_shapes_and_counts():
    bad(np.zeros((5, 3)), r'shape \(T, 6\)')
    bad(np.zeros(6), r'shape \(T, 6\)')
    bad(straight_path([0, 0, 0], [1, 0, 0], 1), 'at least 2 poses')
    bad([['a'] * 6] * 3, 'array of numbers')


def test_fewer_than_two_distinct_poses_or_zero_length():
    same = straight_path([0.2, 0.1, 0], [0.2, 0.1, 0], 10)
    bad(same, 'fewer than 2 distinct')
    tiny = straight_path([0, 0, 0], [5e-5, 0, 0], 3)
    bad(tiny, 'path length')


def test_non_finite_values_name_the_row():
    path = straight_path([0, 0, 0], [1, 0, 0], 10)
    path[4, 1] = math.nan
    bad(path, 'row 4 is not finite')
    path[4, 1] = math.inf
    bad(path, 'row 4 is not finite')


def test_zero_or_non_unit_directions_name_the_row():
    path = straight_path([0, 0, 0], [1, 0, 0], 10)
    path[3, 3:] = 0.0
    bad(path, 'row 3: spray direction .* is zero')
    path = straight_path([0, 0, 0], [1, 0, 0], 10)
    path[6, 3:] = [0.0, 0.0, -2.0]
    bad(path, 'row 6: spray direction .* not a unit vector')


def test_direction_flip_is_refused():
    path = straight_path([0, 0, 0], [1, 0, 0], 10)
    path[5:, 3:] = -DOWN
    bad(path, 'row 5: spray direction turns 180 deg')


def test_limits_must_be_retime_limits():
    with pytest.raises(ValueError, match='RetimeLimits'):
        retime_path(straight_path([0, 0, 0], [1, 0, 0], 10), {'spray_speed': 0.3})


def test_consecutive_duplicates_are_merged():
    path = straight_path([0, 0, 0], [0.5, 0, 0], 11)
    doubled = np.repeat(path, 2, axis=0)
    one = retime_path(path, RetimeLimits())
    two = retime_path(doubled, RetimeLimits())
    assert two.duration == pytest.approx(one.duration, rel=1e-9)


def test_a_kink_the_grid_misses_slows_the_gun_there_only(monkeypatch, saved_path):
    # A real network path: the shipped shelves model's 19 m outer-back raster of one test part
    # (384 poses, low-pass filtered and surface-snapped as the coverage scoring retimes it;
    # test/fixtures/README.md). One bend near s = 14.6 m is sharper than the arc-length grid
    # resolves, so the first plan breaks the acceleration and jerk limits there (8.5 m/s^2,
    # 629 m/s^3). Scaling the limits down for the whole path made it a 25-minute crawl, over
    # MAX_SAMPLES: the raster was dropped and its panel went unpainted. The retry with local
    # speed caps slows the gun around the bends instead.
    from foldpath_ros.execution import retime

    path = saved_path('shelves_outer_back_raster')
    limits = RetimeLimits(position_smoothing=0.0025, max_deviation=0.02)
    trajectory = retime_path(path, limits)
    assert_within_limits(trajectory, limits)
    length = trajectory.path_length
    assert length > 18.0
    # about the time of the raster at spray speed, not hours; most of it sprayed
    assert trajectory.duration < 2.5 * length / limits.spray_speed
    assert trajectory.replans > 0
    monkeypatch.setattr(retime, 'MAX_LOCAL_ROUNDS', 0)
    with pytest.raises(RetimeError, match='would last'):
        retime_path(path, limits)


def test_a_raster_scaled_to_a_crawl_is_planned_with_local_caps(monkeypatch, saved_path):
    # A real network path: the twenty-sixth session's shelves model's 10.8 m back-wall raster
    # of test part shelves_0000489 (test/fixtures/README.md). Its first plan breaks a limit at
    # a few bends; scaled down for the whole path, it fitted MAX_SAMPLES as a 615 s crawl
    # whose speed never reached the spraying band: retimed, published, and painting nothing
    # (the part's coverage 86 -> 73 %). Local caps slow it only at the bends.
    from foldpath_ros.execution import retime

    path = saved_path('shelves_back_raster_crawl')
    limits = RetimeLimits(position_smoothing=0.0025)
    trajectory = retime_path(path, limits)
    assert_within_limits(trajectory, limits)
    length = trajectory.path_length
    assert length > 10.0
    assert sprayed_length(trajectory) > 0.7 * length
    assert trajectory.duration < 2.5 * length / limits.spray_speed
    monkeypatch.setattr(retime, 'MAX_LOCAL_ROUNDS', 0)
    crawl = retime_path(path, limits)  # the plan it replaced: within the limits, unsprayed
    assert_within_limits(crawl, limits)
    assert crawl.replans > 0 and sprayed_length(crawl) == 0.0
    assert crawl.duration > 10 * trajectory.duration


def test_sprayed_length_counts_the_spraying_stretches_only():
    trajectory = retime_path(straight_path([0, 0, 0], [1, 0, 0], 20), RetimeLimits())
    fired = sprayed_length(trajectory)
    # a straight 1 m pass: at rest at both ends, so the ramps do not spray
    assert 0.8 < fired < 1.0
    trajectory.spraying[:] = False
    assert sprayed_length(trajectory) == 0.0


def test_a_raster_the_relaxed_retry_refuses_gets_a_last_resort(saved_path):
    # A real network path: the shipped shelves model's 18 m outer-back raster of one test part
    # (384 poses, as the coverage scoring hands it to the retimer; test/fixtures/README.md).
    # Its U-turns are sampled a few centimetres apart: smoothed 3 cm, the fits still stray
    # 18-25 mm from it, over the relaxed retry's 10 mm, and refused, its panel (a fifth of the
    # part) went unpainted. The last resort, four times the 5 mm bound, retimes it. (Run
    # backwards it retimes as it comes; retime_many does not turn paths round.)
    from foldpath_ros.execution import retime_many
    from foldpath_ros.execution.parallel import relax_smoothing, relaxations
    from foldpath_ros.execution.path_filter import smooth_path

    path = saved_path('shelves_raster_last_resort')
    limits = RetimeLimits(position_smoothing=0.0025)
    sigma = relax_smoothing(0.015)
    (relaxed, _), (last, last_note) = relaxations(limits, sigma)
    assert relaxed.max_deviation == pytest.approx(2 * limits.max_deviation)
    assert last.max_deviation == pytest.approx(4 * limits.max_deviation)
    smoother = smooth_path(path, sigma)
    with pytest.raises(RetimeError):
        retime_path(path, limits)
    with pytest.raises(RetimeError):
        retime_path(smoother, relaxed)
    (outcome,) = retime_many([path], limits, relax_sigma=sigma)
    assert outcome.relaxed == last_note and 'last resort' in last_note
    assert_within_limits(outcome.trajectory, last)
    np.testing.assert_allclose(outcome.path, smoother)  # it follows the smoothed path
    # within the last resort's accepted deviation of it (the bound beyond 3 standard
    # deviations of the position smoothing: 27.5 mm), measured to its segments
    a, b = smoother[:-1, :3], smoother[1:, :3]
    points = outcome.trajectory.positions[::5]
    along = np.einsum('psk,sk->ps', points[:, None] - a[None], b - a) / np.sum((b - a) ** 2, 1)
    nearest = a[None] + np.clip(along, 0.0, 1.0)[..., None] * (b - a)[None]
    assert np.linalg.norm(points[:, None] - nearest, axis=2).min(axis=1).max() <= (
        last.max_deviation + 3 * last.position_smoothing + 1e-4)
    assert outcome.trajectory.path_length > 17.0
    assert outcome.trajectory.duration < 2.5 * outcome.trajectory.path_length / last.spray_speed
    assert np.mean(outcome.trajectory.spraying) > 0.5


def test_a_raster_refused_one_way_retimes_the_other_way_round(saved_path):
    # A real network raster (test/fixtures/README.md) whose fits break the deviation and jerk
    # limits run as predicted and pass run backwards (order_and_retime turns a refused path
    # round for this: test_planner's turned-round tests).
    from foldpath_ros.execution import retime_all

    path = saved_path('shelves_raster_one_way')
    limits = RetimeLimits(position_smoothing=0.0025)
    trajectories, skipped = retime_all([path], limits, fallback_deviation=0.0)
    assert skipped == 1 and not trajectories
    (trajectory,), skipped = retime_all([path[::-1].copy()], limits, fallback_deviation=0.0)
    assert skipped == 0
    assert_within_limits(trajectory, limits)
    np.testing.assert_allclose(trajectory.positions[0], path[-1, :3], atol=0.02)
    np.testing.assert_allclose(trajectory.positions[-1], path[0, :3], atol=0.02)
