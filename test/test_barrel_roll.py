"""The barrel roll made safe: the body-rate barrier and the flip gate."""

from dataclasses import replace
from math import factorial, radians

import numpy as np
import pytest
from quad_cbf_ros.core.barriers import BarrierGains, BarrierModel, SafeBox
from quad_cbf_ros.core.dynamics import State
from quad_cbf_ros.core.extra_barriers import BodyRateBarrier
from quad_cbf_ros.core.filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.metrics import compute_metrics
from quad_cbf_ros.core.qp import available_backends
from quad_cbf_ros.core.scenario import load_scenario, scenario_from_dict
from quad_cbf_ros.core.simulation import run_offline
from quad_cbf_ros.core.vehicle import IF750A
import yaml

BOX = SafeBox((-4.0, -4.0, 2.0), (4.0, 4.0, 13.0))
TOL = 1e-6
# the finite-difference trajectories of the box-row tests (H = 2 ms samples)
from test_barriers import H, trajectory  # noqa: E402, I100
SOLVERS = ['osqp'] + (['daqp'] if 'daqp' in available_backends() else [])


def roll_config(**kw):
    """Return the filter settings of config/barrel_roll.yaml (plus kw)."""
    return replace(load_scenario('barrel_roll').filter_config, **kw)


def gate_of(cfg):
    return SafetyFilter(cfg)._gate


def rate_of_change(values):
    """d/dt at the centre sample by a polynomial fit through all samples."""
    n = len(values)
    t = (np.arange(n) - n // 2) * H
    coef = np.polynomial.polynomial.polyfit(t, values, n - 1)
    return coef[1] * factorial(1)


def row_value(row, u):
    c0, c_f, c_x, c_y = row
    return c0 + c_f * u[0] + c_x * u[1] + c_y * u[2]


# -- the scenario -----------------------------------------------------------

@pytest.fixture(scope='module')
def roll_run():
    sc = load_scenario('barrel_roll')
    log = run_offline(sc)
    return sc, log, compute_metrics(log, sc.filter_config.box,
                                    1 / sc.control_rate_hz)


def test_barrel_roll_rolls_and_never_leaves_the_box(roll_run):
    sc, log, m = roll_run
    assert sc.duration_s == 20.0 and len(log) == 4000
    assert m['max_violation_m'] <= 1e-3
    assert m['rolls'] >= 3                 # 10 at the time of writing
    assert m['relaxed_steps'] == 0         # the guarantee never lapses
    assert m['fallback_steps'] == 0


def test_every_logged_step_meets_every_enforced_row(roll_run):
    """The box rows, the rate rows and the gate row hold on the log."""
    sc, log, _ = roll_run
    filt = SafetyFilter(sc.filter_config)
    model = BarrierModel(filt.box, sc.filter_config.gains, sc.vehicle)
    rate = filt._rate
    assert set(log.status) <= {'active', 'pass_through'}
    for x, u in zip(log.state[::7], log.u_safe[::7]):
        assert model.row_residuals(x, u).max() <= TOL
        assert min(rate.conditions(x, u)) >= -TOL * 1e3    # rad^2/s^3
        _, row = filt._gate.rows(x)
        assert row_value(row, u) >= -TOL


def test_paper_settings_are_unchanged_by_the_new_fields():
    paper = load_scenario('barrel_roll_paper').filter_config
    assert paper.rate_limit_rps is None and paper.flip_guard_tilt_deg is None
    filt = SafetyFilter(paper)
    assert filt._rate is None and filt._gate is None
    assert filt._a_qp.shape == (14, 6)     # the same QP as before


# -- the rows against finite differences of simulated trajectories ---------

@pytest.mark.parametrize('seed', range(4))
def test_rate_rows_are_the_derivative_of_the_rate_barrier(seed):
    rng = np.random.default_rng(seed)
    barrier = BodyRateBarrier(9.0, 10.0, IF750A)
    x = State.from_euler((0.0, 0.0, 6.0), rng.uniform(-1, 1, 3),
                         rng.uniform(-1.0, 1.0, 3),
                         rng.uniform(-6.0, 6.0, 3)).to_array()
    u = np.array([rng.uniform(0, 39), *rng.uniform(-5.13, 5.13, 2), 0.01])
    h = np.array([barrier.values(s) for s in trajectory(x, u)])
    want = [rate_of_change(h[:, i]) + 10.0 * h[len(h) // 2, i]
            for i in (0, 1)]
    got = barrier.conditions(x, u)
    assert np.allclose(got, want, rtol=1e-6, atol=1e-6)
    # the condition holds exactly when tau lies within the torque bounds
    lo_x, hi_x, lo_y, hi_y = barrier.torque_bounds(x)
    for tau_x in np.linspace(-6, 6, 13):
        for tau_y in np.linspace(-6, 6, 13):
            cond = barrier.conditions(x, [10.0, tau_x, tau_y, 0.0])
            assert (cond[0] >= -1e-9) == (lo_x - 1e-12 <= tau_x <= hi_x + 1e-12)
            assert (cond[1] >= -1e-9) == (lo_y - 1e-12 <= tau_y <= hi_y + 1e-12)


BRAKE_STATES = [   # tilting towards the guard, far from a flip
    ((0.5, -0.3, 6.0), (0.3, -0.2, 0.1), (0.02, 0.05, 0.3), (0.8, 1.5, 0.2)),
    ((-1.0, 2.0, 8.0), (0.0, 0.5, -0.3), (-0.03, 0.01, 1.0), (-1.2, 0.3, 0.)),
    ((2.0, 0.0, 4.0), (-0.5, 0.0, 0.5), (0.0, -0.04, 0.0), (0.0, -2.0, 0.5)),
]
FLIP_STATES = [    # committed: inverted or spinning, budget to spare
    ((0.3, 0.2, 11.0), (0.5, -0.2, 2.5), (0.1, 2.0, 0.2), (0.5, -6.0, 0.1)),
    ((0.7, -0.4, 10.5), (0.3, 0.1, 2.0), (3.0, 0.1, 0.0), (-9.0, 0.5, 0.)),
    ((-0.5, 1.0, 11.5), (0.2, 0.2, 1.0), (0.0, 2.8, 1.0), (0.0, -12.5, 0.)),
]


@pytest.mark.parametrize('branch, states', [('brake', BRAKE_STATES),
                                            ('flip', FLIP_STATES)])
def test_gate_rows_are_the_derivative_of_the_gate_barriers(branch, states):
    """
    Check the gate's row: ``dh/dt + alpha h`` of the active branch.

    h_b (rad) and min_j B_j (m) are evaluated along an RK4 trajectory with
    u held; the row of the centre state, in the barrier's own units, must
    equal their finite-difference derivative plus alpha h.
    """
    gate = gate_of(roll_config())
    u = np.array([12.0, 1.5, -3.0, 0.01])
    for pos, vel, rpy, rates in states:
        x = State.from_euler(pos, vel, rpy, rates).to_array()
        traj = trajectory(x, u)
        assert {gate.rows(s)[0] for s in traj} == {branch}
        if branch == 'brake':
            h = np.array([gate.brake_value(s) for s in traj])
            alpha = gate.alpha_b
        else:
            vals = np.array([gate.budget_values(s) for s in traj])
            assert len(set(vals.argmin(axis=1))) == 1   # one active row
            h = vals.min(axis=1)
            alpha = gate.alpha_f
        want = rate_of_change(h) + alpha * h[len(h) // 2]
        got = row_value(gate.rows(x, scaled=False)[1], u)
        assert got == pytest.approx(want, rel=1e-5, abs=1e-5)


def test_backup_flip_time_is_consistent():
    """Along the backup manoeuvre the budget's time T falls at rate 1."""
    gate = gate_of(roll_config())
    dt = 1e-4
    for delta, rate in ((4.0, 0.0), (3.0, 6.0), (0.3, 2.0), (2.0, 13.5)):
        t0 = gate.backup_time(delta, rate)[0]
        accel = gate.a_c if rate < gate.w_c else 0.0
        t1 = gate.backup_time(delta - rate * dt - 0.5 * accel * dt * dt,
                              rate + accel * dt)[0]
        assert (t1 - t0) / dt == pytest.approx(-1.0, abs=1e-3)


# -- the filter with the extension ------------------------------------------

@pytest.mark.parametrize('solver', SOLVERS)
def test_a_guaranteed_command_meets_the_extra_rows(solver):
    cfg = roll_config(solver=solver)
    filt = SafetyFilter(cfg)
    model = BarrierModel(filt.box, cfg.gains, cfg.vehicle)
    rng = np.random.default_rng(5)
    u_min, u_max = np.array(IF750A.u_min), np.array(IF750A.u_max)
    seen = {'brake': 0, 'flip': 0}
    for _ in range(150):
        x = State.from_euler(rng.uniform([-3.5, -3.5, 3.0], [3.5, 3.5, 12.5]),
                             rng.uniform(-2, 2, 3),
                             rng.uniform([-3.1, -1.4, -3.1], [3.1, 1.4, 3.1]),
                             rng.uniform(-12, 12, 3)).to_array()
        u0 = np.array([rng.uniform(0, 39), *rng.uniform(-5.13, 5.13, 2), 0.0])
        res = filt.step(x, u0)
        cmd = res.command
        assert np.all(cmd >= u_min) and np.all(cmd <= u_max)
        branch, row = filt._gate.rows(x)
        if res.guarantee:
            seen[branch] += 1
            assert model.row_residuals(x, cmd).max() <= TOL
            assert min(filt._rate.conditions(x, cmd)) >= -1e-3
            assert row_value(row, cmd) >= -TOL
        else:
            assert res.status in (FilterStatus.RELAXED, FilterStatus.FALLBACK)
            assert res.max_residual > TOL
    assert seen['brake'] > 10 and seen['flip'] > 5


def test_filter_config_names_the_bad_field():
    for kw, needle in [({'rate_limit_rps': 0.0}, 'rate_limit_rps'),
                       ({'rate_gain': -1.0}, 'rate_gain'),
                       ({'flip_guard_tilt_deg': 95.0}, 'flip_guard_tilt_deg'),
                       ({'flip_exit_tilt_deg': 0.0}, 'flip_exit_tilt_deg'),
                       ({'flip_commit_rate_rps': 20.0}, 'flip_commit_rate_rps'),
                       ({'flip_commit_accel_rps2': 0.0},
                        'flip_commit_accel_rps2'),
                       ({'flip_brake_decel_rps2': 5.0}, 'flip_brake_decel_rps2'),
                       ({'flip_gains': (1.0, 0.0)}, 'flip_gains'),
                       ({'flip_gains': (1.0, 2.0, 3.0)}, 'flip_gains')]:
        with pytest.raises(ValueError, match=needle):
            roll_config(**kw)
    assert radians(FilterConfig().flip_exit_tilt_deg) > 0.0


def test_scenario_yaml_carries_the_new_keys():
    path = load_scenario.__globals__['scenario_path']('barrel_roll')
    data = yaml.safe_load(open(path, encoding='utf-8'))
    sc = scenario_from_dict(data)
    assert sc.filter_config.rate_limit_rps == 14.0
    assert sc.filter_config.flip_guard_tilt_deg == 3.0
    data['scenario']['filter']['flip_guard_tilt_deg'] = 120.0
    with pytest.raises(ValueError, match=r'scenario\.filter\.flip_guard'):
        scenario_from_dict(data)


def test_malformed_flip_gains_are_refused_by_name():
    for bad in ('fast', ['a', 'b'], 3.0, None):
        with pytest.raises(ValueError, match='flip_gains'):
            FilterConfig(box=BOX, gains=BarrierGains(), flip_gains=bad)
