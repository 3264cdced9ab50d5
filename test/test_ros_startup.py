"""
The planner node's start-up failures: one clear line naming the problem, exit status 1.

The node is started the way users start it (``python -m foldpath_ros.ros.node --ros-args``);
its complete output is checked, so a traceback or a second line fails the test.
"""
import subprocess
import sys
import uuid

import pytest

pytestmark = pytest.mark.slow


def _start(*parameters, timeout=60):
    command = [sys.executable, '-m', 'foldpath_ros.ros.node', '--ros-args', '-r',
               f'__node:=planner_{uuid.uuid4().hex[:8]}']
    for parameter in parameters:
        command += ['-p', parameter]
    result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    lines = [line for line in (result.stdout + result.stderr).splitlines() if line.strip()]
    return result.returncode, lines


def test_missing_model_one_line(tmp_path):
    """A model path that does not exist: one error line naming it, status 1."""
    missing = tmp_path / 'nowhere' / 'model.safetensors'
    code, lines = _start(f'model_path:={missing}')
    assert code == 1
    assert len(lines) == 1, lines
    assert str(missing) in lines[0] and 'cannot load model' in lines[0]


def test_corrupt_model_one_line(tmp_path, tiny_checkpoint):
    """Garbage weights beside a valid JSON: one line naming the weights file, status 1."""
    weights = tmp_path / 'broken.safetensors'
    weights.write_bytes(b'\x00' * 64)
    (tmp_path / 'broken.json').write_text(tiny_checkpoint.with_suffix('.json').read_text())
    code, lines = _start(f'model_path:={weights}')
    assert code == 1
    assert len(lines) == 1, lines
    assert str(weights) in lines[0] and 'safetensors' in lines[0]


@pytest.mark.parametrize('parameter,message', [
    ('spray_speed:=-1.0', 'spray_speed'),
    ('cloud_reliability:=sometimes', 'cloud_reliability'),
    ('frame_id:=my frame', 'frame_id'),
])
def test_invalid_parameter_override_one_line(tiny_checkpoint, parameter, message):
    """An invalid -p override is refused at start-up with one line, status 1."""
    code, lines = _start(f'model_path:={tiny_checkpoint}', parameter)
    assert code == 1
    assert len(lines) == 1, lines
    assert message in lines[0]
