"""
The inter-vehicle barrier of the core (:mod:`quad_cbf_ros.core.filter.neighbors`).

The rows are checked against the ECBF family of ``h = |r_i - r_j|^2 - D^2``
computed independently from both vehicles' flat derivatives: shared, the
two filters' rows add up to the family less ``6 |alpha_i - alpha_j|^2``;
with full responsibility one filter's rows are the family itself. Then
closed-loop flights of two rotor-level vehicles head on and crossing.
"""

import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import ecbf_coefficients, flat_derivatives, SafeBox
from quad_cbf_ros.core.filter.neighbors import neighbor_state, Neighbors, NeighborState
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.plant import Plant
from quad_cbf_ros.core.scenarios.controllers import PDTracker, WaypointReference

BOX = SafeBox((-6.0, -6.0, 0.0), (6.0, 6.0, 6.0))
D = 1.0


def _config(share=0.5, count=1, observer=False, timeout_s=0.5):
    return FilterConfig(box=BOX, disturbance_observer=observer,
                        neighbors=Neighbors(count=count, separation_m=D, share=share,
                                            timeout_s=timeout_s))


def _pairs(rng, n):
    """Two vehicles 1.2-3 m apart, tilted, moving, with commands."""
    for _ in range(n):
        xs = []
        for _ in range(2):
            x = np.zeros(13)
            x[3:6] = rng.normal(0.0, 1.0, 3)
            q = rng.normal(0.0, 0.2, 4)
            q[3] += 1.0
            x[6:10] = q / np.linalg.norm(q)
            x[10:13] = rng.normal(0.0, 0.6, 3)
            xs.append(x)
        xs[0][0:3] = rng.uniform([-2.0, -2.0, 2.0], [2.0, 2.0, 4.0])
        d = rng.normal(0.0, 1.0, 3)
        xs[1][0:3] = xs[0][0:3] + d / np.linalg.norm(d) * rng.uniform(1.2, 3.0)
        us = [np.array([rng.uniform(5.0, 30.0), *rng.normal(0.0, 0.8, 2), 0.0])
              for _ in range(2)]
        yield xs, us


def _family(gains, h):
    gam, _ = ecbf_coefficients(gains)
    return np.array([gam[k] @ h for k in (2, 3, 4)])


def _pair_family(cfg, xi, ui, xj, uj, quad=True):
    """v_2..v_4 of |r_i - r_j|^2 - D^2 (less 6 |alpha_i - alpha_j|^2 if not quad)."""
    veh = cfg.vehicle
    ai, ji, si = flat_derivatives(xi, ui, veh)
    aj, jj, sj = flat_derivatives(xj, uj, veh)
    e, w, a, j, s = xi[0:3] - xj[0:3], xi[3:6] - xj[3:6], ai - aj, ji - jj, si - sj
    h = [e @ e - D * D, 2 * e @ w, 2 * w @ w + 2 * e @ a, 6 * w @ a + 2 * e @ j,
         6 * a @ a * quad + 8 * w @ j + 2 * e @ s]
    return _family(cfg.gains.p_xy, h)


def _rows(filt, res):
    i = filt.row_names.index('neighbor_0')
    return res._rows[i:i + 3]


def test_shared_rows_add_up_to_the_pairs_ecbf_family():
    """Each filter's half, at its own command: their sum is v_k less the square."""
    cfg = _config()
    fi, fj = SafetyFilter(cfg), SafetyFilter(cfg)
    rng = np.random.default_rng(21)
    worst = 0.0
    for (xi, xj), (ui, uj) in _pairs(rng, 200):
        ri = fi.step(xi, ui, neighbors=[neighbor_state(xj)])
        rj = fj.step(xj, uj, neighbors=[neighbor_state(xi)])
        want = _pair_family(cfg, xi, ri.command, xj, rj.command, quad=False)
        got = _rows(fi, ri) + _rows(fj, rj)
        worst = max(worst, float(np.max(np.abs(got - want) / (1.0 + np.abs(want)))))
        assert ri.neighbor_status == rj.neighbor_status == ('fresh',)
    assert worst < 1e-10


def test_full_responsibility_rows_are_the_family_with_the_neighbors_motion():
    """With share 1 one filter's rows are v_2..v_4 with the neighbour's own command."""
    cfg = _config(share=1.0)
    filt = SafetyFilter(cfg)
    rng = np.random.default_rng(22)
    worst = 0.0
    for (xi, xj), (ui, uj) in _pairs(rng, 200):
        res = filt.step(xi, ui, neighbors=[neighbor_state(xj, uj, cfg.vehicle)])
        want = _pair_family(cfg, xi, res.command, xj, uj)
        worst = max(worst, float(np.max(np.abs(_rows(filt, res) - want)
                                        / (1.0 + np.abs(want)))))
    assert worst < 1e-10


def test_a_stale_neighbor_is_a_ball_growing_at_its_last_speed():
    cfg = _config(timeout_s=0.2)
    filt = SafetyFilter(cfg)
    rng = np.random.default_rng(23)
    for (xi, xj), (ui, _) in _pairs(rng, 50):
        age = rng.uniform(0.21, 1.0)
        res = filt.step(xi, ui, neighbors=[NeighborState(xj[0:3], xj[3:6], age)])
        assert res.neighbor_status == ('stale',)
        s = float(np.linalg.norm(xj[3:6]))
        rad = D + s * age
        acc, jerk, snap = flat_derivatives(xi, res.command, cfg.vehicle)
        e, v = xi[0:3] - xj[0:3], xi[3:6]
        h = [e @ e - rad * rad, 2 * e @ v - 2 * rad * s, 2 * v @ v + 2 * e @ acc - 2 * s * s,
             6 * v @ acc + 2 * e @ jerk, 6 * acc @ acc + 8 * v @ jerk + 2 * e @ snap]
        want = _family(cfg.gains.p_xy, h)
        assert np.allclose(_rows(filt, res), want, rtol=1e-10, atol=1e-9)
        assert res.state_barriers[-1][0] == pytest.approx(h[0], rel=1e-12)


def test_an_unknown_neighbor_is_reported_and_leaves_the_box_filter():
    """No state: its rows are open (the command is the box filter's), status 'unknown'."""
    with_nb = SafetyFilter(_config())
    plain = SafetyFilter(FilterConfig(box=BOX, disturbance_observer=False))
    rng = np.random.default_rng(24)
    for (xi, _), (ui, _) in _pairs(rng, 100):
        a = with_nb.step(xi, ui, neighbors=[None])
        b = plain.step(xi, ui)
        assert a.neighbor_status == ('unknown',)
        assert np.array_equal(a.command, b.command)
        assert a.status is b.status
        assert 'neighbor_0' not in a.active_faces
        assert len(a.state_barriers) == len(b.state_barriers)


def test_bad_neighbor_configuration_and_states_are_refused():
    with pytest.raises(ValueError, match=r'^neighbors.count: expected an integer >= 0'):
        Neighbors(count=-1)
    with pytest.raises(ValueError, match=r'^separation_m: expected a value > 0'):
        Neighbors(count=1, separation_m=0.0)
    with pytest.raises(ValueError, match=r'^neighbors.share: expected a value in \(0, 1\]'):
        Neighbors(count=1, share=1.5)
    with pytest.raises(ValueError, match=r'^position_m'):
        NeighborState((0.0, float('nan'), 0.0), (0.0, 0.0, 0.0))
    filt = SafetyFilter(_config(count=2))
    x = np.zeros(13)
    x[2], x[9] = 3.0, 1.0
    with pytest.raises(ValueError, match='expected 2 neighbour states, got 1'):
        filt.step(x, filt.hover_command(), neighbors=[None])
    with pytest.raises(ValueError, match='no neighbours configured'):
        SafetyFilter(FilterConfig(box=BOX)).step(x, filt.hover_command(),
                                                 neighbors=[None])


def _line(a, b, duration_s):
    """Return the path from a to b (3 each, m) in duration_s at constant speed, then hold."""
    return WaypointReference((*a, *b), float(np.linalg.norm(np.subtract(b, a))) / duration_s)


def _fly(refs, cfgs, steps=900, filtered=(True, True)):
    """Fly two rotor-level vehicles at 100 Hz; return the least distance and statuses."""
    filters = [SafetyFilter(c) for c in cfgs]
    ctl = [PDTracker(r) for r in refs]
    plants = [Plant(c.vehicle, 'rotors', 0.001) for c in cfgs]
    xs = []
    for r in refs:
        x = np.zeros(13)
        x[0:3] = r(0.0)[0]
        x[9] = 1.0
        xs.append(x)
    least, statuses = np.inf, []
    for k in range(steps):
        t = 0.01 * k
        cmds = []
        for i in range(2):
            u0 = ctl[i](t, xs[i])
            if filtered[i]:
                res = filters[i].step(xs[i], u0, t, neighbors=[neighbor_state(xs[1 - i])])
                statuses.append(res.status)
                assert filters[i].safe_set.violation(xs[i][0:3]) <= 0.0
                u0 = res.command
            cmds.append(u0)
        xs = [plants[i].advance(xs[i], cmds[i], 10) for i in range(2)]
        least = min(least, float(np.linalg.norm(xs[0][0:3] - xs[1][0:3])))
    return least, statuses, xs


HEAD_ON = [_line((-4.0, 0.05, 3.0), (4.0, 0.05, 3.0), 6.0),
           _line((4.0, -0.05, 3.0), (-4.0, -0.05, 3.0), 6.0)]
CROSSING = [_line((-4.0, 0.0, 3.0), (4.0, 0.0, 3.0), 5.0),
            _line((0.0, -4.0, 3.1), (0.0, 4.0, 3.1), 5.0)]


@pytest.mark.parametrize('refs', [HEAD_ON, CROSSING], ids=['head_on', 'crossing'])
def test_two_filtered_vehicles_keep_their_distance(refs):
    cfg = _config(observer=True)
    least, statuses, xs = _fly(refs, [cfg, cfg])
    assert least >= D - 1e-3
    assert all(s in (FilterStatus.PASS_THROUGH, FilterStatus.ACTIVE) for s in statuses)
    for x, r in zip(xs, refs):          # both got past each other to their goals
        assert np.linalg.norm(x[0:3] - r.waypoints_m[3:6]) < 0.5
    # the control: the same paths without the barrier come closer than D
    plain = FilterConfig(box=BOX, disturbance_observer=True)
    least_plain = _fly(refs, [plain, plain], steps=600,
                       filtered=(False, False))[0]
    assert least_plain < D


def test_one_filtered_vehicle_keeps_away_from_a_constant_velocity_neighbor():
    """With share 1, keep away from a vehicle flying its line unfiltered (as assumed)."""
    cfg = _config(share=1.0, observer=True)
    least, statuses, _ = _fly(HEAD_ON, [cfg, cfg], filtered=(True, False))
    assert least >= D - 1e-3
    assert sum(s is FilterStatus.ACTIVE for s in statuses) > 10
