"""
One trial: what it draws from its seed, flown by the filter and RK4.

The nominal and the filter run at :data:`CONTROL_RATE_HZ`, the command is
held over :data:`SUBSTEPS` RK4 steps and the box violation is measured
after each of them. A trial that leaves its box (by more than
:data:`VIOLATION_THRESHOLD_M`) also gets the physical limit of its start
(:mod:`.oracle`): the least excursion an optimal flight of its vehicle
achieved, and the filter's excess over it.
"""

import dataclasses
import math
import time

import numpy as np
from quad_cbf_ros.core.filter.barriers import BarrierModel
from quad_cbf_ros.core.filter.extra_barriers import BodyRateBarrier
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.actuator import make_actuator
from quad_cbf_ros.core.model.dynamics import rk4_step_fast

from .draws import draw_box, draw_gains, draw_initial_state, draw_vehicle
from .fence import (draw_fence_setup, draw_fence_state, FENCE_KIND, measure_set,
                    probe_filter, SetMeter, STARTUP_S)
from .nominals import draw_fence_nominal, draw_nominal
from .oracle import trial_limit
from .pair import PAIR_KIND, run_pair_trial
from .safe_set import safe_set_margin

CONTROL_RATE_HZ = 200.0
SUBSTEPS = 5                       # RK4 at 1 kHz
VIOLATION_THRESHOLD_M = 1.0e-3     # a trial "violates" beyond this
#: what a trial flies (see run_trial)
VEHICLE_MODELS = ('rotors', 'ideal')
#: steps without the guarantee that are checked with the LP, per trial
MAX_LP_CHECKS = 50
#: an LP margin above this (m) means the rows could have been met
FEASIBLE_MARGIN_M = 1.0e-6
#: limit_status of a trial whose limit was not computed: it stayed inside
#: (its limit is 0, no solve needed), or the campaign ran without limits
LIMIT_INSIDE, LIMIT_OFF = 'inside', 'off'


def build_trial(seed, duration_s=None, kind=None, vehicle_model='rotors'):
    """
    Draw everything of trial ``seed``; return a dict of its ingredients.

    Independent generators (spawned from the seed) draw the set-up, the
    nominal and the initial state, so the parts do not shift each other.
    ``kind`` :data:`.fence.FENCE_KIND` draws a fence trial instead
    (:func:`build_fence_trial`).
    """
    if kind == FENCE_KIND:
        return build_fence_trial(seed, duration_s, vehicle_model)
    ss = np.random.SeedSequence(int(seed))
    r_setup, r_nominal, r_state = (np.random.default_rng(s)
                                   for s in ss.spawn(3))
    box = draw_box(r_setup)
    gains = draw_gains(r_setup)
    vehicle = draw_vehicle(r_setup)
    drawn_duration = float(r_setup.uniform(5.0, 10.0))
    duration = drawn_duration if duration_s is None else float(duration_s)
    model = BarrierModel(box, gains, vehicle)
    x0, margin, rej_01, rej_lp = draw_initial_state(r_state, box, model,
                                                    vehicle, vehicle_model)
    nominal, kind, info = draw_nominal(r_nominal, box, vehicle, duration,
                                       kind)
    return {'box': box, 'gains': gains, 'vehicle': vehicle,
            'duration_s': duration, 'model': model, 'x0': x0,
            'lp_margin_m': margin, 'rejected_c01': rej_01,
            'rejected_lp': rej_lp, 'nominal': nominal, 'kind': kind,
            'nominal_info': info}


def build_fence_trial(seed, duration_s=None, vehicle_model='rotors'):
    """
    Draw fence trial ``seed`` (:mod:`.fence`); return its ingredients.

    As :func:`build_trial`'s, and: 'geofence', 'obstacles', 'radius_m'
    (the vehicle's), 'safe_set' (what the trial is scored on:
    :func:`.fence.measure_set`), 'fence_nominal' (the nominal's sub-kind,
    :data:`.nominals.FENCE_NOMINALS`); 'box' is the bounding box of that
    set, 'model' the barrier model of its floor and ceiling, 'lp_margin_m'
    None (the initial state is checked by a probe filter, not the LP) and
    'rejected_lp' the draws the probe found no command for.
    """
    ss = np.random.SeedSequence(int(seed))
    r_setup, r_nominal, r_state = (np.random.default_rng(s)
                                   for s in ss.spawn(3))
    gains = draw_gains(r_setup)
    vehicle = draw_vehicle(r_setup)
    drawn_duration = float(r_setup.uniform(5.0, 10.0))
    duration = drawn_duration if duration_s is None else float(duration_s)
    geofence, obstacles, radius = draw_fence_setup(r_setup, vehicle)
    vehicle = dataclasses.replace(vehicle, radius_m=radius)
    probe = probe_filter(gains, vehicle, geofence, obstacles, vehicle_model)
    sset = measure_set(geofence, obstacles, radius)
    x0, rej_01, rej_rows = draw_fence_state(r_state, probe.safe_set, probe,
                                            vehicle)
    nominal, sub, info = draw_fence_nominal(r_nominal, sset, vehicle,
                                            duration, x0)
    return {'box': sset.box, 'gains': gains, 'vehicle': vehicle,
            'duration_s': duration, 'model': probe.model, 'x0': x0,
            'lp_margin_m': None, 'rejected_c01': rej_01,
            'rejected_lp': rej_rows, 'nominal': nominal, 'kind': FENCE_KIND,
            'nominal_info': info, 'geofence': geofence,
            'obstacles': obstacles, 'radius_m': radius, 'safe_set': sset,
            'fence_nominal': sub}


def _violation(r, lo, hi):
    """Return (Euclidean distance outside the box, smallest face margin)."""
    out = 0.0
    margin = math.inf
    for ri, li, hi_ in zip(r, lo, hi):
        d = li - ri if ri < li else (ri - hi_ if ri > hi_ else 0.0)
        out += d * d
        margin = min(margin, ri - li, hi_ - ri)
    return math.sqrt(out), margin


def run_trial(seed, duration_s=None, solver='dense', trace=False, kind=None,
              vehicle_model='rotors', filter_options=(), limit=True):
    """
    Simulate trial ``seed``; return its record (a JSON-able dict).

    ``vehicle_model``: 'rotors' (default) flies the drawn vehicle's four
    rotors (through ``core.actuator``) with the filter's default
    configuration (rotor input set, disturbance observer fed the state's
    time); 'ideal' applies the commanded wrench and filters on the input
    box without the observer, as the paper does.
    ``filter_options``: (name, value) pairs of FilterConfig fields that
    replace its defaults (e.g. ``(('recovery', 'least_violation'),)``).
    ``kind`` forces the nominal's kind (see :func:`draw_nominal`). With
    ``trace`` the record also holds 'trace': per physics step the time,
    the control step's status and the barriers v_0..v_4 (m) of every face
    with the held command.
    With ``limit`` (default), a trial outside its box by more than
    :data:`VIOLATION_THRESHOLD_M` gets the physical limit of its start
    (:func:`.oracle.trial_limit`, same vehicle model and duration):
    'limit_m' (None when unknown), 'excess_m' (the trial's
    'max_violation_m' minus 'limit_m', None when unknown), 'limit_status'
    ('viable', 'excursion' or 'unknown') and the solve's details; a trial
    that stayed inside has 'limit_m' and 'excess_m' None and 'limit_status'
    :data:`LIMIT_INSIDE` (nothing to compare), :data:`LIMIT_OFF` without
    ``limit``.

    A fence trial (``kind`` :data:`.fence.FENCE_KIND`) flies its prism and
    obstacles and is scored with :meth:`SafeSet.violation` of its set
    (:func:`.fence.measure_set`): 'max_violation_m', 'final_violation_m'
    and the limit are that; 'min_face_margin_m' is the smallest signed
    distance to a face or an obstacle's surface; 'min_barrier_m' is
    ``FilterResult.min_barrier`` (row units, every face and obstacle); the
    LP check of steps without the guarantee is the box's and is skipped
    ('lost_but_feasible_t_s' empty). Its record adds 'geofence',
    'obstacles', 'radius_m', 'fence_nominal', 'fence_violation_m' and
    'obstacle_penetration_m' (their peaks over the run),
    'relaxed_after_startup_steps' (relaxed steps from
    :data:`.fence.STARTUP_S` on) and 'startup_relaxed_only'.
    """
    if kind == PAIR_KIND:
        return run_pair_trial(seed, duration_s, solver, vehicle_model, filter_options)
    wall0 = time.perf_counter()
    tr = build_trial(seed, duration_s, kind, vehicle_model)
    box, vehicle, model = tr['box'], tr['vehicle'], tr['model']
    ideal = vehicle_model == 'ideal'
    fence = tr['kind'] == FENCE_KIND
    where = ({'geofence': tr['geofence'], 'obstacles': tr['obstacles']}
             if fence else {'box': box})
    filt = SafetyFilter(FilterConfig(
        gains=tr['gains'], vehicle=vehicle, solver=solver,
        input_model='box' if ideal else 'rotors', **where,
        **dict(filter_options)))
    meter = SetMeter(tr['safe_set']) if fence else None
    # the LP check asks the rows the filter enforced: with its rate barrier
    omega_max = filt.config.rate_limit()
    rate = (BodyRateBarrier(omega_max, filt.config.rate_gain, vehicle)
            if omega_max is not None else None)
    max_fence = max_pen = 0.0
    late_relaxed = 0
    nominal = tr['nominal']
    # Q_k of every (face, order): barriers / q_fo are in metres
    q_fo = np.repeat(model.q, 2, axis=0)
    lo, hi = box.min_m, box.max_m
    dt_c = 1.0 / CONTROL_RATE_HZ
    dt_p = dt_c / SUBSTEPS
    actuator = make_actuator('wrench' if ideal else 'rotors', vehicle, dt_p)
    n = int(round(tr['duration_s'] * CONTROL_RATE_HZ))
    x = tr['x0'].copy()
    counts = {s.value: 0 for s in FilterStatus}
    max_viol, max_viol_t = 0.0, 0.0
    if fence:
        min_margin = meter.measure(x[0:3])[3]
    else:
        min_margin = _violation(x[0:3].tolist(), lo, hi)[1]
    min_barrier = math.inf
    max_slack = 0.0
    max_tilt = 0.0
    guarantee_all = True
    first_relaxed_t = None
    first_fallback_t = None
    first_lost_t = None
    rescued = 0
    max_solve = 0.0
    lp_checks = 0
    first_lost_margin = None
    unneeded = []
    trace_rows = [] if trace else None
    for k in range(n):
        t = k * dt_c
        u0 = np.asarray(nominal(t, x), dtype=float)
        res = filt.step(x, u0, t_s=None if ideal else t)
        counts[res.status.value] += 1
        rescued += res.rescued
        max_solve = max(max_solve, res.solve_time_s)
        if not res.guarantee:
            guarantee_all = False
        if res.status is FilterStatus.RELAXED and first_relaxed_t is None:
            first_relaxed_t = t
        if res.status is FilterStatus.RELAXED and t >= STARTUP_S:
            late_relaxed += 1
        if res.status is FilterStatus.FALLBACK and first_fallback_t is None:
            first_fallback_t = t
        if not res.guarantee and first_lost_t is None:
            first_lost_t = t
        if not res.guarantee and lp_checks < MAX_LP_CHECKS and not fence:
            # was some admissible command able to meet every row here?
            lp_checks += 1
            m = safe_set_margin(x, model, vehicle, vehicle_model, res, rate)
            if first_lost_margin is None:
                first_lost_margin = m
            if m > FEASIBLE_MARGIN_M:
                unneeded.append(round(t, 6))
        max_slack = max(max_slack, res.slack_m)
        if fence:
            min_barrier = min(min_barrier, res.min_barrier)
        else:
            min_barrier = min(min_barrier, float((res.barriers / q_fo).min()))
        cmd = res.command
        if trace:
            trace_rows.append((t, t, k, res.status.value, res.slack_m,
                               model.barrier_values(x, cmd) / q_fo, x.copy(),
                               cmd.copy(), u0))
        for j, wrench in enumerate(actuator.wrenches(cmd, SUBSTEPS)):
            x = rk4_step_fast(x, wrench, dt_p, vehicle)
            if fence:
                viol, f_viol, pen, margin = meter.measure(x[0:3])
                max_fence, max_pen = max(max_fence, f_viol), max(max_pen, pen)
            else:
                viol, margin = _violation(x[0:3].tolist(), lo, hi)
            min_margin = min(min_margin, margin)
            if viol > max_viol:
                max_viol, max_viol_t = viol, t + (j + 1) * dt_p
            qx, qy = float(x[6]), float(x[7])
            max_tilt = max(max_tilt, math.acos(
                max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy)))))
            if trace:
                trace_rows.append((t + (j + 1) * dt_p, t, k, res.status.value,
                                   res.slack_m,
                                   model.barrier_values(x, cmd) / q_fo,
                                   x.copy(), cmd.copy(), u0))
    if fence:
        final_viol = meter.measure(x[0:3])[0]
    else:
        final_viol = _violation(x[0:3].tolist(), lo, hi)[0]
    veh = vehicle
    record = {
        'seed': int(seed),
        'vehicle_model': vehicle_model,
        'filter_options': dict(filter_options),
        'kind': tr['kind'],
        'nominal': tr['nominal_info'],
        'duration_s': tr['duration_s'],
        'solver': solver,
        'box': {'min_m': list(box.min_m), 'max_m': list(box.max_m)},
        'gains': {'p_xy': list(tr['gains'].p_xy), 'p_z': list(tr['gains'].p_z)},
        'vehicle': {'mass_kg': veh.mass_kg,
                    'inertia_kgm2': list(veh.inertia_kgm2),
                    'u_min': list(veh.u_min), 'u_max': list(veh.u_max)},
        'initial_state': tr['x0'].tolist(),
        'initial_lp_margin_m': tr['lp_margin_m'],
        'rejected_c01': tr['rejected_c01'],
        'rejected_lp': tr['rejected_lp'],
        'max_violation_m': max_viol,
        'max_violation_t_s': max_viol_t,
        'final_violation_m': final_viol,
        'min_face_margin_m': min_margin,
        'min_barrier_m': min_barrier,
        'relaxed': counts['relaxed'] > 0,
        'relaxed_steps': counts['relaxed'],
        'first_relaxed_t_s': first_relaxed_t,
        'max_slack_m': max_slack,
        'fallback_steps': counts['fallback'],
        'first_fallback_t_s': first_fallback_t,
        'first_lost_guarantee_t_s': first_lost_t,
        'first_lost_lp_margin_m': first_lost_margin,
        'lost_steps_lp_checked': lp_checks,
        'lost_but_feasible_t_s': unneeded,
        'active_steps': counts['active'],
        'pass_through_steps': counts['pass_through'],
        'rescued_steps': int(rescued),
        'guarantee_every_step': guarantee_all,
        'max_tilt_deg': math.degrees(max_tilt),
        'control_steps': n,
        'max_step_time_s': max_solve,
        'wall_s': time.perf_counter() - wall0,
    }
    if fence:
        record.update(_fence_fields(tr, max_fence, max_pen, counts['relaxed'],
                                    late_relaxed))
    record.update(_limit_fields(tr, vehicle_model, max_viol, limit))
    if trace:
        record['trace'] = trace_rows
    return record


def _fence_fields(tr, max_fence, max_pen, relaxed_steps, late_relaxed):
    """Return the fields a fence trial's record adds (see :func:`run_trial`)."""
    geo, obs = tr['geofence'], tr['obstacles']
    return {
        'geofence': {'polygon_xy_m': list(geo.polygon_xy_m),
                     'z_min_m': geo.z_min_m, 'z_max_m': geo.z_max_m},
        'obstacles': {'spheres_m': list(obs.spheres_m),
                      'cylinders_m': list(obs.cylinders_m)},
        'radius_m': tr['radius_m'],
        'fence_nominal': tr['fence_nominal'],
        'fence_violation_m': max_fence,
        'obstacle_penetration_m': max_pen,
        'relaxed_after_startup_steps': late_relaxed,
        'startup_relaxed_only': relaxed_steps > 0 and late_relaxed == 0,
    }


def _limit_fields(tr, vehicle_model, max_viol, limit):
    """Return the record's physical-limit fields (see :func:`run_trial`)."""
    if not limit or max_viol <= VIOLATION_THRESHOLD_M:
        return {'limit_m': None, 'excess_m': None,
                'limit_status': LIMIT_OFF if not limit else LIMIT_INSIDE,
                'limit_message': None, 'limit_predicted_m': None,
                'limit_mismatch_m': None, 'limit_iterations': 0,
                'limit_attempts': 0, 'limit_solve_s': 0.0}
    fields = trial_limit(tr, vehicle_model).as_record()
    lim = fields['limit_m']
    fields['excess_m'] = None if lim is None else max_viol - lim
    return fields
