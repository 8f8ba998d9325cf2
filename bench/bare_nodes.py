"""
Bare rclpy nodes: the same topics, messages, QoS and executor, no work.

They measure what rclpy and DDS cost on this machine, so that
``bench/ros_latency.py`` can report the package's nodes against them in the
same run. Roles:

``echo``
    Subscribes ``odom`` and ``wrench_nominal`` and answers every nominal
    with a ``wrench_safe`` copy (same stamp, frame and numbers): the floor of
    ``cbf_filter``'s latency.
``filter``
    As ``echo``, and also one ``cbf_status`` (a DiagnosticArray with the
    fields of the real one) per command and ``/diagnostics`` every second:
    the traffic of ``cbf_filter`` in a lockstep run.
``nominal``
    Answers every ``odom`` with a ``wrench_nominal`` stamped like it.
``sim``
    The lockstep pattern of ``quad_sim`` without physics: for tick k it
    publishes ``odom`` and ``/clock`` stamped t_k, spins until a
    ``wrench_safe`` stamped t_k arrives, then goes on; it stops after
    ``duration_s`` of simulated time and writes the same stats file.

Each role runs in its own process under the name of the node it stands in
for, so the orchestrator's parameter files (``use_sim_time`` included),
namespaces and ``start_after_subscribers`` apply unchanged::

    python bench/bare_nodes.py echo --ros-args -r __ns:=/bench_echo
    python bench/bare_nodes.py sim --ros-args --params-file DIR/params/quad_sim.yaml
    python bench/bare_nodes.py --typed nominal barrel_roll --ros-args ...

By default the nodes take and publish CDR bytes (raw subscriptions, one
pre-serialised message per topic with its stamp patched in), as the
package's nodes do: the cheapest way rclpy passes these messages.
``--typed`` uses rclpy message objects instead (every message deserialised
into Python objects and serialised back), to show what that costs.
"""

import os
import struct
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
# DDS stays on this machine when the script is started by hand too (its
# parents, bench/ros_latency.py and the orchestrator, already set it)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

ROLES = ('echo', 'filter', 'nominal', 'sim')
#: node name each role runs under (its parameter file is that node's)
NODE_NAMES = {'echo': 'cbf_filter', 'filter': 'cbf_filter',
              'nominal': 'pd_tracker', 'sim': 'quad_sim'}
#: header stamp (int32 sec, uint32 nanosec) right after the CDR encapsulation
_STAMP = struct.Struct('<iI')


def make_bare_node(role, node_name=None, typed=False):
    """
    Return a factory of the bare node ``role`` for ``run_node``.

    Parameters
    ----------
    role : str
        One of ROLES.
    node_name : str, optional
        Node name (default NODE_NAMES[role]).
    typed : bool
        Use rclpy message objects instead of CDR bytes.

    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.clock import Clock as WallClock, ClockType
    from rclpy.node import Node
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    from quad_cbf_ros.nodes.common import (CLOCK_QOS, COMMAND_QOS, ODOM_QOS,
                                           write_stats)

    name = node_name or NODE_NAMES[role]
    raw = not typed

    class BareNode(Node):
        """One bare role (see the module docstring)."""

        def __init__(self):
            super().__init__(name, allow_undeclared_parameters=True,
                             automatically_declare_parameters_from_overrides=True)
            self.counts = {}
            self._published = {}
            if role in ('echo', 'filter'):
                self._setup_filter(role == 'filter')
            elif role == 'nominal':
                self._setup_nominal()
            else:
                self._setup_sim()

        def _publisher(self, cls, topic, qos):
            pub = self.create_publisher(cls, topic, qos)
            self._published[pub.topic_name] = 0
            return pub

        def _publish(self, pub, msg):
            pub.publish(msg)
            self._published[pub.topic_name] += 1

        # -- echo / filter ----------------------------------------------
        def _setup_filter(self, with_status):
            self._out = WrenchStamped()
            self._pub = self._publisher(WrenchStamped, 'wrench_safe', COMMAND_QOS)
            self._status_pub = None
            if with_status:
                self._status = DiagnosticArray()
                st = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: step',
                                      message='pass_through', level=b'\x00')
                st.values = [KeyValue(key='slack_m', value='0.0'),
                             KeyValue(key='solve_time_us', value='0.0')]
                self._status.status = [st]
                self._status_bytes = bytearray(serialize_message(self._status))
                self._status_pub = self._publisher(DiagnosticArray, 'cbf_status',
                                                   COMMAND_QOS)
                self._diag_pub = self._publisher(DiagnosticArray, '/diagnostics', 10)
                self._diag = DiagnosticArray()
                self.create_timer(1.0, self._on_diag_timer,
                                  clock=WallClock(clock_type=ClockType.STEADY_TIME))
            self._last_odom = None
            self.create_subscription(Odometry, 'odom', self._on_odom_filter, ODOM_QOS,
                                     raw=raw)
            self.create_subscription(WrenchStamped, 'wrench_nominal',
                                     self._on_nominal, COMMAND_QOS, raw=raw)

        def _on_odom_filter(self, msg):
            self._last_odom = msg

        def _on_nominal(self, msg):
            if raw:
                self._publish(self._pub, msg)       # the bytes are the copy
            else:
                out = self._out
                out.header = msg.header
                out.wrench = msg.wrench
                self._publish(self._pub, out)
            if self._status_pub is None:
                return
            if raw:
                buf = self._status_bytes
                buf[4:12] = msg[4:12]
                self._publish(self._status_pub, bytes(buf))
            else:
                self._status.header = msg.header
                self._publish(self._status_pub, self._status)

        def _on_diag_timer(self):
            self._diag.header.stamp = self.get_clock().now().to_msg()
            self._publish(self._diag_pub, self._diag)

        # -- nominal ----------------------------------------------------
        def _setup_nominal(self):
            self._out = WrenchStamped()
            self._out.header.frame_id = 'base_link'
            self._out_bytes = bytearray(serialize_message(self._out))
            self._pub = self._publisher(WrenchStamped, 'wrench_nominal', COMMAND_QOS)
            self.create_subscription(Odometry, 'odom', self._on_odom_nominal,
                                     ODOM_QOS, raw=raw)

        def _on_odom_nominal(self, msg):
            if raw:
                buf = self._out_bytes
                buf[4:12] = msg[4:12]
                self._publish(self._pub, bytes(buf))
            else:
                self._out.header.stamp = msg.header.stamp
                self._publish(self._pub, self._out)

        # -- sim --------------------------------------------------------
        def _param(self, pname, default):
            if self.has_parameter(pname):
                return self.get_parameter(pname).value
            return default

        def _setup_sim(self):
            rate_hz = float(self._param('control_rate_hz', 200.0))
            self._period_ns = int(round(1e9 / rate_hz))
            duration_s = float(self._param('duration_s', 0.0))
            self._steps = int(round(duration_s * rate_hz)) if duration_s > 0 else None
            self._need = int(self._param('start_after_subscribers', 0))
            self._timeout_s = float(self._param('lockstep_timeout_s', 2.0))
            self._odom = Odometry()
            self._odom.header.frame_id = 'world'
            self._odom.child_frame_id = 'base_link'
            self._odom.pose.pose.position.z = 3.0
            self._clock = Clock()
            self._odom_bytes = bytearray(serialize_message(self._odom))
            self._clock_bytes = bytearray(serialize_message(self._clock))
            self._odom_pub = self._publisher(Odometry, 'odom', ODOM_QOS)
            self._clock_pub = self._publisher(Clock, '/clock', CLOCK_QOS)
            self._latest_ns = -1
            self.counts = {'odom': 0, 'clock': 0, 'commands': 0, 'misses': 0}
            self.create_subscription(WrenchStamped, 'wrench_safe', self._on_safe,
                                     COMMAND_QOS, raw=raw)

        def _on_safe(self, msg):
            self.counts['commands'] += 1
            if raw:
                sec, nanosec = _STAMP.unpack_from(msg, 4)
            else:
                sec, nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
            self._latest_ns = sec * 1_000_000_000 + nanosec

        def _send(self, sec, nanosec):
            if raw:
                _STAMP.pack_into(self._odom_bytes, 4, sec, nanosec)
                self._publish(self._odom_pub, bytes(self._odom_bytes))
                _STAMP.pack_into(self._clock_bytes, 4, sec, nanosec)
                self._publish(self._clock_pub, bytes(self._clock_bytes))
            else:
                stamp = self._odom.header.stamp
                stamp.sec, stamp.nanosec = sec, nanosec
                self._publish(self._odom_pub, self._odom)
                self._clock.clock.sec, self._clock.clock.nanosec = sec, nanosec
                self._publish(self._clock_pub, self._clock)
            self.counts['odom'] += 1
            self.counts['clock'] += 1

        def spin(self, executor):
            """Run the lockstep loop (sim role) or spin until shutdown."""
            import rclpy
            if role != 'sim':
                while rclpy.ok(context=self.context):
                    executor.spin_once(timeout_sec=0.1)
                return
            # start like quad_sim: once odom has its subscribers, plus 0.5 s
            deadline = time.monotonic() + 60.0
            while (self._need > 0 and time.monotonic() < deadline
                   and self.count_subscribers(self._odom_pub.topic_name) < self._need):
                executor.spin_once(timeout_sec=0.05)
            end = time.monotonic() + 0.5
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            k = 0
            while rclpy.ok(context=self.context) and (self._steps is None
                                                      or k < self._steps):
                t_ns = k * self._period_ns
                self._send(*divmod(t_ns, 1_000_000_000))
                wait_end = time.monotonic() + self._timeout_s
                while self._latest_ns != t_ns:
                    left = wait_end - time.monotonic()
                    if left <= 0.0:
                        self.counts['misses'] += 1
                        break
                    executor.spin_once(timeout_sec=min(left, 0.1))
                k += 1

        def close(self):
            """Write the publish counts if the orchestrator asked for them."""
            write_stats(self, dict(self._published))

    def factory():
        return BareNode()

    factory.node_name = name
    return factory


def main(argv=None):
    """Run one role: ``bare_nodes.py [--typed] ROLE [NODE_NAME] [--ros-args ...]``."""
    from quad_cbf_ros.nodes.common import run_node
    argv = list(sys.argv[1:] if argv is None else argv)
    typed = bool(argv) and argv[0] == '--typed'
    if typed:
        argv.pop(0)
    if not argv or argv[0] not in ROLES:
        print(f'usage: bare_nodes.py [--typed] {{{",".join(ROLES)}}} [NODE_NAME] '
              '[--ros-args ...]', file=sys.stderr)
        return 2
    role = argv.pop(0)
    name = argv.pop(0) if argv and argv[0] != '--ros-args' else None
    return run_node(make_bare_node(role, name, typed), args=[sys.argv[0]] + argv)


if __name__ == '__main__':
    sys.exit(main())
