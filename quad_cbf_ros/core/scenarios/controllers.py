"""
Nominal controllers of the paper's two simulations (no ROS, no PyBullet).

* :class:`SpiralReference` and :class:`PDTracker`: the cascaded PD tracker of
  Section IV-A. The outer loop turns the position and velocity error into a
  desired acceleration, hence a thrust direction and magnitude; the inner
  loop is a PD on the SO(3) attitude error, plus the gyroscopic term.
* :class:`ConstantCommand`: a fixed command, e.g. the barrel roll of
  Section IV-B, ``u0 = [19.67 N, 0, -5.13 N m, 0]``.

Every controller maps ``(t, x)`` to ``u = [f_T, tau_x, tau_y, tau_z]``,
clipped to the vehicle's input box (a controller saturates its outputs).
"""

from dataclasses import dataclass
import math

import numpy as np

from ..model.kernels import clip_box
from ..model.vehicle import _scalar, _vec, IF750A

BARREL_ROLL_COMMAND = (19.67, 0.0, -5.13, 0.0)


@dataclass(frozen=True)
class SpiralReference:
    """
    Spiral of Section IV-A (m, s, rad).

    ``x = a t cos(w t)``, ``y = a t sin(w t)``, ``z = z0 + c t``,
    ``psi = yaw``; the paper: a = 0.025 m/s, w = 0.2 rad/s, z0 = 3 m,
    c = 0.06 m/s, psi = 0.
    """

    radial_rate_mps: float = 0.025
    angular_rate_rps: float = 0.2
    z0_m: float = 3.0
    climb_rate_mps: float = 0.06
    yaw_rad: float = 0.0

    def __post_init__(self):
        """Check the fields are finite numbers."""
        for name in ('radial_rate_mps', 'angular_rate_rps', 'z0_m',
                     'climb_rate_mps', 'yaw_rad'):
            object.__setattr__(self, name, _scalar(name, getattr(self, name)))

    def __call__(self, t):
        """Position, velocity, acceleration (3,) each, at time t (s)."""
        a, w = self.radial_rate_mps, self.angular_rate_rps
        c, s = math.cos(w * t), math.sin(w * t)
        pos = np.array([a * t * c, a * t * s, self.z0_m + self.climb_rate_mps * t])
        vel = np.array([a * c - a * t * w * s, a * s + a * t * w * c,
                        self.climb_rate_mps])
        acc = np.array([-2 * a * w * s - a * t * w * w * c,
                        2 * a * w * c - a * t * w * w * s, 0.0])
        return pos, vel, acc


@dataclass(frozen=True)
class WaypointReference:
    """
    A path through waypoints at a constant speed (m, s, rad).

    ``waypoints_m`` is flat ``x1, y1, z1, x2, ...`` (at least one point);
    the reference starts at the first at ``t = 0`` and moves along the
    straight segments at ``speed_mps``, then holds the last. Velocity is
    the segment's, acceleration zero (a tracker cuts the corners).
    """

    waypoints_m: tuple = (0.0, 0.0, 3.0)
    speed_mps: float = 0.5
    yaw_rad: float = 0.0

    def __post_init__(self):
        """Validate: a multiple of 3 finite numbers, a speed > 0."""
        pts = self.waypoints_m
        if isinstance(pts, (str, bytes)) or not hasattr(pts, '__len__') \
                or len(pts) < 3 or len(pts) % 3:
            raise ValueError('waypoints_m: expected a flat list of x, y, z '
                             f'(a multiple of 3 numbers, at least 3), got '
                             f'{pts!r}')
        object.__setattr__(self, 'waypoints_m',
                           _vec('waypoints_m', pts, len(pts)))
        for name in ('speed_mps', 'yaw_rad'):
            object.__setattr__(self, name, _scalar(name, getattr(self, name)))
        if self.speed_mps <= 0.0:
            raise ValueError(f'speed_mps: expected a value > 0, got '
                             f'{self.speed_mps!r}')
        p = np.array(self.waypoints_m).reshape(-1, 3)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        object.__setattr__(self, '_points', p)
        object.__setattr__(self, '_times', np.concatenate(
            [[0.0], np.cumsum(seg / self.speed_mps)]))

    def __call__(self, t):
        """Position, velocity, acceleration (3,) each, at time t (s)."""
        p, times = self._points, self._times
        zero = np.zeros(3)
        if t <= 0.0 or len(p) == 1:
            return p[0].copy(), zero, zero.copy()
        if t >= times[-1]:
            return p[-1].copy(), zero, zero.copy()
        i = int(np.searchsorted(times, t, side='right')) - 1
        span = times[i + 1] - times[i]
        d = p[i + 1] - p[i]
        return p[i] + d * ((t - times[i]) / span), d / span, zero


@dataclass(frozen=True)
class PDGains:
    """
    Gains of the cascaded PD tracker.

    ``kp_pos``, ``kd_pos`` (3 each, 1/s^2 and 1/s) shape the position loop;
    ``att_freq_rps`` (3) and ``att_damping`` set the attitude loop as
    ``K_R = J w_n^2``, ``K_w = 2 zeta J w_n`` per body axis.
    """

    kp_pos: tuple = (2.0, 2.0, 3.0)
    kd_pos: tuple = (2.5, 2.5, 3.0)
    att_freq_rps: tuple = (12.0, 12.0, 4.0)
    att_damping: float = 0.9

    def __post_init__(self):
        """Validate: three gains > 0 per vector, damping > 0."""
        for name in ('kp_pos', 'kd_pos', 'att_freq_rps'):
            vals = _vec(name, getattr(self, name), 3)
            if min(vals) <= 0.0:
                raise ValueError(f'{name}: expected three values > 0, got '
                                 f'{list(vals)!r}')
            object.__setattr__(self, name, vals)
        d = _scalar('att_damping', self.att_damping)
        if d <= 0.0:
            raise ValueError(f'att_damping: expected > 0, got {d!r}')
        object.__setattr__(self, 'att_damping', d)


def _floats(v):
    """Return the numbers of v (array or sequence) as a list of floats."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return [float(c) for c in v]


class PDTracker:
    """Cascaded PD tracker of a reference ``t -> (pos, vel, acc)``."""

    def __init__(self, reference=None, gains=None, vehicle=IF750A):
        """Track ``reference`` (default SpiralReference()) with ``gains``."""
        self.reference = reference if reference is not None else SpiralReference()
        self.gains = gains if gains is not None else PDGains()
        self.vehicle = vehicle
        j = np.asarray(vehicle.inertia_kgm2)
        wn = np.asarray(self.gains.att_freq_rps)
        self._k_r = tuple((j * wn ** 2).tolist())
        self._k_w = tuple((2.0 * self.gains.att_damping * j * wn).tolist())
        self._yaw = getattr(self.reference, 'yaw_rad', 0.0)
        self._body = (float(vehicle.mass_kg), float(vehicle.gravity_mps2),
                      *(float(v) for v in vehicle.inertia_kgm2))
        self._u_min = tuple(float(v) for v in vehicle.u_min)
        self._u_max = tuple(float(v) for v in vehicle.u_max)

    def __call__(self, t, x):
        """Return the nominal command (4,) at time t (s) and flat state x (13,)."""
        pos_d, vel_d, acc_d = self.reference(t)
        return self.track(x, pos_d, vel_d, acc_d, self.gains.kp_pos,
                          self.gains.kd_pos)

    def track(self, x, pos_d, vel_d, acc_d, kp, kd):
        """
        Return the command (4,) tracking a position/velocity/acceleration.

        The outer loop asks for ``a = acc_d + kp (pos_d - r) + kd (vel_d -
        v) + G e_z``: thrust ``m a . z_B``, desired attitude ``R_d`` with
        ``z_d = a / |a|`` and the reference yaw; the inner loop
        ``tau = -K_R e_R - K_w w + w x J w`` with
        ``e_R = vee(R_d^T R - R^T R_d) / 2``. Computed on plain floats
        (about 10x faster than on small numpy arrays; equal to the numpy
        formulation to rounding, ``test/test_fast_sim.py``).
        """
        px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz = _floats(x)
        m, g, jx, jy, jz = self._body
        r0, r1, r2 = _floats(pos_d)
        v0, v1, v2 = _floats(vel_d)
        a0, a1, a2 = _floats(acc_d)
        kp0, kp1, kp2 = kp
        kd0, kd1, kd2 = kd
        # R(q), as rotation.rotation_matrix
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        sx, sy, sz = qw * qx, qw * qy, qw * qz
        rxx, rxy, rxz = 1.0 - 2.0 * (yy + zz), 2.0 * (xy - sz), 2.0 * (xz + sy)
        ryx, ryy, ryz = 2.0 * (xy + sz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - sx)
        rzx, rzy, rzz = 2.0 * (xz - sy), 2.0 * (yz + sx), 1.0 - 2.0 * (xx + yy)
        c0 = a0 + kp0 * (r0 - px) + kd0 * (v0 - vx)
        c1 = a1 + kp1 * (r1 - py) + kd1 * (v1 - vy)
        c2 = a2 + kp2 * (r2 - pz) + kd2 * (v2 - vz) + g
        f_t = m * (c0 * rxz + c1 * ryz + c2 * rzz)
        n = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        if n > 1e-6:
            zd0, zd1, zd2 = c0 / n, c1 / n, c2 / n
        else:
            zd0, zd1, zd2 = 0.0, 0.0, 1.0
        cx, cy, cz = math.cos(self._yaw), math.sin(self._yaw), 0.0
        yd0, yd1, yd2 = zd1 * cz - zd2 * cy, zd2 * cx - zd0 * cz, zd0 * cy - zd1 * cx
        ny = math.sqrt(yd0 * yd0 + yd1 * yd1 + yd2 * yd2)
        if ny > 1e-6:
            yd0, yd1, yd2 = yd0 / ny, yd1 / ny, yd2 / ny
        else:
            yd0, yd1, yd2 = 0.0, 1.0, 0.0
        xd0, xd1, xd2 = (yd1 * zd2 - yd2 * zd1, yd2 * zd0 - yd0 * zd2,
                         yd0 * zd1 - yd1 * zd0)
        # e_mat = R_d^T R - R^T R_d; e_R = (e_mat[2, 1], e_mat[0, 2],
        # e_mat[1, 0]) / 2, entry (i, j) = col_i(R_d) . col_j(R) - col_i(R) .
        # col_j(R_d), the columns of R_d being x_d, y_d, z_d
        e0 = 0.5 * ((zd0 * rxy + zd1 * ryy + zd2 * rzy)
                    - (rxz * yd0 + ryz * yd1 + rzz * yd2))
        e1 = 0.5 * ((xd0 * rxz + xd1 * ryz + xd2 * rzz)
                    - (rxx * zd0 + ryx * zd1 + rzx * zd2))
        e2 = 0.5 * ((yd0 * rxx + yd1 * ryx + yd2 * rzx)
                    - (rxy * xd0 + ryy * xd1 + rzy * xd2))
        kr0, kr1, kr2 = self._k_r
        kw0, kw1, kw2 = self._k_w
        bx, by, bz = jx * wx, jy * wy, jz * wz
        tau0 = -kr0 * e0 - kw0 * wx + (wy * bz - wz * by)
        tau1 = -kr1 * e1 - kw1 * wy + (wz * bx - wx * bz)
        tau2 = -kr2 * e2 - kw2 * wz + (wx * by - wy * bx)
        return np.array(clip_box((f_t, tau0, tau1, tau2), self._u_min,
                                 self._u_max))


class HoverController:
    """
    Level the vehicle and bring it to rest: the filter's built-in stand-in.

    The cascaded PD of :class:`PDTracker` with no position goal: the
    desired acceleration only damps the velocity (``-kd v``), the attitude
    loop levels the vehicle at its current yaw. Used by the cbf_filter node
    when the nominal controller falls silent; its output is filtered like
    any nominal command, so the box stays invariant.
    """

    def __init__(self, vehicle=IF750A, kd=(1.5, 1.5, 2.0), gains=None):
        """Damp velocity with gains ``kd`` (1/s)."""
        self.kd = tuple(float(k) for k in kd)
        self._pd = PDTracker(SpiralReference(), gains, vehicle)

    def __call__(self, t, x):
        """Return the command (4,) for flat state x (13,)."""
        xs = _floats(x)
        qx, qy, qz, qw = xs[6:10]
        self._pd._yaw = math.atan2(2.0 * (qw * qz + qx * qy),
                                   1.0 - 2.0 * (qy * qy + qz * qz))
        zero = (0.0, 0.0, 0.0)
        return self._pd.track(xs, xs[0:3], zero, zero, zero, self.kd)


def open_loop_hover(vehicle, quaternion_xyzw, max_tilt_rad=math.radians(60.0)):
    """
    Return the open-loop fallback when no fresh state is available.

    Zero torque and the thrust that would hold altitude at the last known
    attitude: ``m G / cos(tilt)`` for tilts up to ``max_tilt_rad`` (default
    60 deg, i.e. at most twice the hover thrust), ``m G`` beyond (more would
    push a strongly tilted vehicle sideways). Clipped to the input box.
    """
    from ..model.rotation import tilt_angle
    tilt = tilt_angle(quaternion_xyzw)
    f = vehicle.hover_thrust_n
    if tilt <= max_tilt_rad:
        f /= math.cos(tilt)
    return vehicle.clip([f, 0.0, 0.0, 0.0])


class ConstantCommand:
    """A fixed nominal command, e.g. the paper's barrel roll."""

    def __init__(self, command=BARREL_ROLL_COMMAND, vehicle=IF750A):
        """Hold ``command`` = [f_T, tau_x, tau_y, tau_z] (clipped to the box)."""
        self.command = vehicle.clip(_vec('command', command, 4))

    def __call__(self, t, x):
        """Return the held command (4,), whatever the time and state."""
        return self.command.copy()
