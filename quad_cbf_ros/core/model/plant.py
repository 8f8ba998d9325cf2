"""
The simulated vehicle of the offline simulation: an actuator and RK4.

:class:`Plant` advances the state over a control period with the command
held: each physics step applies the wrench of the scenario's actuator
(:mod:`.actuator`) for one RK4 step of eq. (1) (:mod:`.dynamics`). It does
so in one call of a scalar kernel (:mod:`.kernels`) per control period, with
exactly the floating-point operations of the reference,
``for w in actuator.wrenches(u, n): x = rk4_step(x, w, dt, vehicle)``, so
the result is bit-identical to it (``test/test_fast_sim.py``). The actuator
object stays the one model of the rotors: the plant reads its parameters
and keeps its rotor thrusts up to date.
"""

import numpy as np

from . import kernels
from .actuator import make_actuator, RotorActuator


class Plant:
    """
    A vehicle flown through its actuator, ``n`` physics steps at a time.

    Attributes
    ----------
    vehicle : VehicleParams
        The vehicle.
    actuator : RotorActuator or WrenchActuator
        Its actuator; ``actuator.thrusts_n`` follows the plant.
    dt_s : float
        The physics step, s.

    """

    def __init__(self, vehicle, actuator, dt_s):
        """
        Fly ``vehicle`` through ``actuator`` with physics steps of dt_s (s).

        ``actuator`` is a kind ('rotors' or 'wrench', built with
        :func:`.actuator.make_actuator`) or an actuator object for dt_s.
        """
        self.vehicle = vehicle
        self.dt_s = float(dt_s)
        if isinstance(actuator, str):
            actuator = make_actuator(actuator, vehicle, self.dt_s)
        elif actuator.dt_s != self.dt_s:
            raise ValueError(f'actuator: built for a step of {actuator.dt_s!r} '
                             f's, the plant steps {self.dt_s!r} s')
        self.actuator = actuator
        self._rotors = isinstance(actuator, RotorActuator)
        if self._rotors:
            self._params = kernels.rotor_params(self.dt_s, vehicle, actuator)
            self._lagged = actuator.decay != 0.0
        else:
            self._params = kernels.hold_params(self.dt_s, vehicle)
            self._u_min = tuple(float(v) for v in vehicle.u_min)
            self._u_max = tuple(float(v) for v in vehicle.u_max)
        self._kernels = None
        self._powers = {}

    def _bind(self):
        """Choose the kernels on first use; convert the parameters for them."""
        k = self._kernels = kernels.kernels()
        self._params = k.arg(self._params)
        return k

    def advance(self, x, u, n_steps):
        """
        Return the state after ``n_steps`` physics steps with u held.

        Parameters
        ----------
        x : ndarray (13,)
            State before the steps.
        u : array (4,)
            Command [f_T (N), tau (N m, body)].
        n_steps : int
            Number of physics steps (each of ``dt_s``).

        Returns
        -------
        ndarray (13,)
            The state after them (a new array).

        """
        k = self._kernels or self._bind()
        n = int(n_steps)
        if not self._rotors:
            w = kernels.clip_box(_as_floats(u), self._u_min, self._u_max)
            return np.array(k.rk4_hold(k.arg(x), tuple(w), n, self._params))
        powers = self._powers.get(n)
        if powers is None:
            powers = self._powers[n] = k.arg(self.actuator.decay_powers(n).copy())
        act = self.actuator
        out, f = k.rk4_rotors(k.arg(x), k.arg(act.thrusts_n), k.arg(u), powers,
                              self._params, self._lagged)
        if n > 0:
            act.thrusts_n = np.array(f)
        return np.array(out)


def _as_floats(v):
    """Return the numbers of v (array or sequence) as a list of floats."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return [float(c) for c in v]
