"""The safe box and status markers of cbf_filter (RViz, Foxglove)."""

import itertools
import time

import numpy as np
import pytest

rclpy = pytest.importorskip('rclpy')

from geometry_msgs.msg import WrenchStamped  # noqa: E402, I100
from nav_msgs.msg import Odometry  # noqa: E402
from quad_cbf_ros.core.filter.barriers import SafeBox  # noqa: E402
from quad_cbf_ros.core.filter.safe_set import Geofence, Obstacles, SafeSet  # noqa: E402
from quad_cbf_ros.core.model.dynamics import State  # noqa: E402
from quad_cbf_ros.nodes import cbf_filter_node, markers  # noqa: E402
from quad_cbf_ros.nodes.common import ns_to_stamp, state_to_odometry  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from visualization_msgs.msg import Marker, MarkerArray  # noqa: E402

BOX_MIN, BOX_MAX = [-2.0, -1.5, 1.0], [3.0, 1.0, 7.5]
FENCE = [Parameter('safe_box.min', value=BOX_MIN), Parameter('safe_box.max', value=BOX_MAX)]
#: a convex pentagon (clockwise), two spheres and a pillar
PENTAGON = [0.0, 2.0, 2.0, 0.5, 1.2, -1.8, -1.2, -1.8, -2.0, 0.5]
SPHERES = [0.5, 0.0, 3.0, 0.3, -0.5, -0.5, 4.0, 0.2]
CYLINDERS = [-0.8, 0.4, 0.25]


@pytest.fixture
def ctx():
    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)


def spin_until(ex, cond, timeout=10.0):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, 'timed out'
        ex.spin_once(timeout_sec=0.01)


def spin_for(ex, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)


def corners_of(points):
    """Return the (min, max) corners spanned by marker points."""
    p = np.array([[q.x, q.y, q.z] for q in points])
    return p.min(axis=0), p.max(axis=0)


def check_edges(marker, lo, hi):
    """Check the LINE_LIST holds exactly the 12 edges of the box lo..hi."""
    assert marker.type == Marker.LINE_LIST and marker.action == Marker.ADD
    p = np.array([[q.x, q.y, q.z] for q in marker.points])
    assert p.shape == (24, 3)
    corners = {tuple(c) for c in itertools.product(*zip(lo, hi))}
    assert {tuple(q) for q in p} == corners
    edges = {frozenset((tuple(a), tuple(b))) for a, b in zip(p[0::2], p[1::2])}
    assert len(edges) == 12
    for a, b in zip(p[0::2], p[1::2]):
        assert np.count_nonzero(a != b) == 1          # along one axis


def by_id(msg):
    """Return {(ns, id): marker} of the ADD markers and the action list."""
    return ({(m.ns, m.id): m for m in msg.markers if m.action == Marker.ADD},
            [m.action for m in msg.markers])


def check_box_message(msg, lo, hi, margin, frame='world'):
    adds, actions = by_id(msg)
    assert actions[0] == Marker.DELETEALL            # forget an older margin box
    ns = markers.BOX_NAMESPACE
    check_edges(adds[(ns, markers.ID_BOX_EDGES)], lo, hi)
    cube = adds[(ns, markers.ID_BOX_VOLUME)]
    assert cube.type == Marker.CUBE and 0.0 < cube.color.a < 0.5
    c, s = cube.pose.position, cube.scale
    np.testing.assert_allclose([c.x - s.x / 2, c.y - s.y / 2, c.z - s.z / 2], lo, atol=1e-12)
    np.testing.assert_allclose([c.x + s.x / 2, c.y + s.y / 2, c.z + s.z / 2], hi, atol=1e-12)
    assert cube.pose.orientation.w == 1.0
    if margin > 0.0:
        check_edges(adds[(ns, markers.ID_MARGIN_EDGES)], np.add(lo, margin),
                    np.subtract(hi, margin))
        assert len(adds) == 3
    else:
        assert len(adds) == 2
    for m in msg.markers:
        assert m.header.frame_id == frame
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (0, 0)
        assert (m.lifetime.sec, m.lifetime.nanosec) == (0, 0)     # until replaced


def test_box_edge_points_are_the_twelve_edges():
    check_edges(markers.box_marker_array(SafeBox(BOX_MIN, BOX_MAX)).markers[1],
                BOX_MIN, BOX_MAX)
    pts = markers.box_edge_points([0, 0, 0], [1, 2, 3])
    assert np.isclose(np.linalg.norm(pts[0::2] - pts[1::2], axis=1).sum(),
                      4 * (1 + 2 + 3))


def test_worst_status_since_the_last_marker():
    before = {'pass_through': 5, 'active': 2, 'relaxed': 1, 'fallback': 0}
    assert markers.worst_status(before, before) == 'idle'
    assert markers.worst_status(dict(before, active=9), before) == 'ok'
    assert markers.worst_status(dict(before, active=9, relaxed=2), before) == 'relaxed'
    assert markers.worst_status(dict(before, relaxed=2, stale=1), before) == 'fallback'


def test_a_late_subscriber_gets_the_box_and_a_change_republishes_it(ctx):
    filt = cbf_filter_node.make_node(context=ctx, parameter_overrides=[
        Parameter('safe_box.min', value=BOX_MIN), Parameter('safe_box.max', value=BOX_MAX),
        Parameter('margin_m', value=0.25), Parameter('world_frame', value='map'),
        Parameter('status_marker_period_s', value=0.0)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(filt)
    try:
        spin_for(ex, 0.5)                       # published long before anyone listens
        io = rclpy.create_node('marker_listener', context=ctx)
        ex.add_node(io)
        got = []
        io.create_subscription(MarkerArray, markers.BOX_MARKER_TOPIC, got.append,
                               markers.BOX_MARKER_QOS)
        spin_until(ex, lambda: len(got) >= 1)
        spin_for(ex, 0.3)
        assert len(got) == 1
        check_box_message(got[0], BOX_MIN, BOX_MAX, 0.25, frame='map')

        # a volatile subscriber that comes late gets nothing: it is the latching
        late = []
        io.create_subscription(MarkerArray, markers.BOX_MARKER_TOPIC, late.append, 1)
        spin_for(ex, 0.5)
        assert late == []

        # a rejected change and one that does not touch the box: no new message
        res = filt.set_parameters([Parameter('safe_box.max', value=[3.0, 1.0, 0.0])])[0]
        assert not res.successful
        assert filt.set_parameters([Parameter('slack_penalty', value=1e4)])[0].successful
        spin_for(ex, 0.5)
        assert len(got) == 1

        new_max = [3.0, 1.0, 5.0]
        assert filt.set_parameters([Parameter('safe_box.max', value=new_max)])[0].successful
        spin_until(ex, lambda: len(got) >= 2)
        check_box_message(got[1], BOX_MIN, new_max, 0.25, frame='map')
        assert filt.set_parameters([Parameter('margin_m', value=0.0)])[0].successful
        spin_until(ex, lambda: len(got) >= 3)
        check_box_message(got[2], BOX_MIN, new_max, 0.0, frame='map')

        # a subscriber joining now gets the newest box only
        newest = []
        io.create_subscription(MarkerArray, markers.BOX_MARKER_TOPIC, newest.append,
                               markers.BOX_MARKER_QOS)
        spin_until(ex, lambda: len(newest) >= 1)
        spin_for(ex, 0.3)
        assert len(newest) == 1
        check_box_message(newest[0], BOX_MIN, new_max, 0.0, frame='map')
        assert filt._box_marker_count == 3
    finally:
        ex.shutdown()
        filt.destroy_node()


def test_status_marker_sits_at_the_vehicle_and_shows_the_worst_status(ctx):
    filt = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE + [
        Parameter('status_marker_period_s', value=0.05)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(filt)
    io = rclpy.create_node('status_marker_io', context=ctx)
    ex.add_node(io)
    try:
        odom_pub = io.create_publisher(Odometry, 'odom', 10)
        cmd_pub = io.create_publisher(WrenchStamped, 'wrench_nominal', 10)
        got, safe = [], []
        io.create_subscription(MarkerArray, markers.STATUS_MARKER_TOPIC, got.append,
                               markers.STATUS_MARKER_QOS)
        io.create_subscription(WrenchStamped, 'wrench_safe', safe.append, 10)
        spin_until(ex, lambda: (io.count_subscribers('odom') >= 1
                                and io.count_publishers(markers.STATUS_MARKER_TOPIC) >= 1))
        spin_for(ex, 0.3)
        assert got == []                        # no odometry yet: no marker

        def step(position, u, t_ns, velocity=(0.0, 0.0, 0.0)):
            od = Odometry()
            ns_to_stamp(t_ns, od.header.stamp)
            od.header.frame_id, od.child_frame_id = 'world', 'base_link'
            state_to_odometry(State(position_m=position, velocity_mps=velocity).to_array(),
                              od)
            cmd = WrenchStamped()
            ns_to_stamp(t_ns, cmd.header.stamp)
            cmd.header.frame_id = 'base_link'
            cmd.wrench.force.z = float(u)
            n = len(safe)
            odom_pub.publish(od)
            cmd_pub.publish(cmd)
            spin_until(ex, lambda: len(safe) > n)

        def first(text):
            """Spin until a status marker saying ``text`` arrives; return it."""
            spin_until(ex, lambda: any(m.markers[1].text == text for m in got))
            return next(m for m in got if m.markers[1].text == text)

        step((0.3, -0.2, 4.0), 1.5 * 9.81, 1_000_000)
        sphere, text = first('ok').markers
        assert sphere.type == Marker.SPHERE and text.type == Marker.TEXT_VIEW_FACING
        p = sphere.pose.position
        assert (p.x, p.y, p.z) == pytest.approx((0.3, -0.2, 4.0))
        assert (sphere.header.stamp.sec, sphere.header.stamp.nanosec) == (0, 1_000_000)
        assert sphere.header.frame_id == 'world'
        assert (sphere.color.r, sphere.color.g, sphere.color.b) == pytest.approx(
            markers.STATUS_RGBA['ok'][:3])
        assert sphere.lifetime.sec >= 1

        # rushing up at the ceiling: no command meets every row, relaxed
        del got[:]
        step((0.0, 0.0, 5.99), 39.0, 2_000_000, velocity=(0.0, 0.0, 3.0))
        worst = first('relaxed')
        assert worst.markers[0].pose.position.z == pytest.approx(5.99)
        assert worst.markers[0].color.r == pytest.approx(markers.STATUS_RGBA['relaxed'][0])
        assert 'ok' not in [m.markers[1].text for m in got]
        assert filt.counts['relaxed'] == 1
        first('idle')                           # no step since
    finally:
        ex.shutdown()
        filt.destroy_node()
        io.destroy_node()


def polygon_area(xy):
    """Return the (unsigned) shoelace area of a polygon (k, 2)."""
    x, y = xy[:, 0], xy[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def check_prism_edges(marker, vertices_xy, z_min, z_max):
    """Check the LINE_LIST is the prism: the polygon at both heights, k verticals."""
    assert marker.type == Marker.LINE_LIST and marker.action == Marker.ADD
    v = np.asarray(vertices_xy, dtype=float)
    k = len(v)
    p = np.array([[q.x, q.y, q.z] for q in marker.points])
    assert p.shape == (6 * k, 3)
    edges = {frozenset((tuple(v[i]), tuple(v[(i + 1) % k]))) for i in range(k)}
    flat = {z_min: 0, z_max: 0}
    vertical = set()
    for a, b in zip(p[0::2], p[1::2]):
        if a[2] == b[2]:                        # along a polygon edge, at a face
            assert a[2] in flat
            assert frozenset((tuple(a[:2]), tuple(b[:2]))) in edges
            flat[a[2]] += 1
        else:                                   # at a vertex, floor to ceiling
            assert np.array_equal(a[:2], b[:2]) and {a[2], b[2]} == {z_min, z_max}
            vertical.add(tuple(a[:2]))
    assert flat == {z_min: k, z_max: k}
    assert vertical == {tuple(c) for c in v}


def test_the_prism_and_the_obstacles_are_drawn():
    fence = Geofence(polygon_xy_m=PENTAGON, z_min_m=1.0, z_max_m=5.0, ground_z_m=0.2)
    obstacles = Obstacles(spheres_m=SPHERES, cylinders_m=CYLINDERS)
    box = SafeBox(BOX_MIN, BOX_MAX)              # not drawn: the polygon is the fence
    msg = markers.box_marker_array(box, 0.1, 'map', geofence=fence, obstacles=obstacles,
                                   radius_m=0.15)
    assert msg.markers[0].action == Marker.DELETEALL
    adds, _ = by_id(msg)
    assert {ns for ns, _ in adds} == {'geofence', 'sphere', 'cylinder', 'sphere_keep_out',
                                      'cylinder_keep_out'}
    verts = np.array(PENTAGON).reshape(5, 2)
    check_prism_edges(adds[('geofence', 0)], verts, 1.0, 5.0)
    # the volume: two triangles per side, fans for floor and ceiling, and
    # their area is exactly the prism's surface
    vol = adds[('geofence', 1)]
    assert vol.type == Marker.TRIANGLE_LIST and 0.0 < vol.color.a < 0.5
    tri = np.array([[q.x, q.y, q.z] for q in vol.points]).reshape(-1, 3, 3)
    assert len(tri) == 2 * 5 + 2 * 3
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]),
                                axis=1).sum()
    perimeter = np.linalg.norm(verts - np.roll(verts, -1, axis=0), axis=1).sum()
    assert area == pytest.approx(perimeter * 4.0 + 2.0 * polygon_area(verts))
    assert set(np.round(tri[:, :, 2].ravel(), 12)) == {1.0, 5.0}
    # the prism the centre is kept in: shrunk by margin plus radius
    inner = SafeSet(box, fence, None, radius_m=0.15, margin_m=0.1)
    check_prism_edges(adds[('geofence', 2)], inner.vertices_xy, 1.25, 4.75)
    assert polygon_area(inner.vertices_xy) < polygon_area(verts)
    for i, (cx, cy, cz, r) in enumerate(np.reshape(SPHERES, (-1, 4))):
        for ns, diameter in (('sphere', 2 * r), ('sphere_keep_out', 2 * (r + 0.15))):
            m = adds[(ns, i)]
            assert m.type == Marker.SPHERE
            p = m.pose.position
            assert (p.x, p.y, p.z) == (cx, cy, cz)
            assert (m.scale.x, m.scale.y, m.scale.z) == pytest.approx((diameter,) * 3)
    assert adds[('sphere', 0)].color.a > adds[('sphere_keep_out', 0)].color.a
    (cx, cy, r), = np.reshape(CYLINDERS, (-1, 3))
    for ns, diameter in (('cylinder', 2 * r), ('cylinder_keep_out', 2 * (r + 0.15))):
        m = adds[(ns, 0)]
        assert m.type == Marker.CYLINDER
        p, sc = m.pose.position, m.scale
        assert (p.x, p.y) == (cx, cy)
        # from the ground (landing takes the floor there) to the ceiling
        assert (p.z - sc.z / 2, p.z + sc.z / 2) == pytest.approx((0.2, 5.0))
        assert (sc.x, sc.y) == pytest.approx((diameter, diameter))
    assert len(adds) == 3 + 2 * 3
    for m in msg.markers:
        assert m.header.frame_id == 'map'
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (0, 0)
    # no size, no margin: no shrunk prism and no grown obstacles
    adds, _ = by_id(markers.box_marker_array(box, 0.0, 'map', geofence=fence,
                                             obstacles=obstacles))
    assert ('geofence', 2) not in adds and len(adds) == 2 + 3
    # the box fence: the pillars span its floor..ceiling (the ground is below)
    adds, _ = by_id(markers.box_marker_array(box, 0.0, geofence=Geofence(ground_z_m=0.0),
                                             obstacles=obstacles))
    m = adds[('cylinder', 0)]
    assert (m.pose.position.z - m.scale.z / 2, m.pose.position.z + m.scale.z / 2) == \
        pytest.approx((0.0, BOX_MAX[2]))
    check_edges(adds[(markers.BOX_NAMESPACE, markers.ID_BOX_EDGES)], BOX_MIN, BOX_MAX)


def test_the_node_draws_its_polygon_and_obstacles_and_redraws_on_a_change(ctx):
    filt = cbf_filter_node.make_node(context=ctx, parameter_overrides=FENCE + [
        Parameter('geofence.polygon_xy_m', value=PENTAGON),
        Parameter('geofence.z_min_m', value=1.0), Parameter('geofence.z_max_m', value=5.0),
        Parameter('obstacles.spheres_m', value=SPHERES),
        Parameter('status_marker_period_s', value=0.0)])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(filt)
    io = rclpy.create_node('fence_marker_listener', context=ctx)
    ex.add_node(io)
    try:
        got = []
        io.create_subscription(MarkerArray, markers.BOX_MARKER_TOPIC, got.append,
                               markers.BOX_MARKER_QOS)
        spin_until(ex, lambda: len(got) >= 1)
        adds, _ = by_id(got[0])
        check_prism_edges(adds[('geofence', 0)], np.reshape(PENTAGON, (5, 2)), 1.0, 5.0)
        assert sorted(k for k in adds if k[0] != 'geofence') == [('sphere', 0), ('sphere', 1)]

        # refused (not convex): nothing new; a pillar added: redrawn with it
        dent = [0.0, 0.0, 2.0, 0.0, 1.0, 0.5, 2.0, 2.0, 0.0, 2.0]
        assert not filt.set_parameters([Parameter('geofence.polygon_xy_m',
                                                  value=dent)])[0].successful
        spin_for(ex, 0.3)
        assert len(got) == 1
        assert filt.set_parameters([Parameter('obstacles.cylinders_m',
                                              value=CYLINDERS)])[0].successful
        spin_until(ex, lambda: len(got) >= 2)
        adds, _ = by_id(got[1])
        m = adds[('cylinder', 0)]
        assert (m.pose.position.z - m.scale.z / 2, m.pose.position.z + m.scale.z / 2) == \
            pytest.approx((0.0, 5.0))
        assert ('geofence', 0) in adds and ('sphere', 1) in adds

        # the polygon removed: the box (given) is the fence again
        assert filt.set_parameters([Parameter('geofence.polygon_xy_m',
                                              value=[])])[0].successful
        spin_until(ex, lambda: len(got) >= 3)
        adds, actions = by_id(got[2])
        assert actions[0] == Marker.DELETEALL
        assert not any(ns == 'geofence' for ns, _ in adds)
        check_edges(adds[(markers.BOX_NAMESPACE, markers.ID_BOX_EDGES)], BOX_MIN, BOX_MAX)
        assert filt._box_marker_count == 3
    finally:
        ex.shutdown()
        filt.destroy_node()
        io.destroy_node()
