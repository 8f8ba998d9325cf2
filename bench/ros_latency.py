"""
Latency and load benchmark of a running cbf_filter node in another process.

Publishes ``odom`` and ``wrench_nominal`` (same stamp) at ``--rate-hz`` for
``--duration-s`` into a free-running ``cbf_filter`` started as its own
process, and times each ``wrench_safe`` from the publish of its nominal to
its arrival. Reports median / p99 / max latency, lost and reordered
messages, whether the latency drifts (a growing queue would), and the
filter process's CPU use. Optionally (``--lockstep-rtf``) also runs the full
lockstep spiral through ``quad_cbf_run`` and reports its real-time factor.

Examples::

    python bench/ros_latency.py --json out/ros_latency.json
    python bench/ros_latency.py --rate-hz 1000 --duration-s 30 --json out/ros_load.json
    python bench/ros_latency.py --lockstep-rtf --json out/ros_latency.json

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '57')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402


def cpu_seconds(pid):
    """Return user + system CPU seconds of a process (Linux /proc)."""
    with open(f'/proc/{pid}/stat', encoding='ascii') as fh:
        fields = fh.read().rsplit(')', 1)[1].split()
    ticks = os.sysconf('SC_CLK_TCK')
    return (int(fields[11]) + int(fields[12])) / ticks


def child_pids(pid):
    """Return pid and its descendants (the node may run under a shell)."""
    out = [pid]
    try:
        kids = open(f'/proc/{pid}/task/{pid}/children', encoding='ascii').read().split()
    except OSError:
        kids = []
    for k in kids:
        out += child_pids(int(k))
    return out


def run_latency(rate_hz, duration_s, states):
    """Drive a filter process; return the measurement dict."""
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from quad_cbf_ros.nodes.common import (COMMAND_QOS, make_executor, ns_to_stamp,
                                           ODOM_QOS, state_to_odometry)
    from quad_cbf_ros.orchestrator import (resolve_executable, ros_environment,
                                           stop_process_group)

    env = ros_environment()
    params = os.path.join(ROOT, 'config', 'cbf_filter.yaml')
    log = tempfile.NamedTemporaryFile(prefix='cbf_filter_', suffix='.log', delete=False)
    proc = subprocess.Popen(resolve_executable('cbf_filter')
                            + ['--ros-args', '--params-file', params,
                               '-r', '__ns:=/bench'],
                            env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    rclpy.init()
    node = rclpy.create_node('latency_probe', namespace='/bench')
    ex = make_executor()
    ex.add_node(node)
    sent = {}
    received = []

    def on_safe(msg):
        received.append((msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                         time.perf_counter_ns()))

    odom_pub = node.create_publisher(Odometry, 'odom', ODOM_QOS)
    cmd_pub = node.create_publisher(WrenchStamped, 'wrench_nominal', COMMAND_QOS)
    node.create_subscription(WrenchStamped, 'wrench_safe', on_safe, COMMAND_QOS)
    try:
        end = time.monotonic() + 60
        while (node.count_subscribers('/bench/wrench_nominal') < 1
               or node.count_publishers('/bench/wrench_safe') < 1):
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError('cbf_filter did not come up; see ' + log.name)
            ex.spin_once(timeout_sec=0.05)
        warm = time.monotonic() + 1.0
        while time.monotonic() < warm:
            ex.spin_once(timeout_sec=0.05)
        pids = child_pids(proc.pid)
        cpu0 = sum(cpu_seconds(p) for p in pids)
        odom, cmd = Odometry(), WrenchStamped()
        odom.header.frame_id, odom.child_frame_id = 'world', 'base_link'
        cmd.header.frame_id = 'base_link'
        n = int(rate_hz * duration_s)
        period_ns = int(1e9 / rate_hz)
        t0 = time.perf_counter_ns()
        wall0 = time.monotonic()
        for k in range(n):
            due = t0 + k * period_ns
            # pace with sleep, then take what arrived: a busy spin here would
            # eat the core the filter needs
            ahead = (due - time.perf_counter_ns()) * 1e-9
            if ahead > 0.0:
                time.sleep(ahead)
            ex.spin_once(timeout_sec=0.0)
            stamp = 1_000_000_000 + k * period_ns
            x, u = states[k % len(states)]
            ns_to_stamp(stamp, odom.header.stamp)
            state_to_odometry(x, odom)
            ns_to_stamp(stamp, cmd.header.stamp)
            cmd.wrench.force.z = float(u[0])
            cmd.wrench.torque.x, cmd.wrench.torque.y, cmd.wrench.torque.z = \
                (float(v) for v in u[1:])
            odom_pub.publish(odom)
            sent[stamp] = time.perf_counter_ns()
            cmd_pub.publish(cmd)
            ex.spin_once(timeout_sec=0.0)
        wall = time.monotonic() - wall0
        drain = time.monotonic() + 2.0
        while len(received) < n and time.monotonic() < drain:
            ex.spin_once(timeout_sec=0.01)
        cpu1 = sum(cpu_seconds(p) for p in child_pids(proc.pid))
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        stop_process_group(proc)
    stamps = [s for s, _ in received]
    lat = np.array([(t - sent[s]) * 1e-6 for s, t in received if s in sent])
    reordered = int(np.sum(np.diff(stamps) <= 0)) if len(stamps) > 1 else 0
    tenth = max(1, len(lat) // 10)
    return {
        'rate_hz': rate_hz, 'duration_s': duration_s, 'sent': n,
        'received': len(received), 'lost': n - len(set(stamps) & set(sent)),
        'reordered': reordered,
        'median_ms': float(np.median(lat)), 'p90_ms': float(np.percentile(lat, 90)),
        'p99_ms': float(np.percentile(lat, 99)), 'max_ms': float(lat.max()),
        'first_tenth_median_ms': float(np.median(lat[:tenth])),
        'last_tenth_median_ms': float(np.median(lat[-tenth:])),
        'publish_wall_s': wall, 'achieved_rate_hz': n / wall,
        'filter_cpu_percent': 100.0 * (cpu1 - cpu0) / wall,
        'filter_log': log.name,
    }


def make_states():
    """Return (state, nominal) pairs of a spiral run near and at the walls."""
    from quad_cbf_ros.core.scenario import load_scenario
    from quad_cbf_ros.core.simulation import run_offline
    sc = load_scenario('spiral').with_overrides(duration_s=60.0)
    log = run_offline(sc)
    keep = slice(6000, 12000)        # 30..60 s: half pass-through, half active
    return list(zip(log.state[keep], log.u_nom[keep]))


def run_lockstep_rtf():
    """Run the full lockstep spiral through quad_cbf_run; return its timing."""
    out = tempfile.mkdtemp(prefix='rtf_')
    cmd = [sys.executable, '-m', 'quad_cbf_ros.run', '--scenario', 'spiral',
           '--quiet', '--no-plots', '--out', out]
    env = dict(os.environ, PYTHONPATH=ROOT)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(proc.stdout + proc.stderr)
    m = json.load(open(os.path.join(out, 'metrics.json'), encoding='utf-8'))
    return {'command': ' '.join(cmd[1:]), 'sim_time_s': m['sim_time_s'],
            'process_wall_s': wall, 'real_time_factor': m['sim_time_s'] / wall,
            'loop_real_time_factor': m.get('loop_real_time_factor'),
            'startup_wall_s': m.get('startup_wall_s'),
            'lockstep_misses': m.get('lockstep_misses'), 'out': out}


def main(argv=None):
    """Run the benchmark and write the JSON report."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--json', required=True, metavar='FILE', help='report file')
    p.add_argument('--rate-hz', type=float, default=500.0)
    p.add_argument('--duration-s', type=float, default=10.0)
    p.add_argument('--lockstep-rtf', action='store_true',
                   help='also time the full lockstep spiral (80 s of simulation)')
    args = p.parse_args(argv)
    report = {'command': ' '.join([os.path.basename(sys.argv[0])] + (argv or sys.argv[1:])),
              'cpu_count': os.cpu_count(), 'python': platform.python_version(),
              'rmw': os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp'),
              'executor': os.environ.get('QUAD_CBF_EXECUTOR', 'events')}
    report.update(run_latency(args.rate_hz, args.duration_s, make_states()))
    if args.lockstep_rtf:
        report['lockstep'] = run_lockstep_rtf()
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, 'w', encoding='utf-8') as fh:
        json.dump(report, fh, indent=2, sort_keys=True)
    keys = ('median_ms', 'p99_ms', 'max_ms', 'lost', 'reordered', 'filter_cpu_percent')
    print(', '.join(f'{k} {report[k]:.3g}' if isinstance(report[k], float)
                    else f'{k} {report[k]}' for k in keys))
    if 'lockstep' in report:
        print(f"lockstep spiral: real-time factor {report['lockstep']['real_time_factor']:.2f}"
              f" (loop {report['lockstep']['loop_real_time_factor']:.2f})")
    return 0


if __name__ == '__main__':
    sys.exit(main())
