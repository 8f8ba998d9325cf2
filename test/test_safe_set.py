"""
Fences beyond the box, obstacles, vehicle size, takeoff and landing.

The filter's rows for polygon edges, spheres and pillars are checked
against the ECBF family computed independently (numpy, from
:func:`flat_derivatives`), the observer's robust term against sampled
force errors, and closed-loop runs of the two scenarios on the rotor-level
vehicle against the set itself.
"""

import itertools

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import ecbf_coefficients, flat_derivatives, SafeBox
from quad_cbf_ros.core.filter.safe_set import FenceMode, Geofence, Obstacles, SafeSet
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.plant import Plant
from quad_cbf_ros.core.model.vehicle import VehicleParams
from quad_cbf_ros.core.scenarios.metrics import compute_metrics
from quad_cbf_ros.core.scenarios.scenario import load_scenario
from quad_cbf_ros.core.scenarios.simulation import on_ground, run_offline

PENTAGON = (0.0, -3.0, 3.0, -1.0, 2.0, 3.0, -2.0, 3.0, -3.0, -1.0)
SPHERE = (0.5, 0.5, 3.0, 0.6)
PILLAR = (-1.0, 0.0, 0.4)


@pytest.mark.parametrize('xy, what', [
    ((0, 0, 2, 0, 1, 1, 2, 2, 0, 2), 'convex'),                      # a dent
    ((0, 0, 2, 2, 2, 0, 0, 2), 'zero area'),                         # a bow tie
    ((0, 0, 1, 1, 2, 2), 'zero area'),                               # a line
    ((0, 0, 1, 0), 'at least 3 vertices'),
    ((0, 0, 1, 0, 1), 'multiple of 2'),
    ((0, 1, 0.588, -0.809, -0.951, 0.309, 0.951, 0.309, -0.588, -0.809),
     'self-intersecting'),                                           # a star
])
def test_a_bad_polygon_is_refused_naming_the_parameter(xy, what):
    with pytest.raises(ValueError) as err:
        Geofence(xy)
    assert str(err.value).startswith('geofence.polygon_xy_m:')
    assert what in str(err.value)
    assert '\n' not in str(err.value)


def test_bad_obstacles_and_radius_are_refused():
    with pytest.raises(ValueError, match=r'^obstacles.spheres_m: expected a radius > 0'):
        Obstacles(spheres_m=(0, 0, 0, -1.0))
    with pytest.raises(ValueError, match=r'^obstacles.cylinders_m: expected a multiple of 3'):
        Obstacles(cylinders_m=(0, 0))
    with pytest.raises(ValueError, match=r'^radius_m: expected a value >= 0'):
        VehicleParams(radius_m=-0.1)
    with pytest.raises(ValueError, match=r'^vehicle.radius_m: .* leaves nothing inside'):
        FilterConfig(geofence=Geofence(PENTAGON, 1.0, 6.0),
                     vehicle=VehicleParams(radius_m=2.6))
    with pytest.raises(ValueError, match=r'^flip_guard_tilt_deg: .*box fence alone'):
        FilterConfig(geofence=Geofence(PENTAGON), flip_guard_tilt_deg=30.0)


def test_either_orientation_gives_the_same_fence():
    a = SafeSet(SafeBox(), Geofence(PENTAGON))
    rev = np.array(PENTAGON).reshape(-1, 2)[::-1].reshape(-1)
    b = SafeSet(SafeBox(), Geofence(tuple(rev)))
    fa = sorted((tuple(np.round(n, 12)), round(d, 12)) for n, d in a.faces)
    fb = sorted((tuple(np.round(n, 12)), round(d, 12)) for n, d in b.faces)
    assert fa == fb


def test_the_radius_shrinks_the_fence_and_grows_the_obstacles():
    rng = np.random.default_rng(3)
    point = SafeSet(SafeBox(), Geofence(PENTAGON, 1.0, 6.0), Obstacles(SPHERE, PILLAR))
    ball = SafeSet(SafeBox(), Geofence(PENTAGON, 1.0, 6.0), Obstacles(SPHERE, PILLAR), 0.3)
    for p in rng.uniform([-3, -3, 0.5], [3, 3, 6.5], (300, 3)):
        assert np.allclose(ball.fence_margins(p), point.fence_margins(p) - 0.3, atol=1e-12)
        assert np.allclose(ball.obstacle_clearances(p), point.obstacle_clearances(p) - 0.3,
                           atol=1e-12)
    # the shrunk polygon's vertices are 0.3 m inside every edge or on one
    for v in ball.vertices_xy:
        margins = [d - (n[0] * v[0] + n[1] * v[1]) for n, d in point.faces[:-2]]
        assert min(margins) == pytest.approx(0.3, abs=1e-9)


def test_the_fence_violation_is_the_distance_to_the_prism():
    sset = SafeSet(SafeBox(), Geofence(PENTAGON, 1.0, 6.0))
    # a dense sample of the prism's boundary: the distance is the nearest
    verts = sset.vertices_xy
    s = np.linspace(0.0, 1.0, 400)
    rim = np.concatenate([verts[i] + s[:, None] * (verts[(i + 1) % len(verts)] - verts[i])
                          for i in range(len(verts))])
    rng = np.random.default_rng(4)
    for p in rng.uniform([-6, -6, 2], [6, 6, 5], (100, 3)):
        inside = sset.fence_margins(p).min() >= 0.0
        want = 0.0 if inside else np.min(np.linalg.norm(rim - p[0:2], axis=1))
        assert sset.fence_violation(p) == pytest.approx(want, abs=2e-2)


def _flight_states(rng, n):
    """Random near-hover states and commands inside the pentagon (13,), (4,)."""
    for _ in range(n):
        x = np.zeros(13)
        x[0:3] = rng.uniform([-2.0, -2.0, 1.5], [2.0, 2.0, 5.5])
        x[3:6] = rng.normal(0.0, 0.7, 3)
        q = rng.normal(0.0, 0.2, 4)
        q[3] += 1.0
        x[6:10] = q / np.linalg.norm(q)
        x[10:13] = rng.normal(0.0, 0.6, 3)
        yield x, np.array([rng.uniform(2.0, 35.0), *rng.normal(0.0, 0.8, 2), 0.0])


def _family(gains, h):
    """v_2, v_3, v_4 of the ECBF family of h (h, h', .., h'''')."""
    gam, _ = ecbf_coefficients(gains)
    return np.array([gam[k] @ h for k in (2, 3, 4)])


def _output_rows(cfg, filt, x, u, d=np.zeros(3)):
    """
    Every output's rows (orders 2-4) from the flat derivatives, by name.

    Force d (N, world) on the vehicle. An edge's rows are ``Gamma_k (n . X)``
    (at most ``Q_k d``), an obstacle's its family v_2..v_4 (at least 0).
    """
    veh = cfg.vehicle
    acc, jerk, snap = flat_derivatives(x, u, veh)
    acc = acc + d / veh.mass_kg
    r, v = x[0:3], x[3:6]
    out = {}
    for (n, _), name in zip(filt.safe_set.faces[:-2], filt.safe_set.face_names[:-2]):
        n = np.array(n)
        out[name] = _family(cfg.gains.p_xy, [n @ r, n @ v, n @ acc, n @ jerk, n @ snap])
    obstacles = [(np.array(c), rad, np.eye(3)) for c, rad in filt.safe_set.spheres]
    obstacles += [(np.array([*c, 0.0]), rad, np.diag([1.0, 1.0, 0.0]))
                  for c, rad in filt.safe_set.cylinders]
    for (c, rad, p), name in zip(obstacles, filt.safe_set.obstacle_names()):
        e, pv, pa = p @ (r - c), p @ v, p @ acc
        h = [e @ e - rad * rad, 2 * e @ pv, 2 * pv @ pv + 2 * e @ pa,
             6 * pv @ pa + 2 * e @ jerk, 6 * pa @ acc + 8 * pv @ jerk + 2 * e @ snap]
        out[name] = _family(cfg.gains.p_xy, h)
    return out


def test_the_rows_of_edges_spheres_and_pillars_are_their_ecbf_family():
    cfg = FilterConfig(geofence=Geofence(PENTAGON, 1.0, 6.0), obstacles=Obstacles(SPHERE, PILLAR),
                       disturbance_observer=False)
    filt = SafetyFilter(cfg)
    assert filt.n_rows == 9 + 3 * (5 + 2)
    rng = np.random.default_rng(11)
    worst = 0.0
    for x, u in _flight_states(rng, 200):
        res = filt.step(x, u)
        want = _output_rows(cfg, filt, x, res.command)
        for name, rows in want.items():
            i = filt.row_names.index(name)
            got = res._rows[i:i + 3]
            worst = max(worst, float(np.max(np.abs(got - rows) / (1.0 + np.abs(rows)))))
    assert worst < 1e-10


def test_the_robust_obstacle_rows_hold_for_every_force_within_the_bound():
    """A command meeting the rows meets them for every error inside the bound."""
    sc = load_scenario('obstacles')
    cfg = sc.filter_config
    filt = SafetyFilter(cfg)
    nominal = sc.nominal.build(sc.vehicle)
    plant = Plant(sc.vehicle, sc.actuator, 1.0 / sc.physics_rate_hz)
    x = sc.initial_state.to_array()
    rng = np.random.default_rng(12)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    checked = 0
    at_pillar = 0
    for k in range(1200):               # past the pillar
        res = filt.step(x, nominal(k * 0.005, x), k * 0.005)
        if k % 4 == 0 and res.guarantee:
            at_pillar += 'cylinder_0' in res.active_faces
            d_hat, bound = res.disturbance_n, res.disturbance_bound_n
            assert bound.min() > 0.0
            for delta in np.concatenate([corners, rng.uniform(-1, 1, (6, 3))]) * bound:
                true = _output_rows(cfg, filt, x, res.command, d_hat + delta)
                for name in filt.safe_set.obstacle_names():
                    i = filt.row_names.index(name)
                    assert np.all(true[name] - res._bounds[0][i:i + 3]
                                  >= -1e-9 * (1.0 + np.abs(true[name]))), name
            checked += 1
        x = plant.advance(x, res.command, sc.substeps)
    assert checked > 250
    assert at_pillar > 100          # the pillar's rows decided those commands


def test_a_rectangle_fence_filters_like_the_box():
    """The box is the prism with four axis-aligned edges: same answers."""
    box = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
    rect = Geofence((-1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, 1.0), 2.0, 6.0)
    a = SafetyFilter(FilterConfig(box=box, disturbance_observer=False))
    b = SafetyFilter(FilterConfig(geofence=rect, disturbance_observer=False))
    rng = np.random.default_rng(13)
    compared = 0
    for _ in range(400):
        x = np.zeros(13)
        x[0:3] = rng.uniform([-0.9, -0.9, 2.1], [0.9, 0.9, 5.9])
        x[3:6] = rng.normal(0.0, 0.5, 3)
        q = rng.normal(0.0, 0.1, 4)
        q[3] += 1.0
        x[6:10] = q / np.linalg.norm(q)
        u = np.array([rng.uniform(5.0, 30.0), *rng.normal(0.0, 0.5, 2), 0.0])
        ra, rb = a.step(x, u), b.step(x, u)
        if ra.guarantee and rb.guarantee:
            compared += 1
            assert np.allclose(ra.command, rb.command, atol=2e-5), (ra.command, rb.command)
            assert ra.status is rb.status or FilterStatus.PASS_THROUGH not in (
                ra.status, rb.status)
    assert compared > 150


def _scenario_run(name):
    sc = load_scenario(name)
    log = run_offline(sc)
    metrics = compute_metrics(log, sc.filter_config.box, 1.0 / sc.control_rate_hz,
                              safe_set=sc.safe_set(), ground_z_m=sc.plant.ground_z_m,
                              land_at_s=sc.land_at_s)
    return sc, log, metrics


def test_the_obstacle_course_stays_inside_and_clear_on_rotors():
    sc, log, m = _scenario_run('obstacles')
    assert sc.actuator == 'rotors' and sc.filter_config.input_model == 'rotors'
    assert m['max_violation_m'] == 0.0
    assert m['min_obstacle_clearance_m'] > 0.0
    assert m['relaxed_steps'] == 0 and m['fallback_steps'] == 0
    # the path leads through the pillar and the sphere and out of the fence:
    # the filter had to act, and the vehicle ends at the fence, not beyond
    sset = sc.safe_set()
    assert min(sset.fence_margins(log.state[-1, 0:3])) < 0.3
    veh = sc.vehicle
    assert max(veh.rotor_violation(u) for u in log.u_safe) <= 1e-6


def test_takeoff_climbs_into_the_fence_and_landing_touches_down_slowly():
    sc = load_scenario('takeoff_land')
    geo = sc.filter_config.geofence
    filt = SafetyFilter(sc.filter_config)
    nominal = sc.nominal.build(sc.vehicle)
    plant = Plant(sc.vehicle, sc.actuator, 1.0 / sc.physics_rate_hz)
    x = sc.initial_state.to_array()
    floor = filt.safe_set.z_range[0]
    modes = []
    heights = []
    for k in range(sc.steps):
        t = k / sc.control_rate_hz
        if t >= sc.land_at_s and filt.fence_mode != FenceMode.LANDING:
            filt.set_landing(True)
        res = filt.step(x, nominal(t, x), t)
        modes.append(res.fence_mode)
        heights.append(x[2])
        assert res.rotor_violation_n <= 1e-6
        x = plant.advance(x, res.command, sc.substeps)
        if x[2] < sc.plant.ground_z_m:
            descent = -x[5]
            x = on_ground(x, sc.plant.ground_z_m)
            if res.fence_mode == FenceMode.LANDING:
                # the last descent speed before the ground stops it
                assert descent <= geo.touchdown_speed_mps + 0.05
    modes = np.array(modes)
    heights = np.array(heights)
    assert modes[0] == FenceMode.TAKEOFF
    entered = int(np.argmax(modes == FenceMode.FENCED))
    assert entered > 0 and heights[entered] >= floor
    landing = int(np.argmax(modes == FenceMode.LANDING))
    assert np.all(modes[entered:landing] == FenceMode.FENCED)
    # the floor holds while it is in force (the tracker asks to go below it)
    assert heights[entered:landing].min() >= floor - 1e-3
    assert heights[entered:].max() <= filt.safe_set.z_range[1] + 1e-3
    assert heights[-1] == pytest.approx(sc.plant.ground_z_m)


def test_landing_needs_a_ground_below_the_floor():
    filt = SafetyFilter(FilterConfig(geofence=Geofence(ground_z_m=2.5)))
    with pytest.raises(ValueError, match=r'^geofence.ground_z_m: expected a ground below'):
        filt.set_landing(True)
    assert filt.fence_mode == FenceMode.TAKEOFF       # undecided until the first step
