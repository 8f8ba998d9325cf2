"""Faults in the running graph: nodes killed in the middle of a lockstep run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest.importorskip('pybullet')

from quad_cbf_ros.bag import read_bag, topic_counts  # noqa: E402, I100
from quad_cbf_ros.core.scenarios.runlog import RunLog  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow


def start_run(out, *args):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    return subprocess.Popen([sys.executable, '-m', 'quad_cbf_ros.run',
                             '--no-plots', '--out', out, *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def find_pid(needle, timeout=60.0):
    """Return the pid of the process whose command line contains needle."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for pid in os.listdir('/proc'):
            if not pid.isdigit():
                continue
            try:
                cmd = open(f'/proc/{pid}/cmdline', 'rb').read().replace(b'\0', b' ')
            except OSError:
                continue
            if needle.encode() in cmd and b'quad_cbf_ros.run' not in cmd:
                return int(pid)
        time.sleep(0.1)
    raise AssertionError(f'no process matching {needle}')


def wait_sim_time(proc, seconds):
    """Read the progress lines on stderr until simulation time passes seconds."""
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if ' s sim,' in line:
            sim = float(line.split(']')[1].split('/')[0])
            if sim >= seconds:
                return ''.join(seen)
    raise AssertionError('the run ended early:\n' + ''.join(seen))


def bag_stamps(out, topic):
    return [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
            for t, _, m in read_bag(os.path.join(out, 'bag'), [topic])]


def test_killed_nominal_node_the_filter_answers_and_the_vehicle_stays_inside(tmp_path):
    out = str(tmp_path / 'run')
    proc = start_run(out, '--scenario', 'spiral', '--duration', '6')
    pid = find_pid(os.path.join(out, 'params', 'pd_tracker.yaml'))
    early = wait_sim_time(proc, 1.5)
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    stderr = early + stderr
    assert proc.returncode == 3, stdout + stderr
    assert 'pd_tracker died' in stderr
    m = json.load(open(os.path.join(out, 'metrics.json')))
    assert m['node_failures'] == {'pd_tracker': -9}
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    assert len(log) == 6 * 200                    # every tick was answered
    silent = np.isnan(log.u_nom[:, 0])
    assert 0 < silent.sum() < len(log)
    assert set(log.status[silent]) == {'no_command'}
    assert m['max_violation_m'] == 0.0
    # the bag is complete and readable: contiguous nominal commands up to the
    # kill, every tick's odometry and safe command
    counts = topic_counts(os.path.join(out, 'bag'))
    assert counts['/odom'] == counts['/wrench_safe'] == 1200
    nom = bag_stamps(out, '/wrench_nominal')
    assert nom == [k * 5_000_000 for k in range(len(nom))]
    assert len(nom) == int((~silent).sum())


def test_killed_filter_is_restarted_and_the_missed_steps_are_counted(tmp_path):
    out = str(tmp_path / 'run')
    proc = start_run(out, '--scenario', 'spiral', '--duration', '6')
    pid = find_pid(os.path.join(out, 'params', 'cbf_filter.yaml'))
    early = wait_sim_time(proc, 1.5)
    os.kill(pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=300)
    stderr = early + stderr
    assert proc.returncode == 3, stdout + stderr
    assert 'cbf_filter died' in stderr and 'restarted' in stderr
    m = json.load(open(os.path.join(out, 'metrics.json')))
    assert m['filter_restarts'] == 1
    assert m['lockstep_misses'] >= 1
    # ticks the sim stepped on the held command; a late answer of the new
    # filter to one of them may still be in the bag and the log
    assert 0 <= m['incomplete_rows'] <= m['lockstep_misses']
    assert m['max_violation_m'] == 0.0
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    assert log.t[-1] == pytest.approx(6.0 - 0.005)    # it ran to the end
    counts = topic_counts(os.path.join(out, 'bag'))
    assert counts['/odom'] == 1200


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_interrupted_run_closes_a_readable_bag(tmp_path, sig):
    out = str(tmp_path / 'run')
    proc = start_run(out, '--scenario', 'spiral', '--duration', '20')
    wait_sim_time(proc, 1.0)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stdout + stderr
    assert f'interrupted by signal {int(sig)}' in stderr
    counts = topic_counts(os.path.join(out, 'bag'))   # checks metadata == content
    assert 100 < counts['/odom'] < 4000
    assert counts['/wrench_safe'] >= counts['/odom'] - 2
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    assert len(log) >= counts['/odom'] - 2
    m = json.load(open(os.path.join(out, 'metrics.json')))
    assert 'interrupted' in m['failure']
    # no node survives its orchestrator
    assert all(code is not None for code in m['node_exit_codes'].values())
