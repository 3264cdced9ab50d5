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
import os
import signal
import sys
import threading
import time
import uuid

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from foldpath_ros.execution import parallel
from foldpath_ros.planner import PlanCancelled, PlanInputError, Planner, PlannerSettings
from foldpath_ros.ros import messages, parameters
from foldpath_ros.ros.cloud import CloudError, decode_cloud
from foldpath_ros.ros.dds_profile import install_writer_profile, lost_clouds_hint
from foldpath_ros.ros.diagnostics import plan_summary, planner_status
from foldpath_ros.ros.parameters import (NodeOptions, OPTION_PARAMETERS, SETTINGS_PARAMETERS,
                                         shipped_model_path, SPECS, valid_frame_id)
from nav_msgs.msg import Path as PathMessage
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float32MultiArray
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
from visualization_msgs.msg import MarkerArray

# Longest wait (s) for the worker thread at shutdown (a network forward cannot be cut).
STOP_TIMEOUT = 3.0
# The process exits at the latest this long (s) after a stop begins (see _run).
EXIT_WATCHDOG = 3.0
# At most one 'clouds lost in transport' warning per this many seconds.
LOST_WARNING_PERIOD = 10.0


class StartupError(RuntimeError):
    """The node cannot start: the model did not load (message names the path) or bad parameters."""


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
        self._stats = {'received': 0, 'dropped': 0, 'lost': 0, 'rejected': 0, 'planned': 0,
                       'plan_failures': 0}
        self._lost_warned_at = -LOST_WARNING_PERIOD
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
        self.create_subscription(
            PointCloud2, 'cloud', self._on_cloud, cloud_qos, callback_group=self._cloud_group,
            event_callbacks=SubscriptionEventCallbacks(message_lost=self._on_lost))
        self.create_service(Trigger, 'replan', self._on_replan,
                            callback_group=self._service_group)
        self.create_timer(1.0, self._publish_diagnostics, callback_group=self._timer_group)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self._worker = threading.Thread(target=self._work, name='planner-worker', daemon=True)
        self._worker.start()
        models = self.planner.model_set.names if self.planner.model_set else ()
        self.get_logger().info(
            f'planner ready: model {self._model_path}'
            f'{" (models " + ", ".join(models) + ")" if models else ""} on {self.planner.device} '
            f'({self.planner.config.num_queries} queries, input {self._settings().input_points}'
            f' points); cloud QoS {reliability}; auto_plan '
            f'{self.get_parameter("auto_plan").value}')

    # ----------------------------------------------------------------- parameters and model
    def _declare_and_load(self):
        """Declare model_path/device, load the model, then declare the rest with its sizes."""
        parameters.coerce_overrides(self)
        self._model_path = self._declare('model_path', shipped_model_path()).value
        device = self._declare('device').value
        try:
            self.planner = Planner.from_checkpoint(self._model_path, device=device)
        except (OSError, ValueError, RuntimeError, KeyError) as error:
            text = ' '.join(str(error).split())
            if self._model_path not in text:
                text = f'{self._model_path}: {text}'
            raise StartupError(f'cannot load model {text}') from None
        # The model's sizes set these defaults (and the ranges of the first and last).
        config = self.planner.config
        first_centroids = config.encoder.set_abstraction[0].num_centroids
        self._declare('input_points', int(config.num_points), first_centroids,
                      max(65536, config.num_points))
        self._declare('max_paths', min(SPECS['max_paths'].default, config.num_queries))
        self._declare('num_waypoints', int(config.test_waypoints), None,
                      max(SPECS['num_waypoints'].rule.high, config.test_waypoints))
        for spec in parameters.PARAMETERS:
            if not self.has_parameter(spec.name):
                self._declare(spec.name)
        self.add_pre_set_parameters_callback(parameters.pre_set)
        for name in SPECS:
            reason = parameters.range_violation(self, self.get_parameter(name))
            if reason:
                raise StartupError(f'invalid parameter: {reason}')
        try:
            self._options()
            self.planner.check_settings(self._settings())
        except ValueError as error:
            raise StartupError(f'invalid parameters: {error}') from None

    def _declare(self, name, default=None, low=None, high=None):
        """Declare ``name`` from its spec (``default``, ``low``, ``high`` override it)."""
        spec = SPECS[name]
        return self.declare_parameter(name, spec.default if default is None else default,
                                      parameters.descriptor(spec, low, high))

    def _settings(self, overrides=None):
        """Return PlannerSettings from the current parameters (plus ``overrides``)."""
        values = {name: self.get_parameter(name).value for name in SETTINGS_PARAMETERS}
        values.update({name: value for name, value in (overrides or {}).items()
                       if name in SETTINGS_PARAMETERS})
        return PlannerSettings().replace(**values)

    def _options(self, overrides=None):
        """Return the node's own NodeOptions from the current parameters (plus ``overrides``)."""
        values = {name: self.get_parameter(name).value for name in OPTION_PARAMETERS}
        values.update({name: value for name, value in (overrides or {}).items()
                       if name in OPTION_PARAMETERS})
        return NodeOptions(**values)

    def _validate_parameters(self, changes):
        """On-set callback: refuse any change that makes the settings or options invalid."""
        for parameter in changes:
            reason = parameters.range_violation(self, parameter)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        overrides = {parameter.name: parameter.value for parameter in changes}
        try:
            self.planner.check_settings(self._settings(overrides))
            self._options(overrides)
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

    def _on_lost(self, event):
        """DDS reports clouds lost in transport (e.g. larger than the publisher's segment)."""
        with self._lock:
            self._stats['lost'] = int(event.total_count)
        now = time.monotonic()
        if now - self._lost_warned_at >= LOST_WARNING_PERIOD:
            self._lost_warned_at = now
            self.get_logger().warning(lost_clouds_hint(event.total_count))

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
                if self._shutting_down():
                    for waiter in waiters:
                        waiter.finish(_Result(False, 'planner is shutting down'))
                    return
                self._stats['plan_failures'] += 1
                self._status = (DiagnosticStatus.ERROR, f'internal error: {error}')
                self._log_error(f'internal error while planning: {error!r}')
                for waiter in waiters:
                    if not waiter.done.is_set():
                        waiter.finish(_Result(False, f'internal error: {error}'))

    def _shutting_down(self):
        """Return True once the node stops (stop() called, or the ROS context shut down)."""
        return self._stopping or not self.context.ok()

    def _warm_up(self):
        """Plan a synthetic sphere once so the first real cloud does not pay for warm-up."""
        if self._shutting_down():  # a SIGINT held during the start: no pool to spawn
            return
        started = time.perf_counter()
        try:
            self.planner.warm_up(self._settings())
        except PlanCancelled:
            return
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
            points = self.planner.prepare_points(points, self._settings())  # PreparedCloud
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
            # Prepared once, in _ingest: a refused cloud never reaches this point, so it never
            # displaces the latest valid one (replan goes on with that).
            plan = self.planner.plan(points, settings, decode_ms=decode_ms, plan_id=plan_id,
                                     cancelled=self._shutting_down)
        except PlanCancelled:
            return _Result(False, 'planner is shutting down')
        override = self.get_parameter('frame_id').value
        out_header = messages.copy_header(header, override or None)
        start = time.perf_counter()
        options = self._options()
        bundle = messages.plan_messages(plan, out_header, options.tcp_standoff,
                                        options.nozzle_axis, serialized=True)
        plan.timings['messages'] = (time.perf_counter() - start) * 1e3
        self._publish(bundle, out_header)
        plan.timings['publish'] = (time.perf_counter() - start) * 1e3 - plan.timings['messages']
        latency = (time.perf_counter() - started_at) * 1e3
        plan.extras['latency_ms'] = latency
        self._last_plan = plan
        self._stats['planned'] += 1
        message = plan_summary(plan, latency)
        self._status = (DiagnosticStatus.OK, message)
        self.get_logger().info(message)
        if plan.extras.get('size_warning'):
            self.get_logger().warning(f'plan {plan_id}: {plan.extras["size_warning"]}')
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
        status = planner_status(
            self.get_fully_qualified_name(), level, text, self.planner.device, self._stats,
            self._rejections, self._last_rejection, self._last_plan, self._model_path,
            self.planner.device)
        array = DiagnosticArray(status=[status])
        try:
            array.header.stamp = self.get_clock().now().to_msg()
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
        self._worker.join(timeout=STOP_TIMEOUT)


def main(args=None):
    """Run the planner node until SIGINT; return the exit status (0 on a clean stop)."""
    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index('--ros-args')] if '--ros-args' in argv else argv[1:]
    if '-h' in own or '--help' in own:
        print(parameters.usage('ros2 run foldpath_ros planner'), end='')
        return 0
    profile = install_writer_profile()
    try:
        code = _run(args)
    except _StoppedWhileStarting:
        code = None
    finally:
        if profile:
            os.unlink(profile)
    if code is None:
        # A SIGINT that interrupted an import under exec (torch's, while the model loads)
        # leaves CPython's "unhandled KeyboardInterrupt" flag set even though _run handled
        # it, and the interpreter would then end the process by SIGINT (status -2). The
        # stop is clean and nothing else has started yet: end here with status 0.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return code


def _run(args):
    held = _HeldInterrupts()
    held.install()  # before rclpy.init: rclpy's handler chains to this one
    rclpy.init(args=args)
    try:
        node = PlannerNode()
    except StartupError as error:
        print(f'[planner] error: {error}', file=sys.stderr, flush=True)
        _try_shutdown()
        held.release()
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        _try_shutdown()
        raise _StoppedWhileStarting() from None
    except Exception:  # noqa: B902 - a SIGINT mid-start invalidates the context under us
        if rclpy.ok():
            raise
        _try_shutdown()  # stopped while starting (rclpy raises RCLError): a clean stop
        raise _StoppedWhileStarting() from None
    executor = None
    try:
        if not held.pending:  # else rclpy has shut the context down: no executor can start
            # (a SIGINT landing just here: its guard conditions raise RCLError, a stop too)
            executor = MultiThreadedExecutor(num_threads=4)
            executor.add_node(node)
        held.release()  # inside the try: a SIGINT from here on stops the node below
        if not held.pending:
            executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:  # noqa: B902 - RCLError: the context went down under the executor
        if rclpy.ok():
            raise
    finally:
        # Whatever hangs on the way out (a middleware thread, a process pool's manager on a
        # heavily loaded machine), the process ends within EXIT_WATCHDOG seconds of the stop.
        watchdog = threading.Timer(EXIT_WATCHDOG, _exit_now)
        watchdog.daemon = True
        watchdog.start()
        node.stop()
        parallel.shutdown(terminate=True)
        if executor is not None:
            executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        _try_shutdown()
    return 0


class _StoppedWhileStarting(Exception):
    """SIGINT (or an external shutdown) before the node was up: a clean stop."""


class _HeldInterrupts:
    """
    Python's SIGINT handler for the node's start: it records a SIGINT instead of raising.

    Python raises KeyboardInterrupt from its SIGINT handler in whatever Python code runs
    next. During the start that may be code that native code calls with no way to unwind
    (torch and its extensions load then): a KeyboardInterrupt there ended the planner with
    ``terminate called after throwing an instance of 'pybind11::error_already_set'`` and
    status -6 (seen in CI). Installed before ``rclpy.init``, this handler sits behind
    rclpy's, which still shuts the context down at once; the start runs to its end (or to
    the first rclpy call that finds the context down) and the node then stops cleanly.

    :meth:`release` does not put the previous handler back with ``signal.signal``: that
    would also replace rclpy's native handler, which chains to Python's, and SIGINT would
    no longer shut the context down. The handler stays and hands every later SIGINT to the
    previous one (Python's default: KeyboardInterrupt). A handler other than Python's
    default (a background job inherits SIGINT ignored) is left alone, and so is everything
    off the main thread, where ``signal.signal`` raises.
    """

    def __init__(self):
        """Nothing installed yet; no SIGINT seen."""
        self.pending = False
        self.holding = False
        self._previous = None

    def install(self):
        """Record SIGINTs from now on, if Python's default handler is the one in place."""
        if threading.current_thread() is not threading.main_thread():
            return
        if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
            return
        self._previous = signal.signal(signal.SIGINT, self._handle)
        self.holding = True

    def _handle(self, signum, frame):
        if self.holding:
            self.pending = True
        else:
            self._previous(signum, frame)

    def release(self):
        """Stop holding: a SIGINT after this goes to the previous handler (it raises)."""
        self.holding = False


def _try_shutdown():
    """
    ``rclpy.try_shutdown()``, tolerating a SIGINT that shuts the context down meanwhile.

    rclpy's signal handler shuts the default context down on SIGINT; when that lands between
    ``try_shutdown``'s ``ok()`` check and its own ``shutdown()`` (seen in CI: a SIGINT while
    the node imported torch at start-up), rclpy raises RCLError "rcl_shutdown already called".
    The context is down either way, which is what a stop wants.
    """
    try:
        rclpy.try_shutdown()
    except Exception:  # noqa: B902 - rclpy's RCLError is not importable from a public module
        if rclpy.ok():
            raise


def _exit_now():
    print(f'[planner] shutdown took over {EXIT_WATCHDOG:g} s; exiting', file=sys.stderr,
          flush=True)
    os._exit(0)


if __name__ == '__main__':
    sys.exit(main())
