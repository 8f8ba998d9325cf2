"""The disturbance observer and the rows that use its estimate."""

from dataclasses import replace
from math import factorial
import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import BarrierGains, BarrierModel, SafeBox
from quad_cbf_ros.core.filter.observer import DisturbanceObserver
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.actuator import RotorActuator
from quad_cbf_ros.core.model.dynamics import rk4_step, State
from quad_cbf_ros.core.model.vehicle import IF750A
from quad_cbf_ros.core.scenarios.controllers import HoverController

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(
    os.path.abspath(__file__))), 'bench'))
from robustness import measure  # noqa: E402, I100

BIG = SafeBox((-5.0, -5.0, 0.0), (5.0, 5.0, 10.0))
DT_C, SUB = 0.005, 5


def hover_loop(true_vehicle, force, seconds, filt=None, noise=False, start_z=5.0,
               box=BIG, seed=0):
    """Fly the hover controller through a filter; return the results per step."""
    rng = np.random.default_rng(seed)
    filt = filt or SafetyFilter(FilterConfig(box=box))
    ctrl = HoverController(IF750A)
    x = State(position_m=(0.0, 0.0, start_z)).to_array()
    act = RotorActuator(true_vehicle, DT_C / SUB)
    out = []
    for k in range(int(round(seconds / DT_C))):
        y = measure(x, rng, noise)
        u0 = ctrl(k * DT_C, y)
        res = filt.step(y, u0, t_s=k * DT_C)
        out.append((res, u0, x.copy()))
        for w in act.wrenches(res.command, SUB):
            x = rk4_step(x, w, DT_C / SUB, true_vehicle, force)
    return out


def test_estimate_converges_to_a_constant_force():
    force = np.array([1.5, -1.0, 0.5])
    out = hover_loop(IF750A, force, 2.5)
    # L = 3 rad/s: within 2 % after 1.3 s (e^-3.9), to rounding after 2.5 s
    res = out[-1][0]
    assert res.disturbance_n == pytest.approx(force, abs=0.02)
    t13 = out[int(1.3 / DT_C)][0]
    assert np.abs(t13.disturbance_n - force).max() < 0.04 * np.abs(force).max() + 0.02
    # the bound started at 2 N per axis and fell with exp(-L t) to the
    # rate bound's share, b_d / L
    cfg = FilterConfig()
    floor = cfg.disturbance_rate_bound_nps / cfg.disturbance_bandwidth_rps
    assert out[0][0].disturbance_bound_n == pytest.approx([2.0] * 3)
    assert np.all(res.disturbance_bound_n >= floor)
    assert np.all(res.disturbance_bound_n < floor + 0.02)
    assert np.all(np.abs(res.disturbance_n - force) <= out[int(0.5 / DT_C)][0]
                  .disturbance_bound_n)


def test_estimate_absorbs_a_mass_error():
    heavy = replace(IF750A, mass_kg=IF750A.mass_kg * 1.15,
                    inertia_kgm2=tuple(1.15 * j for j in IF750A.inertia_kgm2))
    out = hover_loop(heavy, None, 3.0)
    res, u0, x = out[-1]
    # at hover f = m_true G, so d = f z_B (m / m_true - 1) = -(m_true - m) G
    assert res.disturbance_n == pytest.approx(
        [0.0, 0.0, -0.15 * IF750A.mass_kg * IF750A.gravity_mps2], abs=0.03)
    assert not res.disturbance_beyond_authority


def test_the_estimate_keeps_a_disturbed_vehicle_inside():
    """A 3 N push toward the ceiling that the model does not know."""
    box = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
    up = np.array([0.0, 0.0, 3.0])
    with_obs = hover_loop(IF750A, up, 4.0, box=box, start_z=5.6,
                          filt=SafetyFilter(FilterConfig(box=box)))
    z = max(x[2] for _, _, x in with_obs)
    assert z <= 6.0
    no_obs = hover_loop(IF750A, up, 4.0, box=box, start_z=5.6, filt=SafetyFilter(
        FilterConfig(box=box, disturbance_observer=False)))
    assert max(x[2] for _, _, x in no_obs) > 6.05


def test_beyond_the_rotors_is_reported():
    down = np.array([0.0, 0.0, -30.0])       # takes m G + 30 N > 39 N
    out = hover_loop(IF750A, down, 1.5)
    assert out[-1][0].disturbance_beyond_authority
    assert not out[0][0].disturbance_beyond_authority


def test_resets_on_time_jumps_and_gaps():
    obs = DisturbanceObserver(IF750A, 3.0, 0.0, 2.0, 0.1, 3.0)
    x = State(position_m=(0.0, 0.0, 5.0)).to_array()
    u = np.zeros(4)
    assert obs.update(0.0, x, u).reset_reason == 'start'
    for k in range(1, 100):                  # at rest with no thrust: m G up
        est = obs.update(k * DT_C, x, u)
    assert est.updated and est.force_n[2] > 10.0
    back = obs.update(0.2, x, u)
    assert not back.updated and back.reset_reason == 'time went backwards'
    assert np.array_equal(back.force_n, np.zeros(3))
    assert back.bound_n == pytest.approx([2.0] * 3)
    assert obs.update(0.205, x, u).updated
    gap = obs.update(0.5, x, u)
    assert not gap.updated and gap.reset_reason.startswith('gap of 0.295')
    # the filter without a time never updates its observer
    f = SafetyFilter(FilterConfig(box=BIG))
    res = f.step(x, np.array([IF750A.hover_thrust_n, 0, 0, 0]))
    assert np.array_equal(res.disturbance_n, np.zeros(3))
    assert res.tightening_m == 0.0


def test_observer_sees_the_rotor_lag_as_lag_not_as_a_force():
    """With the motor time constant known, a thrust step is no disturbance."""
    lagged = replace(IF750A, motor_time_constant_s=0.03)
    obs = DisturbanceObserver(lagged, 3.0, 0.0, 0.0, 0.1, 3.0)
    act = RotorActuator(lagged, DT_C / SUB)
    x = State(position_m=(0.0, 0.0, 5.0)).to_array()
    worst = 0.0
    for k in range(200):
        u = np.array([20.0 if k >= 20 else lagged.hover_thrust_n, 0.0, 0.0, 0.0])
        est = obs.update(k * DT_C, x, u if k else np.zeros(4))
        worst = max(worst, float(np.abs(est.force_n).max()))
        for w in act.wrenches(u, SUB):
            x = rk4_step(x, w, DT_C / SUB, lagged)
    # the lag is modelled exactly in continuous time; the actuator's
    # per-step discretisation leaves a few centinewtons
    assert worst < 0.1


def _disturbed_trajectory(x, u, force, h=2e-3, dt=1e-4, n_side=4):
    fwd, bwd = [x], [x]
    for _ in range(n_side):
        for seq, sign in ((fwd, 1.0), (bwd, -1.0)):
            s = seq[-1]
            for _ in range(int(round(h / dt))):
                s = rk4_step(s, u, sign * dt, IF750A, force)
            seq.append(s)
    samples = np.array(bwd[::-1] + fwd[1:])
    n = len(samples)
    t = (np.arange(n) - n // 2) * h
    coef = np.polynomial.polynomial.polyfit(t, samples, n - 1)
    return np.array([coef[k] * factorial(k) for k in range(5)])


@pytest.mark.parametrize('seed', range(6))
def test_rows_with_the_estimate_match_a_disturbed_trajectory(seed):
    """
    Check the rows shifted by d_hat = d against a disturbed trajectory.

    Gamma_k X of the shifted rows equals Gamma_k X of the true, disturbed
    motion (finite differences of an RK4 run with the force).
    """
    rng = np.random.default_rng(seed)
    box = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
    model = BarrierModel(box, BarrierGains(), IF750A)
    x = State.from_euler(rng.uniform([-0.8, -0.8, 2.5], [0.8, 0.8, 5.5]),
                         rng.uniform(-1.5, 1.5, 3),
                         rng.uniform([-1.0, -1.0, -3.0], [1.0, 1.0, 3.0]),
                         rng.uniform(-3.0, 3.0, 3)).to_array()
    u = np.array([rng.uniform(5.0, 30.0), *rng.uniform(-3.0, 3.0, 2),
                  rng.uniform(-0.02, 0.02)])
    force = rng.uniform(-3.0, 3.0, 3)
    c, a = model.lifted_rows(x)
    axis = np.repeat(np.arange(3), 3)
    rows = c + model.force_gain * force[axis] + a @ np.array(
        [u[0], u[0] * u[1], u[0] * u[2]])
    d = _disturbed_trajectory(x, u, force)          # (5 derivatives, 13)
    expected = []
    for ax in range(3):
        big_x = d[:, ax]
        for k in (2, 3, 4):
            expected.append(model.gamma[ax, k] @ big_x)
    scale = np.abs(expected) + 1.0
    assert np.all(np.abs(rows - np.array(expected)) / scale < 1e-5)
    # and without the shift the rows miss the force
    plain = c + a @ np.array([u[0], u[0] * u[1], u[0] * u[2]])
    assert np.abs(plain - np.array(expected)).max() > 0.05


def last_tightening(out):
    """Return the tightening in force at the last step of a loop, m."""
    return out[-1][0].tightening_m


def test_noise_does_not_make_the_rows_chatter_on_a_hover():
    """
    Hover noisily near the ceiling: the CBF rows do not chatter.

    A hover 0.6 m below the ceiling of the spiral's box, the state noisy
    (1 cm, 5 cm/s, 0.5 deg, 0.05 rad/s, one sigma, white at 200 Hz): the
    filter never changes the thrust or the roll/pitch torques (it only clips
    the noisy yaw torque of the hover controller to what the rotors leave),
    and the vehicle stays inside. The rows' tightening here is 0.54 m (the
    noise's 3 sigma and the default rate bound's b_d / L, about 1 N of
    bound): a hover 0.5 m below the ceiling is at the edge of the tightened
    set, and there the filter acts on one step in 600.
    """
    box = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
    out = hover_loop(IF750A, None, 5.0, box=box, start_z=5.4, noise=True,
                     filt=SafetyFilter(FilterConfig(box=box)))
    steady = out[int(2.0 / DT_C):]               # after the start-up bound
    changed = [np.abs(r.command[0:3] - u0[0:3]).max() > 1e-9 for r, u0, _ in steady]
    assert sum(changed) == 0
    assert all(r.status is not FilterStatus.RELAXED for r, _, _ in steady)
    assert max(x[2] for _, _, x in out) < 6.0
    assert 0.5 < last_tightening(out) < 0.6
    # the noise shows in the bound (the innovations), not as a force
    last = out[-1][0]
    assert np.abs(last.disturbance_n).max() < 0.5
    assert last.disturbance_bound_n.min() > 0.1
