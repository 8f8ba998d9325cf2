r"""
Robustness benchmark: the filter on an imperfect vehicle, in closed loop.

Every trial flies the rotor-level IF750A (four rotors in [0, 9.75] N) under
an adversarial nominal controller in a 4 m x 4 m x 4 m box, with the
ROS-free core: the nominal and the filter run at 200 Hz on the *measured*
state, the command goes through the *true* vehicle's rotors (lag,
saturation) and is held over five RK4 steps of 1 ms with the true mass,
inertia and an external force. The filter always has the nominal IF750A
model and its default configuration (rotor input set, disturbance observer,
``margin_m = 0``) unless ``--no-observer``. The worst violation is the
largest Euclidean distance outside the box after any physics step.

Imperfections (alone, and all together)
---------------------------------------
* ``lag``: rotor thrust time constant 10, 30 and 50 ms (trials cycle).
* ``noise``: the state the nominal and the filter see carries white
  Gaussian noise, one sigma: position 1 cm, velocity 5 cm/s, attitude
  0.5 deg (a random small rotation), body rates 0.05 rad/s.
* ``delay``: the state is 1 or 2 control periods old (stamped with its own
  time, as odometry is).
* ``mass``: true mass and every inertia +20 % or -20 %.
* ``wind``: a steady force of 3 N in a random direction plus gusts (each
  axis a first-order Gauss-Markov process, 0.5 N one sigma, 0.5 s
  correlation time).
* ``saturation``: the true rotors give at most 85 % of the modelled
  9.75 N (a sagging battery).
* ``all``: lag 30 ms, noise, a delay of 1 period, mass +-20 %, wind,
  saturation 85 %, together.

Nominals (each imperfection is run with each)
----------------------------------------------
``chase_<face>``: the core PD tracker chasing a point 1.5 m beyond the
middle of one face (six faces); ``full_thrust``: 39 N with random torques
redrawn every 0.5 s (full magnitude on a random axis).

Usage::

    python bench/robustness.py --json out/robustness.json
    python bench/robustness.py --cases none all --seeds 2 --duration-s 6
    python bench/robustness.py --no-observer --json out/robustness_no_dob.json

Prints a table of the worst violation and the relaxed fraction per case.
"""

import argparse
from dataclasses import replace
import json
import math
import multiprocessing
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from quad_cbf_ros.core.filter.barriers import SafeBox  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import (FilterConfig, FilterStatus,  # noqa: E402
                                                    SafetyFilter)
from quad_cbf_ros.core.model.actuator import RotorActuator  # noqa: E402
from quad_cbf_ros.core.model.dynamics import rk4_step, State  # noqa: E402
from quad_cbf_ros.core.model.rotation import (quaternion_from_rotvec,  # noqa: E402
                                              quaternion_multiply)
from quad_cbf_ros.core.model.vehicle import IF750A  # noqa: E402
from quad_cbf_ros.core.scenarios.controllers import PDTracker  # noqa: E402

CONTROL_RATE_HZ = 200.0
SUBSTEPS = 5
BOX = SafeBox((-2.0, -2.0, 1.0), (2.0, 2.0, 5.0))
CASES = ('none', 'lag', 'noise', 'delay', 'mass', 'wind', 'saturation', 'all')
FACES = ('x_min', 'x_max', 'y_min', 'y_max', 'z_min', 'z_max')
NOMINALS = tuple(f'chase_{f}' for f in FACES) + ('full_thrust',)
NOISE = {'position_m': 0.01, 'velocity_mps': 0.05,
         'attitude_rad': math.radians(0.5), 'rate_rps': 0.05}
WIND_STEADY_N = 3.0
GUST_SIGMA_N = 0.5
GUST_TAU_S = 0.5
LAGS_S = (0.01, 0.03, 0.05)


def imperfections(case, trial):
    """Return the imperfection settings of ``case`` for trial index ``trial``."""
    out = {'lag_s': 0.0, 'noise': False, 'delay_steps': 0, 'mass_scale': 1.0,
           'wind': False, 'rotor_scale': 1.0}
    if case in ('lag', 'all'):
        out['lag_s'] = LAGS_S[trial % 3] if case == 'lag' else 0.03
    if case in ('noise', 'all'):
        out['noise'] = True
    if case in ('delay', 'all'):
        out['delay_steps'] = 1 + trial % 2 if case == 'delay' else 1
    if case in ('mass', 'all'):
        out['mass_scale'] = 1.2 if trial % 2 == 0 else 0.8
    if case in ('wind', 'all'):
        out['wind'] = True
    if case in ('saturation', 'all'):
        out['rotor_scale'] = 0.85
    return out


def true_vehicle(imp):
    """Return the vehicle that is really flown (VehicleParams)."""
    veh = IF750A
    return replace(veh, mass_kg=veh.mass_kg * imp['mass_scale'],
                   inertia_kgm2=tuple(j * imp['mass_scale'] for j in veh.inertia_kgm2),
                   rotor_thrust_max_n=veh.rotor_thrust_max_n * imp['rotor_scale'],
                   motor_time_constant_s=imp['lag_s'])


class Chase:
    """The core PD tracker chasing a fixed point (a reference ``t -> (p, v, a)``)."""

    def __init__(self, point):
        """Chase ``point`` (3,), m."""
        self.point = np.asarray(point, dtype=float)

    def __call__(self, t):
        """Return the reference at time t: the point, at rest."""
        return self.point, np.zeros(3), np.zeros(3)


def make_nominal(kind, rng):
    """Return the nominal controller ``(t, x) -> u`` of a kind."""
    if kind.startswith('chase_'):
        face = FACES.index(kind[6:])
        axis, upper = face // 2, face % 2
        lo, hi = np.asarray(BOX.min_m), np.asarray(BOX.max_m)
        point = 0.5 * (lo + hi)
        point[axis] = (hi[axis] + 1.5) if upper else (lo[axis] - 1.5)
        return PDTracker(Chase(point), vehicle=IF750A)
    switch = 0.5
    draws = {}

    def full_thrust(t, x):
        k = int(t / switch)
        if k not in draws:
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            draws[k] = np.asarray(IF750A.u_max[1:]) * axis / np.abs(axis).max()
        return np.array([IF750A.u_max[0], *draws[k]])
    return full_thrust


def measure(x, rng, noise):
    """Return the state as the estimator gives it (noisy when ``noise``)."""
    if not noise:
        return x.copy()
    y = x.copy()
    y[0:3] += rng.normal(0.0, NOISE['position_m'], 3)
    y[3:6] += rng.normal(0.0, NOISE['velocity_mps'], 3)
    dq = quaternion_from_rotvec(rng.normal(0.0, NOISE['attitude_rad'], 3))
    q = quaternion_multiply(y[6:10], dq)
    y[6:10] = q / np.linalg.norm(q)
    y[10:13] += rng.normal(0.0, NOISE['rate_rps'], 3)
    return y


def _violation(r):
    lo, hi = BOX.min_m, BOX.max_m
    out = 0.0
    for ri, li, hi_ in zip(r, lo, hi):
        d = li - ri if ri < li else (ri - hi_ if ri > hi_ else 0.0)
        out += d * d
    return math.sqrt(out)


def run_trial(case, nominal_kind, seed, trial, duration_s=8.0, observer=True):
    """Simulate one trial; return its record (a JSON-able dict)."""
    rng = np.random.default_rng([seed, CASES.index(case),
                                 NOMINALS.index(nominal_kind), trial])
    imp = imperfections(case, trial)
    veh_true = true_vehicle(imp)
    filt = SafetyFilter(FilterConfig(box=BOX, disturbance_observer=observer))
    nominal = make_nominal(nominal_kind, rng)
    dt_c = 1.0 / CONTROL_RATE_HZ
    dt_p = dt_c / SUBSTEPS
    start = rng.uniform(np.asarray(BOX.min_m) + 0.5, np.asarray(BOX.max_m) - 0.5)
    x = State(position_m=tuple(start)).to_array()
    act = RotorActuator(veh_true, dt_p)
    wind = np.zeros(3)
    gust = np.zeros(3)
    if imp['wind']:
        w = rng.normal(size=3)
        wind = WIND_STEADY_N * w / np.linalg.norm(w)
        gust = rng.normal(0.0, GUST_SIGMA_N, 3)
    decay = math.exp(-dt_p / GUST_TAU_S)
    history = [(0.0, x.copy())]
    n = int(round(duration_s * CONTROL_RATE_HZ))
    counts = {s.value: 0 for s in FilterStatus}
    worst, worst_t = 0.0, 0.0
    max_tight = 0.0
    max_est = 0.0
    for k in range(n):
        t = k * dt_c
        t_meas, x_seen = history[max(0, len(history) - 1 - imp['delay_steps'])]
        y = measure(x_seen, rng, imp['noise'])
        u0 = np.asarray(nominal(t, y), dtype=float)
        res = filt.step(y, u0, t_s=t_meas)
        counts[res.status.value] += 1
        max_tight = max(max_tight, res.tightening_m)
        max_est = max(max_est, float(np.linalg.norm(res.disturbance_n)))
        for j, wrench in enumerate(act.wrenches(res.command, SUBSTEPS)):
            if imp['wind']:
                gust = gust * decay + GUST_SIGMA_N * math.sqrt(1.0 - decay * decay) \
                    * rng.normal(size=3)
            x = rk4_step(x, wrench, dt_p, veh_true, wind + gust)
            v = _violation(x[0:3])
            if v > worst:
                worst, worst_t = v, t + (j + 1) * dt_p
        history.append((t + dt_c, x.copy()))
        if len(history) > 4:
            history.pop(0)
    return {'case': case, 'nominal': nominal_kind, 'seed': seed, 'trial': trial,
            'imperfections': imp, 'max_violation_m': worst,
            'max_violation_t_s': worst_t, 'steps': n,
            'relaxed_steps': counts['relaxed'], 'fallback_steps': counts['fallback'],
            'active_steps': counts['active'], 'max_tightening_m': max_tight,
            'max_estimate_n': max_est}


def _run(args):
    return run_trial(*args)


def summarize(records):
    """Return {case: {worst violation, relaxed fraction, ...}}."""
    out = {}
    for case in CASES:
        rs = [r for r in records if r['case'] == case]
        if not rs:
            continue
        steps = sum(r['steps'] for r in rs)
        worst = max(rs, key=lambda r: r['max_violation_m'])
        out[case] = {
            'trials': len(rs),
            'max_violation_m': worst['max_violation_m'],
            'worst_trial': {k: worst[k] for k in ('nominal', 'seed', 'trial',
                                                  'imperfections')},
            'relaxed_fraction': sum(r['relaxed_steps'] for r in rs) / steps,
            'fallback_steps': sum(r['fallback_steps'] for r in rs),
            'trials_outside_5mm': sum(r['max_violation_m'] > 5e-3 for r in rs),
            'max_tightening_m': max(r['max_tightening_m'] for r in rs),
            'by_nominal': {nom: max((r['max_violation_m'] for r in rs
                                     if r['nominal'] == nom), default=0.0)
                           for nom in NOMINALS},
        }
    return out


def main(argv=None):
    """Run the benchmark (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--cases', nargs='+', default=list(CASES), choices=CASES)
    ap.add_argument('--nominals', nargs='+', default=list(NOMINALS),
                    choices=NOMINALS)
    ap.add_argument('--seeds', type=int, default=3,
                    help='trials per case and nominal (default 3)')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--duration-s', type=float, default=8.0)
    ap.add_argument('--workers', type=int, default=os.cpu_count() or 1)
    ap.add_argument('--no-observer', action='store_true',
                    help='the filter without its disturbance observer')
    ap.add_argument('--json', help='write the summary and records here')
    args = ap.parse_args(argv)
    jobs = [(case, nom, args.seed, i, args.duration_s, not args.no_observer)
            for case in args.cases for nom in args.nominals
            for i in range(args.seeds)]
    t0 = time.perf_counter()
    if args.workers > 1:
        with multiprocessing.get_context('spawn').Pool(args.workers) as pool:
            records = pool.map(_run, jobs, chunksize=1)
    else:
        records = [_run(j) for j in jobs]
    summary = summarize(records)
    elapsed = time.perf_counter() - t0
    print(f'{len(records)} trials in {elapsed:.0f} s, observer '
          f"{'off' if args.no_observer else 'on'}")
    print(f"{'case':12s} {'worst violation':>16s} {'relaxed':>9s} {'>5 mm':>6s} "
          f"{'fallback':>8s} {'max tightening':>15s}")
    for case, s in summary.items():
        print(f"{case:12s} {s['max_violation_m'] * 1e3:13.1f} mm "
              f"{s['relaxed_fraction'] * 100:8.2f}% {s['trials_outside_5mm']:6d} "
              f"{s['fallback_steps']:8d} {s['max_tightening_m'] * 1e3:12.1f} mm")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, 'w', encoding='utf-8') as fh:
            json.dump({'summary': summary, 'records': records,
                       'observer': not args.no_observer,
                       'duration_s': args.duration_s, 'seeds': args.seeds,
                       'elapsed_s': elapsed}, fh, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
