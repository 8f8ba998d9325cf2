"""
Shared pieces of the ROS 2 node adapters: QoS, conversions, parameters.

Everything here is thin: messages are converted to the core's plain numpy
types and back, and parameters are validated by building the core's frozen
dataclasses. rclpy is imported here and in the node modules only.

QoS (chosen on purpose):

* Commands (``wrench_nominal``, ``wrench_safe``) and the per-step status:
  reliable, keep-last 200, volatile. A command must not be dropped silently
  (the lockstep simulator waits for it, and every command is accounted for),
  and the depth rides out a scheduling stall of 0.2 s at 1 kHz without a
  loss (with 50, a 1 kHz stream on two shared cores lost messages); it is
  shallow on the time scale of the vehicle and only fills when the filter
  falls behind. Volatile: a command from before a node (re)started is stale
  by definition.
* Odometry: reliable, keep-last 200, for the same reasons; the filter only
  uses the newest state or the one whose stamp matches the command.
  Reliable rather than best-effort because in lockstep every tick's state
  must arrive; on one host the cost is negligible. (A reliable subscription
  does not match a best-effort publisher: an estimator publishing best
  effort needs a remap through a reliable relay, or a reliable publisher.)
* ``/clock``: reliable, keep-last 200 on the publisher (rclpy's time source
  subscribes best effort, depth 1; the recorder reliably; the depth only
  sizes the publisher's history):
  in lockstep the simulator publishes it on every tick, at 1 kHz and more
  when the graph runs faster than 5x real time, and with 10 a subscriber
  that fell ten ticks behind (the recorder, on a loaded machine) lost ticks.
  ``/diagnostics``: reliable, keep-last 10.
"""

import array
import json
import math
import os
import re

import numpy as np
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                       ReliabilityPolicy)

from ..core.model.rotation import rotation_matrix

COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
ODOM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200,
                       reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.VOLATILE)

#: |norm(q) - 1| above this rejects an odometry quaternion as non-unit
QUATERNION_NORM_TOLERANCE = 1e-3
#: |force.x|, |force.y| above this (N) rejects a nominal command
LATERAL_FORCE_TOLERANCE_N = 1e-6


def stamp_to_ns(stamp):
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns, stamp):
    """Write integer nanoseconds ``ns`` into the Time message ``stamp``."""
    stamp.sec = int(ns // 1_000_000_000)
    stamp.nanosec = int(ns % 1_000_000_000)
    return stamp


class InputRejected(ValueError):
    """A message failed validation; the text says why."""


def odometry_to_state(msg):
    """
    Convert nav_msgs/Odometry (REP 105) to the core's flat state (13,).

    The pose is in ``header.frame_id`` (world, z up); the twist is in
    ``child_frame_id`` (body). The body linear velocity is rotated into the
    world frame; the body angular velocity is the body rates (p, q, r).

    Raises
    ------
    InputRejected
        Non-finite values or a quaternion whose norm is not 1 (within
        QUATERNION_NORM_TOLERANCE).

    """
    p = msg.pose.pose.position
    o = msg.pose.pose.orientation
    lv = msg.twist.twist.linear
    av = msg.twist.twist.angular
    return odometry_fields_to_state((p.x, p.y, p.z, o.x, o.y, o.z, o.w, lv.x, lv.y,
                                     lv.z, av.x, av.y, av.z))


def odometry_fields_to_state(vals):
    """
    Convert raw Odometry fields to the flat state (13,).

    ``vals`` = (position xyz, orientation xyzw, body linear velocity xyz,
    body angular velocity xyz), as in the message. Same checks as
    :func:`odometry_to_state`; usable without ROS messages (bag replay).
    """
    if not all(math.isfinite(v) for v in vals):
        raise InputRejected('odometry has a NaN or Inf value')
    q = np.array(vals[3:7], dtype=float)
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise InputRejected(f'odometry quaternion has norm {n:.6g}, not 1')
    q /= n
    v_world = rotation_matrix(q) @ np.array(vals[7:10], dtype=float)
    return np.array((vals[0], vals[1], vals[2], v_world[0], v_world[1], v_world[2],
                     q[0], q[1], q[2], q[3], vals[10], vals[11], vals[12]),
                    dtype=float)


def state_to_odometry_fields(x):
    """
    Return the Odometry numbers of a flat state (REP 105 frames).

    Returns
    -------
    tuple
        ``(pose7, twist6)``: position xyz and orientation xyzw; body linear
        velocity xyz and body angular velocity xyz (all float).

    """
    R = rotation_matrix(x[6:10])
    v_body = R.T @ x[3:6]
    pose7 = tuple(float(v) for v in x[0:3]) + tuple(float(v) for v in x[6:10])
    twist6 = tuple(float(v) for v in v_body) + tuple(float(v) for v in x[10:13])
    return pose7, twist6


def state_to_odometry(x, msg):
    """Fill nav_msgs/Odometry ``msg`` from a flat state (REP 105 frames)."""
    pose7, twist6 = state_to_odometry_fields(x)
    pose = msg.pose.pose
    pose.position.x, pose.position.y, pose.position.z = pose7[0:3]
    o = pose.orientation
    o.x, o.y, o.z, o.w = pose7[3:7]
    tw = msg.twist.twist
    tw.linear.x, tw.linear.y, tw.linear.z = twist6[0:3]
    tw.angular.x, tw.angular.y, tw.angular.z = twist6[3:6]
    return msg


def wrench_to_command(msg):
    """
    Convert geometry_msgs/WrenchStamped (body frame) to u = [f_T, tau] (4,).

    ``force.z`` is the collective thrust f_T (N); ``force.x`` and ``force.y``
    must be zero (a quadrotor cannot push sideways); ``torque`` is in N m.

    Raises
    ------
    InputRejected
        Non-finite values or a lateral force.

    """
    f = msg.wrench.force
    t = msg.wrench.torque
    return wrench_fields_to_command((f.x, f.y, f.z, t.x, t.y, t.z))


def wrench_fields_to_command(vals):
    """
    Convert raw wrench fields (force xyz, torque xyz) to u = [f_T, tau] (4,).

    Same checks as :func:`wrench_to_command`; usable without ROS messages.
    """
    if not all(math.isfinite(v) for v in vals):
        raise InputRejected('wrench has a NaN or Inf value')
    fx, fy = vals[0], vals[1]
    if abs(fx) > LATERAL_FORCE_TOLERANCE_N or abs(fy) > LATERAL_FORCE_TOLERANCE_N:
        raise InputRejected(f'wrench has a lateral force ({fx:.6g}, {fy:.6g}) N; '
                            'force.x and force.y must be 0')
    return np.array(vals[2:6])


def command_to_wrench(u, msg):
    """Fill geometry_msgs/WrenchStamped ``msg`` from u = [f_T, tau] (4,)."""
    w = msg.wrench
    w.force.x = 0.0
    w.force.y = 0.0
    w.force.z = float(u[0])
    w.torque.x, w.torque.y, w.torque.z = float(u[1]), float(u[2]), float(u[3])
    return msg


# -- parameters -----------------------------------------------------------

class ParameterError(ValueError):
    """A node parameter is invalid; the text names it."""


def _expect(name, expected, value):
    return ParameterError(f'parameter {name}: expected {expected}, got {value!r}')


def as_float(name, value):
    """Check a parameter holds a finite number (int accepted); return float."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _expect(name, 'a number', value)
    out = float(value)
    if not math.isfinite(out):
        raise _expect(name, 'a finite number', value)
    return out


def as_floats(name, value, length):
    """Check a parameter holds ``length`` finite numbers; return a tuple."""
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
        raise _expect(name, f'a list of {length} numbers', value)
    vals = list(value)
    if len(vals) != length:
        raise _expect(name, f'a list of {length} numbers', vals)
    return tuple(as_float(f'{name}[{i}]', v) for i, v in enumerate(vals))


def as_bool(name, value):
    """Check a parameter holds a boolean."""
    if not isinstance(value, bool):
        raise _expect(name, 'true or false', value)
    return value


def as_str(name, value):
    """Check a parameter holds a string."""
    if not isinstance(value, str):
        raise _expect(name, 'a string', value)
    return value


def as_int(name, value):
    """Check a parameter holds an integer."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise _expect(name, 'an integer', value)
    return value


#: VehicleParams field -> ROS parameter name (the one naming of both)
VEHICLE_PARAMETER_NAMES = {
    'mass_kg': 'vehicle.mass', 'inertia_kgm2': 'vehicle.inertia',
    'u_min': 'limits.u_min', 'u_max': 'limits.u_max',
    'rotor_positions_m': 'vehicle.rotor_positions_m',
    'rotor_directions': 'vehicle.rotor_directions',
    'km_over_kf_m': 'vehicle.km_over_kf_m',
    'rotor_thrust_min_n': 'limits.rotor_thrust_min_n',
    'rotor_thrust_max_n': 'limits.rotor_thrust_max_n',
    'motor_time_constant_s': 'vehicle.motor_time_constant_s',
    'radius_m': 'vehicle.radius_m',
}
_VEHICLE_DESCRIPTIONS = {
    'mass_kg': 'Vehicle mass, kg (> 0).',
    'inertia_kgm2': 'Diagonal of the body inertia, kg m^2 (> 0).',
    'u_min': 'Input lower bounds [f_T N, tau_x, tau_y, tau_z N m].',
    'u_max': 'Input upper bounds [f_T N, tau_x, tau_y, tau_z N m].',
    'rotor_positions_m': 'Rotor positions in the body x-y plane, m: '
                         '[x1, y1, x2, y2, x3, y3, x4, y4] (default: the '
                         "'+' frame of eq. (3)).",
    'rotor_directions': "Sign of each rotor's drag torque about body z, "
                        '+1 or -1.',
    'km_over_kf_m': 'Rotor drag torque per newton of thrust k_M/k_F, m (> 0).',
    'rotor_thrust_min_n': 'Smallest thrust of one rotor, N (>= 0).',
    'rotor_thrust_max_n': 'Largest thrust of one rotor, N.',
    'motor_time_constant_s': "First-order lag of each rotor's thrust, s (>= 0; "
                             '0: instantaneous).',
    'radius_m': 'Radius of a ball around the centre that holds the vehicle, '
                'props included, m (>= 0; 0: a point): the fence is shrunk and '
                'every obstacle grown by it.',
}
#: groups of vehicle fields a node may declare
VEHICLE_BODY = ('mass_kg', 'inertia_kgm2', 'u_min', 'u_max')
VEHICLE_ROTORS = VEHICLE_BODY + ('rotor_positions_m', 'rotor_directions',
                                 'km_over_kf_m', 'rotor_thrust_min_n',
                                 'rotor_thrust_max_n', 'motor_time_constant_s')
#: the filter's: the rotors and the vehicle's size
VEHICLE_FILTER = VEHICLE_ROTORS + ('radius_m',)


def vehicle_parameters(fields=VEHICLE_ROTORS):
    """
    Return the parameter table entries of VehicleParams ``fields``.

    ``{ros name: (default, description)}`` with the core's defaults (the
    one source of defaults); lists flattened for ROS (rotor positions as
    8 numbers, directions as integers).
    """
    from ..core.model.vehicle import VehicleParams
    veh = VehicleParams()
    out = {}
    for f in fields:
        value = getattr(veh, f)
        if f == 'rotor_positions_m':
            value = [float(c) for p in value for c in p]
        elif f == 'rotor_directions':
            value = [int(d) for d in value]
        else:
            value = as_list(value)
        out[VEHICLE_PARAMETER_NAMES[f]] = (value, _VEHICLE_DESCRIPTIONS[f])
    return out


def vehicle_from_parameters(v):
    """Build VehicleParams from the vehicle.* and limits.* parameters present in v."""
    from ..core.model.vehicle import VehicleParams
    kw = {}
    try:
        for field, name in VEHICLE_PARAMETER_NAMES.items():
            if name not in v:
                continue
            if field in ('inertia_kgm2', 'u_min', 'u_max', 'rotor_directions'):
                kw[field] = as_floats(name, v[name],
                                      3 if field == 'inertia_kgm2' else 4)
            elif field == 'rotor_positions_m':
                kw[field] = as_floats(name, v[name], 8)
            else:
                kw[field] = as_float(name, v[name])
        return VehicleParams(**kw)
    except ParameterError:
        raise
    except ValueError as exc:
        text = str(exc)          # the core names its fields; say the ROS names
        for core, ros in VEHICLE_PARAMETER_NAMES.items():
            if text.startswith(core):
                text = ros + text[len(core):]
                break
        raise ParameterError(f'parameter {text}') from None


def vehicle_to_parameters(vehicle, fields=VEHICLE_ROTORS):
    """Return {ros name: value} of a VehicleParams (the inverse of the above)."""
    out = {}
    for f in fields:
        value = getattr(vehicle, f)
        if f == 'rotor_positions_m':
            value = [float(c) for p in value for c in p]
        elif f == 'rotor_directions':
            value = [int(d) for d in value]
        elif isinstance(value, tuple):
            value = [float(c) for c in value]
        out[VEHICLE_PARAMETER_NAMES[f]] = value
    return out


def as_double_array(name, value):
    """
    Check a parameter holds a list of numbers; return it as a list of floats.

    rcl reads an empty YAML list (and ``-p name:=[]``) as "not set" (None)
    and rclpy infers an empty list as a byte array: both are the empty
    list here. Integers (a file written without decimals) become floats.
    """
    if value is None:
        return []
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, array.array)):
        raise _expect(name, 'a list of numbers', value)
    vals = list(value)
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in vals):
        raise _expect(name, 'a list of numbers', vals)
    return [float(v) for v in vals]


def as_string_array(name, value):
    """
    Check a parameter holds a list of strings; return it as a list.

    As for :func:`as_double_array`, an empty list arrives as "not set"
    (None) from a file or ``-p name:=[]``, or as an empty byte, bool or
    double array from rclpy's inference or the command line: all are the
    empty list here.
    """
    if value is None:
        return []
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple, array.array)):
        raise _expect(name, 'a list of strings', value)
    vals = list(value)
    if any(not isinstance(v, str) for v in vals):
        raise _expect(name, 'a list of strings', vals)
    return vals


def declare_all(node, spec, double_arrays=(), string_arrays=()):
    """
    Declare every parameter of ``spec`` and refuse unknown overrides.

    ``spec`` maps name -> (default, description). Parameters are declared
    with dynamic typing so a wrong type reaches our validation (which names
    it) rather than failing inside rclpy; but the names in
    ``double_arrays`` (lists that may be empty) are declared statically as
    double arrays, so that an empty list is a double array rather than a
    parameter of no type (see :func:`as_double_array`; pair with
    :func:`double_array_coercion` for runtime sets); likewise the names in
    ``string_arrays`` as string arrays (:func:`as_string_array`). Returns
    {name: value}.

    Raises
    ------
    ParameterError
        A parameter file or command line set a name that is not in spec,
        or something other than a list of numbers for a double array.

    """
    from rcl_interfaces.msg import ParameterDescriptor, ParameterType
    from rclpy.parameter import Parameter
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    unknown = sorted(n for n in overrides
                     if n not in spec and n != 'use_sim_time')
    if unknown:
        raise ParameterError(
            f'unknown parameter(s) {unknown} for node {node.get_name()}; '
            f'known: {sorted(spec)}')
    values = {}
    arrays = {name: (as_double_array, Parameter.Type.DOUBLE_ARRAY,
                     ParameterType.PARAMETER_DOUBLE_ARRAY) for name in double_arrays}
    arrays.update({name: (as_string_array, Parameter.Type.STRING_ARRAY,
                          ParameterType.PARAMETER_STRING_ARRAY) for name in string_arrays})
    for name, (default, description) in spec.items():
        if name in arrays:
            check, ptype, msg_type = arrays[name]
            given = overrides.get(name)
            value = check(name, default if given is None else given.value)
            desc = ParameterDescriptor(description=description, type=msg_type)
            node.declare_parameter(name, ptype, desc, ignore_override=True)
            node.set_parameters([Parameter(name, ptype, value)])
            values[name] = value
            continue
        desc = ParameterDescriptor(description=description, dynamic_typing=True)
        values[name] = node.declare_parameter(name, default, desc).value
    return values


def double_array_coercion(names):
    """
    Return a pre-set-parameters callback that makes ``names`` double arrays.

    For ``Node.add_pre_set_parameters_callback``: an empty list of any
    type, a "not set" value (which rclpy would take as undeclaring the
    parameter) and a list of integers become double arrays before rclpy
    checks the declared type. Anything else would be refused by rclpy in
    words that do not name the parameter: it becomes ``[nan]`` and the
    callback's ``wrong`` dict ({name: our one-line reason}, reset on every
    call) tells the on-set callback to refuse it with that reason.
    """
    from rclpy.parameter import Parameter
    return _array_coercion(names, Parameter.Type.DOUBLE_ARRAY, as_double_array,
                           [math.nan])


def string_array_coercion(names):
    """
    Return a pre-set-parameters callback that makes ``names`` string arrays.

    As :func:`double_array_coercion`, for lists of strings: an empty list
    of any type and a "not set" value become an empty string array; a
    value that is not a list of strings becomes ``['']`` and the callback's
    ``wrong`` dict ({name: our one-line reason}, reset on every call)
    tells the on-set callback to refuse it with that reason.
    """
    from rclpy.parameter import Parameter
    return _array_coercion(names, Parameter.Type.STRING_ARRAY, as_string_array, [''])


def _array_coercion(names, array_type, convert, bad):
    """
    Return the pre-set callback of the two above: ``names`` made ``array_type``.

    ``convert(name, value)`` gives the list or raises ParameterError, after
    which the value is ``bad`` and the reason is in the callback's ``wrong``.
    """
    from rclpy.parameter import Parameter

    def coerce(params):
        coerce.wrong.clear()
        out = []
        for p in params:
            if p.name in names and p.type_ != array_type:
                try:
                    value = convert(p.name, p.value)
                except ParameterError as exc:
                    coerce.wrong[p.name] = str(exc)
                    value = list(bad)
                p = Parameter(p.name, array_type, value)
            out.append(p)
        return out
    coerce.wrong = {}
    return coerce


def node_key_matches(key, fully_qualified_name):
    """
    Tell whether a parameter file's node key applies to a node.

    As rcl matches them: a key without a leading ``/`` is absolute, ``*``
    stands for one name and ``/**`` for any number of namespaces.
    """
    key = '/' + str(key).lstrip('/')
    pattern = ''
    for seg in key.split('/')[1:]:
        if seg == '**':
            pattern += '(/[^/]+)*'
        else:
            pattern += '/' + '[^/]+'.join(re.escape(p) for p in seg.split('*'))
    return re.fullmatch(pattern, fully_qualified_name) is not None


def unmatched_parameter_files(argv, fully_qualified_name):
    """
    Return a line on ``--params-file`` files none of whose keys fit the node.

    A file keyed ``cbf_filter:`` does not apply to ``/quad1/cbf_filter``
    (rcl matches the fully qualified name): the node then runs on its
    defaults. None when every file has a key that applies (or there is none).
    """
    import yaml
    paths = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == '--params-file']
    out = []
    for path in paths:
        try:
            with open(path, encoding='utf-8') as fh:
                data = yaml.safe_load(fh) or {}
        except (OSError, yaml.YAMLError):
            continue
        keys = [str(k) for k in data] if isinstance(data, dict) else []
        if keys and not any(node_key_matches(k, fully_qualified_name) for k in keys):
            out.append(f'{path} holds parameters for {keys}, which do not apply to '
                       f"this node {fully_qualified_name} (key them '/**:' for any "
                       f"namespace, or '{fully_qualified_name}:')")
    return '; '.join(out) or None


def as_list(value):
    """Return tuples and arrays as lists, for ROS parameter defaults."""
    if isinstance(value, (tuple, list, np.ndarray)):
        return [float(v) for v in value]
    return value


def write_stats(node, published):
    """Write {'published': {...}, 'counts': {...}} to $QUAD_CBF_STATS_FILE."""
    path = os.environ.get('QUAD_CBF_STATS_FILE')
    if not path:
        return
    try:
        with open(path, 'w', encoding='utf-8') as fh:
            json.dump({'node': node.get_fully_qualified_name(),
                       'published': published, 'counts': node.counts}, fh,
                      indent=2, sort_keys=True)
    except OSError as exc:
        node.get_logger().error(f'cannot write stats to {path}: {exc}')


def explain_parameter_file_error(argv):
    """
    Name the parameter behind rcl's refusal of a parameter file, if we can.

    rcl rejects a file whose list mixes types (``[1, 4, 5.0, 5]``, or a
    string among numbers) before the node exists, naming only a line
    number. This reads the ``--params-file`` arguments and returns a line
    naming such parameters, or None.
    """
    import yaml
    paths = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == '--params-file']
    found = []
    for path in paths:
        try:
            with open(path, encoding='utf-8') as fh:
                data = yaml.safe_load(fh) or {}
        except (OSError, yaml.YAMLError) as exc:
            return f'cannot read parameter file {path}: {exc}'
        for block in data.values():
            params = (block or {}).get('ros__parameters', {}) if isinstance(block, dict) else {}
            for key, value in params.items():
                if isinstance(value, list) and len({type(v) for v in value}) > 1:
                    found.append(f'parameter {key}: expected a list of one type '
                                 f'(e.g. all floats: write 1.0, not 1), got {value!r} '
                                 f'in {path}')
    return '; '.join(found) or None


def make_executor(context=None):
    """
    Return the executor the nodes spin with.

    ``rclpy.experimental.EventsExecutor`` when available (a C++ event queue:
    the lockstep round trip costs about a third less CPU than with the
    SingleThreadedExecutor), else the SingleThreadedExecutor. The
    MultiThreadedExecutor is never used: on two cores its thread hand-offs
    cost 150-300 ms per round trip. ``QUAD_CBF_EXECUTOR=single`` forces the
    SingleThreadedExecutor. Always driven with ``spin_once`` from the main
    thread (the EventsExecutor's ``spin()`` from another thread is known to
    deliver nothing and ignore SIGTERM).
    """
    from rclpy.executors import SingleThreadedExecutor
    if os.environ.get('QUAD_CBF_EXECUTOR', 'events') != 'single':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:
            pass
    return SingleThreadedExecutor(context=context)


def spin_until_shutdown(executor, context=None):
    """Spin with ``spin_once`` until the context shuts down."""
    import rclpy
    while rclpy.ok(context=context):
        executor.spin_once(timeout_sec=0.1)


class _profiled:
    """
    Profile the block with cProfile when ``$QUAD_CBF_PROFILE_DIR`` is set.

    The statistics go to ``<dir>/<node name>.<pid>.prof`` (read them with
    ``python -m pstats``); nothing happens otherwise.
    """

    def __init__(self, name):
        self._dir = os.environ.get('QUAD_CBF_PROFILE_DIR')
        self._name = name
        self._prof = None

    def __enter__(self):
        if self._dir:
            import cProfile
            self._prof = cProfile.Profile()
            self._prof.enable()
        return self

    def __exit__(self, *exc):
        if self._prof is not None:
            self._prof.disable()
            os.makedirs(self._dir, exist_ok=True)
            self._prof.dump_stats(os.path.join(
                self._dir, f'{self._name}.{os.getpid()}.prof'))
        return False


def run_node(make_node, args=None, executor_factory=None):
    """
    Run a node with the Jazzy boilerplate and return the exit code.

    ``make_node()`` builds the node after ``rclpy.init``; a ParameterError
    raised there is reported in one line and gives exit code 2. A node with
    a ``spin(executor)`` method drives its own loop (the lockstep
    simulator); others are spun until shutdown. ``close()`` runs on the way
    out, whatever happened.
    """
    import sys
    import rclpy
    from rclpy.executors import ExternalShutdownException
    name = getattr(make_node, 'node_name', 'quad_cbf_ros')
    try:
        rclpy.init(args=args)
    except Exception as exc:  # noqa: BLE001 - rcl refuses the command line
        text = ' '.join(str(exc).split())
        hint = explain_parameter_file_error(sys.argv if args is None else args)
        rclpy.logging.get_logger(name).fatal(
            f'refusing to start: {hint or text}')
        return 2
    node = None
    code = 0
    try:
        node = make_node()
        executor = (executor_factory or make_executor)()
        executor.add_node(node)
        spin = getattr(node, 'spin', None)
        with _profiled(name):
            if spin is not None:
                spin(executor)
            else:
                spin_until_shutdown(executor)
    except ParameterError as exc:
        # one clear line, then exit: a node must not run on bad parameters
        rclpy.logging.get_logger(name).fatal(f'refusing to start: {exc}')
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            code = code or getattr(node, 'exit_code', 0)
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code
