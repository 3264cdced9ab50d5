"""
Helpers for tests that talk to a live planner node over real DDS.

``PlannerProcess`` starts ``python -m foldpath_ros.ros.node`` as a child process (it inherits
the test's ROS_DOMAIN_ID / localhost discovery from conftest) and stops it with SIGINT.
``PlannerClient`` is the other side: an rclpy node in the test process, in its own context,
spun by a background executor thread, that publishes clouds, records every output of the
planner, calls ``replan`` and sets parameters. Every wait has a timeout.
"""
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid

REPO = Path(__file__).resolve().parents[1]
MAX_SLOTS = 16
_stamps = [1000]


def next_stamp():
    """Return a fresh ``builtin_interfaces/Time`` (seconds count up; non-zero nanoseconds)."""
    from builtin_interfaces.msg import Time

    _stamps[0] += 1
    return Time(sec=_stamps[0], nanosec=123_456_789)


def doc_section(name, heading):
    """Return the text of ``msg_docs/<name>`` from ``## <heading>`` to the next ``## ``."""
    text = (REPO / 'msg_docs' / name).read_text()
    section = text[text.index(f'## {heading}'):]
    return section[:section.index('\n## ', 4)]


def spin_until_shutdown(executor, context):
    """
    Spin ``executor`` until ``context`` is shut down (a client's ``close``).

    The shutdown can land while the executor builds its wait set, which raises ``RCLError``
    (context not valid) rather than ``ExternalShutdownException``: both end the spin then.
    """
    from rclpy.executors import ExternalShutdownException

    try:
        executor.spin()
    except ExternalShutdownException:
        pass
    except Exception:  # noqa: B902 - RCLError from a wait set built during the shutdown
        if context.ok():
            raise


def wait_for_node(name, process, timeout=60.0):
    """Poll the ROS graph from this process until ``name`` appears; return the names seen."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    observer = rclpy.create_node(f'observer_{uuid.uuid4().hex[:8]}', context=context)
    seen = []
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if process.poll() is not None:
                break
            seen = observer.get_node_names()
            if name in seen:
                return seen
            time.sleep(0.2)
        return seen
    finally:
        observer.destroy_node()
        rclpy.try_shutdown(context=context)


def start_and_interrupt(command, name, env=None, delay=0.0):
    """
    Run ``command`` (a planner), wait for node ``name`` on the graph, ``delay`` s more, SIGINT.

    Returns ``(returncode, output)`` (stdout and stderr together); kills a process still
    running 30 s after the signal.
    """
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        seen = wait_for_node(name, process)
        assert name in seen, (
            f'{name} never appeared on the graph (saw {seen}); exit={process.poll()}')
        time.sleep(delay)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    return process.returncode, output


class PlannerProcess:
    """A planner node in a child process, in its own namespace."""

    def __init__(self, model_path, parameters=None, name=None):
        """Start the node with ``model_path`` and extra ``parameters`` (name -> value)."""
        self.name = name or f'planner_{uuid.uuid4().hex[:8]}'
        self.namespace = f'/t_{uuid.uuid4().hex[:8]}'
        self.log = tempfile.NamedTemporaryFile('w+', prefix=f'{self.name}_', suffix='.log',
                                               delete=False)
        command = [sys.executable, '-m', 'foldpath_ros.ros.node', '--ros-args',
                   '-r', f'__node:={self.name}', '-r', f'__ns:={self.namespace}',
                   '-p', f'model_path:={model_path}']
        for key, value in (parameters or {}).items():
            command += ['-p', f'{key}:={value}']
        env = dict(os.environ)
        env.setdefault('OMP_NUM_THREADS', '1')
        self.process = subprocess.Popen(command, stdout=self.log, stderr=subprocess.STDOUT,
                                        env=env, cwd=REPO)

    @property
    def fqn(self):
        """Return the node's fully qualified name."""
        return f'{self.namespace}/{self.name}'

    def topic(self, name):
        """Return the absolute name of the node's relative topic ``name``."""
        return f'{self.namespace}/{name}'

    def output(self):
        """Return what the node logged so far."""
        self.log.flush()
        return Path(self.log.name).read_text()

    def alive(self):
        """Return True while the child runs."""
        return self.process.poll() is None

    def interrupt(self, timeout=20.0):
        """Send SIGINT and return the exit status (kill after ``timeout``)."""
        if self.alive():
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(5)
                return 'killed after SIGINT timeout'
        return self.process.returncode


class PlannerClient:
    """The test side: publishes clouds and records the planner's outputs per topic."""

    def __init__(self, planner, cloud_reliability='reliable'):
        """Create a node in a fresh context and subscribe to every output of ``planner``."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                               ReliabilityPolicy)

        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMessage
        from rcl_interfaces.srv import GetParameters, SetParameters
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Float32MultiArray
        from std_srvs.srv import Trigger
        from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
        from visualization_msgs.msg import MarkerArray

        self.planner = planner
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'client_{uuid.uuid4().hex[:8]}', context=self.context)
        self.condition = threading.Condition()
        self.received = {}   # topic -> list of messages (arrival order)
        latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._subscriptions = []
        for slot in range(MAX_SLOTS):
            self._subscribe(PathMessage, f'paths/path_{slot:02d}', latched)
            self._subscribe(MultiDOFJointTrajectory, f'trajectories/path_{slot:02d}', latched)
            self._subscribe(JointTrajectory, f'spray/path_{slot:02d}', latched)
        self._subscribe(Float32MultiArray, 'confidences', latched)
        self._subscribe(MarkerArray, 'markers', latched)
        self._subscribe(DiagnosticArray, '/diagnostics', 10, absolute=True)
        reliability = (ReliabilityPolicy.RELIABLE if cloud_reliability == 'reliable'
                       else ReliabilityPolicy.BEST_EFFORT)
        self.cloud_pub = self.node.create_publisher(
            PointCloud2, planner.topic('cloud'),
            QoSProfile(depth=5, history=HistoryPolicy.KEEP_LAST, reliability=reliability))
        self.replan_client = self.node.create_client(Trigger, planner.topic('replan'))
        self.set_client = self.node.create_client(SetParameters,
                                                  f'{planner.fqn}/set_parameters')
        self.get_client = self.node.create_client(GetParameters,
                                                  f'{planner.fqn}/get_parameters')
        self._trigger_type = Trigger
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()

    def _spin(self):
        spin_until_shutdown(self.executor, self.context)

    def _subscribe(self, kind, name, qos, absolute=False):
        topic = name if absolute else self.planner.topic(name)

        def record(msg, topic=topic):
            with self.condition:
                self.received.setdefault(topic, []).append(msg)
                self.condition.notify_all()
        self._subscriptions.append(self.node.create_subscription(kind, topic, record, qos))

    def messages(self, name):
        """Return the messages received on the planner's relative topic ``name``."""
        topic = name if name.startswith('/') else self.planner.topic(name)
        with self.condition:
            return list(self.received.get(topic, []))

    def latest(self, name):
        """Return the newest message on ``name`` or None."""
        messages = self.messages(name)
        return messages[-1] if messages else None

    def wait_for(self, predicate, timeout, what='condition'):
        """Wait until ``predicate()`` is truthy; return its value or raise AssertionError."""
        deadline = time.monotonic() + timeout
        with self.condition:
            while True:
                value = predicate()
                if value:
                    return value
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.planner.alive():
                    raise AssertionError(
                        f'timed out after {timeout} s waiting for {what}; planner alive: '
                        f'{self.planner.alive()}\n--- planner log ---\n'
                        f'{self.planner.output()[-3000:]}')
                self.condition.wait(min(remaining, 0.1))

    def wait_ready(self, timeout=120.0):
        """Wait until the planner's replan service is available."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.planner.alive():
                break
            if self.replan_client.wait_for_service(timeout_sec=0.5):
                return
        raise AssertionError(f'planner never offered replan; log:\n{self.planner.output()}')

    def plan_for(self, stamp, timeout=30.0):
        """
        Wait for every output of the plan of the cloud stamped ``stamp``; return them.

        Returns a dict: 'markers', 'paths', 'trajectories' and 'spray' (the non-empty slots,
        in order), 'cleared' (slots whose path and spray signal are empty messages with this
        stamp), 'confidences'.
        """
        def same(header):
            return (header.stamp.sec, header.stamp.nanosec) == (stamp.sec, stamp.nanosec)

        def markers():
            for msg in reversed(self.messages('markers')):
                if msg.markers and same(msg.markers[0].header):
                    return msg
            return None
        marker_msg = self.wait_for(markers, timeout, f'markers stamped {stamp}')
        count = sum(1 for m in marker_msg.markers if m.ns == 'paths')

        def complete():
            paths, trajectories, spray = [], [], []
            for slot in range(count):
                path = self.latest(f'paths/path_{slot:02d}')
                trajectory = self.latest(f'trajectories/path_{slot:02d}')
                gun = self.latest(f'spray/path_{slot:02d}')
                if path is None or trajectory is None or gun is None or not (
                        same(path.header) and same(trajectory.header) and same(gun.header)):
                    return None
                paths.append(path)
                trajectories.append(trajectory)
                spray.append(gun)
            confidences = self.latest('confidences')
            if confidences is None or len(confidences.data) != count:
                return None
            return paths, trajectories, spray, confidences
        paths, trajectories, spray, confidences = self.wait_for(complete, timeout,
                                                                f'{count} path slots')
        cleared = []
        for slot in range(count, MAX_SLOTS):
            path = self.latest(f'paths/path_{slot:02d}')
            gun = self.latest(f'spray/path_{slot:02d}')
            if (path is not None and same(path.header) and not path.poses
                    and gun is not None and same(gun.header) and not gun.points):
                cleared.append(slot)
        return {'markers': marker_msg, 'paths': paths, 'trajectories': trajectories,
                'spray': spray, 'confidences': list(confidences.data), 'cleared': cleared}

    def publish(self, cloud):
        """Publish a PointCloud2 on the planner's cloud topic."""
        self.cloud_pub.publish(cloud)

    def wait_subscribed(self, timeout=20.0):
        """Wait until the planner's cloud subscription is matched."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.cloud_pub.get_subscription_count() > 0:
                return
            time.sleep(0.05)
        raise AssertionError('planner never subscribed to the cloud topic')

    def replan(self, timeout=60.0):
        """Call replan; return the response (AssertionError on timeout)."""
        future = self.replan_client.call_async(self._trigger_type.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), f'replan not answered within {timeout} s'
        return future.result()

    def set_parameters(self, timeout=20.0, **values):
        """Set parameters on the planner; return the list of SetParametersResult."""
        from rclpy.parameter import Parameter

        from rcl_interfaces.srv import SetParameters

        assert self.set_client.wait_for_service(timeout_sec=timeout)
        request = SetParameters.Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()
                        for name, value in values.items()])
        future = self.set_client.call_async(request)
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), 'set_parameters not answered'
        return future.result().results

    def get_parameters(self, *names, timeout=20.0):
        """Return {name: value} of the planner's parameters."""
        from rclpy.parameter import parameter_value_to_python

        from rcl_interfaces.srv import GetParameters

        assert self.get_client.wait_for_service(timeout_sec=timeout)
        future = self.get_client.call_async(GetParameters.Request(names=list(names)))
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        assert done.wait(timeout), 'get_parameters not answered'
        return {name: parameter_value_to_python(value)
                for name, value in zip(names, future.result().values)}

    def diagnostics(self, predicate=None, timeout=10.0):
        """Return {key: value} of the planner's newest diagnostics status (matching)."""
        def find():
            for msg in reversed(self.messages('/diagnostics')):
                for status in msg.status:
                    if status.name == self.planner.fqn:
                        values = {kv.key: kv.value for kv in status.values}
                        values['_keys'] = [kv.key for kv in status.values]
                        values['_name'] = status.name
                        values['_level'] = status.level
                        values['_message'] = status.message
                        if predicate is None or predicate(values):
                            return values
            return None
        return self.wait_for(find, timeout, 'matching diagnostics')

    def close(self):
        """Shut the client down (context first, so the spinning thread returns)."""
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self._spinner.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()


class ReplanCaller:
    """
    Only a ``replan`` client, in its own context and executor thread.

    :class:`PlannerClient` deserialises every output of the planner in Python on one
    executor thread; under a burst of large plans that delays its own service responses.
    Answer times of the node are measured with this one instead.
    """

    def __init__(self, planner):
        """Create the client node for ``planner``'s replan service."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        from std_srvs.srv import Trigger

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'caller_{uuid.uuid4().hex[:8]}', context=self.context)
        self.client = self.node.create_client(Trigger, planner.topic('replan'))
        self._trigger = Trigger
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self._spin, daemon=True)
        self._spinner.start()
        assert self.client.wait_for_service(timeout_sec=30.0), 'no replan service'

    def _spin(self):
        spin_until_shutdown(self.executor, self.context)

    def call(self, timeout=60.0):
        """Call replan; return ``(seconds to the answer, response)``."""
        future = self.client.call_async(self._trigger.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        started = time.monotonic()
        assert done.wait(timeout), f'replan not answered within {timeout} s'
        return time.monotonic() - started, future.result()

    def close(self):
        """Shut the caller down."""
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self._spinner.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
