"""
The planner core: a FoldPath checkpoint and a point cloud in metres in, a :class:`Plan` out.

- :mod:`.settings`: :class:`PlannerSettings` (the retiming limits held whole in ``limits``).
- :mod:`.core`: :class:`Planner` (validate, normalise, sample, run the network, then the
  execution stages), :class:`PlanInputError`, :class:`PlanCancelled`.
- :mod:`.postprocess`: the network's frame, query selection, paths back to metres, smoothing.
- :mod:`.plan`: :class:`Plan` and its text table; :mod:`.figure`: its picture.
- :mod:`.model_files`: where the shipped model lies; why a path is not a checkpoint.

No ROS: the node (``foldpath_ros.ros.node``) and ``foldpath plan`` are thin callers of
:meth:`Planner.plan`.
"""
from foldpath_ros.planner.core import (cloud_extent, PlanCancelled, PlanInputError, Planner,
                                       PreparedCloud)
from foldpath_ros.planner.model_files import (SHIPPED_MODEL, shipped_model_path,
                                              SHIPPED_MODEL_SET)
from foldpath_ros.planner.plan import format_table, Plan, plan_table
from foldpath_ros.planner.settings import PLANNER_CONTROL_PERIOD, PlannerSettings

__all__ = ['PLANNER_CONTROL_PERIOD', 'Plan', 'PlanCancelled', 'PlanInputError', 'Planner',
           'PlannerSettings', 'PreparedCloud', 'SHIPPED_MODEL', 'SHIPPED_MODEL_SET',
           'cloud_extent', 'format_table',
           'plan_table', 'shipped_model_path']
