"""
The safe-set LP: can some admissible command meet every row at a state.

:mod:`.draws` keeps only initial states it finds a margin at; :mod:`.trial`
asks it at the steps the filter flew without its guarantee.
"""

import dataclasses
import math

import numpy as np
from quad_cbf_ros.core.filter.feasibility import row_margin
from scipy.optimize import linprog

#: thrust segments of the rotor-set LP bound
ROTOR_LP_SEGMENTS = 24
#: the safe-set LP must leave at least this margin (m, scaled rows)
LP_MARGIN_MIN = 0.0


def lp_margin(x, model, vehicle):
    """
    Return the largest uniform margin (m, scaled rows) an admissible u achieves.

    As ``test/test_filter.py``'s ``lp_margin`` but for any box, gains and
    vehicle: an LP in (f_T, w_x, w_y, t), ``w = f_T tau``, maximising t
    (capped at 1 m) subject to every order-2..4 row holding with margin t
    and the input box. > 0: some command meets every row strictly.
    """
    c, a = model.lifted_rows(x)
    orders = np.array([2, 3, 4] * 3)
    s = 1.0 / model.q[np.repeat(np.arange(3), 3), orders]
    lo, hi = model.row_lower, model.row_upper
    a_s = a * s[:, None]
    u_min, u_max = vehicle.u_min, vehicle.u_max
    rows = np.zeros((22, 4))
    rhs = np.zeros(22)
    rows[0:9, 0:3] = -a_s
    rows[0:9, 3] = 1.0
    rhs[0:9] = (c - lo) * s
    rows[9:18, 0:3] = a_s
    rows[9:18, 3] = 1.0
    rhs[9:18] = (hi - c) * s
    for j in range(2):                 # f tau_min <= w <= f tau_max
        rows[18 + 2 * j, 0] = -u_max[1 + j]
        rows[18 + 2 * j, 1 + j] = 1.0
        rows[19 + 2 * j, 0] = u_min[1 + j]
        rows[19 + 2 * j, 1 + j] = -1.0
    res = linprog([0.0, 0.0, 0.0, -1.0], A_ub=rows, b_ub=rhs,
                  bounds=[(u_min[0], u_max[0]), (None, None), (None, None),
                          (None, 1.0)], method='highs')
    if res.status != 0:
        raise RuntimeError(f'safe-set LP failed: {res.message}')
    return -float(res.fun)


def safe_set_margin(x, model, vehicle, vehicle_model, result=None, rate=None):
    """
    Return the LP margin (m) of the rows at x for the trial's input set.

    'ideal': :func:`lp_margin` over the input box; 'rotors': the bound of
    :func:`quad_cbf_ros.core.filter.feasibility.row_margin` over the rotor set
    (checked only where the box LP, a superset, leaves a margin). With a
    filter ``result`` the rows are those it enforced: shifted by its
    disturbance estimate, tightened by the estimate's bound. With ``rate``
    (the filter's :class:`~quad_cbf_ros.core.filter.extra_barriers.BodyRateBarrier`)
    the torque box is the step's, tightened by the barrier's bounds as the
    filter tightens it; where they leave no torque in the box, no command
    meets the barrier's row and the margin is -inf. (The flip gate's row
    is not part of the check.)
    """
    if rate is not None:
        lo, hi = vehicle.u_min, vehicle.u_max
        (t_lo, t_hi), b = rate.torque_box(x, (lo, hi))
        if any(rate.empty_axes(b, (lo, hi))):
            return -math.inf
        vehicle = dataclasses.replace(vehicle, u_min=t_lo, u_max=t_hi)
    if vehicle_model == 'ideal':
        return lp_margin(x, model, vehicle)
    force = bound = None
    if result is not None:
        force, bound = result.disturbance_n, result.disturbance_bound_n
    margin = row_margin(x, model, vehicle, 'box', force_n=force, bound_n=bound)
    if margin <= LP_MARGIN_MIN:
        return margin
    return min(margin, row_margin(x, model, vehicle, 'rotors',
                                  segments=ROTOR_LP_SEGMENTS, force_n=force,
                                  bound_n=bound))
