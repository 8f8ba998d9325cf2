"""
The scenarios on the offline (RK4) backend.

``spiral_paper`` and ``barrel_roll_paper`` are the paper's two simulations
(ideal wrench actuation, the input box); ``spiral`` flies the rotor-level
IF750A (four rotors with a 30 ms lag, the rotor input set, the disturbance
observer). test_barrel_roll.py covers ``barrel_roll``.
"""

from dataclasses import replace
import os

import numpy as np
import pytest
from quad_cbf_ros.core.model.rotation import quaternion_from_rotvec
from quad_cbf_ros.core.scenarios.metrics import compute_metrics, count_rolls
from quad_cbf_ros.core.scenarios.runlog import RunLog
from quad_cbf_ros.core.scenarios.scenario import load_scenario, Plant, scenario_from_dict
from quad_cbf_ros.core.scenarios.simulation import run_offline
import yaml

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data')


def _run(name, **changes):
    sc = load_scenario(name)
    if changes:
        sc = replace(sc, **changes)
    log = run_offline(sc)
    return sc, log, compute_metrics(log, sc.filter_config.box,
                                    1 / sc.control_rate_hz)


def unrealizable_rows(path, vehicle, tol_n=1e-6):
    """Count the rows of a log.csv whose safe command the rotors cannot make."""
    log = RunLog.read_csv(path)
    f = log.u_safe @ vehicle.allocation_inverse().T
    bad = (f < vehicle.rotor_thrust_min_n - tol_n) | \
        (f > vehicle.rotor_thrust_max_n + tol_n)
    return int(bad.any(axis=1).sum()), f


@pytest.fixture(scope='module')
def spiral_paper():
    return _run('spiral_paper')


@pytest.fixture(scope='module')
def spiral():
    return _run('spiral')


def test_spiral_stays_inside_and_acts_when_the_paper_says(spiral_paper):
    sc, log, m = spiral_paper
    assert len(log) == 16000
    assert m['max_violation_m'] <= 1e-3
    # paper: the CBF regulates the nominal input from about 45 s
    assert 35.0 <= m['first_active_s'] <= 50.0
    assert m['fallback_steps'] == 0
    # before it acts, the tracker runs unmodified
    early = log.t < m['first_active_s']
    assert np.array_equal(log.u_safe[early], log.u_nom[early])


def test_spiral_thrust_is_regulated_near_the_ceiling(spiral_paper):
    sc, log, m = spiral_paper
    late = log.t > 60.0
    z = log.state[late, 2]
    assert z.max() <= 6.0 + 1e-3 and z.min() > 5.9
    # the tracker asks for more and more thrust to climb; the filter holds
    # the vehicle at the ceiling near hover thrust
    assert np.mean(log.u_nom[late, 0]) > sc.vehicle.hover_thrust_n + 1.0
    assert abs(np.mean(log.u_safe[late, 0]) - sc.vehicle.hover_thrust_n) < 0.2


def test_the_filter_on_the_input_box_is_as_before():
    """
    Check that the paper-faithful filter answers as it did.

    test/data/box_mode_reference.npz holds, for both paper scenarios, every
    state, nominal and safe command of their offline runs with the filter
    from before the rotors came (commit 7775785). Replayed in order through
    today's filter with ``input_model: box`` (and no state times, so no
    observer): every step meets the rows (pass-through or active), every
    pass-through is the nominal to the last bit, and every command is the
    reference's within OSQP's tolerance. (Bit for bit until the filter's
    step became one implementation: the reference's QPs were assembled
    with numpy, whose sums round differently, and OSQP's iterates follow
    the last bits of its data.)
    """
    from quad_cbf_ros.core.filter import FilterStatus, SafetyFilter
    ref = np.load(os.path.join(DATA, 'box_mode_reference.npz'))
    for name in ('spiral_paper', 'barrel_roll_paper'):
        cfg = load_scenario(name).filter_config
        assert cfg.input_model == 'box' and cfg.solver == 'osqp'
        filt = SafetyFilter(cfg)
        states, u_nom, u_safe = (ref[f'{name}_{k}'] for k in ('state', 'u_nom', 'u_safe'))
        worst = 0.0
        for k in range(len(states)):
            res = filt.step(states[k], u_nom[k])
            assert res.guarantee, (name, k, res.status)
            if res.status is FilterStatus.PASS_THROUGH:
                assert np.array_equal(res.command, u_nom[k]), (name, k)
            worst = max(worst, float(np.abs(res.command - u_safe[k]).max()))
        assert worst <= 2e-3, (name, worst)


def test_rotor_spiral_is_inside_and_realizable(spiral, tmp_path):
    sc, log, m = spiral
    assert sc.actuator == 'rotors' and sc.filter_config.input_model == 'rotors'
    assert sc.vehicle.motor_time_constant_s == 0.03
    assert m['max_violation_m'] == 0.0
    assert m['relaxed_steps'] == 0 and m['fallback_steps'] == 0
    path = tmp_path / 'log.csv'
    log.write_csv(str(path))
    bad, f = unrealizable_rows(str(path), sc.vehicle)
    assert bad == 0
    # the rotors are used, not only near hover
    assert f.max() > 5.0 and f.min() < 2.0
    late = log.t > 60.0
    assert log.state[late, 2].max() <= 6.0


def test_disturbed_rotor_spiral_stays_inside():
    """Mass +15 % and a 2 N wind that the filter's model does not know."""
    sc = load_scenario('spiral')
    sc = replace(sc, duration_s=60.0,
                 plant=Plant(mass_scale=1.15, external_force_n=(2.0, 0.0, 0.0)))
    log = run_offline(sc)
    box = sc.filter_config.box
    viol = max(box.violation(p) for p in log.state[:, 0:3])
    assert viol <= 1e-3
    assert 'fallback' not in set(log.status)
    # without the observer the same vehicle leaves the box
    no_obs = replace(sc, filter_config=replace(sc.filter_config,
                                               disturbance_observer=False))
    log0 = run_offline(no_obs)
    assert max(box.violation(p) for p in log0.state[:, 0:3]) > 0.02


def test_barrel_roll_paper_settings_stay_inside():
    sc, log, m = _run('barrel_roll_paper')
    assert sc.duration_s == 20.0 and len(log) == 4000
    assert m['max_violation_m'] <= 1e-3
    assert m['fallback_steps'] == 0


def test_roll_counter_counts_full_turns_about_any_axis():
    for axis in (np.array([1.0, 0, 0]), np.array([0, 0.6, 0.8])):
        angles = np.linspace(0.0, 2.5 * 2 * np.pi, 400)
        q = [quaternion_from_rotvec(axis * a) for a in angles]
        assert count_rolls(q) == 2
    q = [quaternion_from_rotvec([0.0, a, 0.0])
         for a in np.linspace(0.0, -3.2 * np.pi, 300)]
    assert count_rolls(q) == 1
    wobble = [quaternion_from_rotvec([0.3 * np.sin(a), 0, 0])
              for a in np.linspace(0, 40, 800)]
    assert count_rolls(wobble) == 0


def test_scenario_errors_name_the_key(tmp_path):
    base = yaml.safe_load(open(load_scenario.__globals__['scenario_path'](
        'spiral'), encoding='utf-8'))
    cases = [
        (('vehicle', 'mass_kg'), -1.0, 'scenario.vehicle.mass_kg'),
        (('filter', 'safe_box', 'min'), [2.0, -1.0, 2.0],
         'scenario.filter.safe_box'),
        (('filter', 'gains', 'p_z'), [1, 2, 3], 'scenario.filter.gains.p_z'),
        (('filter', 'wieghts'), [1, 1, 1, 1], 'wieghts'),
        (('nominal', 'type'), 'lqr', 'scenario.nominal.type'),
        (('initial_state', 'position_m'), [0, 0], 'scenario.initial_state'),
        (('control_rate_hz',), 300.0, 'physics_rate_hz'),
    ]
    for keys, value, needle in cases:
        data = yaml.safe_load(yaml.safe_dump(base))
        node = data['scenario']
        for k in keys[:-1]:
            node = node[k]
        node[keys[-1]] = value
        with pytest.raises(ValueError, match=needle.replace('.', r'\.')):
            scenario_from_dict(data)


@pytest.mark.parametrize('start, expect_relaxed', [
    ({'position_m': (0.0, 0.0, 6.3)}, False),            # above the ceiling
    ({'position_m': (1.2, 0.0, 4.0)}, True),             # beside the box
    ({'position_m': (0.9, 0.0, 4.0), 'velocity_mps': (0.8, 0.0, 0.0)}, True),
])
def test_a_start_outside_the_safe_set_is_driven_back_inside(start, expect_relaxed):
    """Outside the box, or inside but outside C_1..C_4 (rushing at a wall)."""
    from dataclasses import replace
    from quad_cbf_ros.core.model.dynamics import State
    from quad_cbf_ros.core.scenarios.scenario import NominalSpec
    sc = load_scenario('spiral_paper')
    hover = (sc.vehicle.hover_thrust_n, 0.0, 0.0, 0.0)
    sc = replace(sc, initial_state=State(**start), duration_s=6.0,
                 nominal=NominalSpec(kind='constant', command=hover))
    log = run_offline(sc)
    box = sc.filter_config.box
    viol = np.array([box.violation(p) for p in log.state[:, 0:3]])
    assert np.all(np.isfinite(log.u_safe))
    assert 'fallback' not in set(log.status)
    assert viol[-200:].max() == 0.0                  # back inside, and stays
    assert viol.max() <= box.violation(start['position_m']) + 0.15
    assert ('relaxed' in set(log.status)) == expect_relaxed


def test_a_new_control_rate_keeps_a_whole_number_of_physics_steps():
    sc = load_scenario('barrel_roll_paper')
    assert sc.with_overrides(control_rate_hz=400.0).physics_rate_hz == 1200.0
    assert sc.with_overrides(control_rate_hz=100.0).physics_rate_hz == 1000.0
    with pytest.raises(ValueError, match='control_rate_hz'):
        sc.with_overrides(control_rate_hz=0.0)
