r"""
The safe set's geometry: a fence (box or convex prism) and keep-out obstacles.

Fence
-----
:class:`Geofence` is a prism: a convex polygon in the x-y plane of the
world frame, a floor ``z_min_m`` and a ceiling ``z_max_m``. Each edge from
vertex ``p_i`` to ``p_{i+1}`` (counter-clockwise) is a half-space
``n_i . r <= d_i`` with the outward unit normal ``n_i`` (horizontal), a
linear output of position like a box face; the floor and the ceiling are
``-z <= -z_min`` and ``z <= z_max``. Without a polygon the fence is the
filter's ``safe_box`` (the paper's case: a prism with four axis-aligned
edges).

Obstacles
---------
:class:`Obstacles`: spheres ``|r - c| >= R`` and vertical cylinders
(pillars, infinite in z) ``|r_xy - c_xy| >= R``. Their barriers are
``h = |P (r - c)|^2 - R^2`` with ``P = I`` (sphere) or ``diag(1, 1, 0)``
(cylinder); see :mod:`.kernel` for their rows.

Vehicle size
------------
:class:`SafeSet` combines a fence, the obstacles and the vehicle's radius
``radius_m``: the fence shrunk by it (every edge, the floor and the ceiling
move inward) and every obstacle grown by it, so that the vehicle's centre
point keeps a ball of that radius inside the fence and clear of every
obstacle.

Every class validates on construction and raises ValueError naming the
field, what was expected and what arrived.
"""

from dataclasses import dataclass
import math

import numpy as np

from ..model.vehicle import _scalar

#: kinds of the filter's barrier outputs beyond the box (see .kernel)
EDGE, SPHERE, CYLINDER = 0, 1, 2


class FenceMode:
    """
    Which floor is in force (``FilterResult.fence_mode``, ``cbf_status``).

    TAKEOFF: the vehicle has not yet been inside the fence (it started
    below the floor, ``floor_auto_enable``): every face but the floor and
    every obstacle are enforced; FENCED: every face; LANDING: the floor is
    lowered to the ground (``ground_z_m``) with a bounded touchdown speed.
    """

    TAKEOFF = 'takeoff'
    FENCED = 'fenced'
    LANDING = 'landing'


def _flat(name, value, group, what):
    """Return value as a tuple of finite floats, a multiple of ``group`` long."""
    if isinstance(value, (str, bytes)) or not hasattr(value, '__len__'):
        raise ValueError(f'{name}: expected a flat list of numbers '
                         f'({what}), got {value!r}')
    try:
        vals = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f'{name}: expected a flat list of numbers ({what}), '
                         f'got {list(value)!r}') from None
    if any(isinstance(v, bool) for v in value):
        raise ValueError(f'{name}: expected numbers, got {list(value)!r}')
    if len(vals) % group:
        raise ValueError(f'{name}: expected a multiple of {group} numbers '
                         f'({what}), got {len(vals)}')
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f'{name}: expected finite numbers, got '
                         f'{list(vals)!r}')
    return vals


def polygon_edges(xy):
    """
    Validate a polygon; return its vertices (counter-clockwise) and edges.

    Parameters
    ----------
    xy : sequence of 2k floats
        ``x1, y1, x2, y2, ...`` (m), either orientation, k >= 3.

    Returns
    -------
    vertices : ndarray (k, 2)
        Counter-clockwise.
    normals : ndarray (k, 2)
        Outward unit normal of edge i (from vertex i to i + 1).
    offsets : ndarray (k,)
        ``d_i``: the edge is ``n_i . r_xy <= d_i``.

    Raises
    ------
    ValueError
        Fewer than 3 vertices, a repeated vertex, three collinear ones,
        zero area, not convex or self-intersecting; the message names
        ``geofence.polygon_xy_m``.

    """
    name = 'geofence.polygon_xy_m'
    vals = _flat(name, xy, 2, 'x1, y1, x2, y2, ...')
    k = len(vals) // 2
    if k < 3:
        raise ValueError(f'{name}: expected at least 3 vertices (6 numbers), '
                         f'got {len(vals)} numbers')
    v = np.array(vals).reshape(k, 2)
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1)
                         - np.roll(v[:, 0], -1) * v[:, 1]))
    scale = max(1.0, float(np.max(np.abs(v))))
    if abs(area2) <= 1e-9 * scale * scale:
        raise ValueError(f'{name}: expected a polygon of non-zero area, got '
                         f'{list(vals)!r}')
    if area2 < 0.0:
        v = v[::-1].copy()
    e = np.roll(v, -1, axis=0) - v
    lengths = np.hypot(e[:, 0], e[:, 1])
    if np.min(lengths) <= 1e-9 * scale:
        raise ValueError(f'{name}: expected distinct consecutive vertices, '
                         f'got {list(vals)!r}')
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    if np.min(cross / (lengths * np.roll(lengths, -1))) <= 1e-9:
        raise ValueError(f'{name}: expected a convex polygon (every turn the '
                         f'same way, no three vertices on a line), got '
                         f'{list(vals)!r}')
    # convex turns that wind more than once: a star (self-intersecting)
    turn = np.arctan2(cross, np.sum(e * np.roll(e, -1, axis=0), axis=1))
    if abs(float(np.sum(turn)) - 2.0 * math.pi) > 1e-6:
        raise ValueError(f'{name}: expected a simple polygon, got a '
                         f'self-intersecting one: {list(vals)!r}')
    normals = np.stack([e[:, 1], -e[:, 0]], axis=1) / lengths[:, None]
    offsets = np.sum(normals * v, axis=1)
    return v, normals, offsets


@dataclass(frozen=True)
class Geofence:
    """
    A convex prism fence in the world frame; an empty polygon: the box.

    Attributes
    ----------
    polygon_xy_m : tuple of floats
        Flat ``x1, y1, x2, y2, ...`` (m), a convex polygon with at least 3
        vertices in either orientation; empty (default): the filter's
        ``safe_box`` is the fence and the fields below are not used.
    z_min_m, z_max_m : float
        Floor and ceiling (m), ``z_min_m < z_max_m``.
    ground_z_m : float
        Height (m) of the vehicle's centre when it stands on the ground,
        below the fence's floor (the box's or ``z_min_m``): where landing
        takes the floor (see :class:`FenceMode`).
    touchdown_speed_mps : float > 0
        Largest descent speed at ``ground_z_m`` while landing, m/s.
    floor_auto_enable : bool
        True (default): a vehicle that starts below the floor is let climb
        into the fence and the floor is enforced from the first step it is
        inside (ArduPilot's FENCE_AUTOENABLE); the other faces and the
        obstacles always. False: the floor from the first step.

    """

    polygon_xy_m: tuple = ()
    z_min_m: float = 2.0
    z_max_m: float = 6.0
    ground_z_m: float = 0.0
    touchdown_speed_mps: float = 0.5
    floor_auto_enable: bool = True

    def __post_init__(self):
        """Validate; raise ValueError naming the field."""
        set_ = object.__setattr__
        set_(self, 'polygon_xy_m', _flat('geofence.polygon_xy_m',
                                         self.polygon_xy_m, 2,
                                         'x1, y1, x2, y2, ...'))
        if self.polygon_xy_m:
            polygon_edges(self.polygon_xy_m)
        for name in ('z_min_m', 'z_max_m'):
            set_(self, name, _scalar(f'geofence.{name}', getattr(self, name)))
        if not self.z_min_m < self.z_max_m:
            raise ValueError(f'geofence.z_max_m: expected a ceiling above the '
                             f'floor z_min_m ({self.z_min_m!r}), got '
                             f'{self.z_max_m!r}')
        set_(self, 'ground_z_m', _scalar('geofence.ground_z_m',
                                         self.ground_z_m))
        set_(self, 'touchdown_speed_mps',
             _scalar('geofence.touchdown_speed_mps', self.touchdown_speed_mps))
        if not self.touchdown_speed_mps > 0.0:
            raise ValueError('geofence.touchdown_speed_mps: expected a speed '
                             f'> 0, got {self.touchdown_speed_mps!r}')
        if not isinstance(self.floor_auto_enable, bool):
            raise ValueError('geofence.floor_auto_enable: expected true or '
                             f'false, got {self.floor_auto_enable!r}')

    @property
    def is_polygon(self):
        """Tell whether a polygon is given (then it, not safe_box, is the fence)."""
        return bool(self.polygon_xy_m)


def _radius_list(name, vals, group):
    """Split a flat list into groups; the last entry of each is a radius > 0."""
    out = []
    for i in range(0, len(vals), group):
        item = vals[i:i + group]
        if not item[-1] > 0.0:
            raise ValueError(f'{name}: expected a radius > 0 as entry '
                             f'{i + group - 1}, got {item[-1]!r}')
        out.append(item)
    return tuple(out)


@dataclass(frozen=True)
class Obstacles:
    """
    Keep-out spheres and vertical cylinders (world frame, m).

    Attributes
    ----------
    spheres_m : tuple of floats
        Flat ``cx, cy, cz, r, ...``: centre and radius (> 0) of each sphere.
    cylinders_m : tuple of floats
        Flat ``cx, cy, r, ...``: axis (vertical, through (cx, cy)) and
        radius (> 0) of each pillar; infinite in z.

    """

    spheres_m: tuple = ()
    cylinders_m: tuple = ()

    def __post_init__(self):
        """Validate; raise ValueError naming the field."""
        set_ = object.__setattr__
        set_(self, 'spheres_m', _flat('obstacles.spheres_m', self.spheres_m,
                                      4, 'cx, cy, cz, r, ...'))
        set_(self, 'cylinders_m', _flat('obstacles.cylinders_m',
                                        self.cylinders_m, 3, 'cx, cy, r, ...'))
        _radius_list('obstacles.spheres_m', self.spheres_m, 4)
        _radius_list('obstacles.cylinders_m', self.cylinders_m, 3)

    def spheres(self):
        """Return ((cx, cy, cz, r), ...): one tuple per sphere."""
        return _radius_list('obstacles.spheres_m', self.spheres_m, 4)

    def cylinders(self):
        """Return ((cx, cy, r), ...): one tuple per cylinder."""
        return _radius_list('obstacles.cylinders_m', self.cylinders_m, 3)

    def __len__(self):
        """Return the number of obstacles."""
        return len(self.spheres_m) // 4 + len(self.cylinders_m) // 3


def _clip_polygon(verts, normals, offsets):
    """
    Return the convex polygon ``verts`` cut by every ``n_i . p <= d_i`` (k, 2).

    Sutherland-Hodgman clipping; an empty or degenerate result has fewer
    than 3 vertices.
    """
    poly = [tuple(v) for v in verts]
    for n, d in zip(normals, offsets):
        out = []
        for i, p in enumerate(poly):
            q = poly[(i + 1) % len(poly)]
            sp = n[0] * p[0] + n[1] * p[1] - d
            sq = n[0] * q[0] + n[1] * q[1] - d
            if sp <= 0.0:
                out.append(p)
            if (sp < 0.0 < sq) or (sq < 0.0 < sp):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
        poly = out
        if len(poly) < 3:
            return np.zeros((0, 2))
    return np.array(poly)


class SafeSet:
    """
    What the filter keeps the vehicle's centre in: fence and obstacles.

    Built from a box (:class:`.barriers.SafeBox`, the fence when the
    geofence has no polygon), a :class:`Geofence`, :class:`Obstacles` and
    the vehicle radius (m, >= 0). The fence is shrunk and the obstacles
    grown by the radius (and the fence, like the box, by ``margin_m``).

    Attributes
    ----------
    faces : tuple of (n (3,), d)
        Every fence face ``n . r <= d`` (outward unit normal), the edges
        first (box: x_min, x_max, y_min, y_max), then floor and ceiling.
    face_names : tuple of str
    spheres : tuple of (c (3,), R)
        Grown by the radius.
    cylinders : tuple of (c (2,), R)
        Grown by the radius.
    box : SafeBox
        The fence's bounding box (the box itself without a polygon).

    """

    def __init__(self, box, geofence=None, obstacles=None, radius_m=0.0,
                 margin_m=0.0):
        """Validate and precompute the faces; raise ValueError naming a field."""
        from .barriers import SafeBox
        geofence = geofence if geofence is not None else Geofence()
        obstacles = obstacles if obstacles is not None else Obstacles()
        inset = float(radius_m) + float(margin_m)
        self.geofence = geofence
        self.obstacles = obstacles
        self.radius_m = float(radius_m)
        if geofence.is_polygon:
            verts, normals, offsets = polygon_edges(geofence.polygon_xy_m)
            #: the vertices of the polygon the filter enforces (shrunk)
            self.vertices_xy = verts = _clip_polygon(verts, normals,
                                                     offsets - inset)
            zmin, zmax = geofence.z_min_m + inset, geofence.z_max_m - inset
            if len(verts) < 3 or zmin >= zmax:
                raise ValueError(
                    f'vehicle.radius_m: a radius plus margin of {inset!r} m '
                    'leaves nothing inside the geofence')
            faces = [((float(n[0]), float(n[1]), 0.0), float(d) - inset)
                     for n, d in zip(normals, offsets)]
            names = [f'edge_{i}' for i in range(len(faces))]
            lo = verts.min(axis=0)
            hi = verts.max(axis=0)
            self.box = SafeBox((float(lo[0]), float(lo[1]), zmin),
                               (float(hi[0]), float(hi[1]), zmax))
        else:
            try:
                self.box = box.shrunk(inset) if inset > 0.0 else box
            except ValueError:
                raise ValueError(
                    f'vehicle.radius_m: a radius plus margin of {inset!r} m '
                    f'leaves no box inside min {list(box.min_m)} max '
                    f'{list(box.max_m)}') from None
            b = self.box
            lo, hi = b.min_m, b.max_m
            self.vertices_xy = np.array([(lo[0], lo[1]), (hi[0], lo[1]),
                                         (hi[0], hi[1]), (lo[0], hi[1])])
            faces = [((-1.0, 0.0, 0.0), -lo[0]), ((1.0, 0.0, 0.0), hi[0]),
                     ((0.0, -1.0, 0.0), -lo[1]), ((0.0, 1.0, 0.0), hi[1])]
            names = ['x_min', 'x_max', 'y_min', 'y_max']
            zmin, zmax = lo[2], hi[2]
        faces += [((0.0, 0.0, -1.0), -zmin), ((0.0, 0.0, 1.0), zmax)]
        names += ['z_min', 'z_max']
        self.faces = tuple(faces)
        self.face_names = tuple(names)
        self.z_range = (zmin, zmax)
        r = self.radius_m
        self.spheres = tuple((np.array(s[0:3]), s[3] + r)
                             for s in obstacles.spheres())
        self.cylinders = tuple((np.array(c[0:2]), c[2] + r)
                               for c in obstacles.cylinders())

    @property
    def is_polygon(self):
        """Tell whether the fence is a polygon (not the box)."""
        return self.geofence.is_polygon

    def obstacle_names(self):
        """Return ('sphere_0', ..., 'cylinder_0', ...) in the filter's order."""
        return (tuple(f'sphere_{i}' for i in range(len(self.spheres)))
                + tuple(f'cylinder_{i}' for i in range(len(self.cylinders))))

    def fence_margins(self, position):
        """Signed distances (m) to every fence face, > 0 inside; (n_faces,)."""
        r = np.asarray(position, dtype=float)
        return np.array([d - float(np.dot(n, r)) for n, d in self.faces])

    def fence_violation(self, position):
        """Euclidean distance (m) from position to the fence, 0 inside."""
        r = np.asarray(position, dtype=float)
        zmin, zmax = self.z_range
        dz = max(zmin - r[2], r[2] - zmax, 0.0)
        dxy = _polygon_distance(self.vertices_xy, r[0:2])
        return math.hypot(dxy, dz)

    def obstacle_clearances(self, position):
        """Signed distance (m) to each obstacle's surface, > 0 clear."""
        r = np.asarray(position, dtype=float)
        out = [float(np.linalg.norm(r - c)) - rad for c, rad in self.spheres]
        out += [float(np.linalg.norm(r[0:2] - c)) - rad
                for c, rad in self.cylinders]
        return np.array(out)

    def violation(self, position):
        """Largest of the fence violation and every obstacle penetration (m)."""
        out = self.fence_violation(position)
        clear = self.obstacle_clearances(position)
        if clear.size:
            out = max(out, -float(clear.min()))
        return out

    def nearest_safe_point(self, position):
        """
        Return a point (3,) of the set near position: the recovery's reference.

        The position projected into the fence (clipped to the floor and
        ceiling, moved inside the polygon), then pushed out of every
        obstacle it lies in (along the line from the obstacle's centre),
        a few rounds; for a convex fence and disjoint obstacles this is the
        nearest safe point or close to it.
        """
        p = np.asarray(position, dtype=float).copy()
        zmin, zmax = self.z_range
        for _ in range(4):
            p[2] = min(max(p[2], zmin), zmax)
            p[0:2] = _project_polygon(self.vertices_xy, p[0:2])
            for c, rad in self.spheres:
                d = p - c
                n = float(np.linalg.norm(d))
                if n < rad:
                    p = c + (d / n if n > 1e-9 else np.array((0, 0, 1.0))) \
                        * rad * 1.0001
            for c, rad in self.cylinders:
                d = p[0:2] - c
                n = float(np.linalg.norm(d))
                if n < rad:
                    p[0:2] = c + (d / n if n > 1e-9 else np.array((1.0, 0))) \
                        * rad * 1.0001
        return p


def _segment_distance(a, b, p):
    """Return the distance from p to segment [a, b] (2-D)."""
    ab = b - a
    t = float(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-300))
    t = min(max(t, 0.0), 1.0)
    return float(np.linalg.norm(a + t * ab - p))


def _polygon_distance(verts, p):
    """Return the distance (m) from p (2,) to a convex polygon, 0 inside."""
    k = verts.shape[0]
    inside = True
    for i in range(k):
        a, b = verts[i], verts[(i + 1) % k]
        e = b - a
        if e[0] * (p[1] - a[1]) - e[1] * (p[0] - a[0]) < 0.0:
            inside = False
            break
    if inside:
        return 0.0
    return min(_segment_distance(verts[i], verts[(i + 1) % k], p)
               for i in range(k))


def _project_polygon(verts, p):
    """Return the point of a convex polygon nearest to p (2,)."""
    if _polygon_distance(verts, p) == 0.0:
        return p
    k = verts.shape[0]
    best = None
    best_d = math.inf
    for i in range(k):
        a, b = verts[i], verts[(i + 1) % k]
        ab = b - a
        t = min(max(float(np.dot(p - a, ab) / float(np.dot(ab, ab))), 0.0),
                1.0)
        q = a + t * ab
        d = float(np.linalg.norm(q - p))
        if d < best_d:
            best, best_d = q, d
    return best
