"""The nodes' CDR codec: the same bytes and numbers as rclpy's own serialisation."""

import random
import struct

import numpy as np
import pytest

pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402, I100
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from quad_cbf_ros.nodes import cdr  # noqa: E402
from quad_cbf_ros.nodes.common import (odometry_to_state,  # noqa: E402
                                       state_to_odometry, state_to_odometry_fields)
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402

FRAMES = [('world', 'base_link'), ('', ''), ('w', 'bb'), ('abc', 'abcd'),
          ('odom_ünï', 'x' * 13)]


def _odometry(rng, frame, child):
    m = Odometry()
    m.header.frame_id, m.child_frame_id = frame, child
    m.header.stamp.sec = rng.randint(-5, 10 ** 6)
    m.header.stamp.nanosec = rng.randint(0, 10 ** 9 - 1)
    vals = [rng.uniform(-10.0, 10.0) for _ in range(13)]
    p, o, t = m.pose.pose.position, m.pose.pose.orientation, m.twist.twist
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = vals[:7]
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = vals[7:]
    return m, vals


@pytest.mark.parametrize('frame,child', FRAMES)
def test_odometry_reads_and_writes_what_rclpy_does(frame, child):
    rng = random.Random(hash((frame, child)) & 0xffff)
    for _ in range(20):
        msg, vals = _odometry(rng, frame, child)
        msg.pose.covariance[5] = 3.0              # not read, must not matter
        stamp_ns, sec_nsec, f, c, got = cdr.parse_odometry(serialize_message(msg))
        st = msg.header.stamp
        assert sec_nsec == (st.sec, st.nanosec)
        assert stamp_ns == st.sec * 10 ** 9 + st.nanosec
        assert (f, c) == (frame, child) and list(got) == vals
        msg.pose.covariance[5] = 0.0
        data = cdr.OdometryWriter(frame, child).pack(st.sec, st.nanosec, vals[:7], vals[7:])
        ref = serialize_message(msg)
        assert len(data) == len(ref)
        assert deserialize_message(data, Odometry) == msg


def test_the_simulator_odometry_is_state_to_odometry_bit_for_bit():
    rng = np.random.default_rng(3)
    writer = cdr.OdometryWriter('world', 'base_link')
    for _ in range(200):
        x = rng.normal(size=13)
        x[6:10] /= np.linalg.norm(x[6:10])
        msg = state_to_odometry(x, Odometry())
        msg.header.frame_id, msg.child_frame_id = 'world', 'base_link'
        pose7, twist6 = state_to_odometry_fields(x)
        got = deserialize_message(writer.pack(0, 0, pose7, twist6), Odometry)
        assert got == msg
        assert np.array_equal(odometry_to_state(got), odometry_to_state(msg))


@pytest.mark.parametrize('frame', [f for f, _ in FRAMES])
def test_wrench_reads_and_writes_what_rclpy_does(frame):
    rng = random.Random(len(frame))
    writers = cdr.WrenchWriters()
    for _ in range(20):
        m = WrenchStamped()
        m.header.frame_id = frame
        m.header.stamp.sec, m.header.stamp.nanosec = rng.randint(0, 10 ** 6), rng.randint(0, 999)
        u = [rng.uniform(-30.0, 30.0) for _ in range(4)]
        m.wrench.force.z = u[0]
        m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z = u[1:]
        st = m.header.stamp
        for data in (cdr.WrenchWriter(frame).pack(st.sec, st.nanosec, u),
                     writers.pack(frame, st.sec, st.nanosec, u)):
            assert len(data) == len(serialize_message(m))
            assert deserialize_message(data, WrenchStamped) == m
        m.wrench.force.x = 0.25                   # read as sent (the node rejects it)
        _, sec_nsec, f, w = cdr.parse_wrench(serialize_message(m))
        assert sec_nsec == (st.sec, st.nanosec) and f == frame
        assert list(w) == [0.25, 0.0] + u


def test_big_endian_payloads_are_read_like_rclpy_reads_them():
    frame = b'base_link\x00'
    body = struct.pack('>iI', 7, 9) + struct.pack('>I', len(frame)) + frame
    body += bytes(-len(body) % 8) + struct.pack('>6d', 0.0, 0.0, 15.0, 0.1, -0.2, 0.3)
    data = b'\x00\x00\x00\x00' + body
    ref = deserialize_message(data, WrenchStamped)
    _, sec_nsec, f, w = cdr.parse_wrench(data)
    assert sec_nsec == (ref.header.stamp.sec, ref.header.stamp.nanosec) == (7, 9)
    assert f == ref.header.frame_id == 'base_link'
    assert list(w) == [0.0, 0.0, 15.0, 0.1, -0.2, 0.3]


def test_other_encapsulations_go_through_rclpy(monkeypatch):
    import rclpy.serialization
    msg = Odometry()
    msg.header.frame_id = 'world'
    msg.pose.pose.position.z = 4.0
    data = bytearray(serialize_message(msg))
    data[1] = 0x07                                # XCDR2 (PLAIN_CDR2, little endian)
    seen = []

    def fake(payload, cls):
        seen.append(bytes(payload))
        return msg

    monkeypatch.setattr(rclpy.serialization, 'deserialize_message', fake)
    _, _, frame, _, vals = cdr.parse_odometry(bytes(data))
    assert seen == [bytes(data)] and frame == 'world' and vals[2] == 4.0


def test_clock_and_step_status():
    c = Clock()
    c.clock.sec, c.clock.nanosec = 12, 345
    assert cdr.ClockWriter().pack(12, 345) == serialize_message(c)
    w = cdr.StepStatusWriter('/quad/cbf_filter: step', ('slack_m', 'solve_time_us'))
    for frame, level, message, values in (('base_link', b'\x00', 'active', ('0.0', '35.2')),
                                          ('', b'\x02', 'stale', ('nan', 'nan')),
                                          ('abc', b'\x01', 'relaxed', ('1.25e-05', '1234.5')),
                                          ('ab', b'\x00', 'pass_through', ('', 'abc'))):
        ref = DiagnosticArray()
        ref.header.stamp.sec, ref.header.stamp.nanosec = 3, 4
        ref.header.frame_id = frame
        st = DiagnosticStatus(name='/quad/cbf_filter: step', level=level, message=message)
        st.values = [KeyValue(key='slack_m', value=values[0]),
                     KeyValue(key='solve_time_us', value=values[1])]
        ref.status = [st]
        data = w.pack(3, 4, frame, level, message, values)
        assert len(data) == len(serialize_message(ref))
        assert deserialize_message(data, DiagnosticArray) == ref
