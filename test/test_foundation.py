"""
The package installs the way ROS users expect.

`ros2 run foldpath_ros planner` is reproduced without ros2cli: the ament index gives the
package prefix, `<prefix>/lib/foldpath_ros/planner` must be an executable, and started with
`--ros-args` it must put its node on the DDS graph (seen from this process) and exit 0 on
SIGINT. Both installs are checked: the project virtualenv and a colcon workspace.
"""
import os
from pathlib import Path
import shutil
import subprocess
import sys
import uuid

import pytest
from ros_harness import start_and_interrupt

REPO = Path(__file__).resolve().parents[1]


def _planner_executable(prefix):
    return Path(prefix) / 'lib' / 'foldpath_ros' / 'planner'


def _run_planner_and_interrupt(executable, model_path, env):
    """Start the planner like `ros2 run` does, see it on the graph, SIGINT it; return rc, log."""
    node_name = f'planner_found_{uuid.uuid4().hex[:8]}'
    command = [str(executable), '--ros-args', '-r', f'__node:={node_name}',
               '-p', f'model_path:={model_path}']
    return start_and_interrupt(command, node_name, env)


def test_ament_index_lists_package_with_executable():
    """The ament index in the venv prefix knows foldpath_ros and its planner executable."""
    from ament_index_python.packages import get_package_prefix, get_package_share_directory

    prefix = get_package_prefix('foldpath_ros')
    assert Path(prefix) == Path(sys.prefix)
    executable = _planner_executable(prefix)
    assert executable.is_file() and os.access(executable, os.X_OK), executable
    share = Path(get_package_share_directory('foldpath_ros'))
    assert (share / 'package.xml').is_file()


def test_ros2_run_planner_in_venv(tiny_checkpoint):
    """`ros2 run foldpath_ros planner` in the project venv starts a node and stops on SIGINT."""
    from ament_index_python.packages import get_package_prefix

    executable = _planner_executable(get_package_prefix('foldpath_ros'))
    returncode, output = _run_planner_and_interrupt(executable, tiny_checkpoint,
                                                    dict(os.environ))
    assert returncode == 0, output


def test_package_xml_is_valid_ament_python():
    """catkin_pkg validates package.xml (an invalid one silently demotes colcon's type)."""
    from catkin_pkg.package import parse_package

    package = parse_package(str(REPO / 'package.xml'))
    package.validate()
    assert package.name == 'foldpath_ros'
    assert package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    depends = {dep.name for dep in package.exec_depends}
    for name in ('rclpy', 'sensor_msgs', 'nav_msgs', 'std_srvs', 'trajectory_msgs',
                 'visualization_msgs', 'diagnostic_msgs'):
        assert name in depends


def _tracked_files():
    listing = subprocess.run(['git', 'ls-files', '-z'], cwd=REPO, capture_output=True,
                             check=True).stdout.decode()
    return [name for name in listing.split('\0') if name]


@pytest.mark.slow
def test_colcon_build_and_ros2_run(tmp_path, tiny_checkpoint):
    """A colcon workspace builds the package as ros.ament_python and its install runs."""
    colcon = shutil.which('colcon')
    assert colcon, 'colcon is part of the pinned test requirements'
    source = tmp_path / 'ws' / 'src' / 'foldpath_ros'
    for name in _tracked_files():
        if not (REPO / name).is_file():
            continue  # deleted in the work tree but not yet committed
        target = source / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / name, target)
    workspace = tmp_path / 'ws'

    listing = subprocess.run([colcon, 'list'], cwd=workspace, capture_output=True, text=True,
                             check=True).stdout
    assert 'foldpath_ros' in listing and '(ros.ament_python)' in listing, listing

    build = subprocess.run([colcon, 'build'], cwd=workspace, capture_output=True, text=True,
                           timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    install = workspace / 'install' / 'foldpath_ros'
    executable = _planner_executable(install)
    assert executable.is_file() and os.access(executable, os.X_OK)
    assert (install / 'share' / 'foldpath_ros' / 'package.xml').is_file()

    # After `. install/setup.sh` the package is on AMENT_PREFIX_PATH and the lookup finds it.
    probe = ('import os, sys\n'
             'from ament_index_python.packages import get_package_prefix\n'
             'import foldpath_ros\n'
             'print(os.environ["AMENT_PREFIX_PATH"])\n'
             'print(get_package_prefix("foldpath_ros"))\n'
             'print(foldpath_ros.__file__)\n')
    shell = (f'. "{workspace}/install/setup.sh" && env -0 && printf "\\n---\\n" && '
             f'"{sys.executable}" -c \'{probe}\'')
    result = subprocess.run(['sh', '-c', shell], cwd=workspace, capture_output=True, text=True,
                            env=dict(os.environ), check=True)
    env_dump, probe_out = result.stdout.split('\n---\n')
    ament_path, prefix, module_file = probe_out.strip().splitlines()
    assert str(install) in ament_path.split(os.pathsep)
    assert Path(prefix) == install
    assert str(install) in module_file, 'the colcon install, not the venv copy, is imported'

    env = dict(item.split('=', 1) for item in env_dump.split('\0') if '=' in item)
    returncode, output = _run_planner_and_interrupt(executable, tiny_checkpoint, env)
    assert returncode == 0, output
