r"""
Barriers beyond the box: a body-rate barrier and a flip gate (rotor-aware).

Body-rate barrier
-----------------
For the body axes i in {x, y}::

    h_i(x) = omega_max^2 - omega_i^2,
    dh_i/dt = -2 omega_i (tau_i - g_i) / J_i,   g = omega_B x J omega_B

(Euler's equation, ``J omega_B' = tau - omega_B x J omega_B``), so h_i has
relative degree 1 in tau and its CBF condition ``dh_i/dt + alpha h_i >= 0``
is, for omega_i != 0, a bound on tau_i alone::

    omega_i > 0:  tau_i <= b_i,    omega_i < 0:  tau_i >= b_i,
    b_i = g_i + alpha h_i J_i / (2 omega_i)

(omega_i = 0: h_i = omega_max^2 > 0 and the condition holds for every
tau_i). Multiplying the condition by f_T >= 0 makes it affine in the
filter's lifted variables ``(f_T, w = f_T tau)``: ``f_T lo_i <= w_i <= f_T
hi_i``, the same form as the torque box, so the filter enforces the rate
barrier by tightening the torque box of the step, exactly, without a new
QP row. At ``f_T = 0`` w no longer determines tau; no box row depends on tau
there (with rotors, f_T = 0 means tau = 0).

The bound is exact on the true dynamics (Euler's equation has no
approximation). The set ``|omega_i| <= omega_max`` is controlled invariant
on its own when the torque ``tau_i = g_i`` can be made: with the paper's
input box whenever ``|g_i| <= tau_max,i``; with rotors (a '+' frame: ``|tau_x|
+ |tau_y| <= L f_T`` for f_T up to one rotor's range) when a thrust of at
least ``(|g_x| + |g_y|) / L`` is allowed. At f_T = 0 (rotors off, tau = 0)
the condition holds exactly when ``alpha h_i >= -2 omega_i g_i / J_i``: a
planar roll (omega_z = 0, one of omega_x, omega_y zero, so g_x = g_y = 0)
never needs thrust to keep its rate, while yaw-pumped gyroscopic torque
does. tau_z does not enter: it is left to the nominal.

Flip gate
---------
:class:`FlipGate`: the tilt stays below a small guard unless a backup flip
*that the rotors can fly* would end with every z_min, x and y row of free
flight (u = 0, which rotors make with every rotor at zero) met along the
way. Torque needs thrust (``|tau| <~ L f_T``), so the backup spins up with
the least thrust that makes its torque, only while the tilt is below 90 deg
(that thrust never pushes down), and then coasts with the rotors off; its
budget counts that thrust as a worst-case horizontal push and ignores its
lift. See the class docstring for the rows, and docs/barrel_roll.md for
what is proven and what is only observed.
"""

import math

from .barriers import ecbf_coefficients
from .rotor_set import RotorInputSet


class BodyRateBarrier:
    """
    The barrier ``h_i = omega_max^2 - omega_i^2`` on body x and y.

    Built once from the limit, the gain alpha and a VehicleParams; the
    filter calls :meth:`torque_bounds` on every step (plain floats).
    """

    def __init__(self, omega_max, alpha, vehicle):
        """Keep omega_max (rad/s, > 0), alpha (1/s, > 0) and the inertia."""
        self.omega_max = float(omega_max)
        self.alpha = float(alpha)
        self._w2 = self.omega_max * self.omega_max
        self._j = tuple(vehicle.inertia_kgm2)

    def _terms(self, x):
        """Return ((omega_x, g_x, J_x), (omega_y, g_y, J_y)) at state x."""
        p, q, r = float(x[10]), float(x[11]), float(x[12])
        jx, jy, jz = self._j
        # g = omega x J omega, body frame
        return ((p, q * r * (jz - jy), jx), (q, r * p * (jx - jz), jy))

    def values(self, x):
        """Return (h_x, h_y) at state x (13,), rad^2/s^2."""
        p, q = float(x[10]), float(x[11])
        return (self._w2 - p * p, self._w2 - q * q)

    def conditions(self, x, u):
        """Return dh_i/dt + alpha h_i (i = x, y) at x and u (4,), rad^2/s^3."""
        out = []
        for (w, g, j), tau in zip(self._terms(x), (float(u[1]), float(u[2]))):
            h = self._w2 - w * w
            out.append(-2.0 * w * (tau - g) / j + self.alpha * h)
        return tuple(out)

    def torque_bounds(self, x):
        """
        Bounds the condition puts on (tau_x, tau_y) at state x, N m.

        Returns ``(lo_x, hi_x, lo_y, hi_y)``, infinite where the condition
        does not bound that side; the condition holds for tau_i exactly when
        ``lo_i <= tau_i <= hi_i``.
        """
        out = []
        alpha, w2 = self.alpha, self._w2
        for w, g, j in self._terms(x):
            if w > 0.0:
                out += [-math.inf, g + alpha * (w2 - w * w) * j / (2.0 * w)]
            elif w < 0.0:
                out += [g + alpha * (w2 - w * w) * j / (2.0 * w), math.inf]
            else:
                out += [-math.inf, math.inf]
        return tuple(out)

    @staticmethod
    def empty_axes(bounds, limits):
        """
        Return (x, y): True where the bounds leave no torque in the box.

        ``bounds`` as :meth:`torque_bounds` returns them, ``limits`` the
        input box (lo, hi), tuples of 4. Where an axis is empty no torque
        in the box meets the barrier's condition.
        """
        lo, hi = limits
        return tuple(max(lo[i], bounds[2 * i - 2]) > min(hi[i], bounds[2 * i - 1])
                     for i in (1, 2))

    def torque_box(self, x, limits):
        """
        Intersect the input box ``limits`` (lo, hi) with the bounds at x.

        Returns ``((lo, hi), bounds)``: the input box of the step, tuples of
        4, and :meth:`torque_bounds`. Where the bounds leave no torque in
        the box (the rate is beyond what the torque can bring back at rate
        alpha), the box end closest to them is used and the step cannot be
        verified.
        """
        lo, hi = limits
        bounds = self.torque_bounds(x)
        t_lo = list(lo)
        t_hi = list(hi)
        for i, empty in zip((1, 2), self.empty_axes(bounds, limits)):
            b_lo, b_hi = bounds[2 * i - 2], bounds[2 * i - 1]
            if empty:
                t_lo[i] = t_hi[i] = hi[i] if b_lo > hi[i] else lo[i]
            else:
                t_lo[i] = max(lo[i], b_lo)
                t_hi[i] = min(hi[i], b_hi)
        return (tuple(t_lo), tuple(t_hi)), bounds


def spin_up_thrust(vehicle, accel):
    """
    Least thrust (N) that lets the rotors spin the vehicle up at ``accel``.

    For a roll axis n (unit, body x-y plane) the spin-up's torque is
    ``tau = accel (J_x n_x, J_y n_y)`` (the gyroscopic torque is not
    counted); the least collective thrust f_T for which ``(f_T, tau)``
    admits a tau_z with every rotor in range is the largest lower bound the
    projected rotor rows (:class:`.rotor_set.RotorInputSet`) put on f_T.
    Each bound is affine in tau, so its largest value over the axes is
    closed-form; the result is the largest over the axes and the rows
    (``J_y accel / L`` for a pitch roll of a '+' frame, ``accel sqrt(J_x^2
    + J_y^2) / L`` over all axes).

    Raises
    ------
    ValueError
        Naming ``flip_commit_accel_rps2``, when for some axis no thrust
        makes that torque (the rotors or the torque box are too weak).

    """
    rs = RotorInputSet(vehicle)
    jx, jy = (float(v) for v in vehicle.inertia_kgm2[:2])
    accel = float(accel)
    best = 4.0 * rs.f_min
    for (g0, gx, gy), c in zip(rs.proj_g.tolist(), rs.proj_c.tolist()):
        if g0 < 0.0:          # g0 f + g . tau <= c:  f >= (g . tau - c) / -g0
            best = max(best, (accel * math.hypot(gx * jx, gy * jy) - c) / -g0)
    tau_max = min(-vehicle.u_min[1], vehicle.u_max[1], -vehicle.u_min[2],
                  vehicle.u_max[2])
    ok = accel * max(jx, jy) <= tau_max and best <= vehicle.u_max[0]
    for k in range(360):      # and each axis's torque is made at some f_T
        phi = math.radians(k)
        tx, ty = accel * jx * math.cos(phi), accel * jy * math.sin(phi)
        need = max([4.0 * rs.f_min] + [(gx * tx + gy * ty - c) / -g0
                                       for (g0, gx, gy), c in
                                       zip(rs.proj_g.tolist(),
                                           rs.proj_c.tolist()) if g0 < 0.0])
        ok = ok and all(g0 * need + gx * tx + gy * ty <= c + 1e-9
                        for (g0, gx, gy), c in zip(rs.proj_g.tolist(),
                                                   rs.proj_c.tolist()))
    if not ok:
        raise ValueError(
            f'flip_commit_accel_rps2: the rotors cannot spin the vehicle up '
            f'at {accel!r} rad/s^2 about every body axis (torque box '
            f'{tau_max!r} N m, rotors 0..{rs.f_max!r} N)')
    return best


class FlipGate:
    r"""
    Recoverability of a flip: a small-tilt brake, or a committed flip.

    Phase. theta is the tilt (angle between z_B and world z), r = |(omega_x,
    omega_y)| the body rate that can tilt the vehicle, and psi the tilt
    measured along the motion: ``psi = theta`` while the tilt grows,
    ``psi = -theta`` while it shrinks faster than ``DEADBAND`` (so psi runs
    from -pi to pi through a roll, and ``u = d psi / dt = sigma theta'``
    with ``|u| <= r``).

    Two barriers; the vehicle must satisfy one of them (max composition)::

        brake:  h_b = theta_g - psi - max(u + eps, 0)^2 / (2 a)       (rad)
        flip:   h_f = min_j B_j                                        (m)

    * h_b >= 0: braking the tilt at a stops it before the guard tilt
      theta_g (small: thrust still holds altitude and position). Only the
      tilting part of the rate counts, so turning back upright is always
      allowed. Its condition is affine in tau alone; with rotors the torque
      needs thrust, ``|tau| <~ L f_T`` on a '+' frame, so braking at a takes
      at least ``J a / L`` of thrust. eps (``RATE_MARGIN``) is the rate one
      control period of full torque can add before the next command: with
      it the torque keeps a term in the condition even at rest on the guard
      (the tilt has relative degree 2, so without it a held vehicle would
      creep past the guard by about one step of nominal torque each
      sample).
    * h_f: the box rows of free flight (u = 0: no thrust, hence with rotors
      no torque either), scaled to metres, evaluated along a worst case of
      a *backup flip* that rotors can fly, and minimised over it (below).

    The backup flip (rotor-realizable)
    ----------------------------------
    From the state (psi, r) the backup turns psi on to the exit ``2 pi -
    theta_e`` (the tilt back to theta_e on the far side) in two phases:

    1. *spin-up*, only while the tilt stays below ``SPIN_UP_TILT`` = 90 deg
      (psi in (-pi/2, pi/2)) and ``r < omega_c``: the rate is raised at a_c
      about its own axis, ``omega' = a_c omega / r``, with the least thrust
      that makes that torque, at most ``f_a`` (:func:`spin_up_thrust`:
      ``J_y a_c / L`` for a pitch roll of a '+' frame; the largest over the
      roll axes is used). Below 90 deg of tilt this thrust never pushes
      down;
    2. *coast*: every rotor at zero (f_T = 0, tau = 0), the rate held.

    It lasts ``T`` (:meth:`backup_time`), of which ``T_a`` is the spin-up;
    T is time-consistent (``dT/dt = -1`` and ``dT_a/dt = -1`` or 0 along
    the backup, planar roll).

    The rows B_j bound the free-flight rows along it from below:

    * z_min (k = 2, 3, 4): the ballistic rows (the spin-up's thrust
      ignored, which only lifts the vehicle) at t = 0 and at t = T; they are
      concave in t, so these two bound them on [0, T];
    * x and y, each face (k = 2, 3, 4): the spin-up's thrust counted as a
      push of ``f_a / m`` towards the face during [0, T_a] (its true
      horizontal part is smaller), at t = 0, T_a and T; the bound is
      concave on [0, T_a] and linear on [T_a, T], so these three bound it.

    The z_max rows are not in the budget. So h_f >= 0 means: flying the
    backup from here, the z_min, x and y rows of free flight hold at every
    instant until the exit, i.e. u = 0 (which rotors can make) would meet
    them. Along the backup every B_j is nondecreasing (the worst case only
    becomes less pessimistic as the spin-up is used up), so the backup
    input meets the condition ``dh_f/dt + alpha_f h_f >= 0`` whenever
    h_f >= 0 (planar roll, gyroscopic torque not counted in f_a).

    Hand-overs keep the composite nonnegative: h_b >= 0 needs psi <=
    theta_g, so the vehicle passes the guard only on the flip branch
    (h_f >= 0); at the exit (psi = -theta_e) the brake takes over with
    ``h_b >= theta_g + theta_e - (omega_max + eps)^2 / (2 a) > 0``
    (checked at configuration). The filter enforces the branch with the
    larger value (h_b scaled by ``LENGTH`` m/rad) and, of the flip rows,
    the smallest; a jump of psi from -theta to +theta (the tilt turning
    round while above the guard) is the one transition this does not
    cover, and the time-consistency of T is exact only for a planar roll
    (``u = r``): a rotation with an azimuthal part spends budget faster,
    which the alpha_f h_f margin has to absorb.

    The rows are the exact derivatives of these functions along the true
    dynamics, in plain floats.
    """

    #: m/rad: h_b is compared with h_f (m) as LENGTH * h_b
    LENGTH = 0.1
    #: below this body rate (rad/s) d r / dt has no direction
    R_MIN = 1e-6
    #: below this sin(theta) the tilt rate is not formed (upright/inverted)
    SIN_MIN = 1e-6
    #: the tilt counts as shrinking (psi = -theta) only when it shrinks
    #: faster than this (rad/s): a vehicle held at the guard must not flip
    #: branch on every small oscillation
    DEADBAND = 0.5
    #: eps of the brake (rad/s): 100 rad/s^2 of torque over a 5 ms period
    RATE_MARGIN = 0.5
    #: the backup spins up only while the tilt is below this (rad): its
    #: thrust never pushes down
    SPIN_UP_TILT = 0.5 * math.pi
    #: a backup longer than this (s) is not formed (T is held there)
    T_MAX = 10.0

    def __init__(self, guard_tilt_rad, exit_tilt_rad, commit_rate,
                 commit_accel, brake_decel, gains, vehicle, box, gains_ecbf):
        """
        Keep the parameters; precompute the box rows' coefficients.

        Raises ValueError (naming ``flip_commit_accel_rps2``) when the rotors
        of ``vehicle`` cannot make the spin-up's torque.
        """
        self.theta_g = float(guard_tilt_rad)
        self.theta_e = float(exit_tilt_rad)
        self.w_c = float(commit_rate)
        self.a_c = float(commit_accel)
        self.a = float(brake_decel)
        self.alpha_b, self.alpha_f = (float(v) for v in gains)
        self._j = tuple(vehicle.inertia_kgm2)
        self._m_inv = 1.0 / vehicle.mass_kg
        self._g = vehicle.gravity_mps2
        #: the backup's spin-up thrust, at most (N)
        self.f_a = spin_up_thrust(vehicle, self.a_c)
        self._fa_m = self.f_a * self._m_inv
        self._lo = tuple(float(v) for v in box.min_m)
        self._hi = tuple(float(v) for v in box.max_m)
        #: per axis, (Gamma_k0, Gamma_k1, Gamma_k2) / Q_k for k = 2, 3, 4
        self._rows = []
        for p in gains_ecbf.per_axis():
            gam, q = ecbf_coefficients(p)
            self._rows.append(tuple((float(gam[k, 0] / q[k]),
                                     float(gam[k, 1] / q[k]),
                                     float(gam[k, 2] / q[k]))
                                    for k in (2, 3, 4)))

    # -- state quantities ---------------------------------------------------
    def attitude(self, x):
        """
        Tilt quantities at state x.

        Returns a tuple ``(psi, sigma, theta_dot, sin_t, s, s_dot, S, rate)``
        with sigma = +1 on the growing branch, -1 on the shrinking one,
        ``s = cos(theta)``, and ``S = (S_x, S_y, S_0)`` such that
        ``s'' = S_x tau_x + S_y tau_y + S_0``.
        """
        qx, qy, qz, qw, p, q, r = (float(v) for v in x[6:13])
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        s = 1.0 - 2.0 * (qx * qx + qy * qy)
        sin_t = math.sqrt(r20 * r20 + r21 * r21)
        theta = math.atan2(sin_t, s)
        s_dot = r20 * q - r21 * p          # d/dt of z_B . e_z
        rate = math.sqrt(p * p + q * q)
        if sin_t > self.SIN_MIN:
            theta_dot = -s_dot / sin_t
        else:          # upright: every rate tilts; inverted: every untilts
            theta_dot = rate if s > 0.0 else -rate
        sigma = -1.0 if theta_dot < -self.DEADBAND else 1.0
        jx, jy, jz = self._j
        gx = q * r * (jz - jy)             # omega x J omega, body x and y
        gy = r * p * (jx - jz)
        s_x = -r21 / jx
        s_y = r20 / jy
        s_0 = (r * (r21 * q + r20 * p) - s * (p * p + q * q)
               - s_x * gx - s_y * gy)
        return (sigma * theta, sigma, theta_dot, sin_t, s, s_dot,
                (s_x, s_y, s_0), rate)

    def exit_angle(self, psi):
        """Return Delta, the phase (rad) the backup still has to turn."""
        if psi > -self.theta_e:
            return 2.0 * math.pi - self.theta_e - psi
        return -self.theta_e - psi

    def spin_room(self, psi, delta):
        """
        Return the phase (rad) over which the backup may still spin up.

        The part of the remaining turn ``delta`` with the tilt below
        ``SPIN_UP_TILT``: ``min(SPIN_UP_TILT - psi, delta)`` for psi in
        (-pi/2, SPIN_UP_TILT), else 0 (the tilt must first pass 90 deg).
        Along the motion it falls like delta (``d/dt = -u``).
        """
        if -0.5 * math.pi < psi < self.SPIN_UP_TILT:
            return min(self.SPIN_UP_TILT - psi, delta)
        return 0.0

    def backup_time(self, delta, room, rate):
        """
        Return the backup's times and their slopes.

        Parameters
        ----------
        delta : float
            Phase still to turn, rad.
        room : float
            Phase over which it may spin up (:meth:`spin_room`), rad,
            ``<= delta``.
        rate : float
            Body rate r, rad/s.

        Returns
        -------
        tuple
            ``(T, T_d, T_s, T_r, T_a, Ta_s, Ta_r)``: the duration T (s) and
            its partial derivatives by delta, room and r, then the spin-up's
            duration T_a and its derivatives by room and r. Along the
            backup ``dT/dt = -1``.

        """
        if delta <= 0.0:
            return (0.0,) * 7
        wc, ac = self.w_c, self.a_c
        if rate >= wc or room <= 0.0:           # coast at the held rate
            if rate * self.T_MAX <= delta:
                return (self.T_MAX,) + (0.0,) * 6
            return (delta / rate, 1.0 / rate, 0.0, -delta / (rate * rate),
                    0.0, 0.0, 0.0)
        d1 = (wc * wc - rate * rate) / (2.0 * ac)
        if d1 <= room:                          # spin up to omega_c, coast
            t_a = (wc - rate) / ac
            return (t_a + (delta - d1) / wc, 1.0 / wc, 0.0,
                    (rate / wc - 1.0) / ac, t_a, 0.0, -1.0 / ac)
        # spin up over the whole room (to w_a < omega_c), then coast
        w_a = math.sqrt(rate * rate + 2.0 * ac * room)
        t_a = (w_a - rate) / ac
        rest = delta - room
        w3 = w_a * w_a * w_a
        ta_r = (rate / w_a - 1.0) / ac
        return (t_a + rest / w_a, 1.0 / w_a, -rest * ac / w3,
                ta_r - rest * rate / w3, t_a, 1.0 / w_a, ta_r)

    def _times(self, psi, rate):
        delta = self.exit_angle(psi)
        return self.backup_time(delta, self.spin_room(psi, delta), rate)

    def brake_value(self, x):
        """Return h_b (rad) at state x."""
        psi, sigma, theta_dot = self.attitude(x)[0:3]
        u = max(sigma * theta_dot + self.RATE_MARGIN, 0.0)
        return self.theta_g - psi - u * u / (2.0 * self.a)

    def budget(self, x, t_rem, t_spin):
        """
        Return the rows B_j (m) for a backup of T = t_rem, T_a = t_spin (s).

        A list of ``(B, drift, c_f, B_T, B_Ta)``: along the true dynamics
        ``dB/dt = drift + c_f f_T + B_T dT/dt + B_Ta dT_a/dt`` exactly
        (drift: the motion of position and velocity without thrust; c_f:
        per newton of thrust now; B_T, B_Ta: partial derivatives by T and
        T_a).
        """
        qx, qy, qz, qw = (float(v) for v in x[6:10])
        zb = (2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx),
              1.0 - 2.0 * (qx * qx + qy * qy))
        g = self._g
        m_inv = self._m_inv
        fa = self._fa_m
        tt, ta = t_rem, t_spin
        dv = fa * ta                       # worst push of the spin-up, m/s
        out = []
        for axis in range(3):
            pos, vel = float(x[axis]), float(x[3 + axis])
            acc_f = zb[axis] * m_inv           # d(vel)/dt per newton
            lo, hi = self._lo[axis], self._hi[axis]
            if axis == 2:                      # z_min, ballistic, at 0 and T
                h0 = pos - lo
                he = h0 + vel * tt - 0.5 * g * tt * tt
                hde = vel - g * tt
                for g0, g1, g2 in self._rows[2]:
                    out.append((g0 * h0 + g1 * vel - g2 * g,
                                g0 * vel - g1 * g, g1 * acc_f, 0.0, 0.0))
                    out.append((g0 * he + g1 * hde - g2 * g,
                                g0 * vel - (g0 * tt + g1) * g,
                                (g0 * tt + g1) * acc_f,
                                g0 * hde - g1 * g, 0.0))
                continue
            for sign, h0 in ((1.0, pos - lo), (-1.0, hi - pos)):
                hd = sign * vel
                cf = sign * acc_f
                for g0, g1, _ in self._rows[axis]:
                    drift = g0 * hd
                    out.append((g0 * h0 + g1 * hd, drift, g1 * cf, 0.0, 0.0))
                    out.append((g0 * (h0 + hd * ta - 0.5 * fa * ta * ta)
                                + g1 * (hd - dv), drift, (g0 * ta + g1) * cf,
                                0.0, g0 * (hd - dv) - g1 * fa))
                    out.append((g0 * (h0 + hd * tt - dv * (tt - 0.5 * ta))
                                + g1 * (hd - dv), drift, (g0 * tt + g1) * cf,
                                g0 * (hd - dv), -g0 * fa * (tt - ta) - g1 * fa))
        return out

    def budget_values(self, x):
        """Return the B_j (m) at state x."""
        psi, _, _, _, _, _, _, rate = self.attitude(x)
        times = self._times(psi, rate)
        return [b[0] for b in self.budget(x, times[0], times[4])]

    def value(self, x):
        """Return the composite value max(LENGTH * h_b, h_f) (m)."""
        return max(self.LENGTH * self.brake_value(x),
                   min(self.budget_values(x)))

    # -- rows -----------------------------------------------------------------
    def rows(self, x, scaled=True):
        """
        Return the condition of the active branch at state x.

        Returns ``(branch, row)`` with branch 'brake' or 'flip' and
        ``row = (c0, c_f, c_x, c_y)``, meaning
        ``c0 + c_f f_T + c_x tau_x + c_y tau_y >= 0``: the branch's
        ``dh/dt + alpha h``, exact, scaled to be a torque (N m): the brake
        row by ``a J_y / omega_c``, the flip row by the length of its torque
        gradient (when it has one). ``scaled=False``: in the barrier's own
        units (rad/s for the brake, m/s for the flip).
        """
        att = self.attitude(x)
        psi, sigma, theta_dot, sin_t, s, s_dot, (s_x, s_y, s_0), rate = att
        p, q, r = float(x[10]), float(x[11]), float(x[12])
        jx, jy, jz = self._j
        u = sigma * theta_dot                  # d psi / dt on the branch
        up = max(u + self.RATE_MARGIN, 0.0)
        h_b = self.theta_g - psi - up * up / (2.0 * self.a)
        t_rem, t_d, t_s, t_r, t_a, ta_s, ta_r = self._times(psi, rate)
        rows = self.budget(x, t_rem, t_a)
        i_min = min(range(len(rows)), key=lambda i: rows[i][0])
        h_f, drift, c_f, b_t, b_ta = rows[i_min]
        if self.LENGTH * h_b >= h_f:
            row = self._brake_row(h_b, sigma, up, sin_t, s, s_dot, s_x, s_y,
                                  s_0)
            if not scaled:
                k = self.w_c / (self._j[1] * self.a)
                row = tuple(k * v for v in row)
            return 'brake', row
        # r' = ex tau_x + ey tau_y - g_r;  T' = -(T_d + T_s) u + T_r r'
        # (delta and the spin room both fall at u);  T_a' likewise
        if rate > self.R_MIN:
            ex, ey = p / (jx * rate), q / (jy * rate)
            g_r = (p * q * r * (jz - jy) / jx + q * r * p * (jx - jz) / jy) / rate
        else:
            ex = ey = g_r = 0.0
        k_r = b_t * t_r + b_ta * ta_r
        c0 = (drift - (b_t * (t_d + t_s) + b_ta * ta_s) * u - k_r * g_r
              + self.alpha_f * h_f)
        c_x, c_y = k_r * ex, k_r * ey
        norm = math.hypot(c_x, c_y)
        k = 1.0 / norm if scaled and norm > 1e-9 else 1.0
        return 'flip', (k * c0, k * c_f, k * c_x, k * c_y)

    def _brake_row(self, h_b, sigma, up, sin_t, s, s_dot, s_x, s_y, s_0):
        # theta'' = -s''/sin - s_dot^2 s / sin^3 ;  psi'' = sigma theta''
        # h_b' = -sigma theta' - (up / a) sigma theta''
        theta_dot = -s_dot / sin_t if sin_t > self.SIN_MIN else 0.0
        c0 = -sigma * theta_dot + self.alpha_b * h_b
        c_x = c_y = 0.0
        if up > 0.0 and sin_t > self.SIN_MIN:
            k = up * sigma / (self.a * sin_t)
            c0 += k * (s_0 + s_dot * s_dot * s / (sin_t * sin_t))
            c_x = k * s_x
            c_y = k * s_y
        scale = self._j[1] * self.a / self.w_c   # rad/s -> N m
        return (scale * c0, 0.0, scale * c_x, scale * c_y)

    def condition(self, x, u):
        """Return the active branch's ``dh/dt + alpha h`` at x and u (4,)."""
        _, (c0, c_f, c_x, c_y) = self.rows(x)
        return c0 + c_f * float(u[0]) + c_x * float(u[1]) + c_y * float(u[2])
