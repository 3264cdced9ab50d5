"""
:class:`Plan`: one planning result in metres in the cloud's frame, and its text table.

``plan_table`` and ``format_table`` are what ``foldpath plan`` and the demo cell print.
"""
from dataclasses import dataclass, field

from foldpath_ros.planner.settings import PlannerSettings
import numpy as np


@dataclass
class Plan:
    """
    One planning result, everything in metres in the input cloud's frame.

    ``paths[k]`` is the k-th path in execution order, ``(T, 6)``: deposition points and unit
    spray directions, rows in the order the gun travels them (``T`` = ``num_waypoints``, more
    for a long path whose poses the low-pass found coarse: ``execution.path_filter``).
    ``confidences[k]`` is its network confidence, ``trajectories[k]`` its
    ``execution.Trajectory``, ``query_indices[k]`` the network query it came from and
    ``was_reversed[k]`` whether the ordering reversed it.
    ``timings`` holds each stage's wall time in milliseconds.
    """

    plan_id: str
    paths: list
    confidences: np.ndarray
    trajectories: list
    query_indices: np.ndarray
    was_reversed: np.ndarray
    timings: dict
    transit_distance: float
    cell_time: float
    settings: PlannerSettings
    num_input_points: int
    num_finite_points: int
    centre: np.ndarray
    scale: float
    extras: dict = field(default_factory=dict)

    @property
    def num_paths(self):
        """Return the number of paths in the plan."""
        return len(self.paths)

    def path_lengths(self):
        """Return each path's polyline length in metres, ``(K,)``."""
        return np.array([float(np.linalg.norm(np.diff(path[:, :3], axis=0), axis=1).sum())
                         for path in self.paths])

    def durations(self):
        """Return each retimed path's duration in seconds, ``(K,)``."""
        return np.array([float(trajectory.duration) for trajectory in self.trajectories])

    def to_dict(self, include_trajectories=True):
        """Return the plan as plain JSON-serialisable lists and numbers."""
        lengths, durations = self.path_lengths(), self.durations()
        paths = []
        for k, path in enumerate(self.paths):
            entry = {
                'order': k,
                'query': int(self.query_indices[k]),
                'confidence': float(self.confidences[k]),
                'reversed': bool(self.was_reversed[k]),
                'length_m': float(lengths[k]),
                'duration_s': float(durations[k]),
                'poses': path.tolist(),
            }
            if include_trajectories:
                trajectory = self.trajectories[k]
                entry['trajectory'] = {
                    't': np.asarray(trajectory.t).tolist(),
                    'positions': np.asarray(trajectory.positions).tolist(),
                    'directions': np.asarray(trajectory.directions).tolist(),
                    'velocities': np.asarray(trajectory.velocities).tolist(),
                    'spraying': np.asarray(trajectory.spraying, dtype=bool).tolist(),
                }
            paths.append(entry)
        settings = self.settings.as_dict()
        return {
            'plan_id': self.plan_id,
            'units': 'metres, seconds; poses are (x, y, z, dx, dy, dz): deposition point and '
                     'unit spray direction',
            'num_paths': self.num_paths,
            'transit_distance_m': float(self.transit_distance),
            'cell_time_s': float(self.cell_time),
            'timings_ms': {key: float(value) for key, value in self.timings.items()},
            'num_input_points': int(self.num_input_points),
            'num_finite_points': int(self.num_finite_points),
            'centre': np.asarray(self.centre).tolist(),
            'scale_m': float(self.scale),
            'settings': settings,
            'paths': paths,
            **self.extras,
        }


def format_table(rows):
    """Return a text table of ``rows`` (path, confidence, length m, duration s, gun on s)."""
    lines = [f'{"path":>4}  {"confidence":>10}  {"length m":>9}  {"duration s":>10}  '
             f'{"gun on s":>8}']
    for row in rows:
        lines.append(f'{row["path"]:>4}  {row["confidence"]:>10.3f}  {row["length"]:>9.3f}  '
                     f'{row["duration"]:>10.2f}  {row["firing"]:>8.2f}')
    return '\n'.join(lines)


def plan_table(plan):
    """Return the rows of :func:`format_table` for a :class:`Plan`, one per path."""
    lengths, durations = plan.path_lengths(), plan.durations()
    firing = [float(t.spraying[:-1].sum() * t.limits.control_period) for t in plan.trajectories]
    return [{'path': k, 'confidence': float(plan.confidences[k]), 'length': float(lengths[k]),
             'duration': float(durations[k]), 'firing': firing[k]}
            for k in range(plan.num_paths)]
