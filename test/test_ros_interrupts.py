"""The planner's SIGINT hold during its start (``node._HeldInterrupts``), in child processes."""
import subprocess
import sys
import textwrap

import pytest

# Each case runs in a fresh interpreter: signal handlers are process-wide, and a test run
# started as a background job inherits SIGINT ignored, so the child sets Python's default
# handler first (what an interactive `ros2 run` has).
PRELUDE = '''
import os, signal, time
signal.signal(signal.SIGINT, signal.default_int_handler)
from foldpath_ros.ros.node import _HeldInterrupts

def interrupt():
    os.kill(os.getpid(), signal.SIGINT)
    time.sleep(0.3)  # the handler runs at the next bytecode; rclpy's thread shuts down
'''

CASES = {
    'held, then released': '''
import rclpy
held = _HeldInterrupts()
held.install()
rclpy.init()
interrupt()  # held: recorded, not raised; rclpy's handler still shut its context down
print('pending', held.pending, 'ok', rclpy.ok())
held.release()
second = rclpy.context.Context()  # the default one is spent
rclpy.init(context=second)
try:
    interrupt()
    print('not raised')
except KeyboardInterrupt:
    time.sleep(0.3)
    print('raised; ok', second.ok())  # and rclpy's handler still shuts down
''',
    'a non-default handler': '''
signal.signal(signal.SIGINT, signal.SIG_IGN)
held = _HeldInterrupts()
held.install()
interrupt()
print('holding', held.holding, 'pending', held.pending,
      'ignored', signal.getsignal(signal.SIGINT) is signal.SIG_IGN)
''',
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
