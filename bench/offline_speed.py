r"""
Real-time factor of the offline simulation, and where its time goes.

For each scenario (default: ``spiral`` and ``spiral_paper``, 80 s each, 1 kHz
RK4, 200 Hz nominal and filter, the log and the metrics, no figures) this
runs :func:`quad_cbf_ros.core.scenarios.simulation.run_offline` and
:func:`quad_cbf_ros.core.scenarios.metrics.compute_metrics` ``--repeat`` times and
reports the real-time factor (simulated time / wall time; best and median),
with the scenario's filter and with a trivial pass-through filter (the
nominal command as the answer), which is what the rest of the loop allows.

The split is in CPU time (``time.process_time``, less disturbed by other
processes than wall time), the best of the rounds, per control step: the
filter is the run's time minus the pass-through run's (``filter_replayed``:
a fresh SafetyFilter fed the logged states and nominal commands, alone);
the nominal controller (fed the logged states) and the physics (a fresh
:class:`quad_cbf_ros.core.model.plant.Plant` from each logged state with the
logged safe command; for comparison ``physics_reference_numpy``: the
actuator's wrenches and ``dynamics.rk4_step``) are replayed on the recorded
run; the loop and the log are the rest of the pass-through run.
``projected_rtf_at_filter_60us`` is the real-time factor of the
pass-through run plus a filter step of 60 us.

The kernels are loaded (compiled, or read from numba's cache) before the
first timed run; the one-off cost is reported as ``kernel_load_s``.

Usage::

    PYTHONPATH=. python bench/offline_speed.py --json out/offline_speed.json
    PYTHONPATH=. python bench/offline_speed.py --scenarios spiral \
        --duration-s 20 --repeat 5
    QUAD_CBF_JIT=0 PYTHONPATH=. python bench/offline_speed.py   # no numba

Timings on a shared machine are noisy: compare the figures of one run.
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from quad_cbf_ros.core.filter.safety_filter import FilterStatus, SafetyFilter  # noqa: E402
from quad_cbf_ros.core.model import kernels  # noqa: E402
from quad_cbf_ros.core.model.actuator import make_actuator  # noqa: E402
from quad_cbf_ros.core.model.dynamics import rk4_step  # noqa: E402
from quad_cbf_ros.core.model.plant import Plant  # noqa: E402
from quad_cbf_ros.core.scenarios.metrics import compute_metrics  # noqa: E402
from quad_cbf_ros.core.scenarios.scenario import load_scenario  # noqa: E402
from quad_cbf_ros.core.scenarios.simulation import run_offline  # noqa: E402

#: the filter step time the issue's 50x goal leaves room for, s
FILTER_BUDGET_S = 60e-6


class PassThroughResult:
    """What :class:`PassThroughFilter` answers: the nominal command."""

    __slots__ = ('command',)
    status = FilterStatus.PASS_THROUGH
    slack_m = 0.0
    solve_time_s = 0.0

    def __init__(self, command):
        """Answer ``command`` (4,)."""
        self.command = command


class PassThroughFilter:
    """A trivial stand-in for the filter: every nominal passes unchanged."""

    def step(self, x, u0, t_s=None):
        """Return the nominal u0 as the answer."""
        return PassThroughResult(u0)


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def load_kernels():
    """Load the kernels (compile or read the cache); return the seconds."""
    t0 = time.perf_counter()
    sc = load_scenario('spiral').with_overrides(duration_s=0.02)
    for kind in ('rotors', 'wrench'):
        plant = Plant(sc.vehicle, kind, 1e-3)
        plant.advance(sc.initial_state.to_array(), np.array([15.0, 0, 0, 0]), 5)
    return time.perf_counter() - t0


def split(scenario, log):
    """
    Return the CPU seconds of each component, replayed on a recorded run.

    CPU time of this process (``time.process_time``), which a busy machine
    disturbs less than wall time.
    """
    veh = scenario.vehicle
    n, sub = len(log), scenario.substeps
    dt_p = 1.0 / scenario.physics_rate_hz
    states, u_nom, u_safe = list(log.state), list(log.u_nom), list(log.u_safe)
    times = log.t.tolist()
    pc = time.process_time
    filt = SafetyFilter(scenario.filter_config)
    t0 = pc()
    for x, u0 in zip(states, u_nom):
        filt.step(x, u0)
    t_filter = pc() - t0
    nominal = scenario.nominal.build(veh)
    t0 = pc()
    for t, x in zip(times, states):
        nominal(t, x)
    t_nominal = pc() - t0
    plant = Plant(veh, scenario.actuator, dt_p)
    t0 = pc()
    for x, u in zip(states, u_safe):
        plant.advance(x, u, sub)
    t_plant = pc() - t0
    act = make_actuator(scenario.actuator, veh, dt_p)
    m = max(1, n // 10)                # a tenth of the run: it is slow
    t0 = pc()
    for x, u in zip(states[:m], u_safe[:m]):
        for w in act.wrenches(u, sub):
            x = rk4_step(x, w, dt_p, veh)
    t_ref = (pc() - t0) * n / m
    return {'filter': t_filter, 'nominal': t_nominal, 'physics': t_plant,
            'physics_reference_numpy': t_ref}


def measure(name, duration_s, repeat):
    """
    Return the figures of one scenario (a JSON-able dict).

    Each of ``repeat`` rounds times a run with the filter, one with the
    pass-through filter and the split; the best of the rounds is reported
    (the least disturbed), with the median beside it.
    """
    sc = load_scenario(name)
    if duration_s is not None:
        sc = sc.with_overrides(duration_s=duration_s)
    n = sc.steps
    sim_s = n / sc.control_rate_hz
    box, dt_c = sc.filter_config.box, 1.0 / sc.control_rate_hz
    walls, cpus, pt_walls, pt_cpus, parts = [], [], [], [], []

    def run(safety_filter=None):
        log = run_offline(sc, safety_filter=safety_filter)
        return log, compute_metrics(log, box, dt_c)

    for _ in range(repeat):
        (log, metrics), wall, cpu = _timed(run)
        walls.append(wall)
        cpus.append(cpu)
        _, wall, cpu = _timed(lambda: run(PassThroughFilter()))
        pt_walls.append(wall)
        pt_cpus.append(cpu)
        parts.append(split(sc, log))
    part = {k: min(p[k] for p in parts) for k in parts[0]}
    part['filter_replayed'] = part.pop('filter')
    cpu, pt_cpu = min(cpus), min(pt_cpus)
    # the filter's cost in the loop: the run minus the pass-through run
    part['filter'] = cpu - pt_cpu
    part['loop_and_log'] = pt_cpu - part['nominal'] - part['physics']
    per_step = {k: v / n * 1e6 for k, v in part.items()}
    per_step['total'] = cpu / n * 1e6
    per_step['total_pass_through'] = pt_cpu / n * 1e6
    return {
        'scenario': name,
        'actuator': sc.actuator,
        'simulated_s': sim_s,
        'control_steps': n,
        'wall_s': walls,
        'cpu_s': cpus,
        'rtf_best': sim_s / min(walls),
        'rtf_median': sim_s / statistics.median(walls),
        'rtf_cpu_best': sim_s / cpu,
        'pass_through_wall_s': pt_walls,
        'pass_through_cpu_s': pt_cpus,
        'pass_through_rtf_best': sim_s / min(pt_walls),
        'pass_through_rtf_median': sim_s / statistics.median(pt_walls),
        'pass_through_rtf_cpu_best': sim_s / min(pt_cpus),
        'per_step_cpu_us': per_step,
        'share_cpu': {k: part[k] / cpu for k in ('filter', 'nominal',
                                                 'physics', 'loop_and_log')},
        'projected_rtf_at_filter_60us': dt_c / (pt_cpu / n + FILTER_BUDGET_S),
        'statuses': {s: int((log.status == s).sum()) for s in set(log.status)},
        'max_violation_m': metrics['max_violation_m'],
    }


def main(argv=None):
    """Command-line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--scenarios', nargs='+', default=['spiral', 'spiral_paper'])
    ap.add_argument('--duration-s', type=float, default=None,
                    help="simulated seconds (default: the scenario's, 80 s)")
    ap.add_argument('--repeat', type=int, default=3,
                    help='timed runs per scenario and filter (default 3)')
    ap.add_argument('--json', help='write the figures to this file')
    args = ap.parse_args(argv)
    load_s = load_kernels()
    k = kernels.kernels()
    try:
        import numba
        numba_version = numba.__version__ if k.compiled else None
    except ImportError:
        numba_version = None
    out = {'kernels_compiled': k.compiled, 'numba': numba_version,
           'kernel_load_s': load_s, 'python': platform.python_version(),
           'numpy': np.__version__, 'machine': platform.machine(),
           'cpus': os.cpu_count(), 'results': []}
    print(f"kernels: {'numba ' + numba_version if k.compiled else 'plain Python'}"
          f' (loaded in {load_s:.2f} s)')
    for name in args.scenarios:
        r = measure(name, args.duration_s, args.repeat)
        out['results'].append(r)
        ps = r['per_step_cpu_us']
        print(f"{name} ({r['actuator']}, {r['simulated_s']:.0f} s): RTF "
              f"{r['rtf_best']:.1f} best, {r['rtf_median']:.1f} median "
              f"(CPU time: {r['rtf_cpu_best']:.1f}); pass-through filter: "
              f"{r['pass_through_rtf_best']:.0f} best, "
              f"{r['pass_through_rtf_median']:.0f} median (CPU time: "
              f"{r['pass_through_rtf_cpu_best']:.0f}); with a 60 us filter: "
              f"{r['projected_rtf_at_filter_60us']:.1f}")
        print(f"  CPU per control step: {ps['total']:.1f} us = filter "
              f"{ps['filter']:.1f} (alone: {ps['filter_replayed']:.1f}) + "
              f"nominal {ps['nominal']:.1f} + physics {ps['physics']:.1f} "
              f"(reference numpy physics: {ps['physics_reference_numpy']:.0f})"
              f" + loop/log {ps['loop_and_log']:.1f}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, 'w') as fh:
            json.dump(out, fh, indent=1)
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
