"""The fence trials of the falsification campaign (bench/falsification/fence.py)."""

import json
import math
import os
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.safe_set import Geofence, Obstacles, SafeSet
from quad_cbf_ros.core.model.vehicle import IF750A

BENCH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                     'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

from falsification import fence, oracle, trial  # noqa: E402, I100
from falsification.draws import draw_vehicle  # noqa: E402
import falsify  # noqa: E402

#: a square-ish pentagon fence 10 m across, floor 0 m, ceiling 10 m
GEOFENCE = Geofence(polygon_xy_m=(-5.0, -5.0, 5.0, -5.0, 6.0, 0.0, 5.0, 5.0, -5.0, 5.0),
                    z_min_m=0.0, z_max_m=10.0, ground_z_m=-1.0)
#: a pillar of 1 m radius on the z axis
PILLAR = Obstacles(cylinders_m=(0.0, 0.0, 1.0))
SPEED_MPS = 3.0
GAP_M = 0.1


def test_drawn_fences_and_obstacles_are_valid():
    """Every drawn polygon is a Geofence's, every obstacle inside the shrunk fence."""
    rng = np.random.default_rng(17)
    for _ in range(200):
        vehicle = draw_vehicle(rng)
        geo, obs, radius = fence.draw_fence_setup(rng, vehicle)
        assert 0.0 <= radius <= 0.5
        k = len(geo.polygon_xy_m) // 2
        assert 4 <= k <= 8
        Geofence(polygon_xy_m=geo.polygon_xy_m, z_min_m=geo.z_min_m,
                 z_max_m=geo.z_max_m)          # accepted again, as given
        assert geo.ground_z_m < geo.z_min_m
        assert len(obs) <= 4
        sset = SafeSet(None, geo, obs, radius)
        verts = sset.vertices_xy
        zmin, zmax = sset.z_range
        for c, _ in sset.spheres:
            assert fence.inside_polygon(verts, c[0:2])
            assert zmin <= c[2] <= zmax
        for c, _ in sset.cylinders:
            assert fence.inside_polygon(verts, c)


def test_fence_trials_start_inside_and_clear():
    """The start lies in the set, clear of every obstacle, in C_0..C_4 of the probe."""
    seen_obstacles = 0
    for i in range(3):
        tr = trial.build_trial(falsify.trial_seed(5, i), 2.0, kind='fence')
        sset = tr['safe_set']
        x0 = tr['x0']
        assert tr['kind'] == 'fence' and tr['vehicle'].radius_m == tr['radius_m']
        assert sset.violation(x0[0:3]) == 0.0
        assert np.all(sset.fence_margins(x0[0:3]) >= 0.0)
        clear = sset.obstacle_clearances(x0[0:3])
        assert np.all(clear > 0.0)
        seen_obstacles += clear.size
        probe = fence.probe_filter(tr['gains'], tr['vehicle'], tr['geofence'],
                                   tr['obstacles'], 'rotors')
        res = probe.step(x0, [tr['vehicle'].hover_thrust_n, 0.0, 0.0, 0.0])
        assert res.in_safe_set
    assert seen_obstacles >= 1


def test_set_meter_is_safe_set_violation():
    """The trial's fast measure is SafeSet.violation exactly, inside and out."""
    sset = SafeSet(None, GEOFENCE, Obstacles(spheres_m=(3.0, 3.0, 5.0, 0.8),
                                             cylinders_m=(0.0, 0.0, 1.0)), 0.3)
    meter = fence.SetMeter(sset)
    rng = np.random.default_rng(3)
    for r in rng.uniform(-8.0, 12.0, (2000, 3)):
        viol, f_viol, pen, _ = meter.measure(r)
        assert viol == sset.violation(r)
        assert f_viol == sset.fence_violation(r)
        assert pen == max(0.0, -float(sset.obstacle_clearances(r).min()))


def test_command_line_runs_fence_trials_with_the_box_keys(tmp_path):
    box, fen = tmp_path / 'box.json', tmp_path / 'fence.json'
    args = ['--trials', '2', '--seed', '3', '--workers', '1',
            '--duration-s', '0.3']
    assert falsify.main(args + ['--json', str(box)]) == 0
    assert falsify.main(args + ['--kind', 'fence', '--json', str(fen)]) == 0
    b, f = json.loads(box.read_text()), json.loads(fen.read_text())
    assert set(f['summary']) == set(b['summary']) | {'fence'}
    assert f['summary']['nominal_kinds'] == ['fence']
    assert f['summary']['by_kind']['fence']['trials'] == 2
    extra = {'geofence', 'obstacles', 'radius_m', 'fence_nominal',
             'fence_violation_m', 'obstacle_penetration_m',
             'relaxed_after_startup_steps', 'startup_relaxed_only'}
    for rec in f['trials']:
        assert set(rec) == set(b['trials'][0]) | extra
        assert rec['kind'] == 'fence'
        assert rec['max_violation_m'] >= max(rec['fence_violation_m'],
                                             rec['obstacle_penetration_m'])


#: a fence trial that leaves its set (of `bench/falsify.py --trials 200 --seed 1
#: --kind fence`: 0.626 m out, piecewise nominal)
LOSING_SEED = 7635753072424172


def test_trial_violation_is_the_safe_set_violation_of_its_worst_state():
    rec = trial.run_trial(LOSING_SEED, kind='fence', trace=True, limit=False)
    sset = fence.measure_set(Geofence(**rec['geofence']),
                             Obstacles(**rec['obstacles']), rec['radius_m'])
    viol = [(sset.violation(row[6][0:3]), row[0]) for row in rec['trace']]
    worst, t_worst = max(viol)
    assert worst > trial.VIOLATION_THRESHOLD_M
    assert rec['max_violation_m'] == worst
    assert math.isclose(rec['max_violation_t_s'], t_worst, abs_tol=1e-9)
    assert rec['fence_violation_m'] == max(sset.fence_violation(row[6][0:3])
                                           for row in rec['trace'])


def _pillar_limit(x0):
    sset = fence.measure_set(GEOFENCE, PILLAR, 0.0)
    # iterations, not the wall time, bound the solve: the same on a busy machine
    res = oracle.physical_limit(IF750A, sset.box, x0, duration_s=4.0,
                                safe_set=sset, max_wall_s=600.0)
    return sset, res


def test_oracle_saves_a_slow_start_near_a_pillar():
    """Level at 1.5 m/s toward a pillar 2 m away: an optimal flight stays clear."""
    x0 = np.array([-3.0, 0.2, 5.0, SPEED_MPS / 2, 0.0, 0.0,
                   0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    sset, res = _pillar_limit(x0)
    assert res.status == 'viable', res
    assert res.limit_m <= oracle.VIABLE_M
    spi = int(round(res.interval_s / oracle.PHYSICS_DT_S))
    positions, _ = oracle.resimulate(IF750A, x0, res.commands, spi, 4000)
    assert max(sset.violation(r) for r in positions) == pytest.approx(
        res.limit_m, abs=1e-12)


def test_oracle_cannot_save_an_inverted_vehicle_at_a_pillar():
    """
    Upside down at 3 m/s, 0.1 m from the pillar's surface, heading at its axis.

    Even turned at once, braking along the line of approach takes
    ``v^2 / (2 * 4 f_max / m)`` = 0.173 m (IF750A) of the 0.1 m; it must
    flip first, and swerving round the pillar (1 m radius) cannot make up
    for that: the limit is an excursion, well short of the axis.
    """
    x0 = np.array([-1.0 - GAP_M, 0.0, 5.0, SPEED_MPS, 0.0, 0.0,
                   1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    sset, res = _pillar_limit(x0)
    assert res.status == 'excursion', res
    assert 0.05 <= res.limit_m <= 1.0
    assert res.mismatch_m <= 0.01
    spi = int(round(res.interval_s / oracle.PHYSICS_DT_S))
    positions, _ = oracle.resimulate(IF750A, x0, res.commands, spi, 4000)
    assert max(sset.violation(r) for r in positions) == pytest.approx(
        res.limit_m, abs=1e-12)
    assert sset.fence_violation(positions[-1]) == 0.0
