"""
Time the filter's step where the predictive recovery runs (issue 15).

Flies falsification trials (``bench/falsification``: the campaign's
draws, the default rotor-level configuration) and times every
``SafetyFilter.step`` with ``time.perf_counter_ns`` around the call,
sorting the steps into: the rows met (pass-through or active), relaxed
steps that used the backup without a choice, and relaxed steps where the
backup's variants were flown ahead and one chosen
(:class:`quad_cbf_ros.core.filter.recovery.PredictiveBackup`; four
rollouts of 1.5 s). Also the same trials with ``predictive_recovery:
false`` (the default law alone) as the baseline of the same run, and with
``gatekeeper: true`` (its refused steps apart). ``--spiral`` adds the
rotor spiral's 80 s (the states of one offline run, stepped again by a
fresh filter) with the gatekeeper off and on.

This is a benchmark, not a test: it asserts nothing.

Usage::

    PYTHONPATH=. python bench/recovery_latency.py --trials 40 --seed 1 --json r.json
"""

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from falsification.draws import trial_seed  # noqa: E402, I100
from falsification.trial import build_trial, CONTROL_RATE_HZ, SUBSTEPS  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import (FilterConfig, FilterStatus,  # noqa: E402
                                                    SafetyFilter)
from quad_cbf_ros.core.model.plant import Plant  # noqa: E402


def fly(seed, predictive, gatekeeper=False):
    """Fly trial ``seed``; return {'met', 'relaxed', 'chose', 'refused'}: step times (ns)."""
    tr = build_trial(seed)
    veh = tr['vehicle']
    filt = SafetyFilter(FilterConfig(box=tr['box'], gains=tr['gains'], vehicle=veh,
                                     predictive_recovery=predictive,
                                     gatekeeper=gatekeeper))
    plant = Plant(veh, 'rotors', 1.0 / (CONTROL_RATE_HZ * SUBSTEPS))
    x = tr['x0'].copy()
    out = {'met': [], 'relaxed': [], 'chose': [], 'refused': []}
    clock = time.perf_counter_ns
    pb = filt._predictive
    for k in range(int(round(tr['duration_s'] * CONTROL_RATE_HZ))):
        t = k / CONTROL_RATE_HZ
        u0 = np.asarray(tr['nominal'](t, x), dtype=float)
        before = pb.choices if pb is not None else 0
        t0 = clock()
        res = filt.step(x, u0, t)
        dt = clock() - t0
        if res.gated:
            out['refused'].append(dt)
        elif pb is not None and pb.choices > before:
            out['chose'].append(dt)
        elif res.status in (FilterStatus.PASS_THROUGH, FilterStatus.ACTIVE):
            out['met'].append(dt)
        else:
            out['relaxed'].append(dt)
        x = plant.advance(x, res.command, SUBSTEPS)
    return out


def spiral():
    """Return the rotor spiral's step times (80 s), gatekeeper off and on."""
    from dataclasses import replace
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.core.scenarios.simulation import run_offline
    sc = load_scenario('spiral')
    log = run_offline(sc)
    clock = time.perf_counter_ns
    out = {}
    for gk in (False, True):
        filt = SafetyFilter(replace(sc.filter_config, gatekeeper=gk))
        ns = []
        for x, u0 in zip(log.state, log.u_nom):
            t0 = clock()
            filt.step(x, u0)
            ns.append(clock() - t0)
        out['gatekeeper_on' if gk else 'gatekeeper_off'] = stats(ns)
    return out


def stats(ns):
    """Return median, p99 and max (us) and the count of step times (ns)."""
    if not ns:
        return {'count': 0}
    us = np.asarray(ns, dtype=float) / 1e3
    return {'count': int(us.size), 'median_us': float(np.median(us)),
            'p99_us': float(np.percentile(us, 99)), 'max_us': float(us.max())}


def main(argv=None):
    """Run the benchmark; print and optionally write the JSON report."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[1])
    ap.add_argument('--trials', type=int, default=40)
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--json')
    ap.add_argument('--spiral', action='store_true',
                    help="also the rotor spiral's steps, gatekeeper off and on")
    args = ap.parse_args(argv)
    seeds = [trial_seed(args.seed, i) for i in range(args.trials)]
    report = {'command_line': ' '.join([sys.executable] + sys.argv), 'trials': args.trials,
              'seed': args.seed}
    for name, predictive, gk in (('predictive', True, False), ('default_law', False, False),
                                 ('gatekeeper', True, True)):
        fly(seeds[0], predictive, gk)       # warm-up (compilation, caches)
        acc = {'met': [], 'relaxed': [], 'chose': [], 'refused': []}
        for s in seeds:
            for key, vals in fly(s, predictive, gk).items():
                acc[key].extend(vals)
        every = acc['met'] + acc['relaxed'] + acc['chose'] + acc['refused']
        recovering = acc['relaxed'] + acc['chose']
        report[name] = {'all_steps': stats(every), 'rows_met_steps': stats(acc['met']),
                        'relaxed_steps': stats(recovering),
                        'relaxed_without_choice': stats(acc['relaxed']),
                        'choice_steps': stats(acc['chose']),
                        'refused_steps': stats(acc['refused'])}
    if args.spiral:
        report['spiral'] = spiral()
    for name in [n for n in ('predictive', 'default_law', 'gatekeeper', 'spiral')
                 if n in report]:
        for key, val in report[name].items():
            if val['count']:
                print(f"{name:12s} {key:24s} n {val['count']:6d}  median "
                      f"{val['median_us']:8.1f} us  p99 {val['p99_us']:8.1f}  max "
                      f"{val['max_us']:8.1f}")
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(report, fh, indent=1)
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
