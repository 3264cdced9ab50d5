"""The node's parameter table comes from the settings' own fields (no rclpy node needed)."""
from foldpath_ros.checks import rules
from foldpath_ros.execution import RetimeLimits
from foldpath_ros.planner import PLANNER_CONTROL_PERIOD, PlannerSettings
from foldpath_ros.ros.parameters import NodeOptions, PARAMETERS, SETTINGS_PARAMETERS, SPECS
import pytest


@pytest.mark.parametrize('field,value,message', [
    ('nozzle_axis', 'z', 'nozzle_axis must be one of'),
    ('tcp_standoff', -0.1, 'tcp_standoff must be'),
    ('tcp_standoff', 1.5, 'tcp_standoff must be'),
    ('cloud_reliability', 'sometimes', 'cloud_reliability must be one of'),
    ('frame_id', 'my frame', 'frame_id'),
])
def test_node_options_validation(field, value, message):
    """Every bad ROS-only option raises ValueError naming the field."""
    with pytest.raises(ValueError, match=message):
        NodeOptions(**{field: value})


def test_parameters_are_the_settings_fields():
    """Each declared range, description and default is the field's own (one source)."""
    table = {**rules(NodeOptions), **rules(PlannerSettings), **rules(RetimeLimits)}
    for spec in PARAMETERS:
        assert spec.rule == table[spec.name][1], spec.name
    # The node keeps the planner's effective defaults (a 10 ms period, not RetimeLimits' 4).
    assert SPECS['control_period'].default == PLANNER_CONTROL_PERIOD == 0.01
    assert SPECS['retime_workers'].default == PlannerSettings().retime_workers == 0
    assert SPECS['tcp_standoff'].rule.high == 1.0
    values = {name: SPECS[name].default for name in SETTINGS_PARAMETERS
              if SPECS[name].default is not None}
    assert PlannerSettings().replace(**values) == PlannerSettings()
