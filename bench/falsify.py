r"""
Falsification campaign: try hard to push the filtered vehicle out of its box.

Every trial draws, from its own random generator, a box, ECBF gains, a
vehicle around the IF750A, an initial state inside the safe set and an
adversarial nominal controller, then simulates the filtered vehicle on the
ROS-free core: the nominal and the filter run at 200 Hz, the command is held
(zero-order hold) over five RK4 steps of 1 ms. The box violation (Euclidean
distance outside the box, m) is measured after every physics step.

What is drawn
-------------
* box: size 1..10 m per axis (log-uniform), centre anywhere within +-20 m
  (z too: the box need not lie above the ground);
* gains: p_1..p_4 of x/y and z, each the paper's (1, 4, 5, 5) and
  (1, 5, 10, 10) times a log-uniform factor in [0.4, 2.5];
* vehicle: mass and each inertia +-30 %, thrust limit and each torque limit
  +-30 % (thrust limit at least 1.3 times the weight);
* duration 5..10 s (or ``--duration-s``);
* initial state: position in the box (half of the draws within 0.5 m of a
  face), velocity up to 3 m/s, attitude level-ish, strongly tilted or
  uniform over SO(3) (so up to upside down), body rates up to 6 rad/s. A
  draw is kept only in the intersection of C_0..C_4: ``v_0 >= 0`` and
  ``v_1 >= 0`` on every face and an LP (as ``test/test_filter.py``'s
  ``lp_margin``, with the trial's gains and input box) finds a command
  meeting every order-2..4 row with a margin > 0. Rejected draws are
  counted;
* nominal (one kind per trial, see :data:`NOMINAL_KINDS`): full thrust,
  constant torques, maximum torque about a random axis, piecewise-constant
  commands switching every 0.2..1 s, the core PD tracker chasing a point
  beyond a face or a fast line through the box, bang-bang torques toggling
  at random. Commands may lie outside the input box.

Each trial i of ``--seed S`` gets the seed :func:`trial_seed` ``(S, i)``; the
trial is a function of that seed (and of ``--duration-s`` and ``--solver``)
alone, so it can be replayed by itself.

Usage::

    PYTHONPATH=. python bench/falsify.py --trials 1000 --seed 1 \
        --json /tmp/falsify.json --workers 2
    PYTHONPATH=. python bench/falsify.py --replay 123456789   # one trial
    PYTHONPATH=. python bench/falsify.py --seed 1 --only 17   # the same way
    PYTHONPATH=. python bench/falsify.py --trials 300 --seed 1 --kind hover

On a Dask cluster (``pip install -r requirements-bench.txt``; the
scheduler and every worker started from the same checkout and venv, with
``PYTHONPATH`` set to the checkout, see the README)::

    python bench/falsify.py --trials 100000 --seed 1 \
        --dask-scheduler tcp://10.0.0.5:8786 --json /tmp/falsify.json

one task per trial with the same per-trial seeds: the summary and the
records are those of a local run of the same ``--trials/--seed`` except
:data:`RUN_FIELDS` and :data:`RECORD_TIMING_FIELDS`.

``--kind`` forces one nominal kind on every trial (same boxes, vehicles and
initial states as without it); ``hover`` (hover thrust, no torque) is a
benign baseline that tells apart what the adversary causes from what the
initial states alone do.

A replay prints the trial's record and a step-by-step diagnosis: where the
relaxations are, and the first physics step at which a barrier v_0..v_4
(evaluated with the held command, in metres) went negative although the
filter had verified the rows at the sample instant.

The campaign's code is the package ``bench/falsification/`` (draws,
safe_set, nominals, trial, engines, report); this file is its command line
and names its entry points (:data:`__all__`).

"""

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from falsification.draws import draw_vehicle, trial_seed  # noqa: E402
from falsification.engines import DaskCampaignError, run_campaign  # noqa: E402
from falsification.fence import FENCE_KIND  # noqa: E402
from falsification.nominals import NOMINAL_KINDS  # noqa: E402
from falsification.pair import PAIR_KIND  # noqa: E402
from falsification.report import (diagnose, print_record, print_summary,  # noqa: E402
                                  Progress, RECORD_TIMING_FIELDS, RUN_FIELDS,
                                  write_json)
from falsification.safe_set import lp_margin  # noqa: E402
from falsification.trial import (build_trial, run_trial, VEHICLE_MODELS,  # noqa: E402
                                 VIOLATION_THRESHOLD_M)
from quad_cbf_ros.core.filter.safety_filter import FilterConfig  # noqa: E402

__all__ = ['build_trial', 'draw_vehicle', 'lp_margin', 'main', 'RECORD_TIMING_FIELDS',
           'run_campaign', 'RUN_FIELDS', 'run_trial', 'trial_seed', 'VIOLATION_THRESHOLD_M']


def _parse_options(items):
    """Return ((name, value), ...) from NAME=VALUE strings, checked."""
    import yaml
    out = []
    for item in items:
        name, sep, text = item.partition('=')
        if not sep:
            raise ValueError(f'--filter-option: expected NAME=VALUE, got {item!r}')
        value = yaml.safe_load(text)
        try:
            FilterConfig(**{name: value})      # raises naming the field
        except TypeError:
            raise ValueError(f'--filter-option: FilterConfig has no field '
                             f'{name!r}') from None
        out.append((name, value))
    return tuple(out)


def main(argv=None):
    """Command-line entry point."""
    ap = argparse.ArgumentParser(
        description='Falsification campaign of the CBF safety filter.')
    ap.add_argument('--trials', type=int, default=100)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--json', help='write summary and records to this file')
    ap.add_argument('--workers', type=int, default=None,
                    help='local processes (default: one per core)')
    ap.add_argument('--dask-scheduler', metavar='ADDRESS',
                    help='run the trials on the Dask cluster of this running '
                    'scheduler (e.g. tcp://10.0.0.5:8786) instead of local '
                    'processes; the summary is that of a local run')
    ap.add_argument('--dask-timeout', type=float, default=10.0, metavar='S',
                    help='seconds to wait for the scheduler and for a first '
                    'worker (default 10)')
    ap.add_argument('--duration-s', type=float, default=None,
                    help='trial duration (default: drawn per trial, 5..10 s);'
                    ' pass the same value to a replay')
    ap.add_argument('--solver', choices=('dense', 'osqp', 'daqp'),
                    default='dense',
                    help="filter solver (default dense, the filter's default; "
                    'osqp uses the DAQP rescue)')
    ap.add_argument('--kind', choices=NOMINAL_KINDS + ('hover', FENCE_KIND, PAIR_KIND),
                    help='force this nominal kind on every trial (hover: a '
                    'benign baseline; fence: a convex prism fence with '
                    'obstacles and a vehicle radius instead of the box, its '
                    'own nominals; pair: two filtered vehicles in one box, '
                    'both adversarial, scored on the separation too); pass '
                    'the same value to a replay')
    ap.add_argument('--vehicle', choices=VEHICLE_MODELS, default='rotors',
                    help='rotors (default): fly the four rotors with the '
                    "filter's default configuration; ideal: the paper's wrench "
                    'and input box; pass the same value to a replay')
    ap.add_argument('--filter-option', action='append', default=[],
                    metavar='NAME=VALUE', help='a FilterConfig field for every '
                    'trial, VALUE as YAML (e.g. recovery=least_violation, '
                    'disturbance_initial_bound_n=0); repeatable; pass the same '
                    'to a replay')
    ap.add_argument('--no-limit', action='store_true',
                    help='do not compute the physical limit (an optimal-control '
                    'solve, ~5-20 s) of the trials that leave the box')
    ap.add_argument('--replay', type=int, metavar='TRIAL_SEED',
                    help='re-run the trial with this seed and print details')
    ap.add_argument('--only', type=int, metavar='I',
                    help='re-run trial I of --seed and print details')
    args = ap.parse_args(argv)
    if args.dask_scheduler is not None and args.workers is not None:
        ap.error('--workers and --dask-scheduler exclude each other (the '
                 "cluster's worker threads run the trials)")
    try:
        options = _parse_options(args.filter_option)
    except ValueError as exc:
        ap.error(str(exc))
    if args.replay is not None or args.only is not None:
        seed = args.replay if args.replay is not None else \
            trial_seed(args.seed, args.only)
        rec = run_trial(seed, args.duration_s, args.solver, trace=True,
                        kind=args.kind, vehicle_model=args.vehicle,
                        filter_options=options, limit=not args.no_limit)
        print_record(rec)
        if args.kind != PAIR_KIND:         # a pair trial has no trace
            diagnose(rec)
        return 0

    try:
        summary, records = run_campaign(
            args.trials, args.seed, args.workers, args.duration_s, args.solver,
            Progress(), args.kind, dask_scheduler=args.dask_scheduler,
            dask_timeout_s=args.dask_timeout, vehicle_model=args.vehicle,
            filter_options=options, limit=not args.no_limit)
    except DaskCampaignError as exc:
        print(f'falsify.py: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('falsify.py: interrupted; the pending trials were cancelled',
              file=sys.stderr)
        return 130
    print_summary(summary)
    if args.json:
        write_json(args.json, summary, records)
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
