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

from .rotor_set import allocate_attitude, R_BOX_HI, R_BOX_LO, RotorInputSet
from ..model.actuator import make_actuator
from ..model.kernels import hold_params, rk4_hold, rk4_rotors, rotor_params

#: 30 deg, rad
_RAD30 = math.radians(30.0)
#: cos(10 deg): level enough to count as a hover in a rollout
_COS10 = math.cos(math.radians(10.0))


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
      the hover thrust from 30 deg, ``inverted_floor`` times the hover
      thrust from 120 deg): rotors make torque only with thrust, and an
      inverted vehicle must turn over fast;
    * attitude in two loops scaled to the vehicle: the body rate asked for
      turns z_B toward a_d at ``att_gain_rps`` times the angle (beyond
      30 deg growing at ``turn_gain_rps``), but never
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
                 tilt_ramp=0.25, reference=None, inverted_floor=1.0,
                 turn_gain_rps=None, escape_gain=0.0, escape_range_m=1.0):
        """
        Keep the gains (1/s^2, 1/s), the box and the vehicle.

        ``reference``: optional callable ``position (3,) -> p_ref (3,)``
        replacing the box's closest point (a polygon fence, obstacles:
        :meth:`.safe_set.SafeSet.nearest_safe_point` of the set shrunk by
        the inset). ``inverted_floor``: the thrust floor beyond 120 deg of
        attitude error, times the hover thrust. ``turn_gain_rps``: the
        attitude gain beyond 30 deg of error (default ``att_gain_rps``):
        the body rate asked for is ``att_gain_rps theta`` up to 30 deg and
        grows at ``turn_gain_rps`` beyond, so a turn-over can be faster
        while the loop near level keeps the gain that is stable with the
        motor lag (an outer gain near the rate loop's, 18 rad/s, circles
        about the hover with a 30 ms lag). ``escape_gain`` (0: off) and
        ``escape_range_m``: turn the thrust away from the faces it points
        at first (see :func:`_escape`).
        """
        if not (escape_gain >= 0.0 and escape_range_m > 0.0):
            raise ValueError('escape_gain must be >= 0 and escape_range_m > 0, got '
                             f'{escape_gain!r} and {escape_range_m!r}')
        self.vehicle = vehicle
        self._reference = reference
        lo = np.asarray(box.min_m, dtype=float)
        hi = np.asarray(box.max_m, dtype=float)
        inset = np.minimum(inset_m, 0.25 * (hi - lo))
        self._lo, self._hi = lo + inset, hi - inset
        self._face_lo, self._face_hi = lo, hi
        self._escape = float(escape_gain)
        self._escape_range = float(escape_range_m)
        self.kp, self.kv = float(kp), float(kv)
        self._tan = math.tan(max_tilt_rad)
        self._ramp = float(tilt_ramp) * vehicle.gravity_mps2
        self._floor = authority_floor * vehicle.hover_thrust_n
        self._k_att, self._k_w = float(att_gain_rps), float(rate_gain_rps)
        self._k_turn = float(att_gain_rps if turn_gain_rps is None else turn_gain_rps)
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
        self._inverted = float(inverted_floor)
        self._bp = self._pack()
        self._force = np.zeros(3)
        self._ref = np.zeros(3)
        #: the thrust floor of the last call, N
        self.last_floor_n = 0.0

    def _pack(self):
        """Return the parameter vector ``bp`` of :func:`backup_law`."""
        veh = self.vehicle
        bp = np.zeros(B_ROWS + 4 * len(self._rows))
        bp[B_M] = veh.mass_kg
        bp[B_G] = veh.gravity_mps2
        bp[B_KP] = self.kp
        bp[B_KV] = self.kv
        bp[B_TAN] = self._tan
        bp[B_RAMP] = self._ramp
        bp[B_FLOOR] = self._floor
        bp[B_KATT] = self._k_att
        bp[B_KW] = self._k_w
        bp[B_ETA] = self._eta
        bp[B_DELAY] = self._delay
        bp[B_J:B_J + 3] = self._jf
        bp[B_FMAX] = self._f_max
        bp[B_FAUTH] = self._f_auth
        bp[B_TMAX:B_TMAX + 2] = self._t_max
        bp[B_TMIN:B_TMIN + 2] = self._t_min
        bp[B_HOVER] = veh.hover_thrust_n
        bp[B_LO:B_LO + 3] = self._lo
        bp[B_HI:B_HI + 3] = self._hi
        bp[B_INVERTED] = self._inverted
        bp[B_KTURN] = self._k_turn
        bp[B_ESCAPE] = self._escape
        bp[B_ESCAPE_RANGE] = self._escape_range
        bp[B_FACE_LO:B_FACE_LO + 3] = self._face_lo
        bp[B_FACE_HI:B_FACE_HI + 3] = self._face_hi
        bp[B_NROWS] = len(self._rows)
        bp[B_ROWS:] = np.asarray(self._rows, dtype=float).reshape(-1)
        return bp

    def params(self):
        """Return a copy of this controller's parameter vector (see :func:`backup_law`)."""
        return self._bp.copy()

    def torque_authority(self, f_t, tx, ty):
        """
        Return the largest s >= 0 with ``s (tx, ty)`` realizable at thrust f_t.

        On the rotors' set projected onto (f_T, tau_x, tau_y) and in the
        input box; ``math.inf`` for a zero torque (:func:`torque_authority`).
        """
        return _kernels().torque_authority(self._bp, float(f_t), float(tx),
                                           float(ty))

    def __call__(self, t, x, force_n=None):
        """
        Return the backup command (4,) at flat state x (13,).

        ``force_n`` (3,), optional: the estimated external force (world
        frame, N), compensated.
        """
        x = np.ascontiguousarray(x, dtype=float)
        force = self._force
        has_force = force_n is not None
        if has_force:
            force[0], force[1], force[2] = force_n[0], force_n[1], force_n[2]
        ref = self._ref
        has_ref = self._reference is not None
        if has_ref:
            ref[:] = self._reference(x[0:3])
        out = np.empty(4)
        #: the thrust floor of the last call, N
        self.last_floor_n = _kernels().backup_law(
            x, force, has_force, ref, has_ref, self._bp, out)
        return out


#: the backup's parameter vector (``bp``): offsets
B_M = 0            # mass, kg
B_G = 1            # gravity, m/s^2
B_KP = 2           # 1/s^2
B_KV = 3           # 1/s
B_TAN = 4          # tan(max_tilt)
B_RAMP = 5         # tilt_ramp G, m/s^2
B_FLOOR = 6        # authority_floor x hover, N
B_KATT = 7         # att_gain_rps
B_KW = 8           # rate_gain_rps
B_ETA = 9          # authority_margin
B_DELAY = 10       # lag allowed for + control period, s
B_J = 11           # 3: inertia, kg m^2
B_FMAX = 14        # largest thrust, N
B_FAUTH = 15       # thrust of the largest torque authority, N
B_TMAX = 16        # 2: roll, pitch torque box upper, N m
B_TMIN = 18        # 2: lower
B_HOVER = 20       # m G, N
B_LO = 21          # 3: the box shrunk by the inset (reference without one)
B_HI = 24          # 3
B_INVERTED = 27    # the floor beyond 120 deg, times the hover thrust
B_KTURN = 28       # turn_gain_rps: the attitude gain beyond 30 deg
B_ESCAPE = 29      # escape_gain (0: off)
B_ESCAPE_RANGE = 30  # escape_range_m, m
B_FACE_LO = 31     # 3: the box itself (the escape's faces)
B_FACE_HI = 34     # 3
B_NROWS = 37       # projected rotor rows
B_ROWS = 38        # then 4 per row: g0, gx, gy, c


def torque_authority(bp, f_t, tx, ty):
    """
    Return the largest s >= 0 with ``s (tx, ty)`` realizable at thrust f_t.

    On the rotor rows of ``bp`` (the rotor set projected onto (f_T,
    tau_x, tau_y)) and in its torque box; ``math.inf`` for a zero torque.
    """
    s = math.inf
    for k in range(int(bp[B_NROWS])):
        i = B_ROWS + 4 * k
        need = bp[i + 1] * tx + bp[i + 2] * ty
        if need > 0.0:
            s = min(s, max(bp[i + 3] - bp[i] * f_t, 0.0) / need)
    if tx > 0.0:
        s = min(s, max(bp[B_TMAX], 0.0) / tx)
    elif tx < 0.0:
        s = min(s, min(bp[B_TMIN], 0.0) / tx)
    if ty > 0.0:
        s = min(s, max(bp[B_TMAX + 1], 0.0) / ty)
    elif ty < 0.0:
        s = min(s, min(bp[B_TMIN + 1], 0.0) / ty)
    return s


def _face_push(b, d_lo, d_hi, rng, with_hi):
    """
    Return one axis of the escape's push (see :func:`_escape`).

    ``b`` the axis's part of z_B, ``d_lo`` and ``d_hi`` the distances (m)
    to its lower and upper faces, ``rng`` the escape's range (m);
    ``with_hi`` False leaves the upper face out (the ceiling).
    """
    if b < 0.0 and d_lo < rng:
        return 0.0 + b * (1.0 - d_lo / rng)
    if with_hi and b > 0.0 and d_hi < rng:
        return 0.0 + b * (1.0 - d_hi / rng)
    return 0.0


def _escape(px, py, pz, bx, by, bz, dx, dy, dz, bp):
    """
    Return the backup's target direction (unit, world) bent away from faces.

    The push ``p = sum_f w_f (z_B . n_f) n_f`` over the faces the thrust
    points at (``z_B . n_f > 0``, outward normal ``n_f``) within
    ``escape_range_m`` of the vehicle (``w_f = 1 - d_f / range``; the four
    walls and the floor: the ceiling is where a hover's thrust points); the
    target ``z_d`` is moved by ``escape_gain |p|`` along the direction on
    the sphere that turns ``z_B`` away from ``p`` fastest (``-p`` without
    its part along ``z_B``). An inverted or tilted vehicle whose thrust
    points at a near wall then turns it away first, instead of along the
    shortest arc to ``z_d``, on which the thrust keeps pushing toward the
    wall.
    """
    rng = bp[B_ESCAPE_RANGE]
    p0 = _face_push(bx, px - bp[B_FACE_LO], bp[B_FACE_HI] - px, rng, True)
    p1 = _face_push(by, py - bp[B_FACE_LO + 1], bp[B_FACE_HI + 1] - py, rng, True)
    p2 = _face_push(bz, pz - bp[B_FACE_LO + 2], bp[B_FACE_HI + 2] - pz, rng, False)
    pn = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
    if pn < 1e-9:
        return dx, dy, dz
    along = -(p0 * bx + p1 * by + p2 * bz)
    tx = -p0 - along * bx
    ty = -p1 - along * by
    tz = -p2 - along * bz
    tn = math.sqrt(tx * tx + ty * ty + tz * tz)
    if tn < 1e-9:
        return dx, dy, dz
    k = bp[B_ESCAPE] * pn / tn
    ax = dx + k * tx
    ay = dy + k * ty
    az = dz + k * tz
    n = math.sqrt(ax * ax + ay * ay + az * az)
    if n < 1e-12:
        return dx, dy, dz
    return ax / n, ay / n, az / n


def backup_law(x, force, has_force, ref, has_ref, bp, out):
    """
    Write the backup command (4,) at flat state x (13,) into out; its floor (N).

    :class:`BackupController`'s law in plain floats (compiled with the
    filter's kernels): ``force`` (3,) the estimated external force (world,
    N) when ``has_force``; ``ref`` (3,) the reference when ``has_ref``,
    else the closest point of the box ``bp[B_LO:B_HI + 3]``.
    """
    m = bp[B_M]
    g = bp[B_G]
    px = x[0]
    py = x[1]
    pz = x[2]
    vx = x[3]
    vy = x[4]
    vz = x[5]
    qx = x[6]
    qy = x[7]
    qz = x[8]
    qw = x[9]
    wx = x[10]
    wy = x[11]
    wz = x[12]
    kp = bp[B_KP]
    kv = bp[B_KV]
    if has_ref:
        rx = ref[0]
        ry = ref[1]
        rz = ref[2]
    else:
        rx = min(max(px, bp[B_LO]), bp[B_HI])
        ry = min(max(py, bp[B_LO + 1]), bp[B_HI + 1])
        rz = min(max(pz, bp[B_LO + 2]), bp[B_HI + 2])
    ax = kp * (rx - px) - kv * vx
    ay = kp * (ry - py) - kv * vy
    az = kp * (rz - pz) - kv * vz
    if has_force:
        ax -= force[0] / m
        ay -= force[1] / m
        az -= force[2] / m
    az = max(az + g, 0.0)
    horiz = math.hypot(ax, ay)
    limit = bp[B_TAN] * az * min(1.0, az / bp[B_RAMP])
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
    if bp[B_ESCAPE] > 0.0:
        dx, dy, dz = _escape(px, py, pz, bx, by, bz, dx, dy, dz, bp)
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
    # 90 deg (turning an inverted vehicle over) to B_INVERTED x hover
    floor = bp[B_FLOOR] * min(1.0, theta / _RAD30)
    if theta > 0.5 * math.pi:
        floor += (bp[B_INVERTED] * bp[B_HOVER] - bp[B_FLOOR]) * min(
            1.0, (theta - 0.5 * math.pi) / _RAD30)
    f_t = min(max(f_t, floor), bp[B_FMAX])
    f_auth = min(f_t, bp[B_FAUTH])
    jx = bp[B_J]
    jy = bp[B_J + 1]
    jz = bp[B_J + 2]
    # the body rate that turns z_B toward z_d and can still be stopped
    j_e = jx * ex * ex + jy * ey * ey
    alpha = bp[B_ETA] * min(torque_authority(bp, f_auth, ex, ey),
                            1e6) / max(j_e, 1e-12)
    w_d = bp[B_KATT] * theta + (bp[B_KTURN] - bp[B_KATT]) * max(theta - _RAD30, 0.0)
    if alpha > 0.0:
        # at most the braking curve with the delay d: w (d + w / (2
        # alpha)) = theta
        d = bp[B_DELAY]
        w_d = min(w_d, alpha * (math.sqrt(d * d + 2.0 * theta / alpha) - d))
    else:
        w_d = 0.0
    # J k_w (omega_d - omega) + omega x J omega, the yaw rate damped
    k_w = bp[B_KW]
    tx = k_w * jx * (ex * w_d - wx) + (wy * jz * wz - wz * jy * wy)
    ty = k_w * jy * (ey * w_d - wy) + (wz * jx * wx - wx * jz * wz)
    tz = -k_w * jz * wz + (wx * jy * wy - wy * jx * wx)
    # 1e-6 inside the rotors' limit: at the limit itself a rounding of
    # the mixer's rows can move its thrust window far off (rows with
    # f_T coefficients of 1e-17, see .rotor_set._thrust_window)
    scale = torque_authority(bp, f_auth, tx, ty) * (1.0 - 1e-6)
    if scale < 1.0:
        tx, ty = tx * scale, ty * scale
    out[0] = f_t
    out[1] = tx
    out[2] = ty
    out[3] = tz
    return floor


def backup_rollout(x0, f0, force, has_force, bp, rp, mp, powers, lagged,
                   rotors, n_steps, lo, hi, first, has_first):
    """
    Fly the backup law alone from x0 (13,); return (worst distance out, steps).

    With ``has_first``, the first control period flies the command
    ``first`` (4,) instead of the law (the gatekeeper's candidate: this
    command, then the backup).

    The prediction of :class:`PredictiveBackup`: ``n_steps`` control
    periods, each the law (:func:`backup_law`, the box's reference) made
    admissible (rotors: :func:`.rotor_set.allocate_attitude` with ``rp``,
    flown through the rotors from the thrusts ``f0`` (4,) with their lag,
    :func:`..model.kernels.rk4_rotors` with ``mp`` and ``powers``; the
    input box: clipped to ``rp``'s box and held,
    :func:`..model.kernels.rk4_hold`), the package's one RK4 and rotor
    kernel. The distance is the Euclidean one outside the box ``lo``,
    ``hi`` (3 each) after each period; the flight stops early once the
    vehicle is inside, level to 10 deg, slower than 0.05 m/s and turning
    slower than 0.2 rad/s (a hover the law holds).
    """
    xa = np.empty(13)
    u = np.empty(4)
    ua = np.empty(4)
    ref = np.zeros(3)
    for i in range(13):
        xa[i] = x0[i]
    f = (f0[0], f0[1], f0[2], f0[3])
    worst = 0.0
    n_sub = powers.shape[0]
    for k in range(n_steps):
        if has_first and k == 0:
            for i in range(4):
                u[i] = first[i]
        else:
            backup_law(xa, force, has_force, ref, False, bp, u)
        if rotors:
            allocate_attitude(u, rp, ua)
            x, f = rk4_rotors(xa, f, ua, powers, mp, lagged)
        else:
            for i in range(4):
                ua[i] = min(max(u[i], rp[R_BOX_LO + i]), rp[R_BOX_HI + i])
            x = rk4_hold(xa, ua, n_sub, mp)
        for i in range(13):
            xa[i] = x[i]
        d2 = 0.0
        for i in range(3):
            if xa[i] < lo[i]:
                d2 += (lo[i] - xa[i]) * (lo[i] - xa[i])
            elif xa[i] > hi[i]:
                d2 += (xa[i] - hi[i]) * (xa[i] - hi[i])
        worst = max(worst, math.sqrt(d2))
        level = 1.0 - 2.0 * (xa[6] * xa[6] + xa[7] * xa[7])
        if (d2 == 0.0 and level > _COS10
                and xa[3] * xa[3] + xa[4] * xa[4] + xa[5] * xa[5] < 0.0025
                and xa[10] * xa[10] + xa[11] * xa[11] + xa[12] * xa[12] < 0.04):
            return worst, k + 1
    return worst, n_steps


#: the kernels of this module, compiled with the filter's step
KERNELS = ('torque_authority', '_face_push', '_escape', 'backup_law', 'backup_rollout')


def _kernels():
    """Return the filter's kernels (compiled when possible), which include these."""
    from .kernel import kernels
    return kernels()


class PredictiveBackup:
    """
    The backup chosen by prediction: the variant that keeps the vehicle inside.

    Several :class:`BackupController` variants (:data:`VARIANTS`: the gains
    of the attitude loop, the thrust floors of a turn-over, and whether it
    first turns the thrust away from a face it points at) are each
    flown from the current state by :func:`backup_rollout` (the filter's
    vehicle model, its rotors and lag, ``horizon_s`` ahead); the one whose
    predicted flight leaves the box least is used, the current one kept
    unless another leaves it by ``hysteresis_m`` less (so the command does
    not switch laws back and forth), and the first (the default law) when
    they tie (a choice flies the current variant first, and the others only
    when it leaves by more than ``hysteresis_m``: otherwise none could
    replace it). Re-chosen every ``every_steps`` calls while a recovery lasts
    (:meth:`restart` at its start). A box fence only: the rollouts know
    the box's reference, not a polygon's or an obstacle's.
    """

    #: (turn_gain_rps, authority_floor, inverted_floor, authority_margin,
    #: escape_gain) of the variants, all with the default law's attitude
    #: gain near level:
    #: the default law first; then turn-overs at 35 or 25 rad/s per rad
    #: beyond 30 deg that plan their stop on 0.8 of the angular
    #: acceleration the rotors make, with the thrust floor at 0.5, 0.25 or
    #: 0.05 x hover and the inverted floor at a quarter or a tenth of it (an
    #: inverted vehicle near a face pushes itself out with the hover thrust,
    #: one near the floor falls with too little). Chosen by
    #: ``bench/recovery_variants.py`` (a greedy choice among 160 laws by the
    #: excursion predicted from the starts that left the box in the
    #: campaigns of seeds 1 and 7, among the laws that pass
    #: test/test_recovery_stability.py's checks); then the same four with
    #: the escape (gain 3, range 1 m: the thrust turned away first from a
    #: wall or the floor it points at, :func:`_escape`), from the starts
    #: the four alone lost on seeds 1, 13 and 29 (docs/falsification.md)
    VARIANTS = ((7.5, 0.5, 1.0, 0.5, 0.0), (35.0, 0.5, 0.25, 0.8, 0.0),
                (35.0, 0.25, 0.1, 0.8, 0.0), (25.0, 0.05, 0.25, 0.8, 0.0),
                (7.5, 0.5, 1.0, 0.5, 3.0), (35.0, 0.5, 0.25, 0.8, 3.0),
                (35.0, 0.25, 0.1, 0.8, 3.0), (25.0, 0.05, 0.25, 0.8, 3.0))

    def __init__(self, vehicle, box, control_period_s=0.005, horizon_s=1.5,
                 physics_dt_s=0.001, every_steps=10, hysteresis_m=1e-3):
        """Build the variants for ``vehicle`` in ``box`` (the filter's)."""
        self.variants = [self.law(vehicle, box, v) for v in self.VARIANTS]
        self.vehicle = vehicle
        self.rotors = RotorInputSet(vehicle)
        n_sub = max(1, int(round(control_period_s / physics_dt_s)))
        act = make_actuator('rotors', vehicle, physics_dt_s)
        self._act = act
        self._powers = np.ascontiguousarray(act.decay_powers(n_sub), dtype=float)
        self._lagged = act.decay != 0.0
        self._mp_rotors = np.array(rotor_params(physics_dt_s, vehicle, act), dtype=float)
        self._mp_hold = np.array(hold_params(physics_dt_s, vehicle), dtype=float)
        self._rp = self.rotors.mixer_params(vehicle.u_min, vehicle.u_max)
        self._n = max(1, int(round(horizon_s / control_period_s)))
        self._lo = np.array(box.min_m, dtype=float)
        self._hi = np.array(box.max_m, dtype=float)
        self.every_steps = int(every_steps)
        self.hysteresis_m = float(hysteresis_m)
        self.choice = 0
        self._since = self.every_steps
        #: the predicted worst distance out of each variant at the last choice,
        #: m (NaN: not flown, the current one staying within hysteresis_m)
        self.predicted_m = [math.nan] * len(self.variants)
        #: how many choices (rounds of rollouts) were made
        self.choices = 0
        self._force = np.zeros(3)
        self._first = np.zeros(4)

    @staticmethod
    def law(vehicle, box, variant):
        """Return the :class:`BackupController` of one entry of :data:`VARIANTS`."""
        turn, floor, inverted, eta, escape = variant
        return BackupController(vehicle, box, turn_gain_rps=turn, authority_floor=floor,
                                inverted_floor=inverted, authority_margin=eta,
                                escape_gain=escape)

    def restart(self):
        """Choose again, from the default law, on the next call (a recovery begins)."""
        self._since = self.every_steps
        self.choice = 0

    def predict(self, x, last_command, force_n=None, rotors=True, first=None,
                until_m=None, variants=None):
        """
        Return the predicted worst distance out (m) of each variant from x.

        ``first`` (4,): fly this command for the first control period, then
        each variant. ``until_m``: stop at the first variant predicted to
        leave by no more than this (the list is then shorter). ``variants``:
        the indices to fly, in that order (default: all); the list follows it.
        """
        x = np.ascontiguousarray(x, dtype=float)
        f0 = np.clip(self.rotors.thrusts(last_command), self.rotors.f_min,
                     self.rotors.f_max)
        has_force = force_n is not None
        if has_force:
            self._force[:] = force_n
        has_first = first is not None
        if has_first:
            self._first[:] = first
        k = _kernels()
        mp = self._mp_rotors if rotors else self._mp_hold
        out = []
        for i in range(len(self.variants)) if variants is None else variants:
            ctl = self.variants[i]
            worst, _ = k.backup_rollout(x, f0, self._force, has_force, ctl._bp,
                                        self._rp, mp, self._powers, self._lagged,
                                        rotors, self._n, self._lo, self._hi,
                                        self._first, has_first)
            out.append(worst)
            if until_m is not None and worst <= until_m:
                break
        return out

    def __call__(self, x, last_command, force_n=None, rotors=True):
        """Return the chosen variant's command (4,) at x; choose first if due."""
        if self._since >= self.every_steps:
            cur = self.choice
            pred = [math.nan] * len(self.variants)
            pred[cur] = self.predict(x, last_command, force_n, rotors, variants=(cur,))[0]
            if pred[cur] > self.hysteresis_m:
                # another variant may leave by hysteresis_m less: fly them
                # (a prediction is >= 0, so none can when the current one
                # stays within it: the usual case, one rollout, not all)
                others = [i for i in range(len(pred)) if i != cur]
                for i, p in zip(others, self.predict(x, last_command, force_n, rotors,
                                                     variants=others)):
                    pred[i] = p
                best = min(range(len(pred)), key=lambda i: (pred[i], i))
                if pred[best] < pred[cur] - self.hysteresis_m:
                    self.choice = best
            self.predicted_m = pred
            self.choices += 1
            self._since = 0
        self._since += 1
        return self.variants[self.choice](0.0, x, force_n)

    @property
    def last_floor_n(self):
        """Return the thrust floor of the chosen variant's last call, N."""
        return self.variants[self.choice].last_floor_n
