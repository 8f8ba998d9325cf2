"""The ament flake8 linter over the package (ROS 2 style, 99 columns)."""

import os

from ament_flake8.main import main_with_errors
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = [os.path.join(ROOT, p) for p in ('quad_cbf_ros', 'test', 'bench', 'scripts',
                                         'setup.py')]


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    rc, errors = main_with_errors(argv=[p for p in PATHS if os.path.exists(p)])
    assert rc == 0, \
        f'Found {len(errors)} code style errors / warnings:\n' + \
        '\n'.join(errors)
