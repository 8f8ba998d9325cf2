"""Bags in simulation time: each message is logged at the /clock in force."""

import os

import pytest

rclpy = pytest.importorskip('rclpy')
pytest.importorskip('rosbags')

from quad_cbf_ros import bag  # noqa: E402, I100
from quad_cbf_ros.orchestrator import _Recorder, TOPIC_TYPES  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
import yaml  # noqa: E402, I100

MS = 1_000_000
TOPICS = ('odom', 'wrench_nominal', 'wrench_safe', 'safe_box_markers', '/clock')


@pytest.fixture
def recorder(tmp_path):
    """Yield (recorder, bag path, callbacks by topic) on a private namespace."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    ns = f'/simtime_{os.getpid()}'
    node = rclpy.create_node('simtime_recorder', context=ctx, namespace=ns,
                             start_parameter_services=False)
    resolved = {t: t if t.startswith('/') else f'{ns}/{t}' for t in TOPICS}
    path = tmp_path / 'bag'
    rec_bag = bag.BagRecorder(path, {resolved[t]: TOPIC_TYPES[t] for t in TOPICS})
    rec = _Recorder(node, rec_bag, set(resolved.values()))
    for t in TOPICS:
        rec.subscribe(t, resolved[t])
    callbacks = {t: sub.callback for t, sub in zip(TOPICS, rec._subs)}
    try:
        yield rec, path, callbacks, resolved
    finally:
        rec_bag.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def clock(sim_ns):
    from rosgraph_msgs.msg import Clock
    m = Clock()
    m.clock.sec, m.clock.nanosec = divmod(sim_ns, 1_000_000_000)
    return serialize_message(m)


def stamped(cls, stamp_ns, frame='world'):
    m = cls()
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    m.header.frame_id = frame
    return serialize_message(m)


def info(source_ns, received_ns=None):
    return {'source_timestamp': source_ns,
            'received_timestamp': received_ns if received_ns is not None else source_ns + 7}


def test_log_time_is_the_clock_in_force_whatever_the_delivery_order(recorder):
    """Messages handed over late or early still land in the tick they were sent in."""
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from visualization_msgs.msg import MarkerArray
    rec, path, cb, resolved = recorder
    # source timestamps (ns, wall) of the writes, in the order they happened:
    # markers 100, clock 0 @ 1000, odom 0 @ 1010, nominal 0 @ 1020,
    # safe 0 @ 1030, clock 5 ms @ 2000, odom 5 ms @ 2010, safe 5 ms @ 2030,
    # clock 10 ms @ 3000, odom 10 ms @ 3010 (the run ends here)
    markers = serialize_message(MarkerArray())
    deliveries = [      # the order the recorder is handed them: scrambled
        ('odom', stamped(Odometry, 0), info(1010)),                    # before its clock
        ('safe_box_markers', markers, info(100)),                      # before any clock
        ('/clock', clock(0), info(1000)),
        ('wrench_nominal', stamped(WrenchStamped, 0, 'base_link'), info(1020)),
        ('odom', stamped(Odometry, 5 * MS), info(2010)),
        ('/clock', clock(5 * MS), info(2000)),
        ('wrench_safe', stamped(WrenchStamped, 0, 'base_link'), info(1030)),  # late
        ('wrench_safe', stamped(WrenchStamped, 5 * MS, 'base_link'), info(0, 2030)),
        ('/clock', clock(10 * MS), info(3000)),
        ('odom', stamped(Odometry, 10 * MS), info(3010)),              # after the last clock
    ]
    for topic, data, message_info in deliveries:
        cb[topic](data, message_info)
    rec.flush()
    rec.bag.close()

    got = [(t, ts, m) for t, ts, m in bag.read_bag(path)]
    assert [ts for _, ts, _ in got] == sorted(ts for _, ts, _ in got)
    by_topic = {}
    for topic, ts, m in got:
        by_topic.setdefault(topic, []).append((ts, m))
    for t in ('odom', 'wrench_nominal', 'wrench_safe'):
        for ts, m in by_topic[resolved[t]]:
            assert ts == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, t
    assert len(by_topic[resolved['odom']]) == 3
    assert len(by_topic[resolved['wrench_safe']]) == 2
    assert [ts for ts, _ in by_topic['/clock']] == [0, 5 * MS, 10 * MS]
    assert [ts for ts, _ in by_topic[resolved['safe_box_markers']]] == [0]
    info_ = bag.bag_info(path)
    assert (info_['start_ns'], info_['duration_ns']) == (0, 10 * MS)
    assert info_['ros_distro'] == 'jazzy'
    assert rec.sim_time_ns == 10 * MS


def test_messages_before_any_clock_are_logged_at_zero(recorder):
    from nav_msgs.msg import Odometry
    rec, path, cb, resolved = recorder
    cb['odom'](stamped(Odometry, 123 * MS), info(50))
    rec.flush()
    rec.bag.close()
    ((topic, ts, _),) = list(bag.read_bag(path))
    assert (topic, ts) == (resolved['odom'], 0)


def test_metadata_says_jazzy_in_the_yaml_and_in_the_mcap(tmp_path):
    path = tmp_path / 'distro'
    with bag.BagRecorder(path, {'/clock': 'rosgraph_msgs/msg/Clock'}) as rec:
        rec.write('/clock', 5 * MS, clock(5 * MS))
    meta = yaml.safe_load((path / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['ros_distro'] == 'jazzy'
    text = (path / 'metadata.yaml').read_text()
    assert 'rosbags' not in text
    assert b'ros_distro: jazzy' in (path / 'distro.mcap').read_bytes()
    assert b'ros_distro: rosbags' not in (path / 'distro.mcap').read_bytes()
    assert bag.topic_counts(path) == {'/clock': 1}
