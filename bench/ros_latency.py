"""
Latency, load and lockstep speed of the ROS graph, against bare rclpy nodes.

**Latency** (always): publishes ``odom`` and ``wrench_nominal`` (same stamp)
at ``--rate-hz`` for ``--duration-s`` into a node in its own process and
times each ``wrench_safe`` from the publish of its nominal to its arrival.
The probe blocks in the executor (``spin_once`` with the time left until the
next send) and timestamps each answer in its subscription callback, so an
answer is timed when it arrives, not when the probe next looks. Measured in
turn, with the same probe, messages and QoS:

* ``filter``: ``cbf_filter`` with ``config/cbf_filter.yaml``;
* ``echo``: a bare rclpy node (``bench/bare_nodes.py echo``, same executor,
  QoS and message types, raw CDR like ``cbf_filter``) answering every
  nominal with a copy: the floor of rclpy + DDS on this machine;
* ``echo_typed``: the same echo with rclpy message objects (what taking and
  publishing Python messages costs).

Each reports median / p90 / p99 / max latency, lost and reordered answers,
whether the latency drifts (a growing queue would) and the node's CPU use;
the report gives the ratio of the filter's median (and p99) to the echo's,
and of its median to the typed echo's.

**Lockstep** (``--lockstep-rtf``): the spiral through ``run_ros`` three times
over, alternating: the real graph (``quad_sim`` with PyBullet, ``pd_tracker``,
``cbf_filter``, each its own process) and the bare chain
(``bench/bare_nodes.py``: the same three processes, node names, parameter
files, topics, message types, QoS and lockstep pattern, no work), raw and
typed. All three record the same bag through the orchestrator's recorder.
Reports each real-time factor (the loop alone, and the whole run with start-up
and the log), the ratio real / bare, lockstep misses, bag completeness, and
the CPU each process spent per tick during the loop (all threads, and the
main thread alone).

Examples::

    python bench/ros_latency.py --json out/ros_latency.json
    python bench/ros_latency.py --rate-hz 1000 --duration-s 30 --json out/ros_load.json
    python bench/ros_latency.py --lockstep-rtf --json out/ros_latency.json
    python bench/ros_latency.py --lockstep-rtf --repeat 3 --json out/ros_latency.json

DDS stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
"""

import argparse
import json
import os
import platform
import struct
import subprocess
import sys
import tempfile
import threading
import time

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', '57')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

BARE = os.path.join(ROOT, 'bench', 'bare_nodes.py')
LATENCY_TARGETS = ('filter', 'echo', 'echo_typed')
CHAINS = ('real', 'bare', 'bare_typed')
#: stamps of the measured messages start here (warm-up messages come before)
FIRST_STAMP_NS = 1_000_000_000
WARMUP_MESSAGES = 200
_STAMP = struct.Struct('<iI')
_TICK_S = 1.0 / os.sysconf('SC_CLK_TCK')


def cpu_seconds(pid, tid=None):
    """Return user + system CPU seconds of a process (or one of its threads)."""
    path = f'/proc/{pid}/stat' if tid is None else f'/proc/{pid}/task/{tid}/stat'
    with open(path, encoding='ascii') as fh:
        fields = fh.read().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) * _TICK_S


def child_pids(pid):
    """Return pid and its descendants (the node may run under a shell)."""
    out = [pid]
    kids = []
    try:
        for task in os.listdir(f'/proc/{pid}/task'):
            with open(f'/proc/{pid}/task/{task}/children', encoding='ascii') as fh:
                kids += fh.read().split()
    except OSError:
        pass
    for k in kids:
        out += child_pids(int(k))
    return out


def _stats(lat_ms):
    lat = np.asarray(lat_ms)
    if len(lat) == 0:
        return {'median_ms': float('nan'), 'p90_ms': float('nan'),
                'p99_ms': float('nan'), 'max_ms': float('nan'),
                'first_tenth_median_ms': float('nan'),
                'last_tenth_median_ms': float('nan')}
    tenth = max(1, len(lat) // 10)
    return {'median_ms': float(np.median(lat)), 'p90_ms': float(np.percentile(lat, 90)),
            'p99_ms': float(np.percentile(lat, 99)), 'max_ms': float(lat.max()),
            'first_tenth_median_ms': float(np.median(lat[:tenth])),
            'last_tenth_median_ms': float(np.median(lat[-tenth:]))}


def _target_argv(target, namespace):
    from quad_cbf_ros.orchestrator import resolve_executable
    ros = ['--ros-args', '-r', f'__ns:={namespace}']
    if target == 'filter':
        # the shipped file gives the fence (cbf_filter refuses to start without
        # one); keyed '/**', it applies in the namespace
        params = os.path.join(ROOT, 'config', 'cbf_filter.yaml')
        return resolve_executable('cbf_filter') + ros[:1] + ['--params-file', params] + ros[1:]
    if target == 'echo':
        return [sys.executable, BARE, 'echo'] + ros
    if target == 'echo_typed':
        return [sys.executable, BARE, '--typed', 'echo'] + ros
    raise ValueError(f'unknown target {target!r}')


def _messages(states, period_ns, first_ns, count):
    """Return the (odom, nominal) CDR bytes of ``count`` sends from ``first_ns``."""
    from quad_cbf_ros.nodes.cdr import OdometryWriter, WrenchWriter
    from quad_cbf_ros.nodes.common import state_to_odometry_fields
    odom_w, cmd_w = OdometryWriter('world', 'base_link'), WrenchWriter('base_link')
    out = []
    for k in range(count):
        x, u = states[k % len(states)]
        sec, nanosec = divmod(first_ns + k * period_ns, 1_000_000_000)
        pose7, twist6 = state_to_odometry_fields(x)
        out.append((odom_w.pack(sec, nanosec, pose7, twist6), cmd_w.pack(sec, nanosec, u)))
    return out


def run_latency(rate_hz, duration_s, states, target='filter', burst=False,
                drain_s=5.0, quiet_s=1.0):
    """
    Drive ``target`` (a LATENCY_TARGETS name) in its own process; return its figures.

    The probe publishes pre-serialised odometry and nominal commands on the
    same QoS as the nodes, blocks in ``spin_once`` until the next send is
    due, and timestamps every answer in its callback. ``burst``: publish
    all ``rate_hz * duration_s`` pairs back to back (stamped ``1 / rate_hz``
    apart) instead: what the queues absorb, whatever the machine's speed.
    After the warm-up and after the last send it waits for the answers, up
    to ``drain_s``, until none came for ``quiet_s``.
    """
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from quad_cbf_ros.nodes.common import COMMAND_QOS, make_executor, ODOM_QOS
    from quad_cbf_ros.orchestrator import ros_environment, stop_process_group

    from quad_cbf_ros.nodes.cdr import parse_wrench

    namespace = f'/bench_{target}'
    env = ros_environment()
    log = tempfile.NamedTemporaryFile(prefix=f'{target}_', suffix='.log', delete=False)
    # the node's own counts (commands taken, answers published) on its way out
    stats_file = log.name[:-4] + '.stats.json'
    env['QUAD_CBF_STATS_FILE'] = stats_file
    proc = subprocess.Popen(_target_argv(target, namespace), env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('latency_probe', namespace=namespace, context=context)
    ex = make_executor(context=context)
    ex.add_node(node)
    n = int(round(rate_hz * duration_s))
    period_ns = int(round(1e9 / rate_hz))
    warm = _messages(states, period_ns, FIRST_STAMP_NS - WARMUP_MESSAGES * period_ns,
                     WARMUP_MESSAGES)
    msgs = _messages(states, period_ns, FIRST_STAMP_NS, n)
    sent = np.zeros(n, dtype=np.int64)
    received = []                       # (stamp_ns, arrival perf_counter_ns)
    clock = time.perf_counter_ns

    bad = []                            # stamps of answers that are not finite

    def on_safe(data):
        t = clock()
        sec, nanosec = _STAMP.unpack_from(data, 4)
        received.append((sec * 1_000_000_000 + nanosec, t))
        if not all(np.isfinite(parse_wrench(data)[3])):
            bad.append(received[-1][0])

    odom_pub = node.create_publisher(Odometry, 'odom', ODOM_QOS)
    cmd_pub = node.create_publisher(WrenchStamped, 'wrench_nominal', COMMAND_QOS)
    node.create_subscription(WrenchStamped, 'wrench_safe', on_safe, COMMAND_QOS, raw=True)

    def send(batch, t0, record, paced=True):
        for k, (odom, cmd) in enumerate(batch):
            due = t0 + k * period_ns
            while paced:                # block in the executor until the send is due
                left = due - clock()
                if left <= 0:
                    break
                ex.spin_once(timeout_sec=left * 1e-9)
            odom_pub.publish(odom)
            if record:
                sent[k] = clock()
            cmd_pub.publish(cmd)

    def drain_answers(count, since_ns):
        # wait for the answers: all ``count`` of them, or until none came for
        # quiet_s (the node is idle then: the next batch meets no backlog,
        # and stopping it cuts no step short), at most drain_s
        drain = time.monotonic() + drain_s
        while len(received) < count and time.monotonic() < drain:
            ex.spin_once(timeout_sec=0.01)
            last = received[-1][1] if received else since_ns
            if clock() - last > quiet_s * 1e9:
                break

    try:
        end = time.monotonic() + 60
        while (node.count_subscribers(f'{namespace}/wrench_nominal') < 1
               or node.count_subscribers(f'{namespace}/odom') < 1
               or node.count_publishers(f'{namespace}/wrench_safe') < 1):
            if proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f'{target} did not come up; see {log.name}')
            ex.spin_once(timeout_sec=0.05)
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            ex.spin_once(timeout_sec=0.05)
        send(warm, clock(), False)
        drain_answers(WARMUP_MESSAGES, clock())
        warm_answers = len(received)
        received.clear()
        pids = child_pids(proc.pid)
        cpu0 = sum(cpu_seconds(p) for p in pids)
        wall0, wall0_ns = time.monotonic(), clock()
        send(msgs, clock() + period_ns, True, paced=not burst)
        wall = time.monotonic() - wall0
        drain_answers(n, wall0_ns)
        cpu1 = sum(cpu_seconds(p) for p in child_pids(proc.pid))
    finally:
        node.destroy_node()
        ex.shutdown()
        rclpy.try_shutdown(context=context)
        stop_process_group(proc)
    index = {FIRST_STAMP_NS + k * period_ns: k for k in range(n)}
    stamps = [s for s, _ in received if s in index]
    lat = [(t - sent[index[s]]) * 1e-6 for s, t in received if s in index]
    reordered = int(np.sum(np.diff(stamps) <= 0)) if len(stamps) > 1 else 0
    got = np.zeros(n, dtype=bool)
    got[[index[s] for s in stamps]] = True
    arrivals = np.array([t for s, t in received if s in index], dtype=np.int64)
    out = {'target': target, 'rate_hz': rate_hz, 'duration_s': duration_s, 'sent': n,
           'burst': burst, 'received': len(stamps), 'lost': n - len(set(stamps)),
           'duplicates': len(stamps) - len(set(stamps)),
           'unknown_stamps': sum(1 for s, _ in received if s not in index),
           'reordered': reordered, 'publish_wall_s': wall, 'achieved_rate_hz': n / wall,
           'cpu_percent': 100.0 * (cpu1 - cpu0) / wall, 'node_log': log.name,
           # where answers went missing: (first send index, count) of each run
           'lost_runs': _runs(~got),
           # the probe's own stalls (a send later than due) and the longest
           # silence between answers, both ms
           'max_send_late_ms': float(np.max(np.diff(sent)) * 1e-6 - 1e3 / rate_hz)
           if n > 1 else float('nan'),
           'max_answer_gap_ms': float(np.max(np.diff(arrivals)) * 1e-6)
           if len(arrivals) > 1 else float('nan')}
    out.update(_stats(lat))
    out['filter_cpu_percent'] = out['cpu_percent']      # the key the tests read
    out['non_finite_answers'] = len(bad)
    out['node_counts'] = _read_counts(stats_file)
    # where what was lost went missing: before the node took it (its input
    # queue overflowed) or after it answered (the probe's queue)
    c = out['node_counts']
    if c is not None and 'published' in c:
        out['node_published'] = c['published'] - warm_answers
        out['lost_after_node'] = out['node_published'] - len(received)
        if 'commands' in c:
            taken = (c['commands'] + c.get('late_command', 0)
                     + c.get('rejected_command', 0) - WARMUP_MESSAGES)
            out['lost_before_node'] = n - taken
    return out


def _read_counts(path):
    """Return the ``counts`` a node wrote to its stats file, or None."""
    try:
        with open(path, encoding='utf-8') as fh:
            return json.load(fh).get('counts')
    except (OSError, ValueError):
        return None
    finally:
        if os.path.exists(path):
            os.unlink(path)


def _runs(mask):
    """Return [first, length] of each run of True in a boolean array."""
    idx = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return [[int(a), int(b - a)] for a, b in zip(idx[::2], idx[1::2])]


def make_states():
    """Return (state, nominal) pairs of a spiral run near and at the walls."""
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.core.scenarios.simulation import run_offline
    sc = load_scenario('spiral').with_overrides(duration_s=60.0)
    log = run_offline(sc)
    keep = slice(6000, 12000)        # 30..60 s: half pass-through, half active
    return list(zip(log.state[keep], log.u_nom[keep]))


class CpuSampler:
    """Sample the CPU of this process's children (and its own) every 20 ms."""

    NAMES = ('quad_sim', 'cbf_filter', 'pd_tracker', 'barrel_roll')

    def __init__(self, period_s=0.02):
        """Start sampling in a daemon thread."""
        self._period_s = period_s
        self._latest = {}
        self._names = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _name(self, pid):
        if pid not in self._names:
            try:
                with open(f'/proc/{pid}/cmdline', 'rb') as fh:
                    argv = fh.read().decode('utf-8', 'replace').split('\0')
            except OSError:
                argv = []
            name = next((n for n in self.NAMES if any(n in a for a in argv)), None)
            if name is None:
                return None         # not a node, or forked and not exec'd yet
            self._names[pid] = name
        return self._names[pid]

    def sample(self):
        """Read every process now; return {name: (process s, main thread s)}."""
        me = os.getpid()
        out = {'recorder (orchestrator)': (cpu_seconds(me), cpu_seconds(me, me))}
        for pid in child_pids(me)[1:]:
            name = self._name(pid)
            if name is None:
                continue
            try:
                out[name] = (cpu_seconds(pid), cpu_seconds(pid, pid))
            except OSError:
                pass
        with self._lock:
            self._latest.update(out)
            return dict(self._latest)

    def _run(self):
        while not self._stop.wait(self._period_s):
            try:
                self.sample()
            except OSError:
                pass

    def stop(self):
        """Stop the thread."""
        self._stop.set()
        self._thread.join()


def _chain_executables(scenario, kind):
    """Return run_ros's ``executables`` for a bare chain (None: the real graph)."""
    if kind == 'real':
        return None
    from quad_cbf_ros.orchestrator import node_parameters
    typed = ['--typed'] if kind == 'bare_typed' else []
    roles = {'cbf_filter': 'filter', 'quad_sim': 'sim'}
    return {name: [sys.executable, BARE] + typed + [roles.get(name, 'nominal'), name]
            for name in node_parameters(scenario)}


def run_chain(kind, duration_s=80.0):
    """Run the lockstep spiral through run_ros with the real or a bare graph."""
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.orchestrator import DEFAULT_RECORD, run_ros
    sc = load_scenario('spiral').with_overrides(duration_s=duration_s)
    out = tempfile.mkdtemp(prefix=f'rtf_{kind}_')
    sampler = CpuSampler()
    marks = []

    def progress(sim_s, total_s):
        if not marks or sim_s >= total_s:
            marks.append(sampler.sample())

    try:
        t0 = time.perf_counter()
        log, wall, extra = run_ros(sc, out, record=DEFAULT_RECORD, progress=progress,
                                   executables=_chain_executables(sc, kind))
        whole = time.perf_counter() - t0
    finally:
        sampler.stop()
    steps = len(log)
    cpu = {}
    if len(marks) >= 2 and steps:
        first, last = marks[0], marks[-1]
        for name, (proc_s, main_s) in last.items():
            if name in first:
                cpu[name] = {
                    'process_us_per_tick': (proc_s - first[name][0]) / steps * 1e6,
                    'main_thread_us_per_tick': (main_s - first[name][1]) / steps * 1e6}
    statuses = {}
    for s in log.status:
        statuses[s] = statuses.get(s, 0) + 1
    return {'kind': kind, 'sim_time_s': duration_s, 'steps': steps,
            'loop_real_time_factor': extra.get('loop_real_time_factor'),
            'real_time_factor': duration_s / whole, 'whole_run_wall_s': whole,
            'startup_wall_s': extra.get('startup_wall_s'),
            'loop_wall_s': extra.get('loop_wall_s'),
            'tick_wall_us': (extra['loop_wall_s'] / steps * 1e6
                             if steps and extra.get('loop_wall_s') else None),
            'lockstep_misses': extra.get('lockstep_misses'),
            'bag_complete': extra.get('bag_complete'),
            'bag_short': {t: [n, extra.get('published_counts', {}).get(t)]
                          for t, n in extra.get('bag_counts', {}).items()
                          if n != extra.get('published_counts', {}).get(t)},
            'incomplete_rows': extra.get('incomplete_rows'),
            'statuses': statuses, 'cpu_during_loop': cpu, 'out': out}


def _range(values):
    vals = [v for v in values if v is not None]
    return [min(vals), max(vals)] if vals else None


def main(argv=None):
    """Run the benchmark and write the JSON report."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--json', required=True, metavar='FILE', help='report file')
    p.add_argument('--rate-hz', type=float, default=500.0)
    p.add_argument('--duration-s', type=float, default=10.0)
    p.add_argument('--lockstep-rtf', action='store_true',
                   help='also time the lockstep spiral, real and bare chains')
    p.add_argument('--lockstep-duration-s', type=float, default=80.0,
                   help='simulated seconds of each lockstep run (default: the '
                        "spiral's 80)")
    p.add_argument('--repeat', type=int, default=1,
                   help='measure every target / chain this many times, alternating')
    p.add_argument('--no-latency', action='store_true',
                   help='skip the latency part (with --lockstep-rtf)')
    args = p.parse_args(argv)
    report = {'command': ' '.join([os.path.basename(sys.argv[0])] + (argv or sys.argv[1:])),
              'cpu_count': os.cpu_count(), 'python': platform.python_version(),
              'rmw': os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp'),
              'executor': os.environ.get('QUAD_CBF_EXECUTOR', 'events'),
              'load_average_at_start': os.getloadavg()}
    if not args.no_latency:
        states = make_states()
        rounds = []
        for _ in range(args.repeat):
            rounds.append({t: run_latency(args.rate_hz, args.duration_s, states, t)
                           for t in LATENCY_TARGETS})
        for r in rounds:
            r['ratio_median'] = r['filter']['median_ms'] / r['echo']['median_ms']
            r['ratio_p99'] = r['filter']['p99_ms'] / r['echo']['p99_ms']
            r['ratio_median_typed'] = (r['filter']['median_ms']
                                       / r['echo_typed']['median_ms'])
        report['latency_rounds'] = rounds
        report.update(rounds[0]['filter'])             # top level: the filter, round 1
        report['echo'] = rounds[0]['echo']
        report['echo_typed'] = rounds[0]['echo_typed']
        report['ratio_median'] = rounds[0]['ratio_median']
        report['latency_summary'] = {
            f'{t}_{k}': _range([r[t][k] for r in rounds])
            for t in LATENCY_TARGETS for k in ('median_ms', 'p99_ms', 'lost', 'reordered')}
        for k in ('ratio_median', 'ratio_p99', 'ratio_median_typed'):
            report['latency_summary'][k] = _range([r[k] for r in rounds])
    if args.lockstep_rtf:
        runs = []
        for _ in range(args.repeat):
            runs.append({k: run_chain(k, args.lockstep_duration_s) for k in CHAINS})
        for r in runs:
            r['ratio'] = (r['real']['loop_real_time_factor']
                          / r['bare']['loop_real_time_factor'])
            r['ratio_typed'] = (r['real']['loop_real_time_factor']
                                / r['bare_typed']['loop_real_time_factor'])
        report['lockstep_rounds'] = runs
        report['lockstep'] = dict(runs[0]['real'])
        report['lockstep_summary'] = {
            f'{k}_loop_rtf': _range([r[k]['loop_real_time_factor'] for r in runs])
            for k in CHAINS}
        report['lockstep_summary']['real_rtf_with_startup'] = _range(
            [r['real']['real_time_factor'] for r in runs])
        report['lockstep_summary']['ratio'] = _range([r['ratio'] for r in runs])
        report['lockstep_summary']['ratio_typed'] = _range([r['ratio_typed'] for r in runs])
    report['load_average_at_end'] = os.getloadavg()
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, 'w', encoding='utf-8') as fh:
        json.dump(report, fh, indent=2, sort_keys=True)
    _print(report)
    return 0


def _print(report):
    for i, r in enumerate(report.get('latency_rounds', ())):
        for t in LATENCY_TARGETS:
            m = r[t]
            print(f"[{i}] {t:11s} median {m['median_ms']:.3f} ms, p90 {m['p90_ms']:.3f}, "
                  f"p99 {m['p99_ms']:.3f}, max {m['max_ms']:.2f}, lost {m['lost']}, "
                  f"reordered {m['reordered']}, CPU {m['cpu_percent']:.0f} %")
        print(f"[{i}] filter / echo: median x{r['ratio_median']:.2f}, "
              f"p99 x{r['ratio_p99']:.2f}; filter / echo_typed: median "
              f"x{r['ratio_median_typed']:.2f}")
    for i, r in enumerate(report.get('lockstep_rounds', ())):
        for k in CHAINS:
            m = r[k]
            print(f"[{i}] lockstep {k:10s} loop RTF {m['loop_real_time_factor']:.2f} "
                  f"(whole run {m['real_time_factor']:.2f}), tick {m['tick_wall_us']:.0f} us, "
                  f"misses {m['lockstep_misses']}, bag complete {m['bag_complete']}")
            cpu = ', '.join(f"{n} {c['process_us_per_tick']:.0f}"
                            f"/{c['main_thread_us_per_tick']:.0f}"
                            for n, c in sorted(m['cpu_during_loop'].items()))
            print(f'      CPU us per tick (process/main thread): {cpu}')
        print(f"[{i}] real / bare: x{r['ratio']:.2f} (/ bare typed: x{r['ratio_typed']:.2f})")


if __name__ == '__main__':
    sys.exit(main())
