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

from .rotor_set import RotorInputSet

#: 30 deg, rad
_RAD30 = math.radians(30.0)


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
      the vertical one, and below ``tilt_ramp`` times the hover's
      acceleration at most ``tan(max_tilt) a_z^2 / (tilt_ramp G)``: the
      direction of ``a_d`` is then continuous down to ``a_d = 0`` (level;
      with the horizontal part at ``tan(max_tilt) a_z`` alone it would jump
      from level to 45 deg as ``a_z`` leaves 0, and the thrust and torques
      with it: the chattering of issue 15), with ``p_ref`` the closest point
      of the box shrunk by ``inset_m`` (inside the box: ``p_ref = r``, it
      only brakes);
    * thrust ``m a_d . z_B`` clipped to the thrust range, but at least a
      floor that grows with the attitude error (``authority_floor`` times
      the hover thrust from 30 deg, the hover thrust from 120 deg): rotors
      make torque only with thrust, and an inverted vehicle must turn over
      fast;
    * attitude in two loops scaled to the vehicle: the body rate asked for
      turns z_B toward a_d at ``att_gain_rps`` times the angle, but never
      faster than the vehicle can stop at the end, ``sqrt(2 eta alpha
      theta)`` with ``alpha`` the angular acceleration the rotors make about
      the turning axis at the thrust (``eta = authority_margin``) and the
      motor lag's delay allowed for; the torque ``J k_w (omega_d - omega) +
      omega x J omega`` (``k_w = rate_gain_rps``, below the bandwidth of a
      30..50 ms motor lag), the yaw rate damped, and its roll and pitch
      part scaled down (direction kept) to what the rotors make at the
      thrust. The rotors' mixer then has nothing to change: a saturated
      PD made the attitude-first mixer raise the thrust to make the
      torque, which fought the braking.

    The command is made realizable by the caller (the filter's priority
    mixer with the attitude first,
    :meth:`.rotor_set.RotorInputSet.allocate`); above half the thrust
    range (where the rotors' torque authority is largest) the mixer may
    still lower the thrust to make the torque.
    """

    #: the motor lag the attitude loops allow for at least, s (the filter's
    #: model may know no lag while the vehicle has one)
    MIN_LAG_S = 0.03
    #: the control period the attitude loops allow for, s
    CONTROL_PERIOD_S = 0.005

    def __init__(self, vehicle, box, kp=2.0, kv=6.0, inset_m=0.3,
                 max_tilt_rad=math.radians(45.0), authority_floor=0.5,
                 att_gain_rps=7.5, rate_gain_rps=18.0, authority_margin=0.5,
                 tilt_ramp=0.25, reference=None):
        """
        Keep the gains (1/s^2, 1/s), the box and the vehicle.

        ``reference``: optional callable ``position (3,) -> p_ref (3,)``
        replacing the box's closest point (a polygon fence, obstacles:
        :meth:`.safe_set.SafeSet.nearest_safe_point` of the set shrunk by
        the inset).
        """
        self.vehicle = vehicle
        self._reference = reference
        lo = np.asarray(box.min_m, dtype=float)
        hi = np.asarray(box.max_m, dtype=float)
        inset = np.minimum(inset_m, 0.25 * (hi - lo))
        self._lo, self._hi = lo + inset, hi - inset
        self.kp, self.kv = float(kp), float(kv)
        self._tan = math.tan(max_tilt_rad)
        self._ramp = float(tilt_ramp) * vehicle.gravity_mps2
        self._floor = authority_floor * vehicle.hover_thrust_n
        self._k_att, self._k_w = float(att_gain_rps), float(rate_gain_rps)
        self._eta = float(authority_margin)
        self._delay = (max(vehicle.motor_time_constant_s, self.MIN_LAG_S)
                       + self.CONTROL_PERIOD_S)
        self._jf = tuple(float(v) for v in vehicle.inertia_kgm2)
        # the rotor set projected onto (f_T, tau_x, tau_y), as plain floats
        rotors = RotorInputSet(vehicle)
        self._rows = [(float(g[0]), float(g[1]), float(g[2]), float(c))
                      for g, c in zip(rotors.proj_g, rotors.proj_c)]
        f_lo, f_hi = rotors.thrust_range
        self._f_max = min(f_hi, float(vehicle.u_max[0]))
        # the rotors' torque authority is largest half way up their range
        self._f_auth = 0.5 * (max(f_lo, float(vehicle.u_min[0])) + self._f_max)
        self._t_max = (float(vehicle.u_max[1]), float(vehicle.u_max[2]))
        self._t_min = (float(vehicle.u_min[1]), float(vehicle.u_min[2]))
        #: the thrust floor of the last call, N
        self.last_floor_n = 0.0

    def torque_authority(self, f_t, tx, ty):
        """
        Return the largest s >= 0 with ``s (tx, ty)`` realizable at thrust f_t.

        On the rotors' set projected onto (f_T, tau_x, tau_y) and in the
        input box; ``math.inf`` for a zero torque.
        """
        s = math.inf
        for g0, gx, gy, c in self._rows:
            need = gx * tx + gy * ty
            if need > 0.0:
                s = min(s, max(c - g0 * f_t, 0.0) / need)
        for t, lo, hi in ((tx, self._t_min[0], self._t_max[0]),
                          (ty, self._t_min[1], self._t_max[1])):
            if t > 0.0:
                s = min(s, max(hi, 0.0) / t)
            elif t < 0.0:
                s = min(s, min(lo, 0.0) / t)
        return s

    def __call__(self, t, x, force_n=None):
        """
        Return the backup command (4,) at flat state x (13,).

        ``force_n`` (3,), optional: the estimated external force (world
        frame, N), compensated.
        """
        veh = self.vehicle
        m, g = veh.mass_kg, veh.gravity_mps2
        px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz = (
            float(c) for c in x[0:13])
        lo, hi = self._lo, self._hi
        kp, kv = self.kp, self.kv
        if self._reference is not None:
            rx, ry, rz = (float(c) for c in self._reference(x[0:3]))
        else:
            rx = min(max(px, lo[0]), hi[0])
            ry = min(max(py, lo[1]), hi[1])
            rz = min(max(pz, lo[2]), hi[2])
        ax = kp * (rx - px) - kv * vx
        ay = kp * (ry - py) - kv * vy
        az = kp * (rz - pz) - kv * vz
        if force_n is not None:
            ax -= float(force_n[0]) / m
            ay -= float(force_n[1]) / m
            az -= float(force_n[2]) / m
        az = max(az + g, 0.0)
        horiz = math.hypot(ax, ay)
        limit = self._tan * az * min(1.0, az / self._ramp)
        if horiz > limit:
            ax, ay = ax * (limit / horiz), ay * (limit / horiz)
        norm = math.sqrt(ax * ax + ay * ay + az * az)
        # braking downwards as hard as gravity does: level, thrust off
        if norm > 1e-12:
            dx, dy, dz = ax / norm, ay / norm, az / norm
        else:
            dx, dy, dz = 0.0, 0.0, 1.0
        # z_B, the third column of the attitude (rotation.rotation_matrix)
        bx = 2.0 * (qx * qz + qw * qy)
        by = 2.0 * (qy * qz - qw * qx)
        bz = 1.0 - 2.0 * (qx * qx + qy * qy)
        # the turning axis z_B x z_d (world), in the body frame: R^T axis
        cx, cy, cz = by * dz - bz * dy, bz * dx - bx * dz, bx * dy - by * dx
        s = math.sqrt(cx * cx + cy * cy + cz * cz)
        theta = math.atan2(s, bx * dx + by * dy + bz * dz)
        if s > 1e-9:
            ex = ((1.0 - 2.0 * (qy * qy + qz * qz)) * cx
                  + 2.0 * (qx * qy + qw * qz) * cy
                  + 2.0 * (qx * qz - qw * qy) * cz) / s
            ey = (2.0 * (qx * qy - qw * qz) * cx
                  + (1.0 - 2.0 * (qx * qx + qz * qz)) * cy
                  + 2.0 * (qy * qz + qw * qx) * cz) / s
        else:                                        # aligned or opposite
            ex, ey = 1.0, 0.0
        f_t = m * (ax * bx + ay * by + az * bz)
        # up to 30 deg the floor grows to authority_floor x hover; beyond
        # 90 deg (turning an inverted vehicle over) to the hover thrust
        floor = self._floor * min(1.0, theta / _RAD30)
        if theta > 0.5 * math.pi:
            floor += (veh.hover_thrust_n - self._floor) * min(
                1.0, (theta - 0.5 * math.pi) / _RAD30)
        #: the thrust floor of the last call, N
        self.last_floor_n = floor
        f_t = min(max(f_t, floor), self._f_max)
        f_auth = min(f_t, self._f_auth)
        jx, jy, jz = self._jf
        # the body rate that turns z_B toward z_d and can still be stopped
        j_e = jx * ex * ex + jy * ey * ey
        alpha = self._eta * min(self.torque_authority(f_auth, ex, ey),
                                1e6) / max(j_e, 1e-12)
        w_d = self._k_att * theta
        if alpha > 0.0:
            # at most the braking curve with the delay d: w (d + w / (2
            # alpha)) = theta
            d = self._delay
            w_d = min(w_d, alpha * (math.sqrt(d * d + 2.0 * theta / alpha) - d))
        else:
            w_d = 0.0
        # J k_w (omega_d - omega) + omega x J omega, the yaw rate damped
        k_w = self._k_w
        tx = k_w * jx * (ex * w_d - wx) + (wy * jz * wz - wz * jy * wy)
        ty = k_w * jy * (ey * w_d - wy) + (wz * jx * wx - wx * jz * wz)
        tz = -k_w * jz * wz + (wx * jy * wy - wy * jx * wx)
        # 1e-6 inside the rotors' limit: at the limit itself a rounding of
        # the mixer's rows can move its thrust window far off (rows with
        # f_T coefficients of 1e-17, see RotorInputSet._thrust_window)
        scale = self.torque_authority(f_auth, tx, ty) * (1.0 - 1e-6)
        if scale < 1.0:
            tx, ty = tx * scale, ty * scale
        return np.array((f_t, tx, ty, tz))
