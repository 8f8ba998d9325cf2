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


def _state(r, z_b, v=(0.0, 0.0, 0.0)):
    """Return a flat state at r with z_B along z_b (unit), body rates 0."""
    z_b = np.asarray(z_b, dtype=float) / np.linalg.norm(z_b)
    axis = np.cross((0.0, 0.0, 1.0), z_b)
    s, c = np.linalg.norm(axis), z_b[2]
    x = np.zeros(13)
    x[0:3], x[3:6] = r, v
    if s < 1e-12:
        x[9] = 1.0 if c > 0 else 0.0
        x[6] = 0.0 if c > 0 else 1.0
        return x
    half = 0.5 * math.atan2(s, c)
    x[6:9] = axis / s * math.sin(half)
    x[9] = math.cos(half)
    return x


def test_the_escape_bends_the_target_away_from_the_face_the_thrust_points_at():
    from quad_cbf_ros.core.filter import recovery
    from quad_cbf_ros.core.model.vehicle import IF750A
    from quad_cbf_ros.core.filter.barriers import SafeBox
    box = SafeBox((-2.0, -2.0, 0.0), (2.0, 2.0, 4.0))
    law = recovery.BackupController(IF750A, box, escape_gain=3.0)
    bp = law.params()
    # tilted 110 deg, the thrust toward the x_max face 0.2 m away
    z_b = np.array([math.sin(math.radians(110.0)), 0.0, math.cos(math.radians(110.0))])
    up = (0.0, 0.0, 1.0)
    d = recovery._escape(1.8, 0.0, 2.0, *z_b, *up, bp)
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-12)
    # toward the turn that lowers z_B . n fastest (-x here), away from the face
    assert d[0] < -0.5
    # the same start 1.5 m from every face (beyond escape_range_m): unchanged
    assert recovery._escape(0.0, 0.0, 2.0, *z_b, *up, bp) == up
    # upright under the ceiling: a hover's thrust points there, unchanged
    assert recovery._escape(0.0, 0.0, 3.9, 0.0, 0.0, 1.0, *up, bp) == up
    # and the law itself: at that hover the escape law commands the default's
    hover = _state((0.0, 0.0, 3.9), (0.05, 0.0, 1.0))
    base = recovery.BackupController(IF750A, box)
    assert np.array_equal(law(0.0, hover), base(0.0, hover))


def test_an_escape_variant_keeps_inside_a_start_the_shortest_turn_loses():
    # a campaign start (seed 1, rotors): 105 deg of tilt, the thrust toward
    # the y_max face 0.21 m away; the arc to z_d keeps pushing that way
    tr = trial.build_trial(6659077917786400, None, None, 'rotors')
    veh = tr['vehicle']
    hover = np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0])
    pb = PredictiveBackup(veh, tr['box'])
    pred = pb.predict(tr['x0'], hover)
    escape = [p for p, v in zip(pred, PredictiveBackup.VARIANTS) if v[4] > 0.0]
    shortest = [p for p, v in zip(pred, PredictiveBackup.VARIANTS) if v[4] == 0.0]
    assert min(shortest) > 0.1
    assert min(escape) <= 1e-3
