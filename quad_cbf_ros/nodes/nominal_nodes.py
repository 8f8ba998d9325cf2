"""
The paper's two nominal controllers as ROS 2 nodes.

* ``pd_tracker``: the cascaded PD tracker of the spiral (Section IV-A), or
  of a waypoint path when ``path.waypoints_m`` is given (the core's
  :class:`~quad_cbf_ros.core.scenarios.controllers.WaypointReference`).
* ``barrel_roll``: the constant barrel-roll command (Section IV-B).

Both answer every ``odom`` message with one ``wrench_nominal`` carrying that
message's stamp (so the filter and a lockstep simulator can pair them), in
the body frame given by ``body_frame``. Time for the reference is the odom
stamp in seconds (simulation time starts at 0). Odometry is taken and the
command published as CDR bytes (:mod:`quad_cbf_ros.nodes.cdr`): the same
messages, without building rclpy message objects on every tick.
"""

from .cdr import parse_odometry, WrenchWriter
from .common import (as_double_array, as_float, as_floats, as_list, as_str, COMMAND_QOS,
                     declare_all, InputRejected, ODOM_QOS, odometry_fields_to_state,
                     ParameterError, run_node, VEHICLE_BODY, vehicle_from_parameters,
                     vehicle_parameters, write_stats)
from ..core.scenarios.controllers import (BARREL_ROLL_COMMAND, ConstantCommand, PDGains, PDTracker,
                                          SpiralReference, WaypointReference)

_R = SpiralReference()
_G = PDGains()
_W = WaypointReference()
#: the pd_tracker's lists that may be empty: declared as double arrays
PD_DOUBLE_ARRAYS = ('path.waypoints_m',)

VEHICLE_PARAMETERS = {
    **vehicle_parameters(VEHICLE_BODY),
    'body_frame': ('base_link', 'frame_id of the published command.'),
}
PD_PARAMETERS = dict(VEHICLE_PARAMETERS, **{
    'reference.radial_rate_mps': (_R.radial_rate_mps, 'Spiral radius growth a, m/s.'),
    'reference.angular_rate_rps': (_R.angular_rate_rps, 'Spiral angular rate w, rad/s.'),
    'reference.z0_m': (_R.z0_m, 'Spiral start height, m.'),
    'reference.climb_rate_mps': (_R.climb_rate_mps, 'Spiral climb rate, m/s.'),
    'reference.yaw_rad': (_R.yaw_rad, 'Yaw reference, rad.'),
    'gains.kp_pos': (as_list(_G.kp_pos), 'Position P gains, 1/s^2.'),
    'gains.kd_pos': (as_list(_G.kd_pos), 'Velocity D gains, 1/s.'),
    'gains.att_freq_rps': (as_list(_G.att_freq_rps), 'Attitude loop natural frequencies, rad/s.'),
    'gains.att_damping': (_G.att_damping, 'Attitude loop damping ratio.'),
    'path.waypoints_m': ([], 'Waypoints [x1, y1, z1, x2, ...], m, world: the tracker follows '
                             'the straight segments from the first (at t = 0) at '
                             'path.speed_mps, then holds the last; [] (default): the spiral '
                             'of reference.*.'),
    'path.speed_mps': (_W.speed_mps, 'Speed along the waypoint path, m/s (> 0).'),
    'path.yaw_rad': (_W.yaw_rad, 'Yaw reference along the waypoint path, rad.'),
})
BARREL_PARAMETERS = dict(VEHICLE_PARAMETERS, **{
    'command': (as_list(BARREL_ROLL_COMMAND),
                'Constant command [f_T N, tau_x, tau_y, tau_z N m].'),
})


def path_from_parameters(v):
    """
    Return the WaypointReference of the path.* values, or None (the spiral).

    Validated by the core's WaypointReference (raises ParameterError naming
    the parameter): a multiple of 3 finite numbers, a speed > 0.
    """
    points = as_double_array('path.waypoints_m', v['path.waypoints_m'])
    speed = as_float('path.speed_mps', v['path.speed_mps'])
    yaw = as_float('path.yaw_rad', v['path.yaw_rad'])
    if not points:
        return None
    try:
        return WaypointReference(tuple(points), speed, yaw)
    except ValueError as exc:
        raise ParameterError(f'parameter path.{exc}') from None


def pd_controller_from_parameters(v):
    """Build the PDTracker from parameter values (raises ParameterError)."""
    veh = vehicle_from_parameters(v)
    path = path_from_parameters(v)
    try:
        ref = SpiralReference(*(as_float(f'reference.{k}', v[f'reference.{k}'])
                                for k in ('radial_rate_mps', 'angular_rate_rps',
                                          'z0_m', 'climb_rate_mps', 'yaw_rad')))
        gains = PDGains(as_floats('gains.kp_pos', v['gains.kp_pos'], 3),
                        as_floats('gains.kd_pos', v['gains.kd_pos'], 3),
                        as_floats('gains.att_freq_rps', v['gains.att_freq_rps'], 3),
                        as_float('gains.att_damping', v['gains.att_damping']))
    except ParameterError:
        raise
    except ValueError as exc:
        raise ParameterError(f'parameter gains.{exc}') from None
    return PDTracker(ref if path is None else path, gains, veh)


def barrel_controller_from_parameters(v):
    """Build the ConstantCommand from parameter values."""
    veh = vehicle_from_parameters(v)
    return ConstantCommand(as_floats('command', v['command'], 4), veh)


def _make(name, spec, build, double_arrays=()):
    def make_node(**node_kwargs):
        from geometry_msgs.msg import WrenchStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node

        class NominalNode(Node):
            """Answer each odometry message with a stamped nominal command."""

            def __init__(self):
                super().__init__(name, **node_kwargs)
                values = declare_all(self, spec, double_arrays)
                self._controller = build(values)
                self._frame = as_str('body_frame', values['body_frame'])
                self._writer = WrenchWriter(self._frame)
                self.counts = {'published': 0, 'rejected_odom': 0}
                self._pub = self.create_publisher(WrenchStamped, 'wrench_nominal',
                                                  COMMAND_QOS)
                self.create_subscription(Odometry, 'odom', self._on_odom, ODOM_QOS,
                                         raw=True)

            def _on_odom(self, data):
                stamp_ns, (sec, nanosec), _, _, vals = parse_odometry(data)
                try:
                    x = odometry_fields_to_state(vals)
                except InputRejected as exc:
                    self.counts['rejected_odom'] += 1
                    self.get_logger().warning(f'rejected odometry: {exc}',
                                              throttle_duration_sec=1.0)
                    return
                u = self._controller(stamp_ns * 1e-9, x)
                self._pub.publish(self._writer.pack(sec, nanosec, u))
                self.counts['published'] += 1

            def close(self):
                """Write the publish counts if the orchestrator asked for them."""
                write_stats(self, {self._pub.topic_name: self.counts['published']})

        return NominalNode()

    make_node.node_name = name
    return make_node


make_pd_tracker = _make('pd_tracker', PD_PARAMETERS, pd_controller_from_parameters,
                        PD_DOUBLE_ARRAYS)
make_barrel_roll = _make('barrel_roll', BARREL_PARAMETERS,
                         barrel_controller_from_parameters)


def main_pd_tracker(args=None):
    """Run the pd_tracker node."""
    import sys
    sys.exit(run_node(make_pd_tracker, args))


def main_barrel_roll(args=None):
    """Run the barrel_roll node."""
    import sys
    sys.exit(run_node(make_barrel_roll, args))
