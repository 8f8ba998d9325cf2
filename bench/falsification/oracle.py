"""
The physical limit of a trial: the least box excursion physics allows from its start.

A trial that leaves its box may do so because the filter failed or because
no command could have kept it in: :func:`physical_limit` tells the two apart.
It solves an optimal-control problem over the trial's own vehicle (CasADi,
IPOPT) and then flies the optimal commands on the package's own model, so
that what it reports is an excursion a real flight achieved, not a solver's
claim.

The optimal-control problem (direct multiple shooting):

* state: position, velocity, quaternion (x y z w, body to world), body
  rates, plus the four rotor thrusts when the vehicle has a motor time
  constant T (first-order lag ``T f' = f_cmd - f``, as :mod:`core.actuator`,
  solved exactly over each interval, the command being held);
* controls: the four rotor thrust commands in ``[rotor_thrust_min_n,
  rotor_thrust_max_n]``, held over each of ``intervals`` intervals (the
  wrench is ``A f`` with the vehicle's allocation matrix A); for the
  ``'ideal'`` vehicle model the wrench itself, in the input box;
* dynamics: eq. (1) as :func:`core.model.dynamics.derivative` (no
  disturbance), integrated by ``substeps`` RK4 steps per interval, the
  quaternion renormalised after each;
* objective: the epigraph variable s of the peak face violation (every
  face violation at every RK4 sub-step <= s; s >= -``inner_margin_m``, so a
  start that can stay inside is asked to keep a little margin) plus a small
  regulariser on the commands' distance from hover;
* when the trial lasts longer than the horizon: the flight must end at
  rest and level (velocity, body rates and the quaternion's x, y zero), and
  after the horizon the package's PD tracker holds the final position for
  the rest of the trial duration.

The report is the re-simulation: the optimal commands held over the
trial's physics step (1 ms) through the trial's actuator
(:func:`core.model.actuator.make_actuator`) and
:func:`core.model.dynamics.rk4_step_fast`, the tail flown by the PD
tracker at the trial's control rate, and ``limit_m`` the largest Euclidean
distance outside the box (:meth:`SafeBox.violation`) of that flight over
the trial's duration: an upper bound on the true least excursion. IPOPT not
converging, or the re-simulated nodes drifting from the NLP's by more than
``mismatch_tol_m``, gives status ``'unknown'`` and ``limit_m`` None, never
``'viable'``.
"""

import dataclasses
from dataclasses import dataclass, field
import math
import time

import numpy as np
from quad_cbf_ros.core.model.actuator import make_actuator
from quad_cbf_ros.core.model.dynamics import rk4_step_fast
from quad_cbf_ros.core.scenarios.controllers import PDGains, PDTracker

from .fence import SetMeter

#: physics step of the re-simulation (s): the trial's (trial.py, 1 kHz)
PHYSICS_DT_S = 1.0e-3
#: control period of the tail's PD tracker (s): the trial's (200 Hz)
CONTROL_DT_S = 5.0e-3
#: an excursion at most this (m) is 'viable' (trial.VIOLATION_THRESHOLD_M)
VIABLE_M = 1.0e-3
#: IPOPT return statuses taken as a solution
CONVERGED = ('Solve_Succeeded', 'Solved_To_Acceptable_Level')
#: statuses of a :class:`LimitResult`
STATUSES = ('viable', 'excursion', 'unknown')
#: (intervals, max_iter) of the solves tried after an unknown one: finer
#: commands (a flight that drifts from the NLP's between 80 ms nodes), more
#: iterations
RETRIES = ((80, 600),)

_SOLVERS = {}


@dataclass(frozen=True)
class LimitResult:
    """
    What :func:`physical_limit` found.

    Attributes
    ----------
    limit_m : float or None
        Peak distance outside the box (m) of the re-simulated optimal
        flight over the duration; None when unknown.
    status : str
        'viable' (``limit_m`` <= 1 mm), 'excursion' (> 1 mm) or 'unknown'
        (IPOPT failed, or its flight disagrees with the re-simulation).
    message : str
        IPOPT's return status, and why the result is unknown if it is.
    solve_time_s : float
        Wall time of the NLP (build excluded), s.
    predicted_m : float or None
        The NLP's peak face violation (its epigraph variable, >= 0).
    mismatch_m : float or None
        Largest distance (m) between the NLP's nodes and the re-simulated
        flight's positions at the same instants.
    iterations : int
        IPOPT iterations (of the last solve).
    attempts : int
        Solves tried (see ``retries``).
    interval_s : float
        How long each command is held, s.
    commands : ndarray (intervals, 4)
        The optimal commands: rotor thrusts (N) for the rotor-level
        vehicle, the wrench [f_T, tau] for the ideal one.

    """

    limit_m: object
    status: str
    message: str
    solve_time_s: float
    predicted_m: object = None
    mismatch_m: object = None
    iterations: int = 0
    attempts: int = 1
    interval_s: float = 0.0
    commands: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)),
                                 repr=False, compare=False)

    def as_record(self):
        """Return the JSON-able fields a trial's record keeps."""
        return {'limit_m': self.limit_m, 'limit_status': self.status,
                'limit_message': self.message,
                'limit_predicted_m': self.predicted_m,
                'limit_mismatch_m': self.mismatch_m,
                'limit_iterations': self.iterations,
                'limit_attempts': self.attempts,
                'limit_solve_s': self.solve_time_s}


# -- the NLP ---------------------------------------------------------------
def _rigid_body(ca, x, wrench, p):
    """Return the derivative (13,) of eq. (1) at x under ``wrench`` (CasADi)."""
    m, g, jx, jy, jz = p[0], p[1], p[2], p[3], p[4]
    qx, qy, qz, qw = x[6], x[7], x[8], x[9]
    wx, wy, wz = x[10], x[11], x[12]
    f_t = wrench[0]
    z_b = ca.vertcat(2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx),
                     1.0 - 2.0 * (qx * qx + qy * qy))
    acc = f_t / m * z_b - ca.vertcat(0.0, 0.0, g)
    q_dot = 0.5 * ca.vertcat(qw * wx + qy * wz - qz * wy,
                             qw * wy + qz * wx - qx * wz,
                             qw * wz + qx * wy - qy * wx,
                             -qx * wx - qy * wy - qz * wz)
    w_dot = ca.vertcat((wrench[1] - (wy * jz * wz - wz * jy * wy)) / jx,
                       (wrench[2] - (wz * jx * wx - wx * jz * wz)) / jy,
                       (wrench[3] - (wx * jy * wy - wy * jx * wx)) / jz)
    return ca.vertcat(x[3:6], acc, q_dot, w_dot)


def _build(intervals, substeps, lag, ideal, max_iter, max_wall_s,
           geometry=None):
    """
    Build (and cache) the NLP solver of one problem structure.

    The vehicle, the box and the interval length are parameters, so one
    solver serves every trial of a campaign. ``geometry`` (n_faces,
    n_obstacles): the excursion is measured against that many faces
    ``n . r <= d`` and obstacles ``|P (r - c)| >= R`` (parameters too,
    :func:`_geometry_params`) instead of the box. Returns a dict: the
    solver and the sizes to unpack its variables with.
    """
    key = (intervals, substeps, lag, ideal, max_iter, max_wall_s, geometry)
    if key in _SOLVERS:
        return _SOLVERS[key]
    import casadi as ca
    nx = 13 + (4 if lag else 0)
    # p: m, g, J (3), A (16, row-major), T, half sizes (3), h, reg weight
    p = ca.SX.sym('p', 27)
    alloc = ca.reshape(p[5:21], 4, 4).T
    tau_m, half, h, reg = p[21], p[22:25], p[25], p[26]
    x = ca.SX.sym('x', nx)
    u = ca.SX.sym('u', 4)

    def deriv(xs, t):
        if ideal:
            wrench = u
        elif lag:
            # the lag solved exactly for the held command, as the actuator
            # does, its thrust of a physics step being the one at the step's
            # end (half a step ahead of its middle)
            f = u + (x[13:17] - u) * ca.exp(-(t + 0.5 * PHYSICS_DT_S) / tau_m)
            wrench = ca.mtimes(alloc, f)
        else:
            wrench = ca.mtimes(alloc, u)
        return _rigid_body(ca, xs, wrench, p)

    dt = h / substeps
    xs = x[0:13]
    positions = []
    for i in range(substeps):
        t = i * dt
        k1 = deriv(xs, t)
        k2 = deriv(xs + 0.5 * dt * k1, t + 0.5 * dt)
        k3 = deriv(xs + 0.5 * dt * k2, t + 0.5 * dt)
        k4 = deriv(xs + dt * k3, t + dt)
        xs = xs + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        q = xs[6:10] / ca.sqrt(ca.sumsqr(xs[6:10]))
        xs = ca.vertcat(xs[0:6], q, xs[10:13])
        positions.append(xs[0:3])
    if lag:
        xs = ca.vertcat(xs, u + (x[13:17] - u) * ca.exp(-h / tau_m))
    step = ca.Function('step', [x, u, p], [xs, ca.vertcat(*positions)])

    n = intervals
    xv = ca.SX.sym('X', nx, n + 1)
    uv = ca.SX.sym('U', 4, n)
    s = ca.SX.sym('s')
    u_ref = ca.SX.sym('u_ref', 4)      # hover command, u_scale: its range
    u_scale = ca.SX.sym('u_scale', 4)
    pp = ca.vertcat(p, u_ref, u_scale)
    if geometry is not None:
        n_f, n_o = geometry
        pg = ca.SX.sym('pg', 4 * n_f + 5 * n_o)
        pp = ca.vertcat(pp, pg)
    g = []
    cost = s
    for k in range(n):
        x_next, pos = step(xv[:, k], uv[:, k], p)
        g.append(x_next - xv[:, k + 1])
        for j in range(substeps):
            r = pos[3 * j:3 * j + 3]
            if geometry is not None:
                g.append(_set_rows(ca, r, pg, n_f, n_o) - s)   # <= 0
                continue
            g.append(r - half - s)      # <= 0
            g.append(-half - r - s)     # <= 0
        cost = cost + reg / n * ca.sumsqr((uv[:, k] - u_ref) / u_scale)
    xn = xv[:, n]
    g.append(ca.vertcat(xn[3:6], xn[10:13], xn[6:8]))   # terminal rest
    w = ca.vertcat(ca.vec(xv), ca.vec(uv), s)
    solver = ca.nlpsol('limit', 'ipopt',
                       {'x': w, 'f': cost, 'g': ca.vertcat(*g), 'p': pp},
                       {'ipopt.print_level': 0, 'ipopt.sb': 'yes',
                        'ipopt.max_iter': int(max_iter),
                        'ipopt.max_wall_time': float(max_wall_s),
                        'print_time': False, 'error_on_fail': False})
    built = {'solver': solver, 'nx': nx, 'n': n, 'substeps': substeps,
             'rows': 6 if geometry is None else sum(geometry)}
    _SOLVERS[key] = built
    return built


#: eps (m^2) of the smooth obstacle distance sqrt(|P (r - c)|^2 + eps)
OBSTACLE_EPS_M2 = 1.0e-6


def _set_rows(ca, r, pg, n_f, n_o):
    """
    Return the excursions (n_f + n_o,) of position r beyond every face and obstacle.

    Face i: ``n_i . r - d_i`` (``pg[4i:4i+4]`` = n, d); obstacle j:
    ``R_j - sqrt(|P_j (r - c_j)|^2 + eps)`` (``pg[4 n_f + 5j:...]`` = c, R,
    p_z; ``P = diag(1, 1, p_z)``: 1 a sphere, 0 a pillar).
    """
    out = []
    for i in range(n_f):
        f = pg[4 * i:4 * i + 4]
        out.append(f[0] * r[0] + f[1] * r[1] + f[2] * r[2] - f[3])
    for j in range(n_o):
        o = pg[4 * n_f + 5 * j:4 * n_f + 5 * j + 5]
        e = r - o[0:3]
        dist2 = e[0] * e[0] + e[1] * e[1] + o[4] * e[2] * e[2]
        out.append(o[3] - ca.sqrt(dist2 + OBSTACLE_EPS_M2))
    return ca.vertcat(*out)


def _geometry_params(sset, centre):
    """Return (n_faces, n_obstacles) and the parameters of a SafeSet, ``centre`` at the origin."""
    vals = []
    for n, d in sset.faces:
        n = np.asarray(n, dtype=float)
        vals += [*n, float(d) - float(n @ centre)]
    for c, rad in sset.spheres:
        vals += [*(np.asarray(c) - centre), rad, 1.0]
    for c, rad in sset.cylinders:
        vals += [c[0] - centre[0], c[1] - centre[1], 0.0, rad, 0.0]
    return ((len(sset.faces), len(sset.spheres) + len(sset.cylinders)),
            np.array(vals, dtype=float))


# -- re-simulation ---------------------------------------------------------
class _HoldPoint:
    """A PD tracker's reference: one point at rest, with a yaw."""

    def __init__(self, point, yaw_rad):
        """Hold ``point`` (3,) at yaw ``yaw_rad``."""
        self.point = np.asarray(point, dtype=float)
        self.yaw_rad = float(yaw_rad)

    def __call__(self, t):
        """Return (position, velocity, acceleration) at t: the point, at rest."""
        zero = np.zeros(3)
        return self.point, zero, zero


def _yaw(q):
    qx, qy, qz, qw = q
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def resimulate(vehicle, x0, commands, steps_per_interval, total_steps,
               vehicle_model='rotors', hold_after=True):
    """
    Fly the commands on the package's model; return (positions, node positions).

    Each command (rotor thrusts, or the wrench for 'ideal') is held over
    ``steps_per_interval`` physics steps of :data:`PHYSICS_DT_S` through the
    trial's actuator and :func:`rk4_step_fast`; the remaining steps up to
    ``total_steps`` are flown by the package's PD tracker holding the last
    position at rest at :data:`CONTROL_DT_S` (``hold_after``) or with the
    last command held. Returns the positions after every physics step
    ``(total_steps, 3)`` and at the ends of the intervals flown in full
    ``(<= len(commands), 3)`` (the trial may end within the last one).
    """
    ideal = vehicle_model == 'ideal'
    actuator = make_actuator('wrench' if ideal else 'rotors', vehicle,
                             PHYSICS_DT_S)
    alloc = vehicle.allocation_matrix()
    x = np.array(x0, dtype=float)
    positions = np.empty((total_steps, 3))
    nodes = []
    k = 0
    for cmd in commands:
        u = np.asarray(cmd, dtype=float) if ideal else alloc @ np.asarray(cmd)
        n = min(steps_per_interval, total_steps - k)
        for wrench in actuator.wrenches(u, n):
            x = rk4_step_fast(x, wrench, PHYSICS_DT_S, vehicle)
            positions[k] = x[0:3]
            k += 1
        if n == steps_per_interval:    # a node the NLP has too
            nodes.append(x[0:3])
        if k >= total_steps:
            break
    last = u
    tracker = None
    if hold_after and k < total_steps:
        tracker = PDTracker(_HoldPoint(x[0:3], _yaw(x[6:10])), PDGains(), vehicle)
    per = max(1, int(round(CONTROL_DT_S / PHYSICS_DT_S)))
    while k < total_steps:
        if tracker is not None:
            last = tracker(0.0, x)
        n = min(per, total_steps - k)
        for wrench in actuator.wrenches(last, n):
            x = rk4_step_fast(x, wrench, PHYSICS_DT_S, vehicle)
            positions[k] = x[0:3]
            k += 1
    return positions, np.array(nodes).reshape(-1, 3)


def box_violation(box, positions):
    """Return the largest Euclidean distance (m) outside the box (as SafeBox.violation)."""
    r = np.asarray(positions, dtype=float).reshape(-1, 3)
    if not len(r):
        return 0.0
    out = np.maximum(np.asarray(box.min_m) - r, 0.0) + \
        np.maximum(r - np.asarray(box.max_m), 0.0)
    return float(np.sqrt((out * out).sum(axis=1)).max())


# -- the oracle ------------------------------------------------------------
def physical_limit(vehicle, box, x0, duration_s=None, horizon_s=4.0,
                   intervals=50, substeps=4, vehicle_model='rotors',
                   max_iter=300, max_wall_s=30.0, mismatch_tol_m=0.01,
                   inner_margin_m=0.01, regularization=1.0e-4,
                   retries=RETRIES, safe_set=None):
    """
    Return the least excursion (m) the trial's vehicle can achieve from x0.

    Parameters
    ----------
    vehicle : VehicleParams
        The trial's vehicle (mass, inertia, rotors, motor time constant).
    box : SafeBox
        The trial's box.
    x0 : array (13,)
        The trial's initial state; the rotors start at hover thrust (as
        the trial's actuator).
    duration_s : float, optional
        The trial's duration (default ``horizon_s``): the optimal control
        covers ``min(duration_s, horizon_s)``; a longer trial is flown on by
        the PD tracker from the rest the NLP ends at.
    horizon_s : float
        Horizon of the optimal control, s.
    intervals, substeps : int
        Commands over the horizon (``horizon_s / intervals`` each, rounded to
        the physics step), and RK4 steps (box checked after each) per command.
    vehicle_model : str
        'rotors' (rotor thrusts as controls, the trial's rotor actuator) or
        'ideal' (the wrench in the input box, the ideal actuator).
    max_iter, max_wall_s
        IPOPT's iteration and wall-time limits.
    mismatch_tol_m : float
        Largest distance (m) allowed between the NLP's nodes and the
        re-simulated flight; beyond it the result is unknown.
    inner_margin_m : float
        How far inside (m) the NLP asks the flight to stay where it can.
    regularization : float
        Weight of the commands' squared distance from hover (each
        normalised by its range), averaged over the intervals.
    retries : sequence of (intervals, max_iter)
        Solves tried in turn, finer, while the result is unknown (default
        :data:`RETRIES`); the first known one is returned, else the last.
    safe_set : SafeSet, optional
        Measure the excursion against this set (a fence trial's,
        :func:`.fence.measure_set`) instead of ``box``: every face
        ``n . r - d <= s`` (linear, like the box's) and every obstacle
        ``R - sqrt(|P (r - c)|^2 + eps) <= s`` (smooth), and the re-flown
        flight scored with :meth:`SafeSet.violation`. None (default): the
        box, exactly as without it.

    Returns
    -------
    LimitResult

    """
    kwargs = {'duration_s': duration_s, 'horizon_s': horizon_s,
              'substeps': substeps, 'vehicle_model': vehicle_model,
              'max_wall_s': max_wall_s, 'mismatch_tol_m': mismatch_tol_m,
              'inner_margin_m': inner_margin_m,
              'regularization': regularization, 'safe_set': safe_set}
    spent = 0.0
    tries = ((intervals, max_iter),) + tuple(retries)
    for attempt, (n, iters) in enumerate(tries, 1):
        res = _solve(vehicle, box, x0, intervals=n, max_iter=iters, **kwargs)
        spent += res.solve_time_s
        if res.status != 'unknown' or attempt == len(tries):
            break
    note = '' if attempt == 1 else f' (attempt {attempt}: {n} intervals)'
    return dataclasses.replace(res, solve_time_s=spent, attempts=attempt,
                               message=res.message + note)


def _solve(vehicle, box, x0, duration_s, horizon_s, intervals, substeps,
           vehicle_model, max_iter, max_wall_s, mismatch_tol_m,
           inner_margin_m, regularization, safe_set=None):
    """Solve the NLP once and re-simulate its commands: :func:`physical_limit`'s work."""
    duration = horizon_s if duration_s is None else float(duration_s)
    total_steps = max(1, int(round(duration / PHYSICS_DT_S)))
    horizon = min(float(horizon_s), duration)
    spi = max(1, int(round(float(horizon_s) / intervals / PHYSICS_DT_S)))
    n = max(1, min(intervals, int(math.ceil(round(horizon / PHYSICS_DT_S) / spi))))
    terminal = n * spi < total_steps   # the trial goes on: end at rest
    h = spi * PHYSICS_DT_S
    ideal = vehicle_model == 'ideal'
    tau_m = 0.0 if ideal else float(vehicle.motor_time_constant_s)
    lag = tau_m > 0.0
    x0 = np.asarray(x0, dtype=float)
    if safe_set is not None:
        box = safe_set.box
    centre = 0.5 * (np.asarray(box.min_m) + np.asarray(box.max_m))
    half = 0.5 * (np.asarray(box.max_m) - np.asarray(box.min_m))
    geometry, geo_params = None, np.zeros(0)
    if safe_set is not None:
        geometry, geo_params = _geometry_params(safe_set, centre)
    if ideal:
        u_lo, u_hi = np.array(vehicle.u_min), np.array(vehicle.u_max)
        u_hover = np.clip([vehicle.hover_thrust_n, 0.0, 0.0, 0.0], u_lo, u_hi)
    else:
        u_lo = np.full(4, vehicle.rotor_thrust_min_n)
        u_hi = np.full(4, vehicle.rotor_thrust_max_n)
        u_hover = np.clip(vehicle.allocation_inverse()
                          @ [vehicle.hover_thrust_n, 0.0, 0.0, 0.0], u_lo, u_hi)
    built = _build(n, int(substeps), lag, ideal, int(max_iter), float(max_wall_s),
                   geometry)
    nx = built['nx']
    params = np.concatenate((
        [vehicle.mass_kg, vehicle.gravity_mps2], vehicle.inertia_kgm2,
        np.asarray(vehicle.allocation_matrix()).reshape(-1),
        [tau_m if lag else 1.0], half, [h, regularization],
        u_hover, np.maximum(u_hi - u_lo, 1e-9), geo_params))
    # start: x0 fixed (the box centred at the origin); guess: hover at rest
    # at the start's position (pulled into the box), level, the start's yaw
    start = x0.copy()
    start[0:3] -= centre
    if lag:
        start = np.concatenate((start, u_hover))
    guess_x = np.empty((nx, n + 1))
    rest = np.zeros(nx)
    if safe_set is None:
        rest[0:3] = np.clip(start[0:3], -half, half)
    else:
        rest[0:3] = safe_set.nearest_safe_point(x0[0:3]) - centre
    yaw = _yaw(x0[6:10])
    rest[6:10] = (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))
    if lag:
        rest[13:17] = u_hover
    guess_x[:, :] = rest[:, None]
    guess_x[:, 0] = start
    guess_u = np.tile(u_hover[:, None], (1, n))
    w0 = np.concatenate((guess_x.T.reshape(-1), guess_u.T.reshape(-1), [0.0]))
    inf = np.inf
    lbx = np.concatenate((np.tile(np.full(nx, -inf), n + 1),
                          np.tile(u_lo, n), [-float(inner_margin_m)]))
    ubx = np.concatenate((np.tile(np.full(nx, inf), n + 1),
                          np.tile(u_hi, n), [inf]))
    lbx[0:nx] = start
    ubx[0:nx] = start
    rows = built['rows'] * int(substeps)
    per = nx + rows
    lbg = np.tile(np.concatenate((np.zeros(nx), np.full(rows, -inf))), n)
    ubg = np.tile(np.concatenate((np.zeros(nx), np.zeros(rows))), n)
    assert len(lbg) == per * n
    term = np.zeros(8) if terminal else np.full(8, inf)
    lbg = np.concatenate((lbg, -term))
    ubg = np.concatenate((ubg, term))
    solver = built['solver']
    t0 = time.perf_counter()
    try:
        sol = solver(x0=w0, p=params, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        message = str(stats.get('return_status', 'unknown'))
        iterations = int(stats.get('iter_count', 0))
        w = np.asarray(sol['x']).reshape(-1)
    except RuntimeError as exc:       # the NLP could not be evaluated
        message, iterations, w = f'IPOPT error: {exc}', 0, None
    solve_s = time.perf_counter() - t0
    common = {'solve_time_s': solve_s, 'iterations': iterations,
              'interval_s': h}
    if w is None or message not in CONVERGED or not np.all(np.isfinite(w)):
        return LimitResult(None, 'unknown', f'{message}: no solution',
                           **common)
    xs = w[0:nx * (n + 1)].reshape(n + 1, nx)
    commands = w[nx * (n + 1):nx * (n + 1) + 4 * n].reshape(n, 4)
    commands = np.clip(commands, u_lo, u_hi)
    predicted = max(0.0, float(w[-1]))
    positions, nodes = resimulate(vehicle, x0, commands, spi, total_steps,
                                  vehicle_model, hold_after=terminal)
    mismatch = float(np.linalg.norm(nodes - (xs[1:len(nodes) + 1, 0:3] + centre),
                                    axis=1).max(initial=0.0))
    if safe_set is None:
        limit = box_violation(box, positions)
    else:
        limit = SetMeter(safe_set).violation(positions)
    common.update(predicted_m=predicted, mismatch_m=mismatch, commands=commands)
    if not (mismatch <= mismatch_tol_m and math.isfinite(limit)):
        return LimitResult(None, 'unknown',
                           f'{message}; the re-simulated flight is {mismatch:.3g} m '
                           f"from the NLP's (> {mismatch_tol_m:g} m)", **common)
    status = 'viable' if limit <= VIABLE_M else 'excursion'
    return LimitResult(limit, status, message, **common)


def trial_limit(trial, vehicle_model='rotors', **options):
    """Return :func:`physical_limit` of a trial's ingredients (:func:`.trial.build_trial`)."""
    options.setdefault('safe_set', trial.get('safe_set'))
    return physical_limit(trial['vehicle'], trial['box'], trial['x0'],
                          duration_s=trial['duration_s'],
                          vehicle_model=vehicle_model, **options)
