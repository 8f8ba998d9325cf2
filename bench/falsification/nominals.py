"""The adversarial nominal controllers flown against the filter."""

import numpy as np
from quad_cbf_ros.core.filter.barriers import FACES
from quad_cbf_ros.core.scenarios.controllers import PDGains, PDTracker

from .draws import random_unit

NOMINAL_KINDS = ('full_thrust', 'const_torque', 'max_torque_axis',
                 'piecewise', 'pd_point_outside', 'pd_fast_line', 'bang_bang')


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
        axis = random_unit(rng)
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
            direction = random_unit(rng)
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


#: the nominals of a fence trial (:mod:`.fence`): the box kinds that do not
#: depend on the box, and trackers aimed at the fence and the obstacles
FENCE_NOMINALS = ('full_thrust', 'max_torque_axis', 'piecewise', 'bang_bang',
                  'pd_beyond_face', 'pd_through_obstacle', 'pd_fast_line')


def _pd_gains(rng):
    """Return the trackers' PDGains, as :func:`draw_nominal` draws them."""
    return PDGains(
        kp_pos=tuple(np.array(PDGains().kp_pos) * rng.uniform(1.0, 4.0)),
        kd_pos=tuple(np.array(PDGains().kd_pos) * rng.uniform(0.5, 2.0)),
        att_freq_rps=tuple(np.array(PDGains().att_freq_rps)
                           * rng.uniform(0.7, 2.0)))


def draw_fence_nominal(rng, sset, vehicle, duration_s, x0):
    """
    Draw the adversarial nominal of a fence trial; return (callable, sub-kind, info).

    One of :data:`FENCE_NOMINALS`: the box-independent kinds as
    :func:`draw_nominal` draws them; 'pd_beyond_face': the PD tracker
    chasing a point 0.5..5 m beyond a random face (edge, floor or
    ceiling) of ``sset`` (a SafeSet); 'pd_through_obstacle': chasing a point
    0.5..3 m behind a random obstacle as seen from the start ``x0`` (no
    obstacle: 'pd_beyond_face'); 'pd_fast_line': a line at 2..10 m/s
    through a point of the fence's bounding box.
    """
    sub = FENCE_NOMINALS[int(rng.integers(len(FENCE_NOMINALS)))]
    box = sset.box
    if sub in ('full_thrust', 'max_torque_axis', 'piecewise', 'bang_bang',
               'pd_fast_line'):
        nominal, _, info = draw_nominal(rng, box, vehicle, duration_s, sub)
        return nominal, sub, info
    info = {}
    gains = _pd_gains(rng)
    obstacles = list(sset.spheres) + [
        (np.array([c[0], c[1], x0[2]]), rad) for c, rad in sset.cylinders]
    if sub == 'pd_through_obstacle' and not obstacles:
        sub = 'pd_beyond_face'
    if sub == 'pd_beyond_face':
        j = int(rng.integers(len(sset.faces)))
        n, d = sset.faces[j]
        n = np.asarray(n)
        point = rng.uniform(box.min_m, box.max_m)
        beyond = rng.uniform(0.5, 5.0)
        point = point - n * (float(n @ point) - (d + beyond))
        info.update(face=sset.face_names[j], beyond_m=beyond)
    else:
        j = int(rng.integers(len(obstacles)))
        c, rad = obstacles[j]
        u = c - np.asarray(x0[0:3], dtype=float)
        if j >= len(sset.spheres):
            u[2] = 0.0
        norm = float(np.linalg.norm(u))
        u = u / norm if norm > 1e-9 else random_unit(rng)
        behind = rng.uniform(0.5, 3.0)
        point = c + u * (rad + behind)
        info.update(obstacle=sset.obstacle_names()[j], behind_m=behind)
    info['target_m'] = point.tolist()
    nominal = PDTracker(ConstantPoint(point), gains, vehicle)
    info['pd_gains'] = {'kp_pos': list(gains.kp_pos),
                        'kd_pos': list(gains.kd_pos),
                        'att_freq_rps': list(gains.att_freq_rps)}
    return nominal, sub, info
