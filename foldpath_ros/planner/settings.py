"""
:class:`PlannerSettings`: everything that changes a plan besides the checkpoint, validated.

Each field is declared once, with its default, description and range
(:func:`foldpath_ros.checks.setting`); ``__post_init__`` validates them from there, and the
ROS node declares its parameters from the same fields (``foldpath_ros.ros.parameters``). The
retiming limits are a :class:`~foldpath_ros.execution.RetimeLimits`, held whole in
``limits``, so their fields are defined once too. No ROS, no torch.
"""
import dataclasses
from dataclasses import dataclass, field, fields
import math

from foldpath_ros.checks import setting, validate
from foldpath_ros.data.parts import CATEGORIES
from foldpath_ros.execution import auto_workers, RetimeLimits
from foldpath_ros.execution.limits import NETWORK_POSITION_SMOOTHING
from foldpath_ros.execution.path_filter import DEFAULT_SIGMA
from foldpath_ros.execution.plan_retime import (DEFAULT_DUPLICATE_DISTANCE,
                                                DEFAULT_DUPLICATE_OVERLAP)
from foldpath_ros.execution.surface_snap import DEFAULT_MAX_OFFSET
from foldpath_ros.model.density import DEFAULT_MAX_WAYPOINTS, DEFAULT_SPACING

#: The planner's trajectory sample period (s): 100 Hz. RetimeLimits' own default (4 ms) is a
#: robot controller's period; the planner publishes every plan's trajectories, and 10 ms
#: keeps a 40-path plan's messages 2.5x smaller. A controller interpolates between samples.
PLANNER_CONTROL_PERIOD = 0.01


def planner_limits():
    """
    Return the planner's default retiming limits: ``RetimeLimits`` at 10 ms.

    Its paths are the network's, so they are smoothed by at least
    :data:`~foldpath_ros.execution.limits.NETWORK_POSITION_SMOOTHING` (their passes' wobble).
    """
    return RetimeLimits(control_period=PLANNER_CONTROL_PERIOD,
                        position_smoothing=NETWORK_POSITION_SMOOTHING)


@dataclass(frozen=True)
class PlannerSettings:
    """
    Everything that changes a plan besides the checkpoint; validated on construction.

    Build one with keywords, or change any field -- a ``RetimeLimits`` field included -- with
    :meth:`replace` (``PlannerSettings().replace(spray_speed=0.4)``).
    """

    confidence_threshold: float = setting(
        0.5, 'Paths below this confidence are dropped (their path head never runs)', 0.0, 1.0)
    max_paths: int = setting(40, 'At most this many paths, most confident first', 1, 1024)
    num_waypoints: int = setting(
        None, "Waypoints per path asked of the network (default: the checkpoint's "
        'test_waypoints)', 2, 10_000, kind='int')
    waypoint_spacing: float = setting(
        DEFAULT_SPACING, 'Largest mean gap between consecutive network poses of a path (m): a '
        'path longer than (num_waypoints - 1) times this is asked of the network again at its '
        'length over this, +1 (at most max_waypoints; 0: every path at num_waypoints)',
        0.0, 10.0)
    max_waypoints: int = setting(
        DEFAULT_MAX_WAYPOINTS, 'At most this many network poses per path under '
        'waypoint_spacing (never fewer than num_waypoints)', 2, 100_000)
    input_points: int = setting(
        None, "Points the cloud is farthest-point-sampled to (default: the model's training "
        'size)', 1, kind='int')
    ensemble_clouds: int = setting(
        8, 'Samplings of the scan the network plans (the farthest points of the whole cloud, '
        'then of seeded random halves of it), averaged per query: trimmed mean of the paths, '
        'mean of the confidences (1: one sampling)', 1, 32)
    category: str = setting(
        'auto', "Which model of a model set (X.set.json) plans: 'auto' (its selector reads the "
        "cloud), 'general' or a category; a single checkpoint plans every part",
        choices=('auto', 'general') + CATEGORIES)
    category_min_probability: float = setting(
        0.8, "With category 'auto', a category's model plans only when the selector gives it "
        'at least this probability; below it the general model plans', 0.0, 1.0)
    # Speed, acceleration, jerk limits and sample period of the retimed trajectories.
    limits: RetimeLimits = field(default_factory=planner_limits)
    travel_speed: float = setting(
        0.5, 'Mean gun speed between paths, for the cell-time estimate (m/s)', positive=True)
    # Execution order starts from this point (m, the cloud's frame); 3 finite coordinates.
    home: tuple = (0.0, 0.0, 0.0)
    min_cloud_extent: float = setting(
        1e-3, 'Clouds whose points all lie within this radius of their centroid are refused '
        '(m)', positive=True)
    max_fps_input: int = setting(
        100_000, 'Clouds above this many points are thinned (seeded uniform subset) before '
        'farthest-point sampling', 1)
    # 1.5 cm (execution.path_filter.DEFAULT_SIGMA, which says why).
    path_smoothing: float = setting(
        DEFAULT_SIGMA,
        'Gaussian low-pass of each network path along its arc length before retiming '
        '(m, standard deviation; 0: raw poses); evenly spaced poses more than twice this '
        'apart are splined first and come back this far apart', 0.0, 1.0)
    surface_snap: float = setting(
        DEFAULT_MAX_OFFSET, 'Each deposition point moves along its spray direction onto the '
        'scanned surface, by at most this (m; 0: off); before path_smoothing', 0.0, 0.5)
    surface_directions: float = setting(
        0.0, 'Each network pose sprays along the normal of the plane through its nearest '
        'cloud points, where they are planar and that normal lies within this many degrees '
        'of the network direction (degrees; 0: off, the network directions); after '
        'surface_snap', 0.0, 89.0)
    # The workers are started with ``spawn``, which imports the main module again: a script
    # that plans with more than one worker must keep its top-level code under
    # ``if __name__ == '__main__':`` (the node and the CLI do).
    retime_workers: int = setting(
        0, 'Processes retiming the paths of a plan in parallel (0: one per CPU core, at most '
        '4; 1: in the planning thread)', 0, 64)
    duplicate_distance: float = setting(
        DEFAULT_DUPLICATE_DISTANCE, 'Paths whose mean distance to a more confident one is below '
        'this are dropped as duplicates before retiming (m; 0: keep all)', 0.0, 1.0)
    duplicate_overlap: float = setting(
        DEFAULT_DUPLICATE_OVERLAP, 'Paths with more than this share of their points within '
        'duplicate_distance of a more confident one (spraying within 30 degrees of it) are '
        'dropped as duplicates: two rasters of one face (1: off)', 0.0, 1.0)
    retime_path_budget: float = setting(
        2.0, 'Longest retiming of one try at a path (s; as it comes, each relaxed retry, each '
        'way round; 0: no limit); a path over it is cut and reported', 0.0, 600.0)
    retime_plan_budget: float = setting(
        4.0, 'Longest retiming of one plan (s; 0: no limit); paths not done by then are cut '
        'and reported', 0.0, 3600.0)
    relax_retime: bool = setting(
        True, 'Retry a path the retimer refuses smoothed more, with a twice and then (last '
        'resort) four times looser deviation bound, before dropping it')
    max_cloud_extent: float = setting(
        1e4, 'Clouds whose points lie farther than this from their centroid are refused (m)',
        positive=True)
    # The likely cause of a mismatch: millimetres.
    size_warning_factor: float = setting(
        10.0, "A cloud whose extent differs from the model's training scale by more than this "
        'factor (either way) is planned with a units warning', positive=True)

    def __post_init__(self):
        """Validate every field; raise ValueError naming the field."""
        validate(self)
        if not isinstance(self.limits, RetimeLimits):
            raise ValueError(f'limits must be a RetimeLimits, got {self.limits!r}')
        try:
            home = tuple(float(value) for value in self.home)
        except (TypeError, ValueError):
            home = ()
        if len(home) != 3 or not all(math.isfinite(value) for value in home):
            raise ValueError(f'home must be 3 finite coordinates, got {self.home!r}')
        object.__setattr__(self, 'home', home)

    def workers(self):
        """Return the number of retiming processes (``retime_workers``, 0 resolved)."""
        return self.retime_workers or auto_workers()

    def replace(self, **changes):
        """
        Return a validated copy with ``changes`` applied.

        A ``RetimeLimits`` field name (``spray_speed``, ``control_period``, ...) changes
        ``limits``; every other name a field of these settings.
        """
        limit_names = {item.name for item in fields(RetimeLimits)}
        limit_changes = {name: changes.pop(name) for name in list(changes)
                         if name in limit_names}
        if limit_changes:
            changes['limits'] = dataclasses.replace(changes.get('limits', self.limits),
                                                    **limit_changes)
        return dataclasses.replace(self, **changes)

    def as_dict(self):
        """Return every setting as plain values, the ``limits`` fields inline."""
        values = {item.name: getattr(self, item.name) for item in fields(self)
                  if item.name != 'limits'}
        values['home'] = list(self.home)
        values.update(dataclasses.asdict(self.limits))
        return values
