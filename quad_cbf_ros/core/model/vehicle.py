"""
Vehicle parameters of a quadrotor: rigid body, input box and rotors.

The defaults are the IF750A of the paper's Table I. The table gives mass,
inertia and the input box ``u_min <= u <= u_max`` of
``u = [f_T, tau_x, tau_y, tau_z]``; a real vehicle makes u with four rotors,
eq. (3). The rotor geometry is not in the table; the defaults are derived so
that they agree with it, in the '+' layout of eq. (3):

* rotor thrust range ``0 <= f_i <= f_max / 4 = 9.75 N`` (all four at full
  thrust give ``f_T,max = 39 N``);
* arm ``L = tau_x,max / (f_max / 4) = 5.13 / 9.75 = 0.526 m``: one rotor at
  full thrust and the opposite one off give exactly ``tau_x,max``;
* ``k_M / k_F = tau_z,max / (2 f_max / 4) = 0.024 / 19.5 = 1.23e-3 m``: two
  co-rotating rotors at full thrust, the others off, give ``tau_z,max``;
* rotor order and signs as eq. (3): ``tau_x = L (f2 - f4)``,
  ``tau_y = L (f3 - f1)``, ``tau_z = (k_M/k_F) (f1 - f2 + f3 - f4)``. A rotor
  at body position (x, y) pushing f along z_B makes the torque
  ``(y f, -x f, 0)``, so rotor 1 sits on +x, 2 on +y, 3 on -x, 4 on -y; the
  drag torque of rotor i is ``d_i (k_M / k_F) f_i`` with spin directions
  ``d = (+1, -1, +1, -1)``;
* ``k_F`` from an assumed top rotor speed of 1000 rad/s,
  ``k_F = 9.75 / 1000**2 = 9.75e-6 N s^2``: only ``f_i = k_F omega_i^2``
  matters to the filter and the simulators, so this choice is cosmetic.

The allocation ``u = A f`` (:meth:`VehicleParams.allocation_matrix`) is
computed from the geometry, as PX4's control allocation does from its
``CA_ROTOR*`` parameters: column i is ``(1, y_i, -x_i, d_i k_M / k_F)``. Any
four-rotor geometry with an invertible A is accepted; :func:`quad_layout`
gives the '+' and 'x' frames.

Most of Table I's box is not flyable by the rotors: at full thrust no torque
is possible, at zero thrust no torque either, and the box's yaw torque alone
takes 19.5 N of differential thrust. :meth:`VehicleParams.is_realizable`
tells, and :meth:`VehicleParams.saturate` does what a mixer with per-rotor
clipping does.
"""

from dataclasses import dataclass, field
import math

import numpy as np

GRAVITY_MPS2 = 9.81
#: default arm length of the IF750A (m), see the module docstring
IF750A_ARM_M = 5.13 / 9.75
#: default k_M / k_F of the IF750A (m)
IF750A_KM_OVER_KF_M = 0.024 / 19.5
#: a command is realizable when every rotor thrust is in range to this (N)
REALIZABLE_TOLERANCE_N = 1e-6


def quad_layout(kind='+', arm_length_m=IF750A_ARM_M):
    """
    Rotor positions and spin directions of a symmetric quadrotor.

    Parameters
    ----------
    kind : str
        '+' (rotors on the body axes, the order of eq. (3): +x, +y, -x, -y)
        or 'x' (rotors on the diagonals, in the same angular order starting
        at front-left: (+x, +y), (-x, +y), (-x, -y), (+x, -y)).
    arm_length_m : float
        Distance from the centre to each rotor, m (> 0).

    Returns
    -------
    positions : tuple of 4 (x, y) tuples
        Rotor positions in the body x-y plane, m.
    directions : tuple of 4 ints
        Sign of each rotor's drag torque about z_B, (+1, -1, +1, -1).

    """
    arm = _scalar('arm_length_m', arm_length_m)
    if arm <= 0.0:
        raise ValueError(f'arm_length_m: expected a value > 0, got {arm!r}')
    if kind == '+':
        angles = (0.0, 90.0, 180.0, 270.0)
    elif kind == 'x':
        angles = (45.0, 135.0, 225.0, 315.0)
    else:
        raise ValueError(f"kind: expected '+' or 'x', got {kind!r}")
    pos = []
    for a in angles:
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        # exact zeros on the axes (cos 90 deg is 6e-17 in floats)
        pos.append((0.0 if abs(c) < 1e-12 else arm * c,
                    0.0 if abs(s) < 1e-12 else arm * s))
    return tuple(pos), (1, -1, 1, -1)


def _vec(name, value, length):
    try:
        arr = tuple(float(v) for v in value)
    except (TypeError, ValueError):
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


def _set_scalar(obj, name, least=None, strict=True):
    """
    Validate field ``name`` of a frozen dataclass as a finite number; store it.

    With ``least`` the value must be above it (``strict``) or at least it;
    raises ValueError naming the field, what was expected and what came.
    """
    val = _scalar(name, getattr(obj, name))
    if least is not None and (val < least or (strict and val == least)):
        raise ValueError(f'{name}: expected a value {">" if strict else ">="} '
                         f'{least:g}, got {val!r}')
    object.__setattr__(obj, name, val)
    return val


def _one_of(name, value, options):
    """Raise ValueError naming ``name`` unless value is one of ``options``."""
    if value not in options:
        raise ValueError(f'{name}: expected one of {list(options)}, got '
                         f'{value!r}')


def _positions(value):
    """Validate rotor positions: 4 (x, y) pairs, or 8 numbers x1 y1 .. x4 y4."""
    name = 'rotor_positions_m'
    if isinstance(value, (str, bytes)):
        raise ValueError(f'{name}: expected 4 (x, y) pairs, got {value!r}')
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f'{name}: expected 4 (x, y) pairs, got {value!r}') from None
    if len(items) == 8 and not any(hasattr(v, '__len__') for v in items):
        items = [items[0:2], items[2:4], items[4:6], items[6:8]]
    if len(items) != 4:
        raise ValueError(f'{name}: expected 4 (x, y) pairs (or 8 numbers), '
                         f'got {value!r}')
    return tuple(_vec(f'{name}[{i}]', p, 2) for i, p in enumerate(items))


_PLUS_POSITIONS, _PLUS_DIRECTIONS = quad_layout('+', IF750A_ARM_M)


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
    rotor_positions_m : tuple of 4 (x, y) tuples
        Rotor positions in the body x-y plane, m (8 numbers
        ``x1, y1, .., x4, y4`` are accepted too). Default: the '+' frame of
        eq. (3) with a 0.526 m arm.
    rotor_directions : tuple of 4 ints
        Sign (+1 or -1) of each rotor's drag torque about z_B.
    km_over_kf_m : float
        Drag-torque to thrust ratio k_M / k_F of a rotor, m, > 0.
    rotor_thrust_min_n, rotor_thrust_max_n : float
        Thrust range of each rotor, N: ``0 <= min < max`` (fixed-pitch
        rotors cannot push downwards).
    motor_time_constant_s : float
        First-order lag of each rotor's thrust, s, >= 0 (0: instantaneous);
        used by the simulators.
    k_f : float
        Rotor thrust constant k_F in N s^2 (``f_i = k_F omega_i^2``), > 0;
        only for reporting rotor speeds.
    radius_m : float
        Radius of a ball around the centre that holds the vehicle (props
        included), m, >= 0 (default 0: a point). The filter shrinks the
        fence and grows every obstacle by it.

    """

    mass_kg: float = 1.5
    inertia_kgm2: tuple = (0.039, 0.051, 0.102)
    u_min: tuple = (0.0, -5.13, -5.13, -0.024)
    u_max: tuple = (39.0, 5.13, 5.13, 0.024)
    gravity_mps2: float = GRAVITY_MPS2
    rotor_positions_m: tuple = _PLUS_POSITIONS
    rotor_directions: tuple = _PLUS_DIRECTIONS
    km_over_kf_m: float = IF750A_KM_OVER_KF_M
    rotor_thrust_min_n: float = 0.0
    rotor_thrust_max_n: float = 9.75
    motor_time_constant_s: float = 0.0
    k_f: float = 9.75e-6
    radius_m: float = 0.0
    _inv_inertia: tuple = field(init=False, repr=False, compare=False)
    _alloc: np.ndarray = field(init=False, repr=False, compare=False)
    _alloc_inv: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        """Validate and normalise every field; raise ValueError naming it."""
        set_ = object.__setattr__
        set_(self, 'mass_kg', _scalar('mass_kg', self.mass_kg))
        set_(self, 'inertia_kgm2', _vec('inertia_kgm2', self.inertia_kgm2, 3))
        set_(self, 'u_min', _vec('u_min', self.u_min, 4))
        set_(self, 'u_max', _vec('u_max', self.u_max, 4))
        for name in ('gravity_mps2', 'k_f', 'km_over_kf_m',
                     'rotor_thrust_min_n', 'rotor_thrust_max_n',
                     'motor_time_constant_s', 'radius_m'):
            set_(self, name, _scalar(name, getattr(self, name)))
        if self.radius_m < 0.0:
            raise ValueError(f'radius_m: expected a value >= 0 (m), got '
                             f'{self.radius_m!r}')
        for name in ('mass_kg', 'gravity_mps2', 'k_f', 'km_over_kf_m'):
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
        self._validate_rotors()
        set_(self, '_inv_inertia',
             tuple(1.0 / j for j in self.inertia_kgm2))

    def _validate_rotors(self):
        set_ = object.__setattr__
        set_(self, 'rotor_positions_m', _positions(self.rotor_positions_m))
        dirs = self.rotor_directions
        if isinstance(dirs, (str, bytes)) or not hasattr(dirs, '__len__') \
                or len(dirs) != 4 or any(isinstance(d, bool) or d not in (1, -1)
                                         for d in dirs):
            raise ValueError('rotor_directions: expected 4 values, each +1 or '
                             f'-1, got {dirs!r}')
        set_(self, 'rotor_directions', tuple(int(d) for d in dirs))
        lo, hi = self.rotor_thrust_min_n, self.rotor_thrust_max_n
        if lo < 0.0:
            raise ValueError('rotor_thrust_min_n: a fixed-pitch rotor cannot '
                             f'push downwards, expected a value >= 0, got {lo!r}')
        if hi <= lo:
            raise ValueError('rotor_thrust_max_n: expected a value > '
                             f'rotor_thrust_min_n ({lo!r}), got {hi!r}')
        if self.motor_time_constant_s < 0.0:
            raise ValueError('motor_time_constant_s: expected a value >= 0, '
                             f'got {self.motor_time_constant_s!r}')
        k = self.km_over_kf_m
        alloc = np.array([[1.0] * 4,
                          [p[1] for p in self.rotor_positions_m],
                          [-p[0] for p in self.rotor_positions_m],
                          [d * k for d in self.rotor_directions]])
        # relative conditioning: scale the rows to unit size first
        scaled = alloc / np.abs(alloc).max(axis=1, keepdims=True).clip(1e-300)
        if not np.linalg.cond(scaled) < 1e8:
            raise ValueError(
                'rotor_positions_m: the rotors cannot make every wrench (the '
                'allocation matrix [1; y; -x; d k_M/k_F] is singular), got '
                f'positions {list(self.rotor_positions_m)!r} and directions '
                f'{list(self.rotor_directions)!r}')
        alloc.setflags(write=False)
        inv = np.linalg.inv(alloc)
        inv.setflags(write=False)
        set_(self, '_alloc', alloc)
        set_(self, '_alloc_inv', inv)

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

    @property
    def arm_length_m(self):
        """Return the largest rotor distance from the centre, m."""
        return max(math.hypot(x, y) for x, y in self.rotor_positions_m)

    def clip(self, u):
        """Return u (4,) clipped into the input box."""
        return np.minimum(np.maximum(np.asarray(u, dtype=float),
                                     self.u_min), self.u_max)

    # -- rotors -------------------------------------------------------------
    def allocation_matrix(self):
        """Return A (4, 4), read-only: ``u = A f`` for rotor thrusts f (N)."""
        return self._alloc

    def allocation_inverse(self):
        """Return A^-1 (4, 4), read-only: ``f = A^-1 u``."""
        return self._alloc_inv

    def rotor_thrusts(self, u):
        """Rotor thrusts f (4,) in N that make u = [f_T, tau] (4,)."""
        return self._alloc_inv @ np.asarray(u, dtype=float)

    def wrench_from_rotor_thrusts(self, f):
        """Return u = [f_T, tau] (4,) made by rotor thrusts f (4,), N."""
        return self._alloc @ np.asarray(f, dtype=float)

    def rotor_violation(self, u):
        """Largest distance (N) of a rotor thrust of u outside its range, >= 0."""
        f = self.rotor_thrusts(u)
        return float(max(0.0, (self.rotor_thrust_min_n - f).max(),
                         (f - self.rotor_thrust_max_n).max()))

    def is_realizable(self, u, tol_n=REALIZABLE_TOLERANCE_N):
        """Tell whether every rotor thrust of u is in range to ``tol_n`` N."""
        return self.rotor_violation(u) <= tol_n

    def saturate(self, u):
        """
        Return the wrench (4,) the rotors make when commanded u (4,).

        What a mixer with per-rotor clipping does: ``A clip(A^-1 u)``.
        """
        f = np.clip(self.rotor_thrusts(u), self.rotor_thrust_min_n,
                    self.rotor_thrust_max_n)
        return self._alloc @ f

    def mixer_matrix(self):
        """Matrix of eq. (3), shape (4, 4): u = M @ omega_squared."""
        return self._alloc * self.k_f


IF750A = VehicleParams()


def rotor_speeds_squared(u, vehicle=IF750A):
    """Squared rotor speeds (4,) in (rad/s)^2 that produce u = [f_T, tau]."""
    return vehicle.rotor_thrusts(u) / vehicle.k_f


def wrench_from_rotor_speeds_squared(omega_sq, vehicle=IF750A):
    """Return the thrust and body torques u (4,) of squared rotor speeds."""
    return vehicle.mixer_matrix() @ np.asarray(omega_sq, dtype=float)


def perturbed_vehicle(rng, spread=0.3, motor_time_constant_s=0.0):
    """
    Return an IF750A with mass, inertias and limits drawn within +-spread.

    What the falsification campaign (and the recovery's stability test)
    flies: each of mass, the three inertias, the thrust range (at least
    1.3 times the weight) and the three torque limits scaled by a uniform
    factor in ``[1 - spread, 1 + spread]`` from ``rng`` (a numpy
    Generator), the '+' frame sized to make those torques, the rotors'
    thrust range a quarter of the total, the given motor lag (s).
    """
    lo, hi = 1.0 - spread, 1.0 + spread
    mass = IF750A.mass_kg * rng.uniform(lo, hi)
    inertia = np.array(IF750A.inertia_kgm2) * rng.uniform(lo, hi, 3)
    f_max = max(IF750A.u_max[0] * rng.uniform(lo, hi),
                1.3 * mass * IF750A.gravity_mps2)
    tau = np.array(IF750A.u_max[1:]) * rng.uniform(lo, hi, 3)
    return VehicleParams(
        mass_kg=mass, inertia_kgm2=tuple(inertia),
        u_min=(0.0, *(-tau)), u_max=(f_max, *tau),
        rotor_positions_m=quad_layout('+', tau[0] / (f_max / 4.0))[0],
        rotor_thrust_max_n=f_max / 4.0, km_over_kf_m=tau[2] / (f_max / 2.0),
        motor_time_constant_s=motor_time_constant_s)
