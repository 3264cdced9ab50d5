"""
The planner node under bad clouds, bad plans and integrators (issue 14), over real DDS.

A node in a child process (``manual``: plans on ``replan`` only, started with an integer
literal for a double parameter) takes refused clouds, a part in millimetres, retiming
budgets that cut paths, and parameter edge cases; others check the shutdown in the middle of
a plan, the documented diagnostics, and large best-effort clouds from a default-configured
publisher in another process, with and without the recipe of ``msg_docs/scanner_fastdds.xml``.
"""
import os
from pathlib import Path
import re
import subprocess
import sys
import time

from checkpoints import write_tiny_checkpoint, write_tiny_set
from foldpath_ros.ros.cloud import encode_cloud
from foldpath_ros.ros.diagnostics import KEYS, STAGES
from foldpath_ros.ros.messages import plan_id_of
import numpy as np
import pytest
from ros_harness import (doc_section, next_stamp, PlannerClient, PlannerProcess, ReplanCaller,
                         REPO, start_and_interrupt)

pytestmark = pytest.mark.slow


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory):
    """Return a tiny checkpoint written for this module."""
    return write_tiny_checkpoint(tmp_path_factory.mktemp('robust_ckpt'))


@pytest.fixture(scope='module')
def manual(checkpoint):
    """Start a replan-only node with ``max_jerk:=50`` (an integer for a double)."""
    process = PlannerProcess(checkpoint, {'cloud_reliability': 'reliable',
                                          'confidence_threshold': 0.0, 'auto_plan': 'false',
                                          'max_jerk': 50})
    client = PlannerClient(process)
    try:
        client.wait_ready()
        client.wait_subscribed()
        yield client
    finally:
        client.close()
        code = process.interrupt()
        log = process.output()
    assert code == 0, log[-2000:]
    assert 'RuntimeWarning' not in log and 'Traceback' not in log, log[-3000:]


def _cloud(points, stamp=None, dtype=np.float32):
    return encode_cloud(points, frame_id='part_frame', stamp=stamp or next_stamp(), dtype=dtype)


def _deliver(client, msg):
    """Publish ``msg`` and wait until the node took it (its 'clouds received' went up)."""
    before = int(client.diagnostics()['clouds received'])
    client.publish(msg)
    client.diagnostics(lambda v: int(v['clouds received']) > before)


def _good_plan(client, points):
    stamp = next_stamp()
    _deliver(client, _cloud(points, stamp))
    response = client.replan()
    assert response.success, response.message
    client.plan_for(stamp)
    return stamp


def _bad_clouds(points):
    box64 = lambda scaled: _cloud(scaled, dtype=np.float64)  # noqa: E731
    one_far = points.copy()
    one_far[5] = [1e300, 0.0, 0.0]
    same_offset = _cloud(points)
    for field in same_offset.fields:
        field.offset = 0
    staggered = _cloud(points)
    for field, offset in zip(staggered.fields, (0, 2, 4)):
        field.offset = offset
    float32_huge = _cloud(points * (3e38 / np.abs(points).max()))  # finite in FLOAT32
    return {
        'float64 x 1e300': (box64(points * 1e300), 'beyond the float32 range'),
        'one point at 1e300': (box64(one_far), 'beyond the float32 range'),
        'float64 x 1e39': (box64(points * 1e39), 'beyond the float32 range'),
        'float32 up to 3e38': (float32_huge, 'not a part in metres'),
        'box at 1e30': (box64(points * 1e30), 'not a part in metres'),
        'x, y, z at offset 0': (same_offset, 'overlap'),
        'x@0 y@2 z@4': (staggered, 'overlap'),
    }


def test_refused_clouds_never_displace_the_last_good_one(manual, part_points):
    """Every impossible cloud is refused with its reason; replan keeps planning the good one."""
    good = _good_plan(manual, part_points)
    for case, (msg, reason) in _bad_clouds(part_points).items():
        rejected = int(manual.diagnostics()['clouds rejected'])
        manual.publish(msg)
        values = manual.diagnostics(lambda v: int(v['clouds rejected']) > rejected)
        assert reason in values['last rejection'], (case, values['last rejection'])
        response = manual.replan()
        assert response.success, (case, response.message)
        plan = manual.plan_for(good)  # the good cloud's stamp: it was replanned
        assert plan['paths'], case
    assert 'internal error' not in manual.planner.output()


def test_millimetre_part_plans_with_a_units_warning(manual, part_points):
    """A part in millimetres: the plan says its measured size and suggests millimetres."""
    stamp = next_stamp()
    _deliver(manual, _cloud(part_points * 1000.0, stamp))
    started = time.monotonic()
    response = manual.replan(timeout=60.0)
    elapsed = time.monotonic() - started
    assert response.success, response.message
    values = manual.diagnostics(lambda v: 'millimetres' in v.get('last size warning', ''))
    extent = np.linalg.norm(part_points * 1000.0 - (part_points * 1000.0).mean(axis=0),
                            axis=1).max()
    assert f'part size {extent:.3g} m' in values['last size warning']
    assert re.search(r'WARN.*part size .* millimetres', manual.planner.output())
    # Bounded: network + retime_plan_budget (4 s) + messages, even on a loaded machine.
    assert elapsed < 15.0, elapsed
    _good_plan(manual, part_points)


def test_cut_and_duplicate_paths_are_reported_everywhere(manual, part_points):
    """Paths cut by the retiming budget or dropped as duplicates: log, diagnostics, replan."""
    assert all(r.successful for r in manual.set_parameters(retime_path_budget=0.001))
    try:
        _deliver(manual, _cloud(part_points))
        response = manual.replan()
        assert response.success, response.message
        assert re.search(r'dropped \d+: query \d+: retiming took more than 0.001 s '
                         r'\(retime_path_budget\)', response.message), response.message
        plan_id = response.message.split()[1].rstrip(':')
        values = manual.diagnostics(lambda v: v.get('last plan id') == plan_id)
        assert int(values['last plan dropped paths']) > 0
        assert 'retime_path_budget' in values['last plan drop reasons']
        assert f'plan {plan_id}: ' in manual.planner.output()
        assert 'retime_path_budget' in manual.planner.output()
    finally:
        assert all(r.successful for r in manual.set_parameters(retime_path_budget=2.0))
    assert all(r.successful for r in manual.set_parameters(duplicate_distance=1.0))
    try:
        response = manual.replan()
        assert response.success and 'duplicate of query' in response.message, response.message
    finally:
        assert all(r.successful for r in manual.set_parameters(duplicate_distance=0.02))


def test_plan_id_on_every_output_that_can_carry_it(manual, part_points):
    """The replan answer, confidences' layout, markers' text and diagnostics share the id."""
    stamp = next_stamp()
    _deliver(manual, _cloud(part_points, stamp))
    response = manual.replan()
    plan_id = re.match(r'plan ([0-9a-f]{12}): ', response.message).group(1)
    plan = manual.plan_for(stamp)
    confidences = manual.latest('confidences')
    assert plan_id_of(confidences) == plan_id
    assert confidences.layout.dim[0].label == 'paths'
    assert confidences.layout.dim[0].size == len(confidences.data) == len(plan['paths'])
    assert {marker.text for marker in plan['markers'].markers} == {f'plan {plan_id}'}
    assert manual.diagnostics(lambda v: v.get('last plan id') == plan_id)
    again = manual.replan()
    assert again.success and not again.message.startswith(f'plan {plan_id}')


def test_integer_literals_and_exact_ranges(manual):
    """Integers for doubles (at start-up and on set) are accepted; 5.0000001 > 5.0 refused."""
    assert manual.get_parameters('max_jerk') == {'max_jerk': 50.0}
    assert isinstance(manual.get_parameters('max_jerk')['max_jerk'], float)
    (result,) = manual.set_parameters(max_jerk=40)
    assert result.successful, result.reason
    assert manual.get_parameters('max_jerk') == {'max_jerk': 40.0}
    (result,) = manual.set_parameters(spray_speed=5.0000001)
    assert not result.successful and 'spray_speed must lie in [0.001, 5]' in result.reason
    (result,) = manual.set_parameters(spray_speed=5)
    assert result.successful, result.reason
    (result,) = manual.set_parameters(max_paths=2.0)  # a double for an integer: refused
    assert not result.successful
    assert all(r.successful for r in manual.set_parameters(spray_speed=0.3))


def _documented_keys():
    section = doc_section('planner_node.md', 'Diagnostics')
    keys = []
    for line in section.splitlines():
        match = re.match(r'\| `([^`]+)` \|', line)
        if match:
            keys.append(match.group(1))
    return keys


def test_diagnostics_name_keys_and_order_as_documented(manual, part_points):
    """Status named after the node, every key documented, in the documented order."""
    bad = _cloud(part_points)
    bad.fields = bad.fields[:2]  # no z: a rejection, so 'rejected (<kind>)' is present
    _deliver(manual, bad)
    _good_plan(manual, part_points)
    values = manual.diagnostics(lambda v: 'last latency ms' in v)
    assert values['_name'] == manual.planner.fqn and ': planner' not in values['_name']
    assert _documented_keys() == list(KEYS)
    keys = values['_keys']
    generic = []
    for key in keys:
        if key.startswith('rejected ('):
            key = 'rejected (<kind>)'
        elif key.startswith('last ') and key.endswith(' ms') and key[5:-3] in STAGES:
            key = 'last <stage> ms'
        if not generic or generic[-1] != key:
            generic.append(key)
    assert generic == [key for key in KEYS if key in generic]
    assert set(generic) == set(KEYS)  # a plan exists and clouds were rejected: all present
    stages = [key[5:-3] for key in keys if key[5:-3] in STAGES and key.startswith('last ')]
    assert stages == [stage for stage in STAGES if stage in stages] and 'smooth' in stages


@pytest.fixture(scope='module')
def small_random(tmp_path_factory):
    """Return a random-weight checkpoint of configs/small.yaml (a slow, poor model)."""
    import torch

    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.config import load_config_file
    from foldpath_ros.model.foldpath import build_model

    config, _ = load_config_file(REPO / 'configs' / 'small.yaml')
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp('small_random') / 'small_random',
                           build_model(config), normalization_scale=0.6,
                           categories=['cuboids'])


@pytest.mark.parametrize('workers', [1, 2])
def test_shutdown_in_the_middle_of_a_plan_is_quiet_and_quick(small_random, part_points,
                                                             workers):
    """SIGINT while retiming a slow plan (in-thread or pooled): exit 0 fast, nothing logged."""
    process = PlannerProcess(small_random, {
        'cloud_reliability': 'reliable', 'confidence_threshold': 0.0,
        'retime_path_budget': 0.0, 'retime_plan_budget': 0.0, 'duplicate_distance': 0.0,
        'path_smoothing': 0.0, 'num_waypoints': 1000, 'control_period': 0.001,
        'spray_speed': 0.05, 'retime_workers': workers})
    client = PlannerClient(process)
    try:
        client.wait_ready()
        client.wait_subscribed()
        client.wait_for(lambda: 'warm-up plan done' in process.output(), 90.0, 'warm-up')
        client.publish(_cloud(part_points))
        time.sleep(1.0)
        assert re.search(r'plan [0-9a-f]{12}:', process.output()) is None, 'plan finished'
        started = time.monotonic()
        code = process.interrupt(timeout=20.0)
        elapsed = time.monotonic() - started
    finally:
        client.close()
        process.interrupt()
    log = process.output()
    assert code == 0, log[-2000:]
    assert elapsed < 4.5, elapsed  # the exit watchdog fires at 3 s
    for text in ('internal error', 'RCLError', 'Traceback', 'context is invalid'):
        assert text not in log, log[-2000:]
    print(f'retime_workers {workers}: stopped {elapsed:.2f} s after SIGINT')


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, '-m', 'foldpath_ros.ros.node', *args],
                          capture_output=True, text=True, timeout=timeout)


def test_help_prints_usage_and_exits_0():
    """``planner --help`` prints usage and every parameter, exits 0, starts nothing."""
    started = time.monotonic()
    result = _cli('--help')
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith('usage: ros2 run foldpath_ros planner')
    for name in ('model_path', 'spray_speed', 'retime_plan_budget', 'duplicate_distance'):
        assert f'  {name} (' in result.stdout
    assert 'planner ready' not in result.stdout + result.stderr
    assert time.monotonic() - started < 60.0  # an interpreter start on a loaded machine


@pytest.mark.parametrize('name,expected', [
    ('model.pt', "model.pt: '.pt' is not a supported model format"),
    ('weights_only.json', 'model weights'),
])
def test_model_errors_name_the_given_file(tmp_path, checkpoint, name, expected):
    """A .pt path, a config without its weights: one line naming the file, status 1."""
    path = tmp_path / name
    path.write_text(checkpoint.with_suffix('.json').read_text())
    result = _cli('--ros-args', '-p', f'model_path:={path}')
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 1 and len(lines) == 1, lines
    assert expected in lines[0] and str(path) in lines[0]


def test_startup_refuses_a_double_just_above_its_range(checkpoint):
    """``-p spray_speed:=5.0000001`` at start-up: refused in one line."""
    result = _cli('--ros-args', '-p', f'model_path:={checkpoint}', '-p',
                  'spray_speed:=5.0000001')
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 1 and len(lines) == 1, lines
    assert 'spray_speed must lie in [0.001, 5]' in lines[0]


@pytest.mark.parametrize('delay', [0.0, 0.3, 1.0])
def test_sigint_while_the_model_loads_is_a_clean_stop(checkpoint, delay):
    """SIGINT once the node is on the graph, while it may still load torch and the model: 0."""
    name = f'planner_stop_{int(delay * 10)}'
    returncode, output = start_and_interrupt(
        [sys.executable, '-m', 'foldpath_ros.ros.node', '--ros-args', '-p',
         f'model_path:={checkpoint}', '-r', f'__node:={name}'], name, delay=delay)
    assert returncode == 0, output[-2000:]
    for text in ('RCLError', 'Traceback'):
        assert text not in output, output[-2000:]


def test_startup_refuses_a_category_the_model_set_lacks(tmp_path):
    """``-p category:=shelves`` on a set without a shelves model: refused in one line."""
    model_set, _, _ = write_tiny_set(tmp_path)
    result = _cli('--ros-args', '-p', f'model_path:={model_set}', '-p', 'category:=shelves')
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    assert result.returncode == 1 and len(lines) == 1, lines
    assert "category 'shelves'" in lines[0] and "'cuboids', 'windows'" in lines[0]


def test_running_node_refuses_a_category_the_model_set_lacks(tmp_path):
    """Live: ``category`` shelves on a cuboids/windows set is refused; windows is taken."""
    model_set, _, _ = write_tiny_set(tmp_path)
    process = PlannerProcess(model_set, {'auto_plan': 'false'})
    client = PlannerClient(process)
    try:
        client.wait_ready()
        (refused,) = client.set_parameters(category='shelves')
        assert not refused.successful and "has models ['general', 'cuboids', 'windows']" in (
            refused.reason)
        assert client.get_parameters('category') == {'category': 'auto'}
        (taken,) = client.set_parameters(category='windows')
        assert taken.successful, taken.reason
        assert client.get_parameters('category') == {'category': 'windows'}
    finally:
        client.close()
        assert process.interrupt() == 0, process.output()[-2000:]


# Bursts of the default transport sent before the loss test gives up (see its docstring).
LOSS_BURSTS = 4


def _send(topic, megabytes, count, profile=None):
    env = dict(os.environ)
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if profile:
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    result = subprocess.run(
        [sys.executable, '-m', 'foldpath_ros.ros.cloud_sender', '--topic', topic,
         '--megabytes', *[str(m) for m in megabytes], '--count', str(count), '--period',
         '0.6'], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr


def test_large_best_effort_clouds_lost_reported_and_recipe_delivers(checkpoint):
    """
    2 MB best-effort clouds: all arrive with the recipe; lost (and said so) by default.

    Whether the default transport loses a burst depends on the host (a quiet, fast one may
    deliver every fragment), so the default's bursts are repeated until DDS reports a loss,
    and the test is skipped, saying so, if none is lost in ``LOSS_BURSTS`` bursts.
    """
    process = PlannerProcess(checkpoint, {'auto_plan': 'false'})  # best effort (default)
    client = PlannerClient(process)
    try:
        client.wait_ready()
        _send(process.topic('cloud'), [2.0], 3, REPO / 'msg_docs' / 'scanner_fastdds.xml')
        values = client.diagnostics(lambda v: int(v['clouds received']) >= 3, 20.0)
        assert int(values['clouds lost in transport']) == 0
        for burst in range(1, LOSS_BURSTS + 1):
            _send(process.topic('cloud'), [2.0, 0.1], 3)
            try:
                values = client.diagnostics(
                    lambda v: int(v['clouds lost in transport']) > 0, 10.0)
            except AssertionError:  # nothing lost (yet) on this host
                continue
            assert int(values['clouds received']) < 3 + 6 * burst
            client.wait_for(lambda: 'lost in transport' in process.output(), 10.0, 'warning')
            assert 'scanner_fastdds.xml' in process.output()
            break
        else:
            pytest.skip(f'no best-effort cloud lost in {LOSS_BURSTS} bursts of six on this '
                        'host: the loss warning was not exercised')
    finally:
        client.close()
        assert process.interrupt() == 0


def test_scanner_recipe_is_the_documented_profile():
    """The recipe file parses and gives the publisher a 64 MB shared-memory segment."""
    import xml.etree.ElementTree as ElementTree

    root = ElementTree.parse(Path(REPO) / 'msg_docs' / 'scanner_fastdds.xml').getroot()
    namespace = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'
    sizes = [int(node.text) for node in root.iter(f'{namespace}segment_size')]
    assert sizes == [64 * 2 ** 20]
    assert 'scanner_fastdds.xml' in (REPO / 'msg_docs' / 'planner_node.md').read_text()


def test_replan_answered_within_the_bound_during_a_burst(small_random, part_points):
    """
    A slow poor model and a burst of clouds: each replan within 2 plan bounds, cuts said.

    (Small messages on purpose: this client deserialises every output in Python, and long
    trajectories would delay its own service responses, not the node's.)
    """
    import threading

    budget = 0.5
    process = PlannerProcess(small_random, {
        'cloud_reliability': 'reliable', 'confidence_threshold': 0.0,
        'duplicate_distance': 0.0, 'path_smoothing': 0.0, 'num_waypoints': 1000,
        'retime_plan_budget': budget, 'retime_path_budget': budget,
        # One sampling: the bound below assumes a network stage under 0.5 s, and eight
        # samplings of 32 paths x 1000 waypoints run the path head 8x (seconds here).
        'ensemble_clouds': 1})
    client = PlannerClient(process)
    answers = []
    caller = None
    try:
        client.wait_ready()
        client.wait_subscribed()
        client.wait_for(lambda: 'warm-up plan done' in process.output(), 90.0, 'warm-up')
        caller = ReplanCaller(process)

        def call():
            for _ in range(3):
                time.sleep(0.7)
                answers.append(caller.call())
        thread = threading.Thread(target=call)
        thread.start()
        for _ in range(8):
            client.publish(_cloud(part_points))
            time.sleep(0.25)
        thread.join()
        # The client works through every output of eleven plans on one Python thread before
        # it sees the newest diagnostics: on a loaded 2-core host that took over 10 s once.
        values = client.diagnostics(lambda v: 'last retime ms' in v, timeout=30.0)
    finally:
        if caller is not None:
            caller.close()
        client.close()
        assert process.interrupt() == 0
    # Bound: 2 x (network + retime_plan_budget) + message building; the network and the
    # rest of a plan took well under 0.5 s here, 2 s of slack for the loaded test machine.
    bound = 2 * (budget + 0.5) + 2.0
    print('replan answers during the burst (s): '
          + ', '.join(f'{seconds:.2f}' for seconds, _ in answers))
    assert len(answers) == 3 and all(response.success for _, response in answers), answers
    assert max(seconds for seconds, _ in answers) < bound, answers
    assert float(values['last retime ms']) < 1000 * (budget + 0.5)
    assert 'retime_plan_budget' in values['last plan drop reasons'] or int(
        values['last plan dropped paths']) == 0
