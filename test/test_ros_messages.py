"""
Plan -> ROS messages, with in-memory messages only (no rclpy.init).

Orientation expectations are worked out by hand for axis-aligned paths; the general cases
check the defining properties (nozzle axis = spray direction, tool x along the tangent,
right-handed orthonormal frames, no roll flip between consecutive poses).
"""
from builtin_interfaces.msg import Time
from foldpath_ros.execution import retime_path, RetimeLimits
from foldpath_ros.planner import Plan, PlannerSettings
from foldpath_ros.ros import cdr, messages
from nav_msgs.msg import Path
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from scipy.spatial.transform import Rotation
from std_msgs.msg import Header
from trajectory_msgs.msg import MultiDOFJointTrajectory
from visualization_msgs.msg import Marker


def _straight(length=0.4, count=40, direction=(0.0, 0.0, -1.0)):
    path = np.zeros((count, 6))
    path[:, 0] = np.linspace(0.0, length, count)
    path[:, 3:] = direction
    return path  # (T, 6) along +x


def _raster():
    """Two passes joined by a semicircular U-turn in the z = 0 plane, spraying down."""
    arc = np.linspace(0.0, np.pi, 30)[1:-1]
    xy = np.concatenate([
        np.c_[np.linspace(0.0, 0.4, 40), np.zeros(40)],
        np.c_[0.4 + 0.05 * np.sin(arc), 0.05 - 0.05 * np.cos(arc)],
        np.c_[np.linspace(0.4, 0.0, 40), np.full(40, 0.1)]])
    path = np.zeros((len(xy), 6))
    path[:, :2] = xy
    path[:, 5] = -1.0
    return path


def test_stamp_arithmetic_is_exact():
    """stamp_plus carries nanoseconds into seconds exactly; duration_of likewise."""
    stamp = Time(sec=10, nanosec=999_999_000)
    later = messages.stamp_plus(stamp, 0.0025)
    assert (later.sec, later.nanosec) == (11, 2_499_000)
    assert (messages.duration_of(1.5).sec, messages.duration_of(1.5).nanosec) == (1, 5e8)


def test_orientation_of_a_straight_downward_pass():
    """Spray -z, travel +x, nozzle +z: tool x = +x, y = z cross x = -y: 180 deg about x."""
    path = _straight()
    rotations = messages.tool_rotations(path[:, :3], path[:, 3:], '+z')
    expected = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(rotations, np.broadcast_to(expected, rotations.shape),
                               atol=1e-12)
    quaternions = messages.quaternions_of(rotations)
    np.testing.assert_allclose(np.abs(quaternions), [[1.0, 0.0, 0.0, 0.0]] * len(path),
                               atol=1e-12)


@pytest.mark.parametrize('axis,column,tangent_column', [
    ('+z', 2, 0), ('-z', 2, 0), ('+x', 0, 1), ('-x', 0, 1), ('+y', 1, 2), ('-y', 1, 2)])
def test_nozzle_axis_parameter(axis, column, tangent_column):
    """The chosen signed tool axis maps to the spray direction, the next one to the tangent."""
    path = _straight(direction=(0.0, 0.6, -0.8))
    rotations = messages.tool_rotations(path[:, :3], path[:, 3:], axis)
    sign = 1.0 if axis[0] == '+' else -1.0
    np.testing.assert_allclose(sign * rotations[:, :, column], path[:, 3:], atol=1e-12)
    np.testing.assert_allclose(rotations[:, :, tangent_column],
                               np.broadcast_to([1.0, 0.0, 0.0], (len(path), 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
    with pytest.raises(ValueError, match='nozzle_axis'):
        messages.tool_rotations(path[:, :3], path[:, 3:], 'z')


def _frames_ok(rotations, directions):
    identity = np.einsum('kij,kil->kjl', rotations, rotations)
    np.testing.assert_allclose(identity, np.broadcast_to(np.eye(3), identity.shape),
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-9)
    np.testing.assert_allclose(rotations[:, :, 2], directions, atol=1e-9)


def test_u_turn_roll_follows_the_tangent_without_flips():
    """
    Around a U-turn tool x turns with the path in small steps, never flipping.

    On the return pass it points along -x: it followed the turn instead of flipping.
    """
    trajectory = retime_path(_raster(), RetimeLimits(control_period=0.01))
    rotations = messages.tool_rotations(trajectory.positions, trajectory.directions)
    _frames_ok(rotations, trajectory.directions)
    x_axes = rotations[:, :, 0]
    steps = np.degrees(np.arccos(np.clip((x_axes[1:] * x_axes[:-1]).sum(axis=1), -1, 1)))
    assert steps.max() < 15.0, steps.max()
    speed = np.linalg.norm(trajectory.velocities, axis=1)
    moving = speed > 1e-3
    tangent = trajectory.velocities[moving] / speed[moving, None]
    # On the moving samples tool x is the (unit, horizontal) direction of travel.
    np.testing.assert_allclose(x_axes[moving], tangent, atol=2e-2)
    assert x_axes[-1] @ [-1.0, 0.0, 0.0] > 0.99
    quaternions = messages.quaternions_of(rotations)
    assert ((quaternions[1:] * quaternions[:-1]).sum(axis=1) > 0).all()


def test_cusp_and_standstill_keep_roll_continuous():
    """A path that reverses in place (cusp) and repeats poses keeps tool x continuous."""
    forward = _straight(0.2, 20)
    backward = forward[::-1].copy()
    positions = np.concatenate([forward[:1], forward, backward, backward[-1:]])[:, :3]
    directions = np.broadcast_to([0.0, 0.0, -1.0], positions.shape)
    rotations = messages.tool_rotations(positions, directions)
    _frames_ok(rotations, directions)
    x_axes = rotations[:, :, 0]
    assert ((x_axes[1:] * x_axes[:-1]).sum(axis=1) > 0.999).all()


def test_tangent_parallel_to_spray_carries_previous_axis():
    """Where the path moves along the spray direction, the last usable x axis is kept."""
    positions = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.2, 0, -0.1], [0.2, 0, -0.2]],
                         float)
    directions = np.broadcast_to([0.0, 0.0, -1.0], positions.shape)
    rotations = messages.tool_rotations(positions, directions)
    _frames_ok(rotations, directions)
    np.testing.assert_allclose(rotations[:, :, 0], np.broadcast_to([1.0, 0, 0], (5, 3)),
                               atol=1e-9)


def _plan(paths, control_period=0.01):
    limits = RetimeLimits(control_period=control_period)
    trajectories = [retime_path(path, limits) for path in paths]
    return Plan(plan_id='abc', paths=paths, confidences=np.linspace(0.9, 0.6, len(paths)),
                trajectories=trajectories, query_indices=np.arange(len(paths)),
                was_reversed=np.zeros(len(paths), bool), timings={}, transit_distance=0.0,
                cell_time=0.0, settings=PlannerSettings().replace(control_period=control_period),
                num_input_points=0, num_finite_points=0, centre=np.zeros(3), scale=1.0)


def test_path_and_trajectory_messages():
    """Headers copied, pose stamps = stamp + t, transforms = TCP poses, twists finite."""
    plan = _plan([_straight(), _raster()])
    header = Header(frame_id='part', stamp=Time(sec=100, nanosec=900_000_000))
    bundle = messages.plan_messages(plan, header, tcp_standoff=0.12)
    assert len(bundle.paths) == len(bundle.trajectories) == 2
    for path_msg, trajectory_msg, trajectory in zip(bundle.paths, bundle.trajectories,
                                                    plan.trajectories):
        assert path_msg.header.frame_id == trajectory_msg.header.frame_id == 'part'
        assert (path_msg.header.stamp.sec, path_msg.header.stamp.nanosec) == (100, 9e8)
        assert len(path_msg.poses) == len(trajectory_msg.points) == len(trajectory.t)
        stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9
                           for p in path_msg.poses])
        np.testing.assert_allclose(stamps - 100.9, trajectory.t, atol=1e-9)
        offsets = np.array([q.time_from_start.sec + q.time_from_start.nanosec * 1e-9
                            for q in trajectory_msg.points])
        np.testing.assert_allclose(offsets, trajectory.t, atol=1e-9)
        positions = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                              for p in path_msg.poses])
        np.testing.assert_allclose(positions, trajectory.positions
                                   - 0.12 * trajectory.directions, atol=1e-12)
        quaternions = np.array([[p.pose.orientation.x, p.pose.orientation.y,
                                 p.pose.orientation.z, p.pose.orientation.w]
                                for p in path_msg.poses])
        nozzle = Rotation.from_quat(quaternions).apply([0.0, 0.0, 1.0])
        np.testing.assert_allclose(nozzle, trajectory.directions, atol=1e-9)
        translations = np.array([[q.transforms[0].translation.x, q.transforms[0].translation.y,
                                  q.transforms[0].translation.z] for q in trajectory_msg.points])
        np.testing.assert_allclose(translations, positions, atol=1e-12)
        velocities = np.array([[q.velocities[0].linear.x, q.velocities[0].linear.y,
                                q.velocities[0].linear.z] for q in trajectory_msg.points])
        # Spray direction constant here, so the TCP moves with the deposition point.
        np.testing.assert_allclose(velocities, trajectory.velocities, atol=1e-9)
        assert trajectory_msg.joint_names == ['tcp']


def test_angular_velocity_of_a_turning_nozzle():
    """A nozzle turning about z at a constant rate: the twist's angular part is that rate."""
    times = np.linspace(0.0, 1.0, 101)
    angle = 0.5 * times  # rad, 0.5 rad/s about +z
    rotations = Rotation.from_euler('z', angle[:, None]).as_matrix()
    omega = messages.angular_velocities_of(rotations, times)
    np.testing.assert_allclose(omega, np.broadcast_to([0.0, 0.0, 0.5], omega.shape),
                               atol=1e-9)


def test_confidences_markers_and_empty_slots():
    """Confidences in path order; markers DELETEALL first, strips and arrows coloured."""
    plan = _plan([_straight(), _raster()])
    header = Header(frame_id='part')
    bundle = messages.plan_messages(plan, header)
    np.testing.assert_allclose(bundle.confidences.data, [0.9, 0.6], atol=1e-6)
    assert bundle.confidences.layout.dim[0].size == 2
    markers = bundle.markers.markers
    assert markers[0].action == Marker.DELETEALL
    strips = [m for m in markers if m.ns == 'paths']
    arrows = [m for m in markers if m.ns == 'nozzle']
    assert [m.type for m in strips] == [Marker.LINE_STRIP] * 2
    assert len(strips[1].points) == len(plan.paths[1])  # 108 waypoints, under the cap
    capped = messages.marker_array(plan, header, max_strip_points=50).markers[2:]
    capped = [m for m in capped if m.ns == 'paths'][0]
    assert len(capped.points) == 50  # evenly spread, ends included
    np.testing.assert_allclose([capped.points[-1].x, capped.points[-1].y],
                               plan.paths[1][-1, :2])
    assert strips[0].color.r < strips[1].color.r  # higher confidence is less red
    assert len({m.id for m in arrows}) == len(arrows) == 16
    for arrow in arrows:
        tail, tip = (np.array([p.x, p.y, p.z]) for p in arrow.points)
        np.testing.assert_allclose((tip - tail) / np.linalg.norm(tip - tail), [0, 0, -1],
                                   atol=1e-9)
        assert all(m.header.frame_id == 'part' for m in markers)
    assert not messages.empty_path(header).poses
    assert not messages.empty_trajectory(header).points
    assert messages.empty_path(header).header.frame_id == 'part'


@pytest.mark.parametrize('frame', ['', 'a', 'ab', 'abc', 'abcd', 'abcde', 'robot_base_link'])
def test_cdr_bytes_equal_the_object_messages(frame):
    """The vectorised CDR writer deserialises (rclpy) to exactly the object-built messages."""
    trajectory = retime_path(_raster(), RetimeLimits(control_period=0.02))
    samples = messages.tool_samples(trajectory, 0.1)
    header = Header(frame_id=frame, stamp=Time(sec=7, nanosec=999_999_990))
    fields = ('t', 'positions', 'quaternions', 'velocities', 'accelerations',
              'angular_velocities', 'angular_accelerations')
    for count in (0, 1, 2, 3, len(samples.t)):
        part = messages.ToolSamples(*[getattr(samples, name)[:count] for name in fields])
        path = deserialize_message(cdr.serialize_path(part, header), Path)
        assert path == messages.path_message(part, header), count
        trajectory_msg = deserialize_message(cdr.serialize_trajectory(part, header),
                                             MultiDOFJointTrajectory)
        assert trajectory_msg == messages.trajectory_message(part, header), count
    assert len(path.poses) == len(samples.t) > 50


def test_serialized_plan_messages_match():
    """plan_messages(serialized=True) gives the bytes of the object messages."""
    plan = _plan([_straight(), _raster()])
    header = Header(frame_id='part', stamp=Time(sec=1, nanosec=5))
    objects = messages.plan_messages(plan, header, tcp_standoff=0.05)
    raw = messages.plan_messages(plan, header, tcp_standoff=0.05, serialized=True)
    for k in range(2):
        assert deserialize_message(raw.paths[k], Path) == objects.paths[k]
        assert deserialize_message(raw.trajectories[k], MultiDOFJointTrajectory) == \
            objects.trajectories[k]


def test_spray_signal_follows_the_retimed_spraying_flags():
    """The gun signal is 1 exactly where the trajectory sprays, 0 at the ends and afterwards."""
    limits = RetimeLimits(control_period=0.01, overtravel=0.05)
    trajectory = retime_path(_raster(), limits)
    header = Header(frame_id='part', stamp=Time(sec=7, nanosec=0))
    message = messages.spray_message(trajectory, header)
    assert message.joint_names == ['spray_gun'] and message.header.frame_id == 'part'
    times = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9
                      for p in message.points])
    values = np.array([p.positions[0] for p in message.points])
    assert (np.diff(times) > 0).all() and set(values.tolist()) <= {0.0, 1.0}
    assert values[0] == 0.0 and values[-1] == 0.0  # at rest and on the overtravel: off
    assert times[-1] == pytest.approx(trajectory.t[-1], abs=1e-9)
    # The step signal sampled at the trajectory's times reproduces its spraying flags.
    held = values[np.searchsorted(times, trajectory.t + 1e-9, side='right') - 1]
    expected = trajectory.spraying.astype(float)
    expected[-1] = 0.0
    np.testing.assert_array_equal(held, expected)
    windows = messages.spray_windows(message)
    assert windows and all(on < off for on, off in windows)
    fired = sum(off - on for on, off in windows)
    assert fired == pytest.approx(trajectory.spraying[:-1].sum() * 0.01, abs=0.011)
    assert not messages.empty_spray(header).points


def test_plan_messages_carry_one_spray_signal_per_path():
    """plan_messages gives a spray message per path, in execution order, with the header."""
    plan = _plan([_straight(), _raster()])
    header = Header(frame_id='part', stamp=Time(sec=3, nanosec=5))
    bundle = messages.plan_messages(plan, header, serialized=True)
    assert len(bundle.spray) == len(bundle.paths) == 2
    for message, trajectory in zip(bundle.spray, plan.trajectories):
        assert (message.header.stamp.sec, message.header.stamp.nanosec) == (3, 5)
        assert (messages.spray_windows(message) != []) == bool(trajectory.spraying.any())
