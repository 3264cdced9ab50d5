"""The real ament linters from the Jazzy wheels pass over the whole package."""
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CHECKED = [str(REPO / name) for name in ('foldpath_ros', 'test', 'bench', 'scripts', 'setup.py')
           if (REPO / name).exists()]


@pytest.mark.linter
def test_flake8():
    """ament_flake8 (99 columns, single quotes, google import order) reports nothing."""
    from ament_flake8.main import main_with_errors

    returncode, errors = main_with_errors(argv=CHECKED)
    assert returncode == 0, f'{len(errors)} flake8 errors:\n' + '\n'.join(errors)


@pytest.mark.linter
def test_pep257():
    """ament_pep257 (ROS docstring conventions) reports nothing."""
    from ament_pep257.main import main

    assert main(argv=CHECKED) == 0, 'ament_pep257 found docstring problems (see output)'
