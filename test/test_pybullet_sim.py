"""Tests of the PyBullet simulator against the vehicle and the RK4 model."""

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from quad_cbf_ros.core.model.dynamics import OMEGA, POS, QUAT, rk4_step, State, VEL
from quad_cbf_ros.core.model.rotation import (quaternion_conjugate, quaternion_multiply,
                                              rotation_matrix, rotvec_from_quaternion)
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout, VehicleParams

pytest.importorskip('pybullet')

from quad_cbf_ros.sim.pybullet_sim import PyBulletQuadSim as _Sim  # noqa: E402, I100
from quad_cbf_ros.sim.urdf import is_physical_inertia, quadrotor_urdf  # noqa: E402, I100


def PyBulletQuadSim(*args, **kw):  # noqa: N802 - stands in for the class
    """Return the simulator with the ideal wrench actuator (this file's subject)."""
    kw.setdefault('actuator', 'wrench')
    return _Sim(*args, **kw)


RATE_HZ = 1000.0
DT_S = 1.0 / RATE_HZ

# A second vehicle with a physical inertia (triangle inequality holds), so
# PyBullet's URDF importer accepts it as is; the IF750A of Table I does not.
OTHER = VehicleParams(mass_kg=2.345678901234567,
                      inertia_kgm2=(0.0123456789012345, 0.0234567890123456,
                                    0.0301234567890123),
                      u_min=(0.0, -3.0, -3.0, -0.05), u_max=(50.0, 3.0, 3.0, 0.05),
                      gravity_mps2=9.80665,
                      rotor_positions_m=quad_layout('x', 0.3)[0])


def _attitude_error_rad(q_a, q_b):
    """Return the angle of the rotation between two attitudes."""
    dq = quaternion_multiply(quaternion_conjugate(q_a), q_b)
    return float(np.linalg.norm(rotvec_from_quaternion(dq)))


def _errors(x_ref, x):
    """Return (position m, velocity m/s, attitude rad, body rate rad/s) errors."""
    return (float(np.linalg.norm(x_ref[POS] - x[POS])),
            float(np.linalg.norm(x_ref[VEL] - x[VEL])),
            _attitude_error_rad(x_ref[QUAT], x[QUAT]),
            float(np.linalg.norm(x_ref[OMEGA] - x[OMEGA])))


def _rk4_and_sim(u, state, duration_s=1.0, rate_hz=RATE_HZ, vehicle=IF750A):
    """Return the RK4 and the PyBullet state after duration_s with u held."""
    n = int(round(duration_s * rate_hz))
    x = state.to_array()
    for _ in range(n):
        x = rk4_step(x, u, 1.0 / rate_hz, vehicle)
    with PyBulletQuadSim(vehicle, state, physics_rate_hz=rate_hz) as sim:
        x_sim = sim.step(u, n)
        assert sim.time_s == pytest.approx(duration_s, abs=1e-12)
    return x, x_sim


# ---------------------------------------------------------------------------
# URDF and mass properties
# ---------------------------------------------------------------------------

@pytest.mark.parametrize('vehicle', [IF750A, OTHER])
def test_urdf_inertial_is_exactly_the_vehicles(vehicle):
    root = ET.fromstring(quadrotor_urdf(vehicle))
    links = root.findall('link')
    assert len(links) == 1 and not root.findall('joint')
    inertial = links[0].find('inertial')
    assert inertial.find('origin').get('xyz').split() == ['0', '0', '0']
    assert float(inertial.find('mass').get('value')) == vehicle.mass_kg
    ine = inertial.find('inertia')
    assert tuple(float(ine.get(k)) for k in ('ixx', 'iyy', 'izz')) == vehicle.inertia_kgm2
    assert all(float(ine.get(k)) == 0.0 for k in ('ixy', 'ixz', 'iyz'))
    assert len(links[0].findall('visual')) == 9  # body, 4 arms, 4 rotors
    assert len(links[0].findall('collision')) == 1


def test_table_one_inertia_is_not_physical():
    # 0.102 > 0.039 + 0.051: PyBullet's URDF importer would zero it.
    assert not is_physical_inertia(IF750A.inertia_kgm2)
    assert is_physical_inertia(OTHER.inertia_kgm2)
    assert is_physical_inertia((1.0, 1.0, 1.0))


@pytest.mark.parametrize('vehicle', [IF750A, OTHER])
def test_mass_and_inertia_read_back_exactly(vehicle):
    with PyBulletQuadSim(vehicle, State()) as sim:
        mass_kg, inertia = sim.mass_and_inertia()
    assert mass_kg == pytest.approx(vehicle.mass_kg, rel=1e-12)
    assert inertia == pytest.approx(vehicle.inertia_kgm2, rel=1e-12)


# ---------------------------------------------------------------------------
# Simple motions with exact answers
# ---------------------------------------------------------------------------

@pytest.mark.parametrize('vehicle', [IF750A, OTHER])
def test_hover_from_rest_stays_put(vehicle):
    start = State(position_m=(1.0, -2.0, 3.0))
    with PyBulletQuadSim(vehicle, start) as sim:
        x = sim.step([vehicle.hover_thrust_n, 0.0, 0.0, 0.0], 2000)
        assert sim.time_s == pytest.approx(2.0, abs=1e-12)
    assert np.linalg.norm(x[POS] - start.position_m) < 1e-6
    assert np.linalg.norm(x[VEL]) < 1e-6
    assert _attitude_error_rad(x[QUAT], start.quaternion_xyzw) < 1e-9
    assert np.linalg.norm(x[OMEGA]) < 1e-9


def test_free_fall_is_one_step_of_dt_per_step():
    # Semi-implicit Euler: v_n = -g n dt, z_n = -g dt^2 n (n + 1) / 2.
    n = 500
    with PyBulletQuadSim(OTHER, State(), physics_rate_hz=RATE_HZ) as sim:
        x = sim.step([0.0, 0.0, 0.0, 0.0], n)
    g = OTHER.gravity_mps2
    assert x[5] == pytest.approx(-g * n * DT_S, rel=1e-9)
    assert x[2] == pytest.approx(-g * DT_S ** 2 * n * (n + 1) / 2.0, rel=1e-9)
    assert np.allclose(x[[0, 1, 3, 4]], 0.0, atol=1e-12)


def test_body_thrust_on_tilted_vehicle_accelerates_along_body_z():
    start = State.from_euler(rpy_rad=(0.5, -0.3, 1.0))
    thrust_n = 2.0 * IF750A.hover_thrust_n
    n = 100
    with PyBulletQuadSim(IF750A, start) as sim:
        x = sim.step([thrust_n, 0.0, 0.0, 0.0], n)
    acc = x[VEL] / (n * DT_S)
    expected = thrust_n / IF750A.mass_kg * start.rotation[:, 2]
    expected[2] -= IF750A.gravity_mps2
    assert np.allclose(acc, expected, rtol=0.0, atol=1e-9)
    # No torque: the attitude does not change.
    assert _attitude_error_rad(x[QUAT], start.quaternion_xyzw) < 1e-9
    # Sanity of the frame check: the tilted body z is far from world z.
    assert np.linalg.norm(expected - [0.0, 0.0, IF750A.gravity_mps2]) > 5.0


@pytest.mark.parametrize('axis', [0, 1, 2])
def test_body_torque_on_tilted_vehicle_spins_about_body_axis(axis):
    # A torque about a principal axis from rest: no gyroscopic coupling,
    # semi-implicit Euler gives omega_B = tau / J t exactly.
    start = State.from_euler(rpy_rad=(0.5, -0.3, 1.0))
    torque = np.zeros(3)
    torque[axis] = 0.01
    n = 50
    with PyBulletQuadSim(IF750A, start) as sim:
        x = sim.step([IF750A.hover_thrust_n, *torque], n)
    expected = torque / np.asarray(IF750A.inertia_kgm2) * n * DT_S
    assert np.allclose(x[OMEGA], expected, rtol=1e-9, atol=1e-12)


def test_reset_round_trips_the_state():
    start = State.from_euler(position_m=(0.1, 0.2, 0.3), velocity_mps=(1.0, -2.0, 0.5),
                             rpy_rad=(0.4, -0.3, 1.2), body_rates_rps=(0.5, -0.7, 0.3))
    with PyBulletQuadSim(IF750A, State()) as sim:
        sim.step([10.0, 0.1, 0.0, 0.0], 3)
        sim.reset(start)
        assert sim.time_s == 0.0
        x = sim.state()
        x_from_array = PyBulletQuadSim(IF750A, start.to_array())
        try:
            assert np.allclose(x_from_array.state(), x, rtol=0.0, atol=1e-15)
        finally:
            x_from_array.close()
    ref = start.to_array()
    assert np.allclose(x[POS], ref[POS], atol=1e-12)
    assert np.allclose(x[VEL], ref[VEL], atol=1e-12)
    assert _attitude_error_rad(x[QUAT], ref[QUAT]) < 1e-12
    assert np.linalg.norm(x[QUAT]) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(x[OMEGA], ref[OMEGA], atol=1e-12)


# ---------------------------------------------------------------------------
# Agreement with the RK4 model of the core
# ---------------------------------------------------------------------------

# Each case: input u, initial state, and the tolerances after 1 s at 1 kHz on
# the position error (m), the attitude error (rad) and the body-rate error
# (rad/s). PyBullet integrates semi-implicit Euler, so the differences are
# O(dt) (test_difference_is_first_order below halves dt and sees them halve);
# the tolerances are about 2x what was measured (in brackets) and far below
# what a torque sign error, a swapped axis, a body/world mix-up or a missing
# gyroscopic term give (0.1 m to metres, radians).
AGREEMENT_CASES = {
    # the paper's barrel-roll command: 100 rad/s about y after 1 s
    # [4.3e-3 m, 5.0e-2 rad, 0 rad/s]
    'barrel_roll_y': ([19.67, 0.0, -5.13, 0.0], State(), 1e-2, 0.1, 1e-6),
    # full roll torque about x  [4.4e-3 m, 6.6e-2 rad, 0 rad/s]
    'roll_x': ([19.67, 5.13, 0.0, 0.0], State(), 1e-2, 0.13, 1e-6),
    # small torques on all axes  [3.3e-3 m, 2.4e-3 rad, 2.9e-3 rad/s]
    'mixed': ([15.0, 0.1, -0.2, 0.02], State(), 7e-3, 5e-3, 6e-3),
    # gyroscopic coupling: spinning on all three axes
    # [7.4e-3 m, 1.3e-2 rad, 7.5e-2 rad/s]
    'gyroscopic': ([IF750A.hover_thrust_n, 0.0, 0.0, 0.01],
                   State(body_rates_rps=(3.0, -2.0, 5.0)), 1.5e-2, 3e-2, 0.15),
    # tilted, moving and rotating start  [1.5e-3 m, 1.0e-3 rad, 3.3e-4 rad/s]
    'tilted_moving': ([16.0, -0.05, 0.08, -0.01],
                      State.from_euler(velocity_mps=(1.0, -2.0, 0.5),
                                       rpy_rad=(0.4, -0.3, 1.2),
                                       body_rates_rps=(0.5, -0.7, 0.3)),
                      3e-3, 2e-3, 1e-3),
}


@pytest.mark.parametrize('name', sorted(AGREEMENT_CASES))
def test_agrees_with_rk4_over_one_second(name):
    u, start, tol_pos_m, tol_att_rad, tol_rate_rps = AGREEMENT_CASES[name]
    x_ref, x_sim = _rk4_and_sim(u, start)
    err_pos_m, _, err_att_rad, err_rate_rps = _errors(x_ref, x_sim)
    assert err_pos_m < tol_pos_m
    assert err_att_rad < tol_att_rad
    assert err_rate_rps < tol_rate_rps


def test_hover_agrees_with_rk4_exactly():
    x_ref, x_sim = _rk4_and_sim([IF750A.hover_thrust_n, 0.0, 0.0, 0.0], State())
    assert max(_errors(x_ref, x_sim)) < 1e-12


@pytest.mark.parametrize('name', ['gyroscopic', 'mixed', 'tilted_moving'])
def test_difference_is_first_order(name):
    # Same model, different integrator: the difference halves with dt. A
    # modelling difference (missing term, wrong frame) would not shrink.
    u, start = AGREEMENT_CASES[name][:2]
    err_1k = np.array(_errors(*_rk4_and_sim(u, start, rate_hz=1000.0)))
    err_2k = np.array(_errors(*_rk4_and_sim(u, start, rate_hz=2000.0)))
    assert np.all(err_2k / err_1k > 0.4)
    assert np.all(err_2k / err_1k < 0.6)


def test_high_rates_are_not_clamped():
    # Bullet clamps multibody velocities to 100 by default; the barrel roll
    # exceeds 100 rad/s (and a long fall 100 m/s).
    u = [19.67, 5.13, 0.0, 0.0]
    with PyBulletQuadSim(IF750A, State()) as sim:
        x = sim.step(u, 2000)
    assert x[10] == pytest.approx(5.13 / IF750A.inertia_kgm2[0] * 2.0, rel=1e-9)
    with PyBulletQuadSim(IF750A, State(velocity_mps=(0.0, 0.0, -99.0))) as sim:
        x = sim.step([0.0, 0.0, 0.0, 0.0], 1000)
    assert x[5] == pytest.approx(-99.0 - IF750A.gravity_mps2, rel=1e-9)


# ---------------------------------------------------------------------------
# Instances, inputs and life cycle
# ---------------------------------------------------------------------------

def test_two_instances_do_not_interfere():
    u_a = [19.67, 0.0, -5.13, 0.0]
    u_b = [OTHER.hover_thrust_n + 1.0, 0.2, 0.1, -0.03]
    start_b = State.from_euler(position_m=(5.0, 0.0, 1.0), rpy_rad=(0.2, 0.1, -0.5))
    with PyBulletQuadSim(IF750A, State()) as alone:
        ref_a = alone.step(u_a, 300)
    with PyBulletQuadSim(OTHER, start_b, physics_rate_hz=500.0) as alone:
        ref_b = alone.step(u_b, 150)
    sim_a = PyBulletQuadSim(IF750A, State())
    sim_b = PyBulletQuadSim(OTHER, start_b, physics_rate_hz=500.0)
    try:
        assert sim_a.client_id != sim_b.client_id
        for _ in range(150):
            sim_a.step(u_a, 2)
            sim_b.step(u_b)
        assert np.array_equal(sim_a.state(), ref_a)
        assert np.array_equal(sim_b.state(), ref_b)
        assert sim_a.time_s == pytest.approx(0.3)
        assert sim_b.time_s == pytest.approx(0.3)
        assert sim_a.mass_and_inertia() == (IF750A.mass_kg, IF750A.inertia_kgm2)
        assert sim_b.mass_and_inertia() == (OTHER.mass_kg, OTHER.inertia_kgm2)
        sim_a.close()
        x_b = sim_b.step(u_b)
        assert np.all(np.isfinite(x_b))
    finally:
        sim_a.close()
        sim_b.close()


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize('index', [0, 1, 2, 3])
def test_non_finite_input_raises(bad, index):
    u = [IF750A.hover_thrust_n, 0.0, 0.0, 0.0]
    u[index] = bad
    with PyBulletQuadSim(IF750A, State()) as sim:
        before = sim.state()
        with pytest.raises(ValueError):
            sim.step(u)
        assert sim.time_s == 0.0
        assert np.array_equal(sim.state(), before)


@pytest.mark.parametrize('u', [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0, 0.0], 'abcd'])
def test_badly_shaped_input_raises(u):
    with PyBulletQuadSim(IF750A, State()) as sim:
        with pytest.raises(ValueError):
            sim.step(u)


@pytest.mark.parametrize('n_steps', [-1, 1.5, True])
def test_bad_step_count_raises(n_steps):
    with PyBulletQuadSim(IF750A, State()) as sim:
        with pytest.raises(ValueError):
            sim.step([0.0, 0.0, 0.0, 0.0], n_steps)


def test_bad_state_and_rate_raise():
    with pytest.raises(ValueError):
        PyBulletQuadSim(IF750A, np.zeros(12))
    bad = State().to_array()
    bad[0] = math.nan
    with pytest.raises(ValueError):
        PyBulletQuadSim(IF750A, bad)
    for rate in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError):
            PyBulletQuadSim(IF750A, State(), physics_rate_hz=rate)


def test_quaternion_is_normalised_and_unnormalised_input_accepted():
    x0 = State().to_array()
    x0[QUAT] = [0.0, 0.0, 0.0, 2.0]
    with PyBulletQuadSim(IF750A, x0) as sim:
        x = sim.step([IF750A.hover_thrust_n, 0.01, 0.02, 0.003], 100)
    assert np.linalg.norm(x[QUAT]) == pytest.approx(1.0, abs=1e-15)
    assert np.allclose(rotation_matrix(x[QUAT]).T @ rotation_matrix(x[QUAT]), np.eye(3))


def test_close_is_idempotent_and_final():
    sim = PyBulletQuadSim(IF750A, State())
    sim.close()
    sim.close()
    assert sim.client_id is None
    with pytest.raises(RuntimeError):
        sim.step([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(RuntimeError):
        sim.state()
    with PyBulletQuadSim(IF750A, State()) as sim2:
        assert sim2.client_id is not None
    assert sim2.client_id is None


# ---------------------------------------------------------------------------
# Ground (the offline simulation's contact)
# ---------------------------------------------------------------------------

def test_a_vehicle_standing_on_the_ground_stays_there_without_thrust():
    from quad_cbf_ros.core.scenarios.simulation import on_ground
    start = State(position_m=(0.5, -0.5, 0.2))
    with PyBulletQuadSim(IF750A, start, ground_z_m=0.2) as sim:
        assert sim.ground_z_m == 0.2
        for _ in range(20):                       # 20 control steps of 5 ms
            x = sim.step([0.0, 0.0, 0.0, 0.0], 5)
            assert x == pytest.approx(on_ground(start.to_array(), 0.2), abs=1e-12)
        # thrust above the weight lifts it off again
        x = sim.step([IF750A.hover_thrust_n * 1.5, 0.0, 0.0, 0.0], 100)
        assert x[2] == pytest.approx(0.2 + 0.5 * 0.5 * 9.81 * 0.1 ** 2, abs=1e-3) and x[5] > 0.4


def test_a_falling_vehicle_stops_on_the_ground_as_offline():
    """Dropped from 1 m above the ground: PyBullet and RK4 with on_ground agree."""
    from quad_cbf_ros.core.scenarios.simulation import on_ground
    ground, sub = 0.3, 5
    start = State.from_euler((0.0, 0.0, 1.3), velocity_mps=(0.4, 0.0, -1.0),
                             rpy_rad=(0.1, 0.0, 0.3))
    u = np.zeros(4)
    x = start.to_array()
    with PyBulletQuadSim(IF750A, start, ground_z_m=ground) as sim:
        landed = None
        for k in range(160):                      # 0.8 s: it lands at about 0.34 s
            for _ in range(sub):
                x = rk4_step(x, u, DT_S, IF750A)
            if x[2] < ground:
                x = on_ground(x, ground)
            x_sim = sim.step(u, sub)
            assert x_sim[2] >= ground
            if landed is None and x_sim[2] == ground:
                landed = k
            e_pos, e_vel, e_att, _ = _errors(x, x_sim)
            assert e_pos < 2e-3 and e_vel < 2e-2 and e_att < 1e-9
        assert 60 <= landed <= 75
        assert x_sim[2] == ground and np.all(x_sim[3:6] == 0.0)
        assert x_sim[QUAT] == pytest.approx(x[QUAT], abs=1e-12)   # the attitude kept
        assert x_sim[0] == pytest.approx(x[0], abs=2e-3)


def test_a_start_below_the_ground_is_refused():
    with pytest.raises(ValueError, match='below the ground'):
        PyBulletQuadSim(IF750A, State(position_m=(0.0, 0.0, 0.1)), ground_z_m=0.2)
    with pytest.raises(ValueError, match='ground_z_m'):
        PyBulletQuadSim(IF750A, State(position_m=(0.0, 0.0, 0.1)), ground_z_m=math.nan)
