"""
``cbf_filter``: the CBF safety filter as a ROS 2 node.

Subscribes ``odom`` (nav_msgs/Odometry) and ``wrench_nominal``
(geometry_msgs/WrenchStamped), publishes ``wrench_safe`` (same type, the
stamp and frame of the nominal it answers), ``cbf_status`` (one
diagnostic_msgs/DiagnosticArray per command: status, slack, solve time) and
``/diagnostics`` at ``diagnostics_period_s``, ``safe_box_markers``
(visualization_msgs/MarkerArray, transient local: the fence and the
obstacles for RViz and Foxglove, republished when a parameter change takes
effect) and
``cbf_status_marker`` (the worst recent status at the vehicle, every
``status_marker_period_s``; see :mod:`quad_cbf_ros.nodes.markers`). All
names are relative except ``/diagnostics``, so a namespace or a remap moves
the node.

Run beside any controller::

    ros2 run quad_cbf_ros cbf_filter --ros-args --params-file config/cbf_filter.yaml

Parameters (see config/cbf_filter.yaml; defaults come from the core's
dataclasses) are validated at start (the node refuses to start, naming the
parameter) and on every runtime set (rejected with the reason; the old
value stays). A valid new fence, obstacle or gain set takes effect on the
next command; ``geofence.land`` switches landing on and off. The node
refuses to start without a fence (both ``safe_box`` corners given, or
``geofence.polygon_xy_m``): the built-in default box is nobody's fence.
``cbf_status`` and ``/diagnostics`` carry the fence mode in force
(``fence_mode``: takeoff, fenced, landing) and the active constraints by
name (``active_faces``: ``z_max``, ``edge_3``, ``sphere_0``, ...).

The per-command topics (``odom``, ``wrench_nominal`` in; ``wrench_safe``,
``cbf_status`` out) are taken and published as CDR bytes
(:mod:`quad_cbf_ros.nodes.cdr`): the same messages, without building rclpy
message objects for every command.

Other vehicles (``neighbors.*``, docs/ros_interface.md#other-vehicles): the
node subscribes each of ``neighbors.odom_topics`` (nav_msgs/Odometry, as
CDR bytes, converted like its own odometry) and, when given, the
neighbours' filtered commands ``neighbors.wrench_topics`` (in the same
order). It keeps each neighbour's last valid state with its header stamp
and hands the core one :class:`~quad_cbf_ros.core.filter.neighbors.NeighborState`
per neighbour on every step, aged ``own state's stamp - its stamp`` (at
least 0): the core keeps ``neighbors.separation_m`` between the centres.
With ``neighbors.share`` 1 a recent command (no older than
``neighbors.timeout_s``) gives the neighbour's acceleration, jerk and snap
(this vehicle's airframe assumed); otherwise constant velocity. The topics
are read at start (a runtime change is refused: restart); the distance,
timeout and share may change at runtime (the filter is rebuilt). A
neighbour lost is never dropped silently:

* odometry with NaN/Inf (or a non-unit quaternion), in another frame than
  this vehicle's world frame (``world_frame``; with ``''`` the frame of
  this vehicle's own odometry), or stamped backwards: rejected, counted
  per neighbour and kind, a throttled WARN naming the topic; the last
  valid state is kept (it ages, then goes stale);
* stale (older than ``neighbors.timeout_s``): the core keeps clear of a
  ball around its last position growing at its last speed; a WARN
  (at once, then throttled) and /diagnostics WARN with topic and age;
* never heard from: passed as None, its rows open (reported 'unknown'):
  /diagnostics ERROR ``no odometry from <topic>: separation not enforced``
  and a throttled ERROR log;
* its command missing or stale (with a wrench topic): the state without
  acceleration, noted in /diagnostics (``neighbor_<j>_wrench``; WARN with
  share 1, where it is used).

``cbf_status`` then has a key ``neighbors`` (``fresh,stale``: one status per
neighbour, in order); /diagnostics per neighbour ``neighbor_<j>_topic``,
``_status``, ``_age_s``, ``_distance_m`` (to its last measured centre),
``_min_distance_m`` (over the period), ``_wrench``, ``_rejected_<kind>``.
"""

from collections import deque
import copy
import math
import time

import numpy as np

from .cdr import parse_odometry, parse_wrench, StepStatusWriter, WrenchWriters
from .common import (as_bool, as_double_array, as_float, as_floats, as_int, as_list, as_str,
                     as_string_array, COMMAND_QOS, declare_all, double_array_coercion,
                     InputRejected, ns_to_stamp, ODOM_QOS, odometry_fields_to_state,
                     ParameterError, run_node, string_array_coercion,
                     unmatched_parameter_files, VEHICLE_FILTER, vehicle_from_parameters,
                     vehicle_parameters, wrench_fields_to_command, write_stats)
from ..core.filter.barriers import BarrierGains, SafeBox
from ..core.filter.neighbors import FRESH, neighbor_state, Neighbors, STALE, UNKNOWN
from ..core.filter.safe_set import FenceMode, Geofence, Obstacles
from ..core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from ..core.scenarios.controllers import HoverController, open_loop_hover

NODE_NAME = 'cbf_filter'
_F = FilterConfig()
_G = _F.geofence
_N = Neighbors()

#: name -> (default, description); the one list of this node's parameters
PARAMETERS = {
    'safe_box.min': (as_list(_F.box.min_m), 'Safe box lower corner, m, world frame [x, y, z].'),
    'safe_box.max': (as_list(_F.box.max_m), 'Safe box upper corner, m, world frame [x, y, z].'),
    'geofence.polygon_xy_m': ([], 'Fence polygon in the world x-y plane, m: [x1, y1, x2, y2, '
                                  '...], convex, at least 3 vertices, either orientation; '
                                  '[] (default): safe_box is the fence.'),
    'geofence.z_min_m': (_G.z_min_m, 'Floor of the polygon fence, m (world z).'),
    'geofence.z_max_m': (_G.z_max_m, 'Ceiling of the polygon fence, m (> z_min_m).'),
    'geofence.ground_z_m': (_G.ground_z_m, "Height of the vehicle's centre when it stands on "
                                           'the ground, m (below the floor): where landing '
                                           'lowers the floor to.'),
    'geofence.touchdown_speed_mps': (_G.touchdown_speed_mps, 'Largest descent speed at '
                                                             'geofence.ground_z_m while '
                                                             'landing, m/s (> 0).'),
    'geofence.floor_auto_enable': (_G.floor_auto_enable, 'true: a vehicle that starts below '
                                                         'the floor may climb in (takeoff); '
                                                         'the floor holds from its first '
                                                         'step inside. false: the floor '
                                                         'from the start.'),
    'geofence.land': (False, 'true: landing, the floor is lowered to geofence.ground_z_m; '
                             'false: the floor of the fence (set at runtime to land).'),
    'obstacles.spheres_m': ([], 'Keep-out spheres, m, world frame: [cx, cy, cz, r, ...] '
                                '(r > 0); [] (default): none.'),
    'obstacles.cylinders_m': ([], 'Keep-out vertical pillars, infinite in z, m, world '
                                  'frame: [cx, cy, r, ...] (r > 0); [] (default): none.'),
    'neighbors.odom_topics': ([], "Other vehicles' odometry topics (nav_msgs/Odometry, "
                                  "header.frame_id this vehicle's world frame), e.g. "
                                  "['/quad2/odom']; the filter keeps neighbors.separation_m "
                                  'from each; [] (default): none. Read at start.'),
    'neighbors.wrench_topics': ([], "Optional: [] or, in the same order, each neighbour's "
                                    'filtered command (wrench_safe, '
                                    'geometry_msgs/WrenchStamped), for its acceleration '
                                    '(used with neighbors.share 1; same airframe '
                                    'assumed). Read at start.'),
    'neighbors.separation_m': (_N.separation_m, "Least distance between the vehicles' "
                                                'centres, m (> 0); covers both sizes.'),
    'neighbors.timeout_s': (_N.timeout_s, 'A neighbour state older than this (odometry '
                                          'stamps, s) is stale: kept clear of as a ball '
                                          'growing at its last speed (> 0).'),
    'neighbors.share': (_N.share, 'Share of the separation this filter takes, in (0, 1]: '
                                  '0.5 when every neighbour runs this filter too, 1.0 '
                                  'when none does.'),
    'gains.p_xy': (as_list(_F.gains.p_xy), 'ECBF gains p1..p4 of the x and y axes (> 0).'),
    'gains.p_z': (as_list(_F.gains.p_z), 'ECBF gains p1..p4 of the z axis (> 0).'),
    **vehicle_parameters(VEHICLE_FILTER),
    'limits.input_model': (_F.input_model, "The filter's input set: 'rotors' (every "
                                           'command one the four rotors can make, and '
                                           "in the input box) or 'box' (the input box "
                                           'alone, as in the paper).'),
    'weights': (as_list(_F.weights), 'QP weights of (f_T, tau_x, tau_y, tau_z) (> 0).'),
    'slack_penalty': (_F.slack_penalty, 'Cost of relaxing a row, per m of slack (> 0).'),
    'margin_m': (_F.margin_m, 'Shrink the safe box by this on every face, m (>= 0).'),
    'buffer_m': (_F.buffer_m, 'The QP aims this far inside each row, m (>= 0).'),
    'solver': (_F.solver, "QP solver: 'dense' (default, exact active set), 'osqp' or 'daqp'."),
    'exact_rescue': (_F.exact_rescue, 'With osqp: hand a QP OSQP stops short on to DAQP.'),
    'max_iterations': (_F.max_iterations, 'Iteration limit of the QP solver (> 0).'),
    'rate_limit_rps': (-1.0, 'Body-rate barrier |omega_x|, |omega_y| <= this, rad/s; '
                             "0 disables; -1: the input model's default (10 with "
                             'rotors, off with box; docs/filter.md).'),
    'rate_gain': (_F.rate_gain, 'alpha of the body-rate barrier, 1/s (> 0).'),
    'flip_guard_tilt_deg': (0.0, 'Flip gate: brake the tilt before this unless a '
                                 'backup flip (one the rotors can fly) is covered, '
                                 'deg; 0 disables.'),
    'flip_exit_tilt_deg': (_F.flip_exit_tilt_deg, 'Flip gate: tilt on the far side '
                                                  'where thrust counts again, deg.'),
    'flip_commit_rate_rps': (_F.flip_commit_rate_rps, 'Flip gate: body rate of the '
                                                      'backup flip, rad/s.'),
    'flip_commit_accel_rps2': (_F.flip_commit_accel_rps2, 'Flip gate: spin-up of the '
                                                          'backup flip, rad/s^2.'),
    'flip_brake_decel_rps2': (_F.flip_brake_decel_rps2, 'Flip gate: deceleration the '
                                                        'brake assumes, rad/s^2.'),
    'flip_gains': (as_list(_F.flip_gains), 'Flip gate: alpha of the brake and budget '
                                           'rows, 1/s.'),
    'disturbance.enabled': (_F.disturbance_observer,
                            'Estimate the external force (wind, mass and thrust error) from '
                            'the odometry and the commands; shift and tighten the rows by '
                            'it (docs/robustness.md).'),
    'disturbance.bandwidth_rps': (_F.disturbance_bandwidth_rps,
                                  'Bandwidth L of the disturbance observer, rad/s (> 0).'),
    'disturbance.rate_bound_nps': (_F.disturbance_rate_bound_nps,
                                   'Assumed bound on the rate of change of the force, '
                                   'N/s per axis (>= 0); adds rate / L to the bound.'),
    'disturbance.initial_bound_n': (_F.disturbance_initial_bound_n,
                                    'Assumed bound on the force when the observer (re)starts, '
                                    'N per axis (>= 0).'),
    'disturbance.timeout_s': (_F.disturbance_timeout_s,
                              'A gap in the odometry longer than this restarts the observer, '
                              's (> 0).'),
    'disturbance.noise_sigmas': (_F.disturbance_noise_sigmas,
                                 'The bound covers this many standard deviations of the '
                                 "estimate's noise (>= 0)."),
    'recovery': (_F.recovery, "When no command meets the rows: 'backup' (least relaxation, "
                              'but enough thrust to level, with levelling torques) or '
                              "'least_violation'."),
    'predictive_recovery': (_F.predictive_recovery, "With recovery 'backup' and a box fence: "
                                                    'choose the backup law among its variants '
                                                    'by flying each ahead on the model (true), '
                                                    'or the default law alone (false).'),
    'gatekeeper': (_F.gatekeeper, 'With the predictive recovery and a box fence: refuse a '
                                  'filtered command from which no backup keeps the vehicle '
                                  'in the box on the model, and fly the backup instead '
                                  '(true; up to eight rollouts a step), or not (false).'),
    'state_timeout_s': (0.1, 'Odometry older than this (node clock, s) is stale (> 0).'),
    'stale_fallback': ('level_hover', "Command when the state is stale: 'level_hover' "
                                      '(zero torque, thrust m g / cos(last tilt)), '
                                      "'zero_thrust' or 'hold_last'."),
    'command_timeout_s': (0.1, 'No nominal command for this long (wall clock, s) while '
                               'odometry flows triggers on_command_timeout (> 0).'),
    'on_command_timeout': ('hover', "'hover': answer each odometry with the filtered "
                                    "built-in level-and-hover controller; 'silent': "
                                    'publish nothing.'),
    'odom_match_timeout_s': (0.05, 'Wall time to wait for the odometry a command is '
                                   'stamped for before using the newest one, s (>= 0).'),
    'world_frame': ('world', "Expected odom header.frame_id; '' accepts any."),
    'body_frame': ('base_link', 'Expected odom child_frame_id and command frame_id; '
                                "'' accepts any."),
    'enabled': (True, 'false: publish the (validated, clipped) nominal unfiltered.'),
    'diagnostics_period_s': (1.0, 'Period of /diagnostics, wall-clock s (> 0).'),
    'status_marker_period_s': (0.2, 'Period of cbf_status_marker, wall-clock s '
                                    '(>= 0); 0 disables it.'),
    'startup_subscribers': (0, 'At start, wait (up to 5 s wall clock) until '
                               'wrench_safe has this many subscribers, and cbf_status '
                               'and /diagnostics one each (a recorder), before '
                               'publishing or taking anything (>= 0; 0: no wait; read '
                               'at start), so that a recorder gets every message the '
                               'filter publishes.'),
}

STALE_FALLBACKS = ('level_hover', 'zero_thrust', 'hold_last')
#: lists that may be empty: declared as double arrays (see common.declare_all)
DOUBLE_ARRAYS = ('geofence.polygon_xy_m', 'obstacles.spheres_m', 'obstacles.cylinders_m')
#: ... and as string arrays
STRING_ARRAYS = ('neighbors.odom_topics', 'neighbors.wrench_topics')
#: read at start only (the subscriptions are made then): a runtime change is refused
READ_AT_START = STRING_ARRAYS
#: the parameters that make a fence: both box corners, or a polygon
BOX_PARAMETERS = ('safe_box.min', 'safe_box.max')

#: DiagnosticStatus level of each per-step status
_LEVEL = {'pass_through': b'\x00', 'active': b'\x00', 'disabled': b'\x01',
          'relaxed': b'\x01', 'fallback': b'\x02', 'stale': b'\x02',
          'no_command': b'\x02'}


def in_safe_set(result):
    """
    Tell whether the step's state lies in the intersection of C_0..C_4.

    True when the state is inside the box (v_0 >= 0), every v_1 >= 0 and
    the command meets every enforced row (the guarantee holds): the
    condition of the paper's Theorem 1, for the box or the prism and every
    obstacle (:attr:`FilterResult.in_safe_set`).
    """
    return result.in_safe_set


def diagnostic_level(window, enabled):
    """
    Return (level, message) of /diagnostics from the counts of one period.

    ERROR: a fallback, a stale-state or a no-command answer was published;
    WARN: relaxed steps (guarantee off), an estimated external force beyond
    the rotors' authority, inputs rejected, the state outside the safe set,
    the filter disabled, or nothing to do; OK otherwise.
    """
    w = window
    if w['fallback'] or w['stale'] or w['no_command']:
        parts = [f'{w[k]} {k}' for k in ('fallback', 'stale', 'no_command') if w[k]]
        return 2, 'fallback commands published: ' + ', '.join(parts)
    if not enabled:
        return 1, 'disabled: passing nominal commands through unfiltered'
    if w['relaxed']:
        return 1, f"{w['relaxed']} relaxed steps: the CBF guarantee was off"
    if w.get('disturbance_beyond_authority'):
        return 1, ('the estimated external force is more than the rotors can '
                   'hold the vehicle against')
    if w['outside_safe_set']:
        return 1, 'the state is outside the safe set; driving it back'
    if w['rejected_odom'] or w['rejected_command']:
        return 1, (f"rejected {w['rejected_odom']} odometry and "
                   f"{w['rejected_command']} command messages")
    if w['commands'] == 0:
        return 1, 'no commands in the last period'
    return 0, 'filtering'


def _rate_limit(name, value):
    """Return 'auto' for -1, else as :func:`_zero_off`."""
    out = as_float(name, value)
    if out == -1.0:
        return 'auto'
    if out < 0.0:
        raise ParameterError(f"parameter {name}: expected -1 (the input model's "
                             f'default), 0 (off) or a value > 0 (rad/s), got {out!r}')
    return _zero_off(name, out)


def _zero_off(name, value):
    """Return None for 0 (option off), else the positive float."""
    out = as_float(name, value)
    return None if out == 0.0 else out


def _topic_list(name, value):
    """Check a parameter holds a list of valid topic names, each once; return a tuple."""
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_topic_name import validate_topic_name
    topics = as_string_array(name, value)
    for i, topic in enumerate(topics):
        try:
            validate_topic_name(topic)
        except InvalidTopicNameException as exc:
            why = str(exc).split(':\n')[0].replace('Invalid topic name: ', '')
            raise ParameterError(f'parameter {name}[{i}]: expected a topic name '
                                 f'({why}), got {topic!r}') from None
        if topic in topics[:i]:
            raise ParameterError(f'parameter {name}: expected each topic once, got '
                                 f'{topic!r} twice in {topics!r}')
    return tuple(topics)


def neighbors_from_parameters(v):
    """
    Validate the neighbors.* parameters; return (Neighbors, odom topics, wrench topics).

    The topics as given (names, not yet resolved by a node: see
    :func:`check_neighbor_topics`).
    """
    odom = _topic_list('neighbors.odom_topics', v['neighbors.odom_topics'])
    wrench = _topic_list('neighbors.wrench_topics', v['neighbors.wrench_topics'])
    if wrench and len(wrench) != len(odom):
        raise ParameterError(f'parameter neighbors.wrench_topics: expected [] or '
                             f'{len(odom)} topics (one per neighbors.odom_topics, in '
                             f'order), got {len(wrench)}: {list(wrench)!r}')
    both = sorted(set(odom) & set(wrench))
    if both:
        raise ParameterError(f'parameter neighbors.wrench_topics: expected wrench '
                             f'topics, not odometry topics, got {both[0]!r} in both '
                             f'neighbors.odom_topics and neighbors.wrench_topics')
    kw = {name: as_float(f'neighbors.{name}', v[f'neighbors.{name}'])
          for name in ('separation_m', 'timeout_s', 'share')}
    try:
        cfg = Neighbors(count=len(odom), **kw)
    except ValueError as exc:
        text = str(exc)
        if not text.startswith('neighbors.'):
            text = 'neighbors.' + text
        raise ParameterError(f'parameter {text}') from None
    return cfg, odom, wrench


def check_neighbor_topics(odom, wrench, resolve, own):
    """
    Resolve the neighbours' topics; refuse duplicates and this node's own topics.

    ``resolve``: a node's ``resolve_topic_name`` (expands and remaps);
    ``own``: {resolved name: what it is} of this node's own topics.
    Returns (odom, wrench) resolved. Raises ParameterError naming the
    parameter.
    """
    seen = dict(own)
    out = []
    for name, topics in (('neighbors.odom_topics', odom),
                         ('neighbors.wrench_topics', wrench)):
        resolved = []
        for i, topic in enumerate(topics):
            try:
                full = resolve(topic)
            except Exception as exc:  # noqa: BLE001 - rclpy's validation errors
                why = ' '.join(str(exc).split())
                raise ParameterError(f'parameter {name}[{i}]: expected a topic name, '
                                     f'got {topic!r} ({why})') from None
            if full in seen:
                raise ParameterError(f"parameter {name}[{i}]: expected another vehicle's "
                                     f'topic, got {topic!r}, which is {seen[full]} '
                                     f'({full})')
            seen[full] = f'{name}[{i}]'
            resolved.append(full)
        out.append(tuple(resolved))
    return tuple(out)


def settings_from_parameters(values):
    """
    Validate parameter values; return (FilterConfig, node settings dict).

    Raises
    ------
    ParameterError
        Naming the parameter, what was expected and what arrived.

    """
    v = values
    try:
        vehicle = vehicle_from_parameters(v)
        box = SafeBox(as_floats('safe_box.min', v['safe_box.min'], 3),
                      as_floats('safe_box.max', v['safe_box.max'], 3))
        gains = BarrierGains(as_floats('gains.p_xy', v['gains.p_xy'], 4),
                             as_floats('gains.p_z', v['gains.p_z'], 4))
        geofence = Geofence(
            polygon_xy_m=tuple(as_double_array('geofence.polygon_xy_m',
                                               v['geofence.polygon_xy_m'])),
            z_min_m=as_float('geofence.z_min_m', v['geofence.z_min_m']),
            z_max_m=as_float('geofence.z_max_m', v['geofence.z_max_m']),
            ground_z_m=as_float('geofence.ground_z_m', v['geofence.ground_z_m']),
            touchdown_speed_mps=as_float('geofence.touchdown_speed_mps',
                                         v['geofence.touchdown_speed_mps']),
            floor_auto_enable=as_bool('geofence.floor_auto_enable',
                                      v['geofence.floor_auto_enable']))
        obstacles = Obstacles(
            spheres_m=tuple(as_double_array('obstacles.spheres_m', v['obstacles.spheres_m'])),
            cylinders_m=tuple(as_double_array('obstacles.cylinders_m',
                                              v['obstacles.cylinders_m'])))
        neighbors, odom_topics, wrench_topics = neighbors_from_parameters(v)
        cfg = FilterConfig(
            neighbors=neighbors, box=box, gains=gains, vehicle=vehicle, geofence=geofence,
            obstacles=obstacles,
            input_model=as_str('limits.input_model', v['limits.input_model']),
            weights=as_floats('weights', v['weights'], 4),
            slack_penalty=as_float('slack_penalty', v['slack_penalty']),
            margin_m=as_float('margin_m', v['margin_m']),
            buffer_m=as_float('buffer_m', v['buffer_m']),
            solver=as_str('solver', v['solver']),
            exact_rescue=as_bool('exact_rescue', v['exact_rescue']),
            max_iterations=as_int('max_iterations', v['max_iterations']),
            rate_limit_rps=_rate_limit('rate_limit_rps', v['rate_limit_rps']),
            rate_gain=as_float('rate_gain', v['rate_gain']),
            flip_guard_tilt_deg=_zero_off('flip_guard_tilt_deg', v['flip_guard_tilt_deg']),
            flip_exit_tilt_deg=as_float('flip_exit_tilt_deg', v['flip_exit_tilt_deg']),
            flip_commit_rate_rps=as_float('flip_commit_rate_rps',
                                          v['flip_commit_rate_rps']),
            flip_commit_accel_rps2=as_float('flip_commit_accel_rps2',
                                            v['flip_commit_accel_rps2']),
            flip_brake_decel_rps2=as_float('flip_brake_decel_rps2',
                                           v['flip_brake_decel_rps2']),
            flip_gains=as_floats('flip_gains', v['flip_gains'], 2),
            disturbance_observer=as_bool('disturbance.enabled', v['disturbance.enabled']),
            disturbance_bandwidth_rps=as_float('disturbance.bandwidth_rps',
                                               v['disturbance.bandwidth_rps']),
            disturbance_rate_bound_nps=as_float('disturbance.rate_bound_nps',
                                                v['disturbance.rate_bound_nps']),
            disturbance_initial_bound_n=as_float('disturbance.initial_bound_n',
                                                 v['disturbance.initial_bound_n']),
            disturbance_timeout_s=as_float('disturbance.timeout_s',
                                           v['disturbance.timeout_s']),
            disturbance_noise_sigmas=as_float('disturbance.noise_sigmas',
                                              v['disturbance.noise_sigmas']),
            recovery=as_str('recovery', v['recovery']),
            predictive_recovery=as_bool('predictive_recovery', v['predictive_recovery']),
            gatekeeper=as_bool('gatekeeper', v['gatekeeper']))
    except ParameterError:
        raise
    except ValueError as exc:
        # FilterConfig, SafeBox and BarrierGains name their fields as the
        # parameters are named (the vehicle's are translated above), but
        # for the input model
        text = str(exc)
        if text.startswith('input_model'):
            text = 'limits.' + text
        elif text.startswith('disturbance_observer'):
            text = 'disturbance.enabled' + text[len('disturbance_observer'):]
        elif text.startswith('disturbance_'):
            text = 'disturbance.' + text[len('disturbance_'):]
        raise ParameterError(f'parameter {text}') from None
    node = {
        'state_timeout_s': as_float('state_timeout_s', v['state_timeout_s']),
        'odom_match_timeout_s': as_float('odom_match_timeout_s',
                                         v['odom_match_timeout_s']),
        'world_frame': as_str('world_frame', v['world_frame']),
        'body_frame': as_str('body_frame', v['body_frame']),
        'enabled': as_bool('enabled', v['enabled']),
        'diagnostics_period_s': as_float('diagnostics_period_s',
                                         v['diagnostics_period_s']),
        'status_marker_period_s': as_float('status_marker_period_s',
                                           v['status_marker_period_s']),
        'command_timeout_s': as_float('command_timeout_s', v['command_timeout_s']),
        'stale_fallback': as_str('stale_fallback', v['stale_fallback']),
        'on_command_timeout': as_str('on_command_timeout', v['on_command_timeout']),
        'startup_subscribers': as_int('startup_subscribers', v['startup_subscribers']),
        'land': as_bool('geofence.land', v['geofence.land']),
        'neighbor_odom_topics': odom_topics,
        'neighbor_wrench_topics': wrench_topics,
    }
    if node['land'] and not hasattr(SafetyFilter, 'set_landing'):
        raise ParameterError('parameter geofence.land: expected false, got True: this '
                             'filter core cannot land (no SafetyFilter.set_landing)')
    if node['startup_subscribers'] < 0:
        raise ParameterError('parameter startup_subscribers: expected an integer '
                             f">= 0, got {node['startup_subscribers']!r}")
    for name, allowed in (('stale_fallback', STALE_FALLBACKS),
                          ('on_command_timeout', ('hover', 'silent'))):
        if node[name] not in allowed:
            raise ParameterError(f'parameter {name}: expected one of {list(allowed)}, '
                                 f'got {node[name]!r}')
    for name in ('state_timeout_s', 'diagnostics_period_s', 'command_timeout_s'):
        if node[name] <= 0.0:
            raise ParameterError(f'parameter {name}: expected a value > 0, '
                                 f'got {node[name]!r}')
    if node['odom_match_timeout_s'] < 0.0:
        raise ParameterError('parameter odom_match_timeout_s: expected a value '
                             f">= 0, got {node['odom_match_timeout_s']!r}")
    if node['status_marker_period_s'] < 0.0:
        raise ParameterError('parameter status_marker_period_s: expected a value '
                             f">= 0, got {node['status_marker_period_s']!r}")
    return cfg, node


def fence_problem(values, given):
    """
    Return why no fence is configured, or None when one is.

    A fence is a polygon (``geofence.polygon_xy_m`` not empty) or both box
    corners given explicitly (``given``: the names a parameter file, the
    command line or a runtime set gave): the built-in default box is
    nobody's fence, and a filter must not run on it by accident (a
    parameter file keyed for another node name applies nothing).
    """
    if values['geofence.polygon_xy_m']:
        return None
    missing = [n for n in BOX_PARAMETERS if n not in given]
    if not missing:
        return None
    got = ('only ' + ' and '.join(n for n in BOX_PARAMETERS if n in given)
           if len(missing) < len(BOX_PARAMETERS) else 'neither')
    return ('no fence configured: expected safe_box.min and safe_box.max (m, world frame) '
            f'or geofence.polygon_xy_m, got {got}; the filter does not run on a built-in '
            'box nobody gave it')


def describe_fence(cfg):
    """Return a short text of the fence and obstacles of a FilterConfig."""
    g = cfg.geofence
    if g.is_polygon:
        fence = (f'polygon of {len(g.polygon_xy_m) // 2} vertices, z {g.z_min_m:g}..'
                 f'{g.z_max_m:g} m')
    else:
        fence = f'box {list(cfg.box.min_m)}..{list(cfg.box.max_m)}'
    n_s, n_c = len(cfg.obstacles.spheres_m) // 4, len(cfg.obstacles.cylinders_m) // 3
    return f'{fence}, {n_s} spheres, {n_c} cylinders'


#: the kinds of a neighbour's rejected messages (``neighbor_<j>_rejected_<kind>``)
NEIGHBOR_REJECTS = ('invalid', 'frame', 'stamp', 'wrench')


class NeighborTrack:
    """
    What the node knows of one neighbour: its last valid state and command.

    ``x`` (13,) and ``stamp`` (ns, its odometry's header) of the last valid
    odometry; with a wrench topic ``u`` (4,) and ``u_stamp`` of its last
    valid filtered command. ``status`` ('fresh', 'stale', 'unknown'),
    ``age_s``, ``distance_m`` (from this vehicle's centre to the neighbour's
    last measured one) and ``wrench`` ('fresh', 'stale', 'missing'; 'none'
    without a wrench topic) are as of the last filter step.
    """

    def __init__(self, index, topic, wrench_topic=None):
        """Start knowing nothing of neighbour ``index`` on ``topic``."""
        self.index = index
        self.topic = topic
        self.wrench_topic = wrench_topic
        self.x = None
        self.stamp = None
        self.u = None
        self.u_stamp = None
        self.rejected = dict.fromkeys(NEIGHBOR_REJECTS, 0)
        self.window_rejected = 0            # since the last /diagnostics
        self.last_rejection = ''
        self.status = UNKNOWN
        self.age_s = math.nan
        self.ahead_s = 0.0
        self.distance_m = math.nan
        self.min_distance_m = math.inf      # since the last /diagnostics
        self.wrench = 'none' if wrench_topic is None else 'missing'
        # (stamp, u_stamp, vehicle, NeighborState at age 0) of the last step
        self._cache = (None, None, None, None)

    def reject(self, kind, reason):
        """Count a rejected message of ``kind`` (NEIGHBOR_REJECTS)."""
        self.rejected[kind] += 1
        self.window_rejected += 1
        self.last_rejection = reason

    def state(self, x_stamp, timeout_s, vehicle, use_command):
        """
        Return the NeighborState at this vehicle's state stamp ``x_stamp`` (ns).

        None when never heard from. Its age is ``x_stamp`` less its
        odometry's stamp, at least 0. With ``use_command`` and a command
        no older than ``timeout_s``, its acceleration, jerk and snap at that
        command (``vehicle``: this vehicle's parameters, the same airframe
        assumed); else none (constant velocity).
        """
        if self.x is None:
            self.age_s = math.nan
            return None
        lag = (x_stamp - self.stamp) * 1e-9
        self.age_s = max(0.0, lag)
        self.ahead_s = max(0.0, -lag)
        u = None
        if self.wrench_topic is not None:
            if self.u is None:
                self.wrench = 'missing'
            elif (x_stamp - self.u_stamp) * 1e-9 > timeout_s:
                self.wrench = 'stale'
            else:
                self.wrench = 'fresh'
                u = self.u
        if not use_command:
            u = None
        u_stamp = None if u is None else self.u_stamp
        c = self._cache
        if c[0] != self.stamp or c[1] != u_stamp or (u is not None and c[2] is not vehicle):
            # built (and validated by the core) once per message
            c = self._cache = (self.stamp, u_stamp, vehicle,
                               neighbor_state(self.x, u, vehicle if u is not None else None))
        # the same state with this step's age (finite, >= 0): a copy, as
        # NeighborState's own check of every field costs 4x the copy
        out = copy.copy(c[3])
        object.__setattr__(out, 'age_s', self.age_s)
        return out

    def classify(self, timeout_s, age_s=None):
        """Return 'unknown', 'stale' or 'fresh' by the core's rule (age > timeout: stale)."""
        if self.x is None:
            return UNKNOWN
        age = self.age_s if age_s is None else age_s
        return STALE if age > timeout_s else FRESH

    def stepped(self, status, position_m):
        """Record a step's status and the distance from ``position_m`` (3,)."""
        self.status = status
        if self.x is not None:
            d = float(np.linalg.norm(np.asarray(position_m) - self.x[0:3]))
            self.distance_m = d
            self.min_distance_m = min(self.min_distance_m, d)


def neighbor_diagnostic(nb, cfg, status, age_s):
    """
    Return (level, problems, key/values) of one neighbour for /diagnostics.

    ``cfg``: the filter's Neighbors; ``status`` and ``age_s`` as of the
    last step (or as the next would see them). ERROR: never heard from
    (its rows are open); WARN: stale, messages rejected since the last
    /diagnostics, or (with ``share`` 1, when its command is used) its
    command missing or stale.
    """
    level, problems = 0, []
    if status == UNKNOWN:
        level = 2
        problems.append(f'no odometry from {nb.topic}: separation not enforced')
    elif status == STALE:
        level = 1
        problems.append(f'odometry from {nb.topic} is {age_s:.2f} s old (> neighbors.timeout_s '
                        f'{cfg.timeout_s:g} s): kept clear of a ball growing at its last '
                        'speed')
    if nb.window_rejected:
        level = max(level, 1)
        problems.append(f'rejected {nb.window_rejected} messages from {nb.topic} '
                        f'({nb.last_rejection})')
    if (status == FRESH and nb.wrench in ('missing', 'stale') and cfg.share >= 1.0):
        level = max(level, 1)
        problems.append(f'no recent command on {nb.wrench_topic} ({nb.wrench}): '
                        f'{nb.topic} assumed at constant velocity')
    p = f'neighbor_{nb.index}_'
    kv = [(p + 'topic', nb.topic), (p + 'status', status),
          (p + 'age_s', f'{age_s:.3f}'), (p + 'distance_m', f'{nb.distance_m:.3f}'),
          (p + 'min_distance_m', f'{nb.min_distance_m:.3f}'
           if math.isfinite(nb.min_distance_m) else 'nan'),
          (p + 'wrench_topic', nb.wrench_topic or ''), (p + 'wrench', nb.wrench)]
    kv += [(p + f'rejected_{k}', str(n)) for k, n in nb.rejected.items()]
    return level, problems, kv


def describe_neighbors(cfg):
    """Return a short text of a FilterConfig's neighbours ('' without)."""
    nbs = cfg.neighbors
    if not nbs.count:
        return ''
    return (f'{nbs.count} neighbours at >= {nbs.separation_m:g} m (share {nbs.share:g}, '
            f'timeout {nbs.timeout_s:g} s)')


def make_node(**node_kwargs):
    """Build the cbf_filter node (rclpy must be initialised)."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rcl_interfaces.msg import SetParametersResult
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node

    class CbfFilterNode(Node):
        """The filter node (see the module docstring)."""

        def __init__(self):
            super().__init__(NODE_NAME, **node_kwargs)
            self._values = declare_all(self, PARAMETERS, DOUBLE_ARRAYS, STRING_ARRAYS)
            cfg, self._settings = settings_from_parameters(self._values)
            self._neighbors = self._make_neighbors()
            #: the fence parameters given explicitly (file, command line, runtime)
            self._given = {n for n in BOX_PARAMETERS
                           if n in (getattr(self, '_parameter_overrides', None) or {})}
            problem = fence_problem(self._values, self._given)
            if problem is not None:
                import sys
                hint = unmatched_parameter_files(sys.argv, self.get_fully_qualified_name())
                raise ParameterError(problem + (f'; {hint}' if hint else ''))
            self._filter = SafetyFilter(cfg)
            self._apply_landing()
            self._hover = HoverController(cfg.vehicle)
            self._msgs = (WrenchStamped, DiagnosticArray, DiagnosticStatus,
                          KeyValue)
            # per-step messages are laid out once; only their fields change
            self._wrench_out = WrenchWriters()
            # with neighbours, their statuses too ('fresh,stale'): without,
            # the same message as before them
            self._status_out = StepStatusWriter(
                f'{self.get_fully_qualified_name()}: step',
                ('slack_m', 'solve_time_us', 'disturbance_n', 'disturbance_bound_n',
                 'tightening_m', 'fence_mode', 'active_faces')
                + (('neighbors',) if self._neighbors else ()))
            self._odom_buf = deque(maxlen=32)        # (stamp_ns, x, t_recv)
            self._last_odom_stamp = None
            self._own_frame = None                   # frame_id of the last valid odom
            self._nb_stepped = False                 # a step since the last /diagnostics
            self._last_cmd_stamp = None
            self._pending = None                     # (msg, wall time)
            self._last_safe = self._filter.hover_command()
            self.counts = {'commands': 0, 'published': 0, 'pass_through': 0,
                           'active': 0, 'relaxed': 0, 'fallback': 0, 'stale': 0,
                           'no_command': 0, 'disabled': 0, 'rejected_odom': 0,
                           'rejected_command': 0, 'unmatched': 0,
                           'param_rejected': 0, 'rescued': 0,
                           'disturbance_beyond_authority': 0,
                           'outside_safe_set': 0, 'late_command': 0, 'gated': 0}
            self._window = dict.fromkeys(self.counts, 0)   # since last /diagnostics
            self._last_cmd_wall = None          # wall time of the last command
            self._answered = -1                 # newest odom stamp answered
            self._silence_answered = -1         # ... by the watchdog
            self._silent = False                # answering for a silent controller
            self._in_step = False               # between taking a command and answering it
            self._times = deque(maxlen=2000)
            self._diag_count = 0
            self._last = None                        # last FilterResult
            self._warned = {}
            self._coerce = double_array_coercion(DOUBLE_ARRAYS)
            self._coerce_str = string_array_coercion(STRING_ARRAYS)
            # one pre-set callback (rclpy concatenates the lists of several)
            self.add_pre_set_parameters_callback(
                lambda params: self._coerce_str(self._coerce(params)))
            self.add_on_set_parameters_callback(self._on_set_parameters)
            self._pub = self.create_publisher(WrenchStamped, 'wrench_safe',
                                              COMMAND_QOS)
            self._status_pub = self.create_publisher(DiagnosticArray,
                                                     'cbf_status', COMMAND_QOS)
            self._diag_pub = self.create_publisher(DiagnosticArray,
                                                   '/diagnostics', 10)
            self._wait_for_subscribers(self._settings['startup_subscribers'])
            self.create_subscription(Odometry, 'odom', self._on_odom, ODOM_QOS,
                                     raw=True)
            self.create_subscription(WrenchStamped, 'wrench_nominal',
                                     self._on_nominal, COMMAND_QOS, raw=True)
            self._subscribe_neighbors(Odometry, WrenchStamped)
            wall = Clock(clock_type=ClockType.STEADY_TIME)
            self._diag_timer = self.create_timer(
                self._settings['diagnostics_period_s'], self._publish_diagnostics,
                clock=wall)
            self._match_timer = self.create_timer(0.005, self._watchdog, clock=wall)
            self._start_markers(wall)
            self.get_logger().info(
                f'filtering with {describe_fence(cfg)}, fence mode {self.fence_mode}, '
                f'solver {cfg.solver}, enabled {self._settings["enabled"]}')
            if self._neighbors:
                self.get_logger().info(
                    f'keeping clear of {describe_neighbors(cfg)}: odometry from '
                    + ', '.join(nb.topic for nb in self._neighbors)
                    + ('; commands from ' + ', '.join(nb.wrench_topic for nb in self._neighbors)
                       if self._neighbors[0].wrench_topic else '; no command topics'))

        # -- neighbours -------------------------------------------------
        def _make_neighbors(self):
            """Resolve and check the neighbours' topics; one NeighborTrack each."""
            s = self._settings
            own = {self.resolve_topic_name(t): f"this node's own {t}"
                   for t in ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status')}
            odom, wrench = check_neighbor_topics(
                s['neighbor_odom_topics'], s['neighbor_wrench_topics'],
                self.resolve_topic_name, own)
            return [NeighborTrack(j, t, wrench[j] if wrench else None)
                    for j, t in enumerate(odom)]

        def _subscribe_neighbors(self, Odometry, WrenchStamped):
            s = self._settings
            for nb, topic in zip(self._neighbors, s['neighbor_odom_topics']):
                self.create_subscription(
                    Odometry, topic, lambda data, nb=nb: self._on_neighbor_odom(nb, data),
                    ODOM_QOS, raw=True)
            for nb, topic in zip(self._neighbors, s['neighbor_wrench_topics']):
                self.create_subscription(
                    WrenchStamped, topic,
                    lambda data, nb=nb: self._on_neighbor_wrench(nb, data),
                    COMMAND_QOS, raw=True)

        def _on_neighbor_odom(self, nb, data):
            """Keep a neighbour's valid state; reject (count, warn) anything else."""
            stamp, _, frame_id, _, vals = parse_odometry(data)
            # its pose must be in this vehicle's world frame (the fence's)
            expected = self._settings['world_frame'] or self._own_frame
            kind = 'frame'
            try:
                self._check_frame(frame_id, expected, 'header.frame_id')
                kind = 'stamp'
                self._check_stamp(stamp, nb.stamp, 'odometry')
                kind = 'invalid'
                x = odometry_fields_to_state(vals)
            except InputRejected as exc:
                nb.reject(kind, str(exc))
                self._warn(f'nb_rejected_{nb.index}',
                           f'rejected odometry from neighbour {nb.topic}: {exc}; keeping '
                           'its last valid state (it goes stale after '
                           'neighbors.timeout_s)')
                return
            nb.x = x
            nb.stamp = stamp

        def _on_neighbor_wrench(self, nb, data):
            """Keep a neighbour's valid command; reject (count, warn) anything else."""
            stamp, _, _, vals = parse_wrench(data)
            try:
                self._check_stamp(stamp, nb.u_stamp, 'command')
                u = wrench_fields_to_command(vals)
            except InputRejected as exc:
                nb.reject('wrench', str(exc))
                self._warn(f'nb_rejected_wrench_{nb.index}',
                           f'rejected command from neighbour {nb.wrench_topic}: {exc}; '
                           'keeping its last valid command')
                return
            nb.u = u
            nb.u_stamp = stamp

        def _neighbor_kw(self, x_stamp):
            """Return step()'s ``neighbors`` argument for a state stamped ``x_stamp`` (ns)."""
            if not self._neighbors:
                return {}
            cfg = self._filter.config
            use = cfg.neighbors.share >= 1.0      # the core uses their motion with share 1
            return {'neighbors': [nb.state(x_stamp, cfg.neighbors.timeout_s, cfg.vehicle,
                                           use) for nb in self._neighbors]}

        def _after_neighbors(self, result, x):
            """Record the step's neighbour statuses and distances; log what changed."""
            if not self._neighbors:
                return
            cfg = self._filter.config.neighbors
            status = result.neighbor_status or tuple(
                nb.classify(cfg.timeout_s) for nb in self._neighbors)
            self._nb_stepped = True
            log = self.get_logger()
            for nb, st in zip(self._neighbors, status):
                prev = nb.status
                nb.stepped(st, x[0:3])
                if st == UNKNOWN:
                    self._warn(f'nb_unknown_{nb.index}', f'no odometry from {nb.topic}: '
                               'separation not enforced', error=True)
                elif st == STALE:
                    if prev != STALE:
                        self._warned.pop(f'nb_stale_{nb.index}', None)    # say it now
                    speed = float(np.linalg.norm(nb.x[3:6]))
                    self._warn(f'nb_stale_{nb.index}',
                               f'odometry from {nb.topic} is {nb.age_s:.2f} s old (> '
                               f'neighbors.timeout_s {cfg.timeout_s:g} s): keeping clear of '
                               f'a ball of radius {cfg.separation_m + speed * nb.age_s:.2f} '
                               f'm growing at its last speed {speed:.2f} m/s')
                elif prev != FRESH:
                    log.info(f'odometry from {nb.topic}: separation {cfg.separation_m:g} m '
                             'enforced')
                if nb.ahead_s > cfg.timeout_s:
                    self._warn(f'nb_ahead_{nb.index}',
                               f'odometry from {nb.topic} is stamped {nb.ahead_s:.2f} s after '
                               "this vehicle's state: do both use the same clock "
                               '(use_sim_time)? Its age is taken as 0')

        def _neighbor_diagnostics(self):
            """Return (level, problems, key/values) of every neighbour for /diagnostics."""
            if not self._neighbors:
                return 0, [], []
            cfg = self._filter.config.neighbors
            ref = self._odom_buf[-1][0] if self._odom_buf else None
            level, problems, kv, statuses = 0, [], [], []
            for nb in self._neighbors:
                status, age = nb.status, nb.age_s
                if not self._nb_stepped:
                    # no step this period: as the next step would see them
                    if nb.x is not None and ref is not None:
                        age = max(0.0, (ref - nb.stamp) * 1e-9)
                    status = nb.classify(cfg.timeout_s, age)
                lvl, texts, items = neighbor_diagnostic(nb, cfg, status, age)
                level = max(level, lvl)
                problems += texts
                kv += items
                statuses.append(status)
                nb.window_rejected = 0
                nb.min_distance_m = math.inf
            self._nb_stepped = False
            head = [('neighbors', ','.join(statuses)),
                    ('neighbor_separation_m', f'{cfg.separation_m:g}'),
                    ('neighbor_timeout_s', f'{cfg.timeout_s:g}'),
                    ('neighbor_share', f'{cfg.share:g}')]
            return level, problems, head + kv

        @property
        def fence_mode(self):
            """Return the filter's fence mode ('takeoff', 'fenced', 'landing')."""
            # a core without fence modes always enforces the whole fence
            return getattr(self._filter, 'fence_mode', FenceMode.FENCED)

        def _apply_landing(self):
            """Hand ``geofence.land`` to the filter (it cannot be on without set_landing)."""
            set_landing = getattr(self._filter, 'set_landing', None)
            if set_landing is not None:
                set_landing(self._settings['land'])

        def _wait_for_subscribers(self, need, timeout_s=5.0):
            """
            Wait until wrench_safe has ``need`` subscribers, the others one.

            Volatile topics reach only the subscribers a publisher has matched
            when it publishes, and only the publisher knows when that is: a
            subscriber that sees this node's endpoints in its graph may still
            be unknown to this node's writers (DDS discovers both ways, each
            at its own pace: seconds when a participant is slow to answer).
            So with ``need`` > 0 nothing goes out, and no input comes in (the
            subscriptions are created afterwards), until this node's own
            writers have matched ``need`` subscribers of wrench_safe and one
            of cbf_status and of /diagnostics (a recorder's): else the
            /diagnostics timer, running from the start, publishes to a
            recorder that is not matched yet, and a restarted filter answers
            before the recorder hears it. Warns and goes on after
            ``timeout_s``. (safe_box_markers is transient local: a late
            subscriber gets it.)
            """
            if need <= 0:
                return
            wanted = ((self._pub, need), (self._status_pub, 1), (self._diag_pub, 1))
            end = time.monotonic() + timeout_s
            while True:
                short = [(p.topic_name, p.get_subscription_count(), n)
                         for p, n in wanted if p.get_subscription_count() < n]
                if not short:
                    return
                if time.monotonic() >= end:
                    self.get_logger().warning(
                        f'after {timeout_s} s, '
                        + ', '.join(f'{t} has {have} subscribers ({n} expected)'
                                    for t, have, n in short)
                        + '; going on (a recorder may miss the first messages)')
                    return
                time.sleep(0.005)

        # -- parameters -------------------------------------------------
        def _on_set_parameters(self, params):
            wrong = dict(self._coerce.wrong)        # lists of the wrong type
            wrong.update(self._coerce_str.wrong)
            self._coerce.wrong.clear()
            self._coerce_str.wrong.clear()
            if wrong:
                self.counts['param_rejected'] += 1
                reason = next(iter(wrong.values()))
                self.get_logger().warning(f'rejected parameter change: {reason}')
                return SetParametersResult(successful=False, reason=reason)
            new = dict(self._values)
            for p in params:
                if p.name == 'use_sim_time':
                    continue
                if p.name not in PARAMETERS:
                    self.counts['param_rejected'] += 1
                    return SetParametersResult(
                        successful=False, reason=f'unknown parameter {p.name}')
                if p.name in READ_AT_START and list(p.value) != list(self._values[p.name]):
                    self.counts['param_rejected'] += 1
                    reason = (f'parameter {p.name}: read at start (the subscriptions are '
                              'made then); restart the node to change it: in force '
                              f'{list(self._values[p.name])!r}, got {list(p.value)!r}')
                    self.get_logger().warning(f'rejected parameter change: {reason}')
                    return SetParametersResult(successful=False, reason=reason)
                new[p.name] = p.value
            given = self._given | {p.name for p in params if p.name in BOX_PARAMETERS}
            try:
                cfg, settings = settings_from_parameters(new)
                problem = fence_problem(new, given)
                if problem is not None:
                    raise ParameterError('parameter geofence.polygon_xy_m: ' + problem)
            except ParameterError as exc:
                self.counts['param_rejected'] += 1
                self.get_logger().warning(f'rejected parameter change: {exc}')
                return SetParametersResult(successful=False, reason=str(exc))
            self._values = new
            self._given = given
            rebuilt = cfg != self._filter.config
            if rebuilt:
                self._filter = SafetyFilter(cfg)
                self._hover = HoverController(cfg.vehicle)
                nbs = describe_neighbors(cfg)
                self.get_logger().info(f'new filter configuration in force: '
                                       f'{describe_fence(cfg)}' + (f', {nbs}' if nbs else ''))
            land_changed = settings['land'] != self._settings['land']
            if land_changed:
                self.get_logger().info('landing: the floor goes down to geofence.ground_z_m'
                                       if settings['land'] else
                                       'landing off: the fence floor again')
            if settings['diagnostics_period_s'] != self._settings['diagnostics_period_s']:
                self._diag_timer.timer_period_ns = int(
                    settings['diagnostics_period_s'] * 1e9)
            self._settings = settings
            if rebuilt or land_changed:     # a rebuilt filter starts with the floor up
                self._apply_landing()
            self._update_markers()
            return SetParametersResult(successful=True)

        # -- markers (RViz, Foxglove): at start and on parameter changes ---
        def _start_markers(self, wall):
            from . import markers
            self._markers = markers
            self._box_marker_pub = self.create_publisher(
                markers.MarkerArray, markers.BOX_MARKER_TOPIC, markers.BOX_MARKER_QOS)
            self._status_marker_pub = self.create_publisher(
                markers.MarkerArray, markers.STATUS_MARKER_TOPIC,
                markers.STATUS_MARKER_QOS)
            self._box_marker_count = 0
            self._box_marker_key = None
            self._marker_counts = dict(self.counts)   # counts at the last status marker
            self._status_timer = self.create_timer(1.0, self._publish_status_marker,
                                                   clock=wall)
            self._status_timer.cancel()
            self._status_period = None
            self._update_markers()

        def _update_markers(self):
            """Republish the box and retime the status marker if they changed."""
            cfg = self._filter.config
            key = (cfg.box, cfg.margin_m, self._settings['world_frame'], cfg.geofence,
                   cfg.obstacles, cfg.vehicle.radius_m)
            if key != self._box_marker_key:
                self._box_marker_key = key
                self._box_marker_pub.publish(self._markers.box_marker_array(
                    cfg.box, cfg.margin_m, self._settings['world_frame'],
                    geofence=cfg.geofence, obstacles=cfg.obstacles,
                    radius_m=cfg.vehicle.radius_m))
                self._box_marker_count += 1
            period = self._settings['status_marker_period_s']
            if period != self._status_period:
                self._status_period = period
                if period > 0.0:
                    self._status_timer.timer_period_ns = int(period * 1e9)
                    self._status_timer.reset()
                else:
                    self._status_timer.cancel()

        def _publish_status_marker(self):
            """Publish the worst status since the last one at the newest position."""
            if not self._odom_buf:
                return                          # nowhere to put it yet
            from builtin_interfaces.msg import Time
            stamp, x = self._odom_buf[-1][:2]
            group = self._markers.worst_status(self.counts, self._marker_counts)
            self._marker_counts = dict(self.counts)
            self._status_marker_pub.publish(self._markers.status_marker_array(
                group, x[0:3], ns_to_stamp(stamp, Time()),
                self._settings['world_frame'],
                lifetime_s=max(1.0, 3.0 * self._status_period)))

        # -- inputs -----------------------------------------------------
        def _warn(self, key, text, error=False):
            """Log a warning (an error) at most once per second per kind."""
            now = time.monotonic()
            if now - self._warned.get(key, -1e9) >= 1.0:
                self._warned[key] = now
                # (rclpy keeps one severity per call site: two calls)
                if error:
                    self.get_logger().error(text)
                else:
                    self.get_logger().warning(text)

        def _check_frame(self, got, expected, what):
            if expected and got != expected:
                raise InputRejected(f'{what} is {got!r}, expected {expected!r}')

        @staticmethod
        def _check_stamp(stamp, last, what):
            """Reject a stamp (ns) older than ``last``."""
            if last is not None and stamp < last:
                raise InputRejected(f'{what} stamp went backwards ({stamp} ns < '
                                    f'{last} ns)')

        def _on_odom(self, data):
            stamp, _, frame_id, child_frame_id, vals = parse_odometry(data)
            try:
                self._check_frame(frame_id, self._settings['world_frame'],
                                  'odometry header.frame_id')
                self._check_frame(child_frame_id, self._settings['body_frame'],
                                  'odometry child_frame_id')
                self._check_stamp(stamp, self._last_odom_stamp, 'odometry')
                x = odometry_fields_to_state(vals)
            except InputRejected as exc:
                self._bump('rejected_odom')
                self._warn('odom', f'rejected odometry: {exc}; keeping the last '
                                   'valid state')
                return
            self._last_odom_stamp = stamp
            self._own_frame = frame_id
            self._odom_buf.append((stamp, x, self.get_clock().now().nanoseconds,
                                   time.monotonic()))
            if self._silent and stamp > self._answered:
                self._answer_silence(stamp, x)
                return
            if self._pending is not None and stamp >= self._pending[2]:
                pending, self._pending = self._pending, None
                self._process(*pending[:3])

        def _on_nominal(self, data):
            stamp, sec_nsec, frame_id, vals = parse_wrench(data)
            try:
                self._check_frame(frame_id, self._settings['body_frame'],
                                  'command header.frame_id')
                self._check_stamp(stamp, self._last_cmd_stamp, 'command')
                u0 = wrench_fields_to_command(vals)
            except InputRejected as exc:
                self._bump('rejected_command')
                self._warn('cmd', f'rejected nominal command: {exc}')
                return
            self._last_cmd_stamp = stamp
            self._last_cmd_wall = time.monotonic()
            if self._silent:
                self._silent = False
                self.get_logger().info('nominal commands are back')
            if stamp <= self._silence_answered:
                # the watchdog already answered this tick for a silent controller
                self._bump('late_command')
                return
            header = (sec_nsec[0], sec_nsec[1], frame_id)
            if self._pending is not None:             # superseded: answer it now
                self._process(*self._pending[:3])
                self._pending = None
            newest = self._odom_buf[-1][0] if self._odom_buf else None
            if ((newest is None or newest < stamp)
                    and self._settings['odom_match_timeout_s'] > 0.0):
                # its state is on the way (also the very first one: a
                # controller that heard tick 0 before this node did must
                # not turn it into a stale-state fallback)
                self._pending = (header, u0, stamp, time.monotonic())
                return
            self._process(header, u0, stamp)

        def _watchdog(self):
            """Flush a command whose odometry never came; answer for a silent controller."""
            now = time.monotonic()
            if self._pending is not None:
                if now - self._pending[3] >= self._settings['odom_match_timeout_s']:
                    pending, self._pending = self._pending, None
                    self._process(*pending[:3])
                return
            if not self._odom_buf or self._settings['on_command_timeout'] != 'hover':
                return
            stamp, x, _, t_wall = self._odom_buf[-1]
            since_cmd = (now - self._last_cmd_wall if self._last_cmd_wall is not None
                         else now - t_wall)
            if (stamp > self._answered and now - t_wall >= self._settings['command_timeout_s']
                    and since_cmd >= self._settings['command_timeout_s']):
                # the controller is silent: answer now and, until it speaks
                # again, answer every odometry as it arrives
                self._silent = True
                self._answer_silence(stamp, x)

        def _answer_silence(self, stamp, x):
            """Publish the filtered built-in hover command for odometry ``stamp``."""
            self._in_step = True                # _emit counts it as 'no_command'
            self._warn('no_command', 'no nominal command for '
                       f"{self._settings['command_timeout_s']} s: answering with the "
                       'filtered built-in level-and-hover controller')
            result = self._filter.step(x, self._hover(stamp * 1e-9, x),
                                       t_s=stamp * 1e-9, **self._neighbor_kw(stamp))
            self._last = result
            self._after_neighbors(result, x)
            sec, nanosec = divmod(stamp, 1_000_000_000)
            header = (sec, nanosec, self._settings['body_frame'])
            self._answered = stamp
            self._silence_answered = stamp
            self._emit(header, result.command, 'no_command', result)

        # -- the step ---------------------------------------------------
        def _state_for(self, stamp):
            """Return (x, matched, age_ns) for a command stamp, or None."""
            if not self._odom_buf:
                return None
            now = self.get_clock().now().nanoseconds
            for s, x, t_recv, _ in reversed(self._odom_buf):
                if s == stamp:
                    return x, True, now - t_recv, s
            s, x, t_recv, _ = self._odom_buf[-1]
            return x, False, now - t_recv, s

        def _bump(self, key, n=1):
            self.counts[key] += n
            self._window[key] += n

        def _stale_command(self):
            mode = self._settings['stale_fallback']
            veh = self._filter.config.vehicle
            if mode == 'hold_last':
                return np.array(self._last_safe)
            if mode == 'zero_thrust':
                return veh.clip([0.0, 0.0, 0.0, 0.0])
            q = self._odom_buf[-1][1][6:10] if self._odom_buf else (0.0, 0.0, 0.0, 1.0)
            return open_loop_hover(veh, q)

        def _process(self, header, u0, stamp):
            self._in_step = True
            self._bump('commands')
            self._answered = max(self._answered, stamp)
            found = self._state_for(stamp)
            filt = self._filter
            result = None
            if found is None or found[2] > self._settings['state_timeout_s'] * 1e9:
                status = 'stale'
                self._warn('stale', 'no fresh odometry (older than '
                           f"{self._settings['state_timeout_s']} s): publishing the "
                           f"'{self._settings['stale_fallback']}' fallback")
                cmd = self._stale_command()
            elif not self._settings['enabled']:
                status = 'disabled'
                cmd = filt.config.vehicle.clip(u0)
            else:
                x, matched, _, x_stamp = found
                if not matched:
                    self._bump('unmatched')
                # the odometry's stamp feeds the disturbance observer
                result = filt.step(x, u0, t_s=x_stamp * 1e-9, **self._neighbor_kw(x_stamp))
                self._last = result
                self._after_neighbors(result, x)
                cmd = result.command
                status = result.status.value
                self._bump('rescued', int(result.rescued))
                self._bump('gated', int(result.gated))
                if result.status in (FilterStatus.RELAXED, FilterStatus.FALLBACK):
                    self._warn(status, f'filter {status}: slack {result.slack_m:.3g} m, '
                                       f'the CBF guarantee is off for this step')
            self._emit(header, cmd, status, result)

        def _emit(self, header, cmd, status, result):
            """Publish a command (header: sec, nanosec, frame_id) and its status."""
            if not all(math.isfinite(v) for v in cmd):    # cannot happen; never NaN
                cmd = self._filter.hover_command()
                status = 'fallback'
            # the status first: a lockstep simulator moves to the next tick
            # (and its /clock) on the command, and a recorder in simulation
            # time must log the status in the tick it belongs to; the
            # bookkeeping follows while the simulator steps
            sec, nanosec, frame_id = header
            self._publish_status(header, status, result)
            self._pub.publish(self._wrench_out.pack(frame_id, sec, nanosec, cmd))
            self._last_safe = cmd
            self._bump(status)
            self._bump('published')
            self._in_step = False
            if result is not None:
                self._times.append(result.solve_time_s)
                if result.disturbance_beyond_authority:
                    self._bump('disturbance_beyond_authority')
                    self._warn('authority', 'the estimated external force '
                               f'{np.round(result.disturbance_n, 2).tolist()} N is more '
                               'than the rotors can hold the vehicle against')
                if not in_safe_set(result):
                    self._bump('outside_safe_set')
                    self._warn('outside', 'the state is outside the safe set (box or '
                               'C_1 violated, or no command meets every row); the '
                               'filter drives it back with the least relaxation')

        def _publish_status(self, header, status, result):
            slack = result.slack_m if result is not None else float('nan')
            solve = result.solve_time_s * 1e6 if result is not None else float('nan')
            if result is not None:
                d, b = result.disturbance_n, result.disturbance_bound_n
                # nothing is at its bound when the nominal passes (the
                # active faces cost a pass over the rows)
                active = ('' if result.status is FilterStatus.PASS_THROUGH
                          else ' '.join(result.active_faces))
                extra = (f'{d[0]:.4g} {d[1]:.4g} {d[2]:.4g}',
                         f'{b[0]:.4g} {b[1]:.4g} {b[2]:.4g}',
                         f'{result.tightening_m:.4g}',
                         getattr(result, 'fence_mode', None) or self.fence_mode, active)
            else:
                extra = ('nan nan nan', 'nan nan nan', 'nan', self.fence_mode, '')
            if self._neighbors:         # as of the last step
                extra += (','.join(nb.status for nb in self._neighbors),)
            self._status_pub.publish(self._status_out.pack(
                header[0], header[1], header[2], _LEVEL[status], status,
                (repr(float(slack)), f'{solve:.1f}') + extra))

        def close(self):
            """Write the publish counts if the orchestrator asked for them."""
            # a stop (SIGINT) that came between taking a command and
            # publishing its answer: that one command went unanswered
            self.counts['stopped_mid_step'] = int(self._in_step)
            write_stats(self, {self._pub.topic_name: self.counts['published'],
                               self._status_pub.topic_name: self.counts['published'],
                               self._diag_pub.topic_name: self._diag_count,
                               self._box_marker_pub.topic_name: self._box_marker_count})

        # -- diagnostics ------------------------------------------------
        def _publish_diagnostics(self):
            DiagnosticArray, DiagnosticStatus, KeyValue = self._msgs[1:]
            c = self.counts
            w = self._window
            res = self._last
            times = np.array(self._times) * 1e6 if self._times else None
            level, text = diagnostic_level(w, self._settings['enabled'])
            nb_level, nb_problems, nb_kv = self._neighbor_diagnostics()
            if nb_problems:
                text = '; '.join(([text] if level else []) + nb_problems)
                level = max(level, nb_level)
            self._window = dict.fromkeys(self.counts, 0)
            st = DiagnosticStatus()
            st.name = f'{self.get_fully_qualified_name()}: safety filter'
            st.hardware_id = self.get_namespace()
            st.level = bytes([level])
            st.message = text
            cfg = self._filter.config
            kv = [('status', res.status.value if res else 'none'),
                  ('fence_mode', self.fence_mode),
                  ('fence', describe_fence(cfg)),
                  ('in_safe_set', str(in_safe_set(res)) if res else 'unknown'),
                  ('active_faces', ' '.join(res.active_faces) if res else ''),
                  ('min_barrier', f'{res.min_barrier:.6g}' if res else 'nan'),
                  ('slack_m', f'{res.slack_m:.6g}' if res else 'nan'),
                  ('solve_time_median_us',
                   f'{np.median(times):.1f}' if times is not None else 'nan'),
                  ('solve_time_p99_us',
                   f'{np.percentile(times, 99):.1f}' if times is not None else 'nan'),
                  ('solve_time_max_us',
                   f'{times.max():.1f}' if times is not None else 'nan'),
                  ('disturbance_n', ' '.join(f'{v:.4g}' for v in res.disturbance_n)
                   if res else 'nan nan nan'),
                  ('disturbance_bound_n', ' '.join(f'{v:.4g}' for v in res.disturbance_bound_n)
                   if res else 'nan nan nan'),
                  ('tightening_m', f'{res.tightening_m:.4g}' if res else 'nan')]
            kv += nb_kv
            kv += [(f'count_{k}', str(v)) for k, v in c.items()]
            st.values = [KeyValue(key=k, value=v) for k, v in kv]
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            arr.status = [st]
            self._diag_pub.publish(arr)
            self._diag_count += 1

    return CbfFilterNode()


make_node.node_name = NODE_NAME


def main(args=None):
    """Run the cbf_filter node (console script entry point)."""
    import sys
    return sys.exit(run_node(make_node, args))


if __name__ == '__main__':
    main()
