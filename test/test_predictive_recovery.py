"""
The predictive recovery: its rollouts, its choice, and what the filter flies.

* a rollout (``backup_rollout``) is the simulation of the backup law: the
  same law, mixer, rotors and RK4 flown step by step through the package's
  ``Plant`` (test_recovery_stability's ``fly``) leave the box by the same
  distance (1e-9 m);
* the choice is the variant predicted to leave least, the default law on a
  tie (inside, at a hover, every variant predicts 0);
* on starts the campaign lost with the default law alone, the filter with
  the predictive recovery leaves by no more than the default law's own
  prediction and by the chosen variant's prediction within 1 cm.
"""

import math
import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.recovery import PredictiveBackup
from test_recovery_stability import CONTROL_HZ, fly, SUBSTEPS  # noqa: I100

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import trial  # noqa: E402, I100

#: campaign trials (seed 1 and 7, rotors) that left the box with the
#: default law alone
LOST_SEEDS = (3205059453153437, 4798731693314560, 8289267506397902)


@pytest.fixture(scope='module')
def starts():
    out = []
    for seed in LOST_SEEDS:
        tr = trial.build_trial(seed, None, None, 'rotors')
        out.append((seed, tr))
    return out


def test_the_flights_step_as_the_rollouts_do():
    # control periods of 5 ms, each 5 RK4 steps (PredictiveBackup's defaults)
    defaults = PredictiveBackup.__init__.__defaults__[:3]
    assert (1.0 / CONTROL_HZ, defaults[0] / SUBSTEPS) == (defaults[0], defaults[2])


def test_a_rollout_is_the_simulation_of_its_law(starts):
    for seed, tr in starts:
        veh, box, x0 = tr['vehicle'], tr['box'], tr['x0']
        pb = PredictiveBackup(veh, box, horizon_s=1.0)
        hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
        f0 = np.clip(pb.rotors.thrusts(hover), pb.rotors.f_min, pb.rotors.f_max)
        pred = pb.predict(x0, hover)
        assert max(pred) > 0.01, f'{seed}: no variant leaves; the check would be weak'
        for law, p in zip(pb.variants, pred):
            flown = fly(veh, x0, box, 1.0, backup=law, thrusts_n=f0)['outside_m']
            # the rollout stops at a hover inside: the worst lies before it
            assert flown == pytest.approx(p, abs=1e-9), seed


def test_the_choice_is_the_least_predicted_and_the_default_on_a_tie(starts):
    seed, tr = starts[0]
    veh, box, x0 = tr['vehicle'], tr['box'], tr['x0']
    hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    pb = PredictiveBackup(veh, box)
    pb(x0, hover)
    pred = pb.predicted_m
    # the current (default) law leaves: every variant was flown, as predict does
    assert pred == pb.predict(x0, hover)
    assert pred[pb.choice] == min(pred)
    assert pred[pb.choice] < pred[0] - pb.hysteresis_m     # the default law loses here
    pb.restart()
    inside = np.zeros(13)
    inside[0:3] = 0.5 * (np.array(box.min_m) + np.array(box.max_m))
    inside[9] = 1.0
    pb(inside, hover)
    # the current law stays inside: no other can replace it, none is flown
    assert pb.predicted_m[0] == 0.0
    assert all(math.isnan(p) for p in pb.predicted_m[1:])
    assert pb.predict(inside, hover) == [0.0] * len(PredictiveBackup.VARIANTS)
    assert pb.choice == 0


@pytest.mark.parametrize('seed', LOST_SEEDS)
def test_the_filter_flies_the_prediction(seed):
    on = trial.run_trial(seed, limit=False)
    off = trial.run_trial(seed, limit=False,
                          filter_options=(('predictive_recovery', False),))
    tr = trial.build_trial(seed, None, None, 'rotors')
    veh = tr['vehicle']
    hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    pred = PredictiveBackup(veh, tr['box']).predict(tr['x0'], hover)
    assert off['max_violation_m'] > 0.01              # lost without the prediction
    assert on['max_violation_m'] <= pred[0] + 1e-3
    assert on['max_violation_m'] <= min(pred) + 0.01
    assert on['max_violation_m'] < off['max_violation_m']
