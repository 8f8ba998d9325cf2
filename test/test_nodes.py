"""In-process node tests: the cbf_filter node spun beside a test node."""

import math
import os

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import WrenchStamped  # noqa: E402, I100
from nav_msgs.msg import Odometry  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import FilterConfig  # noqa: E402
from quad_cbf_ros.core.model.dynamics import State  # noqa: E402
from quad_cbf_ros.core.model.rotation import quaternion_from_euler  # noqa: E402
from quad_cbf_ros.nodes import cbf_filter_node  # noqa: E402
from quad_cbf_ros.nodes.common import (InputRejected, ns_to_stamp, odometry_to_state,  # noqa: E402
                                       ParameterError, state_to_odometry)
from rcl_interfaces.msg import SetParametersResult  # noqa: E402, F401
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

HOVER = 1.5 * 9.81
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the fence every test node is given (the node refuses to start without one)
FENCE = [Parameter('safe_box.min', value=[-1.0, -1.0, 2.0]),
         Parameter('safe_box.max', value=[1.0, 1.0, 6.0])]
#: a convex pentagon, clockwise, and a keep-out sphere and pillar
PENTAGON = [0.0, 2.0, 2.0, 0.5, 1.2, -1.8, -1.2, -1.8, -2.0, 0.5]
SPHERES = [0.5, 0.0, 3.0, 0.3]
CYLINDERS = [-0.8, 0.4, 0.25]


def fenced(*overrides):
    """Return the test fence followed by ``overrides`` (which win)."""
    return FENCE + list(overrides)


@pytest.fixture
def ctx():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


class Harness:
    """A filter node plus a test node that feeds it and listens."""

    def __init__(self, context, overrides=()):
        self.context = context
        # hand-made states, no force to expect: the observer starts without
        # the start-up bound (which would tighten the first second's rows)
        overrides = fenced(Parameter('disturbance.initial_bound_n', value=0.0), *overrides)
        self.filter = cbf_filter_node.make_node(
            context=context, parameter_overrides=overrides)
        self.io = rclpy.create_node('filter_test_io', context=context)
        self.odom_pub = self.io.create_publisher(Odometry, 'odom', 10)
        self.cmd_pub = self.io.create_publisher(WrenchStamped, 'wrench_nominal', 10)
        self.safe = []
        self.io.create_subscription(WrenchStamped, 'wrench_safe',
                                    self.safe.append, 10)
        self.ex = SingleThreadedExecutor(context=context)
        self.ex.add_node(self.filter)
        self.ex.add_node(self.io)
        self.spin_until(lambda: (self.io.count_subscribers('odom') >= 1
                                 and self.io.count_publishers('wrench_safe') >= 1))
        self.spin(0.2)

    def spin(self, seconds):
        end = self._now() + seconds
        while self._now() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def spin_until(self, cond, timeout=5.0):
        end = self._now() + timeout
        while not cond():
            assert self._now() < end, 'timed out'
            self.ex.spin_once(timeout_sec=0.01)

    @staticmethod
    def _now():
        import time
        return time.monotonic()

    def odom(self, state, t_ns, frame='world', child='base_link'):
        m = Odometry()
        ns_to_stamp(t_ns, m.header.stamp)
        m.header.frame_id = frame
        m.child_frame_id = child
        state_to_odometry(state.to_array() if hasattr(state, 'to_array') else state, m)
        return m

    def command(self, u, t_ns, frame='base_link'):
        m = WrenchStamped()
        ns_to_stamp(t_ns, m.header.stamp)
        m.header.frame_id = frame
        m.wrench.force.z = float(u[0])
        m.wrench.torque.x, m.wrench.torque.y, m.wrench.torque.z = (float(v) for v in u[1:])
        return m

    def step(self, state, u, t_ns, expect=True):
        """Publish odom and a command stamped t_ns; return the answer or None."""
        n = len(self.safe)
        self.odom_pub.publish(self.odom(state, t_ns))
        self.cmd_pub.publish(self.command(u, t_ns))
        if expect:
            self.spin_until(lambda: len(self.safe) > n)
            return self.safe[-1]
        self.spin(0.3)
        return self.safe[-1] if len(self.safe) > n else None

    def close(self):
        self.ex.shutdown()
        self.filter.destroy_node()
        self.io.destroy_node()


def as_u(msg):
    w = msg.wrench
    return np.array([w.force.z, w.torque.x, w.torque.y, w.torque.z])


def test_odometry_conversion_rotates_body_velocity_to_world():
    s = State.from_euler((0.1, 0.2, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, math.pi / 2))
    m = Odometry()
    state_to_odometry(s.to_array(), m)
    m.twist.twist.linear.x = 1.0          # body x: forward
    m.twist.twist.linear.y = 0.0
    m.twist.twist.linear.z = 0.0
    x = odometry_to_state(m)
    assert np.allclose(x[3:6], [0.0, 1.0, 0.0], atol=1e-12)   # yawed 90 deg: +y
    m.pose.pose.orientation.w = 2.0
    with pytest.raises(InputRejected, match='norm'):
        odometry_to_state(m)


def test_stamp_and_frame_are_carried_and_a_safe_command_passes(ctx):
    h = Harness(ctx)
    try:
        u = [HOVER, 0.01, -0.02, 0.001]
        out = h.step(State(position_m=(0, 0, 4)), u, 123_456_789)
        assert (out.header.stamp.sec, out.header.stamp.nanosec) == (0, 123_456_789)
        assert out.header.frame_id == 'base_link'
        assert np.array_equal(as_u(out), u)
        assert out.wrench.force.x == 0.0 and out.wrench.force.y == 0.0
    finally:
        h.close()


def test_filter_uses_the_world_velocity_of_a_rotated_vehicle(ctx):
    """Yawed 90 deg, body-x velocity points at the +y wall: the filter must act."""
    h = Harness(ctx)
    try:
        q = quaternion_from_euler(0.0, 0.0, math.pi / 2)
        x = State(position_m=(0.0, 0.8, 4.0), quaternion_xyzw=tuple(q)).to_array()
        m = h.odom(x, 1_000_000)
        m.twist.twist.linear.x = 0.6      # body forward = world +y, toward y_max
        n = len(h.safe)
        h.odom_pub.publish(m)
        h.cmd_pub.publish(h.command([HOVER, 0.0, 0.0, 0.0], 1_000_000))
        h.spin_until(lambda: len(h.safe) > n)
        assert h.filter.counts['pass_through'] == 0
        # the same motion along body y (world -x, far from any wall) passes
        m.header.stamp.nanosec = 2_000_000
        m.twist.twist.linear.x, m.twist.twist.linear.y = 0.0, 0.05
        h.odom_pub.publish(m)
        h.cmd_pub.publish(h.command([HOVER, 0.0, 0.0, 0.0], 2_000_000))
        h.spin_until(lambda: len(h.safe) > n + 1)
        assert h.filter.counts['pass_through'] == 1
    finally:
        h.close()


def test_climbing_into_the_ceiling_is_filtered(ctx):
    h = Harness(ctx)
    try:
        x = State(position_m=(0, 0, 5.9), velocity_mps=(0, 0, 0.4))
        out = h.step(x, [30.0, 0.0, 0.0, 0.0], 5_000_000)
        assert as_u(out)[0] < HOVER
        assert h.filter.counts['active'] + h.filter.counts['relaxed'] == 1
    finally:
        h.close()


BAD_PARAMETERS = [
    ('vehicle.mass', -1.0, 'vehicle.mass'),
    ('vehicle.mass', 0.0, 'vehicle.mass'),
    ('vehicle.mass', 'heavy', 'vehicle.mass'),
    ('safe_box.min', [2.0, -1.0, 2.0], 'safe_box'),
    ('safe_box.max', [1.0, 1.0], 'safe_box.max'),
    ('gains.p_z', [1.0, 5.0, -10.0, 10.0], 'gains.p_z'),
    ('gains.p_xy', [1.0, 4.0, 5.0], 'gains.p_xy'),
    ('limits.u_min', [0.0, 6.0, -5.13, -0.024], 'limits.u_min[1]'),
    ('weights', [1.0, 0.0, 1.0, 1.0], 'weights'),
    ('solver', 'cvxpy', 'solver'),
    ('state_timeout_s', 0.0, 'state_timeout_s'),
    ('enabled', 'yes', 'enabled'),
    ('stale_fallback', 'pray', 'stale_fallback'),
    ('on_command_timeout', 'panic', 'on_command_timeout'),
    ('command_timeout_s', -1.0, 'command_timeout_s'),
    ('startup_subscribers', -1, 'startup_subscribers'),
    # the fence beyond the box: the core's one line, under the parameter's name
    ('geofence.polygon_xy_m', [0.0, 0.0, 2.0, 0.0, 1.0, 0.5, 2.0, 2.0, 0.0, 2.0],
     'geofence.polygon_xy_m: expected a convex polygon'),
    ('geofence.polygon_xy_m', [0.0, 2.0, 1.2, -1.8, -2.0, 0.5, 2.0, 0.5, -1.2, -1.8],
     'geofence.polygon_xy_m: expected a simple polygon'),
    ('geofence.polygon_xy_m', [0.0, 0.0, 1.0, 1.0, 2.0, 2.0],
     'geofence.polygon_xy_m: expected a polygon of non-zero area'),
    ('geofence.polygon_xy_m', [0.0, 0.0, 1.0, 0.0], 'geofence.polygon_xy_m: expected at least 3'),
    ('geofence.polygon_xy_m', [0.0, 0.0, 1.0, 0.0, 1.0],
     'geofence.polygon_xy_m: expected a multiple of 2'),
    ('geofence.z_max_m', 1.0, 'geofence.z_max_m: expected a ceiling above the floor'),
    ('geofence.touchdown_speed_mps', 0.0, 'geofence.touchdown_speed_mps'),
    ('geofence.floor_auto_enable', 'yes', 'geofence.floor_auto_enable'),
    ('geofence.land', 1, 'geofence.land'),
    ('obstacles.spheres_m', [0.0, 0.0, 3.0], 'obstacles.spheres_m: expected a multiple of 4'),
    ('obstacles.spheres_m', [0.0, 0.0, 3.0, -0.5], 'obstacles.spheres_m: expected a radius > 0'),
    ('obstacles.cylinders_m', [0.0, 0.0, 0.5, 1.0],
     'obstacles.cylinders_m: expected a multiple of 3'),
    ('vehicle.radius_m', -0.1, 'vehicle.radius_m: expected a value >= 0'),
    ('vehicle.radius_m', 5.0, 'vehicle.radius_m: a radius plus margin'),
    ('gatekeeper', 'yes', 'gatekeeper'),
    ('rate_limit_rps', -2.0, "rate_limit_rps: expected -1 (the input model's default)"),
]


@pytest.mark.parametrize('name, value, needle',
                         BAD_PARAMETERS + [
                             ('not_a_parameter', 1.0, 'not_a_parameter'),
                             ('geofence.polygon_xy_m', 'square',
                              'geofence.polygon_xy_m: expected a list of numbers'),
                             ('obstacles.spheres_m', [True, False],
                              'obstacles.spheres_m: expected a list of numbers')])
def test_bad_parameters_refuse_start(ctx, name, value, needle):
    with pytest.raises(ParameterError) as err:
        cbf_filter_node.make_node(context=ctx,
                                  parameter_overrides=fenced(Parameter(name, value=value)))
    text = str(err.value)
    assert needle in text
    assert '\n' not in text          # one clear line


@pytest.mark.parametrize('others, needle', [
    ([Parameter('predictive_recovery', value=False)],
     'gatekeeper: needs recovery backup and predictive_recovery true'),
    ([Parameter('obstacles.spheres_m', value=[1.0, 1.0, 2.0, 0.3])],
     'gatekeeper: needs the box fence'),
])
def test_a_gatekeeper_without_what_it_needs_refuses_start(ctx, others, needle):
    with pytest.raises(ParameterError) as err:
        cbf_filter_node.make_node(context=ctx, parameter_overrides=fenced(
            Parameter('gatekeeper', value=True), *others))
    assert f'parameter {needle}' in str(err.value)


@pytest.mark.parametrize('overrides, omega_max', [
    ([], 10.0),                                                  # -1: rotors
    ([Parameter('limits.input_model', value='box')], None),      # -1: box
    ([Parameter('rate_limit_rps', value=0.0)], None),
    ([Parameter('rate_limit_rps', value=12.5),
      Parameter('limits.input_model', value='box')], 12.5),
])
def test_the_rate_barrier_parameter_follows_the_input_model(ctx, overrides, omega_max):
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=fenced(*overrides))
    try:
        rate = node._filter._rate
        assert (rate.omega_max if rate is not None else None) == omega_max
    finally:
        node.destroy_node()


@pytest.mark.parametrize('name, value, needle', BAD_PARAMETERS)
def test_bad_runtime_set_is_rejected_and_the_old_value_stays(ctx, name, value, needle):
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE)
    try:
        old = node.get_parameter(name).value
        res = node.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful
        assert needle in res.reason and '\n' not in res.reason
        assert node.get_parameter(name).value == old
        assert node.counts['param_rejected'] == 1
    finally:
        node.destroy_node()


def test_undeclared_runtime_parameter_is_rejected(ctx):
    from rclpy.exceptions import ParameterNotDeclaredException
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE)
    try:
        with pytest.raises(ParameterNotDeclaredException):
            node.set_parameters([Parameter('safe_box.mid', value=[0.0, 0.0, 0.0])])
    finally:
        node.destroy_node()


@pytest.mark.parametrize('line, needle', [
    ('vehicle.mass: -1.5', 'vehicle.mass'),
    ('safe_box.min: [1.0, -1.0, 2.0]', 'safe_box'),
    ('gains.p_xy: [1.0, 4.0, 5.0]', 'gains.p_xy'),
    ("weights: ['a', 1.0, 1.0, 1.0]", 'weights'),
    ('limits.u_max: [39.0, 5.13, -6.0, 0.024]', 'limits.u_min[2]'),
    ('gains.p_z: [1.0, 0.0, 10.0, 10.0]', 'gains.p_z'),
    ('safe_box.centre: [0.0, 0.0, 4.0]', 'safe_box.centre'),
])
def test_a_bad_parameter_file_stops_the_node_with_one_line(tmp_path, line, needle):
    import subprocess
    import sys
    key = line.split(':')[0]
    text = open(os.path.join(ROOT, 'config', 'cbf_filter.yaml'), encoding='utf-8').read()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith(key + ':')]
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


def test_the_disturbance_estimate_is_reported(ctx):
    """
    Report the force that holds up a vehicle commanded zero thrust.

    The vehicle stays at rest with zero thrust: something holds it up with
    m G. The observer finds that force, cbf_status and /diagnostics report
    it with its bound and the tightening in force.
    """
    from diagnostic_msgs.msg import DiagnosticArray
    h = Harness(ctx, [Parameter('diagnostics_period_s', value=0.2)])
    status, diags = [], []
    h.io.create_subscription(DiagnosticArray, 'cbf_status', status.append, 50)
    h.io.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    try:
        x = State(position_m=(0.0, 0.0, 4.0))
        for k in range(1, 301):            # 3 s at 100 Hz
            h.step(x, [0.0, 0.0, 0.0, 0.0], k * 10_000_000)
        h.spin_until(lambda: len(diags) > 0 and len(status) >= 300)
        vals = {kv.key: kv.value for kv in status[-1].status[0].values}
        d = [float(v) for v in vals['disturbance_n'].split()]
        assert d == pytest.approx([0.0, 0.0, HOVER], abs=0.05)
        bound = [float(v) for v in vals['disturbance_bound_n'].split()]
        # decayed from the start-up bound to the rate bound's b_d / L
        cfg = FilterConfig()
        floor = cfg.disturbance_rate_bound_nps / cfg.disturbance_bandwidth_rps
        assert all(floor - 1e-3 <= b < floor + 0.1 for b in bound), bound  # 4 digits
        assert float(vals['tightening_m']) >= 0.0
        h.spin(0.5)
        dv = {kv.key: kv.value for kv in diags[-1].status[0].values}
        assert [float(v) for v in dv['disturbance_n'].split()] == pytest.approx(
            [0.0, 0.0, HOVER], abs=0.05)
        assert dv['count_disturbance_beyond_authority'] == '0'
    finally:
        h.close()


def test_diagnostic_levels():
    from quad_cbf_ros.nodes.cbf_filter_node import diagnostic_level
    base = dict.fromkeys(('fallback', 'stale', 'no_command', 'relaxed',
                          'outside_safe_set', 'rejected_odom', 'rejected_command'), 0)
    assert diagnostic_level(dict(base, commands=10), True)[0] == 0
    assert diagnostic_level(dict(base, commands=10, relaxed=1), True)[0] == 1
    assert diagnostic_level(dict(base, commands=10, outside_safe_set=3), True)[0] == 1
    assert diagnostic_level(dict(base, commands=10, stale=1), True)[0] == 2
    assert diagnostic_level(dict(base, commands=0), True)[0] == 1
    assert diagnostic_level(dict(base, commands=10), False)[0] == 1


def test_runtime_set_is_validated_and_a_new_box_takes_effect(ctx):
    h = Harness(ctx)
    try:
        node = h.filter
        res = node.set_parameters([Parameter('vehicle.mass', value=-2.0)])[0]
        assert not res.successful and 'vehicle.mass' in res.reason
        assert node.get_parameter('vehicle.mass').value == 1.5
        res = node.set_parameters([Parameter('safe_box.max', value=[1.0, 1.0])])[0]
        assert not res.successful and 'safe_box.max' in res.reason
        x = State(position_m=(0, 0, 4.5))
        assert np.array_equal(as_u(h.step(x, [HOVER, 0, 0, 0], 1_000_000)),
                              [HOVER, 0, 0, 0])
        res = node.set_parameters([Parameter('safe_box.max', value=[1.0, 1.0, 4.6])])[0]
        assert res.successful
        out = h.step(x, [HOVER + 3.0, 0, 0, 0], 2_000_000)
        assert as_u(out)[0] < HOVER + 3.0          # the new ceiling is enforced
        assert node.counts['param_rejected'] == 2
    finally:
        h.close()


def test_nan_and_malformed_inputs_are_rejected_never_published(ctx):
    # a long diagnostics period: the window checked below is not reset meanwhile
    h = Harness(ctx, [Parameter('diagnostics_period_s', value=600.0)])
    try:
        good = State(position_m=(0, 0, 4))
        h.step(good, [HOVER, 0, 0, 0], 1_000_000)
        bad = h.odom(good, 2_000_000)
        bad.pose.pose.position.x = float('nan')
        h.odom_pub.publish(bad)
        h.spin(0.2)
        assert h.filter.counts['rejected_odom'] == 1
        nan_cmd = h.command([float('nan'), 0, 0, 0], 2_000_000)
        h.cmd_pub.publish(nan_cmd)
        side = h.command([HOVER, 0, 0, 0], 2_000_000)
        side.wrench.force.x = 1.0
        h.cmd_pub.publish(side)
        wrong = h.command([HOVER, 0, 0, 0], 2_000_000, frame='map')
        h.cmd_pub.publish(wrong)
        h.spin(0.3)
        assert h.filter.counts['rejected_command'] == 3
        h.odom_pub.publish(h.odom(good, 3_000_000, frame='map'))
        h.spin(0.2)
        assert h.filter.counts['rejected_odom'] == 2
        # rejections raise the level of the next /diagnostics (WARN)
        level, text = cbf_filter_node.diagnostic_level(h.filter._window, True)
        assert level == 1 and 'rejected 2 odometry and 3 command' in text
        for m in h.safe:
            assert all(math.isfinite(v) for v in as_u(m))
        assert len(h.safe) == 1
    finally:
        h.close()


def test_a_command_ahead_of_its_odometry_waits_for_it_even_the_first(ctx):
    """
    A command whose odometry is still on the way is answered with that odometry.

    Also the first command of a run, before any odometry at all (a lockstep
    controller can hear tick 0 before the filter does): it must not become
    a stale-state fallback while its state is in flight.
    """
    h = Harness(ctx, overrides=(Parameter('odom_match_timeout_s', value=5.0),))
    try:
        u = [HOVER, 0.01, 0.0, 0.0]
        for t_ns in (1_000_000, 2_000_000):     # the first, then a later one
            n = len(h.safe)
            h.cmd_pub.publish(h.command(u, t_ns))
            h.spin(0.3)
            assert len(h.safe) == n, 'answered before its odometry came'
            h.odom_pub.publish(h.odom(State(position_m=(0, 0, 4)), t_ns))
            h.spin_until(lambda: len(h.safe) > n)
            assert np.array_equal(as_u(h.safe[-1]), u)
        assert h.filter.counts['stale'] == 0
        assert h.filter.counts['unmatched'] == 0
        assert h.filter.counts['pass_through'] == 2
    finally:
        h.close()


def test_no_odometry_gives_the_hover_fallback_and_it_recovers(ctx):
    h = Harness(ctx)
    try:
        n = len(h.safe)
        h.cmd_pub.publish(h.command([30.0, 1.0, 0.0, 0.0], 1_000_000))
        h.spin_until(lambda: len(h.safe) > n)
        assert np.allclose(as_u(h.safe[-1]), [HOVER, 0, 0, 0])
        assert h.filter.counts['stale'] == 1
        # odometry returns: normal filtering, no operator action needed
        u = [HOVER, 0.01, 0.0, 0.0]
        out = h.step(State(position_m=(0, 0, 4)), u, 2_000_000)
        assert np.array_equal(as_u(out), u)
        assert h.filter.counts['pass_through'] == 1
    finally:
        h.close()


def test_stamps_going_backwards_are_rejected(ctx):
    h = Harness(ctx)
    try:
        x = State(position_m=(0, 0, 4))
        h.step(x, [HOVER, 0, 0, 0], 5_000_000)
        n = len(h.safe)
        h.odom_pub.publish(h.odom(x, 4_000_000))
        h.cmd_pub.publish(h.command([HOVER, 0, 0, 0], 4_000_000))
        h.spin(0.3)
        assert h.filter.counts['rejected_odom'] == 1
        assert h.filter.counts['rejected_command'] == 1
        assert len(h.safe) == n
    finally:
        h.close()


def test_free_running_simulator_applies_the_newest_command(ctx):
    """
    quad_sim without lockstep: paced in real time, climbing on the commands.

    At real time (a tick every 5 ms of wall clock) the probe, which shares
    the executor, answers every tick in time even on a loaded machine; at x5
    (1 ms a tick) a busy second core left a fifth of the ticks unanswered.
    """
    pytest.importorskip('pybullet')
    from quad_cbf_ros.nodes import quad_sim_node
    sim = quad_sim_node.make_node(context=ctx, parameter_overrides=[
        Parameter('lockstep', value=False), Parameter('duration_s', value=1.0),
        Parameter('real_time_factor', value=1.0),
        Parameter('initial_command', value=[HOVER, 0.0, 0.0, 0.0]),
        Parameter('initial_state.position_m', value=[0.0, 0.0, 4.0])])
    io = rclpy.create_node('sim_probe', context=ctx)
    odom = []
    cmd = io.create_publisher(WrenchStamped, 'wrench_safe', 10)

    def answer(m):
        odom.append(m)
        w = WrenchStamped()
        w.header = m.header
        w.wrench.force.z = HOVER + 1.5          # 1 m/s^2 upward
        cmd.publish(w)

    io.create_subscription(Odometry, 'odom', answer, 500)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sim)
    ex.add_node(io)
    try:
        import time
        end = time.monotonic() + 10
        while io.count_publishers('odom') < 1 or sim.count_publishers('wrench_safe') < 1:
            assert time.monotonic() < end
            ex.spin_once(timeout_sec=0.05)
        t0 = time.monotonic()
        sim.spin(ex)
        wall = time.monotonic() - t0
        assert sim.counts['odom'] == 200 and sim.counts['misses'] == 0
        assert 0.9 < wall < 5.0       # paced: 1 s of simulation at x1
        quiet = 0
        while quiet < 20:                   # take what is still queued
            n = len(odom)
            ex.spin_once(timeout_sec=0.01)
            quiet = quiet + 1 if len(odom) == n else 0
        z = [m.pose.pose.position.z for m in odom]
        assert len(z) >= 190
        # it climbed on the commands (0.5 m in 1 s if applied from the start)
        assert sim.counts['commands'] >= 150
        assert 4.2 < z[-1] < 4.55
    finally:
        sim.close()
        sim.destroy_node()
        io.destroy_node()


def test_config_file_matches_the_node_defaults():
    import yaml
    from quad_cbf_ros.nodes.param_tables import NODE_PARAMETER_FILES
    root = ROOT
    for fname, (node, table, _) in NODE_PARAMETER_FILES.items():
        with open(os.path.join(root, 'config', fname), encoding='utf-8') as fh:
            data = yaml.safe_load(fh)
        # keyed '/**': the file applies to the node in any namespace
        assert list(data) == ['/**'], fname
        params = data['/**']['ros__parameters']
        assert set(params) == set(table), fname
        for name, (default, _) in table.items():
            assert params[name] == default, (fname, name)


@pytest.mark.parametrize('name', ['spiral', 'barrel_roll', 'barrel_roll_paper'])
def test_the_ros_graph_runs_the_scenarios_own_filter(name):
    """Scenario -> node parameters -> FilterConfig is the identity."""
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.orchestrator import node_parameters
    sc = load_scenario(name)
    values = {k: v for k, (v, _) in cbf_filter_node.PARAMETERS.items()}
    params = node_parameters(sc)['cbf_filter']
    assert set(params) - {'use_sim_time'} <= set(values)
    values.update({k: v for k, v in params.items() if k != 'use_sim_time'})
    cfg, _ = cbf_filter_node.settings_from_parameters(values)
    assert cfg == sc.filter_config


def test_a_node_without_a_fence_refuses_to_start(ctx):
    """The built-in default box is nobody's fence: no start without one."""
    for overrides, got in (([], 'got neither'),
                           ([FENCE[0]], 'got only safe_box.min'),
                           ([Parameter('geofence.polygon_xy_m', value=[])], 'got neither')):
        with pytest.raises(ParameterError) as err:
            cbf_filter_node.make_node(context=ctx, parameter_overrides=overrides)
        text = str(err.value)
        assert '\n' not in text and got in text, text
        for name in ('safe_box.min', 'safe_box.max', 'geofence.polygon_xy_m'):
            assert name in text, text
    # either fence is enough: the box corners, or a polygon alone
    for overrides in (FENCE, [Parameter('geofence.polygon_xy_m', value=PENTAGON)]):
        cbf_filter_node.make_node(context=ctx, parameter_overrides=overrides).destroy_node()


def test_empty_lists_are_double_arrays_at_start_and_at_runtime(ctx):
    from rclpy.parameter import get_parameter_value
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE)
    try:
        for name in cbf_filter_node.DOUBLE_ARRAYS:
            p = node.get_parameter(name)
            assert p.type_ == Parameter.Type.DOUBLE_ARRAY and list(p.value) == [], name
        name = 'geofence.polygon_xy_m'
        # integers (a file without decimals) are taken as doubles
        square = [0, 0, 4, 0, 4, 4, 0, 4]
        assert node.set_parameters([Parameter(name, value=square)])[0].successful
        p = node.get_parameter(name)
        assert p.type_ == Parameter.Type.DOUBLE_ARRAY
        assert list(p.value) == [0.0, 0.0, 4.0, 0.0, 4.0, 4.0, 0.0, 4.0]
        assert node._filter.config.geofence.polygon_xy_m == tuple(float(v) for v in square)
        # every way an empty list arrives: rclpy's inference (bytes), the CLI's
        # '[]' (bool array) and "not set" (which would undeclare the parameter)
        empties = [Parameter(name, value=[]),
                   Parameter.from_parameter_msg(_msg(name, get_parameter_value('[]'))),
                   Parameter(name)]
        for empty in empties:
            assert node.set_parameters([Parameter(name, value=square)])[0].successful
            assert node.set_parameters([empty])[0].successful, empty.type_
            p = node.get_parameter(name)
            assert p.type_ == Parameter.Type.DOUBLE_ARRAY and list(p.value) == []
            assert not node._filter.config.geofence.is_polygon      # the box again
        res = node.set_parameters([Parameter(name, value='square')])[0]
        assert not res.successful and name in res.reason and '\n' not in res.reason
        assert list(node.get_parameter(name).value) == []
    finally:
        node.destroy_node()


def _msg(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    return ParameterMsg(name=name, value=value)


def test_a_polygon_fence_with_obstacles_is_configured_and_kept(ctx):
    node = cbf_filter_node.make_node(context=ctx, parameter_overrides=[
        Parameter('geofence.polygon_xy_m', value=PENTAGON),
        Parameter('geofence.z_min_m', value=1.0), Parameter('geofence.z_max_m', value=5.0),
        Parameter('geofence.ground_z_m', value=0.1),
        Parameter('geofence.touchdown_speed_mps', value=0.3),
        Parameter('geofence.floor_auto_enable', value=False),
        Parameter('obstacles.spheres_m', value=SPHERES),
        Parameter('obstacles.cylinders_m', value=CYLINDERS),
        Parameter('vehicle.radius_m', value=0.2)])
    try:
        cfg = node._filter.config
        g = cfg.geofence
        assert g.polygon_xy_m == tuple(PENTAGON) and (g.z_min_m, g.z_max_m) == (1.0, 5.0)
        assert (g.ground_z_m, g.touchdown_speed_mps, g.floor_auto_enable) == (0.1, 0.3, False)
        assert cfg.obstacles.spheres_m == tuple(SPHERES)
        assert cfg.obstacles.cylinders_m == tuple(CYLINDERS)
        assert cfg.vehicle.radius_m == 0.2
        assert 'polygon of 5 vertices' in cbf_filter_node.describe_fence(cfg)
        # the polygon is the only fence given: removing it would leave the
        # built-in box in force, refused; with both corners in the same set it is taken
        name = 'geofence.polygon_xy_m'
        res = node.set_parameters([Parameter(name, value=[])])[0]
        assert not res.successful and name in res.reason and 'safe_box.max' in res.reason
        assert node._filter.config.geofence.polygon_xy_m == tuple(PENTAGON)
        assert node.counts['param_rejected'] == 1
        res = node.set_parameters_atomically(FENCE + [Parameter(name, value=[])])
        assert res.successful, res.reason
        assert not node._filter.config.geofence.is_polygon
        assert node._filter.config.obstacles.spheres_m == tuple(SPHERES)
        # from now on the box is a fence someone gave
        assert node.set_parameters([Parameter(name, value=PENTAGON)])[0].successful
        assert node.set_parameters([Parameter(name, value=[])])[0].successful
    finally:
        node.destroy_node()


def test_status_and_diagnostics_name_the_fence_mode_and_the_active_constraints(ctx):
    from diagnostic_msgs.msg import DiagnosticArray
    h = Harness(ctx, [Parameter('diagnostics_period_s', value=0.1)])
    status, diags = [], []
    h.io.create_subscription(DiagnosticArray, 'cbf_status', status.append, 50)
    h.io.create_subscription(DiagnosticArray, '/diagnostics', diags.append, 10)
    try:
        h.step(State(position_m=(0.0, 0.0, 4.0)), [HOVER, 0, 0, 0], 1_000_000)
        h.step(State(position_m=(0, 0, 5.9), velocity_mps=(0, 0, 0.4)),
               [30.0, 0.0, 0.0, 0.0], 2_000_000)
        h.spin_until(lambda: len(status) >= 2)
        first, second = ({kv.key: kv.value for kv in m.status[0].values} for m in status[:2])
        assert first['fence_mode'] == second['fence_mode'] == 'fenced'
        assert first['active_faces'] == ''                     # passed through
        assert status[0].status[0].message == 'pass_through'
        assert 'z_max' in second['active_faces'].split()       # climbing into the ceiling
        h.spin_until(lambda: any(
            {kv.key: kv.value for kv in d.status[0].values}.get('active_faces') for d in diags))
        dv = {kv.key: kv.value for kv in diags[-1].status[0].values}
        assert dv['fence_mode'] == 'fenced'
        assert 'z_max' in dv['active_faces'].split()
        assert dv['fence'] == 'box [-1.0, -1.0, 2.0]..[1.0, 1.0, 6.0], 0 spheres, 0 cylinders'
    finally:
        h.close()


def test_landing_is_a_runtime_parameter(ctx):
    """geofence.land hands the floor to the core's landing, or is refused without it."""
    from diagnostic_msgs.msg import DiagnosticArray
    from quad_cbf_ros.core.filter.safety_filter import SafetyFilter
    h = Harness(ctx)
    status = []
    h.io.create_subscription(DiagnosticArray, 'cbf_status', status.append, 50)
    try:
        node = h.filter
        res = node.set_parameters([Parameter('geofence.land', value=True)])[0]
        if not hasattr(SafetyFilter, 'set_landing'):
            assert not res.successful and 'geofence.land' in res.reason
            assert node.get_parameter('geofence.land').value is False
            return
        assert res.successful, res.reason
        x = State(position_m=(0.0, 0.0, 2.5), velocity_mps=(0.0, 0.0, -0.2))
        h.step(x, [HOVER - 1.0, 0, 0, 0], 1_000_000)
        h.spin_until(lambda: len(status) >= 1)
        vals = {kv.key: kv.value for kv in status[-1].status[0].values}
        assert vals['fence_mode'] == 'landing' == node._filter.fence_mode
        # a rebuilt filter (another box) keeps landing
        assert node.set_parameters([Parameter('safe_box.max', value=[1.0, 1.0, 5.0])])[0] \
            .successful
        assert node._filter.fence_mode == 'landing'
        assert node.set_parameters([Parameter('geofence.land', value=False)])[0].successful
        assert node._filter.fence_mode != 'landing'
    finally:
        h.close()


def test_the_scenarios_waypoint_path_reaches_the_pd_tracker_node(tmp_path):
    """Hand the obstacles path through the node's parameter file into the node."""
    from quad_cbf_ros.core.scenarios.controllers import WaypointReference
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.nodes import nominal_nodes
    from quad_cbf_ros.orchestrator import node_parameters, write_parameter_files
    sc = load_scenario('obstacles')
    assert sc.nominal.path is not None
    paths = write_parameter_files(node_parameters(sc), str(tmp_path))
    context = rclpy.Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', paths['pd_tracker']])
    try:
        node = nominal_nodes.make_pd_tracker(context=context)
        try:
            ref = node._controller.reference
            assert isinstance(ref, WaypointReference)
            assert ref == sc.nominal.path
            assert list(node.get_parameter('path.waypoints_m').value) == \
                list(sc.nominal.path.waypoints_m)
            # the node's command is the core's controller's
            x = sc.initial_state.to_array()
            assert np.array_equal(node._controller(3.0, x),
                                  sc.nominal.build(sc.vehicle)(3.0, x))
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_without_a_path_the_pd_tracker_flies_the_spiral(ctx):
    from quad_cbf_ros.core.scenarios.controllers import SpiralReference
    from quad_cbf_ros.nodes import nominal_nodes
    node = nominal_nodes.make_pd_tracker(context=ctx)
    try:
        assert isinstance(node._controller.reference, SpiralReference)
        assert list(node.get_parameter('path.waypoints_m').value) == []
    finally:
        node.destroy_node()


@pytest.mark.parametrize('name, value, needle', [
    ('path.waypoints_m', [0.0, 0.0, 3.0, 1.0], 'path.waypoints_m: expected a flat list'),
    ('path.waypoints_m', [0.0, 0.0, math.inf], 'path.waypoints_m'),
    ('path.speed_mps', 0.0, 'path.speed_mps: expected a value > 0'),
    ('path.speed_mps', 'fast', 'path.speed_mps: expected a number'),
    ('path.yaw_rad', [0.0], 'path.yaw_rad: expected a number'),
])
def test_a_bad_path_refuses_start(ctx, name, value, needle):
    from quad_cbf_ros.nodes import nominal_nodes
    overrides = [Parameter('path.waypoints_m', value=[0.0, 0.0, 3.0, 1.0, 0.0, 3.0]),
                 Parameter(name, value=value)]
    with pytest.raises(ParameterError) as err:
        nominal_nodes.make_pd_tracker(context=ctx, parameter_overrides=overrides)
    assert needle in str(err.value) and '\n' not in str(err.value)


def test_the_orchestrator_gives_the_simulator_the_ground_and_the_land_pause():
    """takeoff_land: ground at 0.2 m, a pause before tick 4000, the filter not landing yet."""
    from dataclasses import replace
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.nodes import quad_sim_node
    from quad_cbf_ros.orchestrator import land_tick, node_parameters, timed_parameter_events
    sc = load_scenario('takeoff_land')
    assert land_tick(sc) == 4000                  # 20 s at 200 Hz, offline's first k
    assert timed_parameter_events(sc) == [(4000, 'cbf_filter', {'geofence.land': True})]
    params = node_parameters(sc)
    sim = params['quad_sim']
    assert sim['ground_contact'] is True and sim['ground_z_m'] == 0.2
    assert sim['pause_at_s'] == [pytest.approx(19.9975)]
    assert params['cbf_filter']['geofence.land'] is False
    values = {k: v for k, (v, _) in quad_sim_node.PARAMETERS.items()}
    values.update(sim)
    s = quad_sim_node.settings_from_parameters(values)
    assert s['ground_z_m'] == 0.2 and s['state'].position_m[2] == 0.2
    # landing from the first step: in the file, no pause; after the end: never
    now = node_parameters(replace(sc, land_at_s=0.0))
    assert now['cbf_filter']['geofence.land'] is True and now['quad_sim']['pause_at_s'] == []
    assert land_tick(replace(sc, land_at_s=sc.duration_s)) is None
    # no ground in the box scenarios
    spiral = node_parameters(load_scenario('spiral'))['quad_sim']
    assert spiral['ground_contact'] is False and spiral['pause_at_s'] == []


@pytest.mark.parametrize('name, value, needle', [
    ('initial_state.position_m', [0.0, 0.0, 0.1], 'on or above the ground'),
    ('pause_at_s', [2.0, 1.0], 'pause_at_s: expected ascending times'),
    ('pause_timeout_s', 0.0, 'pause_timeout_s: expected a value > 0'),
    ('ground_z_m', 'low', 'ground_z_m: expected a number'),
])
def test_bad_ground_and_pause_parameters_are_refused(name, value, needle):
    from quad_cbf_ros.nodes import quad_sim_node
    values = {k: v for k, (v, _) in quad_sim_node.PARAMETERS.items()}
    values.update({'ground_contact': True, 'ground_z_m': 0.2,
                   'initial_state.position_m': [0.0, 0.0, 0.2], name: value})
    with pytest.raises(ParameterError, match=needle):
        quad_sim_node.settings_from_parameters(values)
