"""
The planner node's parameters: one table of names, types, ranges and help, and its rules.

:data:`PARAMETERS` is the single description of every parameter the node declares (its
``--help`` text and the descriptors come from it). Two rules go beyond rclpy's own checks:

- **Integer literals for double parameters** are accepted (``ros2 param set /planner
  max_jerk 50``, ``-p max_jerk:=50``): a pre-set callback, and a pass over the command-line
  overrides before declaring, turn them into doubles.
- **Ranges are exact**: rclpy accepts a double up to a relative 1e-6 beyond its range
  (``spray_speed`` 5.0000001 against a maximum of 5.0); :func:`range_violation` refuses it.
"""
from dataclasses import dataclass
import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.parameter import Parameter

RELIABILITIES = ('best_effort', 'reliable')
DEVICES_HELP = "'cpu', 'cuda', 'cuda:N' or 'auto'"


@dataclass(frozen=True)
class Spec:
    """One parameter: kind ('double', 'int', 'string', 'bool'), range, help, read-only."""

    name: str
    kind: str
    text: str
    low: float = None
    high: float = None
    read_only: bool = False
    constraints: str = ''


PARAMETERS = (
    Spec('model_path', 'string', 'FoldPath checkpoint: X.safetensors with X.json beside it '
         '(default: the shipped models/foldpath_small.safetensors)', read_only=True),
    Spec('device', 'string', 'Inference device', read_only=True, constraints=DEVICES_HELP),
    Spec('input_points', 'int', 'Points the cloud is farthest-point-sampled to (default: the '
         "model's training size)", read_only=True),
    Spec('max_cloud_points', 'int', 'Clouds above this many points are decimated with a '
         'uniform stride while decoding (bounded memory)', 1000, 100_000_000, read_only=True),
    Spec('cloud_reliability', 'string', 'Reliability of the cloud subscription (sensor-data '
         'QoS, depth 1)', read_only=True, constraints=' or '.join(RELIABILITIES)),
    Spec('confidence_threshold', 'double', 'Paths below this confidence are dropped', 0.0, 1.0),
    Spec('max_paths', 'int', 'At most this many paths, most confident first', 1, 1024),
    Spec('num_waypoints', 'int', 'Waypoints per path asked of the network', 2, 4096),
    Spec('auto_plan', 'bool', 'Plan every incoming cloud (false: only on the replan service)'),
    Spec('frame_id', 'string', "Frame of the outputs; empty: the input cloud's frame",
         constraints='no whitespace'),
    Spec('nozzle_axis', 'string', 'Tool axis along the spray direction',
         constraints='+x, -x, +y, -y, +z, -z'),
    Spec('tcp_standoff', 'double', 'TCP = deposition point - tcp_standoff * spray direction '
         '(m)', 0.0, 1.0),
    Spec('spray_speed', 'double', 'Constant TCP speed while spraying (m/s)', 0.001, 5.0),
    Spec('max_acceleration', 'double', 'TCP acceleration limit (m/s^2)', 0.001, 100.0),
    Spec('max_jerk', 'double', 'TCP jerk limit (m/s^3)', 0.001, 10000.0),
    Spec('max_angular_velocity', 'double', 'Spray direction rate limit (rad/s)', 0.001, 100.0),
    Spec('max_angular_acceleration', 'double', 'Spray direction acceleration limit (rad/s^2)',
         0.001, 10000.0),
    Spec('control_period', 'double', 'Sample period of the published trajectories (s)',
         0.001, 1.0),
    Spec('path_smoothing', 'double', 'Gaussian low-pass of each network path along its arc '
         'length before retiming (m, standard deviation; 0: raw poses)', 0.0, 1.0),
    Spec('duplicate_distance', 'double', 'Paths whose mean distance to a more confident one '
         'is below this are dropped as duplicates before retiming (m; 0: keep all)', 0.0, 1.0),
    Spec('retime_path_budget', 'double', 'Longest retiming of one path (s; 0: no limit); a '
         'path over it is cut and reported', 0.0, 600.0),
    Spec('retime_plan_budget', 'double', 'Longest retiming of one plan (s; 0: no limit); paths '
         'not done by then are cut and reported', 0.0, 3600.0),
    Spec('relax_retime', 'bool', 'Retry a path the retimer refuses once, smoothed more and '
         'with a twice looser deviation bound, before dropping it'),
    Spec('retime_workers', 'int', 'Processes retiming the paths of a plan in parallel (0: one '
         'per CPU core, at most 4; 1: in the planning thread)', 0, 64),
    Spec('replan_timeout', 'double', 'Longest time a replan call waits for its plan (s)',
         0.1, 3600.0),
)
SPECS = {spec.name: spec for spec in PARAMETERS}
#: Parameters that map one-to-one onto PlannerSettings fields.
SETTINGS_PARAMETERS = (
    'confidence_threshold', 'max_paths', 'num_waypoints', 'input_points', 'nozzle_axis',
    'tcp_standoff', 'spray_speed', 'max_acceleration', 'max_jerk', 'max_angular_velocity',
    'max_angular_acceleration', 'control_period', 'path_smoothing', 'retime_workers',
    'duplicate_distance', 'retime_path_budget', 'retime_plan_budget', 'relax_retime')
DOUBLES = frozenset(spec.name for spec in PARAMETERS if spec.kind == 'double')


def valid_frame_id(frame_id):
    """Return the reason ``frame_id`` is unusable as a TF frame, or None when it is fine."""
    if not frame_id:
        return 'is empty'
    if any(character.isspace() or not character.isprintable() for character in frame_id):
        return f'{frame_id!r} contains whitespace or control characters'
    return None


def descriptor(spec, low=None, high=None):
    """Return the ``ParameterDescriptor`` of ``spec`` (``low``/``high`` override its range)."""
    low = spec.low if low is None else low
    high = spec.high if high is None else high
    result = ParameterDescriptor(description=spec.text, read_only=spec.read_only,
                                 additional_constraints=spec.constraints)
    if spec.kind == 'double' and low is not None:
        result.floating_point_range = [FloatingPointRange(
            from_value=float(low), to_value=float(high), step=0.0)]
    elif spec.kind == 'int' and low is not None:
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
        bounds = f' [{spec.low:g} .. {spec.high:g}]' if spec.low is not None else ''
        extra = f' ({spec.constraints})' if spec.constraints else ''
        fixed = ', read-only' if spec.read_only else ''
        lines.append(f'  {spec.name} ({kinds[spec.kind]}{fixed}){bounds}: {spec.text}{extra}')
    return '\n'.join(lines) + '\n'
