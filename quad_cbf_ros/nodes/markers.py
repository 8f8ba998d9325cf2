"""
RViz / Foxglove markers of the filter: the safe box and the last status.

``safe_box_markers`` (visualization_msgs/MarkerArray), reliable, transient
local, depth 1, so that an RViz or a recorder started later still gets it,
like the polygons of Nav2's collision monitor. One message holds the whole
picture, because a transient-local topic keeps only its last one:

* a DELETEALL (RViz and Foxglove forget what an earlier message drew, e.g.
  the margin box of a margin since set back to 0);
* ``safe_box`` id 0: the edges of the configured box (LINE_LIST, 12 edges);
* ``safe_box`` id 1: a translucent CUBE spanning exactly the configured box;
* ``safe_box`` id 2: the edges of the box the filter enforces, the
  configured one shrunk by ``margin_m`` on every face, when ``margin_m > 0``.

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
ID_BOX_EDGES, ID_BOX_VOLUME, ID_MARGIN_EDGES = 0, 1, 2
STATUS_NAMESPACE = 'cbf_status'
ID_STATUS_SPHERE, ID_STATUS_TEXT = 0, 1

#: RGBA of the markers
BOX_EDGE_RGBA = (0.10, 0.45, 0.85, 1.0)
BOX_VOLUME_RGBA = (0.10, 0.45, 0.85, 0.12)
MARGIN_EDGE_RGBA = (0.95, 0.55, 0.10, 1.0)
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


def _colour(marker, rgba):
    c = marker.color
    c.r, c.g, c.b, c.a = (float(v) for v in rgba)


def _edges_marker(marker_id, min_m, max_m, frame_id, rgba):
    from geometry_msgs.msg import Point
    m = Marker()
    m.header.frame_id = frame_id
    m.ns = BOX_NAMESPACE
    m.id = marker_id
    m.type = Marker.LINE_LIST
    m.action = Marker.ADD
    m.pose.orientation.w = 1.0
    m.scale.x = EDGE_WIDTH_M
    _colour(m, rgba)
    m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                for p in box_edge_points(min_m, max_m)]
    return m


def box_marker_array(box, margin_m=0.0, frame_id='world'):
    """
    Build the ``safe_box_markers`` message of a box.

    Parameters
    ----------
    box : SafeBox
        The configured box (``safe_box.min``, ``safe_box.max``), m.
    margin_m : float
        The filter's ``margin_m``; > 0 adds the edges of the shrunk box.
    frame_id : str
        The world frame (``world_frame``; ``''`` gives ``world``).

    Returns
    -------
    visualization_msgs.msg.MarkerArray
        DELETEALL, the box edges, the translucent box and, with a margin,
        the shrunk box's edges (see the module docstring).

    """
    frame_id = frame_id or 'world'
    lo = np.asarray(box.min_m, dtype=float)
    hi = np.asarray(box.max_m, dtype=float)
    clear = Marker()
    clear.header.frame_id = frame_id
    clear.action = Marker.DELETEALL
    volume = Marker()
    volume.header.frame_id = frame_id
    volume.ns = BOX_NAMESPACE
    volume.id = ID_BOX_VOLUME
    volume.type = Marker.CUBE
    volume.action = Marker.ADD
    centre = 0.5 * (lo + hi)
    size = hi - lo
    p = volume.pose.position
    p.x, p.y, p.z = (float(v) for v in centre)
    volume.pose.orientation.w = 1.0
    volume.scale.x, volume.scale.y, volume.scale.z = (float(v) for v in size)
    _colour(volume, BOX_VOLUME_RGBA)
    markers = [clear, _edges_marker(ID_BOX_EDGES, lo, hi, frame_id, BOX_EDGE_RGBA),
               volume]
    if margin_m > 0.0:
        inner = box.shrunk(margin_m)
        markers.append(_edges_marker(ID_MARGIN_EDGES, inner.min_m, inner.max_m,
                                     frame_id, MARGIN_EDGE_RGBA))
    return MarkerArray(markers=markers)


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
