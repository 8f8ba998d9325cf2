"""
Nominal controllers of the paper's two simulations (no ROS, no PyBullet).

* :class:`SpiralReference` and :class:`PDTracker`: the cascaded PD tracker of
  Section IV-A. The outer loop turns the position and velocity error into a
  desired acceleration, hence a thrust direction and magnitude; the inner
  loop is a PD on the SO(3) attitude error, plus the gyroscopic term.
* :class:`ConstantCommand`: a fixed command, e.g. the barrel roll of
  Section IV-B, ``u0 = [19.67 N, 0, -5.13 N m, 0]``.

Every controller maps ``(t, x)`` to ``u = [f_T, tau_x, tau_y, tau_z]``,
clipped to the vehicle's input box (a controller saturates its outputs).
"""

from dataclasses import dataclass
import math

import numpy as np

from .rotation import rotation_matrix
from .vehicle import _scalar, _vec, IF750A

BARREL_ROLL_COMMAND = (19.67, 0.0, -5.13, 0.0)


def _cross(a, b):
    """
    Return ``np.cross(a, b)`` of two 3-vectors, bit for bit, in about 1 us.

    np.cross spends ~15 us on axis handling for two 3-vectors; the tracker
    runs on every tick of the ROS graph.
    """
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


@dataclass(frozen=True)
class SpiralReference:
    """
    Spiral of Section IV-A (m, s, rad).

    ``x = a t cos(w t)``, ``y = a t sin(w t)``, ``z = z0 + c t``,
    ``psi = yaw``; the paper: a = 0.025 m/s, w = 0.2 rad/s, z0 = 3 m,
    c = 0.06 m/s, psi = 0.
    """

    radial_rate_mps: float = 0.025
    angular_rate_rps: float = 0.2
    z0_m: float = 3.0
    climb_rate_mps: float = 0.06
    yaw_rad: float = 0.0

    def __post_init__(self):
        """Check the fields are finite numbers."""
        for name in ('radial_rate_mps', 'angular_rate_rps', 'z0_m',
                     'climb_rate_mps', 'yaw_rad'):
            object.__setattr__(self, name, _scalar(name, getattr(self, name)))

    def __call__(self, t):
        """Position, velocity, acceleration (3,) each, at time t (s)."""
        a, w = self.radial_rate_mps, self.angular_rate_rps
        c, s = math.cos(w * t), math.sin(w * t)
        pos = np.array([a * t * c, a * t * s, self.z0_m + self.climb_rate_mps * t])
        vel = np.array([a * c - a * t * w * s, a * s + a * t * w * c,
                        self.climb_rate_mps])
        acc = np.array([-2 * a * w * s - a * t * w * w * c,
                        2 * a * w * c - a * t * w * w * s, 0.0])
        return pos, vel, acc


@dataclass(frozen=True)
class PDGains:
    """
    Gains of the cascaded PD tracker.

    ``kp_pos``, ``kd_pos`` (3 each, 1/s^2 and 1/s) shape the position loop;
    ``att_freq_rps`` (3) and ``att_damping`` set the attitude loop as
    ``K_R = J w_n^2``, ``K_w = 2 zeta J w_n`` per body axis.
    """

    kp_pos: tuple = (2.0, 2.0, 3.0)
    kd_pos: tuple = (2.5, 2.5, 3.0)
    att_freq_rps: tuple = (12.0, 12.0, 4.0)
    att_damping: float = 0.9

    def __post_init__(self):
        """Validate: three gains > 0 per vector, damping > 0."""
        for name in ('kp_pos', 'kd_pos', 'att_freq_rps'):
            vals = _vec(name, getattr(self, name), 3)
            if min(vals) <= 0.0:
                raise ValueError(f'{name}: expected three values > 0, got '
                                 f'{list(vals)!r}')
            object.__setattr__(self, name, vals)
        d = _scalar('att_damping', self.att_damping)
        if d <= 0.0:
            raise ValueError(f'att_damping: expected > 0, got {d!r}')
        object.__setattr__(self, 'att_damping', d)


class PDTracker:
    """Cascaded PD tracker of a reference ``t -> (pos, vel, acc)``."""

    def __init__(self, reference=None, gains=None, vehicle=IF750A):
        """Track ``reference`` (default SpiralReference()) with ``gains``."""
        self.reference = reference if reference is not None else SpiralReference()
        self.gains = gains if gains is not None else PDGains()
        self.vehicle = vehicle
        j = np.asarray(vehicle.inertia_kgm2)
        wn = np.asarray(self.gains.att_freq_rps)
        self._k_r = j * wn ** 2
        self._k_w = 2.0 * self.gains.att_damping * j * wn
        self._yaw = getattr(self.reference, 'yaw_rad', 0.0)

    def __call__(self, t, x):
        """Return the nominal command (4,) at time t (s) and flat state x (13,)."""
        pos_d, vel_d, acc_d = self.reference(t)
        return self.track(x, pos_d, vel_d, acc_d, self.gains.kp_pos,
                          self.gains.kd_pos)

    def track(self, x, pos_d, vel_d, acc_d, kp, kd):
        """Return the command (4,) tracking a position/velocity/acceleration."""
        veh = self.vehicle
        r, v = x[0:3], x[3:6]
        R = rotation_matrix(x[6:10])
        w_b = x[10:13]
        acc_cmd = (np.asarray(acc_d) + np.asarray(kp) * (np.asarray(pos_d) - r)
                   + np.asarray(kd) * (np.asarray(vel_d) - v))
        acc_cmd[2] += veh.gravity_mps2
        f_t = veh.mass_kg * float(acc_cmd @ R[:, 2])
        n = float(np.linalg.norm(acc_cmd))
        z_d = acc_cmd / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])
        x_c = np.array([math.cos(self._yaw), math.sin(self._yaw), 0.0])
        y_d = _cross(z_d, x_c)
        ny = float(np.linalg.norm(y_d))
        y_d = y_d / ny if ny > 1e-6 else np.array([0.0, 1.0, 0.0])
        x_d = _cross(y_d, z_d)
        r_d = np.column_stack((x_d, y_d, z_d))
        e_mat = r_d.T @ R - R.T @ r_d
        e_r = 0.5 * np.array([e_mat[2, 1], e_mat[0, 2], e_mat[1, 0]])
        j = np.asarray(veh.inertia_kgm2)
        tau = -self._k_r * e_r - self._k_w * w_b + _cross(w_b, j * w_b)
        return veh.clip(np.concatenate(([f_t], tau)))


class HoverController:
    """
    Level the vehicle and bring it to rest: the filter's built-in stand-in.

    The cascaded PD of :class:`PDTracker` with no position goal: the
    desired acceleration only damps the velocity (``-kd v``), the attitude
    loop levels the vehicle at its current yaw. Used by the cbf_filter node
    when the nominal controller falls silent; its output is filtered like
    any nominal command, so the box stays invariant.
    """

    def __init__(self, vehicle=IF750A, kd=(1.5, 1.5, 2.0), gains=None):
        """Damp velocity with gains ``kd`` (1/s)."""
        self.kd = tuple(float(k) for k in kd)
        self._pd = PDTracker(SpiralReference(), gains, vehicle)

    def __call__(self, t, x):
        """Return the command (4,) for flat state x (13,)."""
        self._pd._yaw = math.atan2(2.0 * (x[9] * x[8] + x[6] * x[7]),
                                   1.0 - 2.0 * (x[7] ** 2 + x[8] ** 2))
        zero = np.zeros(3)
        return self._pd.track(x, x[0:3], zero, zero, zero, self.kd)


class BackupController:
    """
    Level and brake, back toward the box: the filter's recovery controller.

    The filter uses it when no command meets the rows (``recovery:
    backup``). A cascaded controller with large-angle attitude control:

    * desired acceleration ``a_d = k_p (p_ref - r) - k_v v + G z_I``, its
      vertical part at least 0 (braking downwards at most as hard as
      gravity does), its horizontal part at most ``tan(max_tilt)`` times
      the vertical one,
      with ``p_ref`` the closest point of the box shrunk by ``inset_m``
      (inside the box: ``p_ref = r``, it only brakes);
    * thrust ``m a_d . z_B`` clipped to the thrust range, but at least a
      floor that grows with the attitude error (``authority_floor`` times
      the hover thrust from 30 deg, the hover thrust from 120 deg): rotors
      make torque only with thrust, and an inverted vehicle must turn over
      fast (at hover thrust a '+' IF750A turns 180 deg in about 0.3 s);
    * torque ``J (w_n^2 theta e - 2 zeta w_n omega) + omega x J omega`` that
      turns z_B toward a_d about the axis ``e = z_B x z_d`` (body frame; any
      horizontal body axis when opposite), the yaw rate damped.

    The command is made realizable by the caller (the filter's priority
    mixer, :meth:`.rotor_set.RotorInputSet.allocate`).
    """

    def __init__(self, vehicle, box, kp=2.0, kv=4.0, inset_m=0.3,
                 max_tilt_rad=math.radians(45.0), authority_floor=0.5,
                 att_freq_rps=16.0, att_damping=0.9):
        """Keep the gains (1/s^2, 1/s), the box and the vehicle."""
        self.vehicle = vehicle
        lo = np.asarray(box.min_m, dtype=float)
        hi = np.asarray(box.max_m, dtype=float)
        inset = np.minimum(inset_m, 0.25 * (hi - lo))
        self._lo, self._hi = lo + inset, hi - inset
        self.kp, self.kv = float(kp), float(kv)
        self._tan = math.tan(max_tilt_rad)
        self._floor = authority_floor * vehicle.hover_thrust_n
        self._wn, self._zeta = float(att_freq_rps), float(att_damping)
        self._j = np.asarray(vehicle.inertia_kgm2)

    def __call__(self, t, x):
        """Return the backup command (4,) at flat state x (13,)."""
        veh = self.vehicle
        r, v = x[0:3], x[3:6]
        R = rotation_matrix(x[6:10])
        w = np.asarray(x[10:13], dtype=float)
        p_ref = np.minimum(np.maximum(r, self._lo), self._hi)
        a_d = self.kp * (p_ref - r) - self.kv * v
        a_d[2] = max(a_d[2] + veh.gravity_mps2, 0.0)
        horiz = math.hypot(a_d[0], a_d[1])
        limit = self._tan * a_d[2]
        if horiz > limit:
            a_d[0:2] *= limit / horiz
        norm = float(np.linalg.norm(a_d))
        # braking downwards as hard as gravity does: level, thrust off
        z_d = a_d / norm if norm > 1e-3 else np.array((0.0, 0.0, 1.0))
        z_b = R[:, 2]
        axis = np.cross(z_b, z_d)                    # world frame
        s = float(np.linalg.norm(axis))
        cos = float(z_b @ z_d)
        theta = math.atan2(s, cos)
        if s > 1e-9:
            axis_b = R.T @ axis / s
        else:                                        # aligned or opposite
            axis_b = np.array((1.0, 0.0, 0.0))
        f_t = veh.mass_kg * float(a_d @ z_b)
        # up to 30 deg the floor grows to authority_floor x hover; beyond
        # 90 deg (turning an inverted vehicle over) to the hover thrust
        floor = self._floor * min(1.0, theta / math.radians(30.0))
        if theta > math.pi / 2:
            floor += (veh.hover_thrust_n - self._floor) * min(
                1.0, (theta - math.pi / 2) / math.radians(30.0))
        #: the thrust floor of the last call, N
        self.last_floor_n = floor
        f_t = min(max(f_t, floor), veh.u_max[0])
        wn, zeta, j = self._wn, self._zeta, self._j
        tau = j * (wn * wn * theta * axis_b - 2.0 * zeta * wn * w) + np.cross(w, j * w)
        return np.array((f_t, tau[0], tau[1], tau[2]))


def open_loop_hover(vehicle, quaternion_xyzw, max_tilt_rad=math.radians(60.0)):
    """
    Return the open-loop fallback when no fresh state is available.

    Zero torque and the thrust that would hold altitude at the last known
    attitude: ``m G / cos(tilt)`` for tilts up to ``max_tilt_rad`` (default
    60 deg, i.e. at most twice the hover thrust), ``m G`` beyond (more would
    push a strongly tilted vehicle sideways). Clipped to the input box.
    """
    from .rotation import tilt_angle
    tilt = tilt_angle(quaternion_xyzw)
    f = vehicle.hover_thrust_n
    if tilt <= max_tilt_rad:
        f /= math.cos(tilt)
    return vehicle.clip([f, 0.0, 0.0, 0.0])


class ConstantCommand:
    """A fixed nominal command, e.g. the paper's barrel roll."""

    def __init__(self, command=BARREL_ROLL_COMMAND, vehicle=IF750A):
        """Hold ``command`` = [f_T, tau_x, tau_y, tau_z] (clipped to the box)."""
        self.command = vehicle.clip(_vec('command', command, 4))

    def __call__(self, t, x):
        """Return the held command (4,), whatever the time and state."""
        return self.command.copy()
