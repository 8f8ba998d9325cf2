"""
``quad_sim``: PyBullet rigid-body quadrotor publishing odometry and /clock.

Publishes ``odom`` (nav_msgs/Odometry, REP 105: pose in ``world_frame``,
twist in ``body_frame``) at ``control_rate_hz`` and ``/clock`` with the
simulation time; applies ``wrench_safe`` (geometry_msgs/WrenchStamped, body
frame: force.z = collective thrust, torque = body torques) through the
vehicle's actuator on every physics step: by default four rotors (the
allocation inverse of eq. (3), a first-order thrust lag
``vehicle.motor_time_constant_s``, each rotor clipped to
``limits.rotor_thrust_min_n..max_n`` and its force applied at its arm), or
with ``actuator: wrench`` the command clipped to the input box (the paper's
idealisation). A command the rotors cannot make is counted (``clipped``).

Modes
-----
lockstep (default for scenarios)
    For tick k it publishes /clock = t_k and the odometry stamped t_k, then
    waits (wall clock, ``lockstep_timeout_s``) for a ``wrench_safe`` stamped
    t_k before stepping ``physics_rate_hz / control_rate_hz`` physics steps.
    On a timeout it holds the last command, counts a miss and warns.
    Deterministic: the same inputs give the same trajectory.
free-running
    Steps in real time (scaled by ``real_time_factor``) on a wall timer,
    applying the newest ``wrench_safe``; for outside controllers.

Ground
    With ``ground_contact`` the world has flat ground at ``ground_z_m``
    (the height of the centre standing on it): the offline simulation's
    contact (``core.scenarios.simulation.on_ground``, after every control
    step: a centre below it is put on it at rest). The vehicle may start
    standing on it.
Pauses (lockstep)
    Before publishing the first tick at or after each time of
    ``pause_at_s`` (the i-th, counting from 1) the simulator waits (wall
    clock, ``pause_timeout_s``) until its runtime parameter
    ``resume_count`` is at least i: whoever set the pause (the
    orchestrator, landing the filter at ``land_at_s``) changes the graph
    while the simulation stands between two ticks, and the change takes
    effect at exactly that tick. On a timeout it warns, counts a
    ``pause_timeouts`` and goes on.

Several bodies
    ``bodies: [quad1, quad2]`` flies one vehicle per name in one process
    (each in a PyBullet world of its own: the bodies do not touch), on the
    topics ``<name>/odom`` and ``<name>/wrench_safe``; the
    ``initial_state.*`` lists hold three values per body, in that order.
    One ``/clock`` drives them all: in lockstep each tick publishes
    ``/clock``, then every body's odometry, and waits for every body's
    command of that tick before stepping them all. The default ``['']`` is
    one body on ``odom`` and ``wrench_safe``.

With ``duration_s`` > 0 the node stops after that much simulated time and
exits with code 0, once every subscriber has acknowledged its last odometry
and ``/clock`` (at most ``ACK_TIMEOUT_S``).

The per-tick topics go out and come in as CDR bytes
(:mod:`quad_cbf_ros.nodes.cdr`): the same messages, without building rclpy
message objects on every tick.
"""

import time

from .cdr import ClockWriter, OdometryWriter, parse_wrench
from .common import (as_bool, as_double_array, as_float, as_floats, as_int, as_str, CLOCK_QOS,
                     COMMAND_QOS, declare_all, InputRejected, ODOM_QOS, ParameterError,
                     run_node, state_to_odometry_fields, vehicle_from_parameters,
                     vehicle_parameters, VEHICLE_ROTORS, wrench_fields_to_command,
                     write_stats)
from ..core.model.actuator import ACTUATORS
from ..core.model.dynamics import State

NODE_NAME = 'quad_sim'
#: at the end of a run, wait this long at most (wall clock, s) for every
#: reliable subscriber to acknowledge the last ticks: DDS acknowledges on the
#: writer's periodic heartbeat (seconds), and a lost sample needs another
ACK_TIMEOUT_S = 10.0

PARAMETERS = {
    **vehicle_parameters(VEHICLE_ROTORS),
    'actuator': ('rotors', "'rotors': the command goes through the four rotors (allocation "
                           'inverse, lag, thrust range), each force at its arm; '
                           "'wrench': the command, clipped to limits.u_min/u_max, "
                           'at the centre of mass (the paper).'),
    'external_force_n': ([0.0, 0.0, 0.0], 'A constant force on the vehicle (wind), '
                                          'world frame, N [x, y, z].'),
    'bodies': ([''], 'One vehicle per name, on the topics <name>/odom and '
                     "<name>/wrench_safe ('': odom and wrench_safe), each "
                     'stepped with the same /clock.'),
    'initial_state.position_m': ([0.0, 0.0, 3.0], 'Initial position, m, world '
                                                  '(3 values per body).'),
    'initial_state.velocity_mps': ([0.0, 0.0, 0.0], 'Initial velocity, m/s, world '
                                                    '(3 per body).'),
    'initial_state.rpy_rad': ([0.0, 0.0, 0.0], 'Initial Z-Y-X roll, pitch, yaw, rad '
                                               '(3 per body).'),
    'initial_state.body_rates_rps': ([0.0, 0.0, 0.0], 'Initial body rates, rad/s '
                                                      '(3 per body).'),
    'physics_rate_hz': (1000.0, 'Physics step rate, Hz (a multiple of control_rate_hz).'),
    'control_rate_hz': (200.0, 'Odometry / control rate, Hz.'),
    'lockstep': (True, 'Wait for the command of each tick before stepping.'),
    'lockstep_timeout_s': (2.0, "Wall time to wait for a tick's command, s."),
    'real_time_factor': (1.0, 'Free-running speed relative to real time.'),
    'duration_s': (0.0, 'Stop after this much simulated time, s (0: never).'),
    'start_after_subscribers': (0, 'Wait until odom has this many subscribers.'),
    'startup_timeout_s': (30.0, 'Give up waiting for subscribers after this, s.'),
    'initial_command': ([0.0, 0.0, 0.0, 0.0], 'Command held until the first arrives.'),
    'world_frame': ('world', 'Odometry header.frame_id.'),
    'body_frame': ('base_link', 'Odometry child_frame_id.'),
    'ground_contact': (False, 'true: flat ground at ground_z_m (the offline contact: a centre '
                              'below it is put on it at rest after each control step).'),
    'ground_z_m': (0.0, "Height of the vehicle's centre standing on the ground, m (with "
                        'ground_contact; the start may stand on it, not below).'),
    'pause_at_s': ([], 'Lockstep: before the first tick at or after the i-th of these '
                       'simulation times (ascending, s), wait until resume_count >= i.'),
    'pause_timeout_s': (30.0, 'Wall time to wait at a pause, s; then go on.'),
    'resume_count': (0, 'Runtime: how many pauses may be left behind (set by the '
                        'orchestrator once it has done what the pause is for).'),
}
#: the simulator's lists that may be empty: declared as double arrays
DOUBLE_ARRAYS = ('pause_at_s',)


def settings_from_parameters(v):
    """Validate the simulator's parameters; return a settings dict."""
    bodies = _bodies(v['bodies'])
    n = len(bodies)
    try:
        vehicle = vehicle_from_parameters(v)
        lists = {name: as_floats(name, v[name], 3 * n)
                 for name in ('initial_state.position_m', 'initial_state.velocity_mps',
                              'initial_state.rpy_rad', 'initial_state.body_rates_rps')}
        states = [State.from_euler(*(lists[name][3 * i:3 * i + 3] for name in (
            'initial_state.position_m', 'initial_state.velocity_mps',
            'initial_state.rpy_rad', 'initial_state.body_rates_rps')))
            for i in range(n)]
    except ParameterError:
        raise
    except ValueError as exc:
        raise ParameterError(f'parameter {exc}') from None
    s = {'vehicle': vehicle, 'state': states[0], 'states': states, 'bodies': bodies}
    for name in ('physics_rate_hz', 'control_rate_hz', 'lockstep_timeout_s',
                 'real_time_factor', 'startup_timeout_s'):
        s[name] = as_float(name, v[name])
        if s[name] <= 0.0:
            raise ParameterError(f'parameter {name}: expected a value > 0, '
                                 f'got {s[name]!r}')
    s['duration_s'] = as_float('duration_s', v['duration_s'])
    if s['duration_s'] < 0.0:
        raise ParameterError(f"parameter duration_s: expected >= 0, got {s['duration_s']!r}")
    ratio = s['physics_rate_hz'] / s['control_rate_hz']
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ParameterError(
            'parameter physics_rate_hz: expected an integer multiple of '
            f"control_rate_hz ({s['control_rate_hz']!r}), got {s['physics_rate_hz']!r}")
    s['substeps'] = int(round(ratio))
    period_ns = 1e9 / s['control_rate_hz']
    if abs(period_ns - round(period_ns)) > 1e-6:
        raise ParameterError('parameter control_rate_hz: the period must be a whole '
                             f"number of nanoseconds, got {s['control_rate_hz']!r}")
    s['period_ns'] = int(round(period_ns))
    s['lockstep'] = as_bool('lockstep', v['lockstep'])
    s['start_after_subscribers'] = as_int('start_after_subscribers',
                                          v['start_after_subscribers'])
    s['initial_command'] = vehicle.clip(
        as_floats('initial_command', v['initial_command'], 4))
    s['external_force_n'] = as_floats('external_force_n', v['external_force_n'], 3)
    s['actuator'] = as_str('actuator', v['actuator'])
    if s['actuator'] not in ACTUATORS:
        raise ParameterError(f'parameter actuator: expected one of {list(ACTUATORS)}, '
                             f"got {s['actuator']!r}")
    s['world_frame'] = as_str('world_frame', v['world_frame'])
    s['body_frame'] = as_str('body_frame', v['body_frame'])
    ground = as_float('ground_z_m', v['ground_z_m'])
    s['ground_z_m'] = ground if as_bool('ground_contact', v['ground_contact']) else None
    for state in states:
        if s['ground_z_m'] is not None and state.position_m[2] < ground:
            raise ParameterError(
                'parameter initial_state.position_m: expected a start on or above the '
                f'ground (ground_z_m {ground!r}), got z = {state.position_m[2]!r}')
    pauses = as_double_array('pause_at_s', v['pause_at_s'])
    if any(not (t >= 0.0 and t < float('inf')) for t in pauses) or pauses != sorted(pauses):
        raise ParameterError('parameter pause_at_s: expected ascending times >= 0, '
                             f'got {pauses!r}')
    s['pause_at_s'] = pauses
    s['pause_timeout_s'] = as_float('pause_timeout_s', v['pause_timeout_s'])
    if s['pause_timeout_s'] <= 0.0:
        raise ParameterError('parameter pause_timeout_s: expected a value > 0, got '
                             f"{s['pause_timeout_s']!r}")
    s['resume_count'] = as_int('resume_count', v['resume_count'])
    return s


def _bodies(value):
    """Check ``bodies``: distinct names, or the one unnamed body ['']."""
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__') or not len(value) \
            or not all(isinstance(b, str) for b in value):
        raise ParameterError("parameter bodies: expected a list of names (or ['']), got "
                             f'{value!r}')
    names = list(value)
    if names == ['']:
        return names
    if len(set(names)) != len(names) or not all(
            b and all(part.isidentifier() for part in b.split('/')) for b in names):
        raise ParameterError('parameter bodies: expected distinct ROS names (letters, '
                             f"digits, underscores; or ['']), got {names!r}")
    return names


def _topic(body, name):
    return f'{body}/{name}' if body else name


def make_node(**node_kwargs):
    """Build the quad_sim node (rclpy initialised; imports pybullet)."""
    import numpy as np
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    import rclpy
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    from ..sim.pybullet_sim import PyBulletQuadSim

    class QuadSimNode(Node):
        """The simulator node (see the module docstring)."""

        def __init__(self):
            super().__init__(NODE_NAME, **node_kwargs)
            values = declare_all(self, PARAMETERS, DOUBLE_ARRAYS)
            s = self._s = settings_from_parameters(values)
            self._sims = []
            try:
                for state in s['states']:
                    self._sims.append(PyBulletQuadSim(
                        s['vehicle'], state, physics_rate_hz=s['physics_rate_hz'],
                        actuator=s['actuator'], external_force_n=s['external_force_n'],
                        ground_z_m=s['ground_z_m']))
            except BaseException:
                for sim in self._sims:
                    sim.close()
                raise
            self._sim = self._sims[0]
            self._resume_count = s['resume_count']
            self._pauses = list(s['pause_at_s'])    # still ahead
            self._paused = 0                        # pauses reached
            self.add_on_set_parameters_callback(self._on_set_parameters)
            # per body: the state odometry reports next, the publisher
            self._xs = [sim.state() for sim in self._sims]
            # the command held, the newest command (stamp_ns, u)
            self._us = [np.array(s['initial_command']) for _ in self._sims]
            self._latests = [None for _ in self._sims]
            self._odom_pubs = [self.create_publisher(Odometry, _topic(b, 'odom'), ODOM_QOS)
                               for b in s['bodies']]
            self._odom_pub = self._odom_pubs[0]
            self._clock_pub = self.create_publisher(Clock, '/clock', CLOCK_QOS)
            for i, b in enumerate(s['bodies']):
                self.create_subscription(WrenchStamped, _topic(b, 'wrench_safe'),
                                         self._cmd_callback(i), COMMAND_QOS, raw=True)
            # messages are laid out once: only stamps and numbers change per tick
            self._odom_writer = OdometryWriter(s['world_frame'], s['body_frame'])
            self._clock_writer = ClockWriter()
            self._np = np
            self._rclpy = rclpy
            self._k = 0
            self.counts = {'odom': 0, 'clock': 0, 'commands': 0, 'misses': 0,
                           'rejected_command': 0, 'clipped': 0, 'pauses': 0,
                           'pause_timeouts': 0}
            self._last_warn = -1e9
            self.finished = False
            self._steps = (int(round(s['duration_s'] * s['control_rate_hz']))
                           if s['duration_s'] > 0 else None)
            self.get_logger().info(
                f"{'lockstep' if s['lockstep'] else 'free-running'} at "
                f"{s['control_rate_hz']:g} Hz control, {s['physics_rate_hz']:g} Hz "
                f"physics, mass {s['vehicle'].mass_kg} kg"
                + (f", bodies {s['bodies']}" if s['bodies'] != [''] else ''))

        def _on_set_parameters(self, params):
            from rcl_interfaces.msg import SetParametersResult
            for p in params:
                if p.name == 'resume_count':
                    try:
                        self._resume_count = as_int('resume_count', p.value)
                    except ParameterError as exc:
                        return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)

        def _pause_if_due(self, executor):
            """Wait at a pause of pause_at_s until resume_count lets it go on."""
            dt = 1.0 / self._s['control_rate_hz']
            # the offline loop's test, t_k = k dt >= the time
            if not self._pauses or self._k * dt < self._pauses[0]:
                return
            self._pauses.pop(0)
            self._paused += 1
            self.counts['pauses'] += 1
            deadline = time.monotonic() + self._s['pause_timeout_s']
            while self._resume_count < self._paused:
                left = deadline - time.monotonic()
                if left <= 0.0 or not self._rclpy.ok(context=self.context):
                    self.counts['pause_timeouts'] += 1
                    self.get_logger().warning(
                        f'pause {self._paused} at {self._k * dt:.3f} s: not resumed within '
                        f"{self._s['pause_timeout_s']} s; going on")
                    return
                executor.spin_once(timeout_sec=min(left, 0.05))

        def _cmd_callback(self, i):
            latests = self._latests

            def on_cmd(data):
                stamp_ns, _, _, vals = parse_wrench(data)
                try:
                    u = wrench_fields_to_command(vals)
                except InputRejected as exc:
                    self.counts['rejected_command'] += 1
                    self.get_logger().warning(f'rejected command: {exc}',
                                              throttle_duration_sec=1.0)
                    return
                self.counts['commands'] += 1
                latests[i] = (stamp_ns, u)
            return on_cmd

        def _publish(self, t_ns):
            # /clock first: every message of the tick (its odometry and all
            # it causes) is then sent after the clock of its tick, so a
            # recorder in simulation time logs it at t_ns
            sec, nanosec = divmod(t_ns, 1_000_000_000)
            self._clock_pub.publish(self._clock_writer.pack(sec, nanosec))
            self.counts['clock'] += 1
            for pub, x in zip(self._odom_pubs, self._xs):
                pose7, twist6 = state_to_odometry_fields(x)
                pub.publish(self._odom_writer.pack(sec, nanosec, pose7, twist6))
                self.counts['odom'] += 1

        def _apply(self, i, u):
            veh = self._s['vehicle']
            if self._s['actuator'] == 'rotors':
                # the rotors saturate (in the actuator); count it
                if not veh.is_realizable(u):
                    self.counts['clipped'] += 1
                self._us[i] = u
            else:
                clipped = veh.clip(u)
                if not self._np.array_equal(clipped, u):
                    self.counts['clipped'] += 1
                self._us[i] = clipped
            self._xs[i] = self._sims[i].step(self._us[i], self._s['substeps'])

        def _wait_for_graph(self, executor):
            need = self._s['start_after_subscribers']
            if need <= 0:
                return True
            deadline = time.monotonic() + self._s['startup_timeout_s']
            commands = [_topic(b, 'wrench_safe') for b in self._s['bodies']]
            while self._rclpy.ok(context=self.context) and time.monotonic() < deadline:
                subs = min(self.count_subscribers(p.topic_name) for p in self._odom_pubs)
                pubs = min(self.count_publishers(c) for c in commands)
                if subs >= need and (pubs >= 1 or not self._s['lockstep']):
                    # let the matched endpoints finish discovery both ways
                    end = time.monotonic() + 0.5
                    while time.monotonic() < end:
                        executor.spin_once(timeout_sec=0.05)
                    return True
                executor.spin_once(timeout_sec=0.05)
            self.get_logger().error(
                f'gave up after {self._s["startup_timeout_s"]} s waiting for {need} '
                f"subscriber(s) on {', '.join(p.topic_name for p in self._odom_pubs)}")
            return False

        def spin(self, executor):
            """Run the simulation loop (called by run_node)."""
            if not self._wait_for_graph(executor):
                self.exit_code = 1
                return
            if self._s['lockstep']:
                self._spin_lockstep(executor)
            else:
                self._spin_free(executor)
            self.finished = True

        def _running(self):
            return self._rclpy.ok(context=self.context) and (
                self._steps is None or self._k < self._steps)

        def _spin_lockstep(self, executor):
            period = self._s['period_ns']
            timeout = self._s['lockstep_timeout_s']
            while self._running():
                t_ns = self._k * period
                self._pause_if_due(executor)
                self._publish(t_ns)
                deadline = time.monotonic() + timeout
                latests = self._latests
                while True:
                    if all(c is not None and c[0] == t_ns for c in latests):
                        break
                    left = deadline - time.monotonic()
                    if left <= 0.0 or not self._rclpy.ok(context=self.context):
                        break
                    executor.spin_once(timeout_sec=min(left, 0.1))
                for i, c in enumerate(latests):
                    if c is not None and c[0] == t_ns:
                        self._apply(i, c[1])
                        continue
                    self.counts['misses'] += 1
                    now = time.monotonic()
                    if now - self._last_warn > 1.0:
                        self._last_warn = now
                        self.get_logger().warning(
                            f"lockstep: no {_topic(self._s['bodies'][i], 'wrench_safe')} "
                            f'stamped {t_ns * 1e-9:.3f} s within {timeout} s; holding the '
                            f"last command ({self.counts['misses']} misses)")
                    self._apply(i, self._us[i])
                self._k += 1

        def _spin_free(self, executor):
            period = self._s['period_ns']
            wall_period = period * 1e-9 / self._s['real_time_factor']
            next_t = time.monotonic()
            while self._running():
                self._publish(self._k * period)
                next_t += wall_period
                while True:
                    left = next_t - time.monotonic()
                    if left <= 0.0:
                        break
                    executor.spin_once(timeout_sec=left)
                for i, c in enumerate(self._latests):
                    self._apply(i, self._us[i] if c is None else c[1])
                self._k += 1

        def close(self):
            """Deliver the last ticks, release PyBullet, write the publish counts."""
            self._wait_for_acks()
            published = {p.topic_name: self.counts['odom'] // len(self._odom_pubs)
                         for p in self._odom_pubs}
            published[self._clock_pub.topic_name] = self.counts['clock']
            write_stats(self, published)
            for sim in self._sims:
                sim.close()

        def _wait_for_acks(self, timeout_s=ACK_TIMEOUT_S):
            """
            Wait until every reliable subscriber has the odometry and /clock sent.

            A run ends with this node leaving right after its last tick, and
            a subscriber that has not taken the last ticks off the wire by
            then (a recorder on a loaded machine: its DDS threads a few
            messages behind, or a sample to repair) loses them when the
            writers go away, although the filter answered them. Stopped by
            a signal, the context is gone and with it the writers: nothing
            to wait for.
            """
            if not self._rclpy.ok(context=self.context):
                return
            from rclpy.duration import Duration
            end = time.monotonic() + timeout_s
            for pub in self._odom_pubs + [self._clock_pub]:
                left = max(0.0, end - time.monotonic())
                if not pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))):
                    self.get_logger().warning(
                        f'{pub.topic_name}: not every subscriber acknowledged the last '
                        f'messages within {timeout_s} s; a recorder may miss them')

    return QuadSimNode()


make_node.node_name = NODE_NAME


def main(args=None):
    """Run the quad_sim node."""
    import sys
    sys.exit(run_node(make_node, args))
