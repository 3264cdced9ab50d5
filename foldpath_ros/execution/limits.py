"""
The retimer's inputs and output: :class:`RetimeLimits`, :class:`Trajectory`, path validation.

The method is described in :mod:`foldpath_ros.execution.retime`; this module holds what a
caller hands it (the limits, validated on construction, and the path, validated by
:func:`validated_poses`) and what it returns.
"""
from dataclasses import dataclass, field
import math

from foldpath_ros.checks import setting, validate
import numpy as np

# Positions closer than this (m) to the previous kept pose are merged into it.
DUPLICATE_DISTANCE = 1e-6
# Paths shorter than this (m) are refused.
MIN_PATH_LENGTH = 1e-4
# Input directions must have a norm within this of 1.
UNIT_TOLERANCE = 1e-3
# Consecutive input directions turning more than this (rad) are refused as a flip, with a
# reason that contains FLIP_REASON (the planner splits such a path there instead).
MAX_DIRECTION_STEP = math.radians(135.0)
FLIP_REASON = 'spray direction turns'


class RetimeError(ValueError):
    """A path that cannot be retimed within the limits (or whose fit degenerated)."""


#: ``position_smoothing`` (m) for network paths: the planner's default and the coverage
#: scoring's for predictions. Issue 12, twelfth session: ``python bench/bench_spray_band.py``
#: on the training split (20 parts per category, coverage on 10) at 0 / 1.5 / 2.5 / 4 / 6 mm:
#: coverage 86.9 / 88.6 / 90.1 / 89.3 / 87.9 % (cuboids), 91.3 / 95.8 / 95.9 / 96.0 / 96.1
#: (windows), 69.6 / 75.4 / 74.3 / 78.7 / 76.5 (shelves), 81.3 / 85.6 / 87.3 / 87.4 / 87.7
#: (containers); 2.5 mm is the knee in three of four, and keeps the accepted deviation at
#: 12.5 mm (``max_deviation`` + 3 standard deviations), a twelfth of the spray fan. A perfect
#: prediction (the expert's paths at 384 even poses) pays for it: 98.1 / 99.9 / 99.0 / 99.1 %
#: without, 95.8 / 99.7 / 93.3 / 98.0 % with (at the jerk split of the time, 0.7; with
#: ``zones.GEOMETRIC_JERK_FRACTION`` 0.4: 98.9 / - / 98.4 / 99.3 % with, windows not
#: measured); rerun the bench as the model gets better.
NETWORK_POSITION_SMOOTHING = 0.0025


@dataclass(frozen=True)
class RetimeLimits:
    """
    Limits and settings for :func:`retime_path` (SI units), validated on construction.

    The defaults suit an industrial spray gun on a 6-axis arm: 0.3 m/s spray speed (typical
    for air spray guns, 0.2-0.5 m/s), 2 m/s^2 and 20 m/s^3 at the TCP (well inside what the
    arm delivers, gentle enough for a uniform film), 3 rad/s and 30 rad/s^2 for the spray
    direction, and a 4 ms controller period (ABB EGM, KUKA RSI). Each field's description and
    range (:func:`foldpath_ros.checks.setting`) is also what the planner node declares.
    """

    # Also the overall speed limit.
    spray_speed: float = setting(0.3, 'Constant TCP speed while spraying (m/s)', 0.001, 5.0)
    # Of the deposition point.
    max_acceleration: float = setting(2.0, 'TCP acceleration limit (m/s^2)', 0.001, 100.0)
    max_jerk: float = setting(20.0, 'TCP jerk limit (m/s^3)', 0.001, 10000.0)
    max_angular_velocity: float = setting(3.0, 'Spray direction rate limit (rad/s)',
                                          0.001, 100.0)
    max_angular_acceleration: float = setting(
        30.0, 'Spray direction acceleration limit (rad/s^2)', 0.001, 10000.0)
    # The robot controller's period.
    control_period: float = setting(0.004, 'Sample period of the retimed trajectories (s)',
                                    0.001, 1.0)
    # Not sprayed, so that ramps happen off the part.
    overtravel: float = setting(0.0, 'Straight extension along each end tangent (m)', 0.0)
    # The level smoothed is the smaller of this and the level estimated from the path
    # itself. 0: interpolate the poses.
    position_noise: float = setting(
        0.5e-3, 'Largest noise of the input deposition points that is smoothed away (m, '
        'standard deviation per coordinate)', 0.0)
    direction_noise: float = setting(
        math.radians(1.0), 'Largest noise of the input spray directions that is smoothed '
        'away (rad, standard deviation per component)', 0.0)
    # At least this much smoothing, however clean the path looks: a network path's passes
    # wobble by 1-3 mm over centimetres, smooth enough that the noise estimate misses it, and
    # that wobble's third derivative alone caps the speed below the spraying band.
    position_smoothing: float = setting(
        0.0, 'Smoothing applied to the deposition points even where the path looks clean '
        '(m, standard deviation per coordinate; 0: only the estimated noise)', 0.0, 0.02)
    # Noisy vertices lie off the true path themselves, hence the 3 standard deviations.
    max_deviation: float = setting(
        5e-3, 'Largest accepted distance between the trajectory and the input polyline, '
        'beyond 3 standard deviations of the pose noise the smoothing removes (m)',
        positive=True)

    def __post_init__(self):
        """Validate every field; raise ValueError naming the field."""
        validate(self, 'RetimeLimits.')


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


def validated_poses(path):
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
        raise ValueError(f'path row {row}: {FLIP_REASON} {angle:.0f} deg from the '
                         f'previous pose (more than {math.degrees(MAX_DIRECTION_STEP):.0f})')
    return poses, length


def _end_tangent(positions, length):
    """Return the unit tangent leaving ``positions[0]`` along a chord of up to 20 mm."""
    distances = np.linalg.norm(positions - positions[0], axis=1)  # (M,)
    reach = min(0.25 * length, 0.02)
    far = np.flatnonzero(distances >= reach)
    chord = positions[far[0] if len(far) else -1] - positions[0]
    return chord / np.linalg.norm(chord)


def with_overtravel(poses, length, overtravel):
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
