"""Metrics of a run, computed from its log alone (backend-independent)."""

import math

import numpy as np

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
    total = body_rotation_total(quaternions)
    return int(np.max(np.floor(np.abs(total) / (2.0 * math.pi))))


def body_rotation_total(quaternions):
    """
    Return ``sum_k log(q_k^-1 q_k+1)`` (3,), rad: the rotation per body axis.

    Vectorised over the rows (the same as applying
    :func:`.rotation.rotvec_from_quaternion` to each
    :func:`.rotation.quaternion_multiply` of
    :func:`.rotation.quaternion_conjugate` ``(q_k)`` and ``q_k+1`` and
    adding up in order, to rounding).
    """
    q = np.asarray(quaternions, dtype=float)
    if len(q) < 2:
        return np.zeros(3)
    ax, ay, az, aw = -q[:-1, 0], -q[:-1, 1], -q[:-1, 2], q[:-1, 3]
    bx, by, bz, bw = q[1:, 0], q[1:, 1], q[1:, 2], q[1:, 3]
    r = np.stack((aw * bx + ax * bw + ay * bz - az * by,
                  aw * by - ax * bz + ay * bw + az * bx,
                  aw * bz + ax * by - ay * bx + az * bw,
                  aw * bw - ax * bx - ay * by - az * bz), axis=1)
    r[r[:, 3] < 0.0] *= -1.0
    v = r[:, 0:3]
    s = np.linalg.norm(v, axis=1)
    small = s < 1e-12
    angle = 2.0 * np.arctan2(s, r[:, 3])
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, s))
    return np.cumsum(v * scale[:, None], axis=0)[-1]   # added up in order


def tilt_deg(quaternions):
    """Tilt (angle between z_B and z_I) in degrees for each row (N,)."""
    q = np.asarray(quaternions, dtype=float)
    c = 1.0 - 2.0 * (q[:, 0] ** 2 + q[:, 1] ** 2)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def compute_metrics(log, box, dt_s, wall_time_s=None, safe_set=None,
                    ground_z_m=None, land_at_s=None):
    """
    Metrics dict (JSON-ready) of a RunLog against a SafeBox.

    ``dt_s`` is the control period; ``wall_time_s`` the run's wall time.
    ``safe_set`` (a :class:`..filter.safe_set.SafeSet`) with a polygon fence
    or obstacles: the violation and margin are measured against it (the
    fence and every obstacle), and ``max_fence_violation_m``,
    ``min_obstacle_clearance_m`` are added. With ``ground_z_m`` (a vehicle
    that takes off and lands) the floor counts only while it is in force:
    from the first step the vehicle is inside up to ``land_at_s``; before
    and after, the floor is the ground (``touchdown_speed_mps``: the
    descent speed of the last step before the vehicle stands on it).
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
    if safe_set is not None and n and (safe_set.is_polygon
                                       or safe_set.obstacle_names()):
        probe = pos
        if ground_z_m is not None:
            floor = safe_set.z_range[0]
            inside = pos[:, 2] >= floor
            start = int(np.argmax(inside)) if inside.any() else n
            stop = n if land_at_s is None else int(np.searchsorted(
                log.t, land_at_s))
            free = np.ones(n, dtype=bool)
            free[start:max(start, stop)] = False
            # where the floor is not in force, a height below it counts
            # as at the floor (the ground is not the filter's)
            probe = pos.copy()
            probe[free, 2] = np.maximum(probe[free, 2], floor)
            out['floor_enforced_s'] = [float(log.t[min(start, n - 1)]),
                                       float(log.t[min(stop, n) - 1])]
            on = np.flatnonzero(pos[:, 2] <= ground_z_m + 1e-9)
            on = on[on > start]
            out['touchdown_speed_mps'] = (
                float(-log.state[on[0] - 1, 5]) if len(on) else None)
        fence = np.array([safe_set.fence_violation(p) for p in probe])
        edge = np.array([safe_set.fence_margins(p).min() for p in probe])
        clear = (np.array([safe_set.obstacle_clearances(p) for p in pos])
                 if safe_set.obstacle_names() else np.full((n, 1), np.inf))
        worst_clear = clear.min(axis=1)
        out['max_fence_violation_m'] = float(fence.max())
        out['min_obstacle_clearance_m'] = (float(worst_clear.min())
                                           if safe_set.obstacle_names()
                                           else None)
        out['max_violation_m'] = float(max(fence.max(),
                                           -min(worst_clear.min(), 0.0)))
        out['min_margin_m'] = float(np.minimum(edge, worst_clear).min())
    return out


def separations(logs):
    """
    Return ``(t, pairs, d)``: the centre distance of every pair per tick.

    ``logs``: {name: RunLog}. The ticks are those every log has (rows
    matched by time to the nanosecond: the ROS logs of a run may miss a
    row at the start or the end); ``pairs`` the (name, name) of d's
    columns, ``d`` (T, pairs) in m.
    """
    names = list(logs)
    keys = [np.round(np.asarray(logs[k].t) * 1e9).astype(np.int64) for k in names]
    common = keys[0]
    for kk in keys[1:]:
        common = np.intersect1d(common, kk)
    rows = [np.searchsorted(kk, common) for kk in keys]
    pos = [logs[k].state[r, 0:3] for k, r in zip(names, rows)]
    pairs, cols = [], []
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            pairs.append((names[i], names[j]))
            cols.append(np.linalg.norm(pos[i] - pos[j], axis=1))
    d = np.stack(cols, axis=1) if cols else np.zeros((len(common), 0))
    return common * 1e-9, pairs, d


def separation_metrics(logs, separation_m):
    """
    Separation of the vehicles of a run: a JSON-ready dict.

    ``logs``: {name: RunLog}; ``separation_m``: D. ``min_separation_m``
    is the least centre distance of any pair over every tick they share,
    ``separation_violation_m`` ``max(0, D - min_separation_m)``,
    ``closest_approach_s`` its time and ``closest_pair`` the two names.
    """
    t, pairs, d = separations(logs)
    if not len(t) or not pairs:
        return {'separation_m': float(separation_m), 'min_separation_m': None,
                'separation_violation_m': None, 'closest_approach_s': None,
                'closest_pair': None, 'separation_ticks': int(len(t))}
    k, p = np.unravel_index(int(np.argmin(d)), d.shape)
    least = float(d[k, p])
    return {'separation_m': float(separation_m),
            'min_separation_m': least,
            'separation_violation_m': max(0.0, float(separation_m) - least),
            'closest_approach_s': float(t[k]),
            'closest_pair': list(pairs[p]),
            'separation_ticks': int(len(t))}


#: the per-vehicle metrics a fleet's summary adds up (counts) or takes the
#: worst of (the rest)
FLEET_SUMS = ('relaxed_steps', 'fallback_steps', 'steps')
FLEET_MAX = ('max_violation_m', 'max_fence_violation_m', 'max_slack_m',
             'max_tilt_deg', 'rolls')
FLEET_MIN = ('min_margin_m', 'min_obstacle_clearance_m')


def fleet_metrics(per_vehicle, logs, separation_m, dt_s, wall_time_s=None):
    """
    Metrics of a multi-vehicle run: each vehicle's, the fleet's, separation.

    ``per_vehicle``: {name: :func:`compute_metrics` dict}. The top level
    has the worst (or total) of each per-vehicle key of FLEET_SUMS,
    FLEET_MAX, FLEET_MIN, ``first_active_s`` (the earliest), the run's
    simulated and wall time, :func:`separation_metrics`, and ``vehicles``:
    the per-vehicle dicts.
    """
    out = {'vehicles': per_vehicle}
    vals = list(per_vehicle.values())
    for key in FLEET_SUMS:
        out[key] = int(sum(v[key] for v in vals))
    for key, pick in [(k, max) for k in FLEET_MAX] + [(k, min) for k in FLEET_MIN]:
        got = [v[key] for v in vals if v.get(key) is not None]
        out[key] = pick(got) if got else None
    firsts = [v['first_active_s'] for v in vals if v['first_active_s'] is not None]
    out['first_active_s'] = min(firsts) if firsts else None
    n = max((len(lg) for lg in logs.values()), default=0)
    sim = float(max(lg.t[-1] for lg in logs.values() if len(lg)) + dt_s) if n else 0.0
    out['sim_time_s'] = sim
    out['wall_time_s'] = None if wall_time_s is None else float(wall_time_s)
    out['real_time_factor'] = sim / wall_time_s if wall_time_s else None
    out.update(separation_metrics(logs, separation_m))
    return out
