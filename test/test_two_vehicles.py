"""
Issue 18: two vehicles in one fence keep their distance (``two_vehicles``).

Offline: both rotor-level IF750A inside the fence and their centres at
least D apart at every tick with the inter-vehicle barrier; without it
(the control) the same nominal paths come closer than D. Through the ROS
graph: one short run (one quad_sim flying both, each vehicle's cbf_filter
and pd_tracker in /quad1 and /quad2), whose bag holds both namespaces'
odometry, and the separation measured from the bag.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.scenarios.metrics import (compute_metrics, separation_metrics,
                                                 separations)
from quad_cbf_ros.core.scenarios.scenario import (BUILTIN_SCENARIOS, load_scenario,
                                                  scenario_from_dict)
from quad_cbf_ros.core.scenarios.simulation import run_offline, run_offline_fleet
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: tolerances of the brief: offline 1 mm, through the graph 1 cm
OFFLINE_TOL_M = 1e-3
ROS_TOL_M = 1e-2


@pytest.fixture(scope='module')
def scenario():
    return load_scenario('two_vehicles')


@pytest.fixture(scope='module')
def flown(scenario):
    return run_offline_fleet(scenario)


@pytest.fixture(scope='module')
def control(scenario):
    return run_offline_fleet(scenario.without_neighbors())


def test_the_scenario_has_two_rotor_vehicles_and_a_separation(scenario):
    assert 'two_vehicles' in BUILTIN_SCENARIOS
    assert [v.name for v in scenario.vehicles] == ['quad1', 'quad2']
    assert scenario.actuator == 'rotors'
    assert scenario.filter_config.input_model == 'rotors'
    assert scenario.filter_config.neighbors.count == 1
    assert scenario.separation_m == 1.0
    assert scenario.safe_set().is_polygon
    # vehicle 1's start and nominal are the scenario's own
    assert scenario.initial_state == scenario.vehicles[0].initial_state
    one = scenario.single(1)
    assert one.vehicles == () and one.initial_state == scenario.vehicles[1].initial_state
    # a single-vehicle scenario has no vehicles and no neighbour rows
    for name in ('spiral', 'obstacles', 'takeoff_land'):
        sc = load_scenario(name)
        assert sc.vehicles == () and sc.filter_config.neighbors.count == 0
        assert sc.separation_m is None


def test_offline_both_inside_and_apart_at_every_tick(scenario, flown):
    assert set(flown) == {'quad1', 'quad2'}
    dt = 1.0 / scenario.control_rate_hz
    for name, log in flown.items():
        assert len(log) == scenario.steps
        m = compute_metrics(log, scenario.filter_config.box, dt, safe_set=scenario.safe_set())
        assert m['max_violation_m'] == 0.0, name
        assert m['relaxed_steps'] == 0 and m['fallback_steps'] == 0, name
    t, pairs, d = separations(flown)
    assert pairs == [('quad1', 'quad2')] and len(t) == scenario.steps
    assert d.min() >= scenario.separation_m - OFFLINE_TOL_M
    m = separation_metrics(flown, scenario.separation_m)
    assert m['separation_violation_m'] <= OFFLINE_TOL_M
    assert m['min_separation_m'] == pytest.approx(d.min())
    # both really went somewhere: the head-on swap and the crossing
    for name, log in flown.items():
        assert np.linalg.norm(log.state[-1, 0:3] - log.state[0, 0:3]) > 2.0, name


def test_without_the_barrier_the_same_paths_come_closer_than_d(scenario, control):
    m = separation_metrics(control, scenario.separation_m)
    assert m['min_separation_m'] < scenario.separation_m - 0.5
    t, _, d = separations(control)
    # both encounters: the head-on (about 3 s) and the crossing (about 11.4 s)
    assert d[t < 6.0].min() < scenario.separation_m
    assert d[(t > 9.0) & (t < 14.0)].min() < scenario.separation_m


def test_each_filter_reports_its_neighbour_fresh(scenario):
    from quad_cbf_ros.core.filter.neighbors import neighbor_state
    from quad_cbf_ros.core.filter.safety_filter import SafetyFilter
    filt = SafetyFilter(scenario.filter_config)
    x1, x2 = (v.initial_state.to_array() for v in scenario.vehicles)
    res = filt.step(x1, [14.715, 0.0, 0.0, 0.0], t_s=0.0,
                    neighbors=[neighbor_state(x2, None, None, age_s=0.0)])
    assert res.neighbor_status == ('fresh',)


def test_one_vehicle_loops_refuse_a_fleet_and_back(scenario):
    with pytest.raises(ValueError, match='run_offline_fleet'):
        run_offline(scenario)
    with pytest.raises(ValueError, match='run_offline'):
        run_offline_fleet(load_scenario('obstacles'))


def _two_vehicles_dict():
    with open(os.path.join(ROOT, 'config', 'two_vehicles.yaml'), encoding='utf-8') as fh:
        return yaml.safe_load(fh)


@pytest.mark.parametrize('change, message', [
    (lambda s: s['vehicles'][1].update(name='quad1'), 'distinct'),
    (lambda s: s['vehicles'].pop(), 'at least two'),
    (lambda s: s['vehicles'][0].pop('name'), r'vehicles\[0\]\.name'),
    (lambda s: s['vehicles'][1]['nominal'].update(type='lqr'),
     r'vehicles\[1\]\.nominal\.type'),
    (lambda s: s.update(initial_state={'position_m': [0, 0, 3]}), 'not beside'),
    (lambda s: s['filter']['neighbors'].update(count=2), 'neighbors.count'),
    (lambda s: s['filter']['neighbors'].update(separation=1.0),
     r'filter\.neighbors: unknown'),
    (lambda s: s['filter']['neighbors'].update(share=1.5), 'neighbors.share'),
])
def test_bad_fleet_scenarios_are_refused_with_the_field(change, message):
    data = _two_vehicles_dict()
    change(data['scenario'])
    with pytest.raises(ValueError, match=message):
        scenario_from_dict(data)


def test_offline_cli_writes_both_vehicles_and_the_separation(tmp_path):
    out = str(tmp_path / 'tv')
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.run([sys.executable, '-m', 'quad_cbf_ros.run', '--quiet',
                           '--scenario', 'two_vehicles', '--backend', 'offline',
                           '--duration', '5', '--out', out],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with open(os.path.join(out, 'metrics.json'), encoding='utf-8') as fh:
        m = json.load(fh)
    assert set(m['vehicles']) == {'quad1', 'quad2'}
    assert m['steps'] == 2 * 1000 and m['vehicle_model'] == 'rotors'
    assert m['min_separation_m'] >= 1.0 - OFFLINE_TOL_M
    assert m['separation_violation_m'] == 0.0
    assert 0.0 <= m['closest_approach_s'] < 5.0
    for name in ('quad1', 'quad2'):
        assert os.path.isfile(os.path.join(out, name, 'log.csv'))
        assert os.path.isfile(os.path.join(out, name, 'top_view.png'))
    for fig in ('fleet_top_view.png', 'separation.png'):
        assert os.path.getsize(os.path.join(out, fig)) > 10000
    assert 'min separation' in proc.stdout


@pytest.mark.slow
def test_ros_run_records_both_namespaces_and_keeps_the_separation(tmp_path, scenario):
    """Six seconds through the graph (the head-on encounter), well under a minute."""
    pytest.importorskip('rclpy')
    pytest.importorskip('pybullet')
    from quad_cbf_ros.bag import read_bag
    from quad_cbf_ros.core.scenarios.runlog import RunLog
    from quad_cbf_ros.nodes.common import odometry_to_state
    from quad_cbf_ros.orchestrator import run_ros
    sc = scenario.with_overrides(duration_s=6.0)
    out = str(tmp_path / 'ros')
    logs, wall, extra = run_ros(sc, out, startup_timeout_s=60.0, stall_timeout_s=30.0)
    assert extra['neighbors_enforced'] is True
    assert extra['lockstep_misses'] == 0
    assert extra['bag_complete'] is True
    assert extra['incomplete_rows'] == {'quad1': 0, 'quad2': 0}
    for ns in ('/quad1', '/quad2'):
        for topic in ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status'):
            assert extra['bag_counts'][f'{ns}/{topic}'] == 1200, (ns, topic)
    assert extra['bag_counts']['/clock'] == 1200
    # the separation from the bag alone
    odom = {'/quad1/odom': {}, '/quad2/odom': {}}
    for topic, t, msg in read_bag(os.path.join(out, 'bag'), topics=list(odom)):
        odom[topic][t] = odometry_to_state(msg)
    logs_from_bag = {}
    for topic, rows in odom.items():
        stamps = sorted(rows)
        n = len(stamps)
        logs_from_bag[topic] = RunLog(np.array(stamps) * 1e-9,
                                      np.array([rows[s] for s in stamps]),
                                      np.zeros((n, 4)), np.zeros((n, 4)), np.zeros(n),
                                      np.array(['?'] * n, dtype=object), np.zeros(n))
    m = separation_metrics(logs_from_bag, sc.separation_m)
    assert m['separation_ticks'] == 1200
    assert m['min_separation_m'] >= sc.separation_m - ROS_TOL_M
    # the run's own logs say the same
    assert separation_metrics(logs, sc.separation_m)['min_separation_m'] == \
        pytest.approx(m['min_separation_m'], abs=1e-9)
    for name, log in logs.items():
        assert set(log.status) <= {'pass_through', 'active'}, name


@pytest.mark.parametrize('changes, needle', [
    ({'bodies': ['quad1', 'quad1']}, 'bodies'),
    ({'bodies': ['quad1', '']}, 'bodies'),
    ({'bodies': []}, 'bodies'),
    ({'bodies': ['quad1', 'quad2']}, 'initial_state.position_m'),   # 3 values, not 6
])
def test_the_simulator_refuses_bad_bodies(changes, needle):
    from quad_cbf_ros.nodes import quad_sim_node
    from quad_cbf_ros.nodes.common import ParameterError
    values = {k: v for k, (v, _) in quad_sim_node.PARAMETERS.items()}
    values.update(changes)
    with pytest.raises(ParameterError, match=needle):
        quad_sim_node.settings_from_parameters(values)


def test_the_simulator_flies_one_body_per_vehicle_from_the_fleet_parameters(scenario):
    from quad_cbf_ros.nodes import quad_sim_node
    from quad_cbf_ros.orchestrator import fleet_parameters, neighbor_parameters
    per, sim = fleet_parameters(scenario)
    assert set(per) == {'quad1', 'quad2'}
    assert set(per['quad1']) == {'cbf_filter', 'pd_tracker'}
    assert sim['bodies'] == ['quad1', 'quad2']
    values = {k: v for k, (v, _) in quad_sim_node.PARAMETERS.items()}
    values.update({k: v for k, v in sim.items() if k in values})
    s = quad_sim_node.settings_from_parameters(values)
    assert [st.position_m for st in s['states']] == \
        [v.initial_state.position_m for v in scenario.vehicles]
    nb = neighbor_parameters(scenario, 'quad1')
    assert nb['neighbors.odom_topics'] == ['/quad2/odom']
    assert nb['neighbors.wrench_topics'] == ['/quad2/wrench_safe']
    assert nb['neighbors.separation_m'] == 1.0
    assert per['quad2']['pd_tracker']['path.waypoints_m'] == \
        list(scenario.vehicles[1].nominal.path.waypoints_m)
