r"""
A dense dual active-set QP solver (Goldfarb-Idnani) for a diagonal Hessian.

Solves::

    minimise    0.5 z' diag(p) z + q' z          (p > 0)
    subject to  l <= A z <= u                    (row-wise; l = u is an
                                                  equality, |bound| >= BIG
                                                  is no bound)

exactly (to rounding): the dual method of Goldfarb and Idnani (1983), as
in quadprog. It starts from the unconstrained minimiser ``-q / p``, adds
the most violated constraint at a time and drops the active constraints
whose multiplier would turn negative, keeping the active normals in a QR
factorisation ``J' N = [R; 0]`` (``J = L^-T Q``, ``L = diag(sqrt(p))``)
updated by Givens rotations. Every iterate is the optimum of the QP on the
constraints in its active set, so the final one is the optimum of the
whole QP, satisfying the active rows to rounding and the others to the
tolerance below (1e-12 relative; a held row, see below, to the iterate's
error bound); an infeasible QP is detected (a violated constraint that no
step can reach), never returned as solved.

A row that the active rows already decide
-----------------------------------------
To add a violated row p (written ``n' z >= b``) the method splits its
normal, ``d = J' n``: the first ``nact`` entries give the dual direction
``r = R^-1 d_1`` (``n = N r`` plus a part outside the span of the active
normals), the others the primal direction ``J_2 d_2``. When the part
outside is nil (``|d_2|^2 <= DEPENDENT_RTOL |d|^2``; always when ``nact =
n``) the active rows fix ``n' z = sum_j r_j n_j' z`` wherever they hold:
no primal step can reach the row. In exact arithmetic that row is then
either met at the iterate (violation 0: it is never added), or its
violation is real and the method drops an active row whose multiplier
runs out (``r_j > 0``), or, with none, proves the QP infeasible.

In floating point the violation of such a row need not be real. The
iterate meets its active rows only to its own error, and that error is not
one rounding of the row but the path's: ``z`` is built by ``z += t dz``
over every step, so its entries carry about ``eps * path``, ``path = max
|z_0| + sum of t * max |dz|``, which the filter's slack-heavy QPs make 1e4
and more (slacks of 1e4, multipliers of 1e9) while the rows themselves are
O(1). At a degenerate vertex -- more rows through the point than free
directions: the projected rotor rows meet by four at the rotor set's
vertices -- a row that holds with equality then evaluates "violated" by a
few 1e-12, beyond ``VIOLATION_RTOL`` (1e-12 of the row's own size, which
knows nothing of the path). Before the fix the method took that noise for
a violation: with no droppable multiplier it reported the (feasible) QP
infeasible -- the two known cases, whose iterate was already DAQP's
optimum to 1e-11 -- and with a multiplier whose ``r_j`` was itself noise
(1e-13 where exactly 0) it took a dual step of ``u_j / r_j = 1e21``,
leaving multipliers of 1e23 and a wrong active set, then an infeasible
verdict, a wrong active set or a suboptimal answer. On 422,741 of the
filter's own QPs (``bench/qp_solvers.py``, ``docs/qp_solver.md``) it
failed 1710 feasible QPs on the first, hinted try and 440 after the step's
unhinted retry. The dependency threshold is not what decides: with
``DEPENDENT_RTOL`` anywhere from 1e-30 to 1e-16 the old method fails the
same QPs (1393 with hints chained without the retry), the fixed one none.

The fix: a dependent row whose violation is within the iterate's error
bound ``HELD_RTOL * (1 + |b| + sum_k |a_k| (|z_k| + path))`` is *held*: it
is implied by the active rows to within that error, so it is not added and
no step is taken for it (its multiplier is 0: the KKT conditions of the
active set are those of the whole QP). Held rows are checked again before
SOLVED is returned; one that has moved beyond the bound is released and
handled as any violated row. Only a violation beyond the bound drives a
dual step or an infeasibility verdict, which are then what they are in
exact arithmetic. ``HELD_RTOL`` = 1e-14 (45 eps): on that corpus the
failures vanish from 1e-16 (741 remain at 1e-17; without holding, the old
method's 1393), and a held row is met to 3.5e-11 of its size (with 1e-12:
to 2.6e-8, 82 answers beyond 1e-9). A QP the old method solved takes the
same path to the same bits unless one of its rows is held.

For the filter's QP (6 variables, 14-26 rows, see :mod:`.filter`) a solve
takes a few iterations and about a microsecond compiled. The function is
plain Python on float64 arrays, compiled by numba with the filter's step
(:func:`.kernel.kernels`, :mod:`..jit`); the same source runs unjitted
otherwise.
"""

import math

import numpy as np

#: a bound of at least this magnitude is no bound (qp.INF is 1e30)
BIG = 1.0e29
#: outcome codes of :func:`qp_solve`
SOLVED = 0
INFEASIBLE = 1
MAX_ITER = 2
INVALID = 3        # non-finite data, or a Hessian entry <= 0
#: a constraint is violated when short by more than this, relative to
#: ``1 + |bound| + sum_j |a_ij z_j|``
VIOLATION_RTOL = 1.0e-12
#: a new normal lies in the span of the active ones when the part of it
#: outside (in the metric of the Hessian) has at most this squared size
#: relative to the whole
DEPENDENT_RTOL = 1.0e-24
#: a row the active rows decide is held (not added) when it is violated
#: by at most this times ``1 + |bound| + sum_k |a_k| (|z_k| + path)``, the
#: iterate's error bound (see the module docstring)
HELD_RTOL = 1.0e-14
#: ``row_side`` of a held row
HELD = 4


def _drop(pos, nact, n, jmat, rmat, act, side, mult, is_eq, row_side):
    """Remove active constraint ``pos``; restore R upper triangular."""
    row_side[act[pos]] = 0
    for k in range(pos, nact - 1):
        for i in range(n):
            rmat[i, k] = rmat[i, k + 1]
        act[k] = act[k + 1]
        side[k] = side[k + 1]
        mult[k] = mult[k + 1]
        is_eq[k] = is_eq[k + 1]
    for i in range(n):
        rmat[i, nact - 1] = 0.0
    for j in range(pos, nact - 1):
        r0 = rmat[j, j]
        r1 = rmat[j + 1, j]
        h = math.sqrt(r0 * r0 + r1 * r1)
        if h == 0.0:
            continue
        c = r0 / h
        s = r1 / h
        for k in range(j, nact - 1):
            t0 = rmat[j, k]
            t1 = rmat[j + 1, k]
            rmat[j, k] = c * t0 + s * t1
            rmat[j + 1, k] = -s * t0 + c * t1
        rmat[j + 1, j] = 0.0
        for i in range(n):
            t0 = jmat[i, j]
            t1 = jmat[i, j + 1]
            jmat[i, j] = c * t0 + s * t1
            jmat[i, j + 1] = -s * t0 + c * t1
    return nact - 1


def _active(nact, act, side, act_out):
    """Write the active set into ``act_out`` (coded as a hint); return its size."""
    for j in range(nact):
        act_out[j] = 2 * act[j] + (0 if side[j] > 0.0 else 1)
    return nact


def _held_tol(a, i, b, x, n, path):
    """Return the error bound of row ``i`` at the iterate (module docstring)."""
    mag = 1.0 + abs(b)
    for k in range(n):
        mag += abs(a[i, k]) * (abs(x[k]) + path)
    return HELD_RTOL * mag


def _held_violation(a, i, lo, hi, x, n, path):
    """Return how far held row ``i`` is beyond its error bound (> 0: released)."""
    ax = 0.0
    for k in range(n):
        ax += a[i, k] * x[k]
    worst = -math.inf
    if lo[i] > -BIG:
        worst = max(worst, lo[i] - ax - _held_tol(a, i, lo[i], x, n, path))
    if hi[i] < BIG:
        worst = max(worst, ax - hi[i] - _held_tol(a, i, hi[i], x, n, path))
    return worst


def _add_row(ip, sgn, eq, nact, n, a, lo, hi, x, jmat, rmat, act, side,
             mult, is_eq, row_side, d, z, r, it, max_iter, path):
    """
    Add constraint ``sgn * a[ip] z >= sgn * bound`` to the active set.

    Takes full steps (constraint added) or partial ones (a blocking
    constraint dropped, then again); a row dependent on the active ones
    with nothing to drop is held if its violation is within the iterate's
    error, else the QP is infeasible (module docstring). ``path[0]``
    accumulates the iterate's path length, ``path[1]`` counts the held
    rows. Returns ``(status, nact, it)``.
    """
    b = lo[ip] if sgn > 0.0 else hi[ip]
    u_new = 0.0
    while True:
        if it >= max_iter:
            return MAX_ITER, nact, it
        it += 1
        # d = J' n_p, z = J_2 d_2 (primal direction), r = R^-1 d_1 (dual)
        dd = 0.0
        for j in range(n):
            acc = 0.0
            for i in range(n):
                acc += jmat[i, j] * a[ip, i]
            d[j] = sgn * acc
            dd += d[j] * d[j]
        zz = 0.0
        for j in range(nact, n):
            zz += d[j] * d[j]
        for i in range(n):
            acc = 0.0
            for j in range(nact, n):
                acc += jmat[i, j] * d[j]
            z[i] = acc
        for j in range(nact - 1, -1, -1):
            acc = d[j]
            for k in range(j + 1, nact):
                acc -= rmat[j, k] * r[k]
            r[j] = acc / rmat[j, j]
        # the longest dual step that keeps every multiplier >= 0
        t1 = math.inf
        k_drop = -1
        for j in range(nact):
            if not is_eq[j] and r[j] > 0.0:
                ratio = mult[j] / r[j]
                if ratio < t1:
                    t1 = ratio
                    k_drop = j
        # the full step onto the constraint
        ax = 0.0
        for i in range(n):
            ax += a[ip, i] * x[i]
        s_p = sgn * ax - sgn * b
        if zz <= DEPENDENT_RTOL * dd:
            t2 = math.inf
            # n_p = N r: the active rows fix this one's value; violated
            # within the iterate's error it holds (module docstring)
            if -s_p <= _held_tol(a, ip, b, x, n, path[0]):
                row_side[ip] = HELD
                path[1] += 1.0
                return SOLVED, nact, it
        else:
            t2 = max(-s_p, 0.0) / zz
        if t2 == math.inf:
            if t1 == math.inf:
                return INFEASIBLE, nact, it
            for j in range(nact):
                mult[j] -= t1 * r[j]
            u_new += t1
            nact = _drop(k_drop, nact, n, jmat, rmat, act, side, mult,
                         is_eq, row_side)
            continue
        t = t2 if t2 <= t1 else t1
        zmax = 0.0
        for i in range(n):
            x[i] += t * z[i]
            zmax = max(zmax, abs(z[i]))
        path[0] += t * zmax
        for j in range(nact):
            mult[j] -= t * r[j]
        u_new += t
        if t2 <= t1:
            # full step: rotate d so that only d[0..nact] is non-zero
            for j in range(n - 1, nact, -1):
                d0 = d[j - 1]
                d1 = d[j]
                h = math.sqrt(d0 * d0 + d1 * d1)
                if h == 0.0:
                    continue
                c = d0 / h
                s = d1 / h
                d[j - 1] = h
                d[j] = 0.0
                for i in range(n):
                    t0 = jmat[i, j - 1]
                    t1_ = jmat[i, j]
                    jmat[i, j - 1] = c * t0 + s * t1_
                    jmat[i, j] = -s * t0 + c * t1_
            for j in range(nact + 1):
                rmat[j, nact] = d[j]
            act[nact] = ip
            side[nact] = sgn
            mult[nact] = u_new
            is_eq[nact] = eq
            row_side[ip] = 3 if eq else (1 if sgn > 0.0 else 2)
            return SOLVED, nact + 1, it
        nact = _drop(k_drop, nact, n, jmat, rmat, act, side, mult, is_eq,
                     row_side)


def _row_at(a, i, x, n):
    """Return row i at x, ``a_i . x``, and its scale ``1 + sum_k |a_ik x_k|``."""
    ax = 0.0
    mag = 1.0
    for k in range(n):
        v = a[i, k] * x[k]
        ax += v
        mag += abs(v)
    return ax, mag


def qp_solve(p, q, a, lo, hi, m, max_iter, x, hint, n_hint, act_out):
    """
    Solve the QP of the module docstring on the first ``m`` rows.

    Parameters
    ----------
    p, q : ndarray (n,)
        The diagonal of the Hessian (> 0) and the linear term.
    a : ndarray (>= m, n)
        The rows, dense.
    lo, hi : ndarray (>= m,)
        Their bounds (``|bound| >= BIG``: none; ``lo = hi``: equality).
    m : int
        Rows used.
    max_iter : int
        Largest number of active-set changes.
    x : ndarray (n,)
        Written: the solution (the last iterate if not SOLVED).
    hint : ndarray of int64
        Constraints to try first, ``2 * row + side`` (side 0: the lower
        bound, 1: the upper), e.g. the last solve's active set: each is
        added, in order, if it is violated at the time. Any order of
        violated constraints is a valid dual active-set path, so in exact
        arithmetic a hint changes the number of iterations, not the answer
        (in floating point a hinted path on nearly dependent rows can end
        infeasible: the caller, ``_qp``, then solves again unhinted).
    n_hint : int
        Entries of ``hint`` used.
    act_out : ndarray of int64 (>= n,)
        Written: the final active set, coded as ``hint``.

    Returns
    -------
    (int, int, int)
        Outcome (SOLVED, INFEASIBLE, MAX_ITER or INVALID), iterations, and
        the size of the active set written to ``act_out``.

    """
    n = p.shape[0]
    for i in range(n):
        if not (math.isfinite(q[i]) and p[i] > 0.0 and p[i] < math.inf):
            return INVALID, 0, 0
    for i in range(m):
        if math.isnan(lo[i]) or math.isnan(hi[i]):
            return INVALID, 0, 0
        for k in range(n):
            if not math.isfinite(a[i, k]):
                return INVALID, 0, 0
    jmat = np.zeros((n, n))
    rmat = np.zeros((n, n))
    act = np.zeros(n, dtype=np.int64)
    side = np.zeros(n)
    mult = np.zeros(n)
    is_eq = np.zeros(n, dtype=np.bool_)
    row_side = np.zeros(m, dtype=np.int64)    # 0 inactive, 1 lo, 2 hi, 3 eq
    d = np.zeros(n)
    z = np.zeros(n)
    r = np.zeros(n)
    path = np.zeros(2)          # max |x_0| + sum of t max |dz|; rows held
    for i in range(n):
        jmat[i, i] = 1.0 / math.sqrt(p[i])
        x[i] = -q[i] / p[i]
        path[0] = max(path[0], abs(x[i]))
    nact = 0
    it = 0
    # equalities first: they are never dropped
    for i in range(m):
        if lo[i] == hi[i] and abs(lo[i]) < BIG and nact < n:
            ax = 0.0
            for k in range(n):
                ax += a[i, k] * x[k]
            sgn = -1.0 if ax > lo[i] else 1.0
            status, nact, it = _add_row(i, sgn, True, nact, n, a, lo, hi,
                                        x, jmat, rmat, act, side, mult,
                                        is_eq, row_side, d, z, r, it,
                                        max_iter, path)
            if status != SOLVED:
                return status, it, _active(nact, act, side, act_out)
    for h in range(n_hint):
        i = hint[h] // 2
        if i >= m or row_side[i] != 0 or nact >= n:
            continue
        up = hint[h] % 2 == 1
        b = hi[i] if up else lo[i]
        if abs(b) >= BIG:
            continue
        ax, mag = _row_at(a, i, x, n)
        s = b - ax if up else ax - b
        if s < -VIOLATION_RTOL * (mag + abs(b)):
            status, nact, it = _add_row(i, -1.0 if up else 1.0, False, nact,
                                        n, a, lo, hi, x, jmat, rmat, act,
                                        side, mult, is_eq, row_side, d, z, r,
                                        it, max_iter, path)
            if status != SOLVED:
                return status, it, _active(nact, act, side, act_out)
    while True:
        worst = 0.0
        ip = -1
        sgn = 1.0
        for i in range(m):
            if row_side[i] != 0:
                continue
            ax, mag = _row_at(a, i, x, n)
            if lo[i] > -BIG:
                s = ax - lo[i]
                if s < -VIOLATION_RTOL * (mag + abs(lo[i])) and s < worst:
                    worst = s
                    ip = i
                    sgn = 1.0
            if hi[i] < BIG:
                s = hi[i] - ax
                if s < -VIOLATION_RTOL * (mag + abs(hi[i])) and s < worst:
                    worst = s
                    ip = i
                    sgn = -1.0
        if ip < 0:
            # a held row must still be within the iterate's error; one that
            # is not is released (and then added, or a certificate)
            released = False
            for i in range(m if path[1] > 0.0 else 0):
                if row_side[i] == HELD and _held_violation(
                        a, i, lo, hi, x, n, path[0]) > 0.0:
                    row_side[i] = 0
                    path[1] -= 1.0
                    released = True
            if not released:
                return SOLVED, it, _active(nact, act, side, act_out)
            continue
        status, nact, it = _add_row(ip, sgn, False, nact, n, a, lo, hi, x,
                                    jmat, rmat, act, side, mult, is_eq,
                                    row_side, d, z, r, it, max_iter, path)
        if status != SOLVED:
            return status, it, _active(nact, act, side, act_out)


#: the solver's kernels, for :func:`..jit.compiled` (with the step's)
KERNELS = ('qp_solve', '_row_at', '_active', '_add_row', '_drop', '_held_tol',
           '_held_violation')
