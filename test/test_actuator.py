"""The simulators' rotors: saturation, lag, and PyBullet against RK4."""

from dataclasses import replace
import math

import numpy as np
import pytest
from quad_cbf_ros.core.model.actuator import make_actuator, RotorActuator, WrenchActuator
from quad_cbf_ros.core.model.dynamics import rk4_step, State
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout

LAGGED = replace(IF750A, motor_time_constant_s=0.03)
DT_S = 1e-3


def test_rotors_start_at_hover_and_saturate():
    act = RotorActuator(IF750A, DT_S)
    assert np.allclose(act.thrusts_n, IF750A.hover_thrust_n / 4.0)
    # Table I's box corner: full thrust and full roll torque
    u = np.array([39.0, 5.13, 0.0, 0.0])
    f = act.thrusts(u, 1)[0]
    assert np.all(f >= 0.0) and np.all(f <= 9.75)
    expected = np.clip(IF750A.rotor_thrusts(u), 0.0, 9.75)
    assert np.array_equal(f, expected)
    w = act.wrenches(u, 1)[0]
    assert np.allclose(w, IF750A.allocation_matrix() @ expected)
    assert w[1] < 5.13 - 1.0            # the rotors cannot make the torque


def test_realizable_command_without_lag_is_exact():
    act = RotorActuator(IF750A, DT_S)
    u = np.array([16.0, 0.4, -0.3, 0.005])
    assert IF750A.is_realizable(u)
    assert np.allclose(act.wrenches(u, 3), u, rtol=0.0, atol=1e-12)


def test_lag_step_response_is_first_order():
    act = RotorActuator(LAGGED, DT_S)
    f0 = act.thrusts_n.copy()
    u = np.array([30.0, 0.0, 0.0, 0.0])
    f_cmd = LAGGED.rotor_thrusts(u)
    f = act.thrusts(u, 90)
    t = DT_S * np.arange(1, 91)
    expected = f_cmd + (f0 - f_cmd) * np.exp(-t / 0.03)[:, None]
    assert np.allclose(f, expected, rtol=0.0, atol=1e-12)
    # 63 % of the step after one time constant
    k = int(round(0.03 / DT_S)) - 1
    frac = (f[k, 0] - f0[0]) / (f_cmd[0] - f0[0])
    assert frac == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)
    # the lag state carries over between calls
    more = act.thrusts(u, 10)
    assert np.allclose(more[0], f_cmd + (f[-1] - f_cmd) * math.exp(-DT_S / 0.03))


def test_lag_never_leaves_the_range():
    act = RotorActuator(LAGGED, DT_S)
    for u in ([80.0, 0.0, 0.0, 0.0], [0.0, 5.0, -5.0, 0.02], [10.0, -3.0, 2.0, -0.02]):
        f = act.thrusts(np.array(u), 50)
        assert f.min() >= 0.0 and f.max() <= 9.75


def test_wrench_actuator_is_the_box():
    act = make_actuator('wrench', IF750A, DT_S)
    assert isinstance(act, WrenchActuator)
    w = act.wrenches(np.array([45.0, 6.0, -6.0, 0.1]), 2)
    assert np.array_equal(w[0], [39.0, 5.13, -5.13, 0.024])
    with pytest.raises(ValueError, match='actuator'):
        make_actuator('propellers', IF750A, DT_S)


def _rk4_through(vehicle, u, start, n, actuator='rotors'):
    act = make_actuator(actuator, vehicle, DT_S)
    x = start.to_array()
    for w in act.wrenches(u, n):
        x = rk4_step(x, w, DT_S, vehicle)
    return x


pybullet = pytest.importorskip('pybullet')


def _pybullet(vehicle, u, start, n, actuator='rotors'):
    from quad_cbf_ros.sim.pybullet_sim import PyBulletQuadSim
    with PyBulletQuadSim(vehicle, start, physics_rate_hz=1.0 / DT_S,
                         actuator=actuator) as sim:
        return sim.step(u, n)


START = State.from_euler(position_m=(0.0, 0.0, 5.0), velocity_mps=(0.5, -0.2, 0.1),
                         rpy_rad=(0.2, -0.1, 0.3), body_rates_rps=(0.5, -1.0, 0.2))


@pytest.mark.parametrize('vehicle', [LAGGED, replace(
    LAGGED, rotor_positions_m=quad_layout('x', 0.4)[0])], ids=['plus', 'x'])
@pytest.mark.parametrize('u', [[16.0, 0.4, -0.3, 0.01], [30.0, 3.0, -2.0, 0.02],
                               [5.0, -1.0, 1.5, -0.02]])
def test_pybullet_rotors_agree_with_rk4(vehicle, u):
    """Per-rotor forces at the arms (PyBullet) vs the rebuilt wrench (RK4)."""
    u = np.array(u)
    x_rk4 = _rk4_through(vehicle, u, START, 500)
    x_pb = _pybullet(vehicle, u, START, 500)
    # PyBullet's semi-implicit Euler against RK4: O(dt), as for the wrench
    # (test_pybullet_sim.py); a rotor at the wrong arm or a wrong drag sign
    # is off by metres / radians
    assert np.linalg.norm(x_pb[0:3] - x_rk4[0:3]) < 1e-2
    assert np.linalg.norm(x_pb[10:13] - x_rk4[10:13]) < 5e-2


def test_pybullet_rotor_forces_equal_their_wrench():
    """Forces at the arms plus drag are the wrench A f, to rounding."""
    u = np.array([16.0, 0.4, -0.3, 0.01])
    act = RotorActuator(IF750A, DT_S)
    wrench = act.wrenches(u, 1)[0]
    x_rot = _pybullet(IF750A, u, START, 200)
    x_wr = _pybullet(IF750A, wrench, START, 200, actuator='wrench')
    assert np.allclose(x_rot, x_wr, rtol=0.0, atol=1e-9)
