"""
A scanner stand-in: publish clouds of a given size, to check that they reach the planner.

``python -m foldpath_ros.ros.cloud_sender --topic /cloud --megabytes 1 5 20 --count 3``
publishes ``count`` clouds of each size (x, y, z FLOAT32, 12 bytes a point, a sphere of
0.3 m radius) with sensor-data QoS (best effort unless ``--reliable``), ``--period`` seconds
apart, after the topic has a subscriber. Run it with and without the publisher profile of
``msg_docs/scanner_fastdds.xml`` (``FASTRTPS_DEFAULT_PROFILES_FILE``) to see its effect;
the planner's ``/diagnostics`` count what arrived (``clouds received``) and what DDS reported
lost (``clouds lost in transport``). Each cloud's stamp is ``sec`` = its size in kB and
``nanosec`` = its index, so a receiver can tell them apart.
"""
import argparse
import sys
import time

import numpy as np


def sphere_cloud(megabytes, seed=0):
    """Return ``(M, 3)`` float32 points on a 0.3 m sphere making ``megabytes`` MB of data."""
    count = max(1, int(megabytes * 1e6 / 12))
    points = np.random.default_rng(seed).normal(size=(count, 3)).astype(np.float32)
    points *= 0.3 / np.linalg.norm(points, axis=1, keepdims=True)
    return points


def main(argv=None):
    """Publish the clouds; return 0, or 1 when no subscriber appeared within ``--wait`` s."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--topic', default='cloud')
    parser.add_argument('--megabytes', type=float, nargs='+', default=[1.0])
    parser.add_argument('--count', type=int, default=3)
    parser.add_argument('--period', type=float, default=1.0)
    parser.add_argument('--reliable', action='store_true')
    parser.add_argument('--wait', type=float, default=30.0)
    parser.add_argument('--frame', default='scanner')
    args, ros_args = parser.parse_known_args(argv)

    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from sensor_msgs.msg import PointCloud2

    from foldpath_ros.ros.cloud import encode_cloud

    rclpy.init(args=[sys.argv[0], *ros_args])
    node = rclpy.create_node('cloud_sender')
    qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                     reliability=(ReliabilityPolicy.RELIABLE if args.reliable
                                  else ReliabilityPolicy.BEST_EFFORT))
    publisher = node.create_publisher(PointCloud2, args.topic, qos)
    deadline = time.monotonic() + args.wait
    while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    status = 0
    if publisher.get_subscription_count() == 0:
        print(f'cloud_sender: no subscriber on {publisher.topic_name} within {args.wait} s',
              file=sys.stderr)
        status = 1
    else:
        time.sleep(0.5)  # let the discovery of every endpoint settle
        for megabytes in args.megabytes:
            msg = encode_cloud(sphere_cloud(megabytes), frame_id=args.frame)
            for index in range(args.count):
                msg.header.stamp.sec = int(round(megabytes * 1000))
                msg.header.stamp.nanosec = index
                publisher.publish(msg)
                print(f'sent {len(msg.data) / 1e6:.2f} MB cloud {index}', flush=True)
                time.sleep(args.period)
    node.destroy_node()
    rclpy.try_shutdown()
    return status


if __name__ == '__main__':
    sys.exit(main())
