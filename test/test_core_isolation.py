"""The core must not depend on ROS or on the simulator."""

import ast
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CORE = os.path.join(ROOT, 'quad_cbf_ros', 'core')
FORBIDDEN = ('rclpy', 'pybullet', 'rosbags', 'nav_msgs', 'geometry_msgs',
             'std_msgs', 'diagnostic_msgs', 'rosgraph_msgs', 'matplotlib')


def _imports(path):
    tree = ast.parse(open(path, encoding='utf-8').read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split('.')[0]
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            yield node.module.split('.')[0]


def test_core_source_has_no_forbidden_import():
    files = [os.path.relpath(os.path.join(d, f), CORE)
             for d, _, names in os.walk(CORE) for f in names
             if f.endswith('.py')]
    assert len(files) >= 20
    for name in files:
        bad = set(_imports(os.path.join(CORE, name))) & set(FORBIDDEN)
        assert not bad, f'{name} imports {sorted(bad)}'


def test_importing_and_running_the_core_loads_no_ros():
    code = (
        'import sys\n'
        'import quad_cbf_ros.core as c\n'
        'from quad_cbf_ros.core import filter, model, scenarios\n'
        'from quad_cbf_ros.core.filter import barriers, qp\n'
        'from quad_cbf_ros.core.model import dynamics, rotation, vehicle\n'
        'from quad_cbf_ros.core.scenarios import (controllers, metrics, '
        'runlog, scenario, simulation)\n'
        's = scenario.load_scenario("spiral").with_overrides(duration_s=0.1)\n'
        'simulation.run_offline(s)\n'
        f'bad = [m for m in {FORBIDDEN!r} if m in sys.modules]\n'
        'print(bad)\n'
        'sys.exit(1 if bad else 0)\n')
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.run([sys.executable, '-c', code], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
