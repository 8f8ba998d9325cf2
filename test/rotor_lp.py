"""
A proof of infeasibility for the filter's rows over the rotor input set.

For a state x, :func:`rotor_margin` returns an upper bound on the largest
uniform margin (m, rows divided by Q_k) with which any command that the
vehicle's rotors can make (and that lies in the input box) meets every CBF
row of orders 2..4. It works in the filter's lifted variables
``(f_T, w = f_T tau)``, where every CBF row is affine, and splits the thrust
range into short segments; on each it solves an LP with an *outer*
approximation of the (projected) rotor set:

* a projected rotor row ``g0 f^2 + g . w <= c f`` with ``g0 > 0`` is implied
  by the true one through ``f^2 >= 2 t f - t^2`` (tangents at three points
  of the segment), with ``g0 < 0`` through ``f^2 <= (a + b) f - a b`` (the
  segment's secant);
* the torque box ``f tau_min <= w <= f tau_max`` is exact.

Every realizable command maps into some segment's LP, so the largest LP
margin bounds the true one from above: a bound <= 0 proves that no
realizable command meets the rows. Independent of the filter's code but for
the row data (``BarrierModel.lifted_rows``) and the projection of the rotor
set (checked against an LP over tau_z in test_rotor_filter.py).
"""

import numpy as np
from quad_cbf_ros.core.barriers import BarrierModel
from quad_cbf_ros.core.rotor_set import RotorInputSet
from scipy.optimize import linprog


def rotor_margin(x, box, gains, vehicle, segments=48):
    """Return the upper bound (m) described in the module docstring."""
    model = BarrierModel(box, gains, vehicle)
    c, a = model.lifted_rows(np.asarray(x, dtype=float))
    orders = np.array([2, 3, 4] * 3)
    scale = 1.0 / model.q[np.repeat(np.arange(3), 3), orders]
    a_s = a * scale[:, None]
    lo = (model.row_lower - c) * scale
    hi = (model.row_upper - c) * scale
    rot = RotorInputSet(vehicle)
    g, cc = rot.proj_g, rot.proj_c
    t_lo, t_hi = vehicle.u_min, vehicle.u_max
    f_min = max(t_lo[0], rot.thrust_range[0])
    f_max = min(t_hi[0], rot.thrust_range[1])
    best = -np.inf
    edges = np.linspace(f_min, f_max, segments + 1)
    for sa, sb in zip(edges[:-1], edges[1:]):
        rows, rhs = [], []
        for i in range(9):                  # variables (f, wx, wy, t)
            rows.append([*(-a_s[i]), 1.0])
            rhs.append(-lo[i])
            rows.append([*a_s[i], 1.0])
            rhs.append(hi[i])
        for j in (1, 2):                    # torque box, exact
            e = [0.0, 0.0]
            e[j - 1] = 1.0
            rows.append([-t_hi[j], *e, 0.0])
            rhs.append(0.0)
            rows.append([t_lo[j], *(-np.array(e)), 0.0])
            rhs.append(0.0)
        for (g0, gx, gy), ck in zip(g, cc):
            if g0 > 0.0:
                for t in (sa, 0.5 * (sa + sb), sb):
                    # g0 (2 t f - t^2) + g.w <= c f
                    rows.append([2.0 * g0 * t - ck, gx, gy, 0.0])
                    rhs.append(g0 * t * t)
            elif g0 < 0.0:
                # g0 ((a + b) f - a b) + g.w <= c f
                rows.append([g0 * (sa + sb) - ck, gx, gy, 0.0])
                rhs.append(g0 * sa * sb)
            else:
                rows.append([-ck, gx, gy, 0.0])
                rhs.append(0.0)
        res = linprog([0.0, 0.0, 0.0, -1.0], A_ub=rows, b_ub=rhs,
                      bounds=[(sa, sb), (None, None), (None, None),
                              (None, 10.0)], method='highs')
        if res.status == 0:
            best = max(best, -res.fun)
        elif res.status != 2:               # 2: infeasible segment
            raise AssertionError(res.message)
    return best
