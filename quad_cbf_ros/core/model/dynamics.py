"""
Rigid-body quadrotor dynamics of eq. (1) with an RK4 integrator.

The state is a flat float array of shape (13,)::

    x = [r (3, world, m), v (3, world, m/s), q (4, x y z w, body-to-world),
         omega_B (3, body, rad/s)]

and the input ``u = [f_T (N), tau_x, tau_y, tau_z (N m, body)]`` is held
constant over a step (zero-order hold). The gyroscopic rotor torque tau_g
of eq. (1) is neglected, as in the filter's model.

:func:`derivative` and :func:`rk4_step` (numpy) are the reference;
:func:`rk4_step_fast` and :func:`rk4_hold_fast` compute the same through the
scalar kernels of :mod:`.kernels` (compiled with numba when it is
installed), bit-identical and 30x (one step) to 200x (five steps in a call)
faster. Every floating-point operation of the reference is an element-wise
IEEE operation in a fixed order (the quaternion norm too, instead of
``np.linalg.norm``, whose BLAS dot product rounds differently on different
CPUs), which is what makes the kernels bit-identical to it on any machine.
"""

from dataclasses import dataclass
import math

import numpy as np

from . import kernels
from .rotation import (euler_from_quaternion, normalize_quaternion,
                       quaternion_from_euler, rotation_matrix)

STATE_SIZE = 13
POS = slice(0, 3)
VEL = slice(3, 6)
QUAT = slice(6, 10)
OMEGA = slice(10, 13)


@dataclass(frozen=True)
class State:
    """
    Quadrotor state (SI units, world frame z up, body rates in body frame).

    Attributes
    ----------
    position_m : tuple of 3 floats
        Position r in the world frame.
    velocity_mps : tuple of 3 floats
        Velocity v in the world frame.
    quaternion_xyzw : tuple of 4 floats
        Body-to-world attitude; normalised on construction.
    body_rates_rps : tuple of 3 floats
        Angular velocity omega_B = (p, q, r) in the body frame.

    """

    position_m: tuple = (0.0, 0.0, 0.0)
    velocity_mps: tuple = (0.0, 0.0, 0.0)
    quaternion_xyzw: tuple = (0.0, 0.0, 0.0, 1.0)
    body_rates_rps: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        """Check shapes and finiteness; normalise the quaternion."""
        for name, n in (('position_m', 3), ('velocity_mps', 3),
                        ('quaternion_xyzw', 4), ('body_rates_rps', 3)):
            vals = tuple(float(v) for v in getattr(self, name))
            if len(vals) != n or not all(math.isfinite(v) for v in vals):
                raise ValueError(f'{name}: expected {n} finite numbers, '
                                 f'got {vals!r}')
            object.__setattr__(self, name, vals)
        q = normalize_quaternion(self.quaternion_xyzw)
        object.__setattr__(self, 'quaternion_xyzw', tuple(q.tolist()))

    @classmethod
    def from_euler(cls, position_m=(0.0, 0.0, 0.0),
                   velocity_mps=(0.0, 0.0, 0.0), rpy_rad=(0.0, 0.0, 0.0),
                   body_rates_rps=(0.0, 0.0, 0.0)):
        """Build a state from Z-Y-X Euler angles (roll, pitch, yaw) in rad."""
        return cls(position_m, velocity_mps,
                   tuple(quaternion_from_euler(*rpy_rad)), body_rates_rps)

    @classmethod
    def from_array(cls, x):
        """Build a state from the flat (13,) layout."""
        x = np.asarray(x, dtype=float)
        return cls(tuple(x[POS]), tuple(x[VEL]), tuple(x[QUAT]),
                   tuple(x[OMEGA]))

    def to_array(self):
        """Flat state, shape (13,)."""
        return np.array(self.position_m + self.velocity_mps
                        + self.quaternion_xyzw + self.body_rates_rps)

    @property
    def rotation(self):
        """Body-to-world rotation matrix, shape (3, 3)."""
        return rotation_matrix(self.quaternion_xyzw)

    @property
    def euler_rpy_rad(self):
        """Z-Y-X Euler angles (roll, pitch, yaw) in rad."""
        return euler_from_quaternion(self.quaternion_xyzw)


def derivative(x, u, vehicle, force_world_n=None):
    """
    Time derivative of the flat state x (13,) under input u (4,), eq. (1).

    ``force_world_n`` (3,): an external force on the centre of mass (world
    frame, N), e.g. wind; None for none.
    """
    q = x[QUAT]
    w = x[OMEGA]
    f_t = u[0]
    tau = u[1:4]
    qx, qy, qz, qw = q
    # body z axis in the world: third column of R(q)
    z_b = np.array([2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx),
                    1.0 - 2.0 * (qx * qx + qy * qy)])
    acc = (f_t / vehicle.mass_kg) * z_b
    acc[2] -= vehicle.gravity_mps2
    if force_world_n is not None:
        acc += np.asarray(force_world_n, dtype=float) / vehicle.mass_kg
    # q_dot = 0.5 * q (x) [omega_B, 0]
    wx, wy, wz = w
    q_dot = 0.5 * np.array([
        qw * wx + qy * wz - qz * wy,
        qw * wy + qz * wx - qx * wz,
        qw * wz + qx * wy - qy * wx,
        -qx * wx - qy * wy - qz * wz,
    ])
    j = np.asarray(vehicle.inertia_kgm2)
    w_dot = (tau - np.cross(w, j * w)) / j
    out = np.empty(STATE_SIZE)
    out[POS] = x[VEL]
    out[VEL] = acc
    out[QUAT] = q_dot
    out[OMEGA] = w_dot
    return out


def rk4_step(x, u, dt, vehicle, force_world_n=None):
    """
    One RK4 step of length dt (s) with u held; returns the new (13,) state.

    ``force_world_n`` (3,), held too: an external force (world frame, N).
    The quaternion is renormalised after the step.
    """
    u = np.asarray(u, dtype=float)
    k1 = derivative(x, u, vehicle, force_world_n)
    k2 = derivative(x + 0.5 * dt * k1, u, vehicle, force_world_n)
    k3 = derivative(x + 0.5 * dt * k2, u, vehicle, force_world_n)
    k4 = derivative(x + dt * k3, u, vehicle, force_world_n)
    out = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    qx, qy, qz, qw = out[QUAT].tolist()
    out[QUAT] /= math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    return out


def rk4_hold_fast(x, u, dt, n_steps, vehicle):
    """
    Return the state after ``n_steps`` RK4 steps of dt with u held.

    Bit-identical to calling :func:`rk4_step` ``n_steps`` times, in one
    call of the kernel :func:`.kernels.rk4_hold`.

    Parameters
    ----------
    x : array (13,)
        Start state.
    u : array (4,)
        Wrench [f_T (N), tau (N m, body)], applied as given (not clipped).
    dt : float
        Step, s.
    n_steps : int
        Number of steps.
    vehicle : VehicleParams
        Mass, inertia and gravity.

    Returns
    -------
    ndarray (13,)

    """
    k = kernels.kernels()
    params = tuple(kernels.hold_params(dt, vehicle))
    return np.array(k.rk4_hold(k.arg(x), k.arg(u), int(n_steps), params))


def rk4_step_fast(x, u, dt, vehicle):
    """Return :func:`rk4_step` ``(x, u, dt, vehicle)``, bit-identical, fast."""
    return rk4_hold_fast(x, u, dt, 1, vehicle)


def integrate(x, u, duration_s, dt_s, vehicle):
    """Integrate from x for duration_s with u held, RK4 steps of at most dt_s."""
    n = max(1, int(math.ceil(duration_s / dt_s - 1e-9)))
    h = duration_s / n
    for _ in range(n):
        x = rk4_step(x, u, h, vehicle)
    return x
