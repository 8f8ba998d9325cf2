"""The barrel roll on rotors made safe: the body-rate barrier and the flip gate."""

import csv
from dataclasses import replace
from math import factorial, radians

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import BarrierGains, BarrierModel, SafeBox
from quad_cbf_ros.core.filter.extra_barriers import BodyRateBarrier, spin_up_thrust
from quad_cbf_ros.core.filter.qp import available_backends
from quad_cbf_ros.core.filter.rotor_set import RotorInputSet
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.dynamics import rk4_step, State
from quad_cbf_ros.core.model.rotation import (quaternion_conjugate, quaternion_multiply,
                                              rotvec_from_quaternion)
from quad_cbf_ros.core.model.vehicle import IF750A
from quad_cbf_ros.core.scenarios.metrics import compute_metrics
from quad_cbf_ros.core.scenarios.scenario import load_scenario, scenario_from_dict
from quad_cbf_ros.core.scenarios.simulation import run_offline
import yaml

BOX = SafeBox((-4.0, -4.0, 2.0), (4.0, 4.0, 13.0))
TOL = 1e-6
# the finite-difference trajectories of the box-row tests (H = 2 ms samples)
from test_barriers import H, trajectory  # noqa: E402, I100
SOLVERS = ['dense', 'osqp'] + (['daqp'] if 'daqp' in available_backends() else [])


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

def net_turn_deg(quaternions):
    """Largest net turn (deg) about a body axis reached along the attitudes."""
    total = np.zeros(3)
    best = 0.0
    for a, b in zip(quaternions[:-1], quaternions[1:]):
        total += rotvec_from_quaternion(
            quaternion_multiply(quaternion_conjugate(a), b))
        best = max(best, float(np.abs(total).max()))
    return np.degrees(best)


@pytest.fixture(scope='module')
def roll_run(tmp_path_factory):
    """Run config/barrel_roll.yaml offline; return it with log.csv read back."""
    sc = load_scenario('barrel_roll')
    log = run_offline(sc)
    path = tmp_path_factory.mktemp('barrel_roll') / 'log.csv'
    log.write_csv(path)
    with open(path, newline='', encoding='utf-8') as fh:
        rows = list(csv.DictReader(fh))
    return sc, log, rows, compute_metrics(log, sc.filter_config.box,
                                          1 / sc.control_rate_hz)


def test_barrel_roll_flies_the_rotor_level_vehicle():
    sc = load_scenario('barrel_roll')
    assert sc.actuator == 'rotors'
    assert sc.vehicle.motor_time_constant_s == 0.03
    assert sc.filter_config.input_model == 'rotors'
    assert sc.vehicle.rotor_thrust_max_n == 9.75


@pytest.mark.slow
def test_barrel_roll_rolls_and_never_leaves_the_box(roll_run):
    sc, log, _, m = roll_run
    assert sc.duration_s == 20.0 and len(log) == 4000
    pos = log.state[:, 0:3]
    lo, hi = np.array(sc.filter_config.box.min_m), np.array(sc.filter_config.box.max_m)
    assert (pos >= lo).all() and (pos <= hi).all()         # 0 mm outside
    assert m['max_violation_m'] == 0.0
    # a complete roll: the net turn about body y passes 360 deg (the
    # metric's 'rolls' floors the net turn at the end, which after one flip
    # that ends upright is 0 or 1 by a hundredth of a degree)
    assert net_turn_deg(log.state[:, 6:10]) >= 360.0
    assert m['max_tilt_deg'] > 170.0
    assert m['fallback_steps'] == 0
    # the gate and the rate barrier cannot always be met on rotors (docs,
    # section 4): relaxed steps happen, but stay a minority
    assert m['relaxed_steps'] < 0.35 * len(log)


@pytest.mark.slow
def test_every_logged_command_is_realizable(roll_run):
    """From log.csv: every command's rotor thrusts lie in [0, 9.75] N."""
    sc, _, rows, _ = roll_run
    veh = sc.vehicle
    assert len(rows) == 4000
    for row in rows:
        u = [float(row[k]) for k in ('f_safe', 'tx_safe', 'ty_safe',
                                     'tz_safe')]
        f = veh.rotor_thrusts(u)
        assert f.min() >= veh.rotor_thrust_min_n - 1e-6
        assert f.max() <= veh.rotor_thrust_max_n + 1e-6


@pytest.mark.slow
def test_every_guaranteed_step_meets_every_enforced_row(roll_run):
    """
    Active and pass-through steps meet the box, rate and gate rows.

    The box rows are those the filter enforces with its disturbance
    observer: shifted by the estimate, tightened by its bound (both taken
    from a replay of the run through a fresh filter, which reproduces the
    log exactly), and checked here on the rows themselves.
    """
    sc, log, _, _ = roll_run
    filt = SafetyFilter(sc.filter_config)
    model = BarrierModel(filt.box, sc.filter_config.gains, sc.vehicle)
    rate = filt._rate
    assert set(log.status) <= {'active', 'pass_through', 'relaxed'}
    ok = np.isin(log.status, ('active', 'pass_through'))
    assert ok.sum() > 0.5 * len(log)
    replay = SafetyFilter(sc.filter_config)
    axis = np.repeat(np.arange(3), 3)
    for k in range(len(log)):
        res = replay.step(log.state[k], log.u_nom[k], t_s=log.t[k])
        assert np.array_equal(res.command, log.u_safe[k])
        if not ok[k] or k % 7:
            continue
        x, u = log.state[k], log.u_safe[k]
        c, a = model.lifted_rows(x)
        g = c + model.force_gain * res.disturbance_n[axis] + a @ np.array(
            [u[0], u[0] * u[1], u[0] * u[2]])
        tight = np.abs(model.force_gain) * res.disturbance_bound_n[axis]
        assert np.all(g >= model.row_lower + tight - TOL)
        assert np.all(g <= model.row_upper - tight + TOL)
        assert min(rate.conditions(x, u)) >= -TOL * 1e3    # rad^2/s^3
        _, row = filt._gate.rows(x)
        assert row_value(row, u) >= -TOL


def test_paper_settings_are_unchanged_by_the_new_fields():
    paper = load_scenario('barrel_roll_paper').filter_config
    # 'auto' on the paper's input box: no rate barrier
    assert paper.rate_limit() is None and paper.flip_guard_tilt_deg is None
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
# committed, budget to spare; each with one active row along the samples:
# (position, velocity, roll-pitch-yaw, body rates), the row it tests
FLIP_STATES = [
    # spinning up (below 90 deg of tilt), z_min at T
    ((0.96, -1.61, 8.18), (-0.97, 0.63, 2.74), (0.14, 0.66, 0.0),
     (0.09, 11.31, 0.19)),
    # spinning up on the shrinking branch (through upright), x_max at T
    ((0.87, -0.6, 10.76), (0.39, 0.17, 2.2), (-0.02, 0.12, 0.0),
     (-0.43, -7.04, 0.12)),
    # spinning up over the whole room to 90 deg, y_max at T_a
    ((0.32, 2.64, 10.96), (0.21, -0.94, 1.49), (-0.09, -1.05, 0.0),
     (0.92, -8.75, -0.25)),
    # coasting past the bottom, y_max now
    ((-0.76, 2.73, 9.02), (0.25, -0.83, 2.5), (-0.16, 1.78, 0.0),
     (0.75, -11.48, -0.1)),
    # coasting past the bottom, x_min at T
    ((-0.28, 0.05, 11.55), (-0.81, 0.16, 0.59), (-0.01, 1.91, 0.0),
     (0.98, -8.24, 0.28)),
    # coasting, nearly inverted, z_min at T
    ((1.01, 1.58, 8.37), (-0.29, 0.04, 1.28), (-0.18, -2.85, 0.0),
     (0.89, -8.77, 0.21)),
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
    spin = set()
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
            att = gate.attitude(x)
            spin.add(gate._times(att[0], att[7])[4] > 0.0)
        want = rate_of_change(h) + alpha * h[len(h) // 2]
        got = row_value(gate.rows(x, scaled=False)[1], u)
        assert got == pytest.approx(want, rel=1e-5, abs=1e-5)
    assert branch == 'brake' or spin == {True, False}


def test_backup_flip_time_is_consistent():
    """Along the backup the time T and the spin-up's T_a fall at rate 1."""
    gate = gate_of(roll_config())
    dt = 1e-5
    a_c, w_c = gate.a_c, gate.w_c
    # (delta, room, rate): spin up to omega_c; over the whole room; coast
    for delta, room, rate in ((4.2, 1.5, 0.0), (4.0, 1.2, 6.0),
                              (4.0, 0.3, 2.0), (3.0, 0.0, 9.0),
                              (2.0, 1.0, w_c + 0.5), (0.3, 0.3, 2.0)):
        t0 = gate.backup_time(delta, room, rate)
        spin = rate < w_c and room > 0.0
        acc = a_c if spin else 0.0
        step = rate * dt + 0.5 * acc * dt * dt
        t1 = gate.backup_time(delta - step, max(room - step, 0.0) if spin
                              else room, rate + acc * dt)
        assert (t1[0] - t0[0]) / dt == pytest.approx(-1.0, abs=1e-3)
        assert (t1[4] - t0[4]) / dt == pytest.approx(-1.0 if spin else 0.0,
                                                     abs=1e-3)
        # the partial derivatives against finite differences
        for arg, k, kt in ((0, 1, None), (1, 2, 5), (2, 3, 6)):
            args = [delta, room, rate]
            args[arg] += 1e-7
            if arg == 0 or room > 0.0 or arg == 2:
                t2 = gate.backup_time(*args)
                assert (t2[0] - t0[0]) / 1e-7 == pytest.approx(t0[k], abs=1e-4)
                if kt is not None:
                    assert (t2[4] - t0[4]) / 1e-7 == pytest.approx(t0[kt],
                                                                   abs=1e-4)


def test_spin_up_thrust_makes_the_torque_about_every_axis():
    """f_a: with that much thrust the rotors make the spin-up's torque."""
    veh = IF750A
    jx, jy = veh.inertia_kgm2[:2]
    arm = veh.arm_length_m
    for a_c in (30.0, 75.0, 100.0):
        f_a = spin_up_thrust(veh, a_c)
        assert f_a == pytest.approx(a_c * np.hypot(jx, jy) / arm, rel=1e-6)
        for phi in np.linspace(0.0, 2 * np.pi, 73):
            tau = a_c * np.array([jx * np.cos(phi), jy * np.sin(phi)])
            need = (abs(tau[0]) + abs(tau[1])) / arm     # '+' frame diamond
            assert need <= f_a + 1e-9
            # the single rotor pair that makes it: realizable
            tz_lo, tz_hi = RotorInputSet(veh).yaw_interval(need, *tau)
            assert tz_lo <= tz_hi + 1e-12
    with pytest.raises(ValueError, match='flip_commit_accel_rps2'):
        spin_up_thrust(veh, 120.0)          # beyond tau_max / J_y
    with pytest.raises(ValueError, match='flip_commit_accel_rps2'):
        SafetyFilter(roll_config(flip_commit_accel_rps2=150.0))


def test_budget_never_falls_along_the_backup_flip():
    """
    Fly the backup itself and watch h_f: it must not fall until the exit.

    A planar pitch flip, RK4 on the wrench the rotors make: while the tilt
    is below 90 deg and the rate below omega_c, the torque of a_c with the
    least thrust that makes it (one rotor); then every rotor at zero. This
    is the claim the gate's condition rests on (continuous time, planar:
    the one rotor's yaw torque, k_M/k_F f, is left out; with it the roll
    turns slightly out of its plane, and where it passes next to inverted
    psi jumps from theta to -theta, a transition the gate does not cover).
    """
    cfg = roll_config()
    gate = gate_of(cfg)
    veh = cfg.vehicle
    jy, arm = veh.inertia_kgm2[1], veh.arm_length_m
    rotors = RotorInputSet(veh)
    dt = 1e-4
    for pos, vel, pitch, rate in (((0.5, 0.0, 11.0), (0.3, 0.0, 2.0), -0.1,
                                   -1.0),
                                  ((-1.0, 0.5, 10.5), (-0.5, 0.2, 2.5),
                                   -0.4, -6.0),
                                  ((2.0, -1.0, 11.5), (0.4, 0.0, 1.0),
                                   -2.0, -10.0)):
        x = State.from_euler(pos, vel, (0.0, pitch, 0.0),
                             (0.0, rate, 0.0)).to_array()
        values, n = [], 0
        while n < 5000:
            att = gate.attitude(x)
            psi, r = att[0], att[7]
            if gate.exit_angle(psi) <= 0.05:
                break
            values.append(min(gate.budget_values(x)))
            t = gate._times(psi, r)
            if t[4] > 0.0:       # spin-up: tau_y = -J_y a_c, one rotor
                # (the last step lands on omega_c rather than past it)
                acc = min(gate.a_c, (gate.w_c - r) / dt)
                tau = jy * acc
                lo, hi = rotors.yaw_interval(tau / arm, 0.0, -tau)
                u = np.array([tau / arm, 0.0, -tau, 0.5 * (lo + hi)])
                assert veh.rotor_violation(u) <= 1e-9
                assert u[0] <= gate.f_a + 1e-9
                u[3] = 0.0       # planar: the rotor's yaw torque left out
            else:
                u = np.zeros(4)
            x = rk4_step(x, u, dt, veh)
            n += 1
        values = np.array(values)
        assert len(values) > 100 and n < 5000     # it reaches the exit
        assert np.diff(values).min() >= -1e-6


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
    assert sc.filter_config.rate_limit_rps == 13.0
    assert sc.filter_config.flip_guard_tilt_deg == 3.0
    data['scenario']['filter']['flip_guard_tilt_deg'] = 120.0
    with pytest.raises(ValueError, match=r'scenario\.filter\.flip_guard'):
        scenario_from_dict(data)


def test_malformed_flip_gains_are_refused_by_name():
    for bad in ('fast', ['a', 'b'], 3.0, None):
        with pytest.raises(ValueError, match='flip_gains'):
            FilterConfig(box=BOX, gains=BarrierGains(), flip_gains=bad)
