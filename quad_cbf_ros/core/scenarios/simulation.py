"""
Offline (ROS-free) simulation of a scenario: RK4 physics, ZOH control.

Each control step k at ``t_k = k / control_rate``: the nominal controller
and the filter see the state x_k, the safe command is held for
``substeps`` RK4 steps of ``1 / physics_rate`` each, through the scenario's
actuator (:mod:`.actuator`: four lagging, saturating rotors, or the ideal
wrench); each RK4 step holds the wrench of its physics step.

The physics of a control step is one call of a compiled kernel
(:class:`.plant.Plant`), bit-identical to
``for w in actuator.wrenches(u, substeps): x = rk4_step(x, w, dt, vehicle)``;
what remains per step is the nominal controller, the filter and the log.

Several vehicles (a scenario with ``vehicles``, :func:`run_offline_fleet`):
every vehicle is stepped at the same ticks, in lockstep; at tick k each
vehicle's filter is given the others' states x_k as its neighbours (age 0:
the exchange without delay), then every vehicle's command is held over the
same physics steps.
"""

import time

import numpy as np

from .runlog import RunLog
from ..filter.neighbors import neighbor_state
from ..filter.safety_filter import SafetyFilter
from ..model.actuator import make_actuator
from ..model.dynamics import rk4_step
from ..model.plant import Plant


def run_offline(scenario, progress=None, safety_filter=None):
    """
    Simulate ``scenario`` (core.scenario.Scenario); return a RunLog.

    Parameters
    ----------
    scenario : Scenario
        What to simulate.
    progress : callable(sim_time_s, duration_s) or None
        Called about 100 times over the run.
    safety_filter : SafetyFilter or None
        Filter to use (default: built from ``scenario.filter_config``).

    """
    if scenario.vehicles:
        raise ValueError(f'scenario {scenario.name!r} flies '
                         f'{len(scenario.vehicles)} vehicles: run it with '
                         'run_offline_fleet')
    veh = scenario.vehicle
    filt = safety_filter or SafetyFilter(scenario.filter_config)
    nominal = scenario.nominal.build(veh)
    n = scenario.steps
    dt_c = 1.0 / scenario.control_rate_hz
    sub = scenario.substeps
    dt_p = dt_c / sub
    t = np.arange(n) * dt_c
    states = np.empty((n, 13))
    u_nom = np.empty((n, 4))
    u_safe = np.empty((n, 4))
    slack = np.empty(n)
    status = np.empty(n, dtype=object)
    ftime = np.empty(n)
    x = scenario.initial_state.to_array()
    truth = scenario.plant.vehicle(veh)         # what is really flown
    force = scenario.plant.force
    if force is None:
        plant = Plant(truth, scenario.actuator, dt_p)
        advance = plant.advance
    else:
        # an external force: the reference path (the kernels have none)
        actuator = make_actuator(scenario.actuator, truth, dt_p)

        def advance(x, u, n):
            for wrench in actuator.wrenches(u, n):
                x = rk4_step(x, wrench, dt_p, truth, force)
            return x
    step = filt.step
    every = max(1, n // 100)
    ground = scenario.plant.ground_z_m
    land_at = scenario.land_at_s
    for k, t_k in enumerate(t.tolist()):
        if land_at is not None and t_k >= land_at:
            filt.set_landing(True)
            land_at = None
        u0 = nominal(t_k, x)
        res = step(x, u0, t_s=t_k)
        states[k] = x
        u_nom[k] = u0
        u_safe[k] = res.command
        slack[k] = res.slack_m
        status[k] = res.status.value
        ftime[k] = res.solve_time_s
        x = advance(x, res.command, sub)
        if ground is not None and x[2] < ground:
            x = on_ground(x, ground)
        if progress is not None and (k % every == 0 or k == n - 1):
            progress((k + 1) * dt_c, scenario.duration_s)
    return RunLog(t, states, u_nom, u_safe, slack, status, ftime)


def _advancer(scenario, dt_p):
    """Return ``advance(x, u, n)``: n physics steps of the scenario's plant."""
    truth = scenario.plant.vehicle(scenario.vehicle)
    force = scenario.plant.force
    if force is None:
        return Plant(truth, scenario.actuator, dt_p).advance
    actuator = make_actuator(scenario.actuator, truth, dt_p)

    def advance(x, u, n):
        for wrench in actuator.wrenches(u, n):
            x = rk4_step(x, wrench, dt_p, truth, force)
        return x
    return advance


def run_offline_fleet(scenario, progress=None):
    """
    Simulate a scenario with several vehicles; return {name: RunLog}.

    The vehicles (``scenario.vehicles``, in order) are flown in lockstep:
    at tick k every nominal and every filter sees the states x_k, each
    filter with the other vehicles' states (age 0) as its neighbours when
    its configuration has neighbour rows (none: each flies alone, e.g.
    :meth:`.scenario.Scenario.without_neighbors`). Each vehicle has its own
    filter, nominal, actuator and plant (the scenario's vehicle and plant).
    """
    runs = scenario.vehicles
    if not runs:
        raise ValueError(f'scenario {scenario.name!r} flies one vehicle: run it '
                         'with run_offline')
    m = len(runs)
    veh = scenario.vehicle
    cfg = scenario.filter_config
    share = cfg.neighbors.count > 0
    filters = [SafetyFilter(cfg) for _ in runs]
    nominals = [r.nominal.build(veh) for r in runs]
    n = scenario.steps
    dt_c = 1.0 / scenario.control_rate_hz
    sub = scenario.substeps
    dt_p = dt_c / sub
    t = np.arange(n) * dt_c
    advances = [_advancer(scenario, dt_p) for _ in runs]
    logs = [{'states': np.empty((n, 13)), 'u_nom': np.empty((n, 4)),
             'u_safe': np.empty((n, 4)), 'slack': np.empty(n),
             'status': np.empty(n, dtype=object), 'ftime': np.empty(n)}
            for _ in runs]
    xs = [r.initial_state.to_array() for r in runs]
    ground = scenario.plant.ground_z_m
    every = max(1, n // 100)
    for k, t_k in enumerate(t.tolist()):
        others = ([neighbor_state(x, None, None, age_s=0.0) for x in xs]
                  if share else None)
        results = []
        for i in range(m):
            u0 = nominals[i](t_k, xs[i])
            if share:
                nb = [others[j] for j in range(m) if j != i]
                res = filters[i].step(xs[i], u0, t_s=t_k, neighbors=nb)
            else:
                res = filters[i].step(xs[i], u0, t_s=t_k)
            lg = logs[i]
            lg['states'][k] = xs[i]
            lg['u_nom'][k] = u0
            lg['u_safe'][k] = res.command
            lg['slack'][k] = res.slack_m
            lg['status'][k] = res.status.value
            lg['ftime'][k] = res.solve_time_s
            results.append(res)
        for i in range(m):
            x = advances[i](xs[i], results[i].command, sub)
            if ground is not None and x[2] < ground:
                x = on_ground(x, ground)
            xs[i] = x
        if progress is not None and (k % every == 0 or k == n - 1):
            progress((k + 1) * dt_c, scenario.duration_s)
    return {r.name: RunLog(t.copy(), lg['states'], lg['u_nom'], lg['u_safe'],
                           lg['slack'], lg['status'], lg['ftime'])
            for r, lg in zip(runs, logs)}


def on_ground(x, ground_z_m):
    """
    Return the state x (13,) stopped by flat ground at ``ground_z_m`` (m).

    A perfectly inelastic contact: the centre on the ground, velocity and
    body rates zero, the attitude kept.
    """
    x = np.array(x, dtype=float)
    x[2] = ground_z_m
    x[3:6] = 0.0
    x[10:13] = 0.0
    return x


def timed_run_offline(scenario, progress=None):
    """
    run_offline plus the wall time it took (s).

    With several vehicles, run_offline_fleet: the logs are {name: RunLog}.
    """
    t0 = time.perf_counter()
    if scenario.vehicles:
        log = run_offline_fleet(scenario, progress)
    else:
        log = run_offline(scenario, progress)
    return log, time.perf_counter() - t0
