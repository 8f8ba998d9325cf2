"""Multi-process runs of the ROS graph through quad_cbf_run (lockstep)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip('rclpy')
pytest.importorskip('pybullet')

from quad_cbf_ros.core.scenarios.metrics import compute_metrics  # noqa: E402, I100
from quad_cbf_ros.core.scenarios.runlog import CSV_HEADER, RunLog  # noqa: E402, I100
from quad_cbf_ros.core.scenarios.scenario import load_scenario  # noqa: E402
from quad_cbf_ros.core.scenarios.simulation import run_offline  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow


def run_cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.run([sys.executable, '-m', 'quad_cbf_ros.run', '--quiet', *args],
                          env=env, capture_output=True, text=True, timeout=timeout)
    return proc


def load(out):
    with open(os.path.join(out, 'metrics.json'), encoding='utf-8') as fh:
        return json.load(fh)


@pytest.fixture(scope='module')
def short_runs(tmp_path_factory):
    outs = []
    for i in range(2):
        out = str(tmp_path_factory.mktemp(f'lockstep{i}'))
        proc = run_cli('--scenario', 'spiral', '--duration', '8', '--out', out,
                       '--no-plots')
        assert proc.returncode == 0, proc.stdout + proc.stderr
        outs.append(out)
    return outs


def test_lockstep_spiral_runs_through_the_graph(short_runs):
    out = short_runs[0]
    with open(os.path.join(out, 'log.csv'), encoding='utf-8') as fh:
        assert fh.readline().strip().split(',') == CSV_HEADER
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    m = load(out)
    assert len(log) == 8 * 200 == m['steps']
    assert np.allclose(np.diff(log.t), 0.005)
    assert m['backend'] == 'ros'
    assert m['max_violation_m'] == 0.0
    assert m['lockstep_misses'] == 0
    assert m['incomplete_rows'] == 0
    assert m['bag_complete'] is True
    for name in ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status', 'clock'):
        topic = '/' + name
        assert m['bag_counts'][topic] == m['published_counts'][topic] == 1600
    assert all(code == 0 for code in m['node_exit_codes'].values())
    assert set(log.status) <= {'pass_through', 'active'}


def test_the_bag_is_in_simulation_time(short_runs):
    """Log times are the /clock in force: each tick's messages at its stamp."""
    from quad_cbf_ros.bag import bag_info, read_bag
    path = os.path.join(short_runs[0], 'bag')
    ticks = {'/odom', '/wrench_nominal', '/wrench_safe', '/cbf_status'}
    log_times, clocks, counts = [], [], {}
    for topic, t, msg in read_bag(path):
        log_times.append(t)
        counts[topic] = counts.get(topic, 0) + 1
        if topic == '/clock':
            clocks.append(t)
            assert t == msg.clock.sec * 10**9 + msg.clock.nanosec
        elif topic in ticks:
            assert t == msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec, topic
        elif topic == '/safe_box_markers':          # latched at start-up, before /clock
            assert t == 0
        else:                                       # /diagnostics: some tick's time
            assert topic == '/diagnostics' and t % 5_000_000 == 0 and t <= 7_995_000_000
    assert counts == {'/odom': 1600, '/wrench_nominal': 1600, '/wrench_safe': 1600,
                      '/cbf_status': 1600, '/clock': 1600, '/safe_box_markers': 1,
                      '/diagnostics': counts['/diagnostics']}
    assert clocks == [k * 5_000_000 for k in range(1600)]
    assert log_times == sorted(log_times)
    info = bag_info(path)
    assert info['ros_distro'] == 'jazzy'
    assert (info['start_ns'], info['end_ns']) == (0, 7_995_000_000)   # 8 s at 200 Hz
    assert info['topics']['/safe_box_markers']['offered_qos_profiles'][0][
        'durability'] == 'transient_local'


def test_the_bag_decodes_with_the_mcap_librarys_ros2_decoder(short_runs):
    """Foxglove's own reader: every message decodes, the box spans the box."""
    import yaml
    reader_mod = pytest.importorskip('mcap.reader')
    decoder = pytest.importorskip('mcap_ros2.decoder')
    from quad_cbf_ros.bag import bag_info
    path = os.path.join(short_runs[0], 'bag')
    (mcap_file,) = bag_info(path)['files']
    counts = {}
    with open(os.path.join(path, mcap_file), 'rb') as fh:
        reader = reader_mod.make_reader(fh, decoder_factories=[decoder.DecoderFactory()])
        for _, channel, message, msg in reader.iter_decoded_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == '/safe_box_markers':
                cube = next(m for m in msg.markers if m.type == 1)     # CUBE
                box = load_scenario('spiral').filter_config.box
                c, size = cube.pose.position, cube.scale
                assert [c.x - size.x / 2, c.y - size.y / 2, c.z - size.z / 2] == \
                    pytest.approx(box.min_m)
                assert [c.x + size.x / 2, c.y + size.y / 2, c.z + size.z / 2] == \
                    pytest.approx(box.max_m)
        (meta,) = list(reader.iter_metadata())
    assert counts['/odom'] == counts['/cbf_status'] == 1600
    assert meta.name == 'rosbag2'
    assert yaml.safe_load(meta.metadata['serialized_metadata'])['ros_distro'] == 'jazzy'


def test_two_lockstep_runs_give_identical_logs(short_runs):
    a, b = (open(os.path.join(o, 'log.csv'), 'rb').read() for o in short_runs)
    assert len(a) > 100_000
    assert a == b


def test_offline_and_ros_backends_agree(tmp_path):
    out = str(tmp_path / 'ros')
    proc = run_cli('--scenario', 'spiral', '--duration', '42', '--out', out,
                   '--no-plots', '--no-record')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    ros = load(out)
    sc = load_scenario('spiral').with_overrides(duration_s=42.0)
    off = compute_metrics(run_offline(sc), sc.filter_config.box, 0.005)
    assert ros['first_active_s'] is not None and off['first_active_s'] is not None
    assert abs(ros['first_active_s'] - off['first_active_s']) <= 0.5
    assert ros['max_violation_m'] <= 1e-3 and off['max_violation_m'] <= 1e-3


def test_a_bad_scenario_is_refused_before_anything_starts(tmp_path):
    bad = tmp_path / 'bad.yaml'
    text = open(os.path.join(ROOT, 'config', 'spiral.yaml'), encoding='utf-8').read()
    bad.write_text(text.replace('mass_kg: 1.5', 'mass_kg: 1.5\n    extra_key: 1'))
    proc = run_cli('--config', str(bad), '--duration', '1', '--out', str(tmp_path / 'o'))
    assert proc.returncode == 2
    assert 'extra_key' in proc.stderr and 'scenario.vehicle' in proc.stderr
    assert not (tmp_path / 'o').exists()


def test_a_full_run_records_every_published_message(tmp_path):
    """The paper's barrel roll, all 20 s: bag counts equal publish counts."""
    from quad_cbf_ros.bag import bag_info, topic_counts
    out = str(tmp_path / 'full')
    proc = run_cli('--scenario', 'barrel_roll_paper', '--out', out, '--no-plots')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = load(out)
    counts = topic_counts(os.path.join(out, 'bag'))      # metadata == content
    assert set(counts) == {'/odom', '/wrench_nominal', '/wrench_safe', '/cbf_status',
                           '/diagnostics', '/clock', '/safe_box_markers'}
    for topic, n in counts.items():
        assert n == m['published_counts'][topic], topic
    assert counts['/odom'] == 4000 and counts['/diagnostics'] >= 1
    info = bag_info(os.path.join(out, 'bag'))
    assert info['storage_identifier'] == 'mcap'
    assert m['bag_complete'] is True


def test_a_disturbed_spiral_stays_inside_through_the_graph(tmp_path):
    """
    Fly the heavier vehicle in the wind through the ROS graph.

    test/data/disturbed_spiral.yaml: 15 % heavier than the filter's model and
    a 2 N wind, for 60 s of the spiral (the simulator flies the plant, the
    filter the model). The filter's observer finds the force (with the
    vehicle nearly still, ``m r'' = 0`` gives ``d = F_wind + (m - m_true) G
    z_I``: the wind and the weight the model lacks) and the vehicle stays
    inside.
    """
    from quad_cbf_ros.bag import read_bag
    out = str(tmp_path / 'disturbed')
    proc = run_cli('--config', os.path.join(ROOT, 'test', 'data', 'disturbed_spiral.yaml'),
                   '--out', out, '--no-plots', '--record', 'cbf_status')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = load(out)
    assert m['max_violation_m'] <= 1e-3
    assert m['fallback_steps'] == 0
    last = None
    for _, _, msg in read_bag(os.path.join(out, 'bag'), ['/cbf_status']):
        last = msg
    vals = {kv.key: kv.value for kv in last.status[0].values}
    d = [float(v) for v in vals['disturbance_n'].split()]
    m_model, g = 1.5, 9.81
    assert d[0] == pytest.approx(2.0, abs=0.15)
    assert abs(d[1]) < 0.15
    assert d[2] == pytest.approx(-(0.15 * m_model * g), abs=0.3)


def _short_scenario(tmp_path, name, **changes):
    """Write config/<name>.yaml with ``changes`` to the scenario block; return its path."""
    import yaml
    with open(os.path.join(ROOT, 'config', f'{name}.yaml'), encoding='utf-8') as fh:
        data = yaml.safe_load(fh)
    data['scenario'].update(changes)
    path = tmp_path / f'{name}_short.yaml'
    path.write_text(yaml.safe_dump(data))
    return str(path)


def test_takeoff_and_landing_through_the_graph(tmp_path):
    """
    takeoff_land shortened (land at 8 s, 13 s): the ground, the floor, the land event.

    The vehicle takes off from the simulator's ground, the floor holds from
    its first step inside the fence, the orchestrator lands the filter at
    exactly 8 s (its cbf_status says 'landing' from that tick on, never
    before), it touches down slower than touchdown_speed_mps and stays on
    the ground; it never leaves the fence's other faces, and the flight
    agrees with the offline one.
    """
    from quad_cbf_ros.bag import read_bag
    from quad_cbf_ros.nodes.common import stamp_to_ns
    path = _short_scenario(tmp_path, 'takeoff_land', land_at_s=8.0, duration_s=13.0)
    out = str(tmp_path / 'tl')
    proc = run_cli('--config', path, '--out', out, '--no-plots', '--record', 'cbf_status',
                   'odom', 'wrench_nominal', 'wrench_safe')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = load(out)
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    sc = load_scenario(path)
    safe = sc.safe_set()
    fence = sc.filter_config.geofence
    floor, ceiling = safe.z_range
    assert len(log) == 13 * 200 and m['lockstep_misses'] == 0 and m['pause_timeouts'] == 0
    # the land event: set at tick 1600, in force from that tick
    (event,) = m['parameter_events']
    assert event['tick'] == 1600 and event['t_s'] == pytest.approx(8.0)
    assert event['parameters'] == {'geofence.land': True}
    assert event['successful'] and event['simulator_resumed']
    modes = {}
    for _, _, msg in read_bag(os.path.join(out, 'bag'), ['/cbf_status']):
        vals = {kv.key: kv.value for kv in msg.status[0].values}
        modes[stamp_to_ns(msg.header.stamp)] = vals['fence_mode']
    assert len(modes) == 2600
    landing = [t for t, mode in modes.items() if mode == 'landing']
    assert min(landing) == 8 * 10**9 and len(landing) == 1000
    assert [mode for _, mode in m['fence_modes']] == ['takeoff', 'fenced', 'landing']
    # it took off from the ground; the floor holds from the first step inside
    z = log.state[:, 2]
    assert z[0] == 0.2
    entry = int(np.argmax(z >= floor))
    assert 0 < entry < 1600
    assert m['fence_modes'][1][0] == pytest.approx(log.t[entry], abs=0.011)
    assert z[entry:1600].min() >= floor - 1e-3
    assert m['max_fence_violation_m'] <= 1e-3
    # touchdown slower than the filter's bound, then on the ground
    assert m['touchdown_speed_mps'] is not None
    assert 0.0 < m['touchdown_speed_mps'] <= fence.touchdown_speed_mps + 0.02
    assert np.all(z[-100:] == fence.ground_z_m)
    # never outside the other faces (the edges and the ceiling)
    margins = np.array([safe.fence_margins(p) for p in log.state[:, 0:3]])
    others = [i for i, name in enumerate(safe.face_names) if name != 'z_min']
    assert margins[:, others].min() >= -1e-3
    assert z.max() <= ceiling + 1e-3
    # as offline: the same flight to millimetres, the same land and touchdown
    off = run_offline(sc)
    gap = np.linalg.norm(off.state[:, 0:3] - log.state[:, 0:3], axis=1)
    assert gap.max() < 0.01
    mo = compute_metrics(off, sc.filter_config.box, 0.005, safe_set=safe,
                         ground_z_m=sc.plant.ground_z_m, land_at_s=sc.land_at_s)
    assert m['floor_enforced_s'] == pytest.approx(mo['floor_enforced_s'], abs=0.011)
    assert m['touchdown_speed_mps'] == pytest.approx(mo['touchdown_speed_mps'], abs=0.02)
    # the bag replays exactly into the core, the landing taken from the
    # recorded fence modes
    from quad_cbf_ros.replay import compare, default_params, load_bag, replay_core
    rec = load_bag(os.path.join(out, 'bag'))
    assert sum(mode == 'landing' for mode in rec['fence_mode'].values()) == 1000
    bag = os.path.join(out, 'bag')
    report = compare([(t, u) for t, (u, _) in rec['safe']],
                     replay_core(rec, default_params(bag)))
    assert report['messages'] == 2600 and report['missing'] == 0
    assert report['max_difference'] == 0.0


def test_the_obstacle_course_follows_its_waypoint_path_through_the_graph(tmp_path):
    """Fly obstacles for 4 s: pd_tracker follows the scenario's path, as offline."""
    out = str(tmp_path / 'obs')
    proc = run_cli('--scenario', 'obstacles', '--duration', '4', '--out', out,
                   '--no-plots', '--no-record')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = load(out)
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    sc = load_scenario('obstacles').with_overrides(duration_s=4.0)
    off = run_offline(sc)
    # the path heads from (-2.5, -1.5, 3) to (3, -0.5, 2.6) at 1 m/s: 2 m of x
    # in 4 s less the tracker's lag (the spiral would stay within 0.1 m of x = 0)
    assert log.state[-1, 0] - log.state[0, 0] > 1.0
    assert np.linalg.norm(off.state[:, 0:3] - log.state[:, 0:3], axis=1).max() < 0.005
    assert np.abs(off.u_nom - log.u_nom).max() < 0.05
    assert m['max_violation_m'] == 0.0 and m['min_obstacle_clearance_m'] > 0.0
