"""
cbf_filter in a namespace, as a new user starts it (issue 17 item 10).

The shipped parameter file is keyed ``/**`` and applies to
``/quad1/cbf_filter``; a file keyed ``cbf_filter:`` applies to
``/cbf_filter`` only, and a node whose parameters give no fence refuses
to start with one line instead of filtering with a built-in box.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml

pytest.importorskip('rclpy')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = os.path.join(ROOT, 'config', 'cbf_filter.yaml')
MAIN = ('import sys; from quad_cbf_ros.nodes.cbf_filter_node import main; '
        "sys.argv[0] = 'cbf_filter'; main()")


def start_filter(ros_args, log):
    """Start cbf_filter as its own process, DDS on this machine."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    return subprocess.Popen([sys.executable, '-c', MAIN, '--ros-args', *ros_args], env=env,
                            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)


def refusal(tmp_path, ros_args):
    """Run a filter that must refuse; return (exit code, its output)."""
    log_path = tmp_path / 'refused.log'
    with open(log_path, 'wb') as log:
        proc = start_filter(ros_args, log)
    try:
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    return code, log_path.read_text()


def test_a_file_keyed_for_another_node_name_gives_no_fence_and_no_start(tmp_path):
    mine = tmp_path / 'my.yaml'
    mine.write_text('cbf_filter:\n  ros__parameters:\n'
                    '    safe_box.min: [-2.0, -2.0, 1.0]\n    safe_box.max: [2.0, 2.0, 5.0]\n')
    code, out = refusal(tmp_path, ['-r', '__ns:=/quad1', '--params-file', str(mine)])
    assert code == 2, out
    assert 'Traceback' not in out, out
    fatal = [ln for ln in out.splitlines() if 'FATAL' in ln]
    assert len(fatal) == 1, out
    line = fatal[0]
    assert 'refusing to start: no fence configured' in line
    for name in ('safe_box.min', 'safe_box.max', 'geofence.polygon_xy_m'):
        assert name in line
    # and why the file gave nothing: its key does not match the node
    assert str(mine) in line and '/quad1/cbf_filter' in line and "'/**:'" in line
    # nothing at all: the same refusal, without a word on files
    code, out = refusal(tmp_path, [])
    fatal = [ln for ln in out.splitlines() if 'FATAL' in ln]
    assert code == 2 and len(fatal) == 1 and 'no fence configured' in fatal[0], out
    assert '.yaml' not in fatal[0] and 'Traceback' not in out


@pytest.mark.slow
def test_the_shipped_file_applies_in_a_namespace(tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from quad_cbf_ros.nodes import markers
    from quad_cbf_ros.nodes.markers import MarkerArray
    shipped = yaml.safe_load(open(SHIPPED, encoding='utf-8'))
    assert list(shipped) == ['/**']
    params = shipped['/**']['ros__parameters']
    # a copy of the shipped file with a polygon and a sphere of its own
    edited = dict(params, **{'geofence.polygon_xy_m': [0.0, 0.0, 3.0, 0.0, 0.0, 3.0],
                             'obstacles.spheres_m': [0.5, 0.5, 3.0, 0.25]})
    copy = tmp_path / 'edited.yaml'
    copy.write_text(yaml.safe_dump({'/**': {'ros__parameters': edited}},
                                   default_flow_style=None))
    pid = os.getpid()
    spaces = {'shipped': f'/quad1_{pid}', 'edited': f'/quad2_{pid}'}
    logs = {k: tmp_path / f'{k}.log' for k in spaces}
    procs = {}
    for key, path in (('shipped', SHIPPED), ('edited', str(copy))):
        with open(logs[key], 'wb') as log:
            procs[key] = start_filter(['-r', f'__ns:={spaces[key]}', '--params-file', path,
                                       '-p', 'status_marker_period_s:=0.0'], log)
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    node = rclpy.create_node('namespace_probe', context=context,
                             start_parameter_services=False)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    got = {k: [] for k in spaces}
    for key, ns in spaces.items():
        node.create_subscription(MarkerArray, f'{ns}/{markers.BOX_MARKER_TOPIC}',
                                 got[key].append, markers.BOX_MARKER_QOS)
    try:
        end = time.monotonic() + 300.0          # a first start compiles the kernels
        while not all(got.values()):
            for key, proc in procs.items():
                assert proc.poll() is None, logs[key].read_text()
            assert time.monotonic() < end, {k: logs[k].read_text() for k in logs}
            ex.spin_once(timeout_sec=0.05)
        # the shipped file's box is in force
        adds = {(m.ns, m.id): m for m in got['shipped'][-1].markers if m.action == m.ADD}
        pts = np.array([[q.x, q.y, q.z] for q in adds[('safe_box', 0)].points])
        assert pts.min(axis=0).tolist() == params['safe_box.min']
        assert pts.max(axis=0).tolist() == params['safe_box.max']
        # and so are values that are not the defaults
        adds = {(m.ns, m.id): m for m in got['edited'][-1].markers if m.action == m.ADD}
        assert ('safe_box', 0) not in adds
        pts = np.array([[q.x, q.y, q.z] for q in adds[('geofence', 0)].points])
        assert {tuple(p) for p in pts} == {(x, y, z) for x, y in ((0, 0), (3, 0), (0, 3))
                                           for z in (params['geofence.z_min_m'],
                                                     params['geofence.z_max_m'])}
        s = adds[('sphere', 0)]
        assert (s.pose.position.x, s.pose.position.z, s.scale.x) == (0.5, 3.0, 0.5)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for key, proc in procs.items():
            try:
                assert proc.wait(timeout=20) == 0, logs[key].read_text()
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
        node.destroy_node()
        rclpy.try_shutdown(context=context)
