"""rosbag2 (MCAP) recording: round trip, Jazzy metadata, signals, refusal."""

import json
import os
import random
import signal
import struct
import subprocess
import sys
import threading
import time

# Before anything imports rclpy (conftest.py sets these too).
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '61')

import numpy as np  # noqa: E402, I201
import pytest  # noqa: E402, I201
from quad_cbf_ros import bag  # noqa: E402, I201
import yaml  # noqa: E402, I201

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NS = '/quad'
TOPICS = bag.resolve_topics(bag.DEFAULT_TOPICS, NS)
ORDER = ['/quad/odom', '/quad/wrench_nominal', '/quad/wrench_safe', '/diagnostics',
         '/clock']
T0 = 1_700_000_000_123_456_789


# --------------------------------------------------------------- messages

def make_message(topic, i):
    """Return a message with values distinctive of its topic and index."""
    if topic.endswith('/odom'):
        from nav_msgs.msg import Odometry
        m = Odometry()
        m.header.stamp.sec = 100 + i
        m.header.stamp.nanosec = 1000 * i + 7
        m.header.frame_id = 'world'
        m.child_frame_id = f'base_link_{i}'
        p = m.pose.pose
        p.position.x, p.position.y, p.position.z = 0.5 * i, -1.25 * i, 3.0 + 1e-9 * i
        q = np.array([0.1 * i, -0.2, 0.3, 1.0])
        q /= np.linalg.norm(q)
        (p.orientation.x, p.orientation.y, p.orientation.z,
         p.orientation.w) = (float(v) for v in q)
        m.pose.covariance = np.arange(36, dtype=float) * 0.01 + i
        m.twist.twist.linear.x = 1.0 / (i + 3)
        m.twist.twist.angular.z = -np.pi * i
        m.twist.covariance = -np.arange(36, dtype=float) - i
        return m
    if topic.endswith('/wrench_nominal') or topic.endswith('/wrench_safe'):
        from geometry_msgs.msg import WrenchStamped
        sign = 1.0 if topic.endswith('nominal') else -1.0
        m = WrenchStamped()
        m.header.stamp.sec = 200 + i
        m.header.frame_id = 'base_link' if sign > 0 else 'base_link_safe'
        m.wrench.force.z = 9.81 * 2.5 + sign * i
        m.wrench.force.x = sign * 1e-3 * i
        m.wrench.torque.x = sign * 0.125 * i
        m.wrench.torque.y = -0.0625 * i
        m.wrench.torque.z = sign * 1e-6 * (i + 1)
        return m
    if topic == '/diagnostics':
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        m = DiagnosticArray()
        m.header.stamp.sec = 300 + i
        levels = [DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR]
        m.status = [
            DiagnosticStatus(level=levels[i % 3], name='cbf_filter',
                             message=f'step {i}', hardware_id='if750a',
                             values=[KeyValue(key='slack', value=repr(0.1 * i)),
                                     KeyValue(key='status', value='ok')]),
            DiagnosticStatus(level=DiagnosticStatus.STALE, name='sim',
                             message='', hardware_id='', values=[]),
        ]
        return m
    if topic == '/clock':
        from rosgraph_msgs.msg import Clock
        m = Clock()
        m.clock.sec = i // 10
        m.clock.nanosec = (i % 10) * 100_000_000
        return m
    raise AssertionError(topic)


def assert_same(ros_msg, bag_msg, where='msg'):
    """Assert an rclpy message and a rosbags one hold the same values."""
    for name in ros_msg.get_fields_and_field_types():
        a, b = getattr(ros_msg, name), getattr(bag_msg, name)
        here = f'{where}.{name}'
        if hasattr(a, 'get_fields_and_field_types'):
            assert_same(a, b, here)
        elif isinstance(a, (list, tuple)) and a and hasattr(a[0], 'get_fields_and_field_types'):
            assert len(a) == len(b), here
            for k, (x, y) in enumerate(zip(a, b)):
                assert_same(x, y, f'{here}[{k}]')
        elif isinstance(a, bytes):
            assert a == bytes([b]) if isinstance(b, int) else a == bytes(b), here
        elif isinstance(a, str):
            assert a == b, here
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=here)


def write_all(path, n, topics=TOPICS, **kw):
    """Write n messages of each topic interleaved; return what was written."""
    from rclpy.serialization import serialize_message
    written = []
    with bag.BagRecorder(path, topics, **kw) as rec:
        for i in range(n):
            for k, topic in enumerate(ORDER):
                msg = make_message(topic, i)
                stamp = T0 + (i * len(ORDER) + k) * 1_000_000
                data = serialize_message(msg)
                assert rec.write(topic, stamp, data)
                written.append((topic, stamp, msg, data))
    assert rec.counts == {t: n for t in topics}
    return written


# ------------------------------------------------------------ round trip

def test_module_import_loads_neither_rclpy_nor_rosbags():
    """Importing the module stays free of rclpy and rosbags."""
    code = ('import sys\nimport quad_cbf_ros.bag\n'
            'print([m for m in ("rclpy", "rosbags") if m in sys.modules])')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=ROOT), timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == '[]'


def test_resolve_topics():
    """Relative names take the namespace, absolute ones are kept."""
    assert TOPICS == {'/quad/odom': 'nav_msgs/msg/Odometry',
                      '/quad/wrench_nominal': 'geometry_msgs/msg/WrenchStamped',
                      '/quad/wrench_safe': 'geometry_msgs/msg/WrenchStamped',
                      '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
                      '/clock': 'rosgraph_msgs/msg/Clock'}
    assert bag.resolve_topics({'odom': 'x'}, '') == {'/odom': 'x'}
    assert bag.resolve_topics({'odom': 'x'}, 'a/b/') == {'/a/b/odom': 'x'}
    with pytest.raises(ValueError):
        bag.resolve_topics({'~/odom': 'x'})
    with pytest.raises(ValueError):
        bag.resolve_topics({'odom': 'x'}, '/1bad')


def test_round_trip_all_types(tmp_path):
    """All five types come back with their values, order, stamps and bytes."""
    from rclpy.serialization import deserialize_message
    path = tmp_path / 'run'
    n = 40
    written = write_all(path, n)

    assert bag.topic_counts(path) == {t: n for t in TOPICS}
    got = list(bag.read_bag(path))
    assert [(t, s) for t, s, _ in got] == [(t, s) for t, s, _, _ in written]
    for (topic, stamp, msg, _), (_, _, back) in zip(written, got):
        assert back.__msgtype__ == TOPICS[topic]
        assert_same(msg, back, topic)

    raw = list(bag.read_bag_raw(path))
    assert len(raw) == len(written)
    for (topic, stamp, msg, data), (rtopic, rstamp, rdata) in zip(written, raw):
        assert (rtopic, rstamp) == (topic, stamp)
        assert rdata == data                      # byte-identical CDR
        assert deserialize_message(rdata, type(msg)) == msg

    only = list(bag.read_bag(path, ['/clock']))
    assert [s for _, s, _ in only] == [s for t, s, _, _ in written if t == '/clock']
    with pytest.raises(KeyError):
        list(bag.read_bag_raw(path, '/odom'))   # not namespaced: not in the bag

    info = bag.bag_info(path)
    assert info['storage_identifier'] == 'mcap'
    assert info['message_count'] == n * len(ORDER)
    assert info['start_ns'] == written[0][1]
    assert info['end_ns'] == written[-1][1]
    assert info['duration_ns'] == written[-1][1] - written[0][1]
    assert info['duration_s'] == pytest.approx((n * len(ORDER) - 1) * 1e-3)
    assert info['size_bytes'] > sum(len(w[3]) for w in written)
    assert info['files'] == ['run.mcap'] and (path / 'run.mcap').is_file()
    for topic, typ in TOPICS.items():
        assert info['topics'][topic]['type'] == typ
        assert info['topics'][topic]['count'] == n
        assert info['topics'][topic]['serialization_format'] == 'cdr'


def test_write_after_close_and_unknown_topic(tmp_path):
    """Unknown topics raise; writes after close are refused, not lost."""
    from rclpy.serialization import serialize_message
    rec = bag.BagRecorder(tmp_path / 'b', TOPICS)
    data = serialize_message(make_message('/clock', 1))
    with pytest.raises(KeyError):
        rec.write('/odom', 1, data)
    with pytest.raises(ValueError):
        rec.write('/clock', -1, data)
    assert rec.write('/clock', 5, data)
    rec.close()
    rec.close()                                  # idempotent
    assert rec.closed
    assert not rec.write('/clock', 6, data)
    assert rec.counts['/clock'] == 1
    assert bag.topic_counts(tmp_path / 'b')['/clock'] == 1


def test_concurrent_writers(tmp_path):
    """Writes from several threads are all recorded."""
    from rclpy.serialization import serialize_message
    path = tmp_path / 'threads'
    per = 400
    accepted = dict.fromkeys(ORDER, 0)
    with bag.BagRecorder(path, TOPICS) as rec:
        def worker(topic):
            data = serialize_message(make_message(topic, 3))
            for i in range(per):
                if rec.write(topic, T0 + i, data):
                    accepted[topic] += 1
        threads = [threading.Thread(target=worker, args=(t,)) for t in ORDER]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert accepted == {t: per for t in ORDER}
    assert bag.topic_counts(path) == accepted == rec.counts


def test_live_raw_subscription_is_recorded_verbatim(tmp_path):
    """Messages taken by raw rclpy subscriptions go into the bag unchanged."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message

    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    ns = f'/rawtest_{os.getpid()}'
    odom, clock = f'{ns}/odom', f'{ns}/clock'
    topics = bag.resolve_topics({'odom': 'nav_msgs/msg/Odometry',
                                 'clock': 'rosgraph_msgs/msg/Clock'}, ns)
    types = {odom: Odometry, clock: Clock}
    qos = {odom: QoSProfile(depth=100),
           clock: QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)}
    path = tmp_path / 'live'
    n = 30
    sent = {t: [make_message('/odom' if t == odom else '/clock', i) for i in range(n)]
            for t in topics}
    received = {t: [] for t in topics}
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('bag_live_test', context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        pubs = {t: node.create_publisher(types[t], t, qos[t]) for t in topics}
        offered = {t: bag.offered_qos_from_graph(node, t) for t in topics}
        assert offered[clock][0].reliability.name == 'BEST_EFFORT'
        assert offered[odom][0].reliability.name == 'RELIABLE'
        rec = bag.BagRecorder(path, topics, offered_qos=offered)

        def callback_for(topic):
            def callback(data, info):
                assert isinstance(data, bytes)
                stamp = info['received_timestamp']
                if rec.write(topic, stamp, data):
                    received[topic].append((stamp, data))
            return callback
        for t in topics:
            node.create_subscription(types[t], t, callback_for(t), qos[t], raw=True)
        deadline = time.monotonic() + 10.0
        while (min(p.get_subscription_count() for p in pubs.values()) < 1
               and time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.02)
        for i in range(n):
            for t in topics:
                pubs[t].publish(sent[t][i])
            executor.spin_once(timeout_sec=0.005)
        deadline = time.monotonic() + 10.0
        while len(received[odom]) < n and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        for _ in range(20):
            executor.spin_once(timeout_sec=0.01)
        rec.close()
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)

    # CDR padding bytes are not zeroed by the serializer, so the wire bytes are
    # compared with what was received (below), the values with what was sent.
    got = {t: [deserialize_message(d, types[t]) for _, d in received[t]] for t in topics}
    assert got[odom] == sent[odom]                          # reliable: all, in order
    index = [sent[clock].index(m) for m in got[clock]]      # best effort: a subsequence
    assert index == sorted(set(index)) and len(index) >= n // 2
    assert bag.topic_counts(path) == {t: len(received[t]) for t in topics}
    recorded = {t: [] for t in topics}
    for topic, stamp, data in bag.read_bag_raw(path):
        recorded[topic].append((stamp, data))
    assert recorded == received                  # same stamps, same bytes
    clock_meta = bag.bag_info(path)['topics'][clock]['offered_qos_profiles']
    assert [q['reliability'] for q in clock_meta] == ['best_effort']


# --------------------------------------------------------------- format

def _mcap_records(blob):
    """Parse MCAP bytes into a list of (opcode, body), chunks expanded."""
    magic = b'\x89MCAP0\r\n'
    assert blob[:8] == magic and blob[-8:] == magic
    out = []

    def walk(buf, top):
        pos = 0
        while pos < len(buf):
            if top and buf[pos:pos + 8] == magic:
                break
            op = buf[pos]
            (size,) = struct.unpack_from('<Q', buf, pos + 1)
            body = buf[pos + 9:pos + 9 + size]
            pos += 9 + size
            if op == 0x06:                                # chunk
                (comp_len,) = struct.unpack_from('<I', body, 28)
                compression = body[32:32 + comp_len].decode()
                assert compression == ''
                (rec_len,) = struct.unpack_from('<Q', body, 32 + comp_len)
                walk(body[40 + comp_len:40 + comp_len + rec_len], False)
            else:
                out.append((op, body))
    walk(blob[8:], True)
    return out


class _Cursor:

    def __init__(self, body):
        self.body, self.pos = body, 0

    def take(self, fmt):
        vals = struct.unpack_from('<' + fmt, self.body, self.pos)
        self.pos += struct.calcsize('<' + fmt)
        return vals[0] if len(vals) == 1 else vals

    def string(self):
        n = self.take('I')
        s = self.body[self.pos:self.pos + n].decode()
        self.pos += n
        return s

    def string_map(self):
        end = self.take('I') + self.pos
        out = {}
        while self.pos < end:
            key = self.string()
            out[key] = self.string()
        return out


def parse_mcap(path):
    """Return schemas, channels, messages and metadata of an MCAP file."""
    records = _mcap_records(path.read_bytes())
    schemas, channels, messages, metadata, stats = {}, {}, [], {}, None
    for op, body in records:
        c = _Cursor(body)
        if op == 0x01:
            header = (c.string(), c.string())
        elif op == 0x03:
            sid = c.take('H')
            name, encoding = c.string(), c.string()
            schemas[sid] = (name, encoding, c.string())
        elif op == 0x04:
            cid, sid = c.take('HH')
            channels[cid] = (sid, c.string(), c.string(), c.string_map())
        elif op == 0x05:
            cid, _, log_time, pub_time = c.take('HIQQ')
            messages.append((cid, log_time, pub_time, body[c.pos:]))
        elif op == 0x0C:
            name = c.string()
            metadata[name] = c.string_map()
        elif op == 0x0B:
            stats = c.take('QHIIIIQQ')
            entries = c.take('I') // 10
            stats = stats + (dict(c.take('HQ') for _ in range(entries)),)
    return header, schemas, channels, messages, metadata, stats


def _installed_type_hash(msgtype):
    """Return the RIHS01 hash of a type from the wheels' share/*.json, if any."""
    pkg, _, name = msgtype.split('/')
    prefixes = [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    for prefix in prefixes:
        fname = os.path.join(prefix, 'share', pkg, 'msg', name + '.json')
        if prefix and os.path.isfile(fname):
            with open(fname, encoding='utf-8') as fh:
                hashes = json.load(fh)['type_hashes']
            return next(h['hash_string'] for h in hashes if h['type_name'] == msgtype)
    return None


def _rclpy_type_hashes():
    """Return type name -> RIHS01 hash that rclpy/rmw announce for it."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('bag_hash_probe', context=ctx)
        out = {}
        for cls in (Odometry, WrenchStamped, DiagnosticArray, Clock):
            topic = f'/hashprobe_{os.getpid()}/{cls.__name__.lower()}'
            node.create_publisher(cls, topic, 1)
            (info,) = node.get_publishers_info_by_topic(topic)
            out[info.topic_type] = str(info.topic_type_hash)
        node.destroy_node()
        return out
    finally:
        rclpy.shutdown(context=ctx)


def test_metadata_and_mcap_are_what_jazzy_writes(tmp_path):
    """Check metadata.yaml (v9, QoS, RIHS01) and the MCAP records."""
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    path = tmp_path / 'fmt'
    n = 12
    clock_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
    written = write_all(path, n, offered_qos={'/clock': clock_qos})

    meta = yaml.safe_load((path / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == bag.JAZZY_METADATA_VERSION == 9
    assert info['storage_identifier'] == 'mcap'
    assert info['message_count'] == n * len(ORDER)
    assert info['relative_file_paths'] == ['fmt.mcap']
    assert info['files'][0]['path'] == 'fmt.mcap'
    assert info['files'][0]['message_count'] == n * len(ORDER)
    for key in ('compression_format', 'compression_mode', 'custom_data', 'ros_distro'):
        assert key in info
    assert info['ros_distro'] == bag.ROS_DISTRO == 'jazzy'          # as rosbag2 writes
    rclpy_hashes = _rclpy_type_hashes()
    by_name = {e['topic_metadata']['name']: e for e in info['topics_with_message_count']}
    assert set(by_name) == set(TOPICS)
    for topic, typ in TOPICS.items():
        entry = by_name[topic]
        tmeta = entry['topic_metadata']
        assert entry['message_count'] == n
        assert tmeta['type'] == typ
        assert tmeta['serialization_format'] == 'cdr'
        qos = tmeta['offered_qos_profiles']
        assert isinstance(qos, list) and len(qos) == 1   # v9: a YAML list, not a string
        assert set(qos[0]) == {'history', 'depth', 'reliability', 'durability', 'deadline',
                               'lifespan', 'liveliness', 'liveliness_lease_duration',
                               'avoid_ros_namespace_conventions'}
        if topic == '/clock':   # an rclpy profile: deadline etc. 0 = rmw default
            assert (qos[0]['reliability'], qos[0]['durability'], qos[0]['depth']) == (
                'best_effort', 'transient_local', 1)
            assert qos[0]['deadline'] == {'sec': 0, 'nsec': 0}
        else:                   # make_qos(): infinite as RMW_DURATION_INFINITE
            assert qos[0]['deadline'] == {'sec': 9223372036, 'nsec': 854775807}
            assert qos[0]['liveliness'] == 'automatic'
            assert (qos[0]['reliability'], qos[0]['durability'], qos[0]['history']) == (
                'reliable', 'volatile', 'keep_last')
        digest = tmeta['type_description_hash']
        assert digest.startswith('RIHS01_') and len(digest) == 7 + 64
        assert digest == rclpy_hashes[typ]
        installed = _installed_type_hash(typ)
        if installed is not None:
            assert digest == installed

    header, schemas, channels, messages, mcap_meta, stats = parse_mcap(path / 'fmt.mcap')
    assert header[0] == 'ros2'
    schema_by_name = {name: (enc, text) for name, enc, text in schemas.values()}
    assert set(schema_by_name) == set(TOPICS.values())
    for typ, (enc, text) in schema_by_name.items():
        assert enc == 'ros2msg'
        assert text.strip()
    odom_def = schema_by_name['nav_msgs/msg/Odometry'][1]
    assert odom_def.startswith('std_msgs/Header header\nstring child_frame_id\n')
    for dep in ('std_msgs/Header', 'builtin_interfaces/Time', 'geometry_msgs/Pose',
                'geometry_msgs/TwistWithCovariance', 'geometry_msgs/Vector3'):
        assert f'\nMSG: {dep}\n' in odom_def
    assert 'float64[36] covariance' in odom_def
    assert 'MSG: diagnostic_msgs/KeyValue' in schema_by_name[
        'diagnostic_msgs/msg/DiagnosticArray'][1]

    chan_by_topic = {}
    for cid, (sid, topic, encoding, cmeta) in channels.items():
        chan_by_topic[topic] = cid
        assert encoding == 'cdr'
        assert schemas[sid][0] == TOPICS[topic]
        assert cmeta['topic_type_hash'] == rclpy_hashes[TOPICS[topic]]
        assert yaml.safe_load(cmeta['offered_qos_profiles']) == \
            by_name[topic]['topic_metadata']['offered_qos_profiles']
    assert set(chan_by_topic) == set(TOPICS)

    topic_of = {cid: topic for topic, cid in chan_by_topic.items()}
    assert [(topic_of[c], t, d) for c, t, _, d in messages] == \
        [(w[0], w[1], w[3]) for w in written]
    assert all(lt == pt for _, lt, pt, _ in messages)

    inner = yaml.safe_load(mcap_meta['rosbag2']['serialized_metadata'])
    assert inner['version'] == 9 and inner['storage_identifier'] == 'mcap'
    assert inner['ros_distro'] == 'jazzy'
    assert inner == info                 # the record holds metadata.yaml's content
    assert stats[0] == n * len(ORDER)
    assert stats[-1] == {cid: n for cid in channels}


def test_topic_counts_detects_a_mismatch(tmp_path):
    """A metadata count that disagrees with the messages raises."""
    path = tmp_path / 'tampered'
    write_all(path, 3)
    meta_path = path / 'metadata.yaml'
    text = meta_path.read_text()
    meta = yaml.safe_load(text)
    meta['rosbag2_bagfile_information']['topics_with_message_count'][0]['message_count'] = 4
    meta_path.write_text(yaml.safe_dump(meta))
    with pytest.raises(bag.BagIntegrityError):
        bag.topic_counts(path)


# --------------------------------------------------------------- signals

CHILD_PLAIN = r"""
import json, os, signal, sys
from rclpy.serialization import serialize_message
from quad_cbf_ros import bag
sys.path.insert(0, os.environ['TEST_DIR'])
from test_bag import ORDER, TOPICS, T0, make_message

payload = {t: serialize_message(make_message(t, 5)) for t in ORDER}
rec = bag.BagRecorder(sys.argv[1], TOPICS)
stop = []

def handler(signum, frame):
    rec.close()
    stop.append(signum)

signal.signal(signal.SIGTERM, handler)
signal.signal(signal.SIGINT, handler)
written = dict.fromkeys(ORDER, 0)
i = 0
while not stop:
    topic = ORDER[i % len(ORDER)]
    if rec.write(topic, T0 + i * 1000, payload[topic]):
        written[topic] += 1
    i += 1
    if i % 1000 == 0:
        print('PROGRESS', sum(written.values()), flush=True)
print('RESULT', json.dumps({'written': written, 'counts': rec.counts,
                            'signal': stop[0]}), flush=True)
"""

CHILD_RCLPY = r"""
import json, os, signal, sys, threading, time
import rclpy
from rclpy.executors import MultiThreadedExecutor
from rclpy.signals import SignalHandlerOptions
from quad_cbf_ros import bag
sys.path.insert(0, os.environ['TEST_DIR'])
from test_bag import make_message
from nav_msgs.msg import Odometry
from geometry_msgs.msg import WrenchStamped
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Clock

ns = '/sigtest_%d' % os.getpid()
# topic: (class, type name, make_message key)
spec = {
    ns + '/odom': (Odometry, 'nav_msgs/msg/Odometry', '/quad/odom'),
    ns + '/wrench_nominal': (WrenchStamped, 'geometry_msgs/msg/WrenchStamped',
                             '/quad/wrench_nominal'),
    ns + '/wrench_safe': (WrenchStamped, 'geometry_msgs/msg/WrenchStamped',
                          '/quad/wrench_safe'),
    ns + '/diagnostics': (DiagnosticArray, 'diagnostic_msgs/msg/DiagnosticArray',
                          '/diagnostics'),
    ns + '/clock': (Clock, 'rosgraph_msgs/msg/Clock', '/clock'),
}
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
node = rclpy.create_node('bag_signal_child')
rec = bag.BagRecorder(sys.argv[1], {t: s[1] for t, s in spec.items()})
written = dict.fromkeys(spec, 0)
lock = threading.Lock()
stop = threading.Event()

def make_cb(topic):
    def cb(data, info):
        if rec.write(topic, info['received_timestamp'], data):
            with lock:
                written[topic] += 1
    return cb

pubs = {}
for t, (cls, _, _) in spec.items():
    node.create_subscription(cls, t, make_cb(t), 1000, raw=True)
    pubs[t] = node.create_publisher(cls, t, 1000)

def handler(signum, frame):
    rec.close()
    stop.set()

signal.signal(signal.SIGTERM, handler)
signal.signal(signal.SIGINT, handler)
executor = MultiThreadedExecutor(num_threads=3)
executor.add_node(node)


def spin():
    # not executor.spin() in a daemon thread: Executor.shutdown() neither
    # waits for it nor for the callbacks in flight (rclpy 7.1: its wait is
    # skipped), so rclpy was torn down, and the interpreter finalized, while
    # that thread was still inside rcl's wait: 'terminate called without an
    # active exception' at exit, or 'cannot use Destroyable' in the thread.
    # A loop of our own, joined before anything is destroyed.
    while not stop.is_set():
        executor.spin_once(timeout_sec=0.05)


spinner = threading.Thread(target=spin)
spinner.start()
msgs = {t: make_message(s[2], 7) for t, s in spec.items()}
i = 0
while not stop.is_set():
    for t, p in pubs.items():
        p.publish(msgs[t])
    i += 1
    if i % 50 == 0:
        with lock:
            total = sum(written.values())
        print('PROGRESS', total, flush=True)
    time.sleep(0.001)
spinner.join()
executor.shutdown()
node.destroy_node()
rclpy.shutdown()
with lock:
    result = dict(written)
print('RESULT', json.dumps({'written': result, 'counts': rec.counts}), flush=True)
"""


def _run_child(tmp_path, script, sig, min_progress):
    path = tmp_path / 'child_bag'
    script_path = tmp_path / 'child.py'
    script_path.write_text(script)
    env = dict(os.environ, PYTHONPATH=ROOT, TEST_DIR=os.path.dirname(__file__),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.Popen([sys.executable, str(script_path), str(path)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60.0
        progressed = 0
        while progressed < min_progress:
            line = proc.stdout.readline()
            assert line, 'child exited early: ' + proc.stderr.read()
            assert time.monotonic() < deadline, 'child too slow'
            if line.startswith('PROGRESS'):
                progressed = int(line.split()[1])
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    (result,) = [json.loads(x.split(' ', 1)[1]) for x in out.splitlines()
                 if x.startswith('RESULT')]
    return path, result, progressed


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_bag_survives_signal_mid_recording(tmp_path, sig):
    """A child closing the bag from its signal handler leaves a full bag."""
    from rclpy.serialization import deserialize_message
    # 15000+ messages (~3 MB): MCAP chunks (1 MiB) are already on disk.
    path, result, progressed = _run_child(tmp_path, CHILD_PLAIN, sig, 15000)
    assert result['signal'] == sig
    assert sum(result['written'].values()) >= progressed
    assert result['counts'] == result['written']
    assert bag.topic_counts(path) == result['written']
    expected = {t: make_message(t, 5) for t in ORDER}
    stamps, previous = [], {}
    for topic, stamp, data in bag.read_bag_raw(path):
        if data != previous.get(topic):   # the child wrote one buffer per topic
            assert deserialize_message(data, type(expected[topic])) == expected[topic]
            assert topic not in previous
            previous[topic] = data
        stamps.append(stamp)
    assert stamps == sorted(stamps) and len(stamps) == sum(result['written'].values())
    assert (path / 'metadata.yaml').is_file()


def test_bag_survives_sigint_with_rclpy_executor_threads(tmp_path):
    """Same, with raw subscriptions served by executor threads."""
    from rclpy.serialization import deserialize_message

    from nav_msgs.msg import Odometry
    path, result, progressed = _run_child(tmp_path, CHILD_RCLPY, signal.SIGINT, 200)
    assert sum(result['written'].values()) >= progressed
    assert result['counts'] == result['written']
    counts = bag.topic_counts(path)
    assert counts == result['written']
    assert all(c > 0 for c in counts.values())
    odom_topic = next(t for t in counts if t.endswith('/odom'))
    expected = make_message('/quad/odom', 7)
    for _, _, data in bag.read_bag_raw(path, [odom_topic]):
        assert deserialize_message(data, Odometry) == expected


def test_unclosed_recorder_is_finalized_at_exit(tmp_path):
    """A recorder never closed is closed by the interpreter's exit hooks."""
    path = tmp_path / 'atexit'
    code = ('import sys\n'
            'from rclpy.serialization import serialize_message\n'
            'from rosgraph_msgs.msg import Clock\n'
            'from quad_cbf_ros import bag\n'
            'rec = bag.BagRecorder(sys.argv[1], {"/clock": "rosgraph_msgs/msg/Clock"})\n'
            'for i in range(500):\n'
            '    m = Clock()\n'
            '    m.clock.sec = i\n'
            '    assert rec.write("/clock", 10 + i, serialize_message(m))\n')
    out = subprocess.run([sys.executable, '-c', code, str(path)], capture_output=True,
                         text=True, env=dict(os.environ, PYTHONPATH=ROOT), timeout=60)
    assert out.returncode == 0, out.stderr
    assert bag.topic_counts(path) == {'/clock': 500}
    assert [m.clock.sec for _, _, m in bag.read_bag(path)] == list(range(500))


def test_several_offered_qos_profiles(tmp_path):
    """One profile per publisher is kept, in order, as rosbag2 does."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    path = tmp_path / 'qos'
    profiles = [bag.make_qos(depth=5),
                QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)]
    with bag.BagRecorder(path, {'/odom': 'nav_msgs/msg/Odometry'},
                         offered_qos={'/odom': profiles}):
        pass
    info = bag.bag_info(path)
    assert info['message_count'] == 0 and info['duration_ns'] == 0
    qos = info['topics']['/odom']['offered_qos_profiles']
    got = [(q['reliability'], q['depth']) for q in qos]
    assert got == [('reliable', 5), ('best_effort', 1)]
    assert bag.topic_counts(path) == {'/odom': 0}


def test_close_from_a_signal_handler_interrupting_write(tmp_path):
    """SIGALRM at random instants closes the bag from inside write()."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip('signals need the main thread')
    from rclpy.serialization import serialize_message
    payload = {t: serialize_message(make_message(t, 2)) for t in ORDER}
    rng = random.Random(4)
    old = signal.getsignal(signal.SIGALRM)
    try:
        for k in range(25):
            path = tmp_path / f'alarm_{k}'
            rec = bag.BagRecorder(path, TOPICS)
            fired = []

            def handler(signum, frame, rec=rec, fired=fired):
                rec.close()
                fired.append(signum)
            signal.signal(signal.SIGALRM, handler)
            written = dict.fromkeys(ORDER, 0)
            signal.setitimer(signal.ITIMER_REAL, rng.uniform(0.002, 0.03))
            i = 0
            while not fired:
                topic = ORDER[i % len(ORDER)]
                if rec.write(topic, T0 + i, payload[topic]):
                    written[topic] += 1
                i += 1
            assert rec.counts == written
            assert bag.topic_counts(path) == written
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# --------------------------------------------------------------- refusal

def test_refuses_existing_directory(tmp_path):
    """An existing directory or file is refused and left untouched."""
    existing = tmp_path / 'already'
    existing.mkdir()
    (existing / 'keep.txt').write_text('x')
    with pytest.raises(FileExistsError):
        bag.BagRecorder(existing, TOPICS)
    assert sorted(p.name for p in existing.iterdir()) == ['keep.txt']
    a_file = tmp_path / 'file'
    a_file.write_text('y')
    with pytest.raises(FileExistsError):
        bag.BagRecorder(a_file, TOPICS)
    assert a_file.read_text() == 'y'
    write_all(tmp_path / 'done', 1)
    with pytest.raises(FileExistsError):
        bag.BagRecorder(tmp_path / 'done', TOPICS)
    assert bag.topic_counts(tmp_path / 'done') == dict.fromkeys(TOPICS, 1)


def test_rejects_bad_topics_without_leaving_a_directory(tmp_path):
    """Bad topic names, types or QoS keys leave nothing behind."""
    for topics in ({'odom': 'nav_msgs/msg/Odometry'},
                   {'/odom': 'nav_msgs/msg/NoSuchType'},
                   {}):
        with pytest.raises(ValueError):
            bag.BagRecorder(tmp_path / 'bad', topics)
        assert not (tmp_path / 'bad').exists()
    with pytest.raises(ValueError):
        bag.BagRecorder(tmp_path / 'bad', TOPICS, offered_qos={'/nope': bag.make_qos()})
    assert not (tmp_path / 'bad').exists()
