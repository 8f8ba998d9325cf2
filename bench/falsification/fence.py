"""
The fence trial kind: a convex prism fence, obstacles and a vehicle radius.

What a trial of kind :data:`FENCE_KIND` draws (besides the vehicle and
gains of every trial, :mod:`.draws`):

* fence: a convex polygon of 4..8 vertices on an ellipse (semi-axes
  1.5..8 m, log-uniform, turned at random, centred within +-20 m), each
  vertex at an angle jittered by up to +-35 % of the spacing (convex by
  construction: points of an ellipse in angular order), a floor within
  +-20 m and a height of 1.5..8 m (log-uniform); the ground 1 m below the
  floor;
* vehicle radius 0..0.5 m (uniform);
* 0..4 obstacles, spheres or pillars with equal odds, radius 0.2 m up to a
  third of the shrunk fence's smaller width (at most 1.5 m), centred inside the fence
  shrunk by the vehicle's radius (a sphere between the floor and the
  ceiling), each at least ``2 radius_m + 0.3 m`` clear of the others (a
  placement that does not fit in 50 tries is skipped);
* initial state: a position in the prism the filter enforces (the fence
  shrunk, the obstacles grown by the radius), half of the draws within
  0.5 m of a random face or obstacle surface, and the motion of
  :func:`.draws.draw_motion`; kept only if a probe filter (the trial's
  safe set, gains, vehicle and input set, without the observer) finds the
  state in the intersection of C_0..C_4 of every face and obstacle
  (``FilterResult.in_safe_set``). The trial's own filter has the observer:
  its start-up bound makes the first steps near an obstacle or a face
  relaxed, which is reported (``startup_relaxed_only``), not rejected.

The violation of a trial is :meth:`SafeSet.violation` of the safe set of
its filter configuration without margin (:func:`measure_set`): the fence
distance or the obstacle penetration, whichever is larger.
"""

import math

import numpy as np
from quad_cbf_ros.core.filter.safe_set import Geofence, Obstacles, SafeSet
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, SafetyFilter

from .draws import _log_uniform, draw_motion, MAX_STATE_DRAWS, random_unit

#: the trial kind (``--kind fence``); never drawn among the box kinds
FENCE_KIND = 'fence'
#: relaxed steps before this (s) are the observer's start-up
STARTUP_S = 0.25
#: a margin below this (m) is checked exactly by SafeSet.violation
_EXACT_BELOW_M = 1.0e-9


def draw_polygon(rng):
    """Return a flat x, y list (m) of a convex polygon of 4..8 vertices."""
    k = int(rng.integers(4, 9))
    a, b = _log_uniform(rng, 1.5, 8.0, 2)
    phi = rng.uniform(-math.pi, math.pi)
    centre = rng.uniform(-20.0, 20.0, 2)
    spacing = 2.0 * math.pi / k
    t = np.arange(k) * spacing + rng.uniform(-0.35, 0.35, k) * spacing
    c, s = math.cos(phi), math.sin(phi)
    ex, ey = a * np.cos(t), b * np.sin(t)
    x = centre[0] + c * ex - s * ey
    y = centre[1] + s * ex + c * ey
    return tuple(float(v) for v in np.stack((x, y), axis=1).reshape(-1))


def draw_geofence(rng):
    """Return a Geofence: :func:`draw_polygon`, floor, ceiling, ground."""
    polygon = draw_polygon(rng)
    z_min = float(rng.uniform(-20.0, 20.0))
    height = float(_log_uniform(rng, 1.5, 8.0))
    return Geofence(polygon_xy_m=polygon, z_min_m=z_min,
                    z_max_m=z_min + height, ground_z_m=z_min - 1.0)


def inside_polygon(verts, p, margin=0.0):
    """Tell whether p (2,) lies in the convex ccw polygon ``verts``, ``margin`` inside."""
    k = len(verts)
    for i in range(k):
        a, b = verts[i], verts[(i + 1) % k]
        e = b - a
        cross = e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0])
        if cross < margin * math.hypot(e[0], e[1]):
            return False
    return True


def _clear_of(placed, c, cz, rad, sphere, gap):
    """Tell whether an obstacle at c (cz) keeps ``gap`` (m) from every placed one."""
    for qx, qy, qz, qr in placed:
        if sphere and qz is not None:       # two spheres: in 3-D
            dist = math.dist((c[0], c[1], cz), (qx, qy, qz))
        else:
            dist = math.hypot(c[0] - qx, c[1] - qy)
        if dist < rad + qr + gap:
            return False
    return True


def draw_obstacles(rng, geofence, radius_m):
    """Return Obstacles: 0..4 spheres or pillars inside the shrunk fence."""
    fence = SafeSet(None, geofence, None, radius_m)
    verts = fence.vertices_xy
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    zmin, zmax = fence.z_range
    semi = 0.5 * float(np.min(hi - lo))
    count = int(rng.integers(0, 5))
    spheres, cylinders, placed = [], [], []
    for _ in range(count):
        sphere = bool(rng.random() < 0.5)
        rad = float(rng.uniform(0.2, max(0.2, min(1.5, semi / 1.5))))
        for _ in range(50):
            c = rng.uniform(lo, hi)
            cz = float(rng.uniform(zmin, zmax))
            if not inside_polygon(verts, c):
                continue
            if _clear_of(placed, c, cz, rad, sphere, 2.0 * radius_m + 0.3):
                break
        else:
            continue
        if sphere:
            spheres += [float(c[0]), float(c[1]), cz, rad]
            placed.append((float(c[0]), float(c[1]), cz, rad))
        else:
            cylinders += [float(c[0]), float(c[1]), rad]
            placed.append((float(c[0]), float(c[1]), None, rad))
    return Obstacles(spheres_m=tuple(spheres), cylinders_m=tuple(cylinders))


def measure_set(geofence, obstacles, radius_m):
    """Return the SafeSet a fence trial is scored on (its filter's, no margin)."""
    return SafeSet(None, geofence, obstacles, radius_m, 0.0)


class SetMeter:
    """
    :meth:`SafeSet.violation` per position, fast where the set holds it.

    Inside every face and clear of every obstacle by more than 1e-9 m the
    violation is 0 (as SafeSet's); elsewhere it is SafeSet.violation
    itself, so the value is always exactly SafeSet's.
    """

    def __init__(self, sset):
        """Measure against ``sset`` (a SafeSet)."""
        self.sset = sset
        self.normals = np.array([n for n, _ in sset.faces], dtype=float)
        self.offsets = np.array([d for _, d in sset.faces], dtype=float)
        self.sph_c = np.array([c for c, _ in sset.spheres]).reshape(-1, 3)
        self.sph_r = np.array([r for _, r in sset.spheres])
        self.cyl_c = np.array([c for c, _ in sset.cylinders]).reshape(-1, 2)
        self.cyl_r = np.array([r for _, r in sset.cylinders])

    def margins(self, r):
        """Return (smallest face margin, smallest obstacle clearance) at r (m)."""
        r = np.asarray(r, dtype=float)
        face = float((self.offsets - self.normals @ r).min())
        clear = math.inf
        if len(self.sph_r):
            clear = float((np.sqrt(((r - self.sph_c) ** 2).sum(axis=1))
                           - self.sph_r).min())
        if len(self.cyl_r):
            clear = min(clear, float(
                (np.sqrt(((r[0:2] - self.cyl_c) ** 2).sum(axis=1))
                 - self.cyl_r).min()))
        return face, clear

    def measure(self, r):
        """Return (violation, fence violation, obstacle penetration, margin) at r."""
        face, clear = self.margins(r)
        margin = min(face, clear)
        if margin > _EXACT_BELOW_M:
            return 0.0, 0.0, 0.0, margin
        fence = self.sset.fence_violation(r) if face <= _EXACT_BELOW_M else 0.0
        pen = 0.0
        if clear <= _EXACT_BELOW_M:
            pen = max(0.0, -float(self.sset.obstacle_clearances(r).min()))
        return self.sset.violation(r), fence, pen, margin

    def violation(self, positions):
        """Return the worst SafeSet violation, m, of positions (k, 3)."""
        out = 0.0
        for r in np.asarray(positions, dtype=float).reshape(-1, 3):
            out = max(out, self.measure(r)[0])
        return out


def probe_filter(gains, vehicle, geofence, obstacles, vehicle_model):
    """Return the filter that checks a fence trial's initial states."""
    return SafetyFilter(FilterConfig(
        gains=gains, vehicle=vehicle, geofence=geofence, obstacles=obstacles,
        input_model='box' if vehicle_model == 'ideal' else 'rotors',
        disturbance_observer=False, recovery='least_violation'))


def _draw_position(rng, sset):
    """Return a position (3,) in the prism of ``sset``, maybe near a constraint."""
    verts = sset.vertices_xy
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    zmin, zmax = sset.z_range
    pos = np.array([*rng.uniform(lo, hi), rng.uniform(zmin, zmax)])
    if rng.random() < 0.5:             # close to a face or an obstacle
        depth = rng.uniform(0.0, 0.5)
        n_obs = len(sset.spheres) + len(sset.cylinders)
        j = int(rng.integers(len(sset.faces) + n_obs))
        if j < len(sset.faces):
            n, d = sset.faces[j]
            n = np.asarray(n)
            pos = pos - n * (float(n @ pos) - (d - depth))
        elif j < len(sset.faces) + len(sset.spheres):
            c, rad = sset.spheres[j - len(sset.faces)]
            pos = c + random_unit(rng) * (rad + depth)
        else:
            c, rad = sset.cylinders[j - len(sset.faces) - len(sset.spheres)]
            u = random_unit(rng)
            u = np.array([u[0], u[1]]) / max(math.hypot(u[0], u[1]), 1e-12)
            pos[0:2] = c + u * (rad + depth)
    return pos


def draw_fence_state(rng, sset, probe, vehicle):
    """
    Draw a state in the intersection of C_0..C_4 of the fence and obstacles.

    Returns (state (13,), draws rejected by v_0/v_1 or outside the set,
    draws rejected because the probe found no command meeting the rows).
    """
    rej_01 = rej_rows = 0
    hover = np.array([vehicle.hover_thrust_n, 0.0, 0.0, 0.0])
    for _ in range(MAX_STATE_DRAWS):
        x = np.concatenate((_draw_position(rng, sset), draw_motion(rng)))
        if sset.violation(x[0:3]) > 0.0:
            rej_01 += 1
            continue
        res = probe.step(x, hover)
        if res.state_barriers.min() < 0.0:
            rej_01 += 1
            continue
        if not res.in_safe_set:
            rej_rows += 1
            continue
        return x, rej_01, rej_rows
    raise RuntimeError(f'no safe initial state in {MAX_STATE_DRAWS} draws')


def draw_fence_setup(rng, vehicle):
    """
    Draw the fence, radius and obstacles; return (geofence, obstacles, radius).

    Draws again while the fence shrunk by the radius leaves nothing inside.
    """
    while True:
        geofence = draw_geofence(rng)
        radius = float(rng.uniform(0.0, 0.5))
        try:
            SafeSet(None, geofence, None, radius)
        except ValueError:
            continue
        return geofence, draw_obstacles(rng, geofence, radius), radius
