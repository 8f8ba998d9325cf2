"""
The filter's recovery: what it commands when no command meets the rows.

* :func:`attitude_torque`: the large-angle attitude PD both recoveries
  turn the vehicle with;
* :class:`BackupController`: level and brake, back toward the box
  (``recovery: backup``, the default);
* the righting torque of a relaxation at zero thrust on the input box
  (``recovery: least_violation``): :func:`attitude_torque` toward z_I.
"""

import math

import numpy as np

from ..model.rotation import rotation_matrix


def _cross(a, b):
    """
    Return ``np.cross(a, b)`` of two 3-vectors, bit for bit, in about 1 us.

    np.cross spends ~15 us on axis handling for two 3-vectors; the backup
    controller runs on relaxed steps of the filter.
    """
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def attitude_torque(R, w, z_d, j, wn, zeta):
    """
    Return the torque (3,) that turns z_B toward z_d, and the angle (rad).

    ``J (w_n^2 theta e - 2 zeta w_n omega) + omega x J omega`` about the
    axis ``e = z_B x z_d`` (body frame; any horizontal body axis when
    aligned or opposite): R (3, 3) the attitude, w (3,) the body rates
    (rad/s), z_d (3,) a unit vector (world), j (3,) the inertia (kg m^2),
    wn (rad/s) and zeta the PD's natural frequency and damping.
    """
    z_b = R[:, 2]
    axis = _cross(z_b, z_d)                      # world frame
    s = float(np.linalg.norm(axis))
    theta = math.atan2(s, float(z_b @ z_d))
    if s > 1e-9:
        axis_b = R.T @ axis / s
    else:                                        # aligned or opposite
        axis_b = np.array((1.0, 0.0, 0.0))
    tau = j * (wn * wn * theta * axis_b - 2.0 * zeta * wn * w) + _cross(w, j * w)
    return tau, theta


class BackupController:
    """
    Level and brake, back toward the box: the filter's recovery controller.

    The filter uses it when no command meets the rows (``recovery:
    backup``). A cascaded controller with large-angle attitude control:

    * desired acceleration ``a_d = k_p (p_ref - r) - k_v v + G z_I - d / m``
      (``d``: the disturbance observer's force estimate, world frame, when
      the filter has one: without it a steady wind would hold the vehicle
      ``|d| / (m k_p)`` off its reference, outside the box), its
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
    mixer with the attitude first,
    :meth:`.rotor_set.RotorInputSet.allocate`).
    """

    def __init__(self, vehicle, box, kp=2.0, kv=6.0, inset_m=0.3,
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

    def __call__(self, t, x, force_n=None):
        """
        Return the backup command (4,) at flat state x (13,).

        ``force_n`` (3,), optional: the estimated external force (world
        frame, N), compensated.
        """
        veh = self.vehicle
        r, v = x[0:3], x[3:6]
        R = rotation_matrix(x[6:10])
        w = np.asarray(x[10:13], dtype=float)
        p_ref = np.minimum(np.maximum(r, self._lo), self._hi)
        a_d = self.kp * (p_ref - r) - self.kv * v
        if force_n is not None:
            a_d = a_d - np.asarray(force_n, dtype=float) / veh.mass_kg
        a_d[2] = max(a_d[2] + veh.gravity_mps2, 0.0)
        horiz = math.hypot(a_d[0], a_d[1])
        limit = self._tan * a_d[2]
        if horiz > limit:
            a_d[0:2] *= limit / horiz
        norm = float(np.linalg.norm(a_d))
        # braking downwards as hard as gravity does: level, thrust off
        z_d = a_d / norm if norm > 1e-3 else np.array((0.0, 0.0, 1.0))
        z_b = R[:, 2]
        tau, theta = attitude_torque(R, w, z_d, self._j, self._wn, self._zeta)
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
        return np.array((f_t, tau[0], tau[1], tau[2]))
