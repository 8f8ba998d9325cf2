"""
Actuators of the simulated vehicle: ideal wrench, or four lagging rotors.

Both simulators (the RK4 model of :mod:`.simulation` and PyBullet) turn the
command ``u = [f_T (N), tau (N m, body)]`` held over a control period into
the wrench applied on each physics step through one of these:

* :class:`WrenchActuator` (``actuator: wrench``, the paper's idealisation):
  the command, clipped to the input box, is the wrench.
* :class:`RotorActuator` (``actuator: rotors``, the default): the command
  goes through the allocation inverse, ``f_cmd = A^-1 u`` (eq. 3), each rotor
  thrust is clipped to ``[rotor_thrust_min_n, rotor_thrust_max_n]`` and
  follows a first-order lag ``T f' = f_cmd - f`` (``motor_time_constant_s``),
  and the body wrench is rebuilt from the rotor thrusts, ``A f``. A command
  outside the rotor set is therefore not what the vehicle gets.

The lag is discretised exactly for a command held over the physics step
``dt``: ``f_{k+1} = f_cmd + (f_k - f_cmd) exp(-dt / T)``, and the wrench of
step k is the one of ``f_{k+1}`` (so with ``T = 0`` the rotors follow the
clipped command at once). The rotors start at the thrusts that hold the
vehicle's weight (the vehicle of a scenario starts at rest), clipped to their
range, unless told otherwise.

The matrix products ``A^-1 u`` and ``A f`` are written out element by
element in a fixed order (:func:`apply_matrix`) rather than left to BLAS,
whose rounding depends on the CPU: so the fused kernel of
:func:`.kernels.rk4_rotors`, which :class:`.plant.Plant` flies the offline
simulation with, is bit-identical to this class.
"""

import math

import numpy as np

ACTUATORS = ('rotors', 'wrench')


def apply_matrix(m, v):
    """
    Return ``m @ v`` for m (4, 4) and v (4,) or (n, 4) rows, in a fixed order.

    ``((m_i0 v_0 + m_i1 v_1) + m_i2 v_2) + m_i3 v_3``: element-wise IEEE
    operations, the same on every CPU (BLAS may fuse or reorder them).
    """
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        return m[:, 0] * v[0] + m[:, 1] * v[1] + m[:, 2] * v[2] + m[:, 3] * v[3]
    return (v[:, 0:1] * m[:, 0] + v[:, 1:2] * m[:, 1] + v[:, 2:3] * m[:, 2]
            + v[:, 3:4] * m[:, 3])


class WrenchActuator:
    """The ideal actuator: the command clipped to the input box."""

    kind = 'wrench'

    def __init__(self, vehicle, dt_s):
        """Keep the vehicle (its input box) and the physics step (s)."""
        self.vehicle = vehicle
        self.dt_s = float(dt_s)

    def reset(self, thrusts_n=None):
        """Do nothing: the ideal actuator has no state."""

    def wrenches(self, u, n_steps):
        """
        Return the wrench of each of ``n_steps`` physics steps, (n, 4).

        Parameters
        ----------
        u : array (4,)
            Command [f_T (N), tau (N m, body)] held over the steps.
        n_steps : int
            Number of physics steps.

        """
        w = self.vehicle.clip(u)
        return np.broadcast_to(w, (int(n_steps), 4))


class RotorActuator:
    """
    Four rotors with a first-order thrust lag and a thrust range.

    Attributes
    ----------
    thrusts_n : ndarray (4,)
        The rotor thrusts (N) after the last physics step.

    """

    kind = 'rotors'

    def __init__(self, vehicle, dt_s, thrusts_n=None):
        """
        Build the rotors of ``vehicle`` stepped every ``dt_s`` (s).

        ``thrusts_n`` (4,) is the initial rotor thrust; default: hover.
        """
        self.vehicle = vehicle
        self.dt_s = float(dt_s)
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f'dt_s: expected a value > 0, got {dt_s!r}')
        tc = vehicle.motor_time_constant_s
        #: f_{k+1} - f_cmd = decay * (f_k - f_cmd)
        self.decay = math.exp(-self.dt_s / tc) if tc > 0.0 else 0.0
        self._a = vehicle.allocation_matrix()
        self._a_inv = vehicle.allocation_inverse()
        self._lo = vehicle.rotor_thrust_min_n
        self._hi = vehicle.rotor_thrust_max_n
        self._powers = {}
        self.reset(thrusts_n)

    @property
    def allocation(self):
        """Return A (4, 4), read-only: the wrench ``A f`` of rotor thrusts f."""
        return self._a

    @property
    def allocation_inverse(self):
        """Return A^-1 (4, 4), read-only: the rotor thrusts of a command."""
        return self._a_inv

    @property
    def thrust_range_n(self):
        """Return (min, max), N: the range every rotor thrust is clipped to."""
        return self._lo, self._hi

    def decay_powers(self, n_steps):
        """
        Return ``decay ** (1 .. n_steps)``, (n_steps,) read-only.

        The factor of ``f_0 - f_cmd`` left after each of the next n steps
        (cached per n).
        """
        n = int(n_steps)
        k = self._powers.get(n)
        if k is None:
            k = self.decay ** np.arange(1, n + 1)
            k.setflags(write=False)
            self._powers[n] = k
        return k

    def hover_thrusts(self):
        """Return the rotor thrusts (4,) of hover, clipped to their range."""
        veh = self.vehicle
        return np.clip(apply_matrix(self._a_inv, [veh.hover_thrust_n, 0.0,
                                                  0.0, 0.0]),
                       self._lo, self._hi)

    def reset(self, thrusts_n=None):
        """Set the rotor thrusts (4,), N; default: hover."""
        f = self.hover_thrusts() if thrusts_n is None else np.array(
            thrusts_n, dtype=float).reshape(4)
        self.thrusts_n = np.clip(f, self._lo, self._hi)

    def commanded_thrusts(self, u):
        """Return the clipped rotor thrusts (4,) the rotors are asked for by u."""
        return np.clip(apply_matrix(self._a_inv, u), self._lo, self._hi)

    def wrenches(self, u, n_steps):
        """
        Advance ``n_steps`` physics steps with u held; return their wrenches.

        Parameters
        ----------
        u : array (4,)
            Command [f_T (N), tau (N m, body)].
        n_steps : int
            Number of physics steps.

        Returns
        -------
        ndarray (n_steps, 4)
            The wrench [f_T, tau] the rotors make on each step.

        """
        return apply_matrix(self._a, self.thrusts(u, n_steps))

    def thrusts(self, u, n_steps):
        """
        Advance ``n_steps`` physics steps with u held; return rotor thrusts.

        Returns
        -------
        ndarray (n_steps, 4)
            The thrust (N) of each rotor on each step.

        """
        n = int(n_steps)
        f_cmd = self.commanded_thrusts(u)
        f0 = self.thrusts_n
        if self.decay == 0.0:
            f = np.broadcast_to(f_cmd, (n, 4))
        else:
            k = self.decay_powers(n)
            f = f_cmd + k[:, None] * (f0 - f_cmd)
        if n:
            self.thrusts_n = np.array(f[-1])
        return f


def make_actuator(kind, vehicle, dt_s):
    """Return the actuator ``kind`` ('rotors' or 'wrench') for a physics step dt_s."""
    if kind == 'rotors':
        return RotorActuator(vehicle, dt_s)
    if kind == 'wrench':
        return WrenchActuator(vehicle, dt_s)
    raise ValueError(f'actuator: expected one of {list(ACTUATORS)}, got {kind!r}')
