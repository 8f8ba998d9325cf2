"""
The backup recovery alone, on every vehicle the falsification campaign draws.

:class:`quad_cbf_ros.core.filter.recovery.BackupController` is what the
filter flies when no command meets its rows (issue 15, item 4). Here it flies
alone, its command made realizable exactly as the filter's ``_admissible``
does on rotors (:meth:`.RotorInputSet.allocate` with ``priority='attitude'``),
through the offline plant (four rotors, RK4 at 1 kHz, control at 200 Hz), on
vehicles drawn as the campaign draws them (mass, inertia, torque and thrust
limits each +-30 % of the IF750A), each without and with the scenarios'
30 ms motor lag, from starts well inside a box: up to 3 m/s in any
direction, up to 60 deg of tilt, up to 3 rad/s about any axis.

What must hold on every flight:

* it ends in a hover: speed below 0.05 m/s, tilt below 2 deg, roll and pitch
  rates below 0.1 rad/s, after 3 s (the yaw rate only must not grow by more than
  ``YAW_GROWTH_RPS``: the rotors' drag torque, 0.024 N m, takes seconds to
  stop a spin);
* it never leaves the box (the starts leave room for the braking distance,
  see ``ROOM_M``);
* it does not chatter: a control law that is continuous in the state moves
  the thrust by at most ``m |a_d| |omega| dt``, a few percent of the thrust
  range per 5 ms step (20 m/s^2 and 10 rad/s: 0.3 N on 39 N); a step of more
  than ``JUMP_FRACTION`` of the range is a discontinuity, and the flight may
  have none (the measured problem: 5 N <-> 22 N every few steps, torques at
  their limits).
"""

from dataclasses import replace
import math

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.filter.recovery import BackupController, PredictiveBackup
from quad_cbf_ros.core.filter.rotor_set import RotorInputSet
from quad_cbf_ros.core.model.plant import Plant
from quad_cbf_ros.core.model.rotation import quaternion_from_rotvec, quaternion_multiply
from quad_cbf_ros.core.model.vehicle import IF750A, perturbed_vehicle

N_VEHICLES = 250
#: vehicles drawn for each of the predictive recovery's other variants
N_VARIANT_VEHICLES = 60
LAGS_S = (0.0, 0.03)
CONTROL_HZ = 200.0
SUBSTEPS = 5                      # RK4 at 1 kHz
DURATION_S = 3.0
SEED = 15_4
BOX = SafeBox((-5.0, -5.0, 0.0), (5.0, 5.0, 8.0))
#: starts lie this far inside every face: the backup brakes at up to
#: G tan(45 deg) sideways after levelling (3 m/s: about 1 m)
ROOM_M = 2.5
MAX_SPEED_MPS = 3.0
MAX_TILT_RAD = math.radians(60.0)
MAX_RATE_RPS = 3.0
#: the hover at the end
SPEED_TOL_MPS = 0.05
TILT_TOL_RAD = math.radians(2.0)
RATE_TOL_RPS = 0.1
#: the yaw rate may grow by this much (rad/s): yaw is the mixer's last
#: priority, and while roll and pitch turn, (J_x - J_y) w_x w_y moves
#: angular momentum into yaw (measured: up to 0.85 rad/s after 3 s on these
#: 600 flights of 300 vehicles, the 500 here among them)
YAW_GROWTH_RPS = 1.5
#: a thrust step larger than this fraction of the thrust range is a jump
JUMP_FRACTION = 0.2


def draw_vehicle(rng, lag_s):
    """Return VehicleParams as the campaign draws them, with a motor lag (s)."""
    return perturbed_vehicle(rng, 0.3, lag_s)


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def draw_start(rng, box=BOX, room_m=ROOM_M):
    """Return a state (13,) at least room_m inside the box, moving and tilted."""
    lo = np.array(box.min_m) + room_m
    hi = np.array(box.max_m) - room_m
    pos = rng.uniform(lo, hi)
    vel = _unit(rng) * rng.uniform(0.0, MAX_SPEED_MPS)
    heading = rng.uniform(-math.pi, math.pi)
    axis = np.array((math.cos(heading), math.sin(heading), 0.0))
    tilt = quaternion_from_rotvec(axis * rng.uniform(0.0, MAX_TILT_RAD))
    yaw = quaternion_from_rotvec((0.0, 0.0, rng.uniform(-math.pi, math.pi)))
    quat = quaternion_multiply(tilt, yaw)
    rates = _unit(rng) * rng.uniform(0.0, MAX_RATE_RPS)
    return np.concatenate((pos, vel, quat, rates))


def tilt_of(x):
    """Return the angle (rad) between z_B and the world z of state x."""
    qx, qy = float(x[6]), float(x[7])
    return math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (qx * qx + qy * qy))))


def outside_m(r, box=BOX):
    """Return the distance (m) of position r outside the box (0 inside)."""
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    return float(np.linalg.norm(np.maximum(lo - r, 0.0) + np.maximum(r - hi, 0.0)))


def fly(vehicle, x0, box=BOX, duration_s=DURATION_S, variant=None, backup=None,
        thrusts_n=None):
    """
    Fly the backup alone from x0; return what the checks need.

    The command is the backup's (no force estimate) made realizable as the
    filter's ``_admissible`` makes it on rotors. ``variant``: one of
    :data:`PredictiveBackup.VARIANTS` (default: the default law);
    ``backup``: a law object instead; ``thrusts_n`` (4,): the rotors'
    thrusts at the start (default: the actuator's own start).
    """
    if backup is None and variant is None:
        backup = BackupController(vehicle, box)
    elif backup is None:
        backup = PredictiveBackup.law(vehicle, box, variant)
    rotors = RotorInputSet(vehicle)
    dt = 1.0 / CONTROL_HZ
    plant = Plant(vehicle, 'rotors', dt / SUBSTEPS)
    if thrusts_n is not None:
        plant.actuator.thrusts_n = np.array(thrusts_n, dtype=float)
    n = int(round(duration_s * CONTROL_HZ))
    x = np.array(x0, dtype=float)
    thrust = np.empty(n)
    worst_out = 0.0
    lo, hi = box.min_m, box.max_m
    for k in range(n):
        u = backup(k * dt, x, None)
        u = rotors.allocate(u, vehicle.u_min, vehicle.u_max, priority='attitude')
        thrust[k] = u[0]
        x = plant.advance(x, u, SUBSTEPS)
        if any(x[i] < lo[i] or x[i] > hi[i] for i in range(3)):
            worst_out = max(worst_out, outside_m(x[0:3], box))
    steps = np.abs(np.diff(thrust))
    return {'x': x, 'thrust': thrust, 'outside_m': worst_out,
            'jumps': int((steps > JUMP_FRACTION * rotors.thrust_range[1]).sum()),
            'max_step_frac': float(steps.max() / rotors.thrust_range[1]),
            'speed': float(np.linalg.norm(x[3:6])), 'tilt': tilt_of(x),
            'rate_xy': float(np.linalg.norm(x[10:12])),
            'yaw_rate': abs(float(x[12])), 'yaw_rate0': abs(float(x0[12]))}


def campaign(n_vehicles=N_VEHICLES, seed=SEED, variant=None):
    """Return one flight record per drawn vehicle and lag, with its draw."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_vehicles):
        drawn = draw_vehicle(rng, LAGS_S[0])
        x0 = draw_start(rng)
        for lag in LAGS_S:
            vehicle = replace(drawn, motor_time_constant_s=lag)
            rec = fly(vehicle, x0, variant=variant)
            rec.update(index=i, lag_s=lag, vehicle=vehicle, x0=x0)
            out.append(rec)
    return out


def failures(rec):
    """Return the list of properties the flight record violates."""
    bad = []
    if not (rec['speed'] < SPEED_TOL_MPS and rec['tilt'] < TILT_TOL_RAD
            and rec['rate_xy'] < RATE_TOL_RPS):
        bad.append('no hover')
    if rec['yaw_rate'] > rec['yaw_rate0'] + YAW_GROWTH_RPS:
        bad.append('yaw rate grew')
    if rec['outside_m'] > 0.0:
        bad.append('left the box')
    if rec['jumps'] > 0:
        bad.append('thrust jumps')
    if not np.isfinite(rec['x']).all():
        bad.append('not finite')
    return bad


def _describe(rec):
    return (f"vehicle {rec['index']} lag {rec['lag_s']} s: {failures(rec)}; "
            f"speed {rec['speed']:.3f} m/s, tilt {math.degrees(rec['tilt']):.2f} deg, "
            f"rates {rec['rate_xy']:.3f} rad/s, outside {rec['outside_m']:.3f} m, "
            f"{rec['jumps']} jumps (largest step {rec['max_step_frac']:.0%}), "
            f"x0 {np.round(rec['x0'], 3).tolist()}")


@pytest.fixture(scope='module')
def flights():
    return campaign()


def test_the_draw_covers_the_campaigns_vehicles(flights):
    """The drawn set spans the +-30 % and both lags (else the test is weak)."""
    mass = np.array([r['vehicle'].mass_kg for r in flights])
    jxx = np.array([r['vehicle'].inertia_kgm2[0] for r in flights])
    assert len(flights) == 2 * N_VEHICLES
    assert mass.min() < 0.75 * IF750A.mass_kg and mass.max() > 1.25 * IF750A.mass_kg
    assert jxx.min() < 0.75 * IF750A.inertia_kgm2[0]
    assert jxx.max() > 1.25 * IF750A.inertia_kgm2[0]
    assert {r['lag_s'] for r in flights} == set(LAGS_S)
    tilt0 = np.array([tilt_of(r['x0']) for r in flights])
    assert tilt0.max() > math.radians(55.0)


def test_backup_reaches_a_hover_inside_without_chattering(flights):
    """Every flight: a hover in the box by the end, never out, no thrust jump."""
    bad = [r for r in flights if failures(r)]
    assert not bad, (f'{len(bad)} of {len(flights)} flights fail; first: '
                     + '; '.join(_describe(r) for r in bad[:5]))


@pytest.mark.parametrize('variant', PredictiveBackup.VARIANTS[1:])
def test_every_predictive_variant_reaches_a_hover_without_chattering(variant):
    """The predictive recovery's other laws meet the same checks (fewer draws)."""
    flights = campaign(N_VARIANT_VEHICLES, variant=variant)
    bad = [r for r in flights if failures(r)]
    assert not bad, (f'variant {variant}: {len(bad)} of {len(flights)} flights fail; '
                     'first: ' + '; '.join(_describe(r) for r in bad[:5]))
