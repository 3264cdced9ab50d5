"""
Benchmark the planner node end to end over DDS, against the planner core timed in this run.

The node runs in a child process (``python -m foldpath_ros.ros.node``); this process publishes
a procedural part's cloud and records when every output of its plan arrived (all
``paths/path_NN``, ``trajectories/path_NN`` and ``spray/path_NN`` slots, ``confidences``,
``markers``).

1. **Latency**: ``--clouds`` clouds, one at a time: cloud published -> last output received,
   p50 / p95, with the node's stage breakdown (median of each plan's ``/diagnostics``
   timings). Baseline, same run, same cloud: ``Planner.plan`` in this process (the core with
   no ROS); the ratio shows what decoding, message building and DDS add.
2. **Memory**: the node's RSS (``/proc/<pid>/status``) after the latency phase, its retiming
   worker processes included.
3. **Soak**: ``--soak`` clouds at ``--rate`` Hz (faster than it can plan when the plan takes
   longer than the period: the node must drop older clouds, not queue them). RSS drift from
   the soak's first tenth to its end, the count of dropped clouds, and the backlog: the
   latency of the last cloud after the stream stops (should be about one plan).

4. **Noisy paths** (``--phases noisy``, ``bench/node_phases.py``): many overlapping noisy
   paths (a poor model at ``--noisy-threshold``, default 0.2, on a box; ``--noisy-params``
   for both runs, e.g. ``num_waypoints=400,path_smoothing=0.0``): a burst of 8 clouds at 4 Hz
   while ``replan`` is called every second. Plan times, paths, drops and replan answer times
   with the node's settings against today's behaviour in the same run: the code of
   ``--baseline-tree`` (a checkout from before issue 14: ``git archive 5a802e9 | tar -x -C
   DIR``) or, without it, this node with the plan-time bounds switched off.
5. **Cloud arrival** (``--phases arrival``): 3 best-effort clouds each of 1, 5 and 20 MB from
   a publisher process with the default Fast DDS configuration, with the recipe
   ``msg_docs/scanner_fastdds.xml``, and published reliable to a reliable subscription.

Phases: ``--phases latency,soak`` (default), any of ``latency,soak,noisy,arrival``.
Targets (small model, 2 cores): p50 <= 250 ms, RSS <= 1.5 GB, RSS drift < 5 %.
Run: ``python bench/bench_node.py [--model X.safetensors] [--clouds 50] [--soak 500]``;
without a model file it benchmarks a random-weight model of ``configs/small.yaml`` (the
real architecture and size; its untrained paths are wigglier than a trained model's, so the
retiming share is pessimistic).
"""
import argparse
import os
from pathlib import Path
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _own_rss_mb(pid):
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f'no VmRSS for pid {pid}')


def _children(pid):
    children = []
    for task in Path(f'/proc/{pid}/task').iterdir():
        listing = task / 'children'
        if listing.exists():
            children.extend(int(child) for child in listing.read_text().split())
    return children


def rss_mb(pid):
    """Return the resident set size (MiB) of process ``pid`` plus all its descendants."""
    total, stack = 0.0, [pid]
    while stack:
        current = stack.pop()
        try:
            total += _own_rss_mb(current)
            stack.extend(_children(current))
        except (OSError, RuntimeError):
            continue  # exited meanwhile
    return total


def random_small_checkpoint(folder):
    """Write a random-weight checkpoint of configs/small.yaml; return its path."""
    import torch

    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.config import load_config_file
    from foldpath_ros.model.foldpath import build_model

    config, _ = load_config_file(REPO / 'configs' / 'small.yaml')
    torch.manual_seed(0)
    return save_checkpoint(Path(folder) / 'small_random', build_model(config),
                           normalization_scale=0.6, categories=['cuboids'])


class Recorder:
    """Subscribes to the planner's outputs and records arrival times per header stamp."""

    def __init__(self, namespace, slots=64):
        """Create the client node (own context) and its subscriptions, spinning in a thread."""
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                               ReliabilityPolicy)

        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMessage
        from sensor_msgs.msg import PointCloud2
        from std_msgs.msg import Float32MultiArray
        from std_srvs.srv import Trigger
        from trajectory_msgs.msg import JointTrajectory, MultiDOFJointTrajectory
        from visualization_msgs.msg import MarkerArray

        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(f'bench_{uuid.uuid4().hex[:6]}', context=self.context)
        self.lock = threading.Condition()
        self.arrivals = {}   # stamp key -> {topic: arrival time}
        self.expected = {}   # stamp key -> number of paths (from markers)
        self.confidences = []  # (arrival time, count)
        self.timings = {}    # plan id -> {stage: ms}
        latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for slot in range(slots):
            for kind, prefix in ((PathMessage, 'paths'),
                                 (MultiDOFJointTrajectory, 'trajectories'),
                                 (JointTrajectory, 'spray')):
                topic = f'{namespace}/{prefix}/path_{slot:02d}'
                # raw=True: the serialised bytes, as a C++ consumer sees them; deserialising
                # 10^4 poses into Python objects would be this process's cost, not the node's.
                self.node.create_subscription(
                    kind, topic, lambda data, topic=topic: self._raw_stamped(topic, data),
                    latched, raw=True)
        self.node.create_subscription(MarkerArray, f'{namespace}/markers', self._markers,
                                      latched)
        self.node.create_subscription(Float32MultiArray, f'{namespace}/confidences',
                                      self._confidences, latched)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._diagnostics, 50)
        self.cloud_pub = self.node.create_publisher(
            PointCloud2, f'{namespace}/cloud',
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
        self.replan = self.node.create_client(Trigger, f'{namespace}/replan')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException

        try:
            self.executor.spin()
        except ExternalShutdownException:
            pass

    @staticmethod
    def _key(header):
        return (header.stamp.sec, header.stamp.nanosec)

    def _raw_stamped(self, topic, data):
        # CDR: 4-byte encapsulation, then the header's int32 sec and uint32 nanosec.
        now = time.perf_counter()
        key = struct.unpack_from('<iI', data, 4)
        with self.lock:
            self.arrivals.setdefault(key, {})[topic] = now
            self.lock.notify_all()

    def _stamped(self, topic, header):
        now = time.perf_counter()
        with self.lock:
            self.arrivals.setdefault(self._key(header), {})[topic] = now
            self.lock.notify_all()

    def _markers(self, msg):
        if msg.markers:
            key = self._key(msg.markers[0].header)
            with self.lock:
                self.expected[key] = sum(1 for m in msg.markers if m.ns == 'paths')
            self._stamped('markers', msg.markers[0].header)

    def _confidences(self, msg):
        with self.lock:
            self.confidences.append((time.perf_counter(), len(msg.data)))
            self.lock.notify_all()

    def _diagnostics(self, msg):
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            plan_id = values.get('last plan id')
            if plan_id and plan_id not in self.timings:
                self.timings[plan_id] = {key[5:-3]: float(value) for key, value in
                                         values.items()
                                         if key.startswith('last ') and key.endswith(' ms')}

    def complete(self, key, since):
        """Return the arrival time of the plan's last output, or None while incomplete."""
        count = self.expected.get(key)
        arrivals = self.arrivals.get(key, {})
        if count is None:
            return None
        topics = [t for t in arrivals if t != 'markers']
        if len(topics) < 3 * count:
            return None
        confidence_times = [t for t, n in self.confidences if n == count and t >= since]
        if not confidence_times:
            return None
        return max(list(arrivals.values()) + [confidence_times[0]])

    def wait_complete(self, key, since, timeout):
        """Wait for the plan of stamp ``key`` sent at ``since``; return its last arrival."""
        deadline = time.monotonic() + timeout
        with self.lock:
            while time.monotonic() < deadline:
                done = self.complete(key, since)
                if done is not None:
                    return done
                self.lock.wait(0.05)
        return None

    def close(self):
        """Shut the client down (context first, so the spinning thread returns)."""
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=5.0)
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()


def percentile(values, q):
    """Return the q-th percentile of ``values`` (ms)."""
    return float(np.percentile(np.asarray(values), q)) if len(values) else float('nan')


def main(argv=None):
    """Run the benchmark; print the results; return the exit status (0 when targets met)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--model', default=str(REPO / 'models' / 'foldpath_small.safetensors'))
    parser.add_argument('--clouds', type=int, default=50, help='latency clouds (>= 50)')
    parser.add_argument('--soak', type=int, default=500, help='soak clouds (0: skip)')
    parser.add_argument('--rate', type=float, default=10.0, help='soak rate, Hz')
    parser.add_argument('--points', type=int, default=5120, help='cloud size')
    parser.add_argument('--threshold', type=float, default=None,
                        help='confidence threshold (default 0.5; 0.0 with random weights)')
    parser.add_argument('--max-paths', type=int, default=None,
                        help='max_paths (default: the node default; 12 with random weights)')
    parser.add_argument('--category', default='windows')
    parser.add_argument('--phases', default='latency,soak',
                        help='comma-separated: latency, soak, noisy, arrival')
    parser.add_argument('--noisy-threshold', type=float, default=None,
                        help='confidence threshold of the noisy phase (default 0.2; 0.0 with '
                        'random weights)')
    parser.add_argument('--noisy-params', default='',
                        help='node parameters of both noisy runs, e.g. path_smoothing=0.0')
    parser.add_argument('--baseline-tree', default=None,
                        help='noisy phase baseline: a checkout of the code before issue 14 '
                        '(git archive 5a802e9 | tar -x -C DIR); default: this code, bounds off')
    args = parser.parse_args(argv)
    phases = set(args.phases.split(','))
    if 'soak' not in phases:
        args.soak = 0

    import torch

    from builtin_interfaces.msg import Time

    from foldpath_ros.data.parts import make_part
    from foldpath_ros.data.surface import sample_surface
    from foldpath_ros.planner import Planner, PlannerSettings
    from foldpath_ros.ros.cloud import decode_cloud, encode_cloud

    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(np.random.default_rng().integers(1, 100)))
    scratch = tempfile.mkdtemp(prefix='bench_node_')
    model = Path(args.model)
    random_weights = not model.is_file()
    if random_weights:
        model = random_small_checkpoint(scratch)
    # Untrained confidences sit around 0.5 for every query: take the 12 most confident so the
    # plan has as many paths as a trained model gives a part.
    threshold = args.threshold if args.threshold is not None else (
        0.0 if random_weights else 0.5)
    max_paths = args.max_paths or (12 if random_weights else PlannerSettings().max_paths)
    part = make_part(args.category, 0)
    points = sample_surface(part.mesh.vertices, part.mesh.faces, args.points,
                            np.random.default_rng(0))
    print(f'model: {model}{" (RANDOM weights, configs/small.yaml)" if random_weights else ""}')
    if 'noisy' in phases or 'arrival' in phases:
        from node_phases import cloud_arrival, noisy_paths

        if 'noisy' in phases:
            noisy_threshold = args.noisy_threshold if args.noisy_threshold is not None else (
                0.0 if random_weights else 0.2)
            box = make_part('cuboids', 0)
            box_points = sample_surface(box.mesh.vertices, box.mesh.faces, args.points,
                                        np.random.default_rng(0))
            extra = dict(item.split('=', 1) for item in args.noisy_params.split(',') if item)
            print(f'\nnoisy paths: {box.name}, threshold {noisy_threshold}, {extra or ""}model '
                  f'{model}; a burst of 8 clouds at 4 Hz, replan every second (4 calls)')
            noisy = noisy_paths(model, box_points, noisy_threshold, scratch, extra=extra,
                                baseline_tree=args.baseline_tree)
            today, bounded = noisy[next(iter(noisy))], noisy['node settings']
            print(f'  ratio node settings / today: plan time p50 '
                  f'{np.median(bounded["plan_ms"]) / np.median(today["plan_ms"]):.2f}, max '
                  f'{max(bounded["plan_ms"]) / max(today["plan_ms"]):.2f}; longest replan '
                  f'answer {max(bounded["replan_s"]) / max(today["replan_s"]):.2f}')
        if 'arrival' in phases:
            print('\nlarge best-effort clouds (publisher in another process, 3 of each size):')
            cloud_arrival(model, scratch)
        if not phases & {'latency', 'soak'}:
            return 0
    print(f'part: {part.name}, cloud {args.points} points; threshold {threshold}, max_paths '
          f'{max_paths}; '
          f'{os.cpu_count()} CPUs, torch threads {torch.get_num_threads()}')

    # Baselines in this process: the core alone on the same cloud, with the node's settings
    # (path_smoothing 0.015 m, one retiming process per core) and with the raw network poses
    # retimed one after another in the planning thread (the pipeline before both existed).
    planner = Planner.from_checkpoint(model, settings=PlannerSettings(
        confidence_threshold=threshold, max_paths=max_paths, retime_workers=0))
    variants = {'node settings': planner.settings,
                'raw poses, 1 process': planner.settings.replace(path_smoothing=0.0,
                                                                 retime_workers=1)}
    core = {name: ([], []) for name in variants}

    def baseline():
        planner.warm_up()
        for _ in range(5):
            for name, settings in variants.items():
                started = time.perf_counter()
                plan = planner.plan(decode_cloud(encode_cloud(points)), settings)
                core[name][0].append((time.perf_counter() - started) * 1e3)
                core[name][1].append(plan)
    # On a worker thread, as in the node (torch's OpenMP pool behaves differently there: on
    # this shared 2-core machine the main thread ran the network up to 10x slower).
    worker = threading.Thread(target=baseline)
    worker.start()
    worker.join()
    for name, (times, plans) in core.items():
        plan = plans[-1]
        print(f'core Planner.plan ({name}): p50 {percentile(times, 50):.0f} ms, min '
              f'{min(times):.0f} ms over {len(times)}, {plan.num_paths} paths, '
              f'{sum(plan.durations()):.0f} s of trajectory; stages ' + ', '.join(
                  f'{k} {v:.0f}' for k, v in plan.timings.items()))
    core_ms = core['node settings'][0]
    raw_ms = core['raw poses, 1 process'][0]
    planner = None  # free the in-process model before the node starts

    namespace = f'/bench_{uuid.uuid4().hex[:6]}'
    log = open(Path(scratch) / 'planner.log', 'w')
    node = subprocess.Popen(
        [sys.executable, '-m', 'foldpath_ros.ros.node', '--ros-args', '-r',
         f'__ns:={namespace}', '-p', f'model_path:={model}', '-p', 'cloud_reliability:=reliable',
         '-p', f'confidence_threshold:={float(threshold)}', '-p', f'max_paths:={max_paths}'],
        stdout=log, stderr=subprocess.STDOUT)
    recorder = Recorder(namespace)
    status = 0
    try:
        if not recorder.replan.wait_for_service(timeout_sec=60.0):
            raise RuntimeError('planner did not come up; see ' + log.name)
        deadline = time.monotonic() + 20
        while recorder.cloud_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        counter = [0]

        def publish():
            counter[0] += 1
            stamp = Time(sec=10_000 + counter[0], nanosec=0)
            recorder.cloud_pub.publish(encode_cloud(points, frame_id='part', stamp=stamp))
            return (stamp.sec, stamp.nanosec), time.perf_counter()

        for _ in range(3):  # warm-up plans, not measured
            key, sent = publish()
            recorder.wait_complete(key, sent, 60.0)
        latencies, first_outputs, spreads = [], [], []
        for _ in range(args.clouds):
            key, sent = publish()
            done = recorder.wait_complete(key, sent, 60.0)
            if done is None:
                print(f'cloud {key} never completed')
                status = 1
                continue
            latencies.append((done - sent) * 1e3)
            with recorder.lock:
                first = min(recorder.arrivals[key].values())
            first_outputs.append((first - sent) * 1e3)  # cloud out -> first output in
            spreads.append((done - first) * 1e3)  # first -> last output of the plan
        rss_after = rss_mb(node.pid)
        p50, p95 = percentile(latencies, 50), percentile(latencies, 95)
        stages = {}
        for timings in list(recorder.timings.values())[-args.clouds:]:
            for stage, value in timings.items():
                stages.setdefault(stage, []).append(value)
        print(f'\nend-to-end latency over {len(latencies)} clouds: p50 {p50:.0f} ms, p95 '
              f'{p95:.0f} ms (target p50 <= 250 ms: ratio {p50 / 250:.2f}); ratio to the core '
              f'with the node settings {p50 / percentile(core_ms, 50):.2f}, to the raw '
              f'in-process core {p50 / percentile(raw_ms, 50):.2f}')
        print(f'arrivals: first output {percentile(first_outputs, 50):.0f} ms after the cloud '
              f'was published, the last {percentile(spreads, 50):.0f} ms after the first '
              '(medians)')
        print('node stage medians (ms): ' + ', '.join(
            f'{stage} {np.median(values):.1f}' for stage, values in stages.items()))
        print(f'node RSS after the latency phase: {rss_after:.0f} MiB (target <= 1536: '
              f'ratio {rss_after / 1536:.2f})')
        if p50 > 250 or rss_after > 1536:
            status = 1

        if args.soak:
            period = 1.0 / args.rate
            rss_samples, first_key = [], None
            start = time.perf_counter()
            for i in range(args.soak):
                key, sent = publish()
                first_key = first_key or key
                if i % max(1, args.soak // 20) == 0:
                    rss_samples.append(rss_mb(node.pid))
                time.sleep(max(0.0, start + (i + 1) * period - time.perf_counter()))
            last_key, stopped = key, time.perf_counter()
            done = recorder.wait_complete(last_key, sent, 60.0)  # sent: the last cloud's
            rss_samples.append(rss_mb(node.pid))
            backlog = float('nan') if done is None else (done - sent) * 1e3
            planned = sum(1 for k in recorder.expected if first_key <= k <= last_key)
            reference = float(np.median(rss_samples[1:3]))
            drift = (rss_samples[-1] - reference) / reference
            print(f'\nsoak: {args.soak} clouds at {args.rate:g} Hz in '
                  f'{stopped - start:.1f} s; {planned} planned, the rest dropped as stale')
            print(f'soak RSS MiB: start {reference:.0f}, end {rss_samples[-1]:.0f}, max '
                  f'{max(rss_samples):.0f}; drift {100 * drift:+.1f} % (target < 5 %)')
            print(f'soak backlog: the outputs of the last cloud arrived {backlog:.0f} ms after it '
                  f'was published (one plan ~ {p50:.0f} ms: ratio {backlog / p50:.2f})')
            if done is None or abs(drift) >= 0.05:
                status = 1
    finally:
        recorder.close()
        node.send_signal(signal.SIGINT)
        try:
            code = node.wait(30)
        except subprocess.TimeoutExpired:
            node.kill()
            code = 'killed'
        log.close()
        print(f'\nplanner exit status after SIGINT: {code}')
    return status


if __name__ == '__main__':
    sys.exit(main())
