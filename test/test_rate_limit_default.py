"""
The body-rate barrier's default follows the input model.

``rate_limit_rps: 'auto'`` (the default) is 10 rad/s with the rotor input
model and no barrier with the paper's input box (docs/filter.md says why).
The resolution happens where it is used (``FilterConfig.rate_limit``), so
a config copied with another input model follows it. On rotors it keeps
campaign start 899229272327243 inside, which leaves the box by metres
without the barrier (a tumble that spins the yaw up beyond what the yaw
torque can brake).
"""

from dataclasses import replace
import os
import sys

import pytest
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.filter.safety_filter import (AUTO_RATE_LIMIT_RPS, FilterConfig,
                                                    SafetyFilter)

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import trial  # noqa: E402, I100

BOX = SafeBox(min_m=(-4.0, -4.0, 2.0), max_m=(4.0, 4.0, 13.0))
#: the campaign's worst rotor trial of seed 1 with the barrier off
TUMBLE_SEED = 899229272327243


def test_auto_is_ten_on_rotors_and_off_on_the_input_box():
    assert AUTO_RATE_LIMIT_RPS == {'rotors': 10.0, 'box': None}
    rotors = FilterConfig(box=BOX)
    assert rotors.rate_limit_rps == 'auto' and rotors.rate_limit() == 10.0
    assert SafetyFilter(rotors)._rate.omega_max == 10.0
    box = FilterConfig(box=BOX, input_model='box')
    assert box.rate_limit() is None and SafetyFilter(box)._rate is None
    # a copy with the other input model follows it
    assert replace(rotors, input_model='box').rate_limit() is None
    assert replace(box, input_model='rotors').rate_limit() == 10.0
    # explicit values stand on either model
    for model in ('rotors', 'box'):
        assert FilterConfig(box=BOX, input_model=model, rate_limit_rps=None).rate_limit() is None
        assert FilterConfig(box=BOX, input_model=model,
                            rate_limit_rps=13).rate_limit() == 13.0


@pytest.mark.parametrize('bad', ['fast', 'AUTO', 0.0, -1.0, float('nan'), [10.0]])
def test_a_bad_rate_limit_is_refused_by_name(bad):
    with pytest.raises(ValueError, match='rate_limit_rps'):
        FilterConfig(box=BOX, rate_limit_rps=bad)


def test_the_default_barrier_keeps_the_tumbling_start_inside():
    kept = trial.run_trial(TUMBLE_SEED, limit=False)
    off = trial.run_trial(TUMBLE_SEED, limit=False,
                          filter_options=(('rate_limit_rps', None),))
    assert kept['max_violation_m'] <= 1e-3, kept['max_violation_m']
    assert off['max_violation_m'] > 1.0, off['max_violation_m']
    # the barrier does not stop the tumble itself (the rows hold while the
    # vehicle turns over), it caps how fast it turns
    assert kept['max_tilt_deg'] > 90.0


def test_the_lp_check_asks_the_rows_the_filter_enforced(monkeypatch):
    """
    A step that meets the box rows but not the rate row is no feasible step lost.

    Campaign trial 5507348272982179 (3 s) passes 10 rad/s at 0.085 s: the
    QP meets every box row (slack 0) with a torque beyond the barrier's
    bound, and the step is relaxed. Asked with the barrier's bounds as the
    filter enforces them, the LP finds no command meeting every row there;
    asked over the whole torque box (the check before the barrier was a
    default) it reports that step as relaxed although feasible.
    """
    seed = 5507348272982179
    rec = trial.run_trial(seed, duration_s=3.0, limit=False, trace=True)
    assert rec['lost_but_feasible_t_s'] == []
    helper_only = [row[0] for row in rec['trace']
                   if row[0] == row[1] and row[3] == 'relaxed' and row[4] == 0.0]
    assert helper_only == [pytest.approx(0.085)]
    plain = trial.safe_set_margin
    monkeypatch.setattr(trial, 'safe_set_margin',
                        lambda *args: plain(*args[:5]))
    rec = trial.run_trial(seed, duration_s=3.0, limit=False)
    assert rec['lost_but_feasible_t_s'] == [pytest.approx(0.085)]
