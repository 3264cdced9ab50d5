"""
Plan -> ROS messages: Path and MultiDOFJointTrajectory per path, confidences, markers.

Pure functions over message objects: no node, no ``rclpy.init``. Conventions (DESIGN §3):

- The TCP pose is ``deposition_point - tcp_standoff * spray_direction``.
- Orientation: the nozzle axis (default tool +Z; ``nozzle_axis`` picks any signed tool axis)
  points along the spray direction. The next tool axis in cyclic order (x for a z nozzle, y
  for x, z for y) follows the path tangent made orthogonal to the spray direction; where the
  tangent is undefined (standstill, tangent parallel to the spray) the previous axis is
  carried on, and its sign is kept continuous, so roll never flips between consecutive poses.
  Quaternions are sign-continuous too.
- ``nav_msgs/Path`` holds the *retimed samples* (the same samples as the trajectory, one per
  control period), each pose stamped ``plan stamp + its retimed time``, so a consumer can
  execute or interpolate it by stamp alone.
- ``trajectory_msgs/MultiDOFJointTrajectory`` (one joint, ``tcp``) holds per sample the TCP
  transform, its twist (linear m/s, angular rad/s, in the message frame) and acceleration,
  and ``time_from_start``; its header stamp is the plan stamp.
"""
from dataclasses import dataclass

from builtin_interfaces.msg import Duration, Time
from foldpath_ros.ros import cdr
from geometry_msgs.msg import Point, PoseStamped, Quaternion, Transform, Twist, Vector3
from nav_msgs.msg import Path
import numpy as np
from scipy.spatial.transform import Rotation
from std_msgs.msg import ColorRGBA, Float32MultiArray, Header, MultiArrayDimension
from trajectory_msgs.msg import (JointTrajectory, JointTrajectoryPoint, MultiDOFJointTrajectory,
                                 MultiDOFJointTrajectoryPoint)
from visualization_msgs.msg import Marker, MarkerArray

TCP_JOINT = 'tcp'
# Joint of the spray gun's on/off signal (spray/path_NN): position 1.0 = firing.
GUN_JOINT = 'spray_gun'

_NANO = 1_000_000_000


def stamp_plus(stamp, seconds):
    """Return ``builtin_interfaces/Time`` ``stamp + seconds`` (exact integer nanoseconds)."""
    total = int(stamp.sec) * _NANO + int(stamp.nanosec) + int(round(float(seconds) * 1e9))
    total = max(total, 0)
    return Time(sec=total // _NANO, nanosec=total % _NANO)


def duration_of(seconds):
    """Return ``builtin_interfaces/Duration`` for ``seconds`` >= 0."""
    total = max(int(round(float(seconds) * 1e9)), 0)
    return Duration(sec=total // _NANO, nanosec=total % _NANO)


def copy_header(header, frame_id=None):
    """Return a copy of ``header`` (its frame replaced by ``frame_id`` when given)."""
    return Header(stamp=Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec),
                  frame_id=header.frame_id if frame_id is None else frame_id)


#: The signed tool axes that can point along the spray direction (the ``nozzle_axis`` values).
NOZZLE_AXES = ('+x', '-x', '+y', '-y', '+z', '-z')


def _nozzle_axis_index(nozzle_axis):
    if nozzle_axis not in NOZZLE_AXES:
        raise ValueError(f'nozzle_axis must be one of {NOZZLE_AXES}, got {nozzle_axis!r}')
    return 'xyz'.index(nozzle_axis[1]), (1.0 if nozzle_axis[0] == '+' else -1.0)


def _fill_invalid(vectors, valid):
    """Replace rows where ``valid`` is False with the nearest earlier valid row (else later)."""
    if valid.all() or not valid.any():
        return vectors
    index = np.where(valid, np.arange(len(valid)), -1)
    np.maximum.accumulate(index, out=index)  # last valid row at or before each row
    first = int(np.argmax(valid))
    index[index < 0] = first
    return vectors[index]


def _any_perpendicular(directions):
    """Return a unit vector perpendicular to each unit row of ``directions`` (K, 3)."""
    helper = np.where(np.abs(directions[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    perpendicular = np.cross(directions, helper)
    return perpendicular / np.linalg.norm(perpendicular, axis=1, keepdims=True)


def tool_rotations(positions, directions, nozzle_axis='+z'):
    """
    Return tool rotation matrices ``(K, 3, 3)`` (columns: tool axes in the message frame).

    ``positions`` ``(K, 3)`` is the path (metres) and ``directions`` ``(K, 3)`` the spray
    directions; see the module docstring for the convention.
    """
    positions = np.asarray(positions, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    count = len(positions)
    axis, sign = _nozzle_axis_index(nozzle_axis)
    spray = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True), 1e-12)
    if count == 0:
        return np.zeros((0, 3, 3))
    ahead = positions[np.minimum(np.arange(count) + 1, count - 1)]
    behind = positions[np.maximum(np.arange(count) - 1, 0)]
    tangent = ahead - behind  # (K, 3) central differences
    span = float(np.ptp(positions, axis=0).max()) if count > 1 else 0.0
    moving = np.linalg.norm(tangent, axis=1) > max(span, 1e-3) * 1e-9
    tangent = _fill_invalid(tangent, moving) if moving.any() else _any_perpendicular(spray)
    lateral = tangent - (tangent * spray).sum(axis=1, keepdims=True) * spray  # (K, 3)
    norms = np.linalg.norm(lateral, axis=1)
    usable = norms > 1e-6 * np.maximum(np.linalg.norm(tangent, axis=1), 1e-12)
    if not usable.any():
        lateral = _any_perpendicular(spray)
    elif not usable.all():
        # Carry the nearest usable axis into the unusable rows, re-orthogonalised there.
        lateral = _fill_invalid(lateral / np.maximum(norms, 1e-300)[:, None], usable)
        lateral = lateral - (lateral * spray).sum(axis=1, keepdims=True) * spray
        bad = np.linalg.norm(lateral, axis=1) < 1e-9
        lateral[bad] = _any_perpendicular(spray[bad])
    lateral /= np.linalg.norm(lateral, axis=1, keepdims=True)
    # Sign continuity: flip wherever the axis would turn by more than 90 degrees in one step.
    flips = np.concatenate([[0], ((lateral[1:] * lateral[:-1]).sum(axis=1) < 0).astype(int)])
    lateral *= np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]

    rotations = np.empty((count, 3, 3))
    nozzle_world = sign * spray  # world image of the +axis tool basis vector
    rotations[:, :, axis] = nozzle_world
    rotations[:, :, (axis + 1) % 3] = lateral
    rotations[:, :, (axis + 2) % 3] = np.cross(nozzle_world, lateral)
    return rotations


def quaternions_of(rotations):
    """Return sign-continuous quaternions ``(K, 4)`` (x, y, z, w) of ``rotations`` (K, 3, 3)."""
    if len(rotations) == 0:
        return np.zeros((0, 4))
    quaternions = Rotation.from_matrix(rotations).as_quat()  # (K, 4) scalar last
    if quaternions[0, 3] < 0:
        quaternions[0] *= -1.0
    flips = np.concatenate([[0], ((quaternions[1:] * quaternions[:-1]).sum(axis=1) < 0)
                            .astype(int)])
    quaternions *= np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)[:, None]
    return quaternions


def _angular_velocities_from_quaternions(quaternions, times):
    """Return the angular velocity ``(K, 3)`` rad/s (world frame) of quaternions (x, y, z, w)."""
    count = len(quaternions)
    if count < 2:
        return np.zeros((count, 3))
    after, before = quaternions[1:], quaternions[:-1]
    # Relative rotation after * conj(before), as (x, y, z, w) per step.
    vector = (before[:, 3:] * after[:, :3] - after[:, 3:] * before[:, :3]
              - np.cross(after[:, :3], before[:, :3]))  # (K-1, 3)
    scalar = (after * before).sum(axis=1)  # (K-1,)
    sign = np.where(scalar < 0, -1.0, 1.0)  # shortest rotation
    vector, scalar = vector * sign[:, None], scalar * sign
    norm = np.linalg.norm(vector, axis=1)
    angle = 2.0 * np.arctan2(norm, scalar)  # (K-1,) rad
    factor = np.where(norm > 1e-12, angle / np.maximum(norm, 1e-300), 2.0)
    middle = vector * (factor / np.maximum(np.diff(times), 1e-12))[:, None]  # (K-1, 3)
    omega = np.empty((count, 3))
    omega[0], omega[-1] = middle[0], middle[-1]
    omega[1:-1] = 0.5 * (middle[1:] + middle[:-1])
    return omega


def angular_velocities_of(rotations, times):
    """Return the frame's angular velocity ``(K, 3)`` rad/s from rotations over ``times``."""
    if len(rotations) == 0:
        return np.zeros((0, 3))
    return _angular_velocities_from_quaternions(
        Rotation.from_matrix(rotations).as_quat(), np.asarray(times, dtype=np.float64))


@dataclass
class ToolSamples:
    """TCP samples of one retimed path: times, positions, quaternions, twists, accelerations."""

    t: np.ndarray                 # (K,) s from the path's start
    positions: np.ndarray         # (K, 3) TCP positions, m
    quaternions: np.ndarray       # (K, 4) x, y, z, w
    velocities: np.ndarray        # (K, 3) m/s
    accelerations: np.ndarray     # (K, 3) m/s^2
    angular_velocities: np.ndarray      # (K, 3) rad/s
    angular_accelerations: np.ndarray   # (K, 3) rad/s^2


def tool_samples(trajectory, tcp_standoff=0.0, nozzle_axis='+z'):
    """Return :class:`ToolSamples` of an ``execution.Trajectory`` (TCP = point - standoff dir)."""
    t = np.asarray(trajectory.t, dtype=np.float64)
    points = np.asarray(trajectory.positions, dtype=np.float64)
    directions = np.asarray(trajectory.directions, dtype=np.float64)
    directions = directions / np.maximum(np.linalg.norm(directions, axis=1, keepdims=True),
                                         1e-12)
    velocities = np.asarray(trajectory.velocities, dtype=np.float64)
    accelerations = np.asarray(trajectory.accelerations, dtype=np.float64)
    quaternions = quaternions_of(tool_rotations(points, directions, nozzle_axis))
    omega = _angular_velocities_from_quaternions(quaternions, t)
    alpha = np.gradient(omega, t, axis=0) if len(t) > 2 else np.zeros_like(omega)
    positions = points
    if tcp_standoff:
        positions = points - tcp_standoff * directions
        if len(t) > 2:
            direction_rate = np.gradient(directions, t, axis=0)  # (K, 3) 1/s
            velocities = velocities - tcp_standoff * direction_rate
            accelerations = accelerations - tcp_standoff * np.gradient(direction_rate, t,
                                                                       axis=0)
    return ToolSamples(t=t, positions=positions, quaternions=quaternions,
                       velocities=velocities, accelerations=accelerations,
                       angular_velocities=omega, angular_accelerations=alpha)


def _vector3(values):
    return Vector3(x=float(values[0]), y=float(values[1]), z=float(values[2]))


def _quaternion(values):
    return Quaternion(x=float(values[0]), y=float(values[1]), z=float(values[2]),
                      w=float(values[3]))


def path_message(samples, header):
    """Return a ``nav_msgs/Path`` of the TCP samples, pose stamps = header stamp + t."""
    message = Path(header=copy_header(header))
    poses = []
    for k in range(len(samples.t)):
        pose = PoseStamped()
        pose.header.frame_id = header.frame_id
        pose.header.stamp = stamp_plus(header.stamp, samples.t[k])
        position = samples.positions[k]
        pose.pose.position = Point(x=float(position[0]), y=float(position[1]),
                                   z=float(position[2]))
        pose.pose.orientation = _quaternion(samples.quaternions[k])
        poses.append(pose)
    message.poses = poses
    return message


def trajectory_message(samples, header):
    """Return a one-joint (``tcp``) ``MultiDOFJointTrajectory`` of the TCP samples."""
    message = MultiDOFJointTrajectory(header=copy_header(header), joint_names=[TCP_JOINT])
    points = []
    for k in range(len(samples.t)):
        point = MultiDOFJointTrajectoryPoint()
        point.transforms = [Transform(translation=_vector3(samples.positions[k]),
                                      rotation=_quaternion(samples.quaternions[k]))]
        point.velocities = [Twist(linear=_vector3(samples.velocities[k]),
                                  angular=_vector3(samples.angular_velocities[k]))]
        point.accelerations = [Twist(linear=_vector3(samples.accelerations[k]),
                                     angular=_vector3(samples.angular_accelerations[k]))]
        point.time_from_start = duration_of(samples.t[k])
        points.append(point)
    message.points = points
    return message


def spray_message(trajectory, header):
    """
    Return the spray gun's on/off signal of a retimed path as a ``JointTrajectory``.

    One joint, ``spray_gun`` (:data:`GUN_JOINT`), position 1.0 = firing, 0.0 = off, as a step
    signal: each point's value holds until the next point's ``time_from_start`` (the same
    clock as the path's trajectory). Points: t = 0, every sample where the state changes,
    and the last sample (off). The gun fires where ``Trajectory.spraying`` is set: on the
    input path (not its overtravel) at the constant spray speed (within ``SPRAY_SPEED_BAND``).
    """
    message = JointTrajectory(header=copy_header(header), joint_names=[GUN_JOINT])
    firing = np.asarray(trajectory.spraying, dtype=bool)  # (K,)
    if not len(firing):
        return message
    switches = np.flatnonzero(np.diff(firing.astype(np.int8))) + 1  # first sample of a state
    rows = np.unique(np.concatenate([[0], switches, [len(firing) - 1]]))
    values = firing[rows].astype(np.float64)
    values[-1] = 0.0  # off at the end of the path
    message.points = [JointTrajectoryPoint(positions=[float(value)],
                                           time_from_start=duration_of(trajectory.t[row]))
                      for row, value in zip(rows.tolist(), values.tolist())]
    return message


def spray_windows(message):
    """Return the firing intervals ``[(t_on, t_off), ...]`` (s) of a :func:`spray_message`."""
    windows, start = [], None
    for point in message.points:
        t = point.time_from_start.sec + point.time_from_start.nanosec * 1e-9
        if point.positions[0] > 0.5 and start is None:
            start = t
        elif point.positions[0] <= 0.5 and start is not None:
            windows.append((start, t))
            start = None
    return windows


def empty_spray(header):
    """Return an empty spray-gun ``JointTrajectory`` (clears an unused slot)."""
    return JointTrajectory(header=copy_header(header), joint_names=[GUN_JOINT])


def empty_path(header):
    """Return an empty ``nav_msgs/Path`` (clears a slot the current plan does not use)."""
    return Path(header=copy_header(header))


def empty_trajectory(header):
    """Return an empty ``MultiDOFJointTrajectory`` (clears an unused slot)."""
    return MultiDOFJointTrajectory(header=copy_header(header), joint_names=[TCP_JOINT])


def plan_label(plan_id):
    """Return the label that carries a plan id (``plan <id>``) on the confidences and markers."""
    return f'plan {plan_id}'


def plan_id_of(confidences):
    """Return the plan id a confidences message carries, or None (an older sender's)."""
    for dimension in confidences.layout.dim[1:]:
        if dimension.label.startswith('plan '):
            return dimension.label[len('plan '):]
    return None


def confidences_message(confidences, plan_id=None):
    """
    Return a ``std_msgs/Float32MultiArray`` with one value per path (dimension 'paths').

    With ``plan_id`` the layout has a second dimension of size 1 labelled ``plan <id>`` (the
    array is K x 1, the same K values in the same order).
    """
    values = [float(value) for value in np.asarray(confidences, dtype=np.float64)]
    message = Float32MultiArray()
    message.layout.dim = [MultiArrayDimension(label='paths', size=len(values),
                                              stride=len(values))]
    if plan_id is not None:
        message.layout.dim.append(MultiArrayDimension(label=plan_label(plan_id), size=1,
                                                      stride=1))
    message.data = values
    return message


def confidence_colour(confidence):
    """Return the marker colour of a path: red at confidence 0 through yellow to green at 1."""
    value = float(np.clip(confidence, 0.0, 1.0))
    return ColorRGBA(r=float(min(1.0, 2.0 * (1.0 - value))), g=float(min(1.0, 2.0 * value)),
                     b=0.1, a=1.0)


def marker_array(plan, header, arrows_per_path=8, arrow_length=0.05, line_width=0.005,
                 tcp_standoff=0.0, max_strip_points=128):
    """
    Return a ``MarkerArray``: DELETEALL, then per path a LINE_STRIP and nozzle ARROWs.

    Line strips (namespace ``paths``, id k) run through the deposition points (at most
    ``max_strip_points``, evenly spread, ends included) coloured by confidence; arrows
    (namespace ``nozzle``) point along the spray direction and end at the deposition point
    (starting at the TCP when ``tcp_standoff`` is larger than their length). Every marker's
    ``text`` is ``plan <plan id>``.
    """
    header = copy_header(header)
    label = plan_label(plan.plan_id)  # every marker's text: which plan drew it
    markers = [Marker(header=header, action=Marker.DELETEALL, text=label)]
    arrow_id = 0
    for k, path in enumerate(plan.paths):
        colour = confidence_colour(plan.confidences[k])
        strip = Marker(header=header, ns='paths', id=k, type=Marker.LINE_STRIP,
                       action=Marker.ADD, text=label)
        strip.pose.orientation.w = 1.0
        strip.scale.x = float(line_width)
        strip.color = colour
        rows = np.unique(np.linspace(0, len(path) - 1, min(len(path), max_strip_points))
                         .round().astype(int))
        strip.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                        for p in path[rows, :3].tolist()]
        markers.append(strip)
        length = max(float(arrow_length), float(tcp_standoff))
        count = max(1, min(int(arrows_per_path), len(path)))
        for row in np.linspace(0, len(path) - 1, count).round().astype(int):
            tip, direction = path[row, :3], path[row, 3:]
            tail = tip - length * direction
            arrow = Marker(header=header, ns='nozzle', id=arrow_id, type=Marker.ARROW,
                           action=Marker.ADD, text=label)
            arrow.pose.orientation.w = 1.0
            arrow.points = [Point(x=float(tail[0]), y=float(tail[1]), z=float(tail[2])),
                            Point(x=float(tip[0]), y=float(tip[1]), z=float(tip[2]))]
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.004, 0.008, 0.01
            arrow.color = colour
            markers.append(arrow)
            arrow_id += 1
    return MarkerArray(markers=markers)


@dataclass
class PlanMessages:
    """Every message of one plan, ready to publish together."""

    paths: list           # nav_msgs/Path per path, execution order (or its CDR bytes)
    trajectories: list    # trajectory_msgs/MultiDOFJointTrajectory per path (or bytes)
    spray: list           # trajectory_msgs/JointTrajectory per path: the gun's on/off signal
    confidences: Float32MultiArray
    markers: MarkerArray


def plan_messages(plan, header, tcp_standoff=0.0, nozzle_axis='+z', serialized=False):
    """
    Return :class:`PlanMessages` for ``plan`` with ``header`` (stamp and frame) on each.

    ``tcp_standoff`` (m) and ``nozzle_axis`` are the node's parameters. With ``serialized``
    the paths and trajectories are CDR bytes (``foldpath_ros.ros.cdr``, identical on the
    wire, ~100x faster to build), ready for ``Publisher.publish``.
    """
    standoff, axis = float(tcp_standoff), nozzle_axis
    to_path = cdr.serialize_path if serialized else path_message
    to_trajectory = cdr.serialize_trajectory if serialized else trajectory_message
    paths, trajectories, spray = [], [], []
    for trajectory in plan.trajectories:
        samples = tool_samples(trajectory, standoff, axis)
        paths.append(to_path(samples, header))
        trajectories.append(to_trajectory(samples, header))
        spray.append(spray_message(trajectory, header))
    return PlanMessages(paths=paths, trajectories=trajectories, spray=spray,
                        confidences=confidences_message(plan.confidences, plan.plan_id),
                        markers=marker_array(plan, header, tcp_standoff=standoff))
