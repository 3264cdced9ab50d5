"""
Two phases of ``bench/bench_node.py`` (issue 14), each against today's behaviour in the run.

- :func:`noisy_paths`: many overlapping noisy paths (a poor model at a low confidence
  threshold). A burst of clouds at the node while ``replan`` is called every second; per
  plan its time, paths and drops (from ``/diagnostics``), per call its answer time. Run
  twice on the same clouds: with the node's settings (duplicates suppressed, retiming
  budgeted, refused paths relaxed) and with all of that off (the pipeline before issue 14).
- :func:`cloud_arrival`: 1, 5 and 20 MB best-effort clouds from a publisher in another
  process (``foldpath_ros.ros.cloud_sender``) with the default Fast DDS configuration, with
  the recipe ``msg_docs/scanner_fastdds.xml``, and published reliable to a reliable
  subscription; arrivals counted by the node's ``clouds received``, losses by its
  ``clouds lost in transport``.
"""
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np

REPO = Path(__file__).resolve().parents[1]
# The settings that switch issue 14's plan-time bounds off: the pipeline as it was.
TODAY = {'duplicate_distance': 0.0, 'retime_path_budget': 0.0, 'retime_plan_budget': 0.0,
         'relax_retime': False}


class _Node:
    """A planner node in a child process plus a diagnostics/replan client in this one."""

    def __init__(self, model, parameters, scratch, tree=None):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2
        from std_srvs.srv import Trigger

        self.namespace = f'/bench_{uuid.uuid4().hex[:6]}'
        self.fqn = f'{self.namespace}/planner'
        self.log_path = Path(scratch) / f'planner{self.namespace.replace("/", "_")}.log'
        self.log = open(self.log_path, 'w')
        command = [sys.executable, '-m', 'foldpath_ros.ros.node', '--ros-args', '-r',
                   f'__ns:={self.namespace}', '-p', f'model_path:={model}']
        for key, value in parameters.items():
            value = str(value).lower() if isinstance(value, bool) else value
            command += ['-p', f'{key}:={value}']
        env = dict(os.environ)
        if tree:  # another source tree's node (e.g. the code before issue 14)
            env['PYTHONPATH'] = os.pathsep.join([str(tree), env.get('PYTHONPATH', '')])
        self.process = subprocess.Popen(command, stdout=self.log, stderr=subprocess.STDOUT,
                                        env=env, cwd=tree or REPO)
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'bench_{uuid.uuid4().hex[:6]}', context=self.context)
        self.lock = threading.Lock()
        self.latest = {}
        self.plans = {}  # plan id -> {key: value} of its first diagnostics
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._diagnostics, 50)
        reliable = parameters.get('cloud_reliability', 'best_effort') == 'reliable'
        self.cloud_pub = self.node.create_publisher(
            PointCloud2, f'{self.namespace}/cloud', QoSProfile(depth=1, reliability=(
                ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT)))
        self.replan = self.node.create_client(Trigger, f'{self.namespace}/replan')
        self._trigger = Trigger
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        if not self.replan.wait_for_service(timeout_sec=90.0):
            raise RuntimeError(f'planner did not come up; see {self.log_path}')
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and 'warm-up plan' not in self.log_path.read_text():
            time.sleep(0.1)

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    def _diagnostics(self, msg):
        for status in msg.status:
            if status.name not in (self.fqn, 'planner: planner'):  # (the old node's name)
                continue
            values = {kv.key: kv.value for kv in status.values}
            with self.lock:
                self.latest = values
                plan_id = values.get('last plan id')
                if plan_id and plan_id not in self.plans:
                    self.plans[plan_id] = values

    def value(self, key, default=0):
        """Return the newest diagnostics value of ``key`` (as int when it is one)."""
        with self.lock:
            text = self.latest.get(key)
        if text is None:
            return default
        try:
            return int(text)
        except ValueError:
            return text

    def wait_value(self, key, predicate, timeout):
        """Wait until ``predicate(value(key))``; return the value (or the last one seen)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.value(key)
            if predicate(value):
                return value
            time.sleep(0.05)
        return self.value(key)

    def call_replan(self, timeout=120.0):
        """Call replan; return ``(seconds to the answer, success, message)``."""
        future = self.replan.call_async(self._trigger.Request())
        done = threading.Event()
        future.add_done_callback(lambda _: done.set())
        started = time.perf_counter()
        if not done.wait(timeout):
            return timeout, False, 'no answer'
        result = future.result()
        return time.perf_counter() - started, result.success, result.message

    def close(self):
        """Stop the client and SIGINT the node; return its exit status."""
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        self.process.send_signal(signal.SIGINT)
        try:
            code = self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = 'killed'
        self.log.close()
        return code


def _burst(node, points, clouds, rate, replans):
    """Publish ``clouds`` at ``rate`` Hz while calling replan ``replans`` times, 1 s apart."""
    from builtin_interfaces.msg import Time

    from foldpath_ros.ros.cloud import encode_cloud

    answers = []

    def caller():
        for _ in range(replans):
            time.sleep(1.0)
            answers.append(node.call_replan())
    thread = threading.Thread(target=caller)
    planned_before = node.value('plans')
    thread.start()
    for index in range(clouds):
        node.cloud_pub.publish(encode_cloud(points, frame_id='part',
                                            stamp=Time(sec=20_000 + index)))
        time.sleep(1.0 / rate)
    thread.join()
    # The burst is over once the node has planned its last cloud (diagnostics idle for 3 s).
    last, quiet_since = node.value('plans'), time.monotonic()
    while time.monotonic() - quiet_since < 3.0:
        time.sleep(0.2)
        current = node.value('plans')
        if current != last:
            last, quiet_since = current, time.monotonic()
    return answers, last - planned_before


def noisy_paths(model, points, threshold, scratch, clouds=8, rate=4.0, replans=4, extra=None,
                baseline_tree=None):
    """
    Run the noisy-paths phase; print it; return the summary.

    The baseline is the node of ``baseline_tree`` (a checkout of the code before issue 14)
    when given, else this node with :data:`TODAY` (the bounds switched off).
    """
    from foldpath_ros.ros.cloud import encode_cloud

    summary = {}
    common = {'cloud_reliability': 'reliable', 'confidence_threshold': float(threshold),
              **(extra or {})}
    runs = [('today (bounds off)', TODAY, None), ('node settings', {}, None)]
    if baseline_tree:
        runs[0] = (f'today (the code in {baseline_tree})', {}, baseline_tree)
    for name, switches, tree in runs:
        node = _Node(model, {**common, **switches}, scratch, tree)
        try:
            node.cloud_pub.publish(encode_cloud(points, frame_id='part'))  # first plan: warm
            node.wait_value('plans', lambda v: v >= 1, 120.0)
            answers, planned = _burst(node, points, clouds, rate, replans)
        finally:
            code = node.close()
        with node.lock:
            plans = list(node.plans.values())[1:]  # the first plan was a warm-up
        totals = [float(plan['last total ms']) for plan in plans]
        paths = [int(plan['last plan paths']) for plan in plans]
        dropped = [int(plan.get('last plan dropped paths', 0)) for plan in plans]
        if tree:  # the old node did not count drops: compare with the model's query count
            dropped = [0 for _ in plans]
        answer_s = [seconds for seconds, success, _ in answers]
        summary[name] = {'plan_ms': totals, 'paths': paths, 'dropped': dropped,
                         'replan_s': answer_s,
                         'replan_ok': sum(success for _, success, _ in answers)}
        print(f'  {name}: {planned} plans during the burst; plan total ms p50 '
              f'{np.median(totals):.0f}, max {max(totals):.0f}; paths per plan '
              f'{int(np.median(paths))} (dropped {int(np.median(dropped))}); replan answers '
              f'{len(answers)} ({summary[name]["replan_ok"]} success) in max '
              f'{max(answer_s):.1f} s, p50 {np.median(answer_s):.1f} s; exit {code}')
        example = next((p.get('last plan drop reasons', '') for p in plans
                        if p.get('last plan drop reasons')), '')
        if example:
            print(f'    drop reasons (one plan): {example[:300]}')
    return summary


def _send(topic, megabytes, count, profile=None, reliable=False):
    env = dict(os.environ)
    for name in ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE'):
        env.pop(name, None)
    if profile:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    command = [sys.executable, '-m', 'foldpath_ros.ros.cloud_sender', '--topic', topic,
               '--megabytes', str(megabytes), '--count', str(count), '--period', '1.0']
    if reliable:
        command.append('--reliable')
    subprocess.run(command, check=True, capture_output=True, timeout=300, env=env, cwd=REPO)


def cloud_arrival(model, scratch, sizes=(1.0, 5.0, 20.0), count=3):
    """Run the large-cloud arrival phase; print it; return {(publisher, MB): arrived}."""
    recipe = REPO / 'msg_docs' / 'scanner_fastdds.xml'
    results = {}
    for label, reliability, profile, reliable in (
            ('default publisher, best effort', 'best_effort', None, False),
            ('recipe publisher (scanner_fastdds.xml), best effort', 'best_effort', recipe,
             False),
            ('default publisher, reliable -> cloud_reliability:=reliable', 'reliable', None,
             True)):
        node = _Node(model, {'cloud_reliability': reliability, 'auto_plan': False}, scratch)
        try:
            row = []
            for megabytes in sizes:
                before = node.value('clouds received')
                lost_before = node.value('clouds lost in transport')
                started = time.perf_counter()
                _send(f'{node.namespace}/cloud', megabytes, count, profile, reliable)
                arrived = node.wait_value('clouds received',
                                          lambda v, b=before: v >= b + count, 10.0) - before
                lost = node.value('clouds lost in transport') - lost_before
                results[(label, megabytes)] = arrived
                row.append(f'{megabytes:g} MB: {arrived}/{count} arrived, {lost} reported lost '
                           f'({time.perf_counter() - started:.1f} s)')
        finally:
            node.close()
        print(f'  {label}: ' + '; '.join(row))
    return results
