"""The node's parameter table comes from the settings' own fields (no rclpy node needed)."""
import re

from foldpath_ros.checks import rules
from foldpath_ros.execution import RetimeLimits
from foldpath_ros.planner import PLANNER_CONTROL_PERIOD, PlannerSettings
from foldpath_ros.ros.parameters import NodeOptions, PARAMETERS, SETTINGS_PARAMETERS, SPECS
import pytest
from ros_harness import doc_section

_SUPERSCRIPTS = str.maketrans('⁰¹²³⁴⁵⁶⁷⁸⁹', '0123456789')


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


def _number(text):
    """Return the number a table cell writes (``1 000 000``, ``10⁴``, ``0.001 m/s``), or None."""
    text = text.strip().replace('\u2009', '').replace(' ', '')
    text = re.sub(r'10([⁰¹²³⁴⁵⁶⁷⁸⁹]+)', lambda m: '1e' + m.group(1).translate(_SUPERSCRIPTS),
                  text)
    match = re.match(r'^[-+]?\d+(\.\d+)?(e\d+)?', text)
    return float(match.group(0)) if match else None


def _documented_parameters():
    section = doc_section('planner_node.md', 'Parameters')
    rows = []
    for line in section.splitlines():
        match = re.match(r'\| `([^`]+)` \| (\w+) \|([^|]*)\|([^|]*)\| (yes|no) \|', line)
        if match:
            rows.append(match.groups())
    return rows


def test_documented_parameter_table_matches_the_declarations():
    """msg_docs/planner_node.md lists every parameter in --help order with its type and bounds."""
    rows = _documented_parameters()
    assert [row[0] for row in rows] == [spec.name for spec in PARAMETERS]
    for name, kind, default, bounds, read_only in rows:
        spec = SPECS[name]
        assert kind == spec.rule.kind, name
        assert (read_only == 'yes') == spec.read_only, name
        if isinstance(spec.default, (int, float)) and not isinstance(spec.default, bool):
            if _number(default) is not None:
                assert _number(default) == pytest.approx(spec.default), name
        if '…' in bounds and spec.rule.low is not None and spec.rule.high is not None:
            low, high = bounds.split('…')
            assert _number(low) == pytest.approx(spec.rule.low), name
            assert _number(high) == pytest.approx(spec.rule.high), name
