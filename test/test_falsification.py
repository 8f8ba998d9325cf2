"""A fast subset of the falsification campaign of bench/falsify.py."""

import json
import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.model import dynamics

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    # a plain import, so that spawned workers find the module too
    sys.path.insert(0, BENCH)

from falsification import trial  # noqa: E402, I100
import falsify  # noqa: E402

SEED = 2024
TRIALS = 24
DURATION_S = 3.0


@pytest.fixture(scope='module')
def campaign():
    return falsify.run_campaign(TRIALS, SEED, workers=2, duration_s=DURATION_S)


def test_trials_fly_the_cores_fast_step():
    """No copy of the physics: the core's step, bit-identical to rk4_step."""
    assert trial.rk4_step_fast is dynamics.rk4_step_fast
    assert not hasattr(trial, '_derivative')
    rng = np.random.default_rng(5)
    for _ in range(100):
        veh = falsify.draw_vehicle(rng)
        x = rng.normal(size=13) * rng.uniform(0.1, 10.0)
        x[6:10] /= np.linalg.norm(x[6:10])
        u = rng.normal(size=4) * 10.0
        assert np.array_equal(trial.rk4_step_fast(x, u, 1e-3, veh),
                              dynamics.rk4_step(x, u, 1e-3, veh))


def test_initial_states_lie_in_the_safe_set():
    for i in range(4):
        tr = falsify.build_trial(falsify.trial_seed(SEED, i), DURATION_S)
        x0, model = tr['x0'], tr['model']
        assert model.state_barriers(x0).min() >= 0.0
        assert falsify.lp_margin(x0, model, tr['vehicle']) > 0.0
        assert tr['lp_margin_m'] > 0.0
        box = tr['box']
        assert np.all(x0[0:3] >= box.min_m) and np.all(x0[0:3] <= box.max_m)


def test_trial_seeds_are_distinct_and_stable():
    seeds = [falsify.trial_seed(1, i) for i in range(1000)]
    assert len(set(seeds)) == 1000
    assert all(0 <= s < 2 ** 53 for s in seeds)
    assert seeds[:3] == [falsify.trial_seed(1, i) for i in range(3)]


@pytest.mark.slow
def test_no_violation_without_relaxation(campaign):
    summary, records = campaign
    assert summary['trials'] == TRIALS and None not in records
    assert summary['violating_without_relaxation'] == 0, \
        summary['violating_without_relaxation_seeds']
    for rec in records:
        if not rec['relaxed']:
            assert rec['max_violation_m'] <= falsify.VIOLATION_THRESHOLD_M, rec
    # the filter relaxes only where no admissible command meets the rows
    assert summary['lost_but_feasible_trials'] == 0, \
        summary['lost_but_feasible_seeds']
    assert summary['relaxed_seeds'] == [r['seed'] for r in records
                                        if r['relaxed']]
    assert len({r['kind'] for r in records}) >= 5


@pytest.mark.slow
def test_replayed_trial_reproduces_its_record(campaign, capsys):
    _, records = campaign
    rec = max(records, key=lambda r: (r['max_violation_m'], r['relaxed_steps']))
    again = falsify.run_trial(rec['seed'], DURATION_S)
    for key in ('initial_state', 'max_violation_m', 'max_violation_t_s',
                'min_barrier_m', 'min_face_margin_m', 'relaxed_steps',
                'fallback_steps', 'max_tilt_deg', 'kind'):
        assert again[key] == rec[key], key
    # the command line replays the same trial by campaign seed and index
    assert falsify.main(['--seed', str(SEED), '--only', str(rec['index']),
                         '--duration-s', str(DURATION_S)]) == 0
    out = capsys.readouterr().out
    assert f"max_violation_m: {json.dumps(rec['max_violation_m'])}" in out
    assert f"seed: {rec['seed']}" in out


def test_command_line_writes_the_json(tmp_path, capsys):
    path = tmp_path / 'f.json'
    assert falsify.main(['--trials', '2', '--seed', '3', '--workers', '1',
                         '--duration-s', '0.2', '--json', str(path)]) == 0
    data = json.loads(path.read_text())
    summary = data['summary']
    for key in ('trials', 'violating_trials', 'violating_without_relaxation',
                'relaxed_trials', 'relaxed_seeds', 'max_violation_m',
                'max_violation_never_relaxed_m', 'elapsed_s', 'workers'):
        assert key in summary
    assert summary['trials'] == 2 and len(data['trials']) == 2
    assert 'violating' in capsys.readouterr().out


def test_recovery_levels_before_it_brakes():
    """
    The campaign's worst trial once: an inverted vehicle, a rotor set.

    Trial 3321066254939518 (seed 1 of the 1000-trial campaign) starts at
    126 deg of tilt with a tracker chasing a point far below the box: no
    command meets the rows from 0.06 s on. With a thrust-first mixer the
    backup's full-thrust braking left no torque to level with, and the
    vehicle fell 220 m; the attitude-first mixer levels, then brakes.
    """
    rec = falsify.run_trial(3321066254939518)
    assert rec['relaxed_steps'] > 0 and not rec['guarantee_every_step']
    assert rec['max_violation_m'] <= 0.05
    least = falsify.run_trial(3321066254939518,
                              filter_options=(('recovery', 'least_violation'),))
    assert least['max_violation_m'] > 1.0
