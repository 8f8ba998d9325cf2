"""The two-vehicle trials of the falsification campaign (bench/falsification/pair.py)."""

import os
import sys

import numpy as np
from quad_cbf_ros.core.filter.neighbors import neighbor_state

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import pair, report, trial  # noqa: E402, I100
import falsify  # noqa: E402


def test_pair_trials_start_apart_inside_and_in_the_pairs_safe_set():
    for i in range(3):
        tr = pair.build_pair_trial(falsify.trial_seed(9, i), 2.0)
        sep = tr['separation_m']
        assert pair.SEPARATION_M[0] <= sep <= pair.SEPARATION_M[1]
        x1, x2 = tr['x0']
        assert np.linalg.norm(x1[0:3] - x2[0:3]) >= sep
        box = tr['box']
        assert min(h - lo for lo, h in zip(box.min_m, box.max_m)) >= 2.0 * sep
        for i_veh, veh in enumerate(tr['vehicles']):
            probe = pair._probe(box, tr['gains'], veh, 'rotors', sep)
            res = probe.step(tr['x0'][i_veh], np.array([veh.hover_thrust_n, 0, 0, 0]),
                             neighbors=[neighbor_state(tr['x0'][1 - i_veh])])
            assert res.in_safe_set


def test_a_pair_campaign_scores_the_separation_and_replays_exactly():
    seeds = [falsify.trial_seed(4, i) for i in range(3)]
    records = [trial.run_trial(s, 2.0, kind=pair.PAIR_KIND) for s in seeds]
    for rec in records:
        assert rec['kind'] == pair.PAIR_KIND
        # measured at the same physics steps: the violation is D - the least distance
        assert rec['separation_violation_m'] == max(
            0.0, rec['separation_m'] - rec['min_separation_m'])
        assert rec['control_steps'] == 2 * 400
        assert len(rec['nominal']) == 2
    summary = report.summarize(records, 4, 1, 0.0, 2.0, 'dense')
    assert summary['pair']['trials'] == 3
    assert summary['pair']['max_separation_violation_m'] == max(
        r['separation_violation_m'] for r in records)
    assert summary['by_kind']['pair']['trials'] == 3
    again = trial.run_trial(seeds[1], 2.0, kind=pair.PAIR_KIND)
    for key in set(again) - set(report.RECORD_TIMING_FIELDS):
        assert again[key] == records[1][key], key


def test_the_pairs_losing_seed_is_scored_as_close():
    """A chase of two vehicles without the barrier comes closer than D (the measure can fail)."""
    seed = falsify.trial_seed(3, 0)
    tr = pair.build_pair_trial(seed, 3.0)
    assert [n['kind'] for n in tr['nominal_info']] == ['chase', 'chase']
    with_barrier = pair.run_pair_trial(seed, 3.0)
    # the same trial with both filters blind to each other (no neighbour rows)
    without = pair.run_pair_trial(seed, 3.0, neighbors=False)
    assert with_barrier['separation_violation_m'] <= 1e-3
    assert without['separation_violation_m'] > 0.1
