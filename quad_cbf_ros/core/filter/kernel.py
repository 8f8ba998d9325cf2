r"""
The filter's step in plain floats: one implementation, compiled or not.

What :meth:`.safety_filter.SafetyFilter.step` computes up to its decision,
as the module docstring of :mod:`.safety_filter` writes it out; plain
Python on float64 arrays, compiled by numba when installed (:mod:`..jit`).
The QP solver is a part the step is handed (:func:`_qp`): the dense solver
(:mod:`.dense_qp`) compiled with it, or a :mod:`.qp` backend called
through numba's object mode.
"""

import math

import numpy as np

from .barriers import C_MINV, lifted_rows, MODEL_SIZE
from .dense_qp import INFEASIBLE, INVALID, MAX_ITER, qp_solve, SOLVED
from .neighbors import (NB_ACC, NB_ACTIVE, NB_GROW, NB_JERK, NB_POS, NB_QUAD,
                        NB_R, NB_SHARE, NB_SIZE, NB_SNAP, NB_VEL)
from .observer import observer_update
from .rotor_set import rotor_excess, saturate_rotors, yaw_window
from ..jit import objmode

# -- the filter's step (see .filter: the QP, _attempt, _solve_rotors) --------
#: constant vector (``cst``) of one filter: offsets
#: 178-204 free (the rows' bounds and scales are in the tables at C_EXT)
C_FGAIN = 205      # 9: Gamma_k2 / m
C_UMIN = 214       # 4: the input box (= the torque box of the step)
C_UMAX = 218       # 4
C_TLIM = 222       # 2: thrust range of the step
C_W = 224          # 3: weights of f_T, tau_x, tau_y
C_FLOOR = 227      # thrust_floor_n
C_REFINE = 228     # objective_refinements
C_BUF = 229        # buffer_m
C_TOL = 230        # row_tolerance
C_MAXIT = 231      # max_iterations
C_ROTORS = 232     # 1.0 with input_model='rotors'
C_F_MIN = 233      # rotor thrust range, N
C_F_MAX = 234
C_ALPHA = 235      # 4: (A^-1)[i, 0]
C_BETA = 239       # 4 x 3: (A^-1)[i, 1:4]
C_AINV = 251       # 4 x 4
C_ALLOC = 267      # 4 x 4: A
C_HOVER = 283      # m G, N
C_FMAX_BOX = 284   # u_max[0] (the pinned-thrust test)
C_M = 285          # QP rows
C_NROT = 286       # projected rotor rows
C_I_ROT = 287      # first rotor row of the QP; the gate's row is the last
C_NR = 288         # barrier rows: 9 of the box axes + 3 per output
C_NOUT = 289       # outputs beyond the box axes: fence edges, obstacles
C_NVAR = 290       # QP variables n: 6, or 7 with outputs (their slack)
C_I_EXT = 291      # first QP row of the outputs' order-4 rows
C_EXT = 292        # where the rows' tables start (see below)
#: 293-295 free (the floor's bounds of a mode come in ``sin``, S_FLOOR)
C_OBS_G = 296      # 15: an obstacle's Gamma_k,j (k = 2..4, j = 0..4)
C_QP = 311         # m x n template of A, then m of l, m of u, n of p, n of q
C_SIZE_FIXED = 311
#: then the projected rotor rows: NROT x 4 (g0, gx, gy, c); then, at
#: C_EXT, per barrier row (NR): 1 / its scale, its lower and its upper
#: bound; then per output 5 numbers: kind (.safe_set.EDGE, SPHERE,
#: CYLINDER) and (n_x, n_y, d, 0) or (c_x, c_y, c_z, R)

#: output vector (``out``) of filter_step: offsets
O_KIND = 0         # -1 not finite, 0 pass-through, 1 solved, 2 no command
O_CMD = 1          # 4
O_EST = 5          # 6: force estimate and its bound
O_VERIFIED = 11
O_CONVERGED = 12
O_ITERS = 13
O_MESSAGE = 14     # MSG_* code
O_OBS = 15         # observer outcome code, -1 without the observer
O_MAX_RES = 16     # largest row violation at the command (>= 0)
O_SLACK = 17       # largest violation in m (may be < 0)
O_ROTOR = 18       # rotor violation of the command, N
O_TIGHT = 19       # largest tightening, m
O_BEYOND = 20      # 1.0: the estimate is beyond the thrust
O_EXTRA = 21       # largest violation of the rate and gate rows (>= 0)
O_RESCUED = 22     # 1.0: the rescue backend supplied the command
O_ROWS = 23
#: then, for NR rows (:func:`out_offsets`): the rows at the command, their
#: lower and upper bounds of this step, the lifted rows' constant part
#: (shifted by the estimate) and their coefficients (NR x A_WIDTH, see
#: :func:`rows_at`: of f_T, w_x, w_y, f_T^2, then an obstacle's robust
#: term; zero where a row has none)
A_WIDTH = 10


def out_offsets(nr):
    """Return the offsets (g, lo, hi, c, a, size) of ``out`` for NR rows."""
    return (O_ROWS, O_ROWS + nr, O_ROWS + 2 * nr, O_ROWS + 3 * nr,
            O_ROWS + 4 * nr, O_ROWS + (4 + A_WIDTH) * nr)


#: the step's input and state (``sin``): the torque box of the step and the
#: recoverability rows, as BodyRateBarrier.torque_box and SafetyFilter._set_gate_row
#: form them
S_TLO = 0          # 4: the input box of this step (tightened by the rate
S_THI = 4          # 4:  barrier); reset to the input box without the rows
S_RATE = 8         # 4: the rate barrier's torque bounds
S_GATE = 12        # 4: the gate's row (c0, c_f, c_x, c_y)
S_HAS_RATE = 16
S_HAS_GATE = 17
S_GATE_TAU = 18    # the gate's row depends on the torque
S_GATE_ACTIVE = 19  # the rows are in force; False once solved without them
S_GATE_BUF = 20    # the gate's buffer in this attempt (m)
S_WITHOUT = 21     # written: 1.0 when the answer is the one without them
S_FLOOR_SET = 22   # 1.0: the floor rows' lower bounds below, not the table's
S_FLOOR = 23       # 3: those bounds (takeoff: -INF; landing: the ground's)
S_SIZE = 26
#: then, per neighbour, its NB_SIZE numbers of this step (.neighbors.pack)
#: workspace (``ws``): the last active set of the dense QP, as a hint, and
#: the solvers the step is handed
W_NHINT = 0
W_HINT = 1         # 8 (at most n = 7 are used)
W_SOLVER = 9       # 0: the dense solver; k > 0: the backend registered as k
W_RESCUE = 10      # 0: none; k > 0: the backend that solves a failed QP again
W_RESCUE_UNVERIFIED = 11  # 1.0: also when the answer fails the rows (OSQP)
W_SIZE = 12
#: solver messages
MSG_SOLVED = 0
MSG_INFEASIBLE = 1
MSG_MAX_ITER = 2
MSG_INVALID = 3
MSG_ROTORS_OFF = 4
MSG_NONE = 5
MESSAGES = ('solved', 'primal infeasible', 'maximum iterations reached',
            'non-finite or invalid QP data',
            'thrust pinned at zero: rotors off', '')

INF = 1.0e30
_THRUST_ROWS = (0, 1, 3, 4, 6, 7)


def rows_at(c, a, u, g):
    """
    Write the true rows g (NR,) at the command u.

    ``c + a[:, 0:3] (f, f tau_x, f tau_y)``; on the outputs' rows (9 and
    up) also ``+ a[:, 3] f^2 - sum_i |a[:, 4 + i] + f a[:, 7 + i]|``: an
    obstacle's f^2 term (order 4) and its robust term (see
    :func:`output_rows`), exact, not the QP's tangent and secant.
    """
    f = u[0]
    w1 = f * u[1]
    w2 = f * u[2]
    for i in range(9):
        g[i] = c[i] + (a[i, 0] * f + a[i, 1] * w1 + a[i, 2] * w2)
    for i in range(9, g.shape[0]):
        g[i] = c[i] + (a[i, 0] * f + a[i, 1] * w1 + a[i, 2] * w2) \
            + a[i, 3] * f * f - (abs(a[i, 4] + f * a[i, 7])
                                 + abs(a[i, 5] + f * a[i, 8])
                                 + abs(a[i, 6] + f * a[i, 9]))


def violation(g, lo, hi):
    """Return the largest violation of the rows, in row units; <= 0: all hold."""
    out = -math.inf
    for i in range(g.shape[0]):
        out = max(out, lo[i] - g[i], g[i] - hi[i])
    return out


def output_rows(x, t, est, use_obs, cst, sin, c, a, lo, hi):
    """
    Write the rows of the outputs beyond the box axes (rows 9..NR-1).

    Three rows (orders 2, 3, 4) per output, after the box axes' rows c, a
    (shifted by the estimate) and the state's flat terms t (15,); a[:, 3]
    is the f_T^2 coefficient.

    * A fence edge ``n . r <= d`` (n horizontal): ``n_x`` times the x
      rows plus ``n_y`` times the y rows (x and y share their gains), at
      most ``Q_k d``, tightened by ``|n_x| |dx| + |n_y| |dy|`` of the
      axes' tightening.
    * An obstacle, ``h = |P e|^2 - R^2``, ``e = r - c``: with
      ``A0 = -G z_I + d / m`` and the flat terms ``A1, J1, S1, S``::

          h'    = 2 e.v
          h''   = 2 v.v + 2 e.A0 + f 2 e.A1
          h'''  = 6 v.A0 + f (6 v.A1 + 2 e.J1)
          h'''' = 6 A0.A0 + f (12 A0.A1 + 8 v.J1 + 2 e.S1)
                  + f^2 6 A1.A1 + 2 e.S w

      (``a.b`` the P-product), and ``v_k = sum_j Gamma_k,j h^(j)`` at
      least 0. The error ``delta`` of the estimate (``|delta_i| <= b_i``)
      moves v_k by ``sum_i s_i(f) delta_i`` with ``s(f) = P (2 Gamma_k2 e +
      6 Gamma_k3 v + 12 Gamma_k4 (A0 + f A1)) / m``, plus, in order 4,
      ``6 |P delta|^2 / m^2 >= 0``: the row less ``sum_i b_i |s_i(f)|``
      holds for every such delta. That robust term, affine in f inside
      each absolute value, is a[:, 4:10] (``b_i s_i = a[4 + i] + f a[7 +
      i]``); the QP bounds it above by its secant over the thrust range it
      allows (sufficient), the check takes it exactly.
    * A neighbour (:mod:`.neighbors`), ``h = |e|^2 - R^2`` with ``e = r -
      r_j``, ``w = v - v_j``: the obstacle's terms with the relative state
      and ``A0 - alpha_j`` for A0, less ``2 e.J_j`` (order 3) and ``8 w.J_j
      + 2 e.S_j`` (order 4) of the neighbour's assumed motion; the part
      ``Gamma_k0 h + Gamma_k1 h' + Gamma_k2 2 w.w`` (with a growing ball's
      ``- 2 R R'`` and ``- 2 R'^2``) times its share; the f^2 term and
      ``6 |A0 - alpha_j|^2`` only with ``NB_QUAD`` (share 1; dropped, >= 0,
      when shared). An unknown neighbour's rows are open.
    """
    nout = int(cst[C_NOUT])
    nr = 9 + 3 * nout
    ext = int(cst[C_EXT])
    m_inv = cst[C_MINV]
    grav = cst[C_HOVER] * m_inv
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    if use_obs:
        d0 = est[0] * m_inv
        d1 = est[1] * m_inv
        d2 = est[2] * m_inv
        b0 = est[3]
        b1 = est[4]
        b2 = est[5]
    for j in range(nout):
        base = ext + 3 * nr + 5 * j
        kind = cst[base]
        i0 = 9 + 3 * j
        if kind == 0.0:
            nx = cst[base + 1]
            ny = cst[base + 2]
            for k in range(3):
                i = i0 + k
                c[i] = nx * c[k] + ny * c[3 + k]
                for col in range(3):
                    a[i, col] = nx * a[k, col] + ny * a[3 + k, col]
                for col in range(3, A_WIDTH):
                    a[i, col] = 0.0
                lo[i] = cst[ext + nr + i]
                hi[i] = cst[ext + 2 * nr + i] - (
                    abs(nx) * abs(cst[C_FGAIN + k]) * b0
                    + abs(ny) * abs(cst[C_FGAIN + 3 + k]) * b1)
            continue
        if kind == 3.0:
            _neighbor_rows(x, t, cst, sin, c, a, lo, hi,
                           S_SIZE + NB_SIZE * int(cst[base + 1]), i0,
                           d0, d1, d2 - grav, b0, b1, b2)
            continue
        pz = 1.0 if kind == 1.0 else 0.0
        e0 = x[0] - cst[base + 1]
        e1 = x[1] - cst[base + 2]
        e2 = (x[2] - cst[base + 3]) * pz
        v0 = x[3]
        v1 = x[4]
        v2 = x[5] * pz
        a00 = d0
        a01 = d1
        a02 = (d2 - grav) * pz
        a10 = t[0]
        a11 = t[1]
        a12 = t[2] * pz
        rad = cst[base + 4]
        h = (e0 * e0 + e1 * e1 + e2 * e2 - rad * rad,
             2.0 * (e0 * v0 + e1 * v1 + e2 * v2),
             2.0 * (v0 * v0 + v1 * v1 + v2 * v2)
             + 2.0 * (e0 * a00 + e1 * a01 + e2 * a02),
             6.0 * (v0 * a00 + v1 * a01 + v2 * a02),
             6.0 * (a00 * a00 + a01 * a01 + a02 * a02))
        hf2 = 2.0 * (e0 * a10 + e1 * a11 + e2 * a12)
        hf3 = 6.0 * (v0 * a10 + v1 * a11 + v2 * a12) + 2.0 * (
            e0 * t[3] + e1 * t[4] + e2 * t[5] * pz)
        hf4 = (12.0 * (a00 * a10 + a01 * a11 + a02 * a12)
               + 8.0 * (v0 * t[3] + v1 * t[4] + v2 * t[5] * pz)
               + 2.0 * (e0 * t[6] + e1 * t[7] + e2 * t[8] * pz))
        hq4 = 6.0 * (a10 * a10 + a11 * a11 + a12 * a12)
        hx4 = 2.0 * (e0 * t[9] + e1 * t[11] + e2 * t[13] * pz)
        hy4 = 2.0 * (e0 * t[10] + e1 * t[12] + e2 * t[14] * pz)
        for k in range(3):
            i = i0 + k
            gk = C_OBS_G + 5 * k
            acc = 0.0
            for jj in range(5):
                acc += cst[gk + jj] * h[jj]
            c[i] = acc
            g2 = cst[gk + 2]
            g3 = cst[gk + 3]
            g4 = cst[gk + 4]
            a[i, 0] = g2 * hf2 + g3 * hf3 + g4 * hf4
            a[i, 1] = g4 * hx4
            a[i, 2] = g4 * hy4
            a[i, 3] = g4 * hq4
            k4 = 12.0 * g4 * m_inv
            a[i, 4] = b0 * (2.0 * g2 * e0 + 6.0 * g3 * v0 + 12.0 * g4 * a00) * m_inv
            a[i, 5] = b1 * (2.0 * g2 * e1 + 6.0 * g3 * v1 + 12.0 * g4 * a01) * m_inv
            a[i, 6] = b2 * (2.0 * g2 * e2 + 6.0 * g3 * v2 + 12.0 * g4 * a02) * m_inv
            a[i, 7] = b0 * k4 * a10
            a[i, 8] = b1 * k4 * a11
            a[i, 9] = b2 * k4 * a12
            lo[i] = cst[ext + nr + i]
            hi[i] = cst[ext + 2 * nr + i]


def _neighbor_rows(x, t, cst, sin, c, a, lo, hi, nb, i0, d0, d1, d2, b0, b1,
                   b2):
    """
    Write a neighbour's three rows (from row i0), its data at sin[nb:].

    ``d0, d1, d2``: this vehicle's acceleration at zero thrust (the force
    estimate over the mass, gravity included), m/s^2; ``b0, b1, b2`` the
    estimate's error bound, N (all as :func:`output_rows` has them).
    """
    if sin[nb + NB_ACTIVE] == 0.0:
        for k in range(3):
            i = i0 + k
            c[i] = 0.0
            for col in range(A_WIDTH):
                a[i, col] = 0.0
            lo[i] = -INF
            hi[i] = INF
        return
    m_inv = cst[C_MINV]
    e0 = x[0] - sin[nb + NB_POS]
    e1 = x[1] - sin[nb + NB_POS + 1]
    e2 = x[2] - sin[nb + NB_POS + 2]
    v0 = x[3] - sin[nb + NB_VEL]
    v1 = x[4] - sin[nb + NB_VEL + 1]
    v2 = x[5] - sin[nb + NB_VEL + 2]
    # own acceleration at zero thrust (gravity, estimate) less the neighbour's
    a00 = d0 - sin[nb + NB_ACC]
    a01 = d1 - sin[nb + NB_ACC + 1]
    a02 = d2 - sin[nb + NB_ACC + 2]
    j0 = sin[nb + NB_JERK]
    j1 = sin[nb + NB_JERK + 1]
    j2 = sin[nb + NB_JERK + 2]
    a10 = t[0]
    a11 = t[1]
    a12 = t[2]
    rad = sin[nb + NB_R]
    grow = sin[nb + NB_GROW]
    share = sin[nb + NB_SHARE]
    quad = sin[nb + NB_QUAD]
    # the relative state's part of h, h', h'' (shared), then the rest
    p = (e0 * e0 + e1 * e1 + e2 * e2 - rad * rad,
         2.0 * (e0 * v0 + e1 * v1 + e2 * v2) - 2.0 * rad * grow,
         2.0 * (v0 * v0 + v1 * v1 + v2 * v2) - 2.0 * grow * grow)
    h2 = 2.0 * (e0 * a00 + e1 * a01 + e2 * a02)
    h3 = 6.0 * (v0 * a00 + v1 * a01 + v2 * a02) - 2.0 * (
        e0 * j0 + e1 * j1 + e2 * j2)
    h4 = (quad * 6.0 * (a00 * a00 + a01 * a01 + a02 * a02)
          - 8.0 * (v0 * j0 + v1 * j1 + v2 * j2)
          - 2.0 * (e0 * sin[nb + NB_SNAP] + e1 * sin[nb + NB_SNAP + 1]
                   + e2 * sin[nb + NB_SNAP + 2]))
    hf2 = 2.0 * (e0 * a10 + e1 * a11 + e2 * a12)
    hf3 = 6.0 * (v0 * a10 + v1 * a11 + v2 * a12) + 2.0 * (
        e0 * t[3] + e1 * t[4] + e2 * t[5])
    hf4 = (quad * 12.0 * (a00 * a10 + a01 * a11 + a02 * a12)
           + 8.0 * (v0 * t[3] + v1 * t[4] + v2 * t[5])
           + 2.0 * (e0 * t[6] + e1 * t[7] + e2 * t[8]))
    hq4 = quad * 6.0 * (a10 * a10 + a11 * a11 + a12 * a12)
    hx4 = 2.0 * (e0 * t[9] + e1 * t[11] + e2 * t[13])
    hy4 = 2.0 * (e0 * t[10] + e1 * t[12] + e2 * t[14])
    for k in range(3):
        i = i0 + k
        gk = C_OBS_G + 5 * k
        g2 = cst[gk + 2]
        g3 = cst[gk + 3]
        g4 = cst[gk + 4]
        c[i] = (share * (cst[gk] * p[0] + cst[gk + 1] * p[1] + g2 * p[2])
                + g2 * h2 + g3 * h3 + g4 * h4)
        a[i, 0] = g2 * hf2 + g3 * hf3 + g4 * hf4
        a[i, 1] = g4 * hx4
        a[i, 2] = g4 * hy4
        a[i, 3] = g4 * hq4
        k4 = quad * 12.0 * g4 * m_inv
        a[i, 4] = b0 * ((2.0 * g2 * e0 + 6.0 * g3 * v0) * m_inv + k4 * a00)
        a[i, 5] = b1 * ((2.0 * g2 * e1 + 6.0 * g3 * v1) * m_inv + k4 * a01)
        a[i, 6] = b2 * ((2.0 * g2 * e2 + 6.0 * g3 * v2) * m_inv + k4 * a02)
        a[i, 7] = b0 * k4 * a10
        a[i, 8] = b1 * k4 * a11
        a[i, 9] = b2 * k4 * a12
        lo[i] = 0.0
        hi[i] = INF


def rotor_violation(u, cst):
    """Return the largest rotor-thrust violation of u (N), 0 when realizable."""
    return rotor_excess(cst, C_ALPHA, C_BETA, cst[C_F_MIN], cst[C_F_MAX], u)


def saturate(u, cst, out):
    """Write ``A clip(A^-1 u)`` (what the rotors make of u) into out (4,)."""
    saturate_rotors(cst, C_AINV, C_ALLOC, cst[C_F_MIN], cst[C_F_MAX], u, out)


def realizable(u, cst, out):
    """Write u clipped to the input box (and what the rotors make of it)."""
    for i in range(4):
        out[i] = min(max(u[i], cst[C_UMIN + i]), cst[C_UMAX + i])
    if cst[C_ROTORS] != 0.0 and rotor_violation(out, cst) > 0.0:
        tmp = np.empty(4)
        saturate(out, cst, tmp)
        for i in range(4):
            out[i] = min(max(tmp[i], cst[C_UMIN + i]), cst[C_UMAX + i])


def yaw_interval(f_t, tx, ty, cst):
    """Return the tau_z range (lo, hi) keeping every rotor in range (lo > hi: none)."""
    return yaw_window(cst, C_ALPHA, C_BETA, cst[C_F_MIN], cst[C_F_MAX], f_t, tx, ty)


def _row_violation_sum(f, a_f, lo_t, hi_t, shift):
    total = 0.0
    for k in range(a_f.shape[0]):
        ai = a_f[k]
        li = lo_t[k] - shift
        hk = hi_t[k] + shift
        total += max(li - ai * f, ai * f - hk, 0.0)
    return total


def thrust_interval(a_f, lo_t, hi_t, shift, cst):
    """
    Return the thrust interval (N) meeting, or least violating, 1-D rows.

    The rows of order 2 and 3, ``lo_t - shift <= a_f f <= hi_t + shift``
    (scaled, m; 6 of the box axes, 2 per output): ``(f_lo, f_hi, True)``
    where all hold, else ``(f_lo,
    f_hi, False)``, the minimisers of the summed violation (convex and
    piecewise linear: an interval between breakpoints).
    """
    f_min = cst[C_TLIM]
    f_max = cst[C_TLIM + 1]
    f_lo = f_min
    f_hi = f_max
    ok = True
    nt = a_f.shape[0]
    for k in range(nt):
        ai = a_f[k]
        li = lo_t[k] - shift
        hk = hi_t[k] + shift
        if ai > 0.0:
            f_lo = max(f_lo, li / ai)
            f_hi = min(f_hi, hk / ai)
        elif ai < 0.0:
            f_lo = max(f_lo, hk / ai)
            f_hi = min(f_hi, li / ai)
        elif li > 0.0 or hk < 0.0:
            ok = False
    if ok and f_lo <= f_hi:
        return f_lo, f_hi, True
    # the minimisers of the summed violation: an interval between breakpoints
    pts = np.empty(2 + 2 * nt)
    pts[0] = f_min
    pts[1] = f_max
    npts = 2
    for k in range(nt):
        ai = a_f[k]
        if ai != 0.0:
            pts[npts] = min(max((lo_t[k] - shift) / ai, f_min), f_max)
            pts[npts + 1] = min(max((hi_t[k] + shift) / ai, f_min), f_max)
            npts += 2
    best = math.inf
    for k in range(npts):
        best = min(best, _row_violation_sum(pts[k], a_f, lo_t, hi_t, shift))
    lim = best + 1e-12 * max(1.0, best)
    f_lo = math.inf
    f_hi = -math.inf
    for k in range(npts):
        if _row_violation_sum(pts[k], a_f, lo_t, hi_t, shift) <= lim:
            f_lo = min(f_lo, pts[k])
            f_hi = max(f_hi, pts[k])
    return f_lo, f_hi, False


def fill_qp(cst, sin, a_snap, u0, f_ref, tx, ty, region_lo, region_hi,
            tangent, f_lo, f_hi, p, q, aq, lq, uq):
    """
    Write the QP data of this solve that depend on f_ref (N) and the guess.

    ``aq``, ``lq``, ``uq`` already hold the step's rows 0-6 bounds; this
    writes the entries that depend on f_ref, the torque guess (tx, ty) and
    (with rotors) the thrust region and the tangent point: the outputs'
    order-4 rows (``a_snap[3:]``: coefficients, f^2 coefficient, bounds),
    an obstacle's f^2 bounded by its tangent at the tangent point (at f_ref
    with the input box); the objective in
    ``v = w / f_ref`` with the first-order term of the true torque cost in
    q[0], and the rotor rows (projected row ``g0 f + gx tx + gy ty <= c``
    times f_T, with ``f^2`` bounded by its secant over the region when
    ``g0 > 0``, by its tangent when ``g0 < 0``; see :mod:`.rotor_set`).
    """
    w0 = cst[C_W]
    w1 = cst[C_W + 1]
    w2 = cst[C_W + 2]
    p[0] = 2.0 * w0
    p[1] = 2.0 * w1
    p[2] = 2.0 * w2
    q[0] = -2.0 * w0 * u0[0] - 2.0 * (w1 * (tx - u0[1]) * tx
                                      + w2 * (ty - u0[2]) * ty) / f_ref
    q[1] = -2.0 * w1 * u0[1]
    q[2] = -2.0 * w2 * u0[2]
    for i in range(3):
        aq[i, 0] = a_snap[i, 0]
        aq[i, 1] = a_snap[i, 1] * f_ref
        aq[i, 2] = a_snap[i, 2] * f_ref
        for j in range(3):
            aq[3 + i, j] = aq[i, j]
    inv = 1.0 / f_ref
    aq[7, 0] = -sin[S_THI + 1] * inv
    aq[8, 0] = -sin[S_TLO + 1] * inv
    aq[9, 0] = -sin[S_THI + 2] * inv
    aq[10, 0] = -sin[S_TLO + 2] * inv
    if cst[C_ROTORS] != 0.0:
        lq[6] = region_lo
        uq[6] = region_hi
        # secant of f^2 over the region (g0 > 0), tangent (g0 < 0)
        sec_a = region_lo + region_hi
        sec_b = region_lo * region_hi
        tan_a = 2.0 * tangent
        tan_b = tangent * tangent
        i_rot = int(cst[C_I_ROT])
        n = int(cst[C_NVAR])
        base = C_QP + int(cst[C_M]) * (n + 2) + 2 * n
        for k in range(int(cst[C_NROT])):
            g0 = cst[base + 4 * k]
            ck = cst[base + 4 * k + 3]
            k_a = sec_a if g0 > 0.0 else tan_a
            k_b = sec_b if g0 > 0.0 else tan_b
            aq[i_rot + k, 0] = (g0 * k_a - ck) * inv
            aq[i_rot + k, 1] = cst[base + 4 * k + 1]
            aq[i_rot + k, 2] = cst[base + 4 * k + 2]
            uq[i_rot + k] = g0 * k_b * inv
    nout = int(cst[C_NOUT])
    if nout > 0:
        # the outputs' order-4 rows; an obstacle's f^2 by its tangent at t
        # (below f^2 everywhere: sufficient), the robust term by its secant
        # over the thrust range this QP allows (above it there: sufficient)
        if cst[C_ROTORS] != 0.0:
            t = tangent
            s_lo = region_lo
            s_hi = region_hi
        else:
            t = min(max(f_ref, f_lo), f_hi)
            s_lo = f_lo
            s_hi = f_hi
        i_ext = int(cst[C_I_EXT])
        for j in range(nout):
            r = 3 + j
            qs = a_snap[r, 3]
            r_lo = 0.0
            r_hi = 0.0
            for col in range(3):
                r_lo += abs(a_snap[r, 6 + col] + s_lo * a_snap[r, 9 + col])
                r_hi += abs(a_snap[r, 6 + col] + s_hi * a_snap[r, 9 + col])
            slope = (r_hi - r_lo) / (s_hi - s_lo) if s_hi > s_lo else 0.0
            aq[i_ext + j, 0] = a_snap[r, 0] + 2.0 * qs * t - slope
            aq[i_ext + j, 1] = a_snap[r, 1] * f_ref
            aq[i_ext + j, 2] = a_snap[r, 2] * f_ref
            lq[i_ext + j] = a_snap[r, 4] + qs * t * t + r_lo - slope * s_lo
            uq[i_ext + j] = a_snap[r, 5]
    if sin[S_HAS_GATE] != 0.0:
        i = int(cst[C_M]) - 1
        if sin[S_GATE_ACTIVE] != 0.0 and sin[S_GATE_TAU] != 0.0:
            fill_gate_row(sin, inv, f_lo, f_hi, i, aq, lq)
        else:
            lq[i] = -INF


def fill_gate_row(sin, inv, f_lo, f_hi, i, aq, lq):
    """
    Write QP row i: the flip gate's torque row times f_T / f_ref.

    ``(c0 - buf) f + c_f f^2 + c . w >= 0`` with f^2 bounded by its secant
    over [f_lo, f_hi] (c_f < 0) or its tangent at f_ref (c_f > 0). Hard (no
    slack: a soft lifted row would let the QP escape to a tiny thrust),
    and left out (l = -inf) when no torque meets the true row at f_lo.
    """
    c0 = sin[S_GATE] - sin[S_GATE_BUF]
    c_f = sin[S_GATE + 1]
    c_x = sin[S_GATE + 2]
    c_y = sin[S_GATE + 3]
    if c_f >= 0.0:
        t = min(max(1.0 / inv, f_lo), f_hi)
        lin = c0 + 2.0 * c_f * t
        rhs = c_f * t * t
    else:
        lin = c0 + c_f * (f_lo + f_hi)
        rhs = c_f * f_lo * f_hi
    best = (max(c_x * sin[S_TLO + 1], c_x * sin[S_THI + 1])
            + max(c_y * sin[S_TLO + 2], c_y * sin[S_THI + 2]))
    if c0 + min(c_f, 0.0) * f_lo + best < 0.0:
        lq[i] = -INF
        return
    aq[i, 0] = lin * inv
    aq[i, 1] = c_x
    aq[i, 2] = c_y
    lq[i] = rhs * inv


def gate_interval(sin, f_lo, f_hi, buf):
    """
    Intersect the thrust interval with the gate's thrust-only row.

    The row ``c0 + c_f f >= 0`` is aimed ``buf`` inside. If that leaves no
    thrust, the gate gives way (the box rows keep their interval) and the
    step cannot be verified.
    """
    c0 = sin[S_GATE] - buf
    c_f = sin[S_GATE + 1]
    lo = f_lo
    hi = f_hi
    if c_f > 0.0:
        lo = max(lo, -c0 / c_f)
    elif c_f < 0.0:
        hi = min(hi, -c0 / c_f)
    elif c0 < 0.0:
        return f_lo, f_hi
    if lo <= hi:
        return lo, hi
    return f_lo, f_hi


def gate_torque(sin, tx, ty):
    """
    Return a torque (tau_x, tau_y) meeting the gate's torque row, near (tx, ty).

    Used at f_T = 0, where tau is not set by the lifted variables: the
    projection onto the row's half-plane, clipped to the torque box; if the
    clip breaks the row, the box corner that best meets it.
    """
    c0 = sin[S_GATE]
    c_x = sin[S_GATE + 2]
    c_y = sin[S_GATE + 3]
    short = sin[S_GATE_BUF] - (c0 + c_x * tx + c_y * ty)
    if short > 0.0:
        k = short / (c_x * c_x + c_y * c_y)
        tx += k * c_x
        ty += k * c_y
    tx = min(max(tx, sin[S_TLO + 1]), sin[S_THI + 1])
    ty = min(max(ty, sin[S_TLO + 2]), sin[S_THI + 2])
    if c0 + c_x * tx + c_y * ty < 0.0:
        tx = sin[S_THI + 1] if c_x > 0.0 else sin[S_TLO + 1]
        ty = sin[S_THI + 2] if c_y > 0.0 else sin[S_TLO + 2]
    return tx, ty


def extra_residual(sin, u):
    """Return the largest violation of the rate and gate rows at u (>= 0)."""
    out = 0.0
    if sin[S_HAS_RATE] != 0.0:
        tx = u[1]
        ty = u[2]
        out = max(sin[S_RATE] - tx, tx - sin[S_RATE + 1],
                  sin[S_RATE + 2] - ty, ty - sin[S_RATE + 3], 0.0)
    if sin[S_HAS_GATE] != 0.0:
        out = max(out, -(sin[S_GATE] + sin[S_GATE + 1] * u[0]
                         + sin[S_GATE + 2] * u[1] + sin[S_GATE + 3] * u[2]))
    return out


def recover(z, u0, f_ref, f_lo, f_hi, cst, sin, cmd):
    """
    Write the command (4,) from a solution z = (f_T, v_x, v_y).

    The thrust is clipped to the thrust interval (a bound on f_T alone:
    that makes the order-2 and order-3 rows exact whatever the solver's
    tolerance) and the input box; tau = v f_ref / f_T. At f_T = 0 no box
    row depends on tau: with rotors the torque is zero (no thrust, no
    torque), with the input box the nominal's (or the gate's). With rotors
    tau_z is the nominal's clipped into the interval the rotors leave it
    (:func:`yaw_interval`); solver tolerance can leave a rotor a hair
    outside its range, which the rotors' own saturation takes back.
    """
    f = min(min(max(max(z[0], f_lo), sin[S_TLO]), f_hi), sin[S_THI])
    if cst[C_ROTORS] != 0.0:
        if f > 1e-9:
            k = f_ref / f
            tx = z[1] * k
            ty = z[2] * k
        else:
            tx = 0.0
            ty = 0.0
        tx = min(max(tx, sin[S_TLO + 1]), sin[S_THI + 1])
        ty = min(max(ty, sin[S_TLO + 2]), sin[S_THI + 2])
        z_lo, z_hi = yaw_interval(f, tx, ty, cst)
        z_lo = max(z_lo, sin[S_TLO + 3])
        z_hi = min(z_hi, sin[S_THI + 3])
        if z_lo <= z_hi:
            tz = min(max(u0[3], z_lo), z_hi)
        else:
            tz = min(max(0.5 * (z_lo + z_hi), sin[S_TLO + 3]),
                     sin[S_THI + 3])
        cmd[0] = f
        cmd[1] = tx
        cmd[2] = ty
        cmd[3] = tz
        if rotor_violation(cmd, cst) > 0.0:
            tmp = np.empty(4)
            saturate(cmd, cst, tmp)
            for i in range(4):
                cmd[i] = min(max(tmp[i], sin[S_TLO + i]), sin[S_THI + i])
        return
    if f > 1e-9:
        k = f_ref / f
        tx = z[1] * k
        ty = z[2] * k
    else:
        tx = u0[1]
        ty = u0[2]
        if (sin[S_HAS_GATE] != 0.0 and sin[S_GATE_ACTIVE] != 0.0
                and sin[S_GATE_TAU] != 0.0):
            tx, ty = gate_torque(sin, tx, ty)
    cmd[0] = f
    cmd[1] = min(max(tx, sin[S_TLO + 1]), sin[S_THI + 1])
    cmd[2] = min(max(ty, sin[S_TLO + 2]), sin[S_THI + 2])
    cmd[3] = min(max(u0[3], sin[S_TLO + 3]), sin[S_THI + 3])


#: the Python QP backends (:mod:`.qp`) the step is handed, by key (> 0)
BACKENDS = {}
#: the status text of each backend's last solve, by key
BACKEND_MESSAGES = {}
_CODES = {'solved': SOLVED, 'infeasible': INFEASIBLE, 'max_iter': MAX_ITER}
#: a backend (OSQP) stopped short and returned its last iterate, in z: a
#: command the step verifies on the rows like any other, not converged
ITERATE = 4


def call_backend(key, p, q, aq, lq, uq, m, z):
    """
    Solve the assembled QP on Python backend ``key`` (object mode).

    Writes the solution into z; returns (outcome code, iterations). A
    backend that raises is an INVALID outcome, never an exception.
    """
    try:
        sol = BACKENDS[key].solve(p, q, aq[:m], lq[:m], uq[:m])
    except Exception as exc:  # noqa: BLE001 - a solver's error is a status
        BACKEND_MESSAGES[key] = f'backend error: {exc!r:.200}'
        return INVALID, 0
    BACKEND_MESSAGES[key] = sol.message
    code = _CODES.get(sol.status.value, INVALID)
    if code == MAX_ITER and sol.x is not None:
        code = ITERATE
    if code == SOLVED or code == ITERATE:
        z[:] = sol.x
    return code, int(sol.iterations)


def _backend_qp(key, p, q, aq, lq, uq, m, z):
    """Solve on a Python backend; from the compiled step through object mode."""
    with objmode(status='int64', iters='int64'):
        status, iters = call_backend(key, p, q, aq, lq, uq, m, z)
    return status, iters


def _qp(cst, ws, p, q, aq, lq, uq, z):
    """
    Solve the assembled QP on the step's solver; (code, iterations).

    The dense solver is hinted by the last active set; a backend (OSQP,
    DAQP) keeps its own warm start.
    """
    key = int(ws[W_SOLVER])
    if key != 0:
        return _backend_qp(key, p, q, aq, lq, uq, int(cst[C_M]), z)
    hint = np.empty(8, dtype=np.int64)
    n_hint = int(ws[W_NHINT])
    for i in range(n_hint):
        hint[i] = int(ws[W_HINT + i])
    act = np.empty(8, dtype=np.int64)
    status, iters, n_act = qp_solve(p, q, aq, lq, uq, int(cst[C_M]),
                                    int(cst[C_MAXIT]), z, hint, n_hint, act)
    if status != SOLVED and status != INVALID and n_hint > 0:
        # A hinted path that ends infeasible (or long) on a feasible QP was
        # seen on nearly dependent rotor rows, where rounding decides a
        # dependency: the unhinted path (most violated row first) decides.
        status, more, n_act = qp_solve(p, q, aq, lq, uq, int(cst[C_M]),
                                       int(cst[C_MAXIT]), z, hint, 0, act)
        iters += more
    if status == SOLVED:
        ws[W_NHINT] = n_act
        for i in range(n_act):
            ws[W_HINT + i] = act[i]
    return status, iters


def _cost(u, u0, cst):
    d0 = u[0] - u0[0]
    d1 = u[1] - u0[1]
    d2 = u[2] - u0[2]
    return (cst[C_W] * d0 * d0 + cst[C_W + 1] * d1 * d1
            + cst[C_W + 2] * d2 * d2)


def _solve_box(cst, sin, ws, c, a, a_snap, u0, f_ref, f_lo, f_hi, p, q, aq,
               lq, uq, cmd):
    """
    Solve the QP with the input box, re-solving to make the objective exact.

    Each re-solve moves f_ref to the last f_T* and adds the first-order
    term the surrogate lacks (the true torque ``v f_ref / f_T`` depends on
    f_T); at a fixed point the answer is a KKT point of the true
    objective. Writes cmd; returns (has_cmd, converged, iters, msg).
    """
    iters = 0
    tx = min(max(u0[1], sin[S_TLO + 1]), sin[S_THI + 1])
    ty = min(max(u0[2], sin[S_TLO + 2]), sin[S_THI + 2])
    z = np.empty(int(cst[C_NVAR]))
    prev = np.empty(4)
    has = False
    for _ in range(1 + int(cst[C_REFINE])):
        fill_qp(cst, sin, a_snap, u0, f_ref, tx, ty, 0.0, 0.0, 0.0, f_lo, f_hi,
                p, q, aq, lq, uq)
        status, it = _qp(cst, ws, p, q, aq, lq, uq, z)
        iters += it
        if status != SOLVED and status != ITERATE:
            return False, False, iters, status
        had = has
        prev[:] = cmd
        recover(z, u0, f_ref, f_lo, f_hi, cst, sin, cmd)
        has = True
        if status == ITERATE:           # for the caller to verify
            return True, False, iters, MSG_MAX_ITER
        if had and abs(cmd[0] - prev[0]) <= 1e-4 * f_ref and max(
                abs(cmd[1] - prev[1]), abs(cmd[2] - prev[2])) <= 1e-4:
            break
        new_ref = max(cmd[0], cst[C_FLOOR])
        if not had and abs(new_ref - f_ref) <= 1e-4 * f_ref:
            break
        f_ref = new_ref
        tx = cmd[1]
        ty = cmd[2]
    return True, True, iters, MSG_SOLVED


def _rotor_try(cst, sin, ws, c, a, a_snap, u0, f_ref, tx, ty, reg_lo, reg_hi,
               has_best, lo, hi, f_lo, f_hi, p, q, aq, lq, uq, cand, g):
    """
    Solve once on a thrust region [reg_lo, reg_hi].

    Writes the candidate into ``cand`` (4,) and returns (solved, ok,
    rank_0, rank_1, iters, status): the rank orders commands meeting the
    rows by the true objective (rank_0 = 0) before the others by their
    violation (1), and no command at all last (2).
    """
    tangent = (0.5 * (reg_lo + reg_hi) if has_best
               else min(max(f_ref, reg_lo), reg_hi))
    fill_qp(cst, sin, a_snap, u0, f_ref, tx, ty, reg_lo, reg_hi, tangent, f_lo,
            f_hi, p, q, aq, lq, uq)
    z = np.empty(int(cst[C_NVAR]))
    status, it = _qp(cst, ws, p, q, aq, lq, uq, z)
    if status != SOLVED and status != ITERATE:
        return False, False, 2.0, 0.0, it, status
    if status == ITERATE:              # a candidate, not converged
        status = MSG_MAX_ITER
    recover(z, u0, f_ref, f_lo, f_hi, cst, sin, cand)
    rows_at(c, a, cand, g)
    viol = violation(g, lo, hi)
    ok = viol <= cst[C_TOL]
    if ok:
        return True, True, 0.0, _cost(cand, u0, cst), it, status
    return True, False, 1.0, viol, it, status


def _solve_rotors(cst, sin, ws, c, a, a_snap, u0, f_ref, lo, hi, f_lo, f_hi,
                  p, q, aq, lq, uq, cmd):
    """
    Solve the QP with the rotor rows, refining them around the answer.

    The rotor rows are sufficient on a thrust region ``[s_lo, s_hi]``
    (within the thrust interval), to which the QP's thrust is restricted,
    with the tangent at the region's centre. The first region is
    ``f_ref +- 20 %`` (at least 0.5 N). If the rows cannot be met there,
    the thrust interval is searched in 8 regions (the feasible thrusts can
    be a narrow sliver far from the nominal's, and one loose region misses
    it); the best candidate is then refined: each re-solve moves the region
    and the objective's torque guess to the last answer, and shrinks the
    region by 4 while the answer stays inside it or a rotor is at its range
    (which makes the rows exact there). Every candidate is checked on the
    true rows; the best checked one is kept: meeting the rows first, then
    the true objective, else the least violation. Writes cmd; returns
    (has_cmd, converged, iters, msg).
    """
    if f_hi <= 1e-9 and cst[C_F_MIN] == 0.0:
        zero = np.zeros(4)
        realizable(zero, cst, cmd)
        return True, True, 0, MSG_ROTORS_OFF
    floor = cst[C_FLOOR]
    tau0x = min(max(u0[1], sin[S_TLO + 1]), sin[S_THI + 1])
    tau0y = min(max(u0[2], sin[S_TLO + 2]), sin[S_THI + 2])
    half = max(0.5, 0.2 * f_ref)
    centre = min(max(f_ref, f_lo), f_hi)
    reg_lo = max(f_lo, centre - half)
    reg_hi = min(f_hi, centre + half)
    g = np.empty(int(cst[C_NR]))
    cand = np.empty(4)
    # the best candidate: (has, ok, converged, rank, command, region)
    solved, ok, r0, r1, it, status = _rotor_try(
        cst, sin, ws, c, a, a_snap, u0, f_ref, tau0x, tau0y, reg_lo, reg_hi,
        False, lo, hi, f_lo, f_hi, p, q, aq, lq, uq, cand, g)
    iters = it
    b_has = solved
    b_ok = ok
    b_conv = status == SOLVED
    b_r0 = r0
    b_r1 = r1
    b_msg = status
    b_lo = reg_lo
    b_hi = reg_hi
    cmd[:] = cand
    if not b_ok and not (reg_lo == f_lo and reg_hi == f_hi):
        delta = f_hi - f_lo
        step = delta / 8.0
        for k in range(8):
            s_lo = k * step + f_lo
            s_hi = (k + 1) * step + f_lo
            if k == 7:
                s_hi = f_hi
            mid = 0.5 * (s_lo + s_hi)
            solved, ok, r0, r1, it, status = _rotor_try(
                cst, sin, ws, c, a, a_snap, u0, max(mid, floor), tau0x, tau0y,
                s_lo, s_hi, True, lo, hi, f_lo, f_hi, p, q, aq, lq, uq, cand,
                g)
            iters += it
            if solved and (r0 < b_r0 or (r0 == b_r0 and r1 < b_r1)):
                b_ok, b_conv, b_r0, b_r1, b_msg = ok, status == SOLVED, r0, r1, status
                b_has, b_lo, b_hi = True, s_lo, s_hi
                cmd[:] = cand
        half = 0.5 * (f_hi - f_lo) / 8.0
    f_max = cst[C_F_MAX]
    f_min = cst[C_F_MIN]
    for _ in range(1 + int(cst[C_REFINE])):
        if not b_has or not b_conv:
            break
        new_ref = max(cmd[0], floor)
        moved = abs(new_ref - f_ref) > 1e-4 * f_ref
        t_max = -math.inf
        t_min = math.inf
        for i in range(4):
            acc = 0.0
            for j in range(4):
                acc += cst[C_AINV + 4 * i + j] * cmd[j]
            t_max = max(t_max, acc)
            t_min = min(t_min, acc)
        at_range = t_max > f_max - 1e-3 or t_min < f_min + 1e-3
        # strictly inside the region (by more than rounding: an answer on a
        # region's end is there to the solver's last bits only)
        tol = 1e-9 * max(1.0, cmd[0])
        interior = ((b_lo + tol < cmd[0] < b_hi - tol)
                    or (b_lo == f_lo and b_hi == f_hi))
        if not moved and not (at_range and half > 1e-3 * f_ref):
            break
        if not moved or interior:
            half *= 0.25
        f_ref = new_ref
        centre = min(max(cmd[0], f_lo), f_hi)
        reg_lo = max(f_lo, centre - half)
        reg_hi = min(f_hi, centre + half)
        solved, ok, r0, r1, it, status = _rotor_try(
            cst, sin, ws, c, a, a_snap, u0, f_ref, cmd[1], cmd[2], reg_lo, reg_hi,
            True, lo, hi, f_lo, f_hi, p, q, aq, lq, uq, cand, g)
        iters += it
        if solved and (r0 < b_r0 or (r0 == b_r0 and r1 < b_r1)):
            b_ok, b_conv, b_r0, b_r1, b_msg = ok, status == SOLVED, r0, r1, status
            b_has, b_lo, b_hi = True, reg_lo, reg_hi
            cmd[:] = cand
    return b_has, b_conv, iters, b_msg


def _attempt(cst, sin, ws, c, a, a_s, u0, lo, hi, buf, cmd, g):
    """
    Solve for the rows tightened by ``buf`` (m); verify on the true rows.

    Writes the command and its rows; returns (has_cmd, verified,
    converged, iters, msg, rescued).
    """
    m = int(cst[C_M])
    n = int(cst[C_NVAR])
    nr = int(cst[C_NR])
    nout = int(cst[C_NOUT])
    ext = int(cst[C_EXT])
    lo_s = np.empty(nr)
    hi_s = np.empty(nr)
    for i in range(nr):         # an open side (a polygon's x, y) stays open
        lo_s[i] = -INF if lo[i] <= -INF else (lo[i] - c[i]) * cst[ext + i] + buf
        hi_s[i] = INF if hi[i] >= INF else (hi[i] - c[i]) * cst[ext + i] - buf
    for i in range(9, nr):
        if (i - 9) % 3 != 2:    # orders 2, 3: the robust term is a constant
            lo_s[i] += abs(a_s[i, 4]) + abs(a_s[i, 5]) + abs(a_s[i, 6])
    nt = 6 + 2 * nout
    a_f = np.empty(nt)
    lo_t = np.empty(nt)
    hi_t = np.empty(nt)
    for k in range(6):
        i = _THRUST_ROWS[k]
        a_f[k] = a_s[i, 0]
        lo_t[k] = lo_s[i]
        hi_t[k] = hi_s[i]
    for j in range(nout):
        for k in range(2):
            i = 9 + 3 * j + k
            a_f[6 + 2 * j + k] = a_s[i, 0]
            lo_t[6 + 2 * j + k] = lo_s[i]
            hi_t[6 + 2 * j + k] = hi_s[i]
    f_lo, f_hi, ok = thrust_interval(a_f, lo_t, hi_t, 0.0, cst)
    if not ok and buf > 0.0:
        f_lo0, f_hi0, ok0 = thrust_interval(a_f, lo_t, hi_t, buf, cst)
        if ok0:
            f_lo = f_lo0
            f_hi = f_hi0
    if f_hi - f_lo < 1e-4 * cst[C_FMAX_BOX]:
        f_lo = f_hi = 0.5 * (f_lo + f_hi)
    sin[S_GATE_BUF] = buf
    if (sin[S_HAS_GATE] != 0.0 and sin[S_GATE_ACTIVE] != 0.0
            and sin[S_GATE_TAU] == 0.0):
        f_lo, f_hi = gate_interval(sin, f_lo, f_hi, buf)
    # the QP of this attempt, from the template
    aq = np.empty((m, n))
    lq = np.empty(m)
    uq = np.empty(m)
    p = np.empty(n)
    q = np.empty(n)
    for i in range(m):
        for j in range(n):
            aq[i, j] = cst[C_QP + n * i + j]
        lq[i] = cst[C_QP + n * m + i]
        uq[i] = cst[C_QP + (n + 1) * m + i]
    for j in range(n):
        p[j] = cst[C_QP + (n + 2) * m + j]
        q[j] = cst[C_QP + (n + 2) * m + n + j]
    a_snap = np.empty((3 + nout, 12))
    for k in range(3):
        i = 3 * k + 2
        uq[k] = hi_s[i]
        lq[3 + k] = lo_s[i]
        for j in range(3):
            a_snap[k, j] = a_s[i, j]
    for j in range(nout):
        i = 9 + 3 * j + 2
        for col in range(4):
            a_snap[3 + j, col] = a_s[i, col]
        a_snap[3 + j, 4] = lo_s[i]
        a_snap[3 + j, 5] = hi_s[i]
        for col in range(6):
            a_snap[3 + j, 6 + col] = a_s[i, 4 + col]
    lq[6] = f_lo
    uq[6] = f_hi
    # f_T* usually sits at an end of the thrust interval when that is what
    # regulates it: start the objective's f_ref there
    f_ref = max(min(max(u0[0], f_lo), f_hi), cst[C_FLOOR])
    has, conv, iters, msg = _solve(cst, sin, ws, c, a, a_snap, u0, f_ref, lo,
                                   hi, f_lo, f_hi, p, q, aq, lq, uq, cmd)
    verified = False
    if has:
        rows_at(c, a, cmd, g)
        verified = violation(g, lo, hi) <= cst[C_TOL]
    rescued = False
    if ws[W_RESCUE] != 0.0 and not (verified and conv) and (
            not conv or ws[W_RESCUE_UNVERIFIED] != 0.0):
        # The solver failed (or, an iterative one, stopped short of the
        # rows): the exact rescue solves the same QPs and decides between
        # a verified command and a relaxation.
        key = ws[W_SOLVER]
        ws[W_SOLVER] = ws[W_RESCUE]
        cmd_r = np.empty(4)
        has_r, conv_r, it_r, msg_r = _solve(cst, sin, ws, c, a, a_snap, u0,
                                            f_ref, lo, hi, f_lo, f_hi, p, q,
                                            aq, lq, uq, cmd_r)
        ws[W_SOLVER] = key
        iters += it_r
        if has_r:
            rescued = True
            has, conv, msg = True, conv_r, msg_r
            cmd[:] = cmd_r
            rows_at(c, a, cmd, g)
            verified = violation(g, lo, hi) <= cst[C_TOL]
    return has, verified, conv, iters, msg, rescued


def _solve(cst, sin, ws, c, a, a_snap, u0, f_ref, lo, hi, f_lo, f_hi, p, q,
           aq, lq, uq, cmd):
    """Solve one attempt's QP for the input model; (has, conv, iters, msg)."""
    if cst[C_ROTORS] != 0.0:
        return _solve_rotors(cst, sin, ws, c, a, a_snap, u0, f_ref, lo, hi,
                             f_lo, f_hi, p, q, aq, lq, uq, cmd)
    return _solve_box(cst, sin, ws, c, a, a_snap, u0, f_ref, f_lo, f_hi, p,
                      q, aq, lq, uq, cmd)


def _solve_rows(cst, sin, ws, c, a, a_s, u0, lo, hi, cmd, g):
    """
    Attempt with the buffer, then (if that fails) without it.

    Writes the command and its rows; returns (has_cmd, verified,
    converged, iters, msg, rescued).
    """
    buf = cst[C_BUF]
    has, ver, conv, iters, msg, res = _attempt(cst, sin, ws, c, a, a_s, u0,
                                               lo, hi, buf, cmd, g)
    if not ver and buf > 0.0:
        # The buffered rows could not be met; the true ones may still be
        # (the buffer only guards against sampling and solver error).
        cmd0 = np.empty(4)
        g0 = np.empty(int(cst[C_NR]))
        att = _attempt(cst, sin, ws, c, a, a_s, u0, lo, hi, 0.0, cmd0, g0)
        iters += att[3]
        has, ver, conv, msg, res, _ = _better(has, ver, conv, msg, res, cmd,
                                              g, att, cmd0, g0, lo, hi)
    return has, ver, conv, iters, msg, res


def _better(has, ver, conv, msg, res, cmd, g, alt, cmd1, g1, lo, hi):
    """
    Keep the better of two solved attempts; the second is ``alt``.

    ``alt`` (has, verified, converged, iters, msg, rescued) with its command
    ``cmd1`` and rows ``g1`` replaces the first (copied into cmd, g) when
    the first has no command, the second is verified, or it violates the
    rows less. Returns the kept (has, verified, converged, msg, rescued)
    and whether it is the second.
    """
    if alt[0] and (not has or alt[1] or violation(g1, lo, hi)
                   < violation(g, lo, hi)):
        cmd[:] = cmd1
        g[:] = g1
        return True, alt[1], alt[2], alt[4], alt[5], True
    return has, ver, conv, msg, res, False


def filter_step(x, u0, t_s, use_obs, last, cst, sin, oprm, ost, ws, out):
    """
    Run the filter's step up to its decision (for ``SafetyFilter.step``).

    Rows, observer, pass-through test, the attempts with and without the
    buffer and, with the rate and gate rows (formed by the caller into
    ``sin``), the solve without them when they cannot be met. Writes
    ``out`` (see the O_* offsets) and the step's torque box and gate state
    into ``sin``; the caller decides the status from them.
    """
    if not math.isfinite(np.sum(x) + np.sum(u0)):
        out[O_KIND] = -1.0
        return
    nr = int(cst[C_NR])
    ext = int(cst[C_EXT])
    o_g, o_lo, o_hi, o_c, o_a, _ = out_offsets(nr)
    c = out[o_c:o_c + nr]
    a = out[o_a:o_a + A_WIDTH * nr].reshape((nr, A_WIDTH))
    lo = out[o_lo:o_lo + nr]
    hi = out[o_hi:o_hi + nr]
    g = out[o_g:o_g + nr]
    cmd = out[O_CMD:O_CMD + 4]
    est = out[O_EST:O_EST + 6]
    t = np.empty(15)
    lifted_rows(x, cst, c, a, t)
    for i in range(9):
        for j in range(3, A_WIDTH):
            a[i, j] = 0.0
    floor_set = sin[S_FLOOR_SET] != 0.0
    tight_max = -math.inf
    if use_obs:
        out[O_OBS] = observer_update(ost, oprm, t_s, x, last, est)
        for i in range(9):
            ax = i // 3
            gain = cst[C_FGAIN + i]
            c[i] = c[i] + gain * est[ax]
            tight = abs(gain) * est[3 + ax]
            r_lo = cst[ext + nr + i]
            if floor_set and i >= 6:
                r_lo = sin[S_FLOOR + i - 6]
            r_hi = cst[ext + 2 * nr + i]
            mid = 0.5 * (r_lo + r_hi)
            lo[i] = min(r_lo + tight, mid)
            hi[i] = max(r_hi - tight, mid)
            tight_max = max(tight_max, (lo[i] - r_lo) * cst[ext + i])
    else:
        out[O_OBS] = -1.0
        est[:] = 0.0
        for i in range(9):
            lo[i] = cst[ext + nr + i]
            hi[i] = cst[ext + 2 * nr + i]
        if floor_set:
            for i in range(6, 9):
                lo[i] = sin[S_FLOOR + i - 6]
        tight_max = 0.0
    if nr > 9:
        output_rows(x, t, est, use_obs, cst, sin, c, a, lo, hi)
        if use_obs:
            for i in range(9, nr):
                if hi[i] < INF:             # an edge
                    tight_max = max(tight_max, (cst[ext + 2 * nr + i] - hi[i])
                                    * cst[ext + i])
                else:                       # an obstacle's, at zero thrust
                    tight_max = max(tight_max, (abs(a[i, 4]) + abs(a[i, 5])
                                                + abs(a[i, 6])) * cst[ext + i])
    out[O_TIGHT] = tight_max
    extra = sin[S_HAS_RATE] != 0.0 or sin[S_HAS_GATE] != 0.0
    sin[S_WITHOUT] = 0.0
    kind = 1.0
    inside = True
    for i in range(4):
        if not (cst[C_UMIN + i] <= u0[i] <= cst[C_UMAX + i]):
            inside = False
    if inside and (cst[C_ROTORS] == 0.0
                   or rotor_violation(u0, cst) <= 1e-9):
        rows_at(c, a, u0, g)
        for i in range(nr):
            if not (lo[i] <= g[i] <= hi[i]):
                inside = False
        if inside and (not extra or extra_residual(sin, u0) == 0.0):
            kind = 0.0
            cmd[:] = u0
            out[O_VERIFIED] = 1.0
            out[O_CONVERGED] = 1.0
            out[O_ITERS] = 0.0
            out[O_MESSAGE] = MSG_NONE
    if kind == 1.0:
        a_s = np.empty((nr, A_WIDTH))
        for i in range(nr):
            for j in range(A_WIDTH):
                a_s[i, j] = a[i, j] * cst[ext + i]
        has, ver, conv, iters, msg, res = _solve_rows(cst, sin, ws, c, a, a_s,
                                                      u0, lo, hi, cmd, g)
        if extra and not (has and ver):
            # The recoverability rows are helpers of the box: they must
            # never cost a box row. Solve again without them; if the box
            # then holds, the step is relaxed (a helper fails) but exact.
            for i in range(4):
                sin[S_TLO + i] = cst[C_UMIN + i]
                sin[S_THI + i] = cst[C_UMAX + i]
            sin[S_GATE_ACTIVE] = 0.0
            cmd1 = np.empty(4)
            g1 = np.empty(int(cst[C_NR]))
            alt = _solve_rows(cst, sin, ws, c, a, a_s, u0, lo, hi, cmd1, g1)
            iters += alt[3]
            has, ver, conv, msg, res, took = _better(
                has, ver, conv, msg, res, cmd, g, alt, cmd1, g1, lo, hi)
            if took:
                sin[S_WITHOUT] = 1.0
        if not has:
            kind = 2.0
        out[O_VERIFIED] = 1.0 if ver else 0.0
        out[O_CONVERGED] = 1.0 if conv else 0.0
        out[O_ITERS] = iters
        out[O_MESSAGE] = msg
        out[O_RESCUED] = 1.0 if res else 0.0
    out[O_KIND] = kind
    if kind != 2.0:
        summarise(cmd, g, lo, hi, est, cst, out)
        out[O_EXTRA] = extra_residual(sin, cmd) if extra else 0.0


def summarise(cmd, g, lo, hi, est, cst, out):
    """
    Write the result's figures for the command: residual, slack, rotors.

    (The step's tightening, O_TIGHT, :func:`filter_step` writes.)
    """
    max_res = 0.0
    slack = -math.inf
    ext = int(cst[C_EXT])
    for i in range(g.shape[0]):
        d = max(lo[i] - g[i], g[i] - hi[i])
        max_res = max(max_res, d)
        slack = max(slack, d * cst[ext + i])
    out[O_MAX_RES] = max_res
    out[O_SLACK] = slack
    out[O_ROTOR] = rotor_violation(cmd, cst)
    n0 = -est[0]
    n1 = -est[1]
    n2 = cst[C_HOVER] - est[2]
    out[O_BEYOND] = (1.0 if math.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
                     > cst[C_TLIM + 1] else 0.0)


#: every kernel of this module, for :func:`..jit.compiled`
KERNELS = ('rows_at', 'violation', 'rotor_violation', 'saturate',
           'realizable', 'yaw_interval', '_row_violation_sum',
           'thrust_interval', 'fill_qp', 'recover', '_qp', '_backend_qp',
           'output_rows', '_neighbor_rows', 'out_offsets',
           '_cost', '_solve_box', '_rotor_try', '_solve_rotors', '_attempt',
           '_solve', '_better', '_solve_rows', 'filter_step', 'summarise',
           'fill_gate_row', 'gate_interval', 'gate_torque', 'extra_residual')


def kernels():
    """
    Return the kernels, compiled with numba when possible (a namespace).

    The step's kernels with those of the modules it calls: the rows
    (:mod:`.barriers`), the observer (:mod:`.observer`), the dense QP
    solver (:mod:`.dense_qp`), the backup law, the mixer and the backup's
    rollouts (:mod:`.recovery`, :mod:`.rotor_set`, and the simulation's
    RK4 and rotor kernels of :mod:`..model.kernels`); see :mod:`..jit`;
    attribute ``compiled`` tells which.
    """
    from ..jit import compiled, loaded
    space = loaded('filter')
    if space is not None:
        # called on every backup command and mixer call: gathering the
        # functions again costs some 50 us, the lookup well under one
        return space
    from . import barriers, dense_qp, observer, recovery, rotor_set
    from ..model import kernels as model_kernels
    funcs = {}
    for module in (barriers, observer, dense_qp, recovery, rotor_set):
        funcs.update((name, getattr(module, name)) for name in module.KERNELS)
    # the backup's rollouts fly the simulation's RK4 and rotor kernels
    funcs.update((name, getattr(model_kernels, name))
                 for name in model_kernels._COMPILED)
    funcs.update((name, globals()[name]) for name in KERNELS)
    return compiled('filter', funcs)


def constants(filt):
    """
    Pack the constant vector ``cst`` of a SafetyFilter (plain Python).

    Reads the filter's model, configuration, rotors and the QP template
    built by ``SafetyFilter._build_problem``.
    """
    cfg = filt.config
    veh = cfg.vehicle
    model = filt.model
    m, n = filt._a_qp.shape
    rot = filt._rotors
    n_rot = rot.rows if rot is not None else 0
    outs = filt._outputs               # (kind, p0, p1, p2, p3) per output
    nr = 9 + 3 * len(outs)
    ext = C_SIZE_FIXED + (n + 2) * m + 2 * n + 4 * n_rot
    cst = np.zeros(ext + 3 * nr + 5 * len(outs))
    cst[:MODEL_SIZE] = model.constants
    cst[C_FGAIN:C_FGAIN + 9] = model.force_gain
    cst[C_NR] = nr
    cst[C_NOUT] = len(outs)
    cst[C_NVAR] = n
    cst[C_I_EXT] = filt._i_ext
    cst[C_EXT] = ext
    cst[C_OBS_G:C_OBS_G + 15] = model.gamma[0, 2:5, :].reshape(15)
    cst[ext:ext + nr] = filt._inv_scale
    cst[ext + nr:ext + 2 * nr] = filt._rows_lower
    cst[ext + 2 * nr:ext + 3 * nr] = filt._rows_upper
    if outs:
        cst[ext + 3 * nr:] = np.asarray(outs, dtype=float).reshape(-1)
    cst[C_UMIN:C_UMIN + 4] = filt._limits[0]
    cst[C_UMAX:C_UMAX + 4] = filt._limits[1]
    cst[C_TLIM:C_TLIM + 2] = filt._thrust_limits
    cst[C_W:C_W + 3] = filt._wt[:3]
    cst[C_FLOOR] = cfg.thrust_floor_n
    cst[C_REFINE] = cfg.objective_refinements
    cst[C_BUF] = cfg.buffer_m
    cst[C_TOL] = cfg.row_tolerance
    cst[C_MAXIT] = cfg.max_iterations
    cst[C_ROTORS] = 1.0 if rot is not None else 0.0
    check = filt._rotor_check
    cst[C_F_MIN] = check.f_min
    cst[C_F_MAX] = check.f_max
    cst[C_ALPHA:C_ALPHA + 4] = check.alpha
    cst[C_BETA:C_BETA + 12] = np.asarray(check.beta).reshape(12)
    cst[C_AINV:C_AINV + 16] = np.asarray(check._inv).reshape(16)
    cst[C_ALLOC:C_ALLOC + 16] = np.asarray(check._a).reshape(16)
    cst[C_HOVER] = veh.hover_thrust_n
    cst[C_FMAX_BOX] = filt._limits[1][0]
    cst[C_M] = m
    cst[C_NROT] = n_rot
    cst[C_I_ROT] = 11
    if filt._gate is not None:
        assert filt._i_gate == m - 1
    base = C_QP
    cst[base:base + n * m] = filt._a_qp.reshape(n * m)
    cst[base + n * m:base + (n + 1) * m] = filt._l_qp
    cst[base + (n + 1) * m:base + (n + 2) * m] = filt._u_qp
    base += (n + 2) * m
    cst[base:base + n] = filt._p_qp
    cst[base + n:base + 2 * n] = filt._q_qp
    if n_rot:
        rows = np.concatenate([rot.proj_g, rot.proj_c[:, None]], axis=1)
        cst[base + 2 * n:ext] = rows.reshape(4 * n_rot)
    return cst
