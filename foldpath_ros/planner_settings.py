"""
:class:`PlannerSettings`: everything that changes a plan besides the checkpoint, validated.

Split out of ``foldpath_ros.planner`` (which re-exports it); no ROS, no torch.
"""
from dataclasses import dataclass, fields, replace
import math

import numpy as np

NOZZLE_AXES = ('+x', '-x', '+y', '-y', '+z', '-z')


def _check_positive(name, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and value > 0):
        raise ValueError(f'{name} must be a positive finite number, got {value!r}')


def _check_range(name, value, low, high):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
            math.isfinite(value) and low <= value <= high):
        raise ValueError(f'{name} must be a number in [{low:g}, {high:g}], got {value!r}')


def _check_int(name, value, low, high=None):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low or (
            high is not None and value > high):
        bound = f'>= {low}' if high is None else f'in [{low}, {high}]'
        raise ValueError(f'{name} must be an integer {bound}, got {value!r}')


@dataclass(frozen=True)
class PlannerSettings:
    """Everything that changes a plan besides the checkpoint; validated on construction."""

    # Paths whose confidence is below this are dropped (and their path head never runs).
    confidence_threshold: float = 0.5
    # At most this many paths per plan (highest confidence first).
    max_paths: int = 40
    # Waypoints T per path asked of the network; None: the checkpoint's test_waypoints.
    num_waypoints: int = None
    # Points P the cloud is farthest-point-sampled to; None: the checkpoint's num_points.
    input_points: int = None
    # Tool axis that points along the spray direction (used by the ROS messages).
    nozzle_axis: str = '+z'
    # Distance (m) from the deposition point back along the spray direction to the TCP.
    tcp_standoff: float = 0.0
    # Constant TCP speed (m/s) while spraying.
    spray_speed: float = 0.3
    # Cartesian acceleration limit (m/s^2) of the TCP.
    max_acceleration: float = 2.0
    # Cartesian jerk limit (m/s^3) of the TCP.
    max_jerk: float = 20.0
    # Angular velocity limit (rad/s) of the spray direction.
    max_angular_velocity: float = 3.0
    # Angular acceleration limit (rad/s^2) of the spray direction.
    max_angular_acceleration: float = 30.0
    # Sample period (s) of the retimed trajectories.
    control_period: float = 0.01
    # Mean gun speed (m/s) between paths, for the cell-time estimate.
    travel_speed: float = 0.5
    # Execution order starts from this point (m, the cloud's frame).
    home: tuple = (0.0, 0.0, 0.0)
    # Clouds whose points all lie within this radius (m) of their centroid are refused.
    min_cloud_extent: float = 1e-3
    # Clouds above this many points are thinned (seeded uniform subset) before FPS.
    max_fps_input: int = 100_000
    # Gaussian low-pass (m, standard deviation along the arc length) applied to each network
    # path before ordering and retiming (foldpath_ros.path_filter); 0: the raw poses. 1.5 cm:
    # expert cuboid paths filtered so keep 99 % of their paint coverage (94 % at 2 cm).
    path_smoothing: float = 0.015
    # Processes that retime a plan's paths in parallel; 0: one per CPU core (at most 4);
    # 1: in the planning thread. The workers are started with ``spawn``, which imports the
    # main module again: a script that plans with more than one worker must keep its
    # top-level code under ``if __name__ == '__main__':`` (the node and the CLI do).
    retime_workers: int = 1
    # Candidates whose mean distance (m) to a more confident one, forward or reversed, is
    # below this are duplicates of its stroke and dropped before retiming; 0: keep all.
    duplicate_distance: float = 0.02
    # Longest retiming (s) of one path (its relaxed retry included); 0: no limit.
    retime_path_budget: float = 2.0
    # Longest retiming (s) of a whole plan; paths not retimed by then are cut; 0: no limit.
    retime_plan_budget: float = 4.0
    # A path the retimer refuses is retried once smoothed more, with a looser deviation bound.
    relax_retime: bool = True
    # Clouds whose points lie farther than this (m) from their centroid are refused.
    max_cloud_extent: float = 1e4
    # A cloud whose extent differs from the model's training scale by more than this factor
    # (either way) is planned with a units warning (the likely cause: millimetres).
    size_warning_factor: float = 10.0

    def __post_init__(self):
        """Validate every field; raise ValueError naming the field."""
        threshold = self.confidence_threshold
        if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not (
                0.0 <= threshold <= 1.0):
            raise ValueError(f'confidence_threshold must lie in [0, 1], got {threshold!r}')
        _check_int('max_paths', self.max_paths, 1)
        if self.num_waypoints is not None:
            _check_int('num_waypoints', self.num_waypoints, 2, 10_000)
        if self.input_points is not None:
            _check_int('input_points', self.input_points, 1)
        if self.nozzle_axis not in NOZZLE_AXES:
            raise ValueError(f'nozzle_axis must be one of {NOZZLE_AXES}, '
                             f'got {self.nozzle_axis!r}')
        standoff = self.tcp_standoff
        if isinstance(standoff, bool) or not isinstance(standoff, (int, float)) or not (
                math.isfinite(standoff) and standoff >= 0):
            raise ValueError(f'tcp_standoff must be a finite number >= 0 m, got {standoff!r}')
        for name in ('spray_speed', 'max_acceleration', 'max_jerk', 'max_angular_velocity',
                     'max_angular_acceleration', 'control_period', 'travel_speed',
                     'min_cloud_extent'):
            _check_positive(name, getattr(self, name))
        home = tuple(float(value) for value in self.home)
        if len(home) != 3 or not all(math.isfinite(value) for value in home):
            raise ValueError(f'home must be 3 finite coordinates, got {self.home!r}')
        object.__setattr__(self, 'home', home)
        _check_int('max_fps_input', self.max_fps_input, 1)
        from foldpath_ros.execution.path_filter import check_sigma

        check_sigma(self.path_smoothing, 'path_smoothing', maximum=1.0)
        _check_int('retime_workers', self.retime_workers, 0, 64)
        for name, high in (('duplicate_distance', 1.0), ('retime_path_budget', 600.0),
                           ('retime_plan_budget', 3600.0)):
            _check_range(name, getattr(self, name), 0.0, high)
        if not isinstance(self.relax_retime, bool):
            raise ValueError(f'relax_retime must be a bool, got {self.relax_retime!r}')
        for name in ('max_cloud_extent', 'size_warning_factor'):
            _check_positive(name, getattr(self, name))

    def retime_limits(self):
        """Return the ``retime.RetimeLimits`` these settings describe."""
        from foldpath_ros.execution import RetimeLimits

        return RetimeLimits(
            spray_speed=self.spray_speed, max_acceleration=self.max_acceleration,
            max_jerk=self.max_jerk, max_angular_velocity=self.max_angular_velocity,
            max_angular_acceleration=self.max_angular_acceleration,
            control_period=self.control_period)

    def workers(self):
        """Return the number of retiming processes (``retime_workers``, 0 resolved)."""
        from foldpath_ros.execution import auto_workers

        return self.retime_workers or auto_workers()

    def replace(self, **changes):
        """Return a validated copy with ``changes`` applied."""
        return replace(self, **changes)

    @classmethod
    def field_names(cls):
        """Return the names of the settings, in declaration order."""
        return tuple(item.name for item in fields(cls))
