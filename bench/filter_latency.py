"""
Time the CBF safety filter's step, and the same QP written naively in cvxpy.

Three scenarios are run offline once each, and their (state, time, nominal
command) triples are then fed, in order (warm starts and the observer are
part of the real use), to a full ``SafetyFilter.step(x, u0, t_s=t)`` (rows,
observer, solves, checks, result) for each solver configuration, after a
warm-up pass over the same data:

* ``spiral``: the default configuration (the rotor input set, the
  disturbance observer fed the state's time, ``solver='dense'``) on the
  rotor-level spiral; the headline numbers and the goals are this one's;
* ``spiral_paper``: the paper's configuration (the input box, OSQP with the
  DAQP rescue, as config/spiral_paper.yaml pins it) on the paper's spiral;
* ``fence6_obstacles4`` (bench/scenarios/): the default configuration on
  rotors with a 6-edge polygon fence, two pillars and two spheres on the
  PD tracker's waypoint path (issue 17's speed goal: median <= 50 us, p99
  <= 150 us); its own configuration only, no cvxpy baseline (the naive QP
  knows the box alone);
* ``neighbors3`` (bench/scenarios/): four rotor-level vehicles in a square
  fence flying through its centre, run offline as a fleet
  (:func:`run_offline_fleet`); the first vehicle's steps are timed, each
  with its three neighbours' states of the same tick (issue 18's speed
  goal: median <= 50 us); its own configuration only.

Each scenario is timed as its YAML configures it (``scenario``) and with
the other solvers: ``dense``, ``osqp`` (with the exact DAQP rescue),
``osqp-norescue`` and ``daqp``.

For a subsample of the steps where the filter was active, the lifted QP on
the input box is also built and solved with cvxpy on every call (no
parameters, no reuse: that is what "naive" means), with cvxpy's default
solver, with OSQP (eps 1e-6, polishing) and with Clarabel; the answers are
checked against the true rows and compared with the filter's command. They
are not expected to be identical: the filter aims ``buffer_m`` (1 mm)
inside every row, makes its torque objective exact at the answer and, on
the rotor spiral, keeps every command realizable by the rotors and shifts
the rows by the observer's estimate, while the naive QP uses the model's
rows on the input box and the surrogate ``w / f0``.

This is a benchmark, not a test: it asserts nothing and the numbers depend
on the machine; the JSON records the machine, the library versions (numba
included: whether the kernels were compiled), the git commit and the
modified source files.

Usage::

    PYTHONPATH=. python bench/filter_latency.py --json latency.json
    PYTHONPATH=. python bench/filter_latency.py --json f.json --repeat 5
    PYTHONPATH=. python bench/filter_latency.py --json f.json --solver dense

Times are wall-clock (``time.perf_counter_ns`` around each call) on a
machine that may run other work: compare medians of several runs.
"""

import argparse
import dataclasses
from importlib import metadata
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from quad_cbf_ros.core.filter.neighbors import neighbor_state  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import FilterStatus, SafetyFilter  # noqa: E402
from quad_cbf_ros.core.scenarios.scenario import load_scenario  # noqa: E402
from quad_cbf_ros.core.scenarios.simulation import run_offline, run_offline_fleet  # noqa: E402

#: The scenarios: name -> the configuration its YAML gives is the one of
#: the row 'scenario'.
SCENARIOS = ('spiral', 'spiral_paper', 'fence6_obstacles4', 'neighbors3')
#: scenarios that are not the package's: name -> YAML file
SCENARIO_FILES = {'fence6_obstacles4': os.path.join(
    os.path.dirname(os.path.abspath(__file__)), 'scenarios',
    'fence6_obstacles4.yaml'), 'neighbors3': os.path.join(
    os.path.dirname(os.path.abspath(__file__)), 'scenarios', 'neighbors3.yaml')}
#: scenarios timed in their own configuration only, without the naive
#: cvxpy baseline (which knows the box alone), and their goals (issue 17:
#: a 6-edge fence and 4 obstacles on rotors)
SCENARIO_GOALS = {'fence6_obstacles4': {'median_us': 50.0, 'p99_us': 150.0},
                  'neighbors3': {'median_us': 50.0}}
#: Solver configurations: name -> FilterConfig overrides.
CONFIGS = {
    'scenario': {},
    'dense': {'solver': 'dense'},
    'osqp': {'solver': 'osqp', 'exact_rescue': True},
    'osqp-norescue': {'solver': 'osqp', 'exact_rescue': False},
    'daqp': {'solver': 'daqp'},
}
#: What --solver selects.
SELECTIONS = {
    'dense': ('scenario', 'dense'),
    'osqp': ('scenario', 'osqp', 'osqp-norescue'),
    'daqp': ('scenario', 'daqp'),
    'all': ('scenario', 'dense', 'osqp', 'osqp-norescue', 'daqp'),
}
#: The scenario and configuration the headline numbers and the goals
#: refer to: the default configuration on the rotor spiral.
HEADLINE = ('spiral', 'scenario')
#: Goals of the project for the headline configuration (issue 10).
GOALS = {'median_us': 30.0, 'p99_us': 100.0, 'speedup_vs_cvxpy': 100.0}
#: ... and the moonshot.
MOONSHOT = {'median_us': 15.0, 'p99_us': 50.0}
#: cvxpy runs: name -> solve() keyword arguments.
CVXPY_RUNS = {
    'default': {},
    'osqp': {'solver': 'OSQP', 'eps_abs': 1e-6, 'eps_rel': 1e-6,
             'polishing': True},
    'clarabel': {'solver': 'CLARABEL'},
}
CVXPY_WARMUP_CALLS = 10
STATUSES = [s.value for s in FilterStatus]


def latency_stats(ns):
    """
    Summarise latencies ``ns`` (nanoseconds) in microseconds.

    Returns count, median, p90, p99, max and mean (us), and the fraction of
    the calls within each latency goal (``fraction_at_most_us``).
    """
    limits = (MOONSHOT['median_us'], GOALS['median_us'], MOONSHOT['p99_us'],
              GOALS['p99_us'])
    if len(ns) == 0:
        return {'count': 0, 'median_us': None, 'p90_us': None,
                'p99_us': None, 'max_us': None, 'mean_us': None,
                'fraction_at_most_us': {f'{v:g}': None for v in limits}}
    us = np.asarray(ns, dtype=float) * 1e-3
    p50, p90, p99 = np.percentile(us, [50.0, 90.0, 99.0])
    return {'count': int(us.size), 'median_us': float(p50),
            'p90_us': float(p90), 'p99_us': float(p99),
            'max_us': float(us.max()), 'mean_us': float(us.mean()),
            'fraction_at_most_us': {f'{v:g}': float(np.mean(us <= v))
                                    for v in limits}}


def record_run(name):
    """
    Run scenario ``name`` offline once; return (scenario, log, neighbours).

    A fleet scenario: the first vehicle's log, and per tick its
    neighbours' states (a list of NeighborState lists); else None.
    """
    scenario = load_scenario(SCENARIO_FILES.get(name, name))
    if not scenario.vehicles:
        return scenario, run_offline(scenario), None
    logs = list(run_offline_fleet(scenario).values())
    others = [lg.state for lg in logs[1:]]
    neighbors = [[neighbor_state(o[k]) for o in others]
                 for k in range(len(logs[0].state))]
    return scenario, logs[0], neighbors


def time_filter(scenario, name, states, times, nominal, repeat, keep,
                neighbors=None):
    """
    Time ``SafetyFilter.step`` over every pair, in order, ``repeat`` times.

    A warm-up pass over the same data runs first (untimed) on a throw-away
    filter of the configuration ``name``. Each timed pass then uses a fresh
    filter, as a flight does: OSQP keeps its warm start and adapted rho from
    step to step, so a filter that has already flown the run answers a
    second pass differently (more rescues) than the real use would. Returns
    the JSON block of the configuration and the commands at the indices
    ``keep`` (from the first timed pass). ``neighbors``: per pair, the
    neighbours' states handed to the step (a fleet scenario), else None.
    """
    cfg = dataclasses.replace(scenario.filter_config, **CONFIGS[name])
    n = len(states)
    xs = list(states)          # rows as arrays: no indexing in the timed loop
    us = list(nominal)
    ts = [float(t) for t in times]
    nbs = neighbors if neighbors is not None else [None] * n
    step = SafetyFilter(cfg).step
    for i in range(n):
        step(xs[i], us[i], ts[i], nbs[i])
    clock = time.perf_counter_ns
    total = np.empty(repeat * n, dtype=np.int64)
    status = np.empty(repeat * n, dtype=object)
    rescued = np.zeros(repeat * n, dtype=bool)
    iters = np.zeros(repeat * n, dtype=np.int64)
    internal = np.empty(repeat * n)
    residual = np.empty(repeat * n)
    commands = {}
    keep = {int(k) for k in keep}
    for rep in range(repeat):
        base = rep * n
        step = SafetyFilter(cfg).step
        for i in range(n):
            t0 = clock()
            res = step(xs[i], us[i], ts[i], nbs[i])
            t1 = clock()
            j = base + i
            total[j] = t1 - t0
            status[j] = res.status.value
            rescued[j] = res.rescued
            iters[j] = res.qp_iterations
            internal[j] = res.solve_time_s
            residual[j] = res.max_residual
            if rep == 0 and i in keep:
                commands[i] = np.array(res.command)
    qp = status != FilterStatus.PASS_THROUGH.value
    fallback = status == FilterStatus.FALLBACK.value
    passes = [slice(r * n, (r + 1) * n) for r in range(repeat)]
    block = {
        'config': {'solver': cfg.solver, 'exact_rescue': cfg.exact_rescue,
                   'input_model': cfg.input_model,
                   'disturbance_observer': cfg.disturbance_observer,
                   'fed_t_s': True},
        'steps_per_pass': n,
        'timed_passes': repeat,
        'all_steps': latency_stats(total),
        'qp_steps': latency_stats(total[qp]),
        'pass_through_steps': latency_stats(total[~qp]),
        'rescued_steps': latency_stats(total[rescued]),
        'per_pass_median_us': [latency_stats(total[p])['median_us']
                               for p in passes],
        'per_pass_qp_median_us': [latency_stats(total[p][qp[p]])['median_us']
                                  for p in passes],
        'per_pass_rescued_count': [int(rescued[p].sum()) for p in passes],
        'per_pass_fallback_count': [int(fallback[p].sum()) for p in passes],
        'status_fraction': {s: float(np.mean(status == s)) for s in STATUSES},
        'status_count': {s: int(np.sum(status == s)) for s in STATUSES},
        'rescued_count': int(rescued.sum()),
        'rescued_fraction_of_all': float(rescued.mean()),
        'rescued_fraction_of_qp': (float(rescued[qp].mean())
                                   if qp.any() else 0.0),
        'qp_iterations_mean_of_qp': (float(iters[qp].mean())
                                     if qp.any() else 0.0),
        'qp_iterations_max': int(iters.max()),
        'internal_solve_time_median_us': float(np.median(internal)) * 1e6,
        'max_residual': float(residual.max()),
    }
    return block, commands


def naive_cvxpy_step(cp, model, limits, f_floor, x, u0, solve_kwargs):
    """
    Build and solve the lifted QP with cvxpy from scratch; return the command.

    ``min (f - f0)^2 + ||w / f0 - tau0_xy||^2`` subject to
    ``row_lower <= c + a z <= row_upper``, ``f`` in the thrust range and
    ``f tau_min <= w <= f tau_max``, with ``z = (f, w)``; the command is
    ``(f, w / f, clip(tau0_z))``. Returns (command or None, solver name,
    cvxpy status).
    """
    lo, hi = limits
    c, a = model.lifted_rows(x)
    f0 = float(u0[0])
    f_ref = max(f0, f_floor)       # f0 > 0 in practice; guards w / f0
    z = cp.Variable(3)
    f = z[0]
    w = z[1:3]
    g = c + a @ z
    cons = [g >= model.row_lower, g <= model.row_upper,
            f >= lo[0], f <= hi[0],
            w >= f * np.array(lo[1:3]), w <= f * np.array(hi[1:3])]
    obj = cp.Minimize(cp.square(f - f0)
                      + cp.sum_squares(w / f_ref - u0[1:3]))
    prob = cp.Problem(obj, cons)
    with warnings.catch_warnings():
        # 'Solution may be inaccurate': counted from the status instead
        warnings.simplefilter('ignore', UserWarning)
        prob.solve(**solve_kwargs)
    name = prob.solver_stats.solver_name if prob.solver_stats else ''
    if z.value is None:
        return None, name, prob.status
    f_t, w_x, w_y = (float(v) for v in z.value)
    if f_t > 1e-9:
        tx, ty = w_x / f_t, w_y / f_t
    else:
        tx, ty = float(u0[1]), float(u0[2])
    cmd = np.array((f_t, tx, ty, min(max(float(u0[3]), lo[3]), hi[3])))
    return cmd, name, prob.status


def paper_cost(u, u0):
    """Return the paper's (unweighted) objective ``||u - u0||^2`` over f, tau_xy."""
    return float(np.sum((np.asarray(u[0:3]) - u0[0:3]) ** 2))


def time_cvxpy(scenario, states, nominal, idx, filter_commands):
    """
    Time the naive cvxpy QP at the steps ``idx``; check its answers.

    ``filter_commands`` maps a configuration name to {index: command}.
    """
    import cvxpy as cp
    filt = SafetyFilter(scenario.filter_config)
    model = filt.model
    veh = scenario.filter_config.vehicle
    limits = (tuple(veh.u_min), tuple(veh.u_max))
    f_floor = scenario.filter_config.thrust_floor_n
    u_min = np.array(veh.u_min)
    u_max = np.array(veh.u_max)
    out = {}
    for run, kwargs in CVXPY_RUNS.items():
        for i in idx[:CVXPY_WARMUP_CALLS]:  # imports, caches: not timed
            naive_cvxpy_step(cp, model, limits, f_floor, states[i],
                             nominal[i], kwargs)
        ns = []
        names = set()
        statuses = {}
        failed = 0
        row_viol = []
        row_viol_m = []
        box_viol = []
        diffs = {k: [] for k in filter_commands}
        clock = time.perf_counter_ns
        for i in idx:
            t0 = clock()
            cmd, name, st = naive_cvxpy_step(cp, model, limits, f_floor,
                                             states[i], nominal[i], kwargs)
            ns.append(clock() - t0)
            names.add(name)
            statuses[st] = statuses.get(st, 0) + 1
            if cmd is None:
                failed += 1
                continue
            g = model.row_values(states[i], cmd)
            d = np.maximum(model.row_lower - g, g - model.row_upper)
            row_viol.append(max(float(d.max()), 0.0))
            row_viol_m.append(max(float((d / filt.row_scale).max()), 0.0))
            box_viol.append(max(float(np.max(u_min - cmd)),
                                float(np.max(cmd - u_max)), 0.0))
            for k, cmds in filter_commands.items():
                if i in cmds:
                    diffs[k].append(np.concatenate((
                        np.abs(cmd - cmds[i]),
                        [paper_cost(cmds[i], nominal[i])
                         - paper_cost(cmd, nominal[i])])))
        tol = scenario.filter_config.row_tolerance
        block = {
            'solve_kwargs': kwargs,
            'solver_names': sorted(names),
            'cvxpy_status_count': statuses,
            'samples': len(idx),
            'failed': failed,
            'latency': latency_stats(ns),
            'max_row_violation': max(row_viol, default=None),
            'max_row_violation_m': max(row_viol_m, default=None),
            'max_input_box_violation': max(box_viol, default=None),
            'feasible_fraction': (float(np.mean(np.array(row_viol) <= tol))
                                  if row_viol else None),
            'feasibility_tolerance': tol,
            'difference_to_filter': {},
        }
        for k, rows in diffs.items():
            if not rows:
                continue
            arr = np.array(rows)
            torque = arr[:, 1:3].max(1)
            block['difference_to_filter'][k] = {
                'max_abs_thrust_n': float(arr[:, 0].max()),
                'max_abs_torque_nm': float(torque.max()),
                'median_abs_thrust_n': float(np.median(arr[:, 0])),
                'median_abs_torque_nm': float(np.median(torque)),
                'p90_abs_thrust_n': float(np.percentile(arr[:, 0], 90.0)),
                'p90_abs_torque_nm': float(np.percentile(torque, 90.0)),
                # > 0: the filter's command costs more (its 1 mm buffer)
                'paper_cost_filter_minus_cvxpy': {
                    'min': float(arr[:, 4].min()),
                    'median': float(np.median(arr[:, 4])),
                    'max': float(arr[:, 4].max())},
            }
        out[run] = block
    return out


def package_version(name):
    """Return the installed version of distribution ``name``, or None."""
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def source_info():
    """Return the git commit and the modified files of the code measured."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = {'commit': None, 'modified': None}
    try:
        out['commit'] = subprocess.run(
            ['git', 'rev-parse', 'HEAD'], cwd=root, capture_output=True,
            text=True, check=True, timeout=10).stdout.strip()
        status = subprocess.run(
            ['git', 'status', '--porcelain', '--', 'quad_cbf_ros'], cwd=root,
            capture_output=True, text=True, check=True, timeout=10).stdout
        out['modified'] = [line[3:] for line in status.splitlines()]
    except (OSError, subprocess.SubprocessError):
        pass
    return out


def machine_info():
    """Return CPU, OS and library versions for the report."""
    cpu_model = None
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as fh:
            for line in fh:
                if line.startswith('model name'):
                    cpu_model = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = None
    return {
        'cpu_count': os.cpu_count(),
        'cpu_usable': usable,
        'cpu_model': cpu_model,
        'machine': platform.machine(),
        'platform': platform.platform(),
        'python': sys.version.split()[0],
        'python_implementation': platform.python_implementation(),
        'versions': {name: package_version(name)
                     for name in ('numpy', 'scipy', 'osqp', 'daqp', 'numba',
                                  'cvxpy', 'clarabel')},
        'load_average_start': list(os.getloadavg()),
    }


def goals_report(report):
    """Compare the headline numbers with :data:`GOALS`."""
    out = {}
    for key, target in GOALS.items():
        value = report.get(key)
        if key == 'speedup_vs_cvxpy':
            met = None if value is None else value >= target
            out[key] = {'target_at_least': target, 'measured': value,
                        'met': met}
        else:
            met = None if value is None else value <= target
            out[key] = {'target_at_most': target, 'measured': value,
                        'met': met}
    return out


def finite(value):
    """Return ``value`` with every non-finite float replaced by None."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def parse_args(argv=None):
    """Parse the command line."""
    parser = argparse.ArgumentParser(
        description='Time the CBF safety filter step on the rotor spiral '
                    '(default configuration) and the paper spiral, and '
                    'compare it with a naive cvxpy formulation.')
    parser.add_argument('--json', metavar='FILE', required=True,
                        help='write the results as JSON to FILE')
    parser.add_argument('--solver', choices=sorted(SELECTIONS),
                        default='all',
                        help="configurations to time besides each scenario's "
                             "own: 'dense', 'osqp' (osqp and osqp-norescue), "
                             "'daqp' or 'all' (default)")
    parser.add_argument('--repeat', type=int, default=3, metavar='R',
                        help='timed passes over the run per configuration, '
                             'after one warm-up pass (default 3)')
    parser.add_argument('--cvxpy-samples', type=int, default=300,
                        metavar='N',
                        help='active steps solved naively with cvxpy per '
                             'cvxpy solver (default 300, 0 to skip)')
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error('--repeat: expected an integer >= 1')
    if args.cvxpy_samples < 0:
        parser.error('--cvxpy-samples: expected an integer >= 0')
    return args


def print_summary(report):
    """Print the main numbers in a few lines."""
    for sc_name, sc in report['scenarios'].items():
        for name, block in sc['configurations'].items():
            a = block['all_steps']
            q = block['qp_steps']
            cfg = block['config']
            print(f"{sc_name:12s} {name:13s} ({cfg['solver']:5s}) all: median "
                  f"{a['median_us']:7.1f} us  p99 {a['p99_us']:7.1f}  max "
                  f"{a['max_us']:8.1f} | QP steps: median "
                  f"{q['median_us']:7.1f}  p99 {q['p99_us']:7.1f} | rescued "
                  f"{block['rescued_count']} | relaxed "
                  f"{block['status_count']['relaxed']} | fallback "
                  f"{block['status_count']['fallback']}")
        for name, block in sc.get('cvxpy', {}).items():
            lat = block['latency']
            diff = block['difference_to_filter'].get('scenario', {})
            print(f'{sc_name:12s} cvxpy {name:8s} '
                  f"({', '.join(block['solver_names'])}): median "
                  f"{lat['median_us']:9.1f} us  p99 {lat['p99_us']:9.1f} | "
                  f"feasible {block['feasible_fraction']} | max |df| "
                  f"{diff.get('max_abs_thrust_n')} N, |dtau| "
                  f"{diff.get('max_abs_torque_nm')} N m")
        if sc.get('speedup_vs_cvxpy') is not None:
            print(f'{sc_name:12s} speed-up over naive cvxpy: '
                  f"{sc['speedup_vs_cvxpy']:.0f}x (median), QP steps "
                  f"{sc['speedup_vs_cvxpy_qp_steps']:.0f}x")
    for sc_name, sc in report['scenarios'].items():
        for key, goal in sc.get('goals', {}).items():
            print(f"goal {key} ({sc_name}): measured {goal['measured']:.1f}, "
                  f"at most {goal['target_at_most']:g}, met {goal['met']}")
    for key, goal in report['goals'].items():
        print(f"goal {key} ({' / '.join(report['headline'])}): measured "
              f"{goal['measured']}, met {goal['met']}")


def run_scenario(name, args):
    """Record scenario ``name``, time its configurations and cvxpy."""
    t0 = time.perf_counter()
    scenario, log, neighbors = record_run(name)
    states = np.ascontiguousarray(log.state, dtype=float)
    nominal = np.ascontiguousarray(log.u_nom, dtype=float)
    status = np.asarray(log.status, dtype=object)
    active = np.flatnonzero(status != FilterStatus.PASS_THROUGH.value)
    cfg = scenario.filter_config
    out = {
        'steps': int(len(states)),
        'filter_config': {'solver': cfg.solver, 'input_model': cfg.input_model,
                          'disturbance_observer': cfg.disturbance_observer},
        'recorded_status_count': {s: int(np.sum(status == s))
                                  for s in STATUSES},
        'record_time_s': time.perf_counter() - t0,
    }
    n_cvx = min(args.cvxpy_samples, len(active))
    if name in SCENARIO_GOALS:
        n_cvx = 0
    idx = (active[np.unique(np.linspace(0, len(active) - 1, n_cvx)
                            .round().astype(int))] if n_cvx else
           np.zeros(0, dtype=int))
    configs = {}
    commands = {}
    for conf in (('scenario',) if name in SCENARIO_GOALS
                 else SELECTIONS[args.solver]):
        block, cmds = time_filter(scenario, conf, states, log.t, nominal,
                                  args.repeat, idx, neighbors)
        configs[conf] = block
        commands[conf] = cmds
    out['configurations'] = configs
    head = configs['scenario']
    if name in SCENARIO_GOALS:
        out['goals'] = {
            key: {'target_at_most': target,
                  'measured': head['all_steps'][key],
                  'met': head['all_steps'][key] <= target}
            for key, target in SCENARIO_GOALS[name].items()}
    out['median_us'] = head['all_steps']['median_us']
    out['p99_us'] = head['all_steps']['p99_us']
    out['qp_steps_median_us'] = head['qp_steps']['median_us']
    out['qp_steps_p99_us'] = head['qp_steps']['p99_us']
    out['cvxpy_median_us'] = None
    out['speedup_vs_cvxpy'] = None
    out['speedup_vs_cvxpy_qp_steps'] = None
    if len(idx):
        cvx = time_cvxpy(scenario, states, nominal, idx, commands)
        out['cvxpy'] = cvx
        out['cvxpy_sample_indices'] = [int(i) for i in idx]
        med = cvx['default']['latency']['median_us']
        out['cvxpy_median_us'] = med
        out['speedup_vs_cvxpy'] = med / out['median_us']
        out['speedup_vs_cvxpy_qp_steps'] = (
            med / out['qp_steps_median_us']
            if out['qp_steps_median_us'] else None)
    return out


def main(argv=None):
    """Run the benchmark and write the JSON report."""
    args = parse_args(argv)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    report = {'command_line': shlex.join([sys.executable] + sys.argv),
              'machine': machine_info(), 'source': source_info()}
    try:
        from quad_cbf_ros.core.filter import kernel as filter_kernel
        compiled = filter_kernel.kernels().compiled
    except ImportError:                # a checkout before the dense solver
        compiled = None
    report['machine']['kernels_compiled'] = compiled
    t_start = time.perf_counter()
    report['scenarios'] = {name: run_scenario(name, args)
                           for name in SCENARIOS}
    sc_name, conf = HEADLINE
    head = report['scenarios'][sc_name]
    report['headline'] = [sc_name, conf]
    report['median_us'] = head['median_us']
    report['p99_us'] = head['p99_us']
    report['qp_steps_median_us'] = head['qp_steps_median_us']
    report['qp_steps_p99_us'] = head['qp_steps_p99_us']
    report['cvxpy_median_us'] = head['cvxpy_median_us']
    report['speedup_vs_cvxpy'] = head['speedup_vs_cvxpy']
    report['goals'] = goals_report(report)
    report['moonshot'] = {k: {'target_at_most': v, 'measured': report[k],
                              'met': report[k] <= v}
                          for k, v in MOONSHOT.items()}
    report['machine']['load_average_end'] = list(os.getloadavg())
    report['wall_time_s'] = time.perf_counter() - t_start
    with open(args.json, 'w', encoding='utf-8') as fh:
        json.dump(finite(report), fh, indent=2, allow_nan=False)
        fh.write('\n')
    print_summary(report)
    print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
