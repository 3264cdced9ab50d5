"""The planner's SIGINT hold during its start (``node._HeldInterrupts``), in child processes."""
import subprocess
import sys
import textwrap

import pytest

# Each case runs in a fresh interpreter: signal handlers are process-wide, and a test run
# started as a background job inherits SIGINT ignored, so the child sets Python's default
# handler first (what an interactive `ros2 run` has).
PRELUDE = """
import os, signal, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from foldpath_ros.ros.node import _HeldInterrupts

def wait_down(context):
    # rclpy's thread shuts the context down a moment after the signal
    deadline = time.monotonic() + 20.0
    while context.ok() and time.monotonic() < deadline:
        time.sleep(0.01)

def interrupt(context=None):
    # SIGINT to this process; wait until `context` is down
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.05)  # Python's handler runs at the next bytecode
    if context is not None:
        wait_down(context)
"""

CASES = {
    'held, then released': """
import rclpy
held = _HeldInterrupts()
held.install()
rclpy.init()
interrupt(rclpy.get_default_context())  # held: recorded, not raised; the context goes down
print('pending', held.pending, 'ok', rclpy.ok())
held.release()
second = rclpy.context.Context()  # the default one is spent
rclpy.init(context=second)
try:
    interrupt(second)
    print('not raised')
except KeyboardInterrupt:
    wait_down(second)
    print('raised; ok', second.ok())  # and rclpy's handler still shuts down
""",
    'a non-default handler': """
signal.signal(signal.SIGINT, signal.SIG_IGN)
held = _HeldInterrupts()
held.install()
interrupt()
print('holding', held.holding, 'pending', held.pending,
      'ignored', signal.getsignal(signal.SIGINT) is signal.SIG_IGN)
""",
}

EXPECTED = {
    'held, then released': 'pending True ok False\nraised; ok False\n',
    'a non-default handler': 'holding False pending False ignored True\n',
}


@pytest.mark.parametrize('case', sorted(CASES))
def test_sigint_hold(case):
    """Held: a SIGINT is recorded and rclpy still stops; released: it raises; SIG_IGN kept."""
    code = textwrap.dedent(PRELUDE) + textwrap.dedent(CASES[case])
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout == EXPECTED[case], result.stdout + result.stderr[-2000:]


# The planner's whole start with a SIGINT forced into it while it is held: during the model
# load (rclpy shuts the context down before the node's first publisher exists), or at its
# very end (the node is up, and the context goes down before the executor exists: its guard
# conditions would refuse the dead context).
FORCED_SIGINT = """
import sys
from foldpath_ros.ros import node as planner

class Interrupted(planner.PlannerNode):
    def __init__(self):
        super().__init__()
        if sys.argv[2] == 'end':
            interrupt(self.context)

    def _declare_and_load(self):
        if sys.argv[2] == 'load':
            interrupt(self.context)
        return super()._declare_and_load()

if __name__ == '__main__':
    planner.PlannerNode = Interrupted
    # one retimer and no per-path budget: a warm-up plan retimes in the planning thread.
    # A worker process would take seconds to start on a loaded machine, outlast the exit
    # watchdog (whose os._exit leaves it running) and hold this test's pipes open.
    try:
        code = planner._run(['planner', '--ros-args', '-p', 'model_path:=' + sys.argv[1],
                             '-p', 'retime_workers:=1', '-p', 'retime_path_budget:=0.0',
                             '-r', '__node:=planner_forced_sigint'])
    except planner._StoppedWhileStarting:
        code = 'stopped while starting'
    print('status', code)
"""


@pytest.mark.parametrize('where,expected', [('load', 'status stopped while starting'),
                                            ('end', 'status 0')])
def test_a_sigint_held_during_the_start_is_a_clean_stop(tiny_checkpoint, where, expected):
    """A SIGINT held in the model load or at the start's end: a clean stop, no traceback."""
    code = textwrap.dedent(PRELUDE) + textwrap.dedent(FORCED_SIGINT)
    result = subprocess.run([sys.executable, '-c', code, str(tiny_checkpoint), where],
                            capture_output=True, text=True, timeout=120)
    output = result.stdout + result.stderr
    assert result.returncode == 0 and expected in result.stdout, output[-2000:]
    assert 'Traceback' not in output and 'took over' not in output, output[-2000:]
    assert ('planner ready' in output) == (where == 'end'), output[-2000:]
