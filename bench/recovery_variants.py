"""
Choose the predictive recovery's backup laws from the starts a campaign lost.

For every trial of the given campaign reports (``bench/falsify.py --json``)
that left its box, each law of a grid (``turn_gain_rps``,
``authority_floor``, ``inverted_floor``, ``authority_margin``,
``escape_gain`` of :class:`quad_cbf_ros.core.filter.recovery.BackupController`,
the attitude gain near level the default's) is flown alone from the trial's start by
the filter's own rollout (:meth:`PredictiveBackup.predict`: the trial's
vehicle, its rotors and lag, ``--horizon-s`` ahead). A greedy choice then
adds, to the default law, the law that lowers the sum over the starts of
the least predicted excursion most, until ``--count`` laws. Laws that fail
``test/test_recovery_stability.py`` (it flies every variant of
``PredictiveBackup.VARIANTS``) are left out with ``--exclude``.

Example (the choice of ``PredictiveBackup.VARIANTS``, made from the
campaigns of commit 2a434ec, i.e. the starts the earlier variants lost;
``35,0.05,0.25,0.8,0`` lets a yaw rate grow in one of the stability test's
flights; the escape gain was added later, see docs/falsification.md)::

    python bench/falsify.py --trials 300 --seed 1 --workers 2 --json out/c1.json
    python bench/falsify.py --trials 300 --seed 7 --workers 2 --json out/c7.json
    python bench/recovery_variants.py out/c1.json out/c7.json --exclude 35,0.05,0.25,0.8,0
"""

import argparse
import itertools
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

TURN_GAINS = (7.5, 12.0, 18.0, 25.0, 35.0)
FLOORS = (0.05, 0.1, 0.25, 0.5)
INVERTED_FLOORS = (0.1, 0.25, 0.5, 1.0)
MARGINS = (0.5, 0.8)
ESCAPES = (0.0, 3.0)
DEFAULT_LAW = (7.5, 0.5, 1.0, 0.5, 0.0)


def lost_starts(reports, threshold_m=1e-3):
    """Return (seed, violation m, limit m or None) of each trial outside its box."""
    out = []
    for path in reports:
        with open(path, encoding='utf-8') as fh:
            rep = json.load(fh)
        vm = rep['summary'].get('vehicle_model', 'rotors')
        for t in rep['trials']:
            if t.get('max_violation_m', 0.0) > threshold_m:
                out.append((t['seed'], t['max_violation_m'], t.get('limit_m'),
                            t.get('vehicle_model', vm)))
    return out


def predicted(starts, laws, horizon_s):
    """Return the predicted excursion (m), shape (len(starts), len(laws))."""
    from bench.falsification.trial import build_trial
    from quad_cbf_ros.core.filter.recovery import PredictiveBackup
    out = np.zeros((len(starts), len(laws)))
    for i, (seed, _, _, vm) in enumerate(starts):
        tr = build_trial(seed, None, None, vm)
        veh, box = tr['vehicle'], tr['box']
        pb = PredictiveBackup(veh, box, horizon_s=horizon_s)
        pb.variants = [PredictiveBackup.law(veh, box, law) for law in laws]
        hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
        out[i] = pb.predict(tr['x0'], hover, rotors=vm == 'rotors')
    return out


def greedy(pred, laws, count, first, excluded=()):
    """Return the indices of ``count`` laws: ``first``, then the greedy choice."""
    chosen = [first]
    while len(chosen) < count:
        cand = [j for j in range(len(laws)) if j not in chosen and laws[j] not in excluded]
        if not cand:
            break
        chosen.append(min(cand, key=lambda j: pred[:, chosen + [j]].min(axis=1).sum()))
    return chosen


def _law(text):
    vals = tuple(float(v) for v in text.split(','))
    if len(vals) != 5:
        raise argparse.ArgumentTypeError(
            f'expected turn,floor,inverted,margin,escape; got {text!r}')
    return vals


def main(argv=None):
    """Print each lost start's predictions and the greedy choice."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('reports', nargs='+', help='campaign JSON reports')
    p.add_argument('--count', type=int, default=4, help='laws to choose, the default first')
    p.add_argument('--horizon-s', type=float, default=3.0)
    p.add_argument('--exclude', type=_law, action='append', default=[],
                   metavar='TURN,FLOOR,INVERTED,MARGIN,ESCAPE')
    args = p.parse_args(argv)
    from quad_cbf_ros.core.filter.recovery import PredictiveBackup
    laws = list(itertools.product(TURN_GAINS, FLOORS, INVERTED_FLOORS, MARGINS, ESCAPES))
    starts = lost_starts(args.reports)
    if not starts:
        print('no trial left its box')
        return 0
    pred = predicted(starts, laws, args.horizon_s)
    first = laws.index(DEFAULT_LAW)
    shipped = [laws.index(v) for v in PredictiveBackup.VARIANTS if v in laws]
    chosen = greedy(pred, laws, args.count, first, set(args.exclude))
    for name, idx in (('default law alone', [first]), ('shipped VARIANTS', shipped),
                      ('greedy choice', chosen), ('all laws', list(range(len(laws))))):
        best = pred[:, idx].min(axis=1)
        print(f'{name:18s}: sum {best.sum():.3f} m, worst {best.max():.3f} m, '
              f'{int((best > 1e-3).sum())} of {len(starts)} predicted outside')
    print('greedy choice:', [laws[j] for j in chosen])
    for (seed, viol, limit, vm), row in zip(starts, pred):
        print(f'  {seed} ({vm}): flew {viol:.3f} m, limit {limit}, shipped '
              f'{row[shipped].min():.3f} m, greedy {row[chosen].min():.3f} m')
    return 0


if __name__ == '__main__':
    sys.exit(main())
