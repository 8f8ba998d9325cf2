"""Vehicle parameters, rotations and the rigid-body dynamics of eq. (1)."""

import math

import numpy as np
import pytest

from quad_cbf_ros.core.model import rotation as rot
from quad_cbf_ros.core.model.dynamics import derivative, integrate, rk4_step, State
from quad_cbf_ros.core.model.vehicle import (IF750A, rotor_speeds_squared, VehicleParams,
                                             wrench_from_rotor_speeds_squared)


def test_if750a_is_table_one():
    assert IF750A.mass_kg == 1.5
    assert IF750A.inertia_kgm2 == (0.039, 0.051, 0.102)
    assert IF750A.u_min == (0.0, -5.13, -5.13, -0.024)
    assert IF750A.u_max == (39.0, 5.13, 5.13, 0.024)


def test_mixer_is_consistent_with_table_one():
    # all rotors at full speed: f_max; one rotor full, opposite off: tau max
    w_max_sq = IF750A.u_max[0] / (4 * IF750A.k_f)
    full = wrench_from_rotor_speeds_squared([w_max_sq] * 4)
    assert full[0] == pytest.approx(39.0, rel=1e-12)
    assert np.allclose(full[1:], 0.0, atol=1e-12)
    roll = wrench_from_rotor_speeds_squared([0, w_max_sq, 0, 0])
    assert roll[1] == pytest.approx(5.13, rel=1e-12)
    pitch = wrench_from_rotor_speeds_squared([0, 0, w_max_sq, 0])
    assert pitch[2] == pytest.approx(5.13, rel=1e-12)
    yaw = wrench_from_rotor_speeds_squared([w_max_sq, 0, w_max_sq, 0])
    assert yaw[3] == pytest.approx(0.024, rel=1e-12)
    u = np.array([20.0, 0.3, -0.2, 0.01])
    assert np.allclose(wrench_from_rotor_speeds_squared(
        rotor_speeds_squared(u)), u, atol=1e-12)


@pytest.mark.parametrize('kwargs, needle', [
    ({'mass_kg': 0.0}, 'mass_kg'),
    ({'mass_kg': -1.0}, 'mass_kg'),
    ({'mass_kg': float('nan')}, 'mass_kg'),
    ({'inertia_kgm2': (1.0, 1.0)}, 'inertia_kgm2'),
    ({'inertia_kgm2': (1.0, 0.0, 1.0)}, 'inertia_kgm2'),
    ({'u_min': (0.0, 1.0, 0.0, 0.0), 'u_max': (1.0, 0.5, 1.0, 1.0)}, 'u_min[1]'),
    ({'u_min': (-1.0, -1.0, -1.0, -1.0)}, 'u_min[0]'),
    ({'mass_kg': 'heavy'}, 'mass_kg'),
    ({'mass_kg': True}, 'mass_kg'),
])
def test_vehicle_rejects_bad_values_by_name(kwargs, needle):
    with pytest.raises(ValueError, match=needle.replace('[', r'\[')):
        VehicleParams(**kwargs)


def test_euler_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(200):
        rpy = rng.uniform([-3.1, -1.5, -3.1], [3.1, 1.5, 3.1])
        q = rot.quaternion_from_euler(*rpy)
        assert np.allclose(rot.euler_from_quaternion(q), rpy, atol=1e-9)
        R = rot.rotation_matrix(q)
        cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
        cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
        cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        assert np.allclose(R, rz @ ry @ rx, atol=1e-12)


def test_rotvec_round_trip_and_product():
    rng = np.random.default_rng(2)
    for _ in range(100):
        v = rng.normal(size=3)
        v *= rng.uniform(0, 3.1) / np.linalg.norm(v)
        q = rot.quaternion_from_rotvec(v)
        assert np.allclose(rot.rotvec_from_quaternion(q), v, atol=1e-9)
        a = rot.quaternion_from_rotvec(rng.normal(size=3))
        b = rot.quaternion_from_rotvec(rng.normal(size=3))
        assert np.allclose(rot.rotation_matrix(rot.quaternion_multiply(a, b)),
                           rot.rotation_matrix(a) @ rot.rotation_matrix(b),
                           atol=1e-12)


def test_state_rejects_zero_quaternion_and_nan():
    with pytest.raises(ValueError):
        State(quaternion_xyzw=(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match='position_m'):
        State(position_m=(0.0, float('nan'), 0.0))


def test_hover_is_an_equilibrium():
    x = State(position_m=(0.0, 0.0, 5.0)).to_array()
    u = [IF750A.hover_thrust_n, 0.0, 0.0, 0.0]
    x1 = integrate(x, u, 2.0, 1e-3, IF750A)
    assert np.allclose(x1, x, atol=1e-12)


def test_free_fall_and_tilted_thrust_match_closed_form():
    x = State.from_euler((0.0, 0.0, 0.0), (1.0, -2.0, 0.5),
                         (0.3, -0.2, 0.7)).to_array()
    t = 1.3
    x1 = integrate(x, [0.0, 0.0, 0.0, 0.0], t, 1e-3, IF750A)
    g = IF750A.gravity_mps2
    assert np.allclose(x1[0:3], [1.0 * t, -2.0 * t, 0.5 * t - 0.5 * g * t * t],
                       atol=1e-10)
    # constant thrust along a fixed tilted z_B (no rotation)
    f = 20.0
    x2 = integrate(x, [f, 0.0, 0.0, 0.0], t, 1e-3, IF750A)
    acc = f / IF750A.mass_kg * rot.rotation_matrix(x[6:10])[:, 2]
    acc[2] -= g
    assert np.allclose(x2[0:3], x[0:3] + x[3:6] * t + 0.5 * acc * t * t,
                       atol=1e-9)
    assert np.allclose(x2[6:10], x[6:10], atol=1e-12)


def test_torque_free_rotation_conserves_world_angular_momentum():
    x = State.from_euler((0, 0, 0), (0, 0, 0), (0.2, 0.4, -0.3),
                         (3.0, -2.0, 5.0)).to_array()
    j = np.diag(IF750A.inertia_kgm2)

    def momentum(s):
        return rot.rotation_matrix(s[6:10]) @ (j @ s[10:13])

    def energy(s):
        return 0.5 * s[10:13] @ j @ s[10:13]

    h0, e0 = momentum(x), energy(x)
    x1 = integrate(x, [0.0, 0.0, 0.0, 0.0], 2.0, 1e-3, IF750A)
    assert np.allclose(momentum(x1), h0, rtol=1e-7, atol=1e-9)
    assert energy(x1) == pytest.approx(e0, rel=1e-7)


def test_rk4_is_fourth_order():
    x = State.from_euler((0, 0, 5), (0.5, 0, 0), (0.1, 0.2, 0.3),
                         (1.0, -1.5, 0.5)).to_array()
    u = [18.0, 0.4, -0.3, 0.01]
    ref = integrate(x, u, 0.5, 1e-4, IF750A)
    e1 = np.abs(integrate(x, u, 0.5, 0.02, IF750A) - ref).max()
    e2 = np.abs(integrate(x, u, 0.5, 0.01, IF750A) - ref).max()
    assert 10.0 < e1 / e2 < 24.0          # 2^4 = 16 for a 4th-order method


def test_derivative_quaternion_stays_tangent():
    x = State.from_euler(rpy_rad=(0.5, -0.2, 1.0),
                         body_rates_rps=(2.0, 1.0, -3.0)).to_array()
    d = derivative(x, np.array([10.0, 0.1, 0.2, 0.0]), IF750A)
    assert abs(float(np.dot(d[6:10], x[6:10]))) < 1e-12
    x1 = rk4_step(x, [10.0, 0.1, 0.2, 0.0], 0.01, IF750A)
    assert np.linalg.norm(x1[6:10]) == pytest.approx(1.0, abs=1e-15)
