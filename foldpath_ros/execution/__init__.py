"""
Execution: network paths made executable -- filtered, ordered, retimed (no ROS, no torch).

The stages, in the order the planner runs them:

- :mod:`.path_filter`: Gaussian low-pass of a path along its arc length (:func:`smooth_path`).
- :mod:`.ordering`: execution order and direction of a plan's paths (:func:`order_paths`),
  cell-time estimate.
- :mod:`.retime`: one path to a jerk-limited trajectory at constant spray speed
  (:func:`retime_path`); its inputs and output in :mod:`.limits` (:class:`RetimeLimits`,
  :class:`Trajectory`), the spline fit in :mod:`.geometry`, the 1-DoF plan along the arc
  length in :mod:`.zones`.
- :mod:`.parallel`: many paths across worker processes (:func:`retime_many`, with budgets
  and relaxed retries; :func:`retime_all`, the simple offline form).
- :mod:`.plan_retime`: a plan's candidates to ordered, retimed paths in bounded time
  (duplicate suppression, splitting at direction flips, relaxed retries, a refused path
  turned round).
"""
from foldpath_ros.execution.limits import RetimeError, RetimeLimits, Trajectory
from foldpath_ros.execution.ordering import estimate_cell_time, ExecutionOrder, order_paths
from foldpath_ros.execution.parallel import auto_workers, Outcome, retime_all, retime_many
from foldpath_ros.execution.path_filter import smooth_path
from foldpath_ros.execution.plan_retime import (order_and_retime, spare_duplicates,
                                                suppress_duplicates)
from foldpath_ros.execution.retime import retime_path, SPRAY_SPEED_BAND

__all__ = ['estimate_cell_time', 'ExecutionOrder', 'Outcome', 'RetimeError', 'RetimeLimits',
           'SPRAY_SPEED_BAND', 'Trajectory', 'auto_workers', 'order_and_retime', 'order_paths',
           'retime_all', 'retime_many', 'retime_path', 'smooth_path', 'spare_duplicates',
           'suppress_duplicates']
