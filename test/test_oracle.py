"""The physical limit of a falsification trial (bench/falsification/oracle.py)."""

import dataclasses
import math
import os
import sys

import numpy as np
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.model.actuator import RotorActuator
from quad_cbf_ros.core.model.dynamics import rk4_step_fast
from quad_cbf_ros.core.model.vehicle import IF750A

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import oracle  # noqa: E402, I100
from falsification.trial import build_trial  # noqa: E402

#: a trial the filter loses by ~2.4 m (bench/falsify.py --replay ...)
REPRODUCER_SEED = 6874026787845751
BOX = SafeBox((-5.0, -5.0, 0.0), (5.0, 5.0, 10.0))
SPEED_MPS = 3.0
GAP_M = 0.1
#: upside down (180 deg about x), 3 m/s toward the +x face 0.1 m away
INVERTED = np.array([BOX.max_m[0] - GAP_M, 0.0, 5.0, SPEED_MPS, 0.0, 0.0,
                     1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def braking_bound(vehicle, speed, gap):
    """
    Return a lower bound (m) on the excursion of any flight from INVERTED.

    The acceleration along x is ``f_T / m`` times the x component of the
    body z axis, at most ``4 f_i,max / m`` in size whatever the attitude: even
    with the vehicle turned at once, stopping from ``speed`` takes
    ``speed^2 / (2 a_max)``. The flip itself (it starts upside down, pushing
    along -z) only adds to that.
    """
    a_max = 4.0 * vehicle.rotor_thrust_max_n / vehicle.mass_kg
    return speed ** 2 / (2.0 * a_max) - gap


def fly(vehicle, x0, commands, steps_per_command):
    """Fly rotor-thrust commands (N) on the rotor actuator and RK4; return positions."""
    act = RotorActuator(vehicle, oracle.PHYSICS_DT_S)
    x = np.array(x0, dtype=float)
    out = []
    for f in commands:
        for wrench in act.wrenches(vehicle.wrench_from_rotor_thrusts(f),
                                   steps_per_command):
            x = rk4_step_fast(x, wrench, oracle.PHYSICS_DT_S, vehicle)
            out.append(x[0:3])
    return np.array(out)


def test_the_reproducers_start_is_viable():
    """The filter leaves the box by ~2.4 m; an optimal flight stays inside."""
    tr = build_trial(REPRODUCER_SEED)
    res = oracle.trial_limit(tr)
    assert res.status == 'viable', res
    assert res.limit_m is not None and res.limit_m <= 1.0e-3
    assert res.mismatch_m <= 0.01
    veh = tr['vehicle']
    assert res.commands.shape == (50, 4)
    assert res.commands.min() >= veh.rotor_thrust_min_n
    assert res.commands.max() <= veh.rotor_thrust_max_n
    # flown here, independently of the oracle's own re-simulation: the
    # horizon's flight stays within 1 mm of the box
    spi = int(round(res.interval_s / oracle.PHYSICS_DT_S))
    pos = fly(veh, tr['x0'], res.commands, spi)
    assert len(pos) == 4000
    assert oracle.box_violation(tr['box'], pos) <= 1.0e-3
    # ... and ends at rest, level (the PD tracker holds it for the rest of
    # the trial's 6.7 s, which limit_m covers)
    assert tr['duration_s'] > 4.0


def test_an_inverted_start_rushing_at_a_face_is_an_excursion():
    """Upside down at 3 m/s, 0.1 m from a face: no command saves it."""
    res = oracle.physical_limit(IF750A, BOX, INVERTED)
    bound = braking_bound(IF750A, SPEED_MPS, GAP_M)
    assert bound > 0.07                 # 9 / (2 * 26) - 0.1 = 0.073 m
    assert res.status == 'excursion', res
    # an achieved flight cannot beat physics ...
    assert res.limit_m >= bound
    # ... and the optimum is no worse than a crude manoeuvre: roll 90 deg
    # rest to rest at tau_max / J_xx (2 sqrt(pi/2 / 131) = 0.22 s, rounded
    # up to 0.25 s) coasting at 3 m/s, then brake at a_max: 0.75 + 0.17 m
    assert res.limit_m <= 0.92
    # the NLP's flight and the re-simulated one agree
    assert abs(res.predicted_m - res.limit_m) <= 0.01
    assert res.mismatch_m <= 0.01


def test_motor_lag_enters_the_limit():
    """With the scenarios' 30 ms lag the start is still lost, by no less."""
    lagged = dataclasses.replace(IF750A, motor_time_constant_s=0.03)
    res = oracle.physical_limit(lagged, BOX, INVERTED, horizon_s=2.0,
                                intervals=25)
    assert res.interval_s == 0.08
    assert res.status == 'excursion', res
    assert res.limit_m >= braking_bound(lagged, SPEED_MPS, GAP_M)
    assert res.mismatch_m <= 0.01
    assert abs(res.predicted_m - res.limit_m) <= 0.01


def test_a_failed_solve_is_unknown_never_viable():
    # IPOPT stopped after one iteration: no claim at all
    res = oracle.physical_limit(IF750A, BOX, INVERTED, intervals=10, max_iter=1,
                                retries=())
    assert res.status == 'unknown' and res.limit_m is None
    assert 'Maximum_Iterations_Exceeded' in res.message and res.attempts == 1
    # hover at the centre is viable, but not when the solver cannot finish
    centre = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                       0.0, 0.0, 0.0])
    res = oracle.physical_limit(IF750A, BOX, centre, intervals=10, max_iter=1,
                                retries=((10, 1),))
    assert res.status == 'unknown' and res.limit_m is None and res.attempts == 2
    # a converged solve whose flight is not the NLP's is unknown too
    res = oracle.physical_limit(IF750A, BOX, INVERTED, mismatch_tol_m=0.0,
                                retries=())
    assert res.status == 'unknown' and res.limit_m is None
    assert 're-simulated' in res.message
    assert math.isfinite(res.mismatch_m) and res.mismatch_m > 0.0


def test_an_unknown_solve_is_retried():
    centre = np.array([0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
                       0.0, 0.0, 0.0])
    res = oracle.physical_limit(IF750A, BOX, centre, intervals=10, max_iter=1,
                                retries=((10, 300),))
    assert res.attempts == 2 and 'attempt 2' in res.message
    assert res.status == 'viable' and res.limit_m == 0.0
