"""
The planner node's parameters: generated from the settings' own fields, plus two ROS rules.

Every parameter is a field declared once with :func:`foldpath_ros.checks.setting` (name, type,
default, description, range): the node's own options in :class:`NodeOptions` (here, ROS-only:
the model, the cloud subscription, the output frame and tool), the planner's in
``PlannerSettings`` and the retiming limits in ``RetimeLimits``. :data:`PARAMETERS` (the
descriptors, ``--help``) is built from those fields, and the same fields validate every
value, so the node and the core accept exactly the same values. The default of a retiming
limit is the planner's (``PlannerSettings().limits``: a 10 ms control period). Two rules go
beyond rclpy's own checks:

- **Integer literals for double parameters** are accepted (``ros2 param set /planner
  max_jerk 50``, ``-p max_jerk:=50``): a pre-set callback, and a pass over the command-line
  overrides before declaring, turn them into doubles.
- **Ranges are exact**: rclpy accepts a double up to a relative 1e-6 beyond its range
  (``spray_speed`` 5.0000001 against a maximum of 5.0); :func:`range_violation` refuses it.
"""
from dataclasses import asdict, dataclass
import math
from pathlib import Path

from foldpath_ros.checks import Rule, rules, setting, validate
from foldpath_ros.execution import RetimeLimits
from foldpath_ros.planner import PlannerSettings, shipped_model_path as find_shipped_model
from foldpath_ros.ros.cloud import MAX_CLOUD_POINTS
from foldpath_ros.ros.messages import NOZZLE_AXES
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

RELIABILITIES = ('best_effort', 'reliable')
DEVICES_HELP = "'cpu', 'cuda', 'cuda:N' or 'auto'"


def valid_frame_id(frame_id):
    """Return the reason ``frame_id`` is unusable as a TF frame, or None when it is fine."""
    if not frame_id:
        return 'is empty'
    if any(character.isspace() or not character.isprintable() for character in frame_id):
        return f'{frame_id!r} contains whitespace or control characters'
    return None


@dataclass(frozen=True)
class NodeOptions:
    """The node's own (ROS-only) parameters; validated on construction like the settings."""

    model_path: str = setting(
        '', 'FoldPath checkpoint (X.safetensors with X.json beside it) or model set '
        '(X.set.json; default: the shipped models/foldpath_small.set.json, else '
        'models/foldpath_small.safetensors)')
    device: str = setting('cpu', 'Inference device')
    max_cloud_points: int = setting(
        MAX_CLOUD_POINTS, 'Clouds above this many points are decimated with a uniform stride '
        'while decoding (bounded memory)', 1000, 100_000_000)
    cloud_reliability: str = setting(
        'best_effort', 'Reliability of the cloud subscription (sensor-data QoS, depth 1)',
        choices=RELIABILITIES)
    auto_plan: bool = setting(
        True, 'Plan every incoming cloud (false: only on the replan service)')
    frame_id: str = setting('', "Frame of the outputs; empty: the input cloud's frame")
    nozzle_axis: str = setting('+z', 'Tool axis along the spray direction', choices=NOZZLE_AXES)
    tcp_standoff: float = setting(
        0.0, 'TCP = deposition point - tcp_standoff * spray direction (m)', 0.0, 1.0)
    replan_timeout: float = setting(
        60.0, 'Longest time a replan call waits for its plan (s)', 0.1, 3600.0)

    def __post_init__(self):
        """Validate every field; raise ValueError naming the field."""
        validate(self)
        if self.frame_id and valid_frame_id(self.frame_id):
            raise ValueError(f'frame_id {valid_frame_id(self.frame_id)}')


def shipped_model_path():
    """Return the shipped model: the package's share directory (ament index) first."""
    folders = []
    try:
        from ament_index_python.packages import get_package_share_directory

        folders.append(Path(get_package_share_directory('foldpath_ros')) / 'models')
    except Exception:  # noqa: B902 - not in an ament index (plain pip install) or no ament
        pass
    return find_shipped_model(folders)


@dataclass(frozen=True)
class Spec:
    """One parameter: its field's rule (kind, range, help), default, read-only, constraints."""

    name: str
    rule: Rule
    default: object = None
    read_only: bool = False
    constraints: str = ''


#: The retiming limits the node exposes (the rest keep RetimeLimits' defaults).
LIMIT_PARAMETERS = ('spray_speed', 'max_acceleration', 'max_jerk', 'max_angular_velocity',
                    'max_angular_acceleration', 'control_period', 'position_smoothing')
#: Parameters that map onto PlannerSettings (``PlannerSettings.replace`` names).
SETTINGS_PARAMETERS = (
    'category', 'category_min_probability', 'confidence_threshold', 'max_paths',
    'num_waypoints', 'waypoint_spacing', 'max_waypoints', 'input_points',
    'ensemble_clouds') + LIMIT_PARAMETERS + (
    'surface_snap', 'surface_directions', 'path_smoothing', 'retime_workers',
    'duplicate_distance',
    'duplicate_overlap', 'retime_path_budget', 'retime_plan_budget', 'relax_retime')
#: The node's own parameters (NodeOptions fields).
OPTION_PARAMETERS = tuple(rules(NodeOptions))
#: Fixed at start-up.
READ_ONLY = ('model_path', 'device', 'input_points', 'max_cloud_points', 'cloud_reliability')
#: Parameter order in ``--help`` and the descriptors.
ORDER = ('model_path', 'device', 'input_points', 'max_cloud_points', 'cloud_reliability',
         'category', 'category_min_probability', 'confidence_threshold', 'max_paths',
         'num_waypoints', 'waypoint_spacing', 'max_waypoints', 'ensemble_clouds',
         'auto_plan', 'frame_id', 'nozzle_axis',
         'tcp_standoff') + LIMIT_PARAMETERS + (
         'surface_snap', 'surface_directions', 'path_smoothing', 'duplicate_distance',
         'duplicate_overlap',
         'retime_path_budget', 'retime_plan_budget', 'relax_retime', 'retime_workers',
         'replan_timeout')
_CONSTRAINTS = {'device': DEVICES_HELP, 'frame_id': 'no whitespace'}


def _specs():
    unlisted = set(SETTINGS_PARAMETERS + OPTION_PARAMETERS) ^ set(ORDER)
    if unlisted:
        raise RuntimeError(f'parameters missing from ORDER or unknown: {sorted(unlisted)}')
    table = {**rules(NodeOptions), **rules(PlannerSettings), **rules(RetimeLimits)}
    defaults = {**asdict(NodeOptions()), **PlannerSettings().as_dict()}
    specs = []
    for name in ORDER:
        rule = table[name][1]
        constraints = _CONSTRAINTS.get(name, ', '.join(rule.choices or ()))
        specs.append(Spec(name, rule, defaults[name], name in READ_ONLY, constraints))
    return tuple(specs)


PARAMETERS = _specs()
SPECS = {spec.name: spec for spec in PARAMETERS}
DOUBLES = frozenset(spec.name for spec in PARAMETERS if spec.rule.kind == 'double')


def descriptor(spec, low=None, high=None):
    """Return the ``ParameterDescriptor`` of ``spec`` (``low``/``high`` override its range)."""
    rule = spec.rule
    low = rule.low if low is None else low
    high = rule.high if high is None else high
    result = ParameterDescriptor(description=rule.text, read_only=spec.read_only,
                                 additional_constraints=spec.constraints)
    if rule.kind == 'double' and low is not None and high is not None:
        result.floating_point_range = [FloatingPointRange(
            from_value=float(low), to_value=float(high), step=0.0)]
    elif rule.kind == 'int' and low is not None and high is not None:
        result.integer_range = [IntegerRange(from_value=int(low), to_value=int(high), step=1)]
    return result


def as_double(parameter):
    """Return ``parameter`` as a DOUBLE when it is an integer given for a double parameter."""
    if parameter.name in DOUBLES and parameter.type_ == Parameter.Type.INTEGER:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    return parameter


def coerce_overrides(node):
    """Turn command-line integer overrides of double parameters into doubles (before declare)."""
    overrides = node._parameter_overrides  # rclpy keeps -p overrides here until declared
    for name, parameter in list(overrides.items()):
        if name in DOUBLES and parameter.type_ == Parameter.Type.INTEGER:
            overrides[name] = as_double(parameter)


def pre_set(parameters):
    """Pre-set callback: integers given for double parameters become doubles."""
    return [as_double(parameter) for parameter in parameters]


def range_violation(node, parameter):
    """Return why ``parameter`` lies outside its declared range (exactly), or None."""
    if parameter.type_ not in (Parameter.Type.DOUBLE, Parameter.Type.INTEGER):
        return None
    try:
        described = node.describe_parameter(parameter.name)
    except Exception:  # noqa: B902 - undeclared: rclpy refuses it itself
        return None
    ranges = (described.floating_point_range if parameter.type_ == Parameter.Type.DOUBLE
              else described.integer_range)
    if not ranges:
        return None
    low, high = ranges[0].from_value, ranges[0].to_value
    value = parameter.value
    if isinstance(value, float) and not math.isfinite(value):
        return f'{parameter.name} must be finite, got {value!r}'
    if not low <= value <= high:
        return f'{parameter.name} must lie in [{low:g}, {high:g}], got {value!r}'
    return None


def usage(program='planner'):
    """Return the ``--help`` text: how to run the node and every parameter."""
    kinds = {'double': 'double', 'int': 'int', 'string': 'string', 'bool': 'bool'}
    lines = [
        f'usage: {program} [--help] [--ros-args -p NAME:=VALUE ... -r FROM:=TO ...]',
        '',
        'ROS 2 node: sensor_msgs/PointCloud2 on `cloud` in, spray paths out (paths/path_NN,',
        'trajectories/path_NN, spray/path_NN, confidences, markers, /diagnostics); service',
        '`replan` (std_srvs/Trigger). Interface: msg_docs/planner_node.md.',
        '',
        'parameters (-p NAME:=VALUE; read-only ones only at start-up):',
    ]
    for spec in PARAMETERS:
        rule = spec.rule
        bounds = (f' [{rule.low:g} .. {rule.high:g}]'
                  if rule.low is not None and rule.high is not None else '')
        extra = f' ({spec.constraints})' if spec.constraints else ''
        fixed = ', read-only' if spec.read_only else ''
        lines.append(f'  {spec.name} ({kinds[rule.kind]}{fixed}){bounds}: {rule.text}{extra}')
    return '\n'.join(lines) + '\n'
