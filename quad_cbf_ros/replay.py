"""
``quad_cbf_replay``: replay a recorded bag into a fresh filter and compare.

Reads ``odom``, ``wrench_nominal`` and ``wrench_safe`` of a bag recorded by
``quad_cbf_run``, feeds the odometry and the nominal commands (and
``/clock``) tick by tick into a freshly started ``cbf_filter`` process with
the bag's parameters (``<run>/params/cbf_filter.yaml`` next to
``<run>/bag``, or ``--params FILE``), captures its ``wrench_safe`` and
compares each with the recorded one. ``--core`` replays into the ROS-free
core instead of a node. Exit code 0 when every message matches to
``--tolerance`` (default 1e-9) and none is missing, 1 otherwise; the report
names the first diverging message.

Examples::

    quad_cbf_replay out/spiral/bag
    quad_cbf_replay test/data/replay/bag --core
    quad_cbf_replay out/spiral/bag --params other_box.yaml --json report.json
"""

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np


def load_bag(bag_dir, namespace=''):
    """
    Return {odom, nominal, safe}: lists of (stamp_ns, value) in bag order.

    And ``fence_mode``: {stamp_ns: the fence mode the recorded cbf_status
    reports for that step} (empty when the bag has no cbf_status).
    """
    from .bag import read_bag, topic_counts
    prefix = '/' + namespace.strip('/') + '/' if namespace.strip('/') else '/'
    want = {prefix + 'odom': 'odom', prefix + 'wrench_nominal': 'nominal',
            prefix + 'wrench_safe': 'safe'}
    out = {v: [] for v in want.values()}
    out['fence_mode'] = {}
    status_topic = prefix + 'cbf_status'
    status = [status_topic] if status_topic in topic_counts(bag_dir) else []
    for topic, _, msg in read_bag(bag_dir, list(want) + status):
        if topic == status_topic:          # a DiagnosticArray, the step's stamp
            st = msg.header.stamp
            mode = next((kv.value for s in msg.status[:1] for kv in s.values
                         if kv.key == 'fence_mode'), None)
            if mode:
                out['fence_mode'][st.sec * 1_000_000_000 + st.nanosec] = mode
            continue
        st = msg.header.stamp
        stamp = st.sec * 1_000_000_000 + st.nanosec
        if want[topic] == 'odom':
            out['odom'].append((stamp, _odom_from_rosbags(msg)))
        else:
            out[want[topic]].append((stamp, _wrench_from_rosbags(msg)))
    return out


def _odom_from_rosbags(m):
    """Return the raw Odometry fields (13,) as recorded (body twist)."""
    p, o = m.pose.pose.position, m.pose.pose.orientation
    lv, av = m.twist.twist.linear, m.twist.twist.angular
    return np.array((p.x, p.y, p.z, o.x, o.y, o.z, o.w, lv.x, lv.y, lv.z,
                     av.x, av.y, av.z)), m.header.frame_id, m.child_frame_id


def _wrench_from_rosbags(m):
    f, t = m.wrench.force, m.wrench.torque
    return np.array((f.z, t.x, t.y, t.z)), m.header.frame_id


def default_params(bag_dir):
    """Return the cbf_filter parameter file recorded next to the bag."""
    return os.path.join(os.path.dirname(os.path.abspath(bag_dir.rstrip('/'))),
                        'params', 'cbf_filter.yaml')


def parameter_values(path):
    """
    Return the cbf_filter parameters of a ROS 2 parameter file.

    Every block whose key applies to a ``cbf_filter`` node in some
    namespace (``/**``, ``/**/cbf_filter``, ``/ns/cbf_filter``, as the run's
    and the shipped files are keyed), merged in file order.
    """
    import yaml
    with open(path, encoding='utf-8') as fh:
        data = yaml.safe_load(fh) or {}
    out, found = {}, False
    for key, block in data.items():
        last = str(key).rstrip('/').split('/')[-1]
        if last in ('cbf_filter', '**', '*'):
            out.update((block or {}).get('ros__parameters', {}))
            found = True
    if not found:
        raise ValueError(f'{path}: no cbf_filter parameters')
    return out


def _ticks(rec):
    """Pair odometry and nominal commands by stamp, in stamp order."""
    nominal = dict(rec['nominal'])
    return [(s, o, nominal[s]) for s, o in rec['odom'] if s in nominal]


def replay_core(rec, params_path):
    """Feed the recorded ticks into the ROS-free core; return {stamp: u}."""
    from .core.filter.safety_filter import SafetyFilter
    from .nodes.cbf_filter_node import PARAMETERS, settings_from_parameters
    from .nodes.common import odometry_fields_to_state
    values = {k: v for k, (v, _) in PARAMETERS.items()}
    values.update({k: v for k, v in parameter_values(params_path).items()
                   if k in PARAMETERS})
    cfg, _ = settings_from_parameters(values)
    filt = SafetyFilter(cfg)
    out = {}
    modes = rec.get('fence_mode', {})
    for stamp, (raw, _, _), (u0, _) in _ticks(rec):
        x = odometry_fields_to_state(tuple(float(v) for v in raw))
        # a landing the run commanded (geofence.land), as recorded
        landing = modes.get(stamp) == 'landing'
        if landing != (filt.fence_mode == 'landing'):
            filt.set_landing(landing)
        # as the node does: the odometry's stamp feeds the observer
        out[stamp] = filt.step(x, u0, t_s=stamp * 1e-9).command
    return out


def _fill_odom(msg, raw):
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    lv, av = msg.twist.twist.linear, msg.twist.twist.angular
    (p.x, p.y, p.z, o.x, o.y, o.z, o.w, lv.x, lv.y, lv.z, av.x, av.y, av.z) = \
        (float(v) for v in raw)


def replay_node(rec, params_path, timeout_s=5.0, log_path=None):
    """Feed the recorded ticks into a fresh cbf_filter process; return {stamp: u}."""
    from .orchestrator import resolve_executable, ros_environment, stop_process_group
    env = ros_environment()
    os.environ.update({k: env[k] for k in ('ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'ROS_DOMAIN_ID', 'RMW_IMPLEMENTATION')})
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rosgraph_msgs.msg import Clock
    from .nodes.common import CLOCK_QOS, COMMAND_QOS, make_executor, ns_to_stamp, ODOM_QOS
    ns = f'/replay_{os.getpid()}'
    log = open(log_path or os.devnull, 'wb')
    proc = subprocess.Popen(resolve_executable('cbf_filter')
                            + ['--ros-args', '--params-file', params_path,
                               '-p', 'use_sim_time:=true', '-r', f'__ns:={ns}'],
                            env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node('quad_cbf_replay', namespace=ns, context=ctx)
    ex = make_executor(context=ctx)
    ex.add_node(node)
    got = {}

    def on_safe(m):
        w = m.wrench
        got[m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec] = \
            np.array((w.force.z, w.torque.x, w.torque.y, w.torque.z))

    clock_pub = node.create_publisher(Clock, '/clock', CLOCK_QOS)
    odom_pub = node.create_publisher(Odometry, 'odom', ODOM_QOS)
    cmd_pub = node.create_publisher(WrenchStamped, 'wrench_nominal', COMMAND_QOS)
    node.create_subscription(WrenchStamped, 'wrench_safe', on_safe, COMMAND_QOS)
    try:
        end = time.monotonic() + 60.0
        while (node.count_subscribers(f'{ns}/wrench_nominal') < 1
               or node.count_publishers(f'{ns}/wrench_safe') < 1):
            if proc.poll() is not None:
                raise RuntimeError(f'cbf_filter exited with code {proc.poll()}')
            if time.monotonic() > end:
                raise RuntimeError('cbf_filter did not come up within 60 s')
            ex.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            ex.spin_once(timeout_sec=0.05)
        clk, od, cmd = Clock(), Odometry(), WrenchStamped()
        for stamp, (raw, frame, child), (u0, cframe) in _ticks(rec):
            ns_to_stamp(stamp, clk.clock)
            clock_pub.publish(clk)
            ns_to_stamp(stamp, od.header.stamp)
            od.header.frame_id, od.child_frame_id = frame, child
            _fill_odom(od, raw)
            odom_pub.publish(od)
            ns_to_stamp(stamp, cmd.header.stamp)
            cmd.header.frame_id = cframe
            cmd.wrench.force.z = float(u0[0])
            cmd.wrench.torque.x, cmd.wrench.torque.y, cmd.wrench.torque.z = \
                (float(v) for v in u0[1:])
            cmd_pub.publish(cmd)
            deadline = time.monotonic() + timeout_s
            while stamp not in got and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        stop_process_group(proc)
        log.close()
    return got


def compare(recorded, replayed, tolerance=1e-9):
    """
    Compare recorded and replayed commands, message by message.

    Returns a report dict: counts, missing stamps, largest difference and
    the first message whose difference exceeds ``tolerance`` (its index,
    stamp, recorded and replayed commands).
    """
    rec = list(recorded)
    missing = [s for s, _ in rec if s not in replayed]
    diffs = [(i, s, u, replayed[s]) for i, (s, u) in enumerate(rec) if s in replayed]
    err = [float(np.abs(u - v).max()) for _, _, u, v in diffs]
    first = None
    for (i, s, u, v), e in zip(diffs, err):
        if e > tolerance:
            first = {'index': i, 'stamp_ns': s, 't_s': s * 1e-9, 'difference': e,
                     'recorded': u.tolist(), 'replayed': v.tolist()}
            break
    return {'messages': len(rec), 'replayed': len(diffs), 'missing': len(missing),
            'first_missing_stamp_ns': missing[0] if missing else None,
            'max_difference': max(err) if err else 0.0,
            'diverging': int(sum(e > tolerance for e in err)),
            'tolerance': tolerance, 'first_divergence': first,
            'identical': not missing and (not err or max(err) <= tolerance)}


def main(argv=None):
    """Entry point of quad_cbf_replay; returns the exit code."""
    p = argparse.ArgumentParser(prog='quad_cbf_replay', description=__doc__.split('\n\n')[1])
    p.add_argument('bag', help='bag directory (rosbag2, MCAP)')
    p.add_argument('--params', default=None, metavar='FILE',
                   help='cbf_filter parameter file (default: ../params/cbf_filter.yaml)')
    p.add_argument('--core', action='store_true',
                   help='replay into the ROS-free core instead of a cbf_filter node')
    p.add_argument('--namespace', default='', help='namespace the bag was recorded in')
    p.add_argument('--tolerance', type=float, default=1e-9)
    p.add_argument('--json', default=None, metavar='FILE', help='write the report here')
    args = p.parse_args(argv)
    # both replays import rclpy: keep DDS on this machine unless told otherwise
    from .orchestrator import ros_environment
    env = ros_environment()
    for key in ('ROS_AUTOMATIC_DISCOVERY_RANGE', 'ROS_DOMAIN_ID'):
        os.environ.setdefault(key, env[key])
    params = args.params or default_params(args.bag)
    if not os.path.isfile(params):
        print(f'quad_cbf_replay: no parameter file {params}', file=sys.stderr)
        return 2
    rec = load_bag(args.bag, args.namespace)
    if args.core:
        replayed = replay_core(rec, params)
    else:
        replayed = replay_node(rec, params)
    report = compare([(s, u) for s, (u, _) in rec['safe']], replayed, args.tolerance)
    report.update({'bag': args.bag, 'params': params,
                   'target': 'core' if args.core else 'cbf_filter node'})
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as fh:
            json.dump(report, fh, indent=2)
    first = report['first_divergence']
    print(f"{report['target']}: {report['replayed']}/{report['messages']} messages, "
          f"{report['missing']} missing, max difference {report['max_difference']:.3g}"
          + ('' if first is None else
             f"; first divergence at message {first['index']} (t = {first['t_s']:.3f} s): "
             f"recorded {np.round(first['recorded'], 6).tolist()}, replayed "
             f"{np.round(first['replayed'], 6).tolist()}"))
    return 0 if report['identical'] else 1


if __name__ == '__main__':
    sys.exit(main())
