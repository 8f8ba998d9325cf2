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

from .rotor_set import clipped_thrusts

#: time constant of the innovations' running variance, s
NOISE_WINDOW_S = 1.0

# -- the update (plain floats; compiled with the filter's step) -------------
#: observer state vector (``ost``): offsets
OS_HAS_T = 0
OS_T = 1
OS_X = 2           # 13: the previous state
OS_D = 15          # 3: the estimate
OS_VAR = 18        # 3: running variance of the innovations
OS_T_RESET = 21
OS_HAS_ROTOR = 22
OS_ROTOR = 23      # 4: the observer's copy of the rotor thrusts
OS_ALPHA = 27      # the last gain (kept over restarts, as before)
OS_SIZE = 28
#: observer parameters (``oprm``): offsets
OP_MASS = 0
OP_G = 1
OP_TC = 2
OP_L = 3
OP_RATE = 4
OP_E0 = 5
OP_TIMEOUT = 6
OP_SIGMAS = 7
OP_F_LO = 8
OP_F_HI = 9
OP_AINV = 10       # 16: A^-1, row-major
OP_WINDOW = 26     # NOISE_WINDOW_S
OP_SIZE = 27
#: outcome codes of observer_update
OBS_UPDATED = 0
OBS_START = 1
OBS_BACKWARDS = 2
OBS_GAP = 3
OBS_NON_FINITE = 4


def observer_reset(ost):
    """Forget everything (the next update restarts); keep the last gain."""
    for i in range(OS_ALPHA):
        ost[i] = 0.0


def _observer_restart(ost, oprm, t_s, x, est):
    observer_reset(ost)
    ost[OS_HAS_T] = 1.0
    ost[OS_T] = t_s
    for i in range(13):
        ost[OS_X + i] = x[i]
    ost[OS_T_RESET] = t_s
    for i in range(3):
        est[i] = 0.0
        est[3 + i] = oprm[OP_E0]


def _observer_estimate(ost, oprm, t_s, est):
    lam = oprm[OP_L]
    bound = (oprm[OP_E0] * math.exp(-lam * (t_s - ost[OS_T_RESET]))
             + oprm[OP_RATE] / lam)
    alpha = ost[OS_ALPHA]
    for i in range(3):
        sigma = alpha * math.sqrt(ost[OS_VAR + i]) / math.sqrt(2.0 - alpha)
        est[i] = ost[OS_D + i]
        est[3 + i] = bound + oprm[OP_SIGMAS] * sigma


def _mean_thrust(ost, oprm, u, dt):
    """Mean collective thrust (N) the rotors make over dt with u held."""
    tc = oprm[OP_TC]
    if tc <= 0.0:
        return u[0]
    f_lo = oprm[OP_F_LO]
    f_hi = oprm[OP_F_HI]
    f_cmd = np.empty(4)
    clipped_thrusts(oprm, OP_AINV, f_lo, f_hi, u, f_cmd)
    if ost[OS_HAS_ROTOR] == 0.0:
        ost[OS_HAS_ROTOR] = 1.0
        total = 0.0
        for i in range(4):
            ost[OS_ROTOR + i] = f_cmd[i]
            total += f_cmd[i]
        return total
    k = math.exp(-dt / tc)
    total = 0.0
    for i in range(4):
        f0 = ost[OS_ROTOR + i]
        total += f_cmd[i] + (f0 - f_cmd[i]) * (tc / dt) * (1.0 - k)
        ost[OS_ROTOR + i] = f_cmd[i] + (f0 - f_cmd[i]) * k
    return total


def _z_body(x, off):
    qx = x[off + 6]
    qy = x[off + 7]
    qz = x[off + 8]
    qw = x[off + 9]
    return (2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx),
            1.0 - 2.0 * (qx * qx + qy * qy))


def observer_update(ost, oprm, t_s, x, u, est):
    """
    Take the state x (13,) at t_s and the command u (4,) applied since.

    Writes the estimate and its bound into ``est`` (6,); returns an
    outcome code (OBS_UPDATED, or why the observer restarted).
    """
    if ost[OS_HAS_T] == 0.0:
        _observer_restart(ost, oprm, t_s, x, est)
        return OBS_START
    dt = t_s - ost[OS_T]
    if dt < 0.0:
        _observer_restart(ost, oprm, t_s, x, est)
        return OBS_BACKWARDS
    if dt > oprm[OP_TIMEOUT]:
        _observer_restart(ost, oprm, t_s, x, est)
        return OBS_GAP
    if dt == 0.0:
        _observer_estimate(ost, oprm, t_s, est)
        return OBS_UPDATED
    m = oprm[OP_MASS]
    a0, a1, a2 = _z_body(ost, OS_X - 0)
    b0, b1, b2 = _z_body(x, 0)
    z0 = a0 + b0
    z1 = a1 + b1
    z2 = a2 + b2
    n = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    if n > 1e-9:
        z0 = z0 / n
        z1 = z1 / n
        z2 = z2 / n
    else:
        z0, z1, z2 = b0, b1, b2
    thrust = _mean_thrust(ost, oprm, u, dt)
    force0 = thrust * z0
    force1 = thrust * z1
    force2 = thrust * z2 - m * oprm[OP_G]
    alpha = 1.0 - math.exp(-oprm[OP_L] * dt)
    d_new = np.empty(3)
    innov = np.empty(3)
    finite = True
    for i in range(3):
        force = force0 if i == 0 else (force1 if i == 1 else force2)
        d_meas = m * (x[3 + i] - ost[OS_X + 3 + i]) / dt - force
        innov[i] = d_meas - ost[OS_D + i]
        d_new[i] = ost[OS_D + i] + alpha * innov[i]
        if not math.isfinite(d_new[i]):
            finite = False
    if not finite:
        _observer_restart(ost, oprm, t_s, x, est)
        return OBS_NON_FINITE
    beta = 1.0 - math.exp(-dt / oprm[OP_WINDOW])
    for i in range(3):
        var = ost[OS_VAR + i]
        ost[OS_VAR + i] = var + beta * (innov[i] * innov[i] - var)
        ost[OS_D + i] = d_new[i]
    ost[OS_ALPHA] = alpha
    ost[OS_T] = t_s
    for i in range(13):
        ost[OS_X + i] = x[i]
    _observer_estimate(ost, oprm, t_s, est)
    return OBS_UPDATED


#: the observer's kernels, compiled with the filter's step
KERNELS = ('observer_reset', '_observer_restart', '_observer_estimate',
           '_mean_thrust', '_z_body', 'observer_update')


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
    :func:`observer_update` on the observer's state vector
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
        prm = np.zeros(OP_SIZE)
        prm[OP_MASS] = vehicle.mass_kg
        prm[OP_G] = vehicle.gravity_mps2
        prm[OP_TC] = vehicle.motor_time_constant_s
        prm[OP_L] = self.bandwidth_rps
        prm[OP_RATE] = self.rate_bound_nps
        prm[OP_E0] = self.initial_bound_n
        prm[OP_TIMEOUT] = self.timeout_s
        prm[OP_SIGMAS] = self.noise_sigmas
        prm[OP_F_LO] = vehicle.rotor_thrust_min_n
        prm[OP_F_HI] = vehicle.rotor_thrust_max_n
        prm[OP_AINV:OP_AINV + 16] = np.asarray(
            vehicle.allocation_inverse(), dtype=float).reshape(16)
        prm[OP_WINDOW] = NOISE_WINDOW_S
        #: the parameter and state vectors of observer_update
        self.params = prm
        self.state = np.zeros(OS_SIZE)
        self._est = np.zeros(6)
        self._kernels = None

    def reset(self):
        """Forget everything: the next update restarts the observer."""
        observer_reset(self.state)

    @property
    def estimate_n(self):
        """Return the current estimate d_hat (3,), world frame, N."""
        return self.state[OS_D:OS_D + 3].copy()

    def update(self, t_s, x, u_applied):
        """
        Take the state x (13,) at time t_s (s); return a DisturbanceEstimate.

        ``u_applied`` (4,) is the command [f_T, tau] that acted since the
        previous update (the filter's last answer).
        """
        if self._kernels is None:
            from .kernel import kernels
            self._kernels = kernels()
        t_s = float(t_s)
        x = np.array(x, dtype=float)
        u = np.array(u_applied, dtype=float)
        dt = t_s - float(self.state[OS_T])
        est = self._est
        code = self._kernels.observer_update(self.state, self.params, t_s, x,
                                             u, est)
        return DisturbanceEstimate(est[0:3].copy(), est[3:6].copy(),
                                   code == OBS_UPDATED,
                                   reset_reason(code, dt))


def reset_reason(code, dt):
    """Say why the observer restarted (observer_update's code), '' if not."""
    if code == OBS_START:
        return 'start'
    if code == OBS_BACKWARDS:
        return 'time went backwards'
    if code == OBS_GAP:
        return f'gap of {dt:.3f} s'
    if code == OBS_NON_FINITE:
        return 'non-finite estimate'
    return ''
