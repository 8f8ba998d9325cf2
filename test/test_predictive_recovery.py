"""
The predictive recovery: its rollouts, its choice, and what the filter flies.

* a rollout (``backup_rollout``) is the simulation of the backup law: the
  same law, mixer, rotors and RK4 flown step by step through the package's
  ``Plant`` leave the box by the same distance (1e-9 m);
* the choice is the variant predicted to leave least, the default law on a
  tie (inside, at a hover, every variant predicts 0);
* on starts the campaign lost with the default law alone, the filter with
  the predictive recovery leaves by no more than the default law's own
  prediction and by the chosen variant's prediction within 1 cm.
"""

import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.recovery import PredictiveBackup
from quad_cbf_ros.core.filter.rotor_set import RotorInputSet
from quad_cbf_ros.core.model.plant import Plant

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import trial  # noqa: E402, I100

#: campaign trials (seed 1 and 7, rotors) that left the box with the
#: default law alone
LOST_SEEDS = (3205059453153437, 4798731693314560, 8289267506397902)
CONTROL_DT_S = 0.005
SUBSTEPS = 5


def _outside(r, lo, hi):
    return float(np.linalg.norm(np.maximum(lo - r, 0.0) + np.maximum(r - hi, 0.0)))


def fly_law(law, vehicle, box, x0, f0, n_steps):
    """Fly ``law`` step by step through Plant; return the worst distance out, m."""
    rotors = RotorInputSet(vehicle)
    plant = Plant(vehicle, 'rotors', CONTROL_DT_S / SUBSTEPS)
    plant.actuator.thrusts_n = np.array(f0, dtype=float)
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    x = np.array(x0, dtype=float)
    worst = 0.0
    for _ in range(n_steps):
        u = rotors.allocate(law(0.0, x, None), vehicle.u_min, vehicle.u_max,
                            priority='attitude')
        x = plant.advance(x, u, SUBSTEPS)
        worst = max(worst, _outside(x[0:3], lo, hi))
    return worst


@pytest.fixture(scope='module')
def starts():
    out = []
    for seed in LOST_SEEDS:
        tr = trial.build_trial(seed, None, None, 'rotors')
        out.append((seed, tr))
    return out


def test_a_rollout_is_the_simulation_of_its_law(starts):
    for seed, tr in starts:
        veh, box, x0 = tr['vehicle'], tr['box'], tr['x0']
        pb = PredictiveBackup(veh, box, horizon_s=1.0)
        hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
        f0 = np.clip(pb.rotors.thrusts(hover), pb.rotors.f_min, pb.rotors.f_max)
        pred = pb.predict(x0, hover)
        assert max(pred) > 0.01, f'{seed}: no variant leaves; the check would be weak'
        for law, p in zip(pb.variants, pred):
            flown = fly_law(law, veh, box, x0, f0, int(round(1.0 / CONTROL_DT_S)))
            # the rollout stops at a hover inside: the worst lies before it
            assert flown == pytest.approx(p, abs=1e-9), seed


def test_the_choice_is_the_least_predicted_and_the_default_on_a_tie(starts):
    seed, tr = starts[0]
    veh, box, x0 = tr['vehicle'], tr['box'], tr['x0']
    hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    pb = PredictiveBackup(veh, box)
    pb(x0, hover)
    pred = pb.predicted_m
    assert pred[pb.choice] == min(pred)
    assert pred[pb.choice] < pred[0] - pb.hysteresis_m     # the default law loses here
    pb.restart()
    inside = np.zeros(13)
    inside[0:3] = 0.5 * (np.array(box.min_m) + np.array(box.max_m))
    inside[9] = 1.0
    pb(inside, hover)
    assert pb.predicted_m == [0.0] * len(PredictiveBackup.VARIANTS)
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
