"""
Vehicle parameters of a quadrotor and the rotor mixer of eq. (3).

The defaults are the IF750A of the paper's Table I. The table gives mass,
inertia and the input box; the mixer needs three more numbers, derived here
so that they agree with the table (a "+" configuration, rotors 1..4 on the
-x, +y, +x, -y arms as in eq. (3)):

* per-rotor thrust limit ``f_max / 4 = 9.75 N`` (all four rotors at full
  speed give ``f_T,max = 39 N``);
* arm length ``L = tau_x,max / (f_max / 4) = 5.13 / 9.75 = 0.526 m``: one rotor
  at full thrust and the opposite one off gives exactly ``tau_x,max``;
* ``k_M / k_F = tau_z,max / (2 f_max / 4) = 0.024 / 19.5 = 1.23e-3 m``: two
  co-rotating rotors at full thrust, the others off, give ``tau_z,max``;
* ``k_F`` from an assumed top rotor speed of 1000 rad/s, so
  ``k_F = 9.75 / 1000**2 = 9.75e-6 N s^2``. Only the product
  ``k_F * omega**2`` matters to the filter, so this choice is cosmetic.

The box ``u_min <= u <= u_max`` of Table I is larger than what the four
rotors can produce at once (full thrust and full roll torque together are
not reachable); the filter enforces the box as the paper does, and
:func:`rotor_speeds_squared` reports negative squares for commands outside
the rotor polytope.
"""

from dataclasses import dataclass, field
import math

import numpy as np

GRAVITY_MPS2 = 9.81


def _vec(name, value, length):
    try:
        arr = tuple(float(v) for v in value)
    except TypeError:
        raise ValueError(f'{name}: expected a list of {length} numbers, '
                         f'got {value!r}') from None
    if len(arr) != length:
        raise ValueError(f'{name}: expected a list of {length} numbers, '
                         f'got {len(arr)} values {list(value)!r}')
    if not all(math.isfinite(v) for v in arr):
        raise ValueError(f'{name}: expected finite numbers, got {list(arr)!r}')
    return arr


def _scalar(name, value):
    if isinstance(value, bool):
        raise ValueError(f'{name}: expected a number, got {value!r}')
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f'{name}: expected a number, got {value!r}') from None
    if not math.isfinite(out):
        raise ValueError(f'{name}: expected a finite number, got {value!r}')
    return out


@dataclass(frozen=True)
class VehicleParams:
    """
    Rigid-body and actuator parameters of a quadrotor (SI units).

    Attributes
    ----------
    mass_kg : float
        Total mass m in kg, > 0.
    inertia_kgm2 : tuple of 3 floats
        Diagonal of the body-frame inertia J (Jxx, Jyy, Jzz) in kg m^2, > 0.
    u_min, u_max : tuple of 4 floats
        Input box [f_T (N), tau_x, tau_y, tau_z (N m, body frame)].
    gravity_mps2 : float
        Gravity G in m/s^2, > 0, acting along -z of the world frame.
    arm_length_m : float
        Rotor-to-centre distance L of eq. (3), > 0.
    k_f : float
        Rotor thrust constant k_F in N s^2 (thrust = k_F omega^2), > 0.
    k_m : float
        Rotor drag-torque constant k_M in N m s^2, > 0.

    """

    mass_kg: float = 1.5
    inertia_kgm2: tuple = (0.039, 0.051, 0.102)
    u_min: tuple = (0.0, -5.13, -5.13, -0.024)
    u_max: tuple = (39.0, 5.13, 5.13, 0.024)
    gravity_mps2: float = GRAVITY_MPS2
    arm_length_m: float = 5.13 / 9.75
    k_f: float = 9.75e-6
    k_m: float = 9.75e-6 * 0.024 / 19.5
    _inv_inertia: tuple = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        """Validate and normalise every field; raise ValueError naming it."""
        set_ = object.__setattr__
        set_(self, 'mass_kg', _scalar('mass_kg', self.mass_kg))
        set_(self, 'inertia_kgm2', _vec('inertia_kgm2', self.inertia_kgm2, 3))
        set_(self, 'u_min', _vec('u_min', self.u_min, 4))
        set_(self, 'u_max', _vec('u_max', self.u_max, 4))
        for name in ('gravity_mps2', 'arm_length_m', 'k_f', 'k_m'):
            set_(self, name, _scalar(name, getattr(self, name)))
        for name in ('mass_kg', 'gravity_mps2', 'arm_length_m', 'k_f', 'k_m'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'{name}: expected a value > 0, '
                                 f'got {getattr(self, name)!r}')
        if min(self.inertia_kgm2) <= 0.0:
            raise ValueError('inertia_kgm2: expected three values > 0, got '
                             f'{list(self.inertia_kgm2)!r}')
        for i, (lo, hi) in enumerate(zip(self.u_min, self.u_max)):
            if lo > hi:
                raise ValueError(f'u_min[{i}] > u_max[{i}]: expected '
                                 f'u_min <= u_max, got {lo!r} > {hi!r}')
        if self.u_min[0] < 0.0:
            raise ValueError('u_min[0]: a quadrotor cannot push downwards, '
                             f'expected a thrust >= 0, got {self.u_min[0]!r}')
        set_(self, '_inv_inertia',
             tuple(1.0 / j for j in self.inertia_kgm2))

    @property
    def inertia(self):
        """Inertia matrix J, shape (3, 3), body frame, kg m^2."""
        return np.diag(self.inertia_kgm2)

    @property
    def inv_inertia_diag(self):
        """Diagonal of J^-1, shape (3,), 1/(kg m^2)."""
        return np.array(self._inv_inertia)

    @property
    def hover_thrust_n(self):
        """Return the collective thrust m G that balances gravity, in N."""
        return self.mass_kg * self.gravity_mps2

    def clip(self, u):
        """Return u (4,) clipped into the input box."""
        return np.minimum(np.maximum(np.asarray(u, dtype=float),
                                     self.u_min), self.u_max)

    def mixer_matrix(self):
        """Matrix of eq. (3), shape (4, 4): u = M @ omega_squared."""
        kf, km, arm = self.k_f, self.k_m, self.arm_length_m
        return np.array([
            [kf, kf, kf, kf],
            [0.0, kf * arm, 0.0, -kf * arm],
            [-kf * arm, 0.0, kf * arm, 0.0],
            [km, -km, km, -km],
        ])


IF750A = VehicleParams()


def rotor_speeds_squared(u, vehicle=IF750A):
    """Squared rotor speeds (4,) in (rad/s)^2 that produce u = [f_T, tau]."""
    return np.linalg.solve(vehicle.mixer_matrix(), np.asarray(u, dtype=float))


def wrench_from_rotor_speeds_squared(omega_sq, vehicle=IF750A):
    """Return the thrust and body torques u (4,) of squared rotor speeds."""
    return vehicle.mixer_matrix() @ np.asarray(omega_sq, dtype=float)
