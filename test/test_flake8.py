"""
The ament flake8 linter over the package (ROS 2 style, 99 columns).

It runs in a fresh interpreter: flake8 forks worker processes, and a fork
of this pytest process after a test has started rclpy (whose DDS threads
hold locks) can hang in the child.
"""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = [os.path.join(ROOT, p) for p in ('quad_cbf_ros', 'test', 'bench', 'scripts',
                                         'setup.py')]
CODE = ('import sys; from ament_flake8.main import main_with_errors; '
        'rc, errors = main_with_errors(argv=sys.argv[1:]); '
        'print(len(errors)); sys.exit(rc)')


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    proc = subprocess.run([sys.executable, '-c', CODE, *[p for p in PATHS if os.path.exists(p)]],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, \
        f'code style errors / warnings:\n{proc.stdout}\n{proc.stderr}'
