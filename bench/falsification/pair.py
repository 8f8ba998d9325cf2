"""
The two-vehicle trial kind: two filtered vehicles in one box, both adversarial.

What a trial of kind :data:`PAIR_KIND` draws (its own generators, spawned
from the seed as a box trial's):

* gains (shared: the two halves of the inter-vehicle rows add up to the
  pair's condition only with the same gains), two vehicles (each as
  :func:`.draws.draw_vehicle`), the separation D uniform in 0.5..1.5 m and a
  box as :func:`.draws.draw_box`, drawn again until its smallest side is at
  least 2 D;
* initial states: each vehicle's as a box trial's (:func:`.draws.draw_initial_state`:
  in C_0..C_4 of the box, the LP finding a command), the pair kept only
  if both probe filters (shared responsibility, without the observer) find
  their states in C_0..C_4 of the box and of the other vehicle;
* nominals: for each vehicle independently, with odds 1/2 a PD tracker
  chasing the other vehicle's current position and velocity (gains as the
  trackers of :func:`.nominals.draw_nominal`: the adversary of the
  separation), else a box trial's nominal of any kind.

Both vehicles run the default filter (``neighbors`` with share 0.5: both
filter) at 200 Hz on the same ticks, each given the other's state of that
tick; the commands are held over five RK4 steps (each vehicle through its
own actuator). After every physics step the box violation of either
vehicle (``max_violation_m``) and the separation violation ``max(0, D -
|r_1 - r_2|)`` (``separation_violation_m``) are measured. No physical
limit is computed (the oracle flies one vehicle): ``limit_status`` 'off'.
"""

import math
import time

import numpy as np
from quad_cbf_ros.core.filter.barriers import BarrierModel
from quad_cbf_ros.core.filter.neighbors import neighbor_state, Neighbors
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.actuator import make_actuator
from quad_cbf_ros.core.model.dynamics import rk4_step_fast
from quad_cbf_ros.core.scenarios.controllers import PDTracker

from .draws import draw_box, draw_gains, draw_initial_state, draw_vehicle, MAX_STATE_DRAWS
from .nominals import _pd_gains, ConstantPoint, draw_nominal

#: the trial kind (``--kind pair``); never drawn among the box kinds
PAIR_KIND = 'pair'
#: the separation's range, m
SEPARATION_M = (0.5, 1.5)


class Chase:
    """The PD tracker aimed at the other vehicle: ``(t, x, x_other) -> u``."""

    def __init__(self, gains, vehicle):
        """Chase with PDGains ``gains`` on ``vehicle``."""
        self.tracker = PDTracker(ConstantPoint(np.zeros(3)), gains, vehicle)
        self.gains = gains

    def __call__(self, t, x, other):
        """Return the command (4,) toward the other's position and velocity."""
        return self.tracker.track(x, other[0:3], other[3:6], np.zeros(3),
                                  self.gains.kp_pos, self.gains.kd_pos)


class _Own:
    """A box trial's nominal, blind to the other vehicle."""

    def __init__(self, nominal):
        self.nominal = nominal

    def __call__(self, t, x, other):
        return self.nominal(t, x)


def _probe(box, gains, vehicle, vehicle_model, sep):
    return SafetyFilter(FilterConfig(
        box=box, gains=gains, vehicle=vehicle,
        input_model='box' if vehicle_model == 'ideal' else 'rotors',
        disturbance_observer=False, recovery='least_violation',
        neighbors=Neighbors(count=1, separation_m=sep)))


def build_pair_trial(seed, duration_s=None, vehicle_model='rotors'):
    """
    Draw pair trial ``seed``; return its ingredients (a dict).

    'box', 'gains', 'vehicles' (2), 'separation_m', 'duration_s', 'x0'
    (2 states), 'rejected_c01' and 'rejected_lp' (both vehicles' draws
    and, in 'rejected_lp', the pairs the probes rejected), 'nominals' (2
    callables ``(t, x, x_other) -> u``), 'nominal_info' (2 dicts),
    'kind'.
    """
    ss = np.random.SeedSequence(int(seed))
    r_setup, r_nominal, r_state = (np.random.default_rng(s) for s in ss.spawn(3))
    gains = draw_gains(r_setup)
    vehicles = (draw_vehicle(r_setup), draw_vehicle(r_setup))
    drawn_duration = float(r_setup.uniform(5.0, 10.0))
    duration = drawn_duration if duration_s is None else float(duration_s)
    sep = float(r_setup.uniform(*SEPARATION_M))
    while True:
        box = draw_box(r_setup)
        if min(h - lo for lo, h in zip(box.min_m, box.max_m)) >= 2.0 * sep:
            break
    models = [BarrierModel(box, gains, v) for v in vehicles]
    probes = [_probe(box, gains, v, vehicle_model, sep) for v in vehicles]
    rej_01 = rej_lp = 0
    for _ in range(MAX_STATE_DRAWS):
        xs = []
        for veh, model in zip(vehicles, models):
            x, _, r01, rlp = draw_initial_state(r_state, box, model, veh, vehicle_model)
            rej_01 += r01
            rej_lp += rlp
            xs.append(x)
        ok = True
        for i, (probe, veh) in enumerate(zip(probes, vehicles)):
            res = probe.step(xs[i], np.array([veh.hover_thrust_n, 0.0, 0.0, 0.0]),
                             neighbors=[neighbor_state(xs[1 - i])])
            ok = ok and res.in_safe_set
        if ok:
            break
        rej_lp += 1
    else:
        raise RuntimeError(f'no safe pair of initial states in {MAX_STATE_DRAWS} draws')
    nominals, infos = [], []
    for veh in vehicles:
        if r_nominal.random() < 0.5:
            gains_pd = _pd_gains(r_nominal)
            nominals.append(Chase(gains_pd, veh))
            infos.append({'kind': 'chase', 'pd_gains': {
                'kp_pos': list(gains_pd.kp_pos), 'kd_pos': list(gains_pd.kd_pos),
                'att_freq_rps': list(gains_pd.att_freq_rps)}})
        else:
            nominal, kind, info = draw_nominal(r_nominal, box, veh, duration)
            nominals.append(_Own(nominal))
            infos.append({'kind': kind, **info})
    return {'box': box, 'gains': gains, 'vehicles': vehicles, 'separation_m': sep,
            'duration_s': duration, 'x0': xs, 'rejected_c01': rej_01,
            'rejected_lp': rej_lp, 'nominals': nominals, 'nominal_info': infos,
            'kind': PAIR_KIND}


def _box_violation(r, lo, hi):
    out = 0.0
    for ri, li, hi_ in zip(r, lo, hi):
        d = li - ri if ri < li else (ri - hi_ if ri > hi_ else 0.0)
        out += d * d
    return math.sqrt(out)


def run_pair_trial(seed, duration_s=None, solver='dense', vehicle_model='rotors',
                   filter_options=(), control_rate_hz=200.0, substeps=5,
                   neighbors=True):
    """
    Simulate pair trial ``seed``; return its record (a JSON-able dict).

    The record has the keys of a box trial's that the campaign's summary
    reads (both vehicles together: a step counts as relaxed when either
    vehicle's is), and 'separation_m', 'min_separation_m',
    'separation_violation_m', 'min_separation_t_s', 'nominal' (both).
    ``neighbors`` False: the filters without the inter-vehicle rows (the
    control that shows what the barrier does).
    """
    wall0 = time.perf_counter()
    tr = build_pair_trial(seed, duration_s, vehicle_model)
    box, vehicles, sep = tr['box'], tr['vehicles'], tr['separation_m']
    ideal = vehicle_model == 'ideal'
    filters = [SafetyFilter(FilterConfig(
        box=box, gains=tr['gains'], vehicle=v, solver=solver,
        input_model='box' if ideal else 'rotors',
        neighbors=Neighbors(count=int(neighbors), separation_m=sep),
        **dict(filter_options))) for v in vehicles]
    dt_c = 1.0 / control_rate_hz
    dt_p = dt_c / substeps
    actuators = [make_actuator('wrench' if ideal else 'rotors', v, dt_p) for v in vehicles]
    n = int(round(tr['duration_s'] * control_rate_hz))
    xs = [x.copy() for x in tr['x0']]
    lo, hi = box.min_m, box.max_m
    counts = {s.value: 0 for s in FilterStatus}
    relaxed_steps = 0
    max_viol = max_viol_t = 0.0
    max_sep_viol = 0.0
    min_sep = float(np.linalg.norm(xs[0][0:3] - xs[1][0:3]))
    min_sep_t = 0.0
    min_barrier = math.inf
    max_tilt = 0.0
    guarantee_all = True
    first_relaxed_t = None
    max_solve = 0.0
    for k in range(n):
        t = k * dt_c
        cmds = []
        relaxed = False
        for i in range(2):
            u0 = np.asarray(tr['nominals'][i](t, xs[i], xs[1 - i]), dtype=float)
            res = filters[i].step(xs[i], u0, t_s=None if ideal else t,
                                  neighbors=[neighbor_state(xs[1 - i])] if neighbors else None)
            counts[res.status.value] += 1
            relaxed = relaxed or res.status is FilterStatus.RELAXED
            guarantee_all = guarantee_all and res.guarantee
            min_barrier = min(min_barrier, res.min_barrier)
            max_solve = max(max_solve, res.solve_time_s)
            cmds.append(res.command)
        relaxed_steps += relaxed
        if relaxed and first_relaxed_t is None:
            first_relaxed_t = t
        wrenches = [list(a.wrenches(c, substeps)) for a, c in zip(actuators, cmds)]
        for j in range(substeps):
            for i in range(2):
                x = xs[i] = rk4_step_fast(xs[i], wrenches[i][j], dt_p, vehicles[i])
                viol = _box_violation(x[0:3].tolist(), lo, hi)
                if viol > max_viol:
                    max_viol, max_viol_t = viol, t + (j + 1) * dt_p
                qx, qy = float(x[6]), float(x[7])
                max_tilt = max(max_tilt, math.acos(
                    max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy)))))
            dist = float(np.linalg.norm(xs[0][0:3] - xs[1][0:3]))
            if dist < min_sep:
                min_sep, min_sep_t = dist, t + (j + 1) * dt_p
            max_sep_viol = max(max_sep_viol, sep - dist)
    return {
        'seed': int(seed), 'vehicle_model': vehicle_model,
        'filter_options': dict(filter_options), 'kind': PAIR_KIND,
        'nominal': tr['nominal_info'], 'duration_s': tr['duration_s'], 'solver': solver,
        'box': {'min_m': list(box.min_m), 'max_m': list(box.max_m)},
        'gains': {'p_xy': list(tr['gains'].p_xy), 'p_z': list(tr['gains'].p_z)},
        'vehicles': [{'mass_kg': v.mass_kg, 'inertia_kgm2': list(v.inertia_kgm2),
                      'u_min': list(v.u_min), 'u_max': list(v.u_max)} for v in vehicles],
        'initial_state': tr['x0'][0].tolist(),
        'initial_states': [x.tolist() for x in tr['x0']],
        'initial_lp_margin_m': None,
        'rejected_c01': tr['rejected_c01'], 'rejected_lp': tr['rejected_lp'],
        'separation_m': sep,
        'min_separation_m': min_sep,
        'min_separation_t_s': min_sep_t,
        'separation_violation_m': max(0.0, max_sep_viol),
        'max_violation_m': max_viol, 'max_violation_t_s': max_viol_t,
        'final_violation_m': max(_box_violation(x[0:3].tolist(), lo, hi) for x in xs),
        'min_barrier_m': min_barrier,
        'relaxed': relaxed_steps > 0, 'relaxed_steps': relaxed_steps,
        'first_relaxed_t_s': first_relaxed_t,
        'fallback_steps': counts['fallback'],
        'lost_but_feasible_t_s': [],
        'active_steps': counts['active'], 'pass_through_steps': counts['pass_through'],
        'guarantee_every_step': guarantee_all,
        'max_tilt_deg': math.degrees(max_tilt),
        'control_steps': 2 * n,
        'max_step_time_s': max_solve,
        'limit_m': None, 'excess_m': None, 'limit_status': 'off',
        'wall_s': time.perf_counter() - wall0,
    }
