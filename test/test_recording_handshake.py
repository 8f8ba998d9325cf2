"""
Every message cbf_filter counts as published reaches a recorder.

The filter's /diagnostics timer runs from its start, on the wall clock. A
volatile writer's messages reach only the subscribers it has matched when it
publishes, and a recorder that subscribed before the filter started is not
matched at once (DDS discovers both ways, each at its own pace; seconds when
a participant is slow to answer). The orchestrator starts the filter with a
handshake (``FILTER_HANDSHAKE``): the filter publishes nothing until its own
writers have matched the recorder. Here the recorder's /diagnostics
subscription comes deliberately late, and diagnostics go out at 50 Hz, so
that any message published before the match, or lost on the way out when the
filter is stopped, shows.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip('rclpy')

from quad_cbf_ros.orchestrator import FILTER_HANDSHAKE  # noqa: E402, I100

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow


def start_filter(ns, stats, log, extra):
    env = dict(os.environ, QUAD_CBF_STATS_FILE=stats,
               PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    code = ('import sys; from quad_cbf_ros.nodes.cbf_filter_node import main; '
            "sys.argv[0] = 'cbf_filter'; main()")
    return subprocess.Popen(
        [sys.executable, '-c', code, '--ros-args', '-r', f'__ns:=/{ns}',
         '-p', 'diagnostics_period_s:=0.02', '-p', 'status_marker_period_s:=0.0',
         # the node starts only on a fence somebody gave it
         '-p', 'safe_box.min:=[-1.0,-1.0,2.0]', '-p', 'safe_box.max:=[1.0,1.0,6.0]',
         *extra], env=env, stdout=log, stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL, start_new_session=True)


def test_a_late_recorder_gets_every_diagnostics_message_the_filter_counts(tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    ns = f'handshake_{os.getpid()}'
    name = f'/{ns}/cbf_filter: safety filter'
    qos = QoSProfile(depth=10000, reliability=ReliabilityPolicy.RELIABLE)
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    node = rclpy.create_node('late_recorder', namespace=f'/{ns}', context=context,
                             start_parameter_services=False)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received = []

    def on_diagnostics(data):
        msg = deserialize_message(data, DiagnosticArray)
        if msg.status and msg.status[0].name == name:    # ours, not another run's
            received.append(msg)

    def spin(seconds, until=lambda: False):
        end = time.monotonic() + seconds
        while time.monotonic() < end and not until():
            executor.spin_once(timeout_sec=0.01)

    # the recorder's per-command subscriptions are there from the start
    node.create_subscription(WrenchStamped, 'wrench_safe', lambda d: None, qos, raw=True)
    node.create_subscription(DiagnosticArray, 'cbf_status', lambda d: None, qos, raw=True)
    stats = str(tmp_path / 'cbf_filter.json')
    with open(tmp_path / 'cbf_filter.log', 'wb') as log:
        proc = start_filter(ns, stats, log, FILTER_HANDSHAKE['start'])
    try:
        def filter_up():
            return any(i.node_namespace == f'/{ns}'
                       for i in node.get_publishers_info_by_topic('/diagnostics'))
        spin(300.0, filter_up)           # a first start compiles the kernels
        assert filter_up(), (tmp_path / 'cbf_filter.log').read_text()
        # without the handshake the filter now publishes to nobody
        spin(0.5)
        node.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, qos,
                                 raw=True)
        spin(10.0, lambda: len(received) >= 10)
        assert len(received) >= 10, (tmp_path / 'cbf_filter.log').read_text()
        # stopped while its diagnostics are in flight: go on taking them
        os.kill(proc.pid, signal.SIGINT)
        spin(10.0, lambda: proc.poll() is not None)
        assert proc.poll() == 0, (tmp_path / 'cbf_filter.log').read_text()
        spin(0.5)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    with open(stats, encoding='utf-8') as fh:
        published = json.load(fh)['published']
    assert published['/diagnostics'] == len(received)
    assert 'going on' not in (tmp_path / 'cbf_filter.log').read_text()   # matched in time
