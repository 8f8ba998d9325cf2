"""
The cbf_filter node's neighbours (issue 18): parameters, topics, losses.

In-process node tests: filter nodes spun beside a test node that plays the
vehicles' estimators and controllers. The parameters are refused at start
and at runtime with the parameter named; a neighbour close by makes the
filter act, and two filter nodes flying head on keep their distance; a
neighbour's bad odometry is rejected and counted, a silent one is an ERROR
in /diagnostics, one that stops publishing goes stale, a missing command
is noted.
"""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402, I100
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from quad_cbf_ros.core.model.dynamics import State  # noqa: E402
from quad_cbf_ros.core.model.plant import Plant  # noqa: E402
from quad_cbf_ros.core.model.vehicle import VehicleParams  # noqa: E402
from quad_cbf_ros.core.scenarios.controllers import PDTracker, WaypointReference  # noqa: E402
from quad_cbf_ros.nodes import cbf_filter_node  # noqa: E402
from quad_cbf_ros.nodes.cbf_filter_node import NeighborTrack  # noqa: E402
from quad_cbf_ros.nodes.common import ns_to_stamp, ParameterError, state_to_odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HOVER = 1.5 * 9.81
#: a fence far from every test's vehicles: only the neighbours' rows act
FENCE = [Parameter('safe_box.min', value=[-20.0, -20.0, 0.0]),
         Parameter('safe_box.max', value=[20.0, 20.0, 10.0])]
NB = '/quad2/odom'
NB_WRENCH = '/quad2/wrench_safe'
ERROR, WARN, OK = b'\x02', b'\x01', b'\x00'


@pytest.fixture
def ctx():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def _odom(x, t_ns, frame='world', child='base_link'):
    m = Odometry()
    ns_to_stamp(t_ns, m.header.stamp)
    m.header.frame_id = frame
    m.child_frame_id = child
    state_to_odometry(np.asarray(x, dtype=float), m)
    return m


def _wrench(u, t_ns, frame='base_link'):
    m = WrenchStamped()
    ns_to_stamp(t_ns, m.header.stamp)
    m.header.frame_id = frame
    m.wrench.force.z = float(u[0])
    m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z = (float(v) for v in u[1:])
    return m


def _u(msg):
    w = msg.wrench
    return np.array([w.force.z, w.torque.x, w.torque.y, w.torque.z])


def _values(status):
    return {kv.key: kv.value for kv in status.values}


def _state(p, v=(0.0, 0.0, 0.0)):
    return State(position_m=tuple(p), velocity_mps=tuple(v)).to_array()


class Graph:
    """
    Filter nodes (one per namespace) and a test node that feeds and hears them.

    ``vehicles``: {namespace: parameter overrides (beside FENCE)}. For each
    vehicle the test node publishes ``<ns>/odom`` and ``<ns>/wrench_nominal``
    and records ``<ns>/wrench_safe``, ``<ns>/cbf_status``; ``/diagnostics``
    of every filter is recorded too.
    """

    def __init__(self, context, vehicles, extra_odom=()):
        self.filters = {}
        for ns, overrides in vehicles.items():
            self.filters[ns] = cbf_filter_node.make_node(
                context=context, namespace=ns, parameter_overrides=FENCE + [
                    Parameter('disturbance.initial_bound_n', value=0.0),
                    Parameter('diagnostics_period_s', value=0.1)] + list(overrides))
        self.io = rclpy.create_node('neighbors_test_io', context=context)
        self.odom_pub, self.cmd_pub, self.safe, self.status = {}, {}, {}, {}
        for ns in vehicles:
            self.odom_pub[ns] = self.io.create_publisher(Odometry, f'{ns}/odom', 50)
            self.cmd_pub[ns] = self.io.create_publisher(WrenchStamped,
                                                        f'{ns}/wrench_nominal', 50)
            self.safe[ns], self.status[ns] = [], []
            self.io.create_subscription(WrenchStamped, f'{ns}/wrench_safe',
                                        self.safe[ns].append, 50)
            self.io.create_subscription(DiagnosticArray, f'{ns}/cbf_status',
                                        self.status[ns].append, 50)
        # neighbours that are not filter nodes here: their odometry only
        self.extra = list(extra_odom)
        for topic in extra_odom:
            self.odom_pub[topic] = self.io.create_publisher(Odometry, topic, 50)
        self.wrench_pub = {}
        self.diags = []
        self.io.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append, 50)
        self.ex = SingleThreadedExecutor(context=context)
        for node in self.filters.values():
            self.ex.add_node(node)
        self.ex.add_node(self.io)
        self.spin_until(self._matched)
        self.spin(0.2)

    def _matched(self):
        for ns, node in self.filters.items():
            if (self.io.count_subscribers(f'{ns}/odom') < 1
                    or self.io.count_publishers(f'{ns}/wrench_safe') < 1):
                return False
        return all(self.io.count_subscribers(t) >= 1 for t in self.extra)

    def publish_wrench(self, topic, u, t_ns):
        if topic not in self.wrench_pub:
            self.wrench_pub[topic] = self.io.create_publisher(WrenchStamped, topic, 50)
            self.spin_until(lambda: self.io.count_subscribers(topic) >= 1)
        self.wrench_pub[topic].publish(_wrench(u, t_ns))

    def spin(self, seconds):
        import time
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def spin_until(self, cond, timeout=10.0):
        import time
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, 'timed out'
            self.ex.spin_once(timeout_sec=0.01)

    def step(self, states, commands, t_ns, neighbors=()):
        """
        Publish every vehicle's odometry (and ``neighbors``' (topic, x)) at t_ns.

        Then each one's command; return {ns: the answer as u (4,)}.
        """
        sent = {topic for topic, _ in neighbors} | {f'{ns}/odom' for ns in states}
        for topic, x in neighbors:
            self.odom_pub[topic].publish(_odom(x, t_ns))
        for ns, x in states.items():
            self.odom_pub[ns].publish(_odom(x, t_ns))
        # every filter hears its neighbours' odometry before its step (else a
        # race: the step might come first); the states exchanged without delay
        tracks = [nb for node in self.filters.values() for nb in node._neighbors
                  if nb.topic in sent]
        self.spin_until(lambda: all(nb.stamp == t_ns for nb in tracks))
        n = {ns: len(v) for ns, v in self.safe.items()}
        for ns, u in commands.items():
            self.cmd_pub[ns].publish(_wrench(u, t_ns))
        self.spin_until(lambda: all(len(self.safe[ns]) > n[ns] for ns in commands))
        return {ns: _u(self.safe[ns][-1]) for ns in commands}

    def diagnostics(self, ns, after=0, cond=lambda v: True):
        """Wait for a /diagnostics status of filter ``ns`` (newer than index ``after``)."""
        name = f'{self.filters[ns].get_fully_qualified_name()}: safety filter'

        def find():
            for d in reversed(self.diags[after:]):
                for st in d.status:
                    if st.name == name and cond(_values(st)):
                        return st
            return None
        self.spin_until(lambda: find() is not None)
        return find()

    def close(self):
        self.ex.shutdown()
        for node in self.filters.values():
            node.destroy_node()
        self.io.destroy_node()


# -- parameters -------------------------------------------------------------

BAD = [
    ([Parameter('neighbors.separation_m', value=0.0)],
     'parameter neighbors.separation_m: expected a value > 0, got 0.0'),
    ([Parameter('neighbors.separation_m', value=-1.0)], 'neighbors.separation_m'),
    ([Parameter('neighbors.separation_m', value='far')],
     'parameter neighbors.separation_m: expected a number'),
    ([Parameter('neighbors.timeout_s', value=0.0)], 'parameter neighbors.timeout_s'),
    ([Parameter('neighbors.share', value=0.0)], 'parameter neighbors.share'),
    ([Parameter('neighbors.share', value=1.5)],
     'parameter neighbors.share: expected a value in (0, 1]'),
    ([Parameter('neighbors.odom_topics', value=[NB, '/quad3/odom']),
      Parameter('neighbors.wrench_topics', value=[NB_WRENCH])],
     'parameter neighbors.wrench_topics: expected [] or 2 topics'),
    ([Parameter('neighbors.odom_topics', value=[NB, '/quad3/odom', NB])],
     'parameter neighbors.odom_topics: expected each topic once'),
    # the same topic spelled relative and absolute
    ([Parameter('neighbors.odom_topics', value=['quad2/odom', NB])],
     'parameter neighbors.odom_topics[1]: expected another vehicle'),
    ([Parameter('neighbors.odom_topics', value=['odom'])],
     "parameter neighbors.odom_topics[0]: expected another vehicle's topic, got 'odom', "
     "which is this node's own odom"),
    ([Parameter('neighbors.odom_topics', value=['/odom'])], "this node's own odom"),
    ([Parameter('neighbors.odom_topics', value=[NB]),
      Parameter('neighbors.wrench_topics', value=['wrench_safe'])],
     "parameter neighbors.wrench_topics[0]: expected another vehicle's topic"),
    ([Parameter('neighbors.odom_topics', value=[NB]),
      Parameter('neighbors.wrench_topics', value=[NB])],
     'parameter neighbors.wrench_topics: expected wrench topics, not odometry topics'),
    ([Parameter('neighbors.odom_topics', value=[''])],
     'parameter neighbors.odom_topics[0]: expected a topic name (topic name must not be '
     'empty string)'),
    ([Parameter('neighbors.odom_topics', value=['/quad 2/odom'])],
     'parameter neighbors.odom_topics[0]: expected a topic name'),
    ([Parameter('neighbors.odom_topics', value=['/quad2/odom/'])],
     'parameter neighbors.odom_topics[0]: expected a topic name'),
    ([Parameter('neighbors.odom_topics', value=[1.0, 2.0])],
     'parameter neighbors.odom_topics: expected a list of strings'),
    ([Parameter('neighbors.odom_topics', value=NB)],
     'parameter neighbors.odom_topics: expected a list of strings'),
]


@pytest.mark.parametrize('overrides, needle', BAD, ids=[b[1][:60] for b in BAD])
def test_bad_neighbor_parameters_refuse_start(ctx, overrides, needle):
    with pytest.raises(ParameterError) as err:
        cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE + overrides)
    text = str(err.value)
    assert needle in text, text
    assert '\n' not in text


def test_a_neighbor_in_the_same_namespace_is_not_this_nodes_odom(ctx):
    """A relative name resolves in the node's namespace: /quad1/odom is its own."""
    with pytest.raises(ParameterError, match="which is this node's own odom"):
        cbf_filter_node.make_node(context=ctx, namespace='/quad1', parameter_overrides=FENCE + [
            Parameter('neighbors.odom_topics', value=['/quad1/odom'])])
    node = cbf_filter_node.make_node(context=ctx, namespace='/quad1', parameter_overrides=FENCE + [
        Parameter('neighbors.odom_topics', value=['/odom', 'quad2/odom'])])
    try:
        assert [nb.topic for nb in node._neighbors] == ['/odom', '/quad1/quad2/odom']
    finally:
        node.destroy_node()


def test_the_defaults_are_the_cores_and_no_neighbors(ctx):
    from quad_cbf_ros.core.filter.neighbors import Neighbors
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE)
    try:
        assert node._filter.config.neighbors == Neighbors()
        assert node._neighbors == []
        for name in cbf_filter_node.STRING_ARRAYS:
            p = node.get_parameter(name)
            assert p.type_ == Parameter.Type.STRING_ARRAY and list(p.value) == [], name
    finally:
        node.destroy_node()


def test_empty_and_given_topic_lists_from_a_parameter_file(tmp_path):
    """An empty YAML list (rcl: 'not set') is still an empty string array."""
    for odom, wrench, count in (('[]', '[]', 0),
                                (f"['{NB}', '/quad3/odom']", "['/quad2/w', '/quad3/w']", 2)):
        path = tmp_path / f'p{count}.yaml'
        path.write_text('/**:\n  ros__parameters:\n'
                        '    safe_box.min: [-5.0, -5.0, 0.0]\n'
                        '    safe_box.max: [5.0, 5.0, 5.0]\n'
                        f'    neighbors.odom_topics: {odom}\n'
                        f'    neighbors.wrench_topics: {wrench}\n'
                        '    neighbors.separation_m: 1.5\n')
        context = rclpy.Context()
        rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)])
        try:
            node = cbf_filter_node.make_node(context=context)
            try:
                cfg = node._filter.config.neighbors
                assert (cfg.count, cfg.separation_m) == (count, 1.5)
                p = node.get_parameter('neighbors.odom_topics')
                assert p.type_ == Parameter.Type.STRING_ARRAY
                assert len(p.value) == count
                if count:
                    wrench = [nb.wrench_topic for nb in node._neighbors]
                    assert wrench == ['/quad2/w', '/quad3/w']
            finally:
                node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)


@pytest.mark.parametrize('line, needle', [
    ('neighbors.separation_m: -1.0', 'parameter neighbors.separation_m: expected a value > 0'),
    ("neighbors.wrench_topics: ['/quad2/wrench_safe']",
     'parameter neighbors.wrench_topics: expected [] or 0 topics'),
])
def test_a_bad_neighbor_file_stops_the_node_with_one_fatal_line(tmp_path, line, needle):
    key = line.split(':')[0]
    text = open(os.path.join(ROOT, 'config', 'cbf_filter.yaml'), encoding='utf-8').read()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith(key + ':')]
    lines += ['    safe_box.min: [-5.0, -5.0, 0.0]', '    safe_box.max: [5.0, 5.0, 5.0]']
    lines = [ln for ln in lines if not ln.strip().startswith(('safe_box.min: [-1',
                                                              'safe_box.max: [1'))]
    lines.append('    ' + line)
    path = tmp_path / 'bad.yaml'
    path.write_text('\n'.join(lines) + '\n')
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.run(
        [sys.executable, '-c', 'from quad_cbf_ros.nodes.cbf_filter_node import main; main()',
         '--ros-args', '--params-file', str(path)],
        env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    fatal = [ln for ln in proc.stderr.splitlines() if 'FATAL' in ln]
    assert len(fatal) == 1 and needle in fatal[0], proc.stderr


def test_runtime_topics_are_read_only_and_the_distance_can_change(ctx):
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE + [
        Parameter('neighbors.odom_topics', value=[NB])])
    try:
        res = node.set_parameters([Parameter('neighbors.odom_topics',
                                             value=['/quad3/odom'])])[0]
        assert not res.successful and 'neighbors.odom_topics' in res.reason
        assert 'restart the node' in res.reason and '\n' not in res.reason
        assert list(node.get_parameter('neighbors.odom_topics').value) == [NB]
        res = node.set_parameters([Parameter('neighbors.wrench_topics',
                                             value=[NB_WRENCH])])[0]
        assert not res.successful and 'restart the node' in res.reason
        # a wrong type is refused in our words, naming the parameter
        res = node.set_parameters([Parameter('neighbors.wrench_topics', value=[1, 2])])[0]
        assert not res.successful
        assert 'parameter neighbors.wrench_topics: expected a list of strings' in res.reason
        # the same lists again (a parameter dump loaded back) are no change
        assert node.set_parameters([Parameter('neighbors.odom_topics', value=[NB])])[0] \
            .successful
        assert node.set_parameters([Parameter('neighbors.wrench_topics', value=[])])[0] \
            .successful
        # the distance, timeout and share take effect: a new filter
        old = node._filter
        res = node.set_parameters([Parameter('neighbors.separation_m', value=1.5),
                                   Parameter('neighbors.timeout_s', value=0.2),
                                   Parameter('neighbors.share', value=1.0)])
        assert all(r.successful for r in res)
        cfg = node._filter.config.neighbors
        assert node._filter is not old
        assert (cfg.count, cfg.separation_m, cfg.timeout_s, cfg.share) == (1, 1.5, 0.2, 1.0)
        res = node.set_parameters([Parameter('neighbors.separation_m', value=0.0)])[0]
        assert not res.successful and 'neighbors.separation_m' in res.reason
        assert node._filter.config.neighbors.separation_m == 1.5
        assert node.get_parameter('neighbors.separation_m').value == 1.5
        assert node.counts['param_rejected'] == 4
    finally:
        node.destroy_node()


def test_a_neighbors_age_is_measured_to_this_vehicles_state():
    nb = NeighborTrack(0, NB)
    assert nb.state(10**9, 0.5, VehicleParams(), False) is None
    nb.x, nb.stamp = _state((1.0, 0.0, 4.0), (-1.0, 0.0, 0.0)), 1_000_000_000
    s = nb.state(1_300_000_000, 0.5, VehicleParams(), False)
    assert s.age_s == pytest.approx(0.3) and nb.classify(0.5) == 'fresh'
    assert nb.state(1_600_000_000, 0.5, VehicleParams(), False).age_s == pytest.approx(0.6)
    assert nb.classify(0.5) == 'stale'
    # a neighbour stamped after this vehicle's state: age 0, not negative
    assert nb.state(900_000_000, 0.5, VehicleParams(), False).age_s == 0.0
    assert nb.ahead_s == pytest.approx(0.1)
    # with a wrench topic: its command is used while recent
    nb = NeighborTrack(0, NB, NB_WRENCH)
    nb.x, nb.stamp = _state((1.0, 0.0, 4.0)), 10**9
    assert nb.state(10**9, 0.5, VehicleParams(), True).acceleration_mps2 == (0.0, 0.0, 0.0)
    assert nb.wrench == 'missing'
    nb.u, nb.u_stamp = np.array([HOVER + 3.0, 0.0, 0.0, 0.0]), 10**9
    s = nb.state(10**9, 0.5, VehicleParams(), True)
    assert nb.wrench == 'fresh' and s.acceleration_mps2[2] == pytest.approx(2.0)
    s = nb.state(2 * 10**9, 0.5, VehicleParams(), True)
    assert nb.wrench == 'stale' and s.acceleration_mps2 == (0.0, 0.0, 0.0)


# -- the barrier through the node --------------------------------------------

def test_a_close_neighbor_makes_the_filter_act(ctx):
    """
    1.2 m apart, closing at 1 m/s, separation 1: the command is not the nominal.

    Before the neighbour is heard of the same state passes (its rows are
    open, 'unknown'); with its odometry the filter brakes away from it
    (pitches back: tau_y < 0 for a neighbour ahead in +x) and names it.
    """
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB])]},
              extra_odom=[NB])
    try:
        x = _state((0.0, 0.0, 4.0), (0.5, 0.0, 0.0))
        hover = [HOVER, 0.0, 0.0, 0.0]
        out = g.step({'/quad1': x}, {'/quad1': hover}, 1_000_000)['/quad1']
        assert np.array_equal(out, hover)
        g.spin_until(lambda: len(g.status['/quad1']) >= 1)
        assert _values(g.status['/quad1'][-1].status[0])['neighbors'] == 'unknown'
        xj = _state((1.2, 0.0, 4.0), (-0.5, 0.0, 0.0))
        out = g.step({'/quad1': x}, {'/quad1': hover}, 2_000_000, neighbors=[(NB, xj)])['/quad1']
        assert not np.allclose(out, hover, atol=1e-3)
        assert out[2] < -1e-3                              # pitch back, away from it
        g.spin_until(lambda: len(g.status['/quad1']) >= 2)
        st = g.status['/quad1'][-1].status[0]
        vals = _values(st)
        assert vals['neighbors'] == 'fresh'
        assert 'neighbor_0' in vals['active_faces'].split()
        assert st.message in ('active', 'relaxed')
        d = g.diagnostics('/quad1', cond=lambda v: v['neighbors'] == 'fresh')
        v = _values(d)
        assert v['neighbor_0_topic'] == NB and v['neighbor_0_status'] == 'fresh'
        assert float(v['neighbor_0_distance_m']) == pytest.approx(1.2, abs=1e-6)
        assert float(v['neighbor_0_age_s']) == 0.0
    finally:
        g.close()


def _line(a, b, duration_s):
    """Return the path from a to b (3 each, m) in duration_s at constant speed, then hold."""
    return WaypointReference((*a, *b), float(np.linalg.norm(np.subtract(b, a))) / duration_s)


def test_two_filter_nodes_flying_head_on_keep_their_separation(ctx):
    """
    Two vehicles, each with its cbf_filter node, fly at each other; both keep D.

    Each node hears the other's odometry (share 0.5: both filter); the
    nominal controllers (PD on straight lines through each other) alone
    pass 0.1 m apart (the control, flown without the nodes). Rotor-level
    vehicles at 100 Hz, 6 s: they go round each other to their goals.
    """
    D = 1.0
    refs = {'/quad1': _line((-2.5, 0.05, 3.0), (2.5, 0.05, 3.0), 5.0),
            '/quad2': _line((2.5, -0.05, 3.0), (-2.5, -0.05, 3.0), 5.0)}
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=['/quad2/odom'])],
                    '/quad2': [Parameter('neighbors.odom_topics', value=['/quad1/odom'])]})
    try:
        veh = VehicleParams()
        ctl = {ns: PDTracker(r) for ns, r in refs.items()}
        plants = {ns: Plant(veh, 'rotors', 0.001) for ns in refs}
        xs = {ns: _state(r(0.0)[0]) for ns, r in refs.items()}
        least, acted = math.inf, 0
        for k in range(1, 601):
            t_ns = k * 10_000_000
            u0 = {ns: ctl[ns](t_ns * 1e-9, xs[ns]) for ns in refs}
            u = g.step(xs, u0, t_ns)
            acted += sum(not np.allclose(u[ns], u0[ns]) for ns in refs)
            xs = {ns: plants[ns].advance(xs[ns], u[ns], 10) for ns in refs}
            least = min(least, float(np.linalg.norm(xs['/quad1'][0:3] - xs['/quad2'][0:3])))
        assert least >= D - 1e-2, least
        assert acted > 20
        for ns, node in g.filters.items():
            assert node.counts['fallback'] == 0 and node.counts['stale'] == 0
            assert [nb.status for nb in node._neighbors] == ['fresh']
        # they got past each other (the nominal's lines cross at t = 2.5 s)
        for ns, r in refs.items():
            assert np.linalg.norm(xs[ns][0:3] - r.waypoints_m[3:6]) < 0.5
    finally:
        g.close()
    # the control: the nominal alone
    xs = {ns: _state(r(0.0)[0]) for ns, r in refs.items()}
    least_nominal = math.inf
    for k in range(1, 601):
        xs = {ns: plants[ns].advance(xs[ns], ctl[ns](k * 0.01, xs[ns]), 10) for ns in refs}
        least_nominal = min(least_nominal,
                            float(np.linalg.norm(xs['/quad1'][0:3] - xs['/quad2'][0:3])))
    assert least_nominal < 0.3


# -- a neighbour lost ----------------------------------------------------------

def test_a_nan_or_foreign_frame_neighbor_odometry_is_rejected_and_counted(ctx):
    # /diagnostics by hand: the rejections are counted in one window
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB]),
                               Parameter('diagnostics_period_s', value=600.0)]},
              extra_odom=[NB])
    try:
        node = g.filters['/quad1']
        x = _state((0.0, 0.0, 4.0))
        xj = _state((3.0, 0.0, 4.0))
        hover = [HOVER, 0.0, 0.0, 0.0]
        g.step({'/quad1': x}, {'/quad1': hover}, 1_000_000, neighbors=[(NB, xj)])
        nb = node._neighbors[0]
        assert nb.stamp == 1_000_000 and nb.status == 'fresh'
        bad = _odom(_state((0.5, 0.0, 4.0)), 2_000_000)
        bad.pose.pose.position.y = float('inf')
        g.odom_pub[NB].publish(bad)
        g.odom_pub[NB].publish(_odom(_state((0.5, 0.0, 4.0)), 2_000_000, frame='map'))
        nan = _odom(_state((0.5, 0.0, 4.0)), 2_000_000)
        nan.twist.twist.linear.x = float('nan')
        g.odom_pub[NB].publish(nan)
        g.odom_pub[NB].publish(_odom(_state((0.5, 0.0, 4.0)), 500_000))    # backwards
        g.spin_until(lambda: sum(nb.rejected.values()) == 4)
        assert nb.rejected == {'invalid': 2, 'frame': 1, 'stamp': 1, 'wrench': 0}
        # the last valid state is kept: 3 m away, not the rejected 0.5 m
        assert np.array_equal(nb.x, xj) and nb.stamp == 1_000_000
        n = len(g.diags)
        g.step({'/quad1': x}, {'/quad1': hover}, 2_000_000)
        node._publish_diagnostics()
        d = g.diagnostics('/quad1', after=n,
                          cond=lambda v: v['neighbor_0_rejected_invalid'] == '2')
        v = _values(d)
        assert d.level == WARN
        assert f'rejected 4 messages from {NB}' in d.message
        assert v['neighbor_0_rejected_frame'] == '1'
        assert v['neighbor_0_rejected_stamp'] == '1'
        assert v['neighbor_0_status'] == 'fresh'
        assert float(v['neighbor_0_distance_m']) == pytest.approx(3.0)
        assert float(v['neighbor_0_age_s']) == pytest.approx(0.001)
    finally:
        g.close()


def test_a_silent_neighbor_is_an_error_in_diagnostics(ctx):
    """Never heard from: its rows open, ERROR in /diagnostics, the node still filters."""
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB, '/quad3/odom'])]},
              extra_odom=['/quad3/odom'])
    try:
        x = _state((0.0, 0.0, 4.0))
        hover = [HOVER, 0.0, 0.0, 0.0]
        for k in range(1, 4):
            out = g.step({'/quad1': x}, {'/quad1': hover}, k * 10_000_000,
                         neighbors=[('/quad3/odom', _state((5.0, 0.0, 4.0)))])['/quad1']
            assert np.array_equal(out, hover)
        g.spin_until(lambda: len(g.status['/quad1']) >= 3)
        assert _values(g.status['/quad1'][-1].status[0])['neighbors'] == 'unknown,fresh'
        d = g.diagnostics('/quad1', cond=lambda v: v['neighbors'] == 'unknown,fresh')
        v = _values(d)
        assert d.level == ERROR
        assert f'no odometry from {NB}: separation not enforced' in d.message
        assert '/quad3/odom' not in d.message
        assert v['neighbor_0_status'] == 'unknown' and v['neighbor_0_age_s'] == 'nan'
        assert v['neighbor_1_status'] == 'fresh'
        assert float(v['neighbor_1_distance_m']) == pytest.approx(5.0)
        assert g.filters['/quad1'].counts['pass_through'] == 3
        # before any command too: silent from the start is an ERROR
    finally:
        g.close()


def test_a_silent_neighbor_is_an_error_before_any_command(ctx):
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB])]})
    try:
        d = g.diagnostics('/quad1')
        assert d.level == ERROR
        assert f'no odometry from {NB}: separation not enforced' in d.message
        assert _values(d)['neighbor_0_status'] == 'unknown'
    finally:
        g.close()


def test_a_neighbor_that_stops_publishing_goes_stale(ctx):
    """
    Its odometry stops at 0.1 s; from 0.56 s (timeout 0.45 s) it is stale.

    The filter then keeps clear of a ball growing at its last speed:
    /diagnostics WARN with its topic and age, cbf_status 'stale'.
    """
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB]),
                               Parameter('neighbors.timeout_s', value=0.45)]},
              extra_odom=[NB])
    try:
        x = _state((0.0, 0.0, 4.0))
        hover = [HOVER, 0.0, 0.0, 0.0]
        xj = _state((4.0, 0.0, 4.0), (-0.5, 0.0, 0.0))
        for k in range(1, 11):                    # 0.01 .. 0.1 s: heard
            g.step({'/quad1': x}, {'/quad1': hover}, k * 10_000_000, neighbors=[(NB, xj)])
        nb = g.filters['/quad1']._neighbors[0]
        assert nb.status == 'fresh'
        for k in range(11, 71):                   # to 0.7 s: silent
            g.step({'/quad1': x}, {'/quad1': hover}, k * 10_000_000)
        assert nb.status == 'stale' and nb.age_s == pytest.approx(0.6)
        g.spin_until(lambda: len(g.status['/quad1']) >= 70)
        seen = [_values(m.status[0])['neighbors'] for m in g.status['/quad1']]
        # fresh up to 0.55 s (age <= 0.45 s), stale after
        assert seen[:55] == ['fresh'] * 55 and seen[55:] == ['stale'] * 15
        n = len(g.diags)
        d = g.diagnostics('/quad1', after=n, cond=lambda v: v['neighbors'] == 'stale')
        v = _values(d)
        assert d.level == WARN
        assert f'odometry from {NB} is 0.60 s old' in d.message
        assert float(v['neighbor_0_age_s']) == pytest.approx(0.6)
        # and back: its odometry again makes it fresh
        g.step({'/quad1': x}, {'/quad1': hover}, 71 * 10_000_000,
               neighbors=[(NB, _state((3.7, 0.0, 4.0), (-0.5, 0.0, 0.0)))])
        assert nb.status == 'fresh'
    finally:
        g.close()


def test_a_missing_neighbor_command_is_noted_and_constant_velocity_assumed(ctx):
    """With share 1 and a wrench topic: its command used while recent, else a WARN."""
    g = Graph(ctx, {'/quad1': [Parameter('neighbors.odom_topics', value=[NB]),
                               Parameter('neighbors.wrench_topics', value=[NB_WRENCH]),
                               Parameter('neighbors.share', value=1.0)]},
              extra_odom=[NB])
    try:
        node = g.filters['/quad1']
        x = _state((0.0, 0.0, 4.0))
        hover = [HOVER, 0.0, 0.0, 0.0]
        xj = _state((4.0, 0.0, 4.0))
        g.step({'/quad1': x}, {'/quad1': hover}, 10_000_000, neighbors=[(NB, xj)])
        nb = node._neighbors[0]
        assert nb.wrench == 'missing'
        d = g.diagnostics('/quad1', cond=lambda v: (v['neighbor_0_wrench'] == 'missing'
                                                    and v['neighbor_0_status'] == 'fresh'))
        assert d.level == WARN, d.message
        assert f'no recent command on {NB_WRENCH} (missing)' in d.message
        g.publish_wrench(NB_WRENCH, [HOVER + 3.0, 0.0, 0.0, 0.0], 20_000_000)
        g.spin_until(lambda: nb.u is not None)
        g.step({'/quad1': x}, {'/quad1': hover}, 20_000_000, neighbors=[(NB, xj)])
        assert nb.wrench == 'fresh'
        n = len(g.diags)
        d = g.diagnostics('/quad1', after=n, cond=lambda v: v['neighbor_0_wrench'] == 'fresh')
        assert d.level == OK, d.message
        # a NaN command is rejected and counted; the last valid one stays
        g.publish_wrench(NB_WRENCH, [float('nan'), 0.0, 0.0, 0.0], 30_000_000)
        g.spin_until(lambda: nb.rejected['wrench'] == 1)
        assert nb.u[0] == HOVER + 3.0
        # older than neighbors.timeout_s: stale, not used
        g.step({'/quad1': x}, {'/quad1': hover}, 600_000_000,
               neighbors=[(NB, xj)])
        assert nb.wrench == 'stale'
    finally:
        g.close()
