"""
What a trial draws from its seed: box, gains, vehicle and initial state.

The distributions are listed in ``bench/falsify.py``'s docstring; the
nominal controller is drawn by :mod:`.nominals`.
"""

import math

import numpy as np
from quad_cbf_ros.core.filter.barriers import BarrierGains, SafeBox
from quad_cbf_ros.core.model.rotation import normalize_quaternion, quaternion_from_rotvec
from quad_cbf_ros.core.model.vehicle import perturbed_vehicle

from .safe_set import LP_MARGIN_MIN, safe_set_margin

PAPER_P_XY = (1.0, 4.0, 5.0, 5.0)
PAPER_P_Z = (1.0, 5.0, 10.0, 10.0)
MAX_STATE_DRAWS = 100000


def trial_seed(seed, index):
    """Return the seed (int < 2**53) of trial ``index`` of campaign ``seed``."""
    words = np.random.SeedSequence([int(seed), int(index)]).generate_state(
        2, np.uint32)
    return int((int(words[0]) << 21) ^ int(words[1]))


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
    return perturbed_vehicle(rng, 0.3)


def random_unit(rng):
    """Return a unit vector (3,) uniform on the sphere."""
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _draw_state(rng, box):
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    pos = rng.uniform(lo, hi)
    if rng.random() < 0.5:             # close to a random face
        axis = int(rng.integers(3))
        depth = min(rng.uniform(0.0, 0.5), (hi[axis] - lo[axis]) / 2)
        pos[axis] = lo[axis] + depth if rng.random() < 0.5 else hi[axis] - depth
    return np.concatenate((pos, draw_motion(rng)))


def draw_motion(rng):
    """
    Return velocity, quaternion and body rates (10,) of an initial state.

    Velocity up to 3 m/s; attitude near level, strongly tilted (up to
    upside down) or uniform over SO(3), a third each; body rates up to
    6 rad/s.
    """
    vel = random_unit(rng) * rng.uniform(0.0, 3.0)
    mode = rng.random()
    if mode < 1.0 / 3.0:               # near level
        axis = np.array([*random_unit(rng)[:2], 0.0])
        n = np.linalg.norm(axis)
        axis = axis / n if n > 0 else np.array([1.0, 0.0, 0.0])
        tilt = rng.uniform(0.0, math.radians(30.0))
        quat = quaternion_from_rotvec(axis * tilt)
        yaw = quaternion_from_rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        quat = _qmul(quat, yaw)
    elif mode < 2.0 / 3.0:             # strongly tilted, up to upside down
        axis = np.array([*random_unit(rng)[:2], 0.0])
        n = np.linalg.norm(axis)
        axis = axis / n if n > 0 else np.array([1.0, 0.0, 0.0])
        tilt = rng.uniform(math.radians(30.0), math.pi)
        quat = quaternion_from_rotvec(axis * tilt)
        yaw = quaternion_from_rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        quat = _qmul(quat, yaw)
    else:                              # uniform over SO(3)
        quat = normalize_quaternion(rng.normal(size=4))
    rates = random_unit(rng) * rng.uniform(0.0, 6.0)
    return np.concatenate((vel, quat, rates))


def _qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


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
