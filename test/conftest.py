"""Test-wide isolation: a unique ROS domain per run, localhost-only discovery, 2 torch threads."""
import os
import random

# A unique ROS_DOMAIN_ID per test run so parallel runs never cross-talk (0..101 are valid
# with Fast DDS' default port mapping; avoid 0, the default everyone else uses).
if 'FOLDPATH_TEST_DOMAIN_ID' not in os.environ:
    os.environ['FOLDPATH_TEST_DOMAIN_ID'] = str(random.SystemRandom().randint(1, 101))
os.environ['ROS_DOMAIN_ID'] = os.environ['FOLDPATH_TEST_DOMAIN_ID']
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('MPLBACKEND', 'Agg')

try:
    import torch
except ImportError:  # pragma: no cover - torch is a hard requirement, but keep conftest light
    torch = None
if torch is not None:
    torch.set_num_threads(2)

# Session fixture `tiny_checkpoint`: a random-weight checkpoint in the real format.
from checkpoints import tiny_checkpoint  # noqa: E402, F401, I100
import pytest  # noqa: E402, I100


@pytest.fixture(scope='session')
def saved_path():
    """Return ``load(name)``: the saved network path ``test/fixtures/NAME.npy`` ((T, 6), m)."""
    from pathlib import Path

    import numpy as np

    return lambda name: np.load(Path(__file__).parent / 'fixtures' / f'{name}.npy')


@pytest.fixture(scope='session')
def script_module():
    """Return ``load(name)``: ``scripts/NAME.py`` imported as a module."""
    import importlib.util
    from pathlib import Path

    def load(name):
        path = Path(__file__).resolve().parents[1] / 'scripts' / f'{name}.py'
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture(scope='module')
def part_points():
    """Return a procedural cuboid's surface sample (3000, 3) in metres (the ROS tests' part)."""
    from foldpath_ros.data.parts import make_part
    from foldpath_ros.data.surface import sample_surface
    import numpy as np

    part = make_part('cuboids', 3)
    return sample_surface(part.mesh.vertices, part.mesh.faces, 3000, np.random.default_rng(0))
