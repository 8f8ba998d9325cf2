"""Metrics of a run, computed from its log alone (backend-independent)."""

import math

import numpy as np

from .rotation import quaternion_conjugate, quaternion_multiply, rotvec_from_quaternion

#: |u_safe - u_nom| above this (any component) counts as "the filter acted"
ACT_TOLERANCE = 1e-9


def count_rolls(quaternions):
    """
    Completed full rotations about a body axis, from an attitude sequence.

    The body-frame rotation between consecutive attitudes,
    ``log(q_k^-1 q_k+1)``, is summed per body axis; the result is the
    largest ``floor(|angle| / 2 pi)`` over the three axes. Samples must be
    dense enough that each step turns by less than pi.
    """
    q = np.asarray(quaternions, dtype=float)
    if len(q) < 2:
        return 0
    total = np.zeros(3)
    for a, b in zip(q[:-1], q[1:]):
        total += rotvec_from_quaternion(
            quaternion_multiply(quaternion_conjugate(a), b))
    return int(np.max(np.floor(np.abs(total) / (2.0 * math.pi))))


def tilt_deg(quaternions):
    """Tilt (angle between z_B and z_I) in degrees for each row (N,)."""
    q = np.asarray(quaternions, dtype=float)
    c = 1.0 - 2.0 * (q[:, 0] ** 2 + q[:, 1] ** 2)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def compute_metrics(log, box, dt_s, wall_time_s=None):
    """
    Metrics dict (JSON-ready) of a RunLog against a SafeBox.

    ``dt_s`` is the control period; ``wall_time_s`` the run's wall time.
    """
    n = len(log)
    pos = log.state[:, 0:3]
    lo = np.asarray(box.min_m)
    hi = np.asarray(box.max_m)
    outside = np.maximum(lo - pos, 0.0) + np.maximum(pos - hi, 0.0)
    viol = np.linalg.norm(outside, axis=1) if n else np.zeros(0)
    margins = np.minimum(pos - lo, hi - pos).min(axis=1) if n else np.zeros(0)
    acted = (np.abs(log.u_safe - log.u_nom) > ACT_TOLERANCE).any(axis=1)
    first = float(log.t[np.argmax(acted)]) if acted.any() else None
    sim_time = float(log.t[-1] + dt_s) if n else 0.0
    ft = log.filter_time_s[np.isfinite(log.filter_time_s)] * 1e6
    status = np.asarray(log.status)
    out = {
        'steps': int(n),
        'max_violation_m': float(viol.max()) if n else 0.0,
        'min_margin_m': float(margins.min()) if n else None,
        'first_active_s': first,
        'active_fraction': float(acted.mean()) if n else 0.0,
        'relaxed_steps': int(np.sum(status == 'relaxed')),
        'fallback_steps': int(np.sum(status == 'fallback')),
        'max_slack_m': float(log.slack.max()) if n else 0.0,
        'rolls': count_rolls(log.state[:, 6:10]),
        'max_tilt_deg': float(tilt_deg(log.state[:, 6:10]).max()) if n else 0.0,
        'sim_time_s': sim_time,
        'wall_time_s': None if wall_time_s is None else float(wall_time_s),
        'real_time_factor': (sim_time / wall_time_s
                             if wall_time_s else None),
        'filter_median_us': float(np.median(ft)) if len(ft) else None,
        'filter_p99_us': float(np.percentile(ft, 99)) if len(ft) else None,
    }
    return out
