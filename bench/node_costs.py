"""
What one tick costs inside each node, and what a cold wake-up does to it.

In one process, no DDS traffic between nodes (publishers have no
subscribers): CPU time (``time.thread_time_ns``) per call of

* the ``cbf_filter`` callbacks fed 4000 pre-serialised odometry/command pairs
  of the spiral (30..50 s: half pass-through, half active), and the filter
  step alone;
* the ``pd_tracker`` callback and the tracker alone on the same states;
* ``PyBulletQuadSim.step`` (five physics steps) with the state conversion;
* CDR parsing and writing of an Odometry (``quad_cbf_ros.nodes.cdr``) against
  rclpy's ``deserialize_message`` / ``serialize_message``;
* a raw 76-byte publish and ``np.cross``, back to back and after a 2 ms sleep
  (cold caches: what every tick of a lockstep node sees on a busy machine).

Example::

    python bench/node_costs.py --json out/node_costs.json
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '57')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402


def _cpu_us(fn, args_list):
    """Return the median CPU time (us) of fn(*args) over args_list."""
    out = []
    for args in args_list:
        t0 = time.thread_time_ns()
        fn(*args)
        out.append(time.thread_time_ns() - t0)
    return float(np.median(out)) * 1e-3, float(np.mean(out)) * 1e-3


def _cold_us(fn, n=400, sleep_s=0.002):
    """Return the median CPU time (us) of fn() back to back and after a sleep."""
    warm, cold = [], []
    for _ in range(n):
        t0 = time.thread_time_ns()
        fn()
        warm.append(time.thread_time_ns() - t0)
    for _ in range(n):
        time.sleep(sleep_s)
        t0 = time.thread_time_ns()
        fn()
        cold.append(time.thread_time_ns() - t0)
    return float(np.median(warm)) * 1e-3, float(np.median(cold)) * 1e-3


def main(argv=None):
    """Measure and print; write the JSON report."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--json', required=True, metavar='FILE')
    args = p.parse_args(argv)
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.core.scenarios.simulation import run_offline
    from quad_cbf_ros.nodes import cbf_filter_node, nominal_nodes
    from quad_cbf_ros.nodes.cdr import OdometryWriter, parse_odometry, WrenchWriter
    from quad_cbf_ros.nodes.common import COMMAND_QOS, state_to_odometry_fields

    sc = load_scenario('spiral').with_overrides(duration_s=50.0)
    log = run_offline(sc)
    xs, us = log.state[6000:10000], log.u_nom[6000:10000]
    ow, ww = OdometryWriter('world', 'base_link'), WrenchWriter('base_link')
    odoms, cmds = [], []
    for k, (x, u) in enumerate(zip(xs, us)):
        sec, nanosec = divmod(1_000_000_000 + k * 5_000_000, 1_000_000_000)
        pose7, twist6 = state_to_odometry_fields(x)
        odoms.append((ow.pack(sec, nanosec, pose7, twist6),))
        cmds.append((ww.pack(sec, nanosec, u),))
    report = {}
    rclpy.init()
    try:
        box = sc.filter_config.box          # the fence, explicit: no default box
        filt = cbf_filter_node.make_node(parameter_overrides=[
            Parameter('odom_match_timeout_s', value=0.0),
            Parameter('safe_box.min', value=[float(v) for v in box.min_m]),
            Parameter('safe_box.max', value=[float(v) for v in box.max_m])])
        t_odom, t_cmd = [], []
        for (o,), (c,) in zip(odoms, cmds):
            t0 = time.thread_time_ns()
            filt._on_odom(o)
            t1 = time.thread_time_ns()
            filt._on_nominal(c)
            t_cmd.append(time.thread_time_ns() - t1)
            t_odom.append(t1 - t0)
        report['cbf_filter_odom_us'] = float(np.median(t_odom)) * 1e-3
        report['cbf_filter_command_us_median_mean'] = (float(np.median(t_cmd)) * 1e-3,
                                                       float(np.mean(t_cmd)) * 1e-3)
        from quad_cbf_ros.core.filter.safety_filter import SafetyFilter
        sf = SafetyFilter(sc.filter_config)
        report['filter_step_us_median_mean'] = _cpu_us(sf.step, list(zip(xs, us)))
        nom = nominal_nodes.make_pd_tracker()
        report['pd_tracker_odom_us'] = _cpu_us(nom._on_odom, odoms)[0]
        report['pd_tracker_controller_us'] = _cpu_us(
            nom._controller, [(1.0 + 0.005 * k, x) for k, x in enumerate(xs)])[0]
        data = serialize_message(WrenchStamped())
        pub = filt.create_publisher(WrenchStamped, 'node_costs_probe', COMMAND_QOS)
        report['publish_76_bytes_us_warm_cold'] = _cold_us(lambda: pub.publish(data))
        filt.destroy_node()
        nom.destroy_node()
    finally:
        rclpy.try_shutdown()
    a, b = np.ones(3), np.arange(3.0)
    report['np_cross_us_warm_cold'] = _cold_us(lambda: np.cross(a, b))
    odom_bytes = odoms[0][0]
    report['odometry_parse_us_cdr_rclpy'] = (
        _cpu_us(parse_odometry, odoms[:2000])[0],
        _cpu_us(lambda d: deserialize_message(d, Odometry), odoms[:2000])[0])
    msg = deserialize_message(odom_bytes, Odometry)
    pose7, twist6 = state_to_odometry_fields(xs[0])
    report['odometry_write_us_cdr_rclpy'] = (
        _cpu_us(ow.pack, [(1, 2, pose7, twist6)] * 2000)[0],
        _cpu_us(serialize_message, [(msg,)] * 2000)[0])
    try:
        from quad_cbf_ros.sim.pybullet_sim import PyBulletQuadSim
    except ImportError:
        PyBulletQuadSim = None
    if PyBulletQuadSim is not None:
        with PyBulletQuadSim(sc.vehicle, sc.initial_state) as sim:
            def tick(u):
                state_to_odometry_fields(sim.step(u, 5))
            report['quad_sim_step_5_physics_us'] = _cpu_us(tick, [(u,) for u in us[:2000]])[0]
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, 'w', encoding='utf-8') as fh:
        json.dump(report, fh, indent=2, sort_keys=True)
    for k, v in sorted(report.items()):
        print(f'{k:40s} {v}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
