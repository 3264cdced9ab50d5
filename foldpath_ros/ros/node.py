"""
The ``planner`` node: PointCloud2 in, ordered spray paths out, replanning on demand.

A thin adapter over :class:`foldpath_ros.planner.Planner`; the interface (topics, QoS,
parameters, service, diagnostics) is documented in ``msg_docs/planner_node.md`` and DESIGN §6.

Threading: the cloud subscription only stores the newest message (an older, not yet planned
one is dropped and counted); a worker thread decodes, validates, plans and publishes, so the
executor keeps answering clouds, ``replan`` calls and parameter requests while a plan runs.
``replan`` waits (at most ``replan_timeout`` seconds) for the plan it asked for.

Run: ``ros2 run foldpath_ros planner --ros-args -p model_path:=X.safetensors`` (or
``python -m foldpath_ros.ros.node --ros-args ...``).
"""
from dataclasses import dataclass
import math
import os
import sys
import threading
import time
import uuid

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from foldpath_ros import parallel
from foldpath_ros.planner import (NOZZLE_AXES, PlanInputError, Planner, PlannerSettings,
                                  shipped_model_path)
from foldpath_ros.ros import messages
from foldpath_ros.ros.cloud import CloudError, decode_cloud, MAX_CLOUD_POINTS
from foldpath_ros.ros.dds_profile import install_writer_profile
from nav_msgs.msg import Path as PathMessage
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
from visualization_msgs.msg import MarkerArray

RELIABILITIES = ('best_effort', 'reliable')
DEVICES_HELP = "'cpu', 'cuda', 'cuda:N' or 'auto'"

# Parameters that map one-to-one onto PlannerSettings fields.
_SETTINGS_PARAMETERS = (
    'confidence_threshold', 'max_paths', 'num_waypoints', 'input_points', 'nozzle_axis',
    'tcp_standoff', 'spray_speed', 'max_acceleration', 'max_jerk', 'max_angular_velocity',
    'max_angular_acceleration', 'control_period', 'path_smoothing', 'retime_workers')


class StartupError(RuntimeError):
    """The node cannot start: the model did not load (message names the path) or bad parameters."""


def valid_frame_id(frame_id):
    """Return the reason ``frame_id`` is unusable as a TF frame, or None when it is fine."""
    if not frame_id:
        return 'is empty'
    if any(character.isspace() or not character.isprintable() for character in frame_id):
        return f'{frame_id!r} contains whitespace or control characters'
    return None


def _float_range(low, high, description, read_only=False):
    return ParameterDescriptor(
        description=description, read_only=read_only,
        floating_point_range=[FloatingPointRange(from_value=float(low), to_value=float(high),
                                                 step=0.0)])


def _int_range(low, high, description, read_only=False):
    return ParameterDescriptor(
        description=description, read_only=read_only,
        integer_range=[IntegerRange(from_value=int(low), to_value=int(high), step=1)])


def _text(description, constraints='', read_only=False):
    return ParameterDescriptor(description=description, additional_constraints=constraints,
                               read_only=read_only)


@dataclass
class _Result:
    """Outcome of one planning request, handed back to a waiting ``replan`` call."""

    success: bool
    message: str


class _ReplanRequest:
    def __init__(self):
        self.done = threading.Event()
        self.result = None
        self.requested_at = time.perf_counter()

    def finish(self, result):
        self.result = result
        self.done.set()


class PlannerNode(Node):
    """The ``planner`` node (see the module docstring and msg_docs/planner_node.md)."""

    def __init__(self, node_name='planner', **kwargs):
        """Declare parameters, load the model (StartupError on failure), create the I/O."""
        super().__init__(node_name, **kwargs)
        try:
            self._declare_and_load()
        except ParameterException as error:
            self.destroy_node()
            raise StartupError(f'invalid parameter: {error}') from None
        except StartupError:
            self.destroy_node()
            raise
        self._lock = threading.Condition()
        self._pending_cloud = None
        self._replan_requests = []
        self._stopping = False
        self._latest = None  # (points, header, decode_ms) of the newest valid cloud
        self._live_slots = 0
        self._slot_publishers = []  # per slot: (Path, trajectory, spray signal) publishers
        self._stats = {'received': 0, 'dropped': 0, 'rejected': 0, 'planned': 0,
                       'plan_failures': 0}
        self._rejections = {}
        self._status = (DiagnosticStatus.OK, 'waiting for the first cloud')
        self._last_plan = None
        self._last_rejection = ''
        self._publish_lock = threading.Lock()

        self._latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                   reliability=ReliabilityPolicy.RELIABLE,
                                   durability=DurabilityPolicy.TRANSIENT_LOCAL)
        reliability = self.get_parameter('cloud_reliability').value
        cloud_qos = QoSProfile(
            depth=1, history=HistoryPolicy.KEEP_LAST, durability=DurabilityPolicy.VOLATILE,
            reliability=(ReliabilityPolicy.RELIABLE if reliability == 'reliable'
                         else ReliabilityPolicy.BEST_EFFORT))
        self._cloud_group = MutuallyExclusiveCallbackGroup()
        self._service_group = ReentrantCallbackGroup()
        self._timer_group = MutuallyExclusiveCallbackGroup()
        self._confidences_pub = self.create_publisher(Float32MultiArray, 'confidences',
                                                      self._latched)
        self._markers_pub = self.create_publisher(MarkerArray, 'markers', self._latched)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(PointCloud2, 'cloud', self._on_cloud, cloud_qos,
                                 callback_group=self._cloud_group)
        self.create_service(Trigger, 'replan', self._on_replan,
                            callback_group=self._service_group)
        self.create_timer(1.0, self._publish_diagnostics, callback_group=self._timer_group)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self._worker = threading.Thread(target=self._work, name='planner-worker', daemon=True)
        self._worker.start()
        self.get_logger().info(
            f'planner ready: model {self._model_path} on {self.planner.device} '
            f'({self.planner.config.num_queries} queries, input {self._settings().input_points}'
            f' points); cloud QoS {reliability}; auto_plan '
            f'{self.get_parameter("auto_plan").value}')

    # ----------------------------------------------------------------- parameters and model
    def _declare_and_load(self):
        """Declare model_path/device, load the model, then declare the rest with its sizes."""
        self._model_path = self.declare_parameter(
            'model_path', shipped_model_path(),
            _text('FoldPath checkpoint (X.safetensors with X.json beside it); default: the '
                  'shipped models/foldpath_small.safetensors', read_only=True)).value
        device = self.declare_parameter(
            'device', 'cpu', _text('Inference device', DEVICES_HELP, read_only=True)).value
        try:
            self.planner = Planner.from_checkpoint(self._model_path, device=device)
        except (OSError, ValueError, RuntimeError, KeyError) as error:
            text = ' '.join(str(error).split())
            if self._model_path not in text:
                text = f'{self._model_path}: {text}'
            raise StartupError(f'cannot load model {text}') from None
        config = self.planner.config
        defaults = PlannerSettings()
        first_centroids = config.encoder.set_abstraction[0].num_centroids
        self.declare_parameter('input_points', int(config.num_points), _int_range(
            first_centroids, max(65536, config.num_points),
            "Points the cloud is farthest-point-sampled to (default: the model's training "
            'size)', read_only=True))
        self.declare_parameter('max_cloud_points', MAX_CLOUD_POINTS, _int_range(
            1000, 100_000_000, 'Clouds above this many points are decimated with a uniform '
            'stride while decoding (bounded memory)', read_only=True))
        self.declare_parameter('cloud_reliability', 'best_effort', _text(
            'Reliability of the cloud subscription (sensor-data QoS, depth 1)',
            ' or '.join(RELIABILITIES), read_only=True))
        self.declare_parameter('confidence_threshold', defaults.confidence_threshold,
                               _float_range(0.0, 1.0, 'Paths below this confidence are dropped'))
        self.declare_parameter('max_paths', min(defaults.max_paths, config.num_queries),
                               _int_range(1, 1024, 'At most this many paths (the model has '
                                          f'{config.num_queries} queries)'))
        self.declare_parameter('num_waypoints', int(config.test_waypoints), _int_range(
            2, max(4096, config.test_waypoints), 'Waypoints per path asked of the network'))
        self.declare_parameter('auto_plan', True, ParameterDescriptor(
            description='Plan every incoming cloud (false: only on the replan service)'))
        self.declare_parameter('frame_id', '', _text(
            "Frame of the outputs; empty: the input cloud's frame", 'no whitespace'))
        self.declare_parameter('nozzle_axis', defaults.nozzle_axis, _text(
            'Tool axis along the spray direction', ', '.join(NOZZLE_AXES)))
        self.declare_parameter('tcp_standoff', defaults.tcp_standoff, _float_range(
            0.0, 1.0, 'TCP = deposition point - tcp_standoff * spray direction (m)'))
        self.declare_parameter('spray_speed', defaults.spray_speed, _float_range(
            0.001, 5.0, 'Constant TCP speed while spraying (m/s)'))
        self.declare_parameter('max_acceleration', defaults.max_acceleration, _float_range(
            0.001, 100.0, 'TCP acceleration limit (m/s^2)'))
        self.declare_parameter('max_jerk', defaults.max_jerk, _float_range(
            0.001, 10000.0, 'TCP jerk limit (m/s^3)'))
        self.declare_parameter('max_angular_velocity', defaults.max_angular_velocity,
                               _float_range(0.001, 100.0, 'Spray direction rate limit (rad/s)'))
        self.declare_parameter('max_angular_acceleration', defaults.max_angular_acceleration,
                               _float_range(0.001, 10000.0,
                                            'Spray direction acceleration limit (rad/s^2)'))
        self.declare_parameter('control_period', defaults.control_period, _float_range(
            0.001, 1.0, 'Sample period of the published trajectories (s)'))
        self.declare_parameter('path_smoothing', defaults.path_smoothing, _float_range(
            0.0, 1.0, 'Gaussian low-pass of each network path along its arc length before '
            'retiming (m, standard deviation; 0: raw poses)'))
        self.declare_parameter('retime_workers', 0, _int_range(
            0, 64, 'Processes retiming the paths of a plan in parallel (0: one per CPU core, '
            'at most 4; 1: in the planning thread)'))
        self.declare_parameter('replan_timeout', 60.0, _float_range(
            0.1, 3600.0, 'Longest time a replan call waits for its plan (s)'))
        reliability = self.get_parameter('cloud_reliability').value
        if reliability not in RELIABILITIES:
            raise StartupError(f'cloud_reliability must be one of {RELIABILITIES}, '
                               f'got {reliability!r}')
        try:
            self._settings()
        except ValueError as error:
            raise StartupError(f'invalid parameters: {error}') from None
        frame = self.get_parameter('frame_id').value
        if frame and valid_frame_id(frame):
            raise StartupError(f'frame_id {valid_frame_id(frame)}')

    def _settings(self, overrides=None):
        """Return PlannerSettings from the current parameters (plus ``overrides``)."""
        values = {name: self.get_parameter(name).value for name in _SETTINGS_PARAMETERS}
        values.update(overrides or {})
        return PlannerSettings(**values)

    def _validate_parameters(self, parameters):
        """On-set callback: refuse any change that makes the settings invalid."""
        overrides = {}
        for parameter in parameters:
            if parameter.name in _SETTINGS_PARAMETERS:
                overrides[parameter.name] = parameter.value
            elif parameter.name == 'frame_id' and parameter.value:
                reason = valid_frame_id(parameter.value)
                if reason:
                    return SetParametersResult(successful=False, reason=f'frame_id {reason}')
        try:
            self._settings(overrides)
        except (TypeError, ValueError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        return SetParametersResult(successful=True)

    # ----------------------------------------------------------------------- callbacks
    def _on_cloud(self, msg):
        with self._lock:
            self._stats['received'] += 1
            if self._pending_cloud is not None:
                self._stats['dropped'] += 1
            self._pending_cloud = (msg, time.perf_counter())
            self._lock.notify_all()

    def _on_replan(self, request, response):
        del request
        waiter = _ReplanRequest()
        with self._lock:
            if self._stopping:
                response.success, response.message = False, 'planner is shutting down'
                return response
            self._replan_requests.append(waiter)
            self._lock.notify_all()
        timeout = float(self.get_parameter('replan_timeout').value)
        if not waiter.done.wait(timeout):
            response.success = False
            response.message = f'replan did not finish within replan_timeout ({timeout} s)'
            return response
        response.success, response.message = waiter.result.success, waiter.result.message
        return response

    # --------------------------------------------------------------------------- worker
    def _work(self):
        """Worker loop: ingest the newest cloud, plan it (auto_plan) or answer replans."""
        self._warm_up()
        while True:
            with self._lock:
                while (not self._stopping and self._pending_cloud is None
                       and not self._replan_requests):
                    self._lock.wait()
                if self._stopping:
                    waiters, self._replan_requests = self._replan_requests, []
                    for waiter in waiters:
                        waiter.finish(_Result(False, 'planner is shutting down'))
                    return
                pending, self._pending_cloud = self._pending_cloud, None
                waiters, self._replan_requests = self._replan_requests, []
            try:
                self._serve(pending, waiters)
            except Exception as error:  # noqa: B902 - never let the worker die
                self._stats['plan_failures'] += 1
                self._status = (DiagnosticStatus.ERROR, f'internal error: {error}')
                self._log_error(f'internal error while planning: {error!r}')
                for waiter in waiters:
                    if not waiter.done.is_set():
                        waiter.finish(_Result(False, f'internal error: {error}'))

    def _warm_up(self):
        """Plan a synthetic sphere once so the first real cloud does not pay for warm-up."""
        started = time.perf_counter()
        try:
            self.planner.warm_up(self._settings())
        except Exception as error:  # noqa: B902 - a failed warm-up is reported, not fatal
            self._log_error(f'warm-up plan failed: {error!r}')
            return
        self.get_logger().info(f'warm-up plan done in {(time.perf_counter() - started):.1f} s')

    def _serve(self, pending, waiters):
        accepted = False
        if pending is not None:
            accepted = self._ingest(pending[0])
        auto = bool(self.get_parameter('auto_plan').value)
        if not waiters and not (accepted and auto):
            self._publish_diagnostics()
            return
        if self._latest is None:
            reason = 'no valid cloud received yet'
            if self._last_rejection:
                reason += f' (last cloud rejected: {self._last_rejection})'
            result = _Result(False, reason)
        else:
            # Latency counts from the cloud's arrival (auto_plan) or the first replan request.
            started = min([w.requested_at for w in waiters] + (
                [pending[1]] if accepted and auto else []))
            result = self._plan_latest(started)
        for waiter in waiters:
            waiter.finish(result)
        self._publish_diagnostics()

    def _reject(self, kind, reason):
        self._stats['rejected'] += 1
        self._rejections[kind] = self._rejections.get(kind, 0) + 1
        self._last_rejection = reason
        self._status = (DiagnosticStatus.WARN, f'last cloud rejected: {reason}')
        self.get_logger().warning(f'cloud rejected ({kind}): {reason}')

    def _ingest(self, msg):
        """Decode and validate ``msg``; keep it as the latest valid cloud. Return success."""
        start = time.perf_counter()
        override = self.get_parameter('frame_id').value
        if not override:
            reason = valid_frame_id(msg.header.frame_id)
            if reason:
                self._reject('frame_id', f'frame_id {reason}')
                return False
        try:
            points = decode_cloud(msg, max_points=self.get_parameter('max_cloud_points').value)
            points = self.planner.prepare_points(points, self._settings())
        except CloudError as error:
            self._reject('malformed cloud', str(error))
            return False
        except PlanInputError as error:
            self._reject('unusable points', str(error))
            return False
        decode_ms = (time.perf_counter() - start) * 1e3
        self._latest = (points, msg.header, decode_ms)
        return True

    def _plan_latest(self, started_at):
        points, header, decode_ms = self._latest
        try:
            settings = self._settings()
        except ValueError as error:  # cannot happen: parameters are validated on set
            return _Result(False, f'invalid parameters: {error}')
        plan_id = uuid.uuid4().hex[:12]
        try:
            plan = self.planner.plan(points, settings, decode_ms=decode_ms, plan_id=plan_id)
        except PlanInputError as error:
            self._reject('unusable points', str(error))
            return _Result(False, str(error))
        override = self.get_parameter('frame_id').value
        out_header = messages.copy_header(header, override or None)
        start = time.perf_counter()
        bundle = messages.plan_messages(plan, out_header, serialized=True)
        plan.timings['messages'] = (time.perf_counter() - start) * 1e3
        self._publish(bundle, out_header)
        plan.timings['publish'] = (time.perf_counter() - start) * 1e3 - plan.timings['messages']
        latency = (time.perf_counter() - started_at) * 1e3
        plan.extras['latency_ms'] = latency
        self._last_plan = plan
        self._stats['planned'] += 1
        message = (f'plan {plan_id}: {plan.num_paths} paths in {latency:.0f} ms (network '
                   f'{plan.timings["network"]:.0f} ms, retime {plan.timings["retime"]:.0f} ms)')
        self._status = (DiagnosticStatus.OK, message)
        self.get_logger().info(message)
        return _Result(True, message)

    def _publishers_for(self, slot):
        while len(self._slot_publishers) <= slot:
            name = f'path_{len(self._slot_publishers):02d}'
            self._slot_publishers.append((
                self.create_publisher(PathMessage, f'paths/{name}', self._latched),
                self.create_publisher(MultiDOFJointTrajectory, f'trajectories/{name}',
                                      self._latched),
                self.create_publisher(JointTrajectory, f'spray/{name}', self._latched)))
        return self._slot_publishers[slot]

    def _publish(self, bundle, header):
        """Publish one plan's messages together; clear slots the previous plan used."""
        with self._publish_lock:
            count = len(bundle.paths)
            for slot in range(max(count, self._live_slots)):
                path_pub, trajectory_pub, spray_pub = self._publishers_for(slot)
                if slot < count:
                    path_pub.publish(bundle.paths[slot])
                    trajectory_pub.publish(bundle.trajectories[slot])
                    spray_pub.publish(bundle.spray[slot])
                else:
                    path_pub.publish(messages.empty_path(header))
                    trajectory_pub.publish(messages.empty_trajectory(header))
                    spray_pub.publish(messages.empty_spray(header))
            self._live_slots = count
            self._confidences_pub.publish(bundle.confidences)
            self._markers_pub.publish(bundle.markers)

    # ---------------------------------------------------------------------- diagnostics
    def _publish_diagnostics(self):
        level, text = self._status
        values = {
            'clouds received': self._stats['received'],
            'clouds dropped (newer arrived)': self._stats['dropped'],
            'clouds rejected': self._stats['rejected'],
            'plans': self._stats['planned'],
            'plan failures': self._stats['plan_failures'],
            'last rejection': self._last_rejection,
            'model': self._model_path,
            'device': self.planner.device,
        }
        for kind, count in sorted(self._rejections.items()):
            values[f'rejected ({kind})'] = count
        plan = self._last_plan
        if plan is not None:
            values['last plan id'] = plan.plan_id
            values['last plan paths'] = plan.num_paths
            values['last latency ms'] = f'{plan.extras.get("latency_ms", math.nan):.1f}'
            for stage, value in plan.timings.items():
                values[f'last {stage} ms'] = f'{value:.1f}'
        status = DiagnosticStatus(level=level, name=f'{self.get_name()}: planner',
                                  message=text[:500], hardware_id=self.planner.device,
                                  values=[KeyValue(key=key, value=str(value))
                                          for key, value in values.items()])
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        try:
            self._diagnostics_pub.publish(array)
        except Exception:  # noqa: B902 - context already shut down
            pass

    def _log_error(self, text):
        try:
            self.get_logger().error(text)
        except Exception:  # noqa: B902 - logging after shutdown
            pass

    def stop(self):
        """Stop the worker thread (pending replans are answered with success=false)."""
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        self._worker.join(timeout=10.0)


def main(args=None):
    """Run the planner node until SIGINT; return the exit status (0 on a clean stop)."""
    profile = install_writer_profile()
    try:
        return _run(args)
    finally:
        if profile:
            os.unlink(profile)


def _run(args):
    rclpy.init(args=args)
    try:
        node = PlannerNode()
    except StartupError as error:
        print(f'[planner] error: {error}', file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()
        return 0
    executor = MultiThreadedExecutor(num_threads=4)
    executor.add_node(node)
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.stop()
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
        parallel.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
