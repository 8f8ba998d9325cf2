"""Multi-process runs of the ROS graph through quad_cbf_run (lockstep)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest.importorskip('pybullet')

from quad_cbf_ros.core.runlog import CSV_HEADER, RunLog  # noqa: E402, I100
from quad_cbf_ros.core.scenario import load_scenario  # noqa: E402
from quad_cbf_ros.core.simulation import run_offline  # noqa: E402
from quad_cbf_ros.core.metrics import compute_metrics  # noqa: E402, I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow


def run_cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.run([sys.executable, '-m', 'quad_cbf_ros.run', '--quiet', *args],
                          env=env, capture_output=True, text=True, timeout=timeout)
    return proc


def load(out):
    with open(os.path.join(out, 'metrics.json'), encoding='utf-8') as fh:
        return json.load(fh)


@pytest.fixture(scope='module')
def short_runs(tmp_path_factory):
    outs = []
    for i in range(2):
        out = str(tmp_path_factory.mktemp(f'lockstep{i}'))
        proc = run_cli('--scenario', 'spiral', '--duration', '8', '--out', out,
                       '--no-plots')
        assert proc.returncode == 0, proc.stdout + proc.stderr
        outs.append(out)
    return outs


def test_lockstep_spiral_runs_through_the_graph(short_runs):
    out = short_runs[0]
    with open(os.path.join(out, 'log.csv'), encoding='utf-8') as fh:
        assert fh.readline().strip().split(',') == CSV_HEADER
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    m = load(out)
    assert len(log) == 8 * 200 == m['steps']
    assert np.allclose(np.diff(log.t), 0.005)
    assert m['backend'] == 'ros'
    assert m['max_violation_m'] == 0.0
    assert m['lockstep_misses'] == 0
    assert m['incomplete_rows'] == 0
    assert m['bag_complete'] is True
    for name in ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status', 'clock'):
        topic = '/' + name
        assert m['bag_counts'][topic] == m['published_counts'][topic] == 1600
    assert all(code == 0 for code in m['node_exit_codes'].values())
    assert set(log.status) <= {'pass_through', 'active'}


def test_two_lockstep_runs_give_identical_logs(short_runs):
    a, b = (open(os.path.join(o, 'log.csv'), 'rb').read() for o in short_runs)
    assert len(a) > 100_000
    assert a == b


def test_offline_and_ros_backends_agree(tmp_path):
    out = str(tmp_path / 'ros')
    proc = run_cli('--scenario', 'spiral', '--duration', '42', '--out', out,
                   '--no-plots', '--no-record')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ros = load(out)
    sc = load_scenario('spiral').with_overrides(duration_s=42.0)
    off = compute_metrics(run_offline(sc), sc.filter_config.box, 0.005)
    assert ros['first_active_s'] is not None and off['first_active_s'] is not None
    assert abs(ros['first_active_s'] - off['first_active_s']) <= 0.5
    assert ros['max_violation_m'] <= 1e-3 and off['max_violation_m'] <= 1e-3


def test_a_bad_scenario_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / 'bad.yaml'
    text = open(os.path.join(ROOT, 'config', 'spiral.yaml'), encoding='utf-8').read()
    bad.write_text(text.replace('mass_kg: 1.5', 'mass_kg: 1.5\n    extra_key: 1'))
    proc = run_cli('--config', str(bad), '--duration', '1', '--out', str(tmp_path / 'o'))
    assert proc.returncode == 2
    assert 'extra_key' in proc.stderr and 'scenario.vehicle' in proc.stderr
    assert not (tmp_path / 'o').exists()


def test_a_full_run_records_every_published_message(tmp_path):
    """The paper's barrel roll, all 20 s: bag counts equal publish counts."""
    from quad_cbf_ros.bag import bag_info, topic_counts
    out = str(tmp_path / 'full')
    proc = run_cli('--scenario', 'barrel_roll_paper', '--out', out, '--no-plots')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = load(out)
    counts = topic_counts(os.path.join(out, 'bag'))      # metadata == content
    assert set(counts) == {'/odom', '/wrench_nominal', '/wrench_safe', '/cbf_status',
                           '/diagnostics', '/clock'}
    for topic, n in counts.items():
        assert n == m['published_counts'][topic], topic
    assert counts['/odom'] == 4000 and counts['/diagnostics'] >= 1
    info = bag_info(os.path.join(out, 'bag'))
    assert info['storage_identifier'] == 'mcap'
    assert m['bag_complete'] is True
