"""
The planner node over real DDS: a child process planning, this process publishing/receiving.

Two nodes run for the whole module (started in parallel): ``auto`` plans every cloud;
``manual`` (auto_plan=false) plans only on ``replan`` and takes the bad inputs and the fuzz.
Both use a tiny random-weight checkpoint of the real architecture and format, so what is
checked is the plumbing (counts, frames, stamps, slots, mapping back to metres against an
in-process Planner on the same cloud), not the quality of the paths.
"""
import time

from checkpoints import write_tiny_checkpoint
from foldpath_ros.planner import Planner, PlannerSettings
from foldpath_ros.ros.cloud import decode_cloud, encode_cloud
from foldpath_ros.ros.messages import spray_message, spray_windows
from hypothesis import given, HealthCheck, seed, settings, strategies as st
import numpy as np
import pytest
from ros_harness import next_stamp, PlannerClient, PlannerProcess
from sensor_msgs.msg import PointField

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    """Return a tiny checkpoint written for this module."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp('node_ckpt'))


@pytest.fixture(scope='module')
def nodes(checkpoint):
    """Start the 'auto' and 'manual' planner nodes and a client for each; stop with SIGINT."""
    common = {'cloud_reliability': 'reliable', 'confidence_threshold': 0.0}
    processes = {
        'auto': PlannerProcess(checkpoint, common),
        'manual': PlannerProcess(checkpoint, {**common, 'auto_plan': 'false', 'max_paths': 2}),
    }
    clients = {}
    try:
        for key, process in processes.items():
            clients[key] = PlannerClient(process)
        for client in clients.values():
            client.wait_ready()
            client.wait_subscribed()
        yield clients
    finally:
        for client in clients.values():
            client.close()
        codes = {key: process.interrupt() for key, process in processes.items()}
        logs = {key: process.output()[-2000:] for key, process in processes.items()}
    assert codes == {'auto': 0, 'manual': 0}, (codes, logs)


def _cloud(points, frame='part_frame', stamp=None):
    return encode_cloud(points, frame_id=frame, stamp=stamp or next_stamp())


def _positions(path_msg):
    return np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z]
                     for p in path_msg.poses])


def test_every_output_of_a_plan(nodes, part_points, checkpoint):
    """Types, equal counts, frames and stamps copied, poses finite and equal to the core's."""
    client = nodes['auto']
    stamp = next_stamp()
    cloud = _cloud(part_points, stamp=stamp)
    client.publish(cloud)
    plan = client.plan_for(stamp)
    count = len(plan['paths'])
    assert count == len(plan['trajectories']) == len(plan['spray']) == len(
        plan['confidences']) > 0
    assert len([m for m in plan['markers'].markers if m.ns == 'paths']) == count

    expected = Planner.from_checkpoint(checkpoint).plan(
        decode_cloud(cloud), PlannerSettings(confidence_threshold=0.0))
    assert expected.num_paths == count
    np.testing.assert_allclose(plan['confidences'], expected.confidences, atol=1e-5)
    for k, (path_msg, trajectory_msg) in enumerate(zip(plan['paths'], plan['trajectories'])):
        assert path_msg.header.frame_id == trajectory_msg.header.frame_id == 'part_frame'
        assert (path_msg.header.stamp.sec, path_msg.header.stamp.nanosec) == (
            stamp.sec, stamp.nanosec)
        positions = _positions(path_msg)
        assert np.isfinite(positions).all() and len(positions) == len(trajectory_msg.points)
        np.testing.assert_allclose(positions, expected.trajectories[k].positions, atol=1e-4)
        base = stamp.sec + stamp.nanosec * 1e-9
        stamps = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 - base
                           for p in path_msg.poses])
        np.testing.assert_allclose(stamps, expected.trajectories[k].t, atol=1e-6)
        quaternions = np.array([[p.pose.orientation.x, p.pose.orientation.y,
                                 p.pose.orientation.z, p.pose.orientation.w]
                                for p in path_msg.poses])
        np.testing.assert_allclose(np.linalg.norm(quaternions, axis=1), 1.0, atol=1e-9)
        gun = plan['spray'][k]
        assert gun.joint_names == ['spray_gun'] and gun.header.frame_id == 'part_frame'
        assert spray_windows(gun) == spray_windows(
            spray_message(expected.trajectories[k], gun.header))
    # The network's untrained paths still land in the part's neighbourhood once mapped back
    # to metres: within a few scale factors of the cloud's centroid.
    centre = part_points.mean(axis=0)
    for path_msg in plan['paths']:
        assert np.linalg.norm(_positions(path_msg) - centre, axis=1).max() < 5 * 0.5


def test_fewer_paths_clear_stale_slots_and_threshold_at_run_time(nodes, part_points):
    """Raising confidence_threshold at run time gives fewer paths; their slots are emptied."""
    client = nodes['auto']
    assert all(r.successful for r in client.set_parameters(confidence_threshold=0.0))
    stamp = next_stamp()
    client.publish(_cloud(part_points, stamp=stamp))
    first = client.plan_for(stamp)
    values = sorted(first['confidences'])
    assert len(values) >= 2, 'need two paths to test clearing'
    threshold = 0.5 * (values[-1] + values[-2])  # only the most confident path survives
    assert all(r.successful for r in client.set_parameters(confidence_threshold=threshold))
    assert client.get_parameters('confidence_threshold') == {
        'confidence_threshold': pytest.approx(threshold)}
    stamp = next_stamp()
    client.publish(_cloud(part_points, stamp=stamp))
    second = client.plan_for(stamp)
    assert len(second['paths']) == 1
    assert second['confidences'][0] == pytest.approx(values[-1], abs=1e-5)
    assert second['cleared'] == list(range(1, len(values)))
    trajectory = client.latest('trajectories/path_01')
    assert trajectory.header.stamp.sec == stamp.sec and not trajectory.points
    assert all(r.successful for r in client.set_parameters(confidence_threshold=0.0))


def test_invalid_parameters_are_refused(nodes):
    """Negative speed, threshold > 1, bad axis, frame with spaces, read-only model: refused."""
    client = nodes['auto']
    before = client.get_parameters('spray_speed', 'confidence_threshold', 'nozzle_axis',
                                   'frame_id')
    for name, value in (('spray_speed', -0.2), ('confidence_threshold', 1.5),
                        ('nozzle_axis', 'up'), ('frame_id', 'my frame'),
                        ('max_paths', 0), ('control_period', 0.0),
                        ('model_path', '/elsewhere.safetensors')):
        (result,) = client.set_parameters(**{name: value})
        assert not result.successful, (name, value)
        assert result.reason, name
    assert client.get_parameters(*before) == before


def test_replan_while_clouds_stream(nodes, part_points):
    """Replan answers (success) while clouds keep arriving; the newest cloud wins."""
    client = nodes['auto']
    results = []
    stamps = []
    for round_ in range(3):
        for _ in range(4):
            stamps.append(next_stamp())
            client.publish(_cloud(part_points, stamp=stamps[-1]))
            time.sleep(0.01)
        results.append(client.replan(timeout=60.0))
    assert all(result.success for result in results), [r.message for r in results]
    client.plan_for(stamps[-1])
    values = client.diagnostics(lambda v: int(v['plans']) >= 3)
    # Best-effort depth-1 delivery may overwrite a queued cloud, so not all 12 need arrive;
    # the newest did (plan_for above), and every round's replan planned a cloud.
    assert int(values['clouds received']) >= 3


def test_frame_override(nodes, part_points):
    """frame_id parameter replaces the cloud's frame on every output."""
    client = nodes['auto']
    assert all(r.successful for r in client.set_parameters(frame_id='robot_base'))
    try:
        stamp = next_stamp()
        client.publish(_cloud(part_points, frame='scanner', stamp=stamp))
        plan = client.plan_for(stamp)
        assert {p.header.frame_id for p in plan['paths']} == {'robot_base'}
        assert {m.header.frame_id for m in plan['markers'].markers} == {'robot_base'}
    finally:
        client.set_parameters(frame_id='')


def test_replan_before_any_cloud_and_manual_mode(nodes, part_points):
    """auto_plan=false: replan fails before a cloud, plans the latest one on request."""
    client = nodes['manual']
    response = client.replan()
    assert not response.success and 'no valid cloud' in response.message
    stamp = next_stamp()
    client.publish(_cloud(part_points, stamp=stamp))
    client.diagnostics(lambda v: int(v['clouds received']) >= 1)
    time.sleep(0.5)
    assert client.latest('markers') is None  # nothing planned without replan
    response = client.replan()
    assert response.success, response.message
    assert 'paths' in response.message
    client.plan_for(stamp)


def _bad_clouds(part_points):
    few = encode_cloud(part_points[:100])  # tiny model needs 256 points
    identical = encode_cloud(np.repeat([[0.1, 0.2, 0.3]], 1000, axis=0))
    no_z = encode_cloud(part_points)
    no_z.fields = no_z.fields[:2]
    integer = encode_cloud(part_points)
    integer.fields[2].datatype = PointField.INT32
    short = encode_cloud(part_points)
    short.data = bytes(short.data)[:-12]
    zero = encode_cloud(np.zeros((0, 3)))
    nan = encode_cloud(np.full((500, 3), np.nan))
    spaces = encode_cloud(part_points, frame_id='my scanner')
    for msg in (few, identical, no_z, integer, short, zero, nan):
        msg.header.frame_id = 'part_frame'
    return {
        'no z field': (no_z, 'no z field'),
        'integer xyz': (integer, 'INT32: integer'),
        'short data': (short, 'fewer than row_step'),
        'zero points': (zero, 'zero points'),
        'all NaN': (nan, 'no finite point'),
        'too few points': (few, 'the model needs at least 256'),
        'identical points': (identical, 'degenerate'),
        'frame with spaces': (spaces, 'whitespace'),
    }


@pytest.mark.parametrize('case', list(_bad_clouds(np.random.default_rng(0).random((400, 3)))))
def test_bad_input_rejected_and_node_keeps_serving(nodes, part_points, case):
    """Each bad cloud is rejected with its reason; the previous plan stays; replan works."""
    client = nodes['manual']
    stamp = next_stamp()
    client.publish(_cloud(part_points, stamp=stamp))
    assert client.replan().success
    client.plan_for(stamp)
    before = client.diagnostics()
    rejected = int(before['clouds rejected'])
    msg, reason = _bad_clouds(part_points)[case]
    msg.header.stamp = next_stamp()
    client.publish(msg)
    values = client.diagnostics(lambda v: int(v['clouds rejected']) > rejected)
    assert reason in values['last rejection'], values['last rejection']
    assert values['_level'] == b'\x01'  # WARN
    still = client.latest('markers').markers[0].header.stamp
    assert (still.sec, still.nanosec) == (stamp.sec, stamp.nanosec)  # previous plan stays
    response = client.replan()  # replans the previous valid cloud
    assert response.success, response.message
    plan = client.plan_for(stamp)
    assert plan['paths']


def test_ten_million_point_cloud(nodes, part_points):
    """A 10^7-point cloud is decimated within bounded memory and planned; node keeps serving."""
    client = nodes['manual']
    count = 10_000_000
    big = np.empty((count, 3), np.float32)  # (M, 3)
    big[:] = part_points[np.arange(count) % 2999]  # 2999 is coprime with the stride 10
    stamp = next_stamp()
    received = int(client.diagnostics()['clouds received'])
    started = time.monotonic()
    client.publish(_cloud(big, stamp=stamp))
    del big
    client.diagnostics(lambda v: int(v['clouds received']) > received, timeout=60.0)
    print(f'10^7-point cloud delivered in {time.monotonic() - started:.1f} s')
    response = client.replan(timeout=90.0)
    assert response.success, response.message
    client.plan_for(stamp, timeout=60.0)


@st.composite
def _fuzz_clouds(draw):
    from test_ros_cloud import mutated_clouds, random_clouds

    return draw(st.one_of(random_clouds(), mutated_clouds()))


def test_fuzz_live_node(nodes, part_points):
    """A few hundred random/mutated clouds at the live node; it still answers replan."""
    client = nodes['manual']
    stamp = next_stamp()
    client.publish(_cloud(part_points, stamp=stamp))
    assert client.replan().success
    before = int(client.diagnostics()['clouds received'])
    sent = []

    @settings(max_examples=300, deadline=None, suppress_health_check=list(HealthCheck),
              database=None)
    @seed(14)
    @given(_fuzz_clouds())
    def send(msg):
        msg.header.frame_id = 'fuzz'
        client.publish(msg)
        sent.append(1)
        time.sleep(0.003)

    send()
    assert len(sent) >= 300
    # The cloud subscription is best effort, depth 1 (sensor-data QoS): while the node decodes
    # a large fuzz cloud DDS overwrites the queued ones, so how many arrive depends on what
    # hypothesis drew; require that fuzz clouds reached the callback, were refused, and that
    # the node still answers.
    values = client.diagnostics(lambda v: int(v['clouds received']) > before, timeout=30.0)
    assert int(values['clouds rejected']) > 0
    response = client.replan()
    assert response.success, response.message
    assert nodes['manual'].planner.alive()
    log = nodes['manual'].planner.output()
    assert 'RuntimeWarning' not in log and 'Traceback' not in log, log[-3000:]


def test_diagnostics_report(nodes):
    """Diagnostics name the node and carry latency, stage timings and rejection counts."""
    values = nodes['auto'].diagnostics(lambda v: 'last latency ms' in v)
    for key in ('clouds received', 'clouds dropped (newer arrived)', 'clouds rejected',
                'clouds lost in transport', 'plans', 'last plan id', 'last network ms',
                'last smooth ms', 'last retime ms', 'last total ms', 'last plan dropped paths',
                'model'):
        assert key in values, key
    assert float(values['last latency ms']) > 0


def test_demo_cell_against_the_node(nodes, tmp_path):
    """The demo cell (another process) gets a plan, replans, prints its table, writes a PNG."""
    import subprocess
    import sys

    planner = nodes['auto'].planner
    png = tmp_path / 'demo.png'
    result = subprocess.run(
        [sys.executable, '-m', 'foldpath_ros.ros.demo_cell', '--category', 'shelves',
         '--points', '2000', '--png', str(png), '--timeout', '60', '--ros-args', '-r',
         f'__ns:={planner.namespace}'], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'path  confidence   length m  duration s  gun on s' in result.stdout
    assert 's of motion, gun on for' in result.stdout
    assert 'replan: plan' in result.stdout
    assert png.stat().st_size > 10_000
