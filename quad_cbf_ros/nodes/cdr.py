"""
The per-tick messages as CDR bytes, without rclpy message objects.

rclpy turns every message it takes into Python objects (one per nested
message, each field through a property setter) and back on publish; for
``nav_msgs/Odometry`` that is 14 objects and about 40 us per message on this
machine, more than the filter step. The nodes' per-tick topics therefore use
raw subscriptions and publish serialised bytes, read and written here with
:mod:`struct`. Nothing changes on the wire: the bytes are what the type
support writes (``test/test_cdr.py`` checks them against
:func:`rclpy.serialization.serialize_message`; padding is zeroed), and a
payload this module does not read (an encapsulation other than classic CDR,
e.g. XCDR2 from another DDS vendor) goes through
:func:`rclpy.serialization.deserialize_message`, so every node accepts what
it accepted before.

Layouts (classic CDR, XCDR1, as Fast DDS writes ROS 2 messages): a 4-byte
encapsulation header (``00 01``: little endian, ``00 00``: big endian, two
option bytes), then the fields; a primitive is aligned to its size relative
to the end of that header; a string is a uint32 length (counting a
terminating NUL) and its bytes.

Only rclpy's serialisation is imported (for the fallback).
"""

import struct

#: encapsulation identifiers of classic CDR (XCDR1), big and little endian
_CDR_BE, _CDR_LE = 0, 1
_HEADER = 4

_LE = {'stamp': struct.Struct('<iI'), 'u32': struct.Struct('<I'),
       'd7': struct.Struct('<7d'), 'd6': struct.Struct('<6d')}
_BE = {'stamp': struct.Struct('>iI'), 'u32': struct.Struct('>I'),
       'd7': struct.Struct('>7d'), 'd6': struct.Struct('>6d')}
_STAMP_LE = _LE['stamp']
_D6_LE = _LE['d6']
_D7_LE = _LE['d7']

_COVARIANCE_BYTES = 36 * 8


def _align(offset, size):
    """Return ``offset`` (from the buffer start) aligned to ``size`` bytes."""
    return _HEADER + ((offset - _HEADER + size - 1) & ~(size - 1))


def _formats(data):
    """Return the struct table of a classic-CDR payload, or None."""
    if len(data) < _HEADER or data[0] != 0:
        return None
    if data[1] == _CDR_LE:
        return _LE
    if data[1] == _CDR_BE:
        return _BE
    return None


def _string(data, offset, fmt):
    """Read a CDR string at ``offset``; return (text, offset after it)."""
    offset = _align(offset, 4)
    (n,) = fmt['u32'].unpack_from(data, offset)
    offset += 4
    if n == 0 or offset + n > len(data):
        raise struct.error('bad string length')
    text = bytes(data[offset:offset + n - 1]).decode('utf-8', 'replace')
    return text, offset + n


def _stamp_ns(sec, nanosec):
    return sec * 1_000_000_000 + nanosec


def parse_odometry(data):
    """
    Read the fields the nodes use from a serialised nav_msgs/Odometry.

    Parameters
    ----------
    data : bytes
        The message as a raw subscription delivers it.

    Returns
    -------
    tuple
        ``(stamp_ns, (sec, nanosec), frame_id, child_frame_id, vals)`` with
        ``vals`` the 13 numbers ``odometry_fields_to_state`` takes: position
        xyz, orientation xyzw, body linear velocity xyz, body angular
        velocity xyz (the covariances are not read).

    """
    fmt = _formats(data)
    if fmt is not None:
        try:
            sec, nanosec = fmt['stamp'].unpack_from(data, _HEADER)
            frame, off = _string(data, _HEADER + 8, fmt)
            child, off = _string(data, off, fmt)
            off = _align(off, 8)
            pose = fmt['d7'].unpack_from(data, off)
            off += 56 + _COVARIANCE_BYTES
            twist = fmt['d6'].unpack_from(data, off)
        except (struct.error, IndexError):
            pass
        else:
            return _stamp_ns(sec, nanosec), (sec, nanosec), frame, child, pose + twist
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    msg = deserialize_message(bytes(data), Odometry)
    st = msg.header.stamp
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    lv, av = msg.twist.twist.linear, msg.twist.twist.angular
    return (_stamp_ns(st.sec, st.nanosec), (st.sec, st.nanosec), msg.header.frame_id,
            msg.child_frame_id, (p.x, p.y, p.z, o.x, o.y, o.z, o.w, lv.x, lv.y, lv.z,
                                 av.x, av.y, av.z))


def parse_wrench(data):
    """
    Read a serialised geometry_msgs/WrenchStamped.

    Returns
    -------
    tuple
        ``(stamp_ns, (sec, nanosec), frame_id, (fx, fy, fz, tx, ty, tz))``.

    """
    fmt = _formats(data)
    if fmt is not None:
        try:
            sec, nanosec = fmt['stamp'].unpack_from(data, _HEADER)
            frame, off = _string(data, _HEADER + 8, fmt)
            wrench = fmt['d6'].unpack_from(data, _align(off, 8))
        except (struct.error, IndexError):
            pass
        else:
            return _stamp_ns(sec, nanosec), (sec, nanosec), frame, wrench
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import deserialize_message
    msg = deserialize_message(bytes(data), WrenchStamped)
    st = msg.header.stamp
    f, t = msg.wrench.force, msg.wrench.torque
    return (_stamp_ns(st.sec, st.nanosec), (st.sec, st.nanosec), msg.header.frame_id,
            (f.x, f.y, f.z, t.x, t.y, t.z))


class _Builder:
    """Little-endian classic CDR, written front to back, padding zeroed."""

    def __init__(self):
        self.out = bytearray(b'\x00\x01\x00\x00')

    def align(self, size):
        self.out += bytes(_align(len(self.out), size) - len(self.out))
        return len(self.out)

    def stamp(self, sec, nanosec):
        self.align(4)
        self.out += _STAMP_LE.pack(sec, nanosec)

    def u32(self, value):
        self.align(4)
        self.out += _LE['u32'].pack(value)

    def string(self, text):
        raw = text.encode('utf-8')
        self.u32(len(raw) + 1)
        self.out += raw + b'\x00'

    def doubles(self, n):
        """Reserve n zero doubles; return their offset."""
        off = self.align(8)
        self.out += bytes(8 * n)
        return off


class OdometryWriter:
    """
    Serialise nav_msgs/Odometry with fixed frames; only numbers change.

    Parameters
    ----------
    frame_id, child_frame_id : str
        ``header.frame_id`` (world) and ``child_frame_id`` (body).

    Notes
    -----
    The covariances stay zero, as in a default-constructed message.

    """

    def __init__(self, frame_id, child_frame_id):
        """Lay the message out once."""
        b = _Builder()
        b.stamp(0, 0)
        b.string(frame_id)
        b.string(child_frame_id)
        self._pose = b.doubles(7)
        b.doubles(36)
        self._twist = b.doubles(6)
        b.doubles(36)
        self._buf = b.out

    def pack(self, sec, nanosec, pose7, twist6):
        """
        Return the message bytes.

        Parameters
        ----------
        sec, nanosec : int
            Header stamp.
        pose7 : sequence of 7 float
            Position xyz (m), orientation xyzw.
        twist6 : sequence of 6 float
            Body linear velocity xyz (m/s), body angular velocity xyz (rad/s).

        """
        buf = self._buf
        _STAMP_LE.pack_into(buf, _HEADER, sec, nanosec)
        _D7_LE.pack_into(buf, self._pose, *pose7)
        _D6_LE.pack_into(buf, self._twist, *twist6)
        return bytes(buf)


class WrenchWriter:
    """Serialise geometry_msgs/WrenchStamped with a fixed frame_id."""

    def __init__(self, frame_id):
        """Lay the message out once."""
        b = _Builder()
        b.stamp(0, 0)
        b.string(frame_id)
        self._wrench = b.doubles(6)
        self._buf = b.out

    def pack(self, sec, nanosec, u):
        """
        Return the bytes of the command ``u = [f_T, tau_x, tau_y, tau_z]``.

        ``force.z`` = f_T, ``force.x`` = ``force.y`` = 0 (body frame).
        """
        buf = self._buf
        _STAMP_LE.pack_into(buf, _HEADER, sec, nanosec)
        _D6_LE.pack_into(buf, self._wrench, 0.0, 0.0, float(u[0]), float(u[1]),
                         float(u[2]), float(u[3]))
        return bytes(buf)


class WrenchWriters:
    """WrenchWriter per frame_id (the filter answers in the nominal's frame)."""

    #: frames kept (a frame_id is normally fixed; a stranger is built ad hoc)
    MAX_FRAMES = 8

    def __init__(self):
        """Start with no frame."""
        self._by_frame = {}

    def pack(self, frame_id, sec, nanosec, u):
        """Return the bytes of ``u`` stamped (sec, nanosec) in ``frame_id``."""
        w = self._by_frame.get(frame_id)
        if w is None:
            w = WrenchWriter(frame_id)
            if len(self._by_frame) < self.MAX_FRAMES:
                self._by_frame[frame_id] = w
        return w.pack(sec, nanosec, u)


class ClockWriter:
    """Serialise rosgraph_msgs/Clock."""

    def __init__(self):
        """Lay the message out once."""
        b = _Builder()
        b.stamp(0, 0)
        self._buf = b.out

    def pack(self, sec, nanosec):
        """Return the bytes of the clock (sec, nanosec)."""
        _STAMP_LE.pack_into(self._buf, _HEADER, sec, nanosec)
        return bytes(self._buf)


def _padded_string(text):
    """Return a CDR string padded to a multiple of 4 bytes (it starts aligned)."""
    raw = text.encode('utf-8')
    n = len(raw) + 1
    return _LE['u32'].pack(n) + raw + b'\x00' + bytes(-n % 4)


class StepStatusWriter:
    """
    Serialise the per-step diagnostic_msgs/DiagnosticArray (``cbf_status``).

    One DiagnosticStatus named ``name`` with an empty ``hardware_id``, a
    level, a message and the key/value pairs ``keys`` (in that order).
    Every string starts 4-aligned, so each is written with its own padding;
    the constant ones are serialised once.
    """

    def __init__(self, name, keys):
        """Fix the status name and the keys of its values."""
        if not keys:
            raise ValueError('keys: expected at least one key')
        self._name = _padded_string(name)
        self._keys = [_padded_string(k) for k in keys]
        self._count = _LE['u32'].pack(len(keys))
        self._cache = {}

    def _string(self, text):
        out = self._cache.get(text)
        if out is None:
            out = _padded_string(text)
            if len(self._cache) < 64:
                self._cache[text] = out
        return out

    def pack(self, sec, nanosec, frame_id, level, message, values):
        """
        Return the message bytes.

        Parameters
        ----------
        sec, nanosec : int
            Header stamp.
        frame_id : str
            Header frame_id.
        level : bytes
            One byte: 0 OK, 1 WARN, 2 ERROR.
        message : str
            The status message.
        values : sequence of str
            One value per key, in order.

        """
        parts = [b'\x00\x01\x00\x00', _STAMP_LE.pack(sec, nanosec),
                 self._string(frame_id), b'\x01\x00\x00\x00', level, b'\x00\x00\x00',
                 self._name, self._string(message), self._string(''), self._count]
        for key, value in zip(self._keys, values):
            parts.append(key)
            parts.append(_padded_string(value))
        out = b''.join(parts)
        # no padding after the last string
        (n,) = _LE['u32'].unpack_from(parts[-1])
        return out[:len(out) - len(parts[-1]) + 4 + n]
