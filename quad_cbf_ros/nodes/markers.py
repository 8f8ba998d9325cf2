"""
RViz / Foxglove markers of the filter: the fence, the obstacles, the status.

``safe_box_markers`` (visualization_msgs/MarkerArray), reliable, transient
local, depth 1, so that an RViz or a recorder started later still gets it,
like the polygons of Nav2's collision monitor. One message holds the whole
picture, because a transient-local topic keeps only its last one:

* a DELETEALL (RViz and Foxglove forget what an earlier message drew, e.g.
  the margin box of a margin since set back to 0, or a removed obstacle);
* the fence. Without a polygon, the box:

  - ``safe_box`` id 0: the edges of the configured box (LINE_LIST, 12 edges);
  - ``safe_box`` id 1: a translucent CUBE spanning exactly the configured box;
  - ``safe_box`` id 2: the edges of the box the filter keeps the vehicle's
    centre in, the configured one shrunk by ``margin_m`` plus
    ``vehicle.radius_m`` on every face, when that is > 0.

  With a polygon (``geofence.polygon_xy_m``), the prism:

  - ``geofence`` id 0: its edges (LINE_LIST: the polygon at the floor and
    at the ceiling and a vertical edge at every vertex, 3 k segments);
  - ``geofence`` id 1: its translucent volume (TRIANGLE_LIST: two
    triangles per side, the floor and the ceiling as fans);
  - ``geofence`` id 2: the edges of the prism the centre is kept in (shrunk
    by ``margin_m`` plus ``vehicle.radius_m``), when that is > 0.

* ``sphere`` id i: obstacle sphere i (SPHERE, translucent red), named like
  its constraint ``sphere_i``; ``cylinder`` id i: pillar i (CYLINDER) from
  the ground (``geofence.ground_z_m``, or the floor if lower) to the
  ceiling; with ``vehicle.radius_m > 0`` also ``sphere_keep_out`` and
  ``cylinder_keep_out`` id i, fainter: each grown by the radius, what the
  centre keeps out of.

Every marker is in ``world_frame`` with a zero stamp (RViz then uses the
newest transform: the box is static) and lives until replaced.

``cbf_status_marker`` (visualization_msgs/MarkerArray, reliable, volatile,
depth 1): a sphere at the vehicle's newest position coloured by the worst
status of the steps since the previous status marker, and the status as
text above it, stamped with that odometry. The filter publishes it from a
wall-clock timer, never from the command path.

Nothing here depends on rclpy beyond the QoS profiles and the messages.
"""

import numpy as np
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                       ReliabilityPolicy)
from visualization_msgs.msg import Marker, MarkerArray

BOX_MARKER_TOPIC = 'safe_box_markers'
STATUS_MARKER_TOPIC = 'cbf_status_marker'
#: latched: a subscriber that comes later gets the last box
BOX_MARKER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATUS_MARKER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                               reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.VOLATILE)

BOX_NAMESPACE = 'safe_box'
GEOFENCE_NAMESPACE = 'geofence'
SPHERE_NAMESPACE, CYLINDER_NAMESPACE = 'sphere', 'cylinder'
#: obstacles grown by the vehicle's radius
SPHERE_KEEP_OUT_NAMESPACE = 'sphere_keep_out'
CYLINDER_KEEP_OUT_NAMESPACE = 'cylinder_keep_out'
ID_BOX_EDGES, ID_BOX_VOLUME, ID_MARGIN_EDGES = 0, 1, 2
STATUS_NAMESPACE = 'cbf_status'
ID_STATUS_SPHERE, ID_STATUS_TEXT = 0, 1

#: RGBA of the markers
BOX_EDGE_RGBA = (0.10, 0.45, 0.85, 1.0)
BOX_VOLUME_RGBA = (0.10, 0.45, 0.85, 0.12)
MARGIN_EDGE_RGBA = (0.95, 0.55, 0.10, 1.0)
OBSTACLE_RGBA = (0.85, 0.15, 0.15, 0.45)
KEEP_OUT_RGBA = (0.85, 0.15, 0.15, 0.12)
#: line width of the edges, m
EDGE_WIDTH_M = 0.02

#: status group -> RGBA; the per-step statuses fall into these groups
STATUS_RGBA = {'ok': (0.15, 0.75, 0.25, 0.9), 'relaxed': (1.0, 0.6, 0.0, 0.9),
               'fallback': (0.9, 0.1, 0.1, 0.9), 'disabled': (0.55, 0.55, 0.55, 0.9),
               'idle': (0.55, 0.55, 0.55, 0.5)}
#: per-step status -> group
STATUS_GROUP = {'pass_through': 'ok', 'active': 'ok', 'relaxed': 'relaxed',
                'fallback': 'fallback', 'stale': 'fallback', 'no_command': 'fallback',
                'disabled': 'disabled'}
#: groups from the best to the worst
_SEVERITY = ('idle', 'ok', 'disabled', 'relaxed', 'fallback')

# the 12 edges of a box as pairs of corner indices; corner i has x from
# bit 0, y from bit 1, z from bit 2 (0: min, 1: max)
_EDGES = [(a, a | bit) for bit in (1, 2, 4) for a in range(8) if not a & bit]


def box_edge_points(min_m, max_m):
    """
    Return the 12 edges of an axis-aligned box as 24 points (LINE_LIST order).

    Parameters
    ----------
    min_m, max_m : array_like (3,)
        Lower and upper corners, m.

    Returns
    -------
    numpy.ndarray (24, 3)
        Points 2i and 2i+1 are the ends of edge i.

    """
    lo = np.asarray(min_m, dtype=float)
    hi = np.asarray(max_m, dtype=float)
    corners = np.array([[(hi if i & bit else lo)[axis]
                         for axis, bit in enumerate((1, 2, 4))] for i in range(8)])
    return np.array([corners[k] for edge in _EDGES for k in edge])


def prism_edge_points(vertices_xy, z_min, z_max):
    """
    Return the edges of a vertical prism as points (LINE_LIST order).

    Parameters
    ----------
    vertices_xy : array_like (k, 2)
        The polygon, m, in order.
    z_min, z_max : float
        Floor and ceiling, m.

    Returns
    -------
    numpy.ndarray (6 k, 3)
        The k edges at the floor, the k at the ceiling, then the k vertical
        ones; points 2i and 2i+1 are the ends of segment i.

    """
    v = np.asarray(vertices_xy, dtype=float)
    k = len(v)
    out = []
    for z in (z_min, z_max):
        for i in range(k):
            a, b = v[i], v[(i + 1) % k]
            out += [(a[0], a[1], z), (b[0], b[1], z)]
    for a in v:
        out += [(a[0], a[1], z_min), (a[0], a[1], z_max)]
    return np.array(out, dtype=float)


def prism_triangle_points(vertices_xy, z_min, z_max):
    """
    Return the surface of a convex vertical prism as triangles (TRIANGLE_LIST).

    Two triangles per side, then the floor and the ceiling as fans from
    vertex 0: ``6 k + 6 (k - 2)`` points, three per triangle.
    """
    v = np.asarray(vertices_xy, dtype=float)
    k = len(v)
    out = []
    for i in range(k):
        a, b = v[i], v[(i + 1) % k]
        lo_a, lo_b = (a[0], a[1], z_min), (b[0], b[1], z_min)
        hi_a, hi_b = (a[0], a[1], z_max), (b[0], b[1], z_max)
        out += [lo_a, lo_b, hi_b, lo_a, hi_b, hi_a]
    for z in (z_min, z_max):
        for i in range(1, k - 1):
            out += [(v[0][0], v[0][1], z), (v[i][0], v[i][1], z),
                    (v[i + 1][0], v[i + 1][1], z)]
    return np.array(out, dtype=float)


def _colour(marker, rgba):
    c = marker.color
    c.r, c.g, c.b, c.a = (float(v) for v in rgba)


def _marker(ns, marker_id, kind, frame_id, rgba):
    """Return an ADD marker at the origin, unrotated, of the given colour."""
    m = Marker()
    m.header.frame_id = frame_id
    m.ns = ns
    m.id = marker_id
    m.type = kind
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    _colour(m, rgba)
    return m


def _with_points(marker, points):
    from geometry_msgs.msg import Point
    marker.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
    return marker


def _edges_marker(marker_id, min_m, max_m, frame_id, rgba):
    m = _marker(BOX_NAMESPACE, marker_id, Marker.LINE_LIST, frame_id, rgba)
    m.scale.x = EDGE_WIDTH_M
    return _with_points(m, box_edge_points(min_m, max_m))


def _box_markers(box, inner, frame_id):
    """Return the box's edges, volume and (inner not None) the inner box's edges."""
    lo = np.asarray(box.min_m, dtype=float)
    hi = np.asarray(box.max_m, dtype=float)
    volume = _marker(BOX_NAMESPACE, ID_BOX_VOLUME, Marker.CUBE, frame_id, BOX_VOLUME_RGBA)
    p = volume.pose.position
    p.x, p.y, p.z = (float(v) for v in 0.5 * (lo + hi))
    volume.scale.x, volume.scale.y, volume.scale.z = (float(v) for v in hi - lo)
    out = [_edges_marker(ID_BOX_EDGES, lo, hi, frame_id, BOX_EDGE_RGBA), volume]
    if inner is not None:
        out.append(_edges_marker(ID_MARGIN_EDGES, inner.min_m, inner.max_m, frame_id,
                                 MARGIN_EDGE_RGBA))
    return out


def _prism_markers(vertices_xy, z_range, inner, frame_id):
    """Return the prism's edges, volume and (inner: (vertices, z_range)) inner edges."""
    edges = _marker(GEOFENCE_NAMESPACE, ID_BOX_EDGES, Marker.LINE_LIST, frame_id,
                    BOX_EDGE_RGBA)
    edges.scale.x = EDGE_WIDTH_M
    volume = _marker(GEOFENCE_NAMESPACE, ID_BOX_VOLUME, Marker.TRIANGLE_LIST, frame_id,
                     BOX_VOLUME_RGBA)
    volume.scale.x = volume.scale.y = volume.scale.z = 1.0
    out = [_with_points(edges, prism_edge_points(vertices_xy, *z_range)),
           _with_points(volume, prism_triangle_points(vertices_xy, *z_range))]
    if inner is not None:
        m = _marker(GEOFENCE_NAMESPACE, ID_MARGIN_EDGES, Marker.LINE_LIST, frame_id,
                    MARGIN_EDGE_RGBA)
        m.scale.x = EDGE_WIDTH_M
        out.append(_with_points(m, prism_edge_points(inner[0], *inner[1])))
    return out


def _obstacle_markers(obstacles, radius_m, z_range, frame_id):
    """Return a SPHERE per sphere and a CYLINDER per pillar (and the grown ones)."""
    out = []
    grow = ((0.0, SPHERE_NAMESPACE, CYLINDER_NAMESPACE, OBSTACLE_RGBA),)
    if radius_m > 0.0:
        grow += ((radius_m, SPHERE_KEEP_OUT_NAMESPACE, CYLINDER_KEEP_OUT_NAMESPACE,
                  KEEP_OUT_RGBA),)
    z_lo, z_hi = z_range
    for extra, ns_s, ns_c, rgba in grow:
        for i, (cx, cy, cz, r) in enumerate(obstacles.spheres()):
            m = _marker(ns_s, i, Marker.SPHERE, frame_id, rgba)
            p = m.pose.position
            p.x, p.y, p.z = float(cx), float(cy), float(cz)
            m.scale.x = m.scale.y = m.scale.z = 2.0 * float(r + extra)
            out.append(m)
        for i, (cx, cy, r) in enumerate(obstacles.cylinders()):
            m = _marker(ns_c, i, Marker.CYLINDER, frame_id, rgba)
            p = m.pose.position
            p.x, p.y, p.z = float(cx), float(cy), 0.5 * float(z_lo + z_hi)
            m.scale.x = m.scale.y = 2.0 * float(r + extra)
            m.scale.z = float(z_hi - z_lo)
            out.append(m)
    return out


def box_marker_array(box, margin_m=0.0, frame_id='world', geofence=None, obstacles=None,
                     radius_m=0.0):
    """
    Build the ``safe_box_markers`` message: the fence and the obstacles.

    Parameters
    ----------
    box : SafeBox
        The configured box (``safe_box.min``, ``safe_box.max``), m: the
        fence when the geofence has no polygon.
    margin_m : float
        The filter's ``margin_m``.
    frame_id : str
        The world frame (``world_frame``; ``''`` gives ``world``).
    geofence : Geofence, optional
        With a polygon, the prism is the fence (``geofence.*``).
    obstacles : Obstacles, optional
        The keep-out spheres and pillars (``obstacles.*``).
    radius_m : float
        ``vehicle.radius_m``; with ``margin_m``, > 0 adds the edges of the
        shrunk fence (and, alone, the grown obstacles).

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        DELETEALL, the fence's edges and volume, the shrunk fence's edges,
        the obstacles (see the module docstring).

    """
    from ..core.filter.safe_set import Geofence, Obstacles, polygon_edges, SafeSet
    frame_id = frame_id or 'world'
    geofence = geofence if geofence is not None else Geofence()
    obstacles = obstacles if obstacles is not None else Obstacles()
    inset = float(margin_m) + float(radius_m)
    enforced = SafeSet(box, geofence, None, radius_m, margin_m) if inset > 0.0 else None
    clear = Marker()
    clear.header.frame_id = frame_id
    clear.action = Marker.DELETEALL
    if geofence.is_polygon:
        z_range = (geofence.z_min_m, geofence.z_max_m)
        fence = _prism_markers(polygon_edges(geofence.polygon_xy_m)[0], z_range,
                               None if enforced is None else
                               (enforced.vertices_xy, enforced.z_range), frame_id)
    else:
        z_range = (float(box.min_m[2]), float(box.max_m[2]))
        fence = _box_markers(box, None if enforced is None else enforced.box, frame_id)
    # pillars from the ground (where landing takes the floor) to the ceiling
    span = (min(z_range[0], geofence.ground_z_m), z_range[1])
    return MarkerArray(markers=[clear] + fence
                       + _obstacle_markers(obstacles, float(radius_m), span, frame_id))


def worst_status(counts_now, counts_before):
    """
    Return the worst status group among the steps between two count dicts.

    Parameters
    ----------
    counts_now, counts_before : dict
        The filter's ``counts`` now and at the previous status marker
        (status name -> number of steps published with it).

    Returns
    -------
    str
        A key of :data:`STATUS_RGBA`; ``'idle'`` when no step was published.

    """
    seen = {STATUS_GROUP[s] for s in STATUS_GROUP
            if counts_now.get(s, 0) > counts_before.get(s, 0)}
    return max(seen | {'idle'}, key=_SEVERITY.index)


def status_marker_array(group, position_m, stamp, frame_id='world',
                        size_m=0.25, lifetime_s=1.0):
    """
    Build the ``cbf_status_marker`` message.

    Parameters
    ----------
    group : str
        A key of :data:`STATUS_RGBA` (see :func:`worst_status`).
    position_m : array_like (3,)
        The vehicle's position in ``frame_id``, m.
    stamp : builtin_interfaces.msg.Time
        The stamp of that odometry.
    frame_id : str
        The world frame (``''`` gives ``world``).
    size_m : float
        Diameter of the sphere, m.
    lifetime_s : float
        The markers vanish this long after they were sent unless replaced
        (so a stopped filter leaves no stale status behind).

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        The sphere and the text.

    """
    frame_id = frame_id or 'world'
    out = []
    for marker_id, kind in ((ID_STATUS_SPHERE, Marker.SPHERE),
                            (ID_STATUS_TEXT, Marker.TEXT_VIEW_FACING)):
        m = Marker()
        m.header.frame_id = frame_id
        m.header.stamp = stamp
        m.ns = STATUS_NAMESPACE
        m.id = marker_id
        m.type = kind
        m.action = Marker.ADD
        p = m.pose.position
        p.x, p.y, p.z = (float(v) for v in position_m)
        m.pose.orientation.w = 1.0
        m.lifetime.sec = int(lifetime_s)
        m.lifetime.nanosec = int(round((lifetime_s - int(lifetime_s)) * 1e9))
        _colour(m, STATUS_RGBA[group])
        if kind == Marker.SPHERE:
            m.scale.x = m.scale.y = m.scale.z = float(size_m)
        else:
            p.z += float(size_m)
            m.scale.z = 0.6 * float(size_m)       # text height
            m.text = group
        out.append(m)
    return MarkerArray(markers=out)
