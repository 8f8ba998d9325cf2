r"""
The rotor input set: the commands four fixed-pitch rotors can make.

With the allocation ``u = A f`` of :mod:`.vehicle` (eq. 3) the rotor thrusts
of a command ``u = [f_T, tau]`` are ``f = A^-1 u``; write row i of ``A^-1``
as ``f_i = alpha_i f_T + beta_i . tau`` (``alpha_i`` N/N, ``beta_i`` (3,)
1/m). The command is realizable when every ``f_min <= f_i <= f_max``.

In the filter's lifted variables
--------------------------------
The filter works in ``(f_T, w)`` with ``w = f_T tau`` (every CBF row is
affine in them, see :mod:`.filter`). Multiplying a rotor bound by
``f_T >= 0`` gives, exactly::

    f_min f_T  <=  alpha_i f_T^2 + beta_i . w  <=  f_max f_T

Both sides are quadratic in f_T. For ``alpha_i > 0`` (every rotor carries a
share of the thrust: the centre of mass lies inside the rotors' hull) the
upper bound is a convex set (a convex function below a linear one), the
lower bound is not. Both are replaced by *sufficient* affine rows, valid for
f_T in a region ``[s_lo, s_hi]`` that the QP's thrust is restricted to:

* upper: ``f_T^2 <= (s_lo + s_hi) f_T - s_lo s_hi`` on the region (the
  secant of a convex function lies above it), so
  ``alpha_i ((s_lo + s_hi) f_T - s_lo s_hi) + beta_i . w <= f_max f_T``
  implies the true upper bound;
* lower: ``f_T^2 >= 2 t f_T - t^2`` for every f_T (the tangent at t lies
  below), so ``alpha_i (2 t f_T - t^2) + beta_i . w >= f_min f_T`` implies
  the true lower bound.

(For ``alpha_i < 0`` the roles of secant and tangent swap; ``alpha_i = 0``
is exact.) Every point meeting these rows is realizable; the rows lose
``alpha_i (f_T - s_lo)(s_hi - f_T) / f_T`` N of rotor thrust (secant) and
``alpha_i (f_T - t)^2 / f_T`` (tangent), both zero at the point the filter
refines them around. At ``f_T = 0`` the rows force ``w = 0``: with
``f_min = 0`` a quadrotor at zero thrust has no torque either.

The yaw torque is the first to give up, exactly: tau_z enters no CBF row,
so the filter solves for ``(f_T, tau_x, tau_y)`` on the *projection* of the
rotor set onto them (tau_z eliminated by Fourier-Motzkin: every pair of a
lower and an upper bound on tau_z gives one inequality in
``(f_T, tau_x, tau_y)``; for the '+' frame, ``f_i + f_j`` in
``[2 f_min, 2 f_max]`` for opposite-spinning pairs and ``|tau_x|, |tau_y| <=
L (f_max - f_min)``). Roll and pitch then get the rotors' whole authority,
and tau_z is the nominal's clipped into the interval the rotors leave it
(:meth:`RotorInputSet.yaw_interval`), which the projection makes non-empty.
This is a mixer with yaw priority last, as PX4's.
"""

import math

import numpy as np


class RotorInputSet:
    """
    The rotor set of one vehicle, in plain floats for the filter's hot path.

    Attributes
    ----------
    alpha : tuple of 4 floats
        Thrust share of each rotor, ``(A^-1)[i, 0]``.
    beta : tuple of 4 (3,) tuples
        ``(A^-1)[i, 1:4]``: rotor thrust per N m of body torque, 1/m.
    f_min, f_max : float
        Rotor thrust range, N.
    thrust_range : (float, float)
        Collective thrusts the rotors can make, ``(4 f_min, 4 f_max)``, N.

    """

    def __init__(self, vehicle):
        """Take the allocation and the rotor range of ``vehicle``."""
        inv = vehicle.allocation_inverse()
        self.vehicle = vehicle
        self.alpha = tuple(float(v) for v in inv[:, 0])
        self.beta = tuple(tuple(float(v) for v in row) for row in inv[:, 1:4])
        self._inv = inv
        self._a = vehicle.allocation_matrix()
        self.f_min = vehicle.rotor_thrust_min_n
        self.f_max = vehicle.rotor_thrust_max_n
        # f_T is the sum of the rotor thrusts (first row of A is ones)
        self.thrust_range = (4.0 * self.f_min, 4.0 * self.f_max)
        #: the projection onto (f_T, tau_x, tau_y): g[k] . (f, tx, ty) <= c[k]
        self.proj_g, self.proj_c = self._project(vehicle.u_min[3],
                                                 vehicle.u_max[3])
        #: number of projected rows
        self.rows = len(self.proj_c)
        self._rp = None

    def _project(self, tz_min, tz_max):
        """
        Eliminate tau_z from the rotor bounds (and its box) by Fourier-Motzkin.

        Returns ``(g (m, 3), c (m,))``: ``(f_T, tau_x, tau_y)`` admits a
        tau_z with every rotor in range exactly when ``g @ (f, tx, ty) <= c``.
        Trivial rows (no variable) are checked and dropped, duplicates
        removed.
        """
        ineq = []                     # (g (3,), h, c): g . x + h tz <= c
        for a, (bx, by, bz) in zip(self.alpha, self.beta):
            g = np.array((a, bx, by))
            ineq.append((g, bz, self.f_max))
            ineq.append((-g, -bz, -self.f_min))
        lo_z, hi_z = self.torque_extremes()
        if tz_max < hi_z[2]:
            ineq.append((np.zeros(3), 1.0, tz_max))
        if tz_min > lo_z[2]:
            ineq.append((np.zeros(3), -1.0, -tz_min))
        scale = max(abs(h) for _, h, _ in ineq)
        pos = [e for e in ineq if e[1] > 1e-12 * scale]
        neg = [e for e in ineq if e[1] < -1e-12 * scale]
        out = [(g, c) for g, h, c in ineq if abs(h) <= 1e-12 * scale]
        for gp, hp, cp in pos:
            for gn, hn, cn in neg:
                g = (-hn) * gp + hp * gn
                c = (-hn) * cp + hp * cn
                n = float(np.abs(g).max())
                if n <= 1e-12 * max(1.0, abs(c)):
                    if c < -1e-9:
                        raise ValueError('rotor_thrust_min_n: the rotors and '
                                         'the yaw torque box leave no command')
                    continue
                out.append((g / n, c / n))
        rows = []
        for g, c in out:
            if not any(np.allclose(g, g2, atol=1e-12) and abs(c - c2) <= 1e-12
                       for g2, c2 in rows):
                rows.append((g, c))
        return (np.array([g for g, _ in rows]),
                np.array([c for _, c in rows]))

    # -- checks -----------------------------------------------------------
    def thrusts(self, u):
        """Return the rotor thrusts A^-1 u (4,) of a command u (4,), N."""
        return self._inv @ np.asarray(u, dtype=float)

    def violation(self, u):
        """Largest rotor-thrust violation of u, N (0 when realizable)."""
        f0, tx, ty, tz = (float(v) for v in u)
        out = 0.0
        for a, (bx, by, bz) in zip(self.alpha, self.beta):
            fi = a * f0 + bx * tx + by * ty + bz * tz
            out = max(out, self.f_min - fi, fi - self.f_max)
        return out

    def saturate(self, u):
        """Return ``A clip(A^-1 u)``: what the rotors make of u (4,)."""
        f = np.clip(self._inv @ np.asarray(u, dtype=float), self.f_min,
                    self.f_max)
        return self._a @ f

    def torque_extremes(self):
        """
        Range of each body torque over the whole rotor set, N m.

        Returns ``(lo, hi)``, each (3,): the smallest and largest tau_i any
        realizable command has.
        """
        a = self._a[1:4]
        lo = np.minimum(a * self.f_min, a * self.f_max).sum(axis=1)
        hi = np.maximum(a * self.f_min, a * self.f_max).sum(axis=1)
        return lo, hi

    def implies_torque_box(self, u_min, u_max):
        """Tell whether every realizable command has tau in the box (u_min, u_max)."""
        lo, hi = self.torque_extremes()
        return bool((lo >= np.asarray(u_min[1:4]) - 1e-12).all()
                    and (hi <= np.asarray(u_max[1:4]) + 1e-12).all())

    def allocate(self, u, box_min=None, box_max=None, priority='thrust'):
        """
        Return a realizable command close to u (4,), by priorities.

        A mixer with priorities, as PX4's. ``priority='thrust'``: the
        thrust is clipped to what the rotors (and the box ``box_min``/
        ``box_max``, 4 each, optional) allow, then the roll and pitch
        torques are scaled down together until the projected rows hold at
        that thrust (direction kept). ``priority='attitude'`` (what a
        vehicle that must turn needs; PX4's desaturation): the roll and
        pitch torques are kept if any thrust in range makes them, and the
        thrust moves as little as that takes; otherwise they are scaled
        down to the largest fraction some thrust makes, at the thrust
        closest to the one asked. Either way the yaw torque is clipped last
        into the interval the rotors leave it.
        """
        if priority == 'attitude':
            rp = self.mixer_params(box_min, box_max)
            out = np.empty(4)
            _kernels().allocate_attitude(np.asarray(u, dtype=float), rp, out)
            return out
        u = np.asarray(u, dtype=float)
        f_lo, f_hi = self.thrust_range
        t_lo = np.full(3, -np.inf) if box_min is None else np.asarray(box_min[1:4])
        t_hi = np.full(3, np.inf) if box_max is None else np.asarray(box_max[1:4])
        if box_min is not None:
            f_lo = max(f_lo, box_min[0])
        if box_max is not None:
            f_hi = min(f_hi, box_max[0])
        f = min(max(float(u[0]), f_lo), f_hi)
        tx = min(max(float(u[1]), t_lo[0]), t_hi[0])
        ty = min(max(float(u[2]), t_lo[1]), t_hi[1])
        if priority != 'thrust':
            raise ValueError(f"allocate: priority must be 'thrust' or "
                             f"'attitude', got {priority!r}")
        scale = 1.0
        for (g0, gx, gy), c in zip(self.proj_g, self.proj_c):
            need = gx * tx + gy * ty
            room = c - g0 * f
            if need > room:
                scale = min(scale, max(room, 0.0) / need if need > 0.0 else 0.0)
        tx, ty = tx * scale, ty * scale
        z_lo, z_hi = self.yaw_interval(f, tx, ty)
        z_lo, z_hi = max(z_lo, t_lo[2]), min(z_hi, t_hi[2])
        tz = min(max(float(u[3]), z_lo), z_hi) if z_lo <= z_hi else 0.5 * (z_lo + z_hi)
        out = np.array((f, tx, ty, tz))
        if self.violation(out) > 0.0:          # rounding: the rotors' own clip
            out = self.saturate(out)
            # ... which may leave the box by as much (the command stays
            # within rounding, far below 1e-6 N, of the rotor set)
            if box_min is not None:
                out = np.maximum(out, box_min)
            if box_max is not None:
                out = np.minimum(out, box_max)
        return out

    def _thrust_window(self, s, tx, ty, f_lo, f_hi):
        """Return the thrusts (lo, hi) making (s tau_x, s tau_y); lo > hi: none."""
        rp = self._rp if self._rp is not None else self._pack()
        return _thrust_window(rp, s, tx, ty, f_lo, f_hi)

    def mixer_params(self, box_min=None, box_max=None):
        """
        Return the parameter vector ``rp`` of :func:`allocate_attitude`.

        The rotors (thrust shares, torque arms, range, allocation, the
        projected rows) and the box (4 each, optional) the command is
        clipped into.
        """
        rp = self._rp.copy() if self._rp is not None else self._pack()
        f_lo, f_hi = self.thrust_range
        if box_min is not None:
            rp[R_F_LO] = max(f_lo, box_min[0])
            rp[R_BOX_LO:R_BOX_LO + 4] = box_min
        if box_max is not None:
            rp[R_F_HI] = min(f_hi, box_max[0])
            rp[R_BOX_HI:R_BOX_HI + 4] = box_max
        return rp

    def _pack(self):
        rp = np.zeros(R_ROWS + 4 * self.rows)
        rp[R_F_LO], rp[R_F_HI] = self.thrust_range
        rp[R_BOX_LO:R_BOX_LO + 4] = -math.inf
        rp[R_BOX_HI:R_BOX_HI + 4] = math.inf
        rp[R_F_MIN] = self.f_min
        rp[R_F_MAX] = self.f_max
        rp[R_ALPHA:R_ALPHA + 4] = self.alpha
        rp[R_BETA:R_BETA + 12] = np.asarray(self.beta).reshape(12)
        rp[R_INV:R_INV + 16] = np.asarray(self._inv).reshape(16)
        rp[R_A:R_A + 16] = np.asarray(self._a).reshape(16)
        rp[R_NROWS] = self.rows
        rp[R_ROWS:] = np.concatenate([self.proj_g, self.proj_c[:, None]],
                                     axis=1).reshape(-1)
        self._rp = rp
        return rp.copy()

    # -- the filter's rows --------------------------------------------------
    def yaw_interval(self, f_t, tx, ty):
        """
        Return the tau_z (N m) that keep every rotor in range at (f_T, tau_x, tau_y).

        Returns ``(lo, hi)``; ``lo > hi`` when no tau_z does.
        """
        lo, hi = -math.inf, math.inf
        for a, (bx, by, bz) in zip(self.alpha, self.beta):
            base = a * f_t + bx * tx + by * ty
            if bz > 0.0:
                lo = max(lo, (self.f_min - base) / bz)
                hi = min(hi, (self.f_max - base) / bz)
            elif bz < 0.0:
                lo = max(lo, (self.f_max - base) / bz)
                hi = min(hi, (self.f_min - base) / bz)
            elif not self.f_min <= base <= self.f_max:
                return math.inf, -math.inf
        return lo, hi


#: the parameter vector of :func:`allocate_attitude` (``rp``): offsets
R_F_LO = 0         # thrust range of the command (rotors and box), N
R_F_HI = 1
R_BOX_LO = 2       # 4: the box the command is clipped into (-inf: none)
R_BOX_HI = 6       # 4
R_F_MIN = 10       # rotor thrust range, N
R_F_MAX = 11
R_ALPHA = 12       # 4: (A^-1)[i, 0]
R_BETA = 16        # 4 x 3: (A^-1)[i, 1:4]
R_INV = 28         # 16: A^-1, row-major
R_A = 44           # 16: A
R_NROWS = 60       # projected rows
R_ROWS = 61        # then 4 per row: g0, gx, gy, c


def _thrust_window(rp, s, tx, ty, f_lo, f_hi):
    """Return the thrusts (lo, hi) making (s tau_x, s tau_y); lo > hi: none."""
    lo = f_lo
    hi = f_hi
    for k in range(int(rp[R_NROWS])):
        i = R_ROWS + 4 * k
        g0 = rp[i]
        room = rp[i + 3] - s * (rp[i + 1] * tx + rp[i + 2] * ty)
        if g0 > 0.0:
            hi = min(hi, room / g0)
        elif g0 < 0.0:
            lo = max(lo, room / g0)
        elif room < 0.0:
            return math.inf, -math.inf
    return lo, hi


def _torque_fraction(rp, tx, ty, f_lo, f_hi):
    """
    Return (s, lo, hi): the largest s in [0, 1] some thrust makes s tau.

    The thrust window of ``s (tau_x, tau_y)`` is an intersection of
    half-lines affine in s, so the s that leave it non-empty form an
    interval containing 0 (zero torque at any thrust in range):
    bisection finds its end to 1e-9.
    """
    lo, hi = _thrust_window(rp, 1.0, tx, ty, f_lo, f_hi)
    if lo <= hi:
        return 1.0, lo, hi
    a = 0.0
    b = 1.0
    while b - a > 1e-9:
        mid = 0.5 * (a + b)
        lo, hi = _thrust_window(rp, mid, tx, ty, f_lo, f_hi)
        if lo <= hi:
            a = mid
        else:
            b = mid
    lo, hi = _thrust_window(rp, a, tx, ty, f_lo, f_hi)
    return a, lo, hi


def allocate_attitude(u, rp, out):
    """
    Write the realizable command nearest u (4,) with attitude first into out.

    :meth:`RotorInputSet.allocate` with ``priority='attitude'`` (PX4's
    desaturation): the roll and pitch torques are kept if any thrust in
    range makes them, the thrust moving as little as that takes; otherwise
    scaled down to the largest fraction some thrust makes, at the thrust
    closest to the one asked; the yaw torque clipped last into the
    interval the rotors leave it.
    """
    f_lo = rp[R_F_LO]
    f_hi = rp[R_F_HI]
    f = min(max(u[0], f_lo), f_hi)
    tx = min(max(u[1], rp[R_BOX_LO + 1]), rp[R_BOX_HI + 1])
    ty = min(max(u[2], rp[R_BOX_LO + 2]), rp[R_BOX_HI + 2])
    scale, lo, hi = _torque_fraction(rp, tx, ty, f_lo, f_hi)
    f = min(max(f, lo), hi)
    tx = tx * scale
    ty = ty * scale
    f_min = rp[R_F_MIN]
    f_max = rp[R_F_MAX]
    z_lo, z_hi = yaw_window(rp, R_ALPHA, R_BETA, f_min, f_max, f, tx, ty)
    z_lo = max(z_lo, rp[R_BOX_LO + 3])
    z_hi = min(z_hi, rp[R_BOX_HI + 3])
    tz = min(max(u[3], z_lo), z_hi) if z_lo <= z_hi else 0.5 * (z_lo + z_hi)
    out[0] = f
    out[1] = tx
    out[2] = ty
    out[3] = tz
    if rotor_excess(rp, R_ALPHA, R_BETA, f_min, f_max, out) > 0.0:
        # rounding: the rotors' own clip, then the box
        saturate_rotors(rp, R_INV, R_A, f_min, f_max, out, out)
        for i in range(4):
            out[i] = min(max(out[i], rp[R_BOX_LO + i]), rp[R_BOX_HI + i])


def rotor_excess(v, i_alpha, i_beta, f_min, f_max, u):
    """
    Return the largest rotor-thrust violation of u (4,), N; 0 when realizable.

    ``v[i_alpha + i]`` and ``v[i_beta + 3 i : i_beta + 3 i + 3]`` are row i
    of A^-1 (the thrust share and the torque arms), as the filter's
    constants and :func:`allocate_attitude`'s parameters hold them.
    """
    out = 0.0
    for i in range(4):
        fi = (v[i_alpha + i] * u[0] + v[i_beta + 3 * i] * u[1]
              + v[i_beta + 3 * i + 1] * u[2] + v[i_beta + 3 * i + 2] * u[3])
        out = max(out, f_min - fi, fi - f_max)
    return out


def clipped_thrusts(v, i_inv, f_min, f_max, u, f):
    """Write the rotor thrusts ``clip(A^-1 u, f_min, f_max)`` into f (4,): A^-1 row-major in v."""
    for i in range(4):
        acc = 0.0
        for j in range(4):
            acc += v[i_inv + 4 * i + j] * u[j]
        f[i] = min(max(acc, f_min), f_max)


def saturate_rotors(v, i_inv, i_alloc, f_min, f_max, u, out):
    """Write ``A clip(A^-1 u)`` into out (4,; may be u): A^-1, A row-major in v."""
    f = np.empty(4)
    clipped_thrusts(v, i_inv, f_min, f_max, u, f)
    for i in range(4):
        acc = 0.0
        for j in range(4):
            acc += v[i_alloc + 4 * i + j] * f[j]
        out[i] = acc


def yaw_window(v, i_alpha, i_beta, f_min, f_max, f_t, tx, ty):
    """Return the tau_z range (lo, hi) keeping every rotor in range (lo > hi: none)."""
    lo = -math.inf
    hi = math.inf
    for i in range(4):
        base = (v[i_alpha + i] * f_t + v[i_beta + 3 * i] * tx
                + v[i_beta + 3 * i + 1] * ty)
        bz = v[i_beta + 3 * i + 2]
        if bz > 0.0:
            lo = max(lo, (f_min - base) / bz)
            hi = min(hi, (f_max - base) / bz)
        elif bz < 0.0:
            lo = max(lo, (f_max - base) / bz)
            hi = min(hi, (f_min - base) / bz)
        elif not f_min <= base <= f_max:
            return math.inf, -math.inf
    return lo, hi


#: the kernels of this module, compiled with the filter's step
KERNELS = ('_thrust_window', '_torque_fraction', 'allocate_attitude',
           'clipped_thrusts', 'rotor_excess', 'saturate_rotors', 'yaw_window')


def _kernels():
    """Return the filter's kernels (compiled when possible), which include these."""
    from .kernel import kernels
    return kernels()
