"""
The demo cell: a scanner stand-in that shows the planner node doing its job over DDS.

It publishes a part's point cloud (a procedural part, or a mesh file sampled on its surface)
on ``cloud``, waits for the planner's outputs (markers, every ``paths/path_NN`` and
``spray/path_NN`` slot, ``confidences``), calls ``replan`` and waits for the replanned outputs,
then prints a table (path, confidence, length, duration, time the gun is on) and writes a PNG
of the part with its paths.

Run beside a planner node (``scripts/demo.sh`` does both)::

    python -m foldpath_ros.ros.demo_cell [--category windows --seed 0 | --mesh part.obj]
        [--png demo.png] [--timeout 120] [--ros-args -r __ns:=/cell]

Exit status 0 when a plan with at least one path arrived and ``replan`` succeeded, 1 otherwise
(the reason on stderr).
"""
import argparse
import sys
import time

from builtin_interfaces.msg import Time
from foldpath_ros.ros.cloud import encode_cloud
from foldpath_ros.ros.messages import spray_windows
from nav_msgs.msg import Path as PathMessage
import numpy as np
import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray


class DemoError(RuntimeError):
    """The demo could not complete (the message says which step failed)."""


def parse_arguments(argv):
    """Parse the demo cell's own arguments (ROS arguments already removed)."""
    parser = argparse.ArgumentParser(prog='demo_cell', description=__doc__.split('\n\n')[0])
    parser.add_argument('--category', default='windows',
                        help='procedural part category (cuboids, windows, shelves, containers; '
                        'default windows: the category the shipped model paints best)')
    parser.add_argument('--seed', type=int, default=0, help='procedural part seed')
    parser.add_argument('--mesh', default=None, help='use this mesh file instead')
    parser.add_argument('--units', default='m', choices=('m', 'mm'), help='mesh length unit')
    parser.add_argument('--points', type=int, default=5120, help='cloud size (surface sample)')
    parser.add_argument('--frame', default='part', help='frame_id of the published cloud')
    parser.add_argument('--png', default='demo_cell.png', help='picture to write')
    parser.add_argument('--timeout', type=float, default=120.0,
                        help='seconds to wait for each step (planner start, plan, replan)')
    return parser.parse_args(argv)


def load_part(args):
    """Return ``(points (M, 3) m, vertices, faces, description)`` of the demo part."""
    from foldpath_ros.data.surface import sample_surface

    if args.mesh:
        from foldpath_ros.data.part_files import load_part_points

        points, mesh = load_part_points(args.mesh, args.units, args.points, args.seed)
        if mesh is None:
            return points, None, None, args.mesh
        return points, np.asarray(mesh.vertices), np.asarray(mesh.faces), args.mesh
    from foldpath_ros.data.parts import make_part

    part = make_part(args.category, args.seed)
    points = sample_surface(part.mesh.vertices, part.mesh.faces, args.points,
                            np.random.default_rng(args.seed))
    return (points, np.asarray(part.mesh.vertices), np.asarray(part.mesh.faces),
            f'{part.name} (procedural {args.category})')


def path_summary(path_msg):
    """Return ``(positions (K, 3), length m, duration s)`` of a received ``nav_msgs/Path``."""
    positions = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                          for p in path_msg.poses]).reshape(-1, 3)  # (K, 3)
    length = float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
    if path_msg.poses:
        first, last = path_msg.poses[0].header.stamp, path_msg.poses[-1].header.stamp
        duration = (last.sec - first.sec) + (last.nanosec - first.nanosec) * 1e-9
    else:
        duration = 0.0
    return positions, length, duration


class DemoCell(Node):
    """Publishes the part's cloud and collects the planner's outputs."""

    def __init__(self):
        """Create the cloud publisher, the latched output subscriptions and the client."""
        super().__init__('demo_cell')
        self.latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                  reliability=ReliabilityPolicy.RELIABLE,
                                  durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.cloud_pub = self.create_publisher(
            PointCloud2, 'cloud', QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self.markers, self.confidences, self.paths, self.spray = [], None, {}, {}
        self.create_subscription(MarkerArray, 'markers', self.markers.append, self.latched)
        self.create_subscription(Float32MultiArray, 'confidences', self._on_confidences,
                                 self.latched)
        self.replan_client = self.create_client(Trigger, 'replan')

    def _on_confidences(self, msg):
        self.confidences = msg

    def watch_slots(self, count):
        """Subscribe to path slots 0..count-1 (latched: the newest message arrives)."""
        for slot in range(count):
            if slot not in self.paths:
                self.paths[slot] = None
                self.spray[slot] = None
                self.create_subscription(
                    PathMessage, f'paths/path_{slot:02d}',
                    lambda msg, slot=slot: self.paths.__setitem__(slot, msg), self.latched)
                self.create_subscription(
                    JointTrajectory, f'spray/path_{slot:02d}',
                    lambda msg, slot=slot: self.spray.__setitem__(slot, msg), self.latched)

    def spin_until(self, predicate, timeout, what):
        """Spin until ``predicate()`` is truthy; return its value or raise DemoError."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            rclpy.spin_once(self, timeout_sec=0.05)
        raise DemoError(f'timed out after {timeout:.0f} s waiting for {what}')

    def wait_for_plan(self, stamp, markers_before, timeout):
        """Wait for markers (newer than ``markers_before``) and every slot of that plan."""
        def fresh_markers():
            for msg in self.markers[markers_before:]:
                if msg.markers and msg.markers[0].header.stamp == stamp:
                    return msg
            return None
        markers = self.spin_until(fresh_markers, timeout, "the planner's markers")
        count = sum(1 for marker in markers.markers if marker.ns == 'paths')
        self.watch_slots(count)

        def complete():
            paths = [self.paths.get(slot) for slot in range(count)]
            spray = [self.spray.get(slot) for slot in range(count)]
            if any(m is None or m.header.stamp != stamp for m in paths + spray):
                return None
            if self.confidences is None or len(self.confidences.data) != count:
                return None
            return paths, spray, list(self.confidences.data)
        return self.spin_until(complete, timeout,
                               f'{count} paths, their spray signals and confidences')

    def replan(self, timeout):
        """Call ``replan``; return its response or raise DemoError."""
        future = self.replan_client.call_async(Trigger.Request())
        rclpy.spin_until_future_complete(self, future, timeout_sec=timeout)
        if not future.done():
            raise DemoError(f'replan not answered within {timeout:.0f} s')
        return future.result()


def run(args):
    """Run the demo; return the exit status (raises DemoError on a failed step)."""
    from foldpath_ros.planner import format_table
    from foldpath_ros.planner.figure import render_plan

    points, vertices, faces, description = load_part(args)
    cell = DemoCell()
    try:
        print(f'demo cell: part {description}, {len(points)} points; waiting for the planner')
        if not cell.replan_client.wait_for_service(timeout_sec=args.timeout):
            raise DemoError(f'no planner offers {cell.replan_client.srv_name} '
                            f'(waited {args.timeout:.0f} s)')
        cell.spin_until(lambda: cell.cloud_pub.get_subscription_count() > 0, args.timeout,
                        'the planner to subscribe to the cloud')
        now = cell.get_clock().now().to_msg()
        stamp = Time(sec=now.sec, nanosec=now.nanosec)
        cloud = encode_cloud(points, frame_id=args.frame, stamp=stamp)
        started = time.monotonic()
        cell.cloud_pub.publish(cloud)
        paths, _, confidences = cell.wait_for_plan(stamp, 0, args.timeout)
        latency = time.monotonic() - started
        print(f'demo cell: plan received {latency * 1e3:.0f} ms after publishing the cloud: '
              f'{len(paths)} paths')

        before = len(cell.markers)
        response = cell.replan(args.timeout)
        if not response.success:
            raise DemoError(f'replan failed: {response.message}')
        print(f'demo cell: replan: {response.message}')
        paths, spray, confidences = cell.wait_for_plan(stamp, before, args.timeout)
        if not paths:
            raise DemoError('the planner published a plan with no path (all below the '
                            'confidence threshold?)')
        rows, polylines = [], []
        for k, (path_msg, gun, confidence) in enumerate(zip(paths, spray, confidences)):
            positions, length, duration = path_summary(path_msg)
            polylines.append(positions)
            firing = sum(off - on for on, off in spray_windows(gun))
            rows.append({'path': k, 'confidence': confidence, 'length': length,
                         'duration': duration, 'firing': firing})
        print(format_table(rows))
        total = sum(row['duration'] for row in rows)
        fired = sum(row['firing'] for row in rows)
        print(f'{len(rows)} paths, {total:.1f} s of motion, gun on for {fired:.1f} s, frame '
              f'{paths[0].header.frame_id}')
        render_plan(args.png, polylines, confidences, points=points, vertices=vertices,
                    faces=faces, title=f'{description}: {len(rows)} paths from the planner')
        print(f'demo cell: wrote {args.png}')
        return 0
    finally:
        cell.destroy_node()


def main(args=None):
    """Entry point: ``python -m foldpath_ros.ros.demo_cell [options] [--ros-args ...]``."""
    argv = sys.argv if args is None else args
    options = parse_arguments(remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    try:
        return run(options)
    except (DemoError, ValueError, FileNotFoundError) as error:
        print(f'demo cell: error: {error}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    finally:
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main())
