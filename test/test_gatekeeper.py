"""
The gatekeeper (``FilterConfig.gatekeeper``): refuse a command no backup recovers from.

* where the nominal's filtered command is recoverable (a hover in the
  box, the spiral's first seconds), the gatekeeper changes nothing: the
  same commands bit for bit;
* a campaign trial that meets every row for 2.5 s on its way into a state
  no backup saves (7885328501158529: 6.8 m/s, then on its back, 1.55 m
  out) is refused on the way (at 3.245 s; the backup then flies for 20
  steps before the nominal is checked again) and stays inside; its
  refusals are reported in the result and counted;
* the configuration it needs is checked when the filter is built.
"""

from dataclasses import replace
import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.filter.safe_set import Geofence
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, SafetyFilter
from quad_cbf_ros.core.scenarios.scenario import load_scenario
from quad_cbf_ros.core.scenarios.simulation import run_offline

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import trial  # noqa: E402, I100

LOST_WHILE_ACTIVE = 7885328501158529


def test_recoverable_flight_is_unchanged_bit_for_bit():
    sc = load_scenario('spiral').with_overrides(duration_s=8.0)
    plain = run_offline(sc)
    gated = run_offline(replace(sc, filter_config=replace(sc.filter_config,
                                                          gatekeeper=True)))
    assert np.array_equal(plain.u_safe, gated.u_safe)
    assert np.array_equal(plain.state, gated.state)


def test_a_flight_into_an_unrecoverable_state_is_refused_on_the_way():
    off = trial.run_trial(LOST_WHILE_ACTIVE, limit=False)
    on = trial.run_trial(LOST_WHILE_ACTIVE, limit=False,
                         filter_options=(('gatekeeper', True),))
    assert off['max_violation_m'] > 1.0
    assert on['max_violation_m'] <= trial.VIOLATION_THRESHOLD_M
    assert on['relaxed_steps'] < off['relaxed_steps']


def test_refusals_are_reported_and_counted():
    tr = trial.build_trial(LOST_WHILE_ACTIVE, None, None, 'rotors')
    veh = tr['vehicle']
    filt = SafetyFilter(FilterConfig(gains=tr['gains'], vehicle=veh, box=tr['box'],
                                     gatekeeper=True))
    dt_c = 1.0 / trial.CONTROL_RATE_HZ
    dt_p = dt_c / trial.SUBSTEPS
    act = trial.make_actuator('rotors', veh, dt_p)
    x = tr['x0'].copy()
    gated = []
    for k in range(int(round(3.5 / dt_c))):
        t = k * dt_c
        res = filt.step(x, np.asarray(tr['nominal'](t, x), dtype=float), t_s=t)
        if res.gated:
            gated.append(res)
        for wrench in act.wrenches(res.command, trial.SUBSTEPS):
            x = trial.rk4_step_fast(x, wrench, dt_p, veh)
    refused = [r for r in gated if 'gatekeeper: the command leaves by' in r.solver_message]
    held = [r for r in gated if 'gatekeeper: holding the backup' in r.solver_message]
    assert refused and filt.gatekeeper_refusals == len(refused)
    # each refusal flies its backup for the hold's steps (unless one relaxes)
    assert len(refused) + len(held) == len(gated)
    assert 0 < len(held) <= len(refused) * SafetyFilter._GATE_HOLD_STEPS
    assert all(np.isfinite(r.command).all() for r in gated)
    # the backup does not meet the rows here: the CBF's guarantee is off
    assert all(r.status.value in ('active', 'relaxed') for r in gated)
    assert all(r.guarantee == (r.status.value == 'active') for r in gated)


@pytest.mark.parametrize('kw, name', [
    ({'predictive_recovery': False}, 'gatekeeper'),
    ({'recovery': 'least_violation'}, 'gatekeeper'),
    ({'gatekeeper': 'yes'}, 'gatekeeper'),
])
def test_configuration_it_needs_is_checked(kw, name):
    with pytest.raises(ValueError, match=name):
        FilterConfig(**dict({'gatekeeper': True}, **kw))


def test_a_polygon_fence_is_refused():
    fence = Geofence(polygon_xy_m=(0.0, 0.0, 4.0, 0.0, 2.0, 4.0),
                     z_min_m=0.0, z_max_m=3.0)
    with pytest.raises(ValueError, match='gatekeeper: needs the box fence'):
        FilterConfig(box=SafeBox(), geofence=fence, gatekeeper=True)
