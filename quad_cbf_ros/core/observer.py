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
import math

import numpy as np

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
    applied since the previous state.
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
        self._a = vehicle.allocation_matrix()
        self._a_inv = vehicle.allocation_inverse()
        self._f_lo = vehicle.rotor_thrust_min_n
        self._f_hi = vehicle.rotor_thrust_max_n
        self.reset()

    def reset(self):
        """Forget everything: the next update restarts the observer."""
        self._t = None
        self._x = None
        self._d = np.zeros(3)
        self._var = np.zeros(3)
        self._t_reset = None
        #: the observer's copy of the rotor thrusts (N), with a lag model
        self._rotor = None

    @property
    def estimate_n(self):
        """Return the current estimate d_hat (3,), world frame, N."""
        return self._d.copy()

    def _restart(self, t_s, x, reason):
        self.reset()
        self._t = t_s
        self._x = x.copy()
        self._t_reset = t_s
        return DisturbanceEstimate(np.zeros(3), np.full(3, self.initial_bound_n),
                                   False, reason)

    def _mean_thrust(self, u, dt):
        """Mean collective thrust (N) the rotors make over dt with u held."""
        veh = self.vehicle
        tc = veh.motor_time_constant_s
        if tc <= 0.0:
            return float(u[0])
        f_cmd = np.clip(self._a_inv @ u, self._f_lo, self._f_hi)
        if self._rotor is None:           # (re)start: the rotors at the command
            self._rotor = f_cmd
            return float(f_cmd.sum())
        f0 = self._rotor
        k = math.exp(-dt / tc)
        # mean of f_cmd + (f0 - f_cmd) exp(-t / T) over [0, dt]
        mean = f_cmd + (f0 - f_cmd) * (tc / dt) * (1.0 - k)
        self._rotor = f_cmd + (f0 - f_cmd) * k
        return float(mean.sum())

    def update(self, t_s, x, u_applied):
        """
        Take the state x (13,) at time t_s (s); return a DisturbanceEstimate.

        ``u_applied`` (4,) is the command [f_T, tau] that acted since the
        previous update (the filter's last answer).
        """
        t_s = float(t_s)
        x = np.asarray(x, dtype=float)
        if self._t is None:
            return self._restart(t_s, x, 'start')
        dt = t_s - self._t
        if dt < 0.0:
            return self._restart(t_s, x, 'time went backwards')
        if dt > self.timeout_s:
            return self._restart(t_s, x, f'gap of {dt:.3f} s')
        if dt == 0.0:                     # the same state again
            return self._estimate(t_s, True)
        m = self.vehicle.mass_kg
        u = np.asarray(u_applied, dtype=float)
        z_bar = _z_body(self._x) + _z_body(x)
        n = math.sqrt(float(z_bar @ z_bar))
        z_bar = z_bar / n if n > 1e-9 else _z_body(x)
        force = self._mean_thrust(u, dt) * z_bar
        force[2] -= m * self.vehicle.gravity_mps2
        d_meas = m * (x[3:6] - self._x[3:6]) / dt - force
        alpha = 1.0 - math.exp(-self.bandwidth_rps * dt)
        innov = d_meas - self._d
        d_new = self._d + alpha * innov
        if not np.all(np.isfinite(d_new)):
            return self._restart(t_s, x, 'non-finite estimate')
        beta = 1.0 - math.exp(-dt / NOISE_WINDOW_S)
        self._var += beta * (innov * innov - self._var)
        self._d = d_new
        self._alpha = alpha
        self._t = t_s
        self._x = x.copy()
        return self._estimate(t_s, True)

    def _estimate(self, t_s, updated):
        lam = self.bandwidth_rps
        bound = (self.initial_bound_n * math.exp(-lam * (t_s - self._t_reset))
                 + self.rate_bound_nps / lam)
        alpha = getattr(self, '_alpha', 0.0)
        sigma = alpha * np.sqrt(self._var) / math.sqrt(2.0 - alpha)
        return DisturbanceEstimate(self._d.copy(),
                                   bound + self.noise_sigmas * sigma,
                                   updated, '')


def _z_body(x):
    """Return z_B (3,) in the world frame, the third column of R(q)."""
    qx, qy, qz, qw = (float(v) for v in x[6:10])
    return np.array((2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx),
                     1.0 - 2.0 * (qx * qx + qy * qy)))
