r"""
Falsification campaign: try hard to push the filtered vehicle out of its box.

Every trial draws, from its own random generator, a box, ECBF gains, a
vehicle around the IF750A, an initial state inside the safe set and an
adversarial nominal controller, then simulates the filtered vehicle on the
ROS-free core: the nominal and the filter run at 200 Hz, the command is held
(zero-order hold) over five RK4 steps of 1 ms. The box violation (Euclidean
distance outside the box, m) is measured after every physics step.

What is drawn
-------------
* box: size 1..10 m per axis (log-uniform), centre anywhere within +-20 m
  (z too: the box need not lie above the ground);
* gains: p_1..p_4 of x/y and z, each the paper's (1, 4, 5, 5) and
  (1, 5, 10, 10) times a log-uniform factor in [0.4, 2.5];
* vehicle: mass and each inertia +-30 %, thrust limit and each torque limit
  +-30 % (thrust limit at least 1.3 times the weight);
* duration 5..10 s (or ``--duration-s``);
* initial state: position in the box (half of the draws within 0.5 m of a
  face), velocity up to 3 m/s, attitude level-ish, strongly tilted or
  uniform over SO(3) (so up to upside down), body rates up to 6 rad/s. A
  draw is kept only in the intersection of C_0..C_4: ``v_0 >= 0`` and
  ``v_1 >= 0`` on every face and an LP (as ``test/test_filter.py``'s
  ``lp_margin``, with the trial's gains and input box) finds a command
  meeting every order-2..4 row with a margin > 0. Rejected draws are
  counted;
* nominal (one kind per trial, see :data:`NOMINAL_KINDS`): full thrust,
  constant torques, maximum torque about a random axis, piecewise-constant
  commands switching every 0.2..1 s, the core PD tracker chasing a point
  beyond a face or a fast line through the box, bang-bang torques toggling
  at random. Commands may lie outside the input box.

Each trial i of ``--seed S`` gets the seed :func:`trial_seed` ``(S, i)``; the
trial is a function of that seed (and of ``--duration-s`` and ``--solver``)
alone, so it can be replayed by itself.

Usage::

    PYTHONPATH=. python bench/falsify.py --trials 1000 --seed 1 \
        --json /tmp/falsify.json --workers 2
    PYTHONPATH=. python bench/falsify.py --replay 123456789   # one trial
    PYTHONPATH=. python bench/falsify.py --seed 1 --only 17   # the same way
    PYTHONPATH=. python bench/falsify.py --trials 300 --seed 1 --kind hover

On a Dask cluster (``pip install -r requirements-bench.txt``; the
scheduler and every worker started from the same checkout and venv, with
``PYTHONPATH`` set to the checkout, see the README)::

    python bench/falsify.py --trials 100000 --seed 1 \
        --dask-scheduler tcp://10.0.0.5:8786 --json /tmp/falsify.json

one task per trial with the same per-trial seeds: the summary and the
records are those of a local run of the same ``--trials/--seed`` except
:data:`RUN_FIELDS` and :data:`RECORD_TIMING_FIELDS`.

``--kind`` forces one nominal kind on every trial (same boxes, vehicles and
initial states as without it); ``hover`` (hover thrust, no torque) is a
benign baseline that tells apart what the adversary causes from what the
initial states alone do.

A replay prints the trial's record and a step-by-step diagnosis: where the
relaxations are, and the first physics step at which a barrier v_0..v_4
(evaluated with the held command, in metres) went negative although the
filter had verified the rows at the sample instant.

"""

import argparse
import functools
import hashlib
import importlib.metadata
import importlib.util
import itertools
import json
import math
import multiprocessing
import os
import platform
import signal
import sys
import threading
import time
import uuid

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from quad_cbf_ros.core.filter.barriers import (BarrierGains, BarrierModel, FACES,  # noqa: E402
                                               SafeBox)
from quad_cbf_ros.core.filter.feasibility import row_margin  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import (FilterConfig, FilterStatus,  # noqa: E402
                                                    SafetyFilter)
from quad_cbf_ros.core.model.actuator import make_actuator  # noqa: E402
from quad_cbf_ros.core.model.dynamics import rk4_step_fast  # noqa: E402
from quad_cbf_ros.core.model.rotation import (normalize_quaternion,  # noqa: E402
                                              quaternion_from_rotvec)
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout, VehicleParams  # noqa: E402
from quad_cbf_ros.core.scenarios.controllers import PDGains, PDTracker  # noqa: E402
from scipy.optimize import linprog  # noqa: E402

CONTROL_RATE_HZ = 200.0
SUBSTEPS = 5                       # RK4 at 1 kHz
VIOLATION_THRESHOLD_M = 1.0e-3     # a trial "violates" beyond this
PAPER_P_XY = (1.0, 4.0, 5.0, 5.0)
PAPER_P_Z = (1.0, 5.0, 10.0, 10.0)
NOMINAL_KINDS = ('full_thrust', 'const_torque', 'max_torque_axis',
                 'piecewise', 'pd_point_outside', 'pd_fast_line', 'bang_bang')
MAX_STATE_DRAWS = 100000
#: what a trial flies (see run_trial)
VEHICLE_MODELS = ('rotors', 'ideal')
#: thrust segments of the rotor-set LP bound
ROTOR_LP_SEGMENTS = 24
#: the safe-set LP must leave at least this margin (m, scaled rows)
LP_MARGIN_MIN = 0.0
#: steps without the guarantee that are checked with the LP, per trial
MAX_LP_CHECKS = 50
#: an LP margin above this (m) means the rows could have been met
FEASIBLE_MARGIN_M = 1.0e-6


def trial_seed(seed, index):
    """Return the seed (int < 2**53) of trial ``index`` of campaign ``seed``."""
    words = np.random.SeedSequence([int(seed), int(index)]).generate_state(
        2, np.uint32)
    return int((int(words[0]) << 21) ^ int(words[1]))


# -- drawing a trial -------------------------------------------------------
def _log_uniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(math.log(lo), math.log(hi), size))


def draw_box(rng):
    """Return a SafeBox 1..10 m per axis, centred within +-20 m."""
    size = _log_uniform(rng, 1.0, 10.0, 3)
    centre = rng.uniform(-20.0, 20.0, 3)
    return SafeBox(tuple(centre - size / 2), tuple(centre + size / 2))


def draw_gains(rng):
    """Return BarrierGains: the paper's gains times factors in [0.4, 2.5]."""
    p_xy = np.array(PAPER_P_XY) * _log_uniform(rng, 0.4, 2.5, 4)
    p_z = np.array(PAPER_P_Z) * _log_uniform(rng, 0.4, 2.5, 4)
    return BarrierGains(tuple(p_xy), tuple(p_z))


def draw_vehicle(rng):
    """Return VehicleParams: IF750A mass, inertias and limits +-30 %."""
    mass = IF750A.mass_kg * rng.uniform(0.7, 1.3)
    inertia = np.array(IF750A.inertia_kgm2) * rng.uniform(0.7, 1.3, 3)
    f_max = max(IF750A.u_max[0] * rng.uniform(0.7, 1.3),
                1.3 * mass * IF750A.gravity_mps2)
    tau = np.array(IF750A.u_max[1:]) * rng.uniform(0.7, 1.3, 3)
    return VehicleParams(
        mass_kg=mass, inertia_kgm2=tuple(inertia),
        u_min=(0.0, *(-tau)), u_max=(f_max, *tau),
        rotor_positions_m=quad_layout('+', tau[0] / (f_max / 4.0))[0],
        rotor_thrust_max_n=f_max / 4.0, km_over_kf_m=tau[2] / (f_max / 2.0))


def _random_unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _draw_state(rng, box):
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    pos = rng.uniform(lo, hi)
    if rng.random() < 0.5:             # close to a random face
        axis = int(rng.integers(3))
        depth = min(rng.uniform(0.0, 0.5), (hi[axis] - lo[axis]) / 2)
        pos[axis] = lo[axis] + depth if rng.random() < 0.5 else hi[axis] - depth
    vel = _random_unit(rng) * rng.uniform(0.0, 3.0)
    mode = rng.random()
    if mode < 1.0 / 3.0:               # near level
        axis = np.array([*_random_unit(rng)[:2], 0.0])
        n = np.linalg.norm(axis)
        axis = axis / n if n > 0 else np.array([1.0, 0.0, 0.0])
        tilt = rng.uniform(0.0, math.radians(30.0))
        quat = quaternion_from_rotvec(axis * tilt)
        yaw = quaternion_from_rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        quat = _qmul(quat, yaw)
    elif mode < 2.0 / 3.0:             # strongly tilted, up to upside down
        axis = np.array([*_random_unit(rng)[:2], 0.0])
        n = np.linalg.norm(axis)
        axis = axis / n if n > 0 else np.array([1.0, 0.0, 0.0])
        tilt = rng.uniform(math.radians(30.0), math.pi)
        quat = quaternion_from_rotvec(axis * tilt)
        yaw = quaternion_from_rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        quat = _qmul(quat, yaw)
    else:                              # uniform over SO(3)
        quat = normalize_quaternion(rng.normal(size=4))
    rates = _random_unit(rng) * rng.uniform(0.0, 6.0)
    return np.concatenate((pos, vel, quat, rates))


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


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


def safe_set_margin(x, model, vehicle, vehicle_model, result=None):
    """
    Return the LP margin (m) of the rows at x for the trial's input set.

    'ideal': :func:`lp_margin` over the input box; 'rotors': the bound of
    :func:`quad_cbf_ros.core.filter.feasibility.row_margin` over the rotor set
    (checked only where the box LP, a superset, leaves a margin). With a
    filter ``result`` the rows are those it enforced: shifted by its
    disturbance estimate, tightened by the estimate's bound.
    """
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


def draw_initial_state(rng, box, model, vehicle, vehicle_model='rotors'):
    """
    Draw a state in the intersection of C_0..C_4; count the rejected draws.

    Returns (state (13,), LP margin (m), draws rejected by v_0/v_1, draws
    rejected by the LP).
    """
    rej_01 = rej_lp = 0
    for _ in range(MAX_STATE_DRAWS):
        x = _draw_state(rng, box)
        if model.state_barriers(x).min() < 0.0:
            rej_01 += 1
            continue
        margin = safe_set_margin(x, model, vehicle, vehicle_model)
        if margin > LP_MARGIN_MIN:
            return x, margin, rej_01, rej_lp
        rej_lp += 1
    raise RuntimeError(f'no safe initial state in {MAX_STATE_DRAWS} draws')


# -- adversarial nominal controllers --------------------------------------
class Piecewise:
    """Commands switching at given times: ``(t_k, u_k)``, u_k held from t_k."""

    def __init__(self, times, commands):
        """Hold ``commands[k]`` from ``times[k]`` (times[0] = 0, increasing)."""
        self.times = np.asarray(times, dtype=float)
        self.commands = np.asarray(commands, dtype=float)

    def __call__(self, t, x):
        """Return the command (4,) held at time t (s)."""
        k = int(np.searchsorted(self.times, t, side='right')) - 1
        return self.commands[max(k, 0)].copy()


class ConstantPoint:
    """A fixed reference point for the PD tracker: t -> (pos, 0, 0)."""

    def __init__(self, point):
        """Stay at ``point`` (3,) in m."""
        self.point = np.asarray(point, dtype=float)

    def __call__(self, t):
        """Position, velocity, acceleration (3,) each at time t (s)."""
        return self.point.copy(), np.zeros(3), np.zeros(3)


class Line:
    """A reference moving at constant velocity: ``pos = p0 + vel t``."""

    def __init__(self, start, velocity):
        """Start at ``start`` (3, m) and move at ``velocity`` (3, m/s)."""
        self.start = np.asarray(start, dtype=float)
        self.velocity = np.asarray(velocity, dtype=float)

    def __call__(self, t):
        """Position, velocity, acceleration (3,) each at time t (s)."""
        return self.start + self.velocity * t, self.velocity.copy(), np.zeros(3)


def _over_limits(rng):
    """Return a 'beyond the limits' factor (1 most of the time, else 1..1.5)."""
    return 1.0 if rng.random() < 0.5 else rng.uniform(1.0, 1.5)


def _switch_times(rng, duration_s, lo, hi):
    times = [0.0]
    while times[-1] < duration_s:
        times.append(times[-1] + rng.uniform(lo, hi))
    return times


def draw_nominal(rng, box, vehicle, duration_s, kind=None):
    """
    Draw an adversarial nominal controller.

    ``kind`` (one of :data:`NOMINAL_KINDS` or 'hover', a benign baseline:
    hover thrust, no torque) forces the kind; the draw consumes the same
    random numbers as without it. Returns (callable (t, x) -> u (4,), kind,
    JSON-able description).
    """
    drawn = NOMINAL_KINDS[int(rng.integers(len(NOMINAL_KINDS)))]
    kind = drawn if kind is None else kind
    u_min, u_max = np.array(vehicle.u_min), np.array(vehicle.u_max)
    f_max = u_max[0]
    tau_max = u_max[1:]
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    info = {}
    if kind == 'hover':
        cmd = np.array([vehicle.hover_thrust_n, 0.0, 0.0, 0.0])
        nominal = Piecewise([0.0], [cmd])
        info['command'] = cmd.tolist()
    elif kind == 'full_thrust':
        cmd = np.array([f_max * _over_limits(rng), 0.0, 0.0, 0.0])
        nominal = Piecewise([0.0], [cmd])
        info['command'] = cmd.tolist()
    elif kind == 'const_torque':
        cmd = np.array([rng.uniform(0.0, 1.2) * f_max,
                        *(rng.uniform(-1.5, 1.5, 3) * tau_max)])
        nominal = Piecewise([0.0], [cmd])
        info['command'] = cmd.tolist()
    elif kind == 'max_torque_axis':
        axis = _random_unit(rng)
        tau = axis / np.max(np.abs(axis) / tau_max)       # on the box
        cmd = np.array([rng.uniform(0.0, 1.2) * f_max,
                        *(tau * _over_limits(rng))])
        nominal = Piecewise([0.0], [cmd])
        info.update(command=cmd.tolist(), axis_body=axis.tolist())
    elif kind == 'piecewise':
        times = _switch_times(rng, duration_s, 0.2, 1.0)
        span = u_max - u_min
        cmds = rng.uniform(u_min - 0.25 * span, u_max + 0.25 * span,
                           (len(times), 4))
        nominal = Piecewise(times, cmds)
        info.update(switches=len(times))
    elif kind == 'bang_bang':
        times = _switch_times(rng, duration_s, 0.02, 0.5)
        thrust = rng.uniform(0.3, 1.2) * f_max
        scale = _over_limits(rng)
        signs = rng.choice([-1.0, 1.0], 3)
        cmds = []
        for _ in times:
            flip = rng.random(3) < 0.5
            signs = np.where(flip, -signs, signs)
            cmds.append([thrust, *(signs * tau_max * scale)])
        nominal = Piecewise(times, cmds)
        info.update(switches=len(times), thrust_n=thrust, torque_scale=scale)
    elif kind in ('pd_point_outside', 'pd_fast_line'):
        gains = PDGains(
            kp_pos=tuple(np.array(PDGains().kp_pos) * rng.uniform(1.0, 4.0)),
            kd_pos=tuple(np.array(PDGains().kd_pos) * rng.uniform(0.5, 2.0)),
            att_freq_rps=tuple(np.array(PDGains().att_freq_rps)
                               * rng.uniform(0.7, 2.0)))
        if kind == 'pd_point_outside':
            axis = int(rng.integers(3))
            side = int(rng.integers(2))
            point = rng.uniform(lo, hi)
            beyond = rng.uniform(0.5, 5.0)
            point[axis] = hi[axis] + beyond if side else lo[axis] - beyond
            reference = ConstantPoint(point)
            info.update(target_m=point.tolist(), face=FACES[2 * axis + side],
                        beyond_m=beyond)
        else:
            through = rng.uniform(lo, hi)
            direction = _random_unit(rng)
            speed = rng.uniform(2.0, 10.0)
            t_cross = rng.uniform(0.5, 3.0)
            start = through - direction * speed * t_cross
            reference = Line(start, direction * speed)
            info.update(start_m=start.tolist(),
                        velocity_mps=(direction * speed).tolist())
        nominal = PDTracker(reference, gains, vehicle)
        info['pd_gains'] = {'kp_pos': list(gains.kp_pos),
                            'kd_pos': list(gains.kd_pos),
                            'att_freq_rps': list(gains.att_freq_rps)}
    else:
        raise ValueError(f'unknown nominal kind {kind!r}')
    return nominal, kind, info


# -- one trial -------------------------------------------------------------
def build_trial(seed, duration_s=None, kind=None, vehicle_model='rotors'):
    """
    Draw everything of trial ``seed``; return a dict of its ingredients.

    Independent generators (spawned from the seed) draw the set-up, the
    nominal and the initial state, so the parts do not shift each other.
    """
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
              vehicle_model='rotors', filter_options=()):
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
    """
    wall0 = time.perf_counter()
    tr = build_trial(seed, duration_s, kind, vehicle_model)
    box, vehicle, model = tr['box'], tr['vehicle'], tr['model']
    ideal = vehicle_model == 'ideal'
    filt = SafetyFilter(FilterConfig(
        box=box, gains=tr['gains'], vehicle=vehicle, solver=solver,
        input_model='box' if ideal else 'rotors', **dict(filter_options)))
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
        if res.status is FilterStatus.FALLBACK and first_fallback_t is None:
            first_fallback_t = t
        if not res.guarantee and first_lost_t is None:
            first_lost_t = t
        if not res.guarantee and lp_checks < MAX_LP_CHECKS:
            # was some admissible command able to meet every row here?
            lp_checks += 1
            m = safe_set_margin(x, model, vehicle, vehicle_model, res)
            if first_lost_margin is None:
                first_lost_margin = m
            if m > FEASIBLE_MARGIN_M:
                unneeded.append(round(t, 6))
        max_slack = max(max_slack, res.slack_m)
        min_barrier = min(min_barrier, float((res.barriers / q_fo).min()))
        cmd = res.command
        if trace:
            trace_rows.append((t, t, k, res.status.value, res.slack_m,
                               model.barrier_values(x, cmd) / q_fo, x.copy(),
                               cmd.copy(), u0))
        for j, wrench in enumerate(actuator.wrenches(cmd, SUBSTEPS)):
            x = rk4_step_fast(x, wrench, dt_p, vehicle)
            r = x[0:3].tolist()
            viol, margin = _violation(r, lo, hi)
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
    if trace:
        record['trace'] = trace_rows
    return record


def _ignore_sigint():
    """Pool initializer: Ctrl-C is the parent's to handle (it terminates)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _run_indexed(args):
    """Pool entry point: (index, seed, duration, solver, kind, vehicle) -> (i, record)."""
    index, seed, duration_s, solver, kind, vehicle_model, options = args
    rec = run_trial(seed, duration_s, solver, kind=kind,
                    vehicle_model=vehicle_model, filter_options=options)
    rec['index'] = index
    return index, rec


# -- the campaign ----------------------------------------------------------
#: summary fields that say where and how fast a campaign ran, not what it
#: found: a Dask campaign's summary equals the local one's without them
RUN_FIELDS = ('elapsed_s', 'workers', 'engine')
#: per-trial record fields that are wall-clock times (the rest is a function
#: of the trial's seed, duration, solver and kind)
RECORD_TIMING_FIELDS = ('wall_s', 'max_step_time_s')
#: trials submitted to a Dask cluster ahead of the results (bounds the
#: scheduler's and the client's memory in campaigns of 10^5-10^6 trials)
DASK_IN_FLIGHT = 4096


def run_campaign(trials, seed, workers=None, duration_s=None, solver='dense',
                 progress=None, kind=None, dask_scheduler=None,
                 dask_timeout_s=10.0, vehicle_model='rotors', filter_options=()):
    """
    Run trials 0..trials-1 of campaign ``seed``; return (summary, records).

    Parameters
    ----------
    trials, seed : int
        Trial i runs with the seed ``trial_seed(seed, i)``.
    workers : int, optional
        Local processes (default os.cpu_count()) with the 'spawn' start
        method; <= 1 runs in this process. Ignored with ``dask_scheduler``.
    duration_s, solver, kind, vehicle_model, filter_options
        As :func:`run_trial`.
    progress : callable, optional
        ``progress(done, total)``, called after every finished trial.
    dask_scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``): the
        trials run on its workers instead (see :func:`_dask_trials`).
    dask_timeout_s : float
        How long to wait for the scheduler, and for a first worker.

    Returns
    -------
    (dict, list of dict)
        The summary (:func:`summarize`) and the records, in trial order.
        Both are the same, except :data:`RUN_FIELDS` and
        :data:`RECORD_TIMING_FIELDS`, whatever runs the trials.

    Raises
    ------
    DaskCampaignError
        The Dask campaign cannot run (no scheduler, no worker, workers
        that differ from this process, a trial that killed its workers).

    """
    options = tuple(filter_options)
    jobs = [(i, trial_seed(seed, i), duration_s, solver, kind, vehicle_model,
             options) for i in range(trials)]
    records = [None] * trials
    t0 = time.perf_counter()
    pool = None
    if dask_scheduler is not None:
        engine = {'kind': 'dask', 'scheduler': dask_scheduler}
        results = _dask_trials(jobs, dask_scheduler, dask_timeout_s, engine)
    else:
        workers = (os.cpu_count() or 1) if workers is None else int(workers)
        engine = {'kind': 'local', 'processes': max(1, min(workers, trials))}
        if workers <= 1 or trials <= 1:
            results = map(_run_indexed, jobs)
        else:
            pool = multiprocessing.get_context('spawn').Pool(
                min(workers, trials), initializer=_ignore_sigint)
            results = pool.imap_unordered(_run_indexed, jobs, chunksize=1)
    try:
        for done, (i, rec) in enumerate(results, 1):
            records[i] = rec
            if progress is not None:
                progress(done, trials)
    except BaseException:
        if pool is not None:           # Ctrl-C or a failed trial: stop now
            pool.terminate()
            pool.join()
            pool = None
        raise
    finally:
        if hasattr(results, 'close'):  # the Dask generator: cancel, close
            results.close()
        if pool is not None:
            pool.close()
            pool.join()
    elapsed = time.perf_counter() - t0
    if dask_scheduler is not None:
        workers = engine.get('threads', 0)
    summary = summarize(records, seed, workers, elapsed, duration_s, solver,
                        engine)
    return summary, records


# -- campaigns on a Dask cluster ------------------------------------------
class DaskCampaignError(RuntimeError):
    """A campaign cannot run on the Dask cluster (the message says why)."""


class WorkerMismatch(DaskCampaignError):
    """A Dask worker runs other code or library versions than the client."""


@functools.lru_cache(maxsize=None)
def fingerprint():
    """
    Return what a trial's result depends on besides its arguments.

    Returns
    -------
    dict
        Python (major.minor) and machine architecture, the versions of
        numpy, scipy, osqp and daqp, and SHA-256 digests (16 hex digits) of
        this file and of the sources of ``quad_cbf_ros.core``. A Dask worker
        runs a trial only if its fingerprint equals the client's.

    """
    import quad_cbf_ros.core as core

    def digest(paths, root):
        h = hashlib.sha256()
        for path in paths:
            h.update(os.path.relpath(path, root).encode())
            with open(path, 'rb') as fh:
                h.update(hashlib.sha256(fh.read()).digest())
        return h.hexdigest()[:16]

    core_dir = os.path.dirname(os.path.abspath(core.__file__))
    core_files = sorted(os.path.join(core_dir, name)
                        for name in os.listdir(core_dir)
                        if name.endswith('.py'))
    here = os.path.abspath(__file__)
    out = {'python': '.'.join(platform.python_version_tuple()[:2]),
           'machine': platform.machine()}
    for name in ('numpy', 'scipy', 'osqp', 'daqp'):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out['falsify.py'] = digest([here], os.path.dirname(here))
    out['quad_cbf_ros.core'] = digest(core_files, core_dir)
    return out


def _run_on_worker(job, expected):
    """
    Dask task: check the worker's :func:`fingerprint`, then run the trial.

    Raises :class:`WorkerMismatch` (no retry: it would fail again) naming
    the worker and what differs from the client.
    """
    mine = fingerprint()
    if mine != expected:
        try:
            from distributed import get_worker
            where = get_worker().address
        except (ImportError, ValueError):
            where = platform.node()
        raise WorkerMismatch(_mismatch(where, expected, mine))
    return _run_indexed(job)


def _mismatch(worker, expected, theirs):
    """Return the message: how ``worker``'s fingerprint differs."""
    diff = ', '.join(f'{key}: client {expected.get(key)!r}, worker '
                     f'{theirs.get(key)!r}'
                     for key in sorted(set(theirs) | set(expected))
                     if theirs.get(key) != expected.get(key))
    return (f'worker {worker} differs from the client ({diff}); run every '
            'worker from the same checkout and venv as the client')


def _campaign_module():
    """
    Return this file as the module ``falsify``, as the workers import it.

    Run as a script this file is ``__main__``; the tasks must name
    functions of a module the workers can import, and
    ``Client.upload_file`` makes this file importable there as ``falsify``.
    """
    path = os.path.abspath(__file__)
    mod = sys.modules.get('falsify')
    if mod is not None and os.path.abspath(mod.__file__) == path:
        return mod
    spec = importlib.util.spec_from_file_location('falsify', path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules['falsify'] = mod
    spec.loader.exec_module(mod)
    return mod


def _dask_trials(jobs, address, timeout_s, engine):
    """
    Run ``jobs`` on the Dask cluster at ``address``; yield (index, record).

    Connects to the scheduler (``timeout_s``), waits up to ``timeout_s``
    for a first worker, uploads this file to the workers (and to those that
    join later), then keeps up to :data:`DASK_IN_FLIGHT` trials submitted,
    one task per trial, and yields each as it finishes. Every task checks
    that its worker's :func:`fingerprint` is the client's. A worker that
    dies loses only its running trials: the scheduler runs them again
    elsewhere (a trial that killed ``distributed.scheduler.allowed-failures``
    + 1 workers stops the campaign). Closing the generator (the end,
    Ctrl-C, an error) cancels what is still pending and closes the client.
    ``engine`` receives the number of workers and threads at the start.
    """
    try:
        from distributed import as_completed, Client, KilledWorker
    except ImportError as exc:
        raise DaskCampaignError(
            f'--dask-scheduler needs dask.distributed ({exc}); install '
            'requirements-bench.txt') from None
    from distributed.comm.addressing import get_address_host_port
    try:                               # a bad address, before any client
        get_address_host_port(address)
    except ValueError as exc:
        raise DaskCampaignError(f'bad Dask scheduler address {address!r}: '
                                f'{exc}') from None
    except NotImplementedError:        # a scheme without host:port
        pass
    mod = _campaign_module()
    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise DaskCampaignError(f'cannot reach the Dask scheduler at '
                                f'{address}: {exc}') from None
    pending = {}
    interrupted = []
    restore = None
    if threading.current_thread() is threading.main_thread():
        restore = signal.signal(signal.SIGINT,
                                lambda signum, frame: interrupted.append(signum))
    try:
        try:
            client.wait_for_workers(1, timeout=timeout_s)
        except (OSError, TimeoutError) as exc:
            raise DaskCampaignError(f'no Dask worker joined the scheduler at '
                                    f'{address} within {timeout_s:g} s '
                                    f'({exc})') from None
        nthreads = client.nthreads()
        engine['workers'] = len(nthreads)
        engine['threads'] = sum(nthreads.values())
        if max(nthreads.values()) > 1:
            print('falsify.py: note: workers with several threads run trials '
                  'side by side in one process (one core, the GIL); start '
                  'them with --nthreads 1 --nworkers N', file=sys.stderr)
        try:
            client.upload_file(mod.__file__)
            fingerprints = client.run(mod.fingerprint)
        except Exception as exc:  # noqa: BLE001 - the worker's error, named
            raise DaskCampaignError(
                f'the Dask scheduler or workers cannot import {mod.__file__} '
                f'({type(exc).__name__}: {exc}); start the scheduler and every '
                'worker from the same checkout and venv as the client, with '
                'PYTHONPATH=<checkout>') from None
        expected = mod.fingerprint()
        for worker, theirs in sorted(fingerprints.items()):
            if theirs != expected:
                raise DaskCampaignError(_mismatch(worker, expected, theirs))
        token = uuid.uuid4().hex[:8]
        todo = iter(jobs)
        done = as_completed(loop=client.loop)

        def submit(job):
            fut = client.submit(mod._run_on_worker, job, expected,
                                key=f'falsify-{token}-{job[0]}', pure=False)
            pending[fut.key] = (fut, job)
            done.add(fut)

        for job in itertools.islice(todo, DASK_IN_FLIGHT):
            submit(job)
        while pending:
            # Ctrl-C is taken here, between results: raised anywhere else
            # (inside distributed's own waits) it was seen to be swallowed,
            # the campaign going on
            if interrupted:
                raise KeyboardInterrupt
            batch = done.next_batch(block=False)
            if not batch:
                time.sleep(0.02)
                continue
            for fut in batch:
                yield from _dask_result(fut, pending, todo, submit, mod,
                                        DaskCampaignError, KilledWorker)
                if interrupted:
                    raise KeyboardInterrupt
    finally:
        if restore is not None:
            signal.signal(signal.SIGINT, restore)
        if pending:
            client.cancel([fut for fut, _ in pending.values()], force=True)
        client.close()


def _dask_result(fut, pending, todo, submit, mod, error, killed):
    """Yield the (index, record) of a finished trial; submit the next one."""
    _, job = pending.pop(fut.key)
    try:
        index, record = fut.result()
    except killed as exc:
        raise error(
            f'trial {job[0]} (seed {job[1]}) killed the workers that '
            f'ran it ({exc}); replay it here with --replay '
            f'{job[1]}') from None
    except mod.DaskCampaignError as exc:
        raise error(str(exc)) from None
    for nxt in itertools.islice(todo, 1):
        submit(nxt)
    yield index, record


def summarize(records, seed, workers, elapsed_s, duration_s, solver,
              engine=None):
    """
    Return the campaign summary (a JSON-able dict) of the records.

    ``workers``, ``elapsed_s`` and ``engine`` (what ran the trials, a dict)
    are recorded as given: they are the :data:`RUN_FIELDS`.
    """
    viol = [r for r in records if r['max_violation_m'] > VIOLATION_THRESHOLD_M]
    viol_nr = [r for r in viol if not r['relaxed']]
    relaxed = [r for r in records if r['relaxed']]
    never = [r for r in records if not r['relaxed']]
    rej01 = sum(r['rejected_c01'] for r in records)
    rejlp = sum(r['rejected_lp'] for r in records)
    draws = rej01 + rejlp + len(records)
    kinds = {}
    for kind in NOMINAL_KINDS + ('hover',):
        rs = [r for r in records if r['kind'] == kind]
        if kind == 'hover' and not rs:
            continue
        kinds[kind] = {
            'trials': len(rs),
            'relaxed_trials': sum(r['relaxed'] for r in rs),
            'violating_trials': sum(r['max_violation_m'] > VIOLATION_THRESHOLD_M
                                    for r in rs),
            'max_violation_m': max((r['max_violation_m'] for r in rs),
                                   default=0.0)}
    return {
        'trials': len(records),
        'seed': seed,
        'solver': solver,
        'vehicle_model': sorted({r['vehicle_model'] for r in records}),
        'nominal_kinds': sorted({r['kind'] for r in records}),
        'duration_s': duration_s if duration_s is not None else 'drawn 5..10 s',
        'control_rate_hz': CONTROL_RATE_HZ,
        'physics_rate_hz': CONTROL_RATE_HZ * SUBSTEPS,
        'violation_threshold_m': VIOLATION_THRESHOLD_M,
        'violating_trials': len(viol),
        'violating_seeds': [r['seed'] for r in viol],
        'violating_without_relaxation': len(viol_nr),
        'violating_without_relaxation_seeds': [r['seed'] for r in viol_nr],
        'relaxed_trials': len(relaxed),
        'relaxed_seeds': [r['seed'] for r in relaxed],
        'fallback_trials': sum(r['fallback_steps'] > 0 for r in records),
        'fallback_seeds': [r['seed'] for r in records if r['fallback_steps']],
        'lost_but_feasible_trials': sum(bool(r['lost_but_feasible_t_s'])
                                        for r in records),
        'lost_but_feasible_seeds': [r['seed'] for r in records
                                    if r['lost_but_feasible_t_s']],
        'guarantee_broken_trials': sum(not r['guarantee_every_step']
                                       for r in records),
        'max_violation_m': max((r['max_violation_m'] for r in records),
                               default=0.0),
        'max_violation_never_relaxed_m': max(
            (r['max_violation_m'] for r in never), default=0.0),
        'min_barrier_never_relaxed_m': min(
            (r['min_barrier_m'] for r in never), default=0.0),
        'max_tilt_deg': max((r['max_tilt_deg'] for r in records), default=0.0),
        'control_steps': sum(r['control_steps'] for r in records),
        'sampling': {
            'state_draws': draws,
            'accepted': len(records),
            'rejected_c0_c1': rej01,
            'rejected_lp': rejlp,
            'rejection_rate': (rej01 + rejlp) / draws if draws else 0.0,
        },
        'initial_states': _initial_stats(records),
        'by_kind': kinds,
        'elapsed_s': elapsed_s,
        'workers': workers,
        'engine': engine if engine is not None else {'kind': 'local'},
    }


def _initial_stats(records):
    """Return how aggressive the accepted initial states are."""
    if not records:
        return {}
    x0 = np.array([r['initial_state'] for r in records])
    tilt = np.degrees(np.arccos(np.clip(
        1.0 - 2.0 * (x0[:, 6] ** 2 + x0[:, 7] ** 2), -1.0, 1.0)))
    speed = np.linalg.norm(x0[:, 3:6], axis=1)
    rate = np.linalg.norm(x0[:, 10:13], axis=1)
    return {'max_tilt_deg': float(tilt.max()),
            'tilt_over_60_deg': int((tilt > 60.0).sum()),
            'tilt_over_90_deg': int((tilt > 90.0).sum()),
            'max_speed_mps': float(speed.max()),
            'median_speed_mps': float(np.median(speed)),
            'max_body_rate_rps': float(rate.max()),
            'body_rate_over_3_rps': int((rate > 3.0).sum())}


def print_summary(summary, out=None):
    """Print a short human summary of a campaign."""
    out = sys.stdout if out is None else out
    s = summary
    smp = s['sampling']
    engine = s.get('engine') or {}
    where = (f" on the Dask cluster at {engine['scheduler']}"
             if engine.get('kind') == 'dask' else '')
    lines = [
        f"{s['trials']} trials (seed {s['seed']}, solver {s['solver']}, "
        f"{s['workers']} workers{where}) in {s['elapsed_s']:.1f} s",
        f"  violating (> {s['violation_threshold_m'] * 1e3:g} mm outside): "
        f"{s['violating_trials']}, of which never relaxed: "
        f"{s['violating_without_relaxation']}",
        f"  relaxed trials: {s['relaxed_trials']}; with fallbacks: "
        f"{s['fallback_trials']}; guarantee lost at some step: "
        f"{s['guarantee_broken_trials']}",
        '  steps without guarantee where the LP found the rows feasible '
        f"(> {FEASIBLE_MARGIN_M:g} m): in {s['lost_but_feasible_trials']} trials",
        f"  max violation: {s['max_violation_m']:.4g} m overall, "
        f"{s['max_violation_never_relaxed_m']:.4g} m in never-relaxed trials",
        f"  max tilt {s['max_tilt_deg']:.1f} deg; safe-set sampling rejected "
        f"{smp['rejected_c0_c1'] + smp['rejected_lp']} of {smp['state_draws']}"
        f" draws ({100 * smp['rejection_rate']:.1f} %: {smp['rejected_c0_c1']}"
        f" by v0/v1, {smp['rejected_lp']} by the LP)",
    ]
    ini = s['initial_states']
    if ini:
        lines.append(f"  initial states: tilt up to {ini['max_tilt_deg']:.0f} deg "
                     f"({ini['tilt_over_90_deg']} beyond 90 deg), speed up to "
                     f"{ini['max_speed_mps']:.2f} m/s, body rates up to "
                     f"{ini['max_body_rate_rps']:.1f} rad/s "
                     f"({ini['body_rate_over_3_rps']} over 3 rad/s)")
    for kind, k in s['by_kind'].items():
        lines.append(f"    {kind:17s} {k['trials']:5d} trials, "
                     f"{k['relaxed_trials']:4d} relaxed, "
                     f"{k['violating_trials']:4d} violating, max "
                     f"{k['max_violation_m']:.3g} m")
    if s['violating_without_relaxation_seeds']:
        lines.append('  violating without relaxation, replay with --replay: '
                     + ' '.join(map(str, s['violating_without_relaxation_seeds'])))
    print('\n'.join(lines), file=out)


# -- replay ----------------------------------------------------------------
def diagnose(record, out=None):
    """
    Print where a traced trial lost safety (see run_trial's trace).

    For each order k = 0..4: the first physics step, before the first step
    without the guarantee, at which v_k (m, with the held command) of some
    face went negative, and its value at the control step's sample instant.
    v_4 dipping between samples is expected (the condition is enforced at
    the samples only); v_0..v_3 going negative there is what breaks the
    argument.
    """
    out = sys.stdout if out is None else out
    rows = record['trace']
    lost = next((r for r in rows if r[3] in ('relaxed', 'fallback')), None)
    when = 'none' if lost is None else f't = {lost[1]:.3f} s ({lost[3]})'
    print(f'first control step without the guarantee: {when}', file=out)
    sample = {}
    first = [None] * 5
    for row in rows:
        t, t_k, k, status, slack, bar = row[:6]
        if status in ('relaxed', 'fallback'):
            break
        if t == t_k:
            sample[k] = bar
        for order in range(5):
            neg = np.flatnonzero(bar[:, order] < -1e-9)
            if first[order] is None and neg.size:
                first[order] = (row, int(neg[0]), sample[k])
    for order, hit in enumerate(first):
        if hit is None:
            print(f'  v{order}: stayed >= 0 before that', file=out)
            continue
        row, face, at_k = hit
        t, t_k, k, status, slack, bar, x, cmd, u0 = row
        print(f'  v{order}: first negative at t = {t:.4f} s on {FACES[face]}: '
              f'{bar[face, order]:.3e} m (control step {k} at {t_k:.3f} s, '
              f'{status}: {at_k[face, order]:.3e} m at the sample)', file=out)
        if order < 4:
            print(f'    state {np.array2string(x, precision=4)}\n'
                  f'    command {np.array2string(cmd, precision=4)} nominal '
                  f'{np.array2string(u0, precision=4)}', file=out)
    worst = min(rows, key=lambda r: r[5].min())
    print(f'smallest barrier overall: {worst[5].min():.4g} m at t = '
          f'{worst[0]:.4f} s (status {worst[3]})', file=out)


def _print_record(record, out=None):
    out = sys.stdout if out is None else out
    for key, val in record.items():
        if key != 'trace':
            print(f'{key}: {json.dumps(val)}', file=out)


class Progress:
    """
    Print a campaign's progress to stderr as trials finish.

    A line every 5 % of the trials, and at least every ``every_s`` seconds,
    with the rate and the estimated time left.
    """

    def __init__(self, every_s=30.0, out=None):
        """Print to ``out`` (default stderr), at least every ``every_s`` s."""
        self.every_s = every_s
        self.out = out
        self.t0 = time.perf_counter()
        self.last = self.t0

    def __call__(self, done, total):
        """Report that ``done`` of ``total`` trials have finished."""
        now = time.perf_counter()
        if (done % max(1, total // 20) and done != total
                and now - self.last < self.every_s):
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        left = f', {(total - done) / rate:.0f} s left' if done < total else ''
        print(f'  {done}/{total} trials ({rate:.2f}/s{left})',
              file=self.out if self.out is not None else sys.stderr,
              flush=True)


def _parse_options(items):
    """Return ((name, value), ...) from NAME=VALUE strings, checked."""
    import yaml
    out = []
    for item in items:
        name, sep, text = item.partition('=')
        if not sep:
            raise ValueError(f'--filter-option: expected NAME=VALUE, got {item!r}')
        value = yaml.safe_load(text)
        try:
            FilterConfig(**{name: value})      # raises naming the field
        except TypeError:
            raise ValueError(f'--filter-option: FilterConfig has no field '
                             f'{name!r}') from None
        out.append((name, value))
    return tuple(out)


def main(argv=None):
    """Command-line entry point."""
    ap = argparse.ArgumentParser(
        description='Falsification campaign of the CBF safety filter.')
    ap.add_argument('--trials', type=int, default=100)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--json', help='write summary and records to this file')
    ap.add_argument('--workers', type=int, default=None,
                    help='local processes (default: one per core)')
    ap.add_argument('--dask-scheduler', metavar='ADDRESS',
                    help='run the trials on the Dask cluster of this running '
                    'scheduler (e.g. tcp://10.0.0.5:8786) instead of local '
                    'processes; the summary is that of a local run')
    ap.add_argument('--dask-timeout', type=float, default=10.0, metavar='S',
                    help='seconds to wait for the scheduler and for a first '
                    'worker (default 10)')
    ap.add_argument('--duration-s', type=float, default=None,
                    help='trial duration (default: drawn per trial, 5..10 s);'
                    ' pass the same value to a replay')
    ap.add_argument('--solver', choices=('dense', 'osqp', 'daqp'),
                    default='dense',
                    help="filter solver (default dense, the filter's default; "
                    'osqp uses the DAQP rescue)')
    ap.add_argument('--kind', choices=NOMINAL_KINDS + ('hover',),
                    help='force this nominal kind on every trial (hover: a '
                    'benign baseline); pass the same value to a replay')
    ap.add_argument('--vehicle', choices=VEHICLE_MODELS, default='rotors',
                    help='rotors (default): fly the four rotors with the '
                    "filter's default configuration; ideal: the paper's wrench "
                    'and input box; pass the same value to a replay')
    ap.add_argument('--filter-option', action='append', default=[],
                    metavar='NAME=VALUE', help='a FilterConfig field for every '
                    'trial, VALUE as YAML (e.g. recovery=least_violation, '
                    'disturbance_initial_bound_n=0); repeatable; pass the same '
                    'to a replay')
    ap.add_argument('--replay', type=int, metavar='TRIAL_SEED',
                    help='re-run the trial with this seed and print details')
    ap.add_argument('--only', type=int, metavar='I',
                    help='re-run trial I of --seed and print details')
    args = ap.parse_args(argv)
    if args.dask_scheduler is not None and args.workers is not None:
        ap.error('--workers and --dask-scheduler exclude each other (the '
                 "cluster's worker threads run the trials)")
    try:
        options = _parse_options(args.filter_option)
    except ValueError as exc:
        ap.error(str(exc))
    if args.replay is not None or args.only is not None:
        seed = args.replay if args.replay is not None else \
            trial_seed(args.seed, args.only)
        rec = run_trial(seed, args.duration_s, args.solver, trace=True,
                        kind=args.kind, vehicle_model=args.vehicle,
                        filter_options=options)
        _print_record(rec)
        diagnose(rec)
        return 0

    try:
        summary, records = run_campaign(
            args.trials, args.seed, args.workers, args.duration_s, args.solver,
            Progress(), args.kind, dask_scheduler=args.dask_scheduler,
            dask_timeout_s=args.dask_timeout, vehicle_model=args.vehicle,
            filter_options=options)
    except DaskCampaignError as exc:
        print(f'falsify.py: error: {exc}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('falsify.py: interrupted; the pending trials were cancelled',
              file=sys.stderr)
        return 130
    print_summary(summary)
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, 'w') as fh:
            json.dump({'summary': summary, 'trials': records}, fh, indent=1)
        print(f'wrote {args.json}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
