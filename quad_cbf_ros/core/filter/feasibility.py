"""
Whether any admissible command meets the filter's rows: an LP bound.

For a state x, :func:`row_margin` returns the largest uniform margin (m,
rows divided by Q_k) with which some command meets every CBF row of orders
2..4, or an upper bound of it. It works in the filter's lifted variables
``(f_T, w = f_T tau_x, tau_y)``, where every CBF row is affine:

* ``input_model='box'``: one LP over the input box (``f tau_min <= w <=
  f tau_max``, exact); its optimum is the margin itself;
* ``'rotors'``: the thrust range is split into segments and each gets an LP
  with an *outer* approximation of the rotor set projected onto
  ``(f_T, tau_x, tau_y)`` (:class:`.rotor_set.RotorInputSet`): a projected
  row ``g0 f^2 + g . w <= c f`` is implied by the true one through
  ``f^2 >= 2 t f - t^2`` (tangents at three points of the segment) when
  ``g0 > 0`` and through the segment's secant when ``g0 < 0``. Every
  realizable command lies in some segment's LP, so the largest LP optimum
  bounds the true margin from above; a bound <= 0 proves that no
  realizable command meets the rows.

Uses scipy (HiGHS); meant for tests, campaigns and diagnostics, not for the
filter's hot path. Independent of :mod:`.filter` but for the row data
(:meth:`.barriers.BarrierModel.lifted_rows`) and the rotor projection.
"""

import numpy as np

from .rotor_set import RotorInputSet

#: the margin is capped here (m): the LPs stay bounded
MARGIN_CAP_M = 10.0


def _row_data(x, model, force_n=None, bound_n=None):
    c, a = model.lifted_rows(np.asarray(x, dtype=float))
    axis = np.repeat(np.arange(3), 3)
    lo, hi = model.row_lower, model.row_upper
    if force_n is not None:            # the filter's robust rows (observer)
        c = c + model.force_gain * np.asarray(force_n, dtype=float)[axis]
        tight = np.abs(model.force_gain) * np.asarray(bound_n, dtype=float)[axis]
        lo, hi = lo + tight, hi - tight
    orders = np.array([2, 3, 4] * 3)
    scale = 1.0 / model.q[axis, orders]
    a_s = a * scale[:, None]
    return a_s, (lo - c) * scale, (hi - c) * scale


def _base_rows(a_s, lo, hi, vehicle):
    """Rows (variables f, w_x, w_y, t): CBF rows with margin, torque box."""
    t_lo, t_hi = vehicle.u_min, vehicle.u_max
    rows, rhs = [], []
    for i in range(9):
        rows.append([*(-a_s[i]), 1.0])
        rhs.append(-lo[i])
        rows.append([*a_s[i], 1.0])
        rhs.append(hi[i])
    for j in (1, 2):
        e = [0.0, 0.0]
        e[j - 1] = 1.0
        rows.append([-t_hi[j], *e, 0.0])
        rhs.append(0.0)
        rows.append([t_lo[j], *(-np.array(e)), 0.0])
        rhs.append(0.0)
    return rows, rhs


def row_margin(x, model, vehicle, input_model='rotors', segments=48,
               force_n=None, bound_n=None):
    """
    Return the margin bound (m) of the module docstring, -inf if none.

    Parameters
    ----------
    x : array (13,)
        Flat state.
    model : BarrierModel
        The rows (box, gains, vehicle) of the filter.
    vehicle : VehicleParams
        The input box and, with 'rotors', the rotors.
    input_model : str
        'rotors' or 'box', as ``FilterConfig.input_model``.
    segments : int
        Thrust segments of the rotor bound.
    force_n, bound_n : array (3,), optional
        The filter's disturbance estimate and its bound (world frame, N,
        ``FilterResult.disturbance_n`` / ``disturbance_bound_n``): the rows
        are then those the filter enforces, shifted and tightened.

    """
    from scipy.optimize import linprog
    a_s, lo, hi = _row_data(x, model, force_n, bound_n)
    base, base_rhs = _base_rows(a_s, lo, hi, vehicle)
    f_min, f_max = vehicle.u_min[0], vehicle.u_max[0]
    if input_model == 'box':
        edges = [f_min, f_max]
        rot = None
    else:
        rot = RotorInputSet(vehicle)
        f_min = max(f_min, rot.thrust_range[0])
        f_max = min(f_max, rot.thrust_range[1])
        edges = np.linspace(f_min, f_max, segments + 1).tolist()
    best = -np.inf
    for sa, sb in zip(edges[:-1], edges[1:]):
        rows, rhs = list(base), list(base_rhs)
        if rot is not None:
            for (g0, gx, gy), ck in zip(rot.proj_g, rot.proj_c):
                if g0 > 0.0:
                    for t in (sa, 0.5 * (sa + sb), sb):
                        rows.append([2.0 * g0 * t - ck, gx, gy, 0.0])
                        rhs.append(g0 * t * t)
                elif g0 < 0.0:
                    rows.append([g0 * (sa + sb) - ck, gx, gy, 0.0])
                    rhs.append(g0 * sa * sb)
                else:
                    rows.append([-ck, gx, gy, 0.0])
                    rhs.append(0.0)
        res = linprog([0.0, 0.0, 0.0, -1.0], A_ub=rows, b_ub=rhs,
                      bounds=[(sa, sb), (None, None), (None, None),
                              (None, MARGIN_CAP_M)], method='highs')
        if res.status == 0:
            best = max(best, -float(res.fun))
        elif res.status != 2:              # 2: this segment is infeasible
            raise RuntimeError(f'row-margin LP failed: {res.message}')
    return best
