r"""
Disturbance observer: the force the filter's model does not explain.

The filter's model of the translational dynamics is eq. (1) plus an
unknown force ``d`` (world frame, N)::

    m r'' = f_T z_B - m G z_I + d

``d`` stands for everything the model lacks: wind, a mass or thrust-scale
error (``d = (m / m_true - 1) f_T z_B + (m / m_true) F_ext``), a constant
motor offset. The observer estimates it from consecutive states and the
commands the filter returned; the filter shifts its rows by the estimate
(held constant over the horizon, which keeps the rows exact in the lifted
variables) and tightens them by the estimate's error bound.

Estimate
--------
A first-order disturbance observer on the velocity: over the interval
``[t_prev, t]`` with the command ``u_prev`` applied,

    d_meas = m (v - v_prev) / dt - (F_bar z_bar - m G z_I)
    d_hat += alpha (d_meas - d_hat),      alpha = 1 - exp(-L dt)

with ``z_bar`` the mean of z_B at both ends (normalised) and ``F_bar`` the
mean collective thrust the rotors make over the interval: the command, or,
with a motor time constant T > 0 in the vehicle, the command seen through
the same first-order lag as the rotors (the observer runs its own copy of
the lag, so the thrust lag is not mistaken for a disturbance). In
continuous time this is ``d_hat' = L (d - d_hat)`` (Chen's observer), whose
error ``e = d - d_hat`` obeys ``e' = -L e + d'``.

Error bound
-----------
Per axis (N)::

    e_bar = e_0 exp(-L (t - t_reset)) + b_d / L + k sigma_n

* ``e_0 = initial_bound_n`` bounds |d| when the observer (re)starts (the
  estimate starts at 0);
* ``b_d = rate_bound_nps`` is the assumed bound on |d'|; the continuous-time
  error then stays below the first two terms (variation of constants on
  ``e' = -L e + d'``);
* ``sigma_n`` is the standard deviation of d_hat caused by measurement
  noise, estimated online: the innovations ``d_meas - d_hat`` are averaged
  (exponentially, over ``NOISE_WINDOW_S``) into sigma_meas and
  ``sigma_n = alpha sigma_meas / sqrt(2 - alpha)`` (the noise gain of the
  low-pass for white innovations); ``k = noise_sigmas``.

With a noise-free state and a constant disturbance the bound falls to
``b_d / L``; noise, gusts and model error raise it. The bound holds under
its assumptions (|d| <= e_0 at a reset, |d'| <= b_d, the noise term a
k-sigma, not a hard, bound); it is not a guarantee outside them.

Resets
------
A time going backwards, a gap longer than ``timeout_s`` or a non-finite
estimate restarts the observer (estimate 0, bound e_0): the estimate of a
state long past says nothing about now.
"""

from dataclasses import dataclass

import numpy as np

from . import kernel as fk

#: time constant of the innovations' running variance, s
NOISE_WINDOW_S = 1.0


@dataclass(frozen=True)
class DisturbanceEstimate:
    """
    What the observer knows after an update.

    Attributes
    ----------
    force_n : ndarray (3,)
        The estimate d_hat, world frame, N.
    bound_n : ndarray (3,)
        Error bound e_bar per world axis, N (see the module docstring).
    updated : bool
        False when this call (re)started the observer: the estimate is 0
        and the bound e_0.
    reset_reason : str
        Why it restarted ('' when it did not).

    """

    force_n: np.ndarray
    bound_n: np.ndarray
    updated: bool
    reset_reason: str


class DisturbanceObserver:
    """
    First-order disturbance observer of the external force (world, N).

    Build it from the filter's vehicle and its settings; call
    :meth:`update` with each state, its time and the command that was
    applied since the previous state. The update is
    :func:`.kernel.observer_update` on the observer's state vector
    (compiled with numba when available, see :mod:`.jit`); the filter's
    compiled step runs the same function on the same vector.
    """

    def __init__(self, vehicle, bandwidth_rps, rate_bound_nps,
                 initial_bound_n, timeout_s, noise_sigmas):
        """Keep the settings (already validated by FilterConfig)."""
        self.vehicle = vehicle
        self.bandwidth_rps = float(bandwidth_rps)
        self.rate_bound_nps = float(rate_bound_nps)
        self.initial_bound_n = float(initial_bound_n)
        self.timeout_s = float(timeout_s)
        self.noise_sigmas = float(noise_sigmas)
        prm = np.zeros(fk.OP_SIZE)
        prm[fk.OP_MASS] = vehicle.mass_kg
        prm[fk.OP_G] = vehicle.gravity_mps2
        prm[fk.OP_TC] = vehicle.motor_time_constant_s
        prm[fk.OP_L] = self.bandwidth_rps
        prm[fk.OP_RATE] = self.rate_bound_nps
        prm[fk.OP_E0] = self.initial_bound_n
        prm[fk.OP_TIMEOUT] = self.timeout_s
        prm[fk.OP_SIGMAS] = self.noise_sigmas
        prm[fk.OP_F_LO] = vehicle.rotor_thrust_min_n
        prm[fk.OP_F_HI] = vehicle.rotor_thrust_max_n
        prm[fk.OP_AINV:fk.OP_AINV + 16] = np.asarray(
            vehicle.allocation_inverse(), dtype=float).reshape(16)
        prm[fk.OP_WINDOW] = NOISE_WINDOW_S
        #: the parameter and state vectors of filter_kernel.observer_update
        self.params = prm
        self.state = np.zeros(fk.OS_SIZE)
        self._est = np.zeros(6)
        self._kernels = None

    def reset(self):
        """Forget everything: the next update restarts the observer."""
        fk.observer_reset(self.state)

    @property
    def estimate_n(self):
        """Return the current estimate d_hat (3,), world frame, N."""
        return self.state[fk.OS_D:fk.OS_D + 3].copy()

    def update(self, t_s, x, u_applied):
        """
        Take the state x (13,) at time t_s (s); return a DisturbanceEstimate.

        ``u_applied`` (4,) is the command [f_T, tau] that acted since the
        previous update (the filter's last answer).
        """
        if self._kernels is None:
            self._kernels = fk.kernels()
        t_s = float(t_s)
        x = np.array(x, dtype=float)
        u = np.array(u_applied, dtype=float)
        dt = t_s - float(self.state[fk.OS_T])
        est = self._est
        code = self._kernels.observer_update(self.state, self.params, t_s, x,
                                             u, est)
        return DisturbanceEstimate(est[0:3].copy(), est[3:6].copy(),
                                   code == fk.OBS_UPDATED,
                                   reset_reason(code, dt))


def reset_reason(code, dt):
    """Say why the observer restarted (observer_update's code), '' if not."""
    if code == fk.OBS_START:
        return 'start'
    if code == fk.OBS_BACKWARDS:
        return 'time went backwards'
    if code == fk.OBS_GAP:
        return f'gap of {dt:.3f} s'
    if code == fk.OBS_NON_FINITE:
        return 'non-finite estimate'
    return ''
