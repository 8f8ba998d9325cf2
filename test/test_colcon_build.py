"""Build the package with colcon, as in a ROS 2 workspace, and run it."""

import os
import shutil
import subprocess
import sys
import time

import pytest

pytest.importorskip('rclpy')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXECUTABLES = ('cbf_filter', 'quad_sim', 'pd_tracker', 'barrel_roll', 'quad_cbf_run')
pytestmark = pytest.mark.slow


def colcon():
    exe = os.path.join(os.path.dirname(sys.executable), 'colcon')
    return exe if os.path.exists(exe) else shutil.which('colcon')


def source_files():
    try:
        out = subprocess.run(['git', 'ls-files', '--cached', '--others',
                              '--exclude-standard'], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
        return [f for f in out if os.path.isfile(os.path.join(ROOT, f))]
    except (OSError, subprocess.CalledProcessError):
        skip = {'.git', '.venv', 'build', 'install', 'log', 'out'}
        files = []
        for d, dirs, names in os.walk(ROOT):
            dirs[:] = [x for x in dirs if x not in skip]
            files += [os.path.relpath(os.path.join(d, n), ROOT) for n in names]
        return files


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    if colcon() is None:
        pytest.skip('colcon not installed')
    ws = tmp_path_factory.mktemp('ws')
    src = ws / 'src' / 'quad_cbf_ros'
    for f in source_files():
        dst = src / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(os.path.join(ROOT, f), dst)
    env = dict(os.environ)
    env.pop('PYTHONPATH', None)
    env['PATH'] = os.path.dirname(sys.executable) + os.pathsep + env.get('PATH', '')
    proc = subprocess.run([colcon(), 'build', '--event-handlers', 'console_direct+'],
                          cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    # the installed package compiles its own copy of the filter's kernels
    # (numba caches by source path): now, as scripts/test.sh does for the
    # tree, not while a test waits 60 s for the node (about 20 s on two
    # idle cores, 50 s on loaded ones)
    warm = subprocess.run(
        ['bash', '-c', 'source install/setup.bash && python -c "from quad_cbf_ros.core.filter '
         'import SafetyFilter; SafetyFilter()"'],
        cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert warm.returncode == 0, warm.stdout + warm.stderr
    return ws


def test_install_layout_is_what_ros2_run_expects(workspace):
    prefix = workspace / 'install' / 'quad_cbf_ros'
    for name in EXECUTABLES:
        exe = prefix / 'lib' / 'quad_cbf_ros' / name
        assert exe.is_file() and os.access(exe, os.X_OK), name
    share = prefix / 'share' / 'quad_cbf_ros'
    assert (share / 'package.xml').is_file()
    for cfg in ('cbf_filter.yaml', 'quad_sim.yaml', 'pd_tracker.yaml',
                'barrel_roll_node.yaml', 'spiral.yaml', 'barrel_roll.yaml',
                'barrel_roll_paper.yaml'):
        assert (share / 'config' / cfg).is_file(), cfg
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'quad_cbf_ros'
    assert marker.is_file()


def _sourced(workspace, command):
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONPATH'}
    env['PATH'] = os.path.dirname(sys.executable) + os.pathsep + env.get('PATH', '')
    return subprocess.Popen(
        ['bash', '-c', f'source install/setup.bash && {command}'], cwd=workspace,
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)


def test_installed_cbf_filter_answers_a_nominal_command(workspace):
    # find the executable the way `ros2 run quad_cbf_ros cbf_filter` does
    find = _sourced(workspace, 'python -c "from ament_index_python.packages import '
                    'get_package_prefix as g; print(g(\'quad_cbf_ros\'))"')
    prefix = find.communicate(timeout=60)[0].strip().splitlines()[-1]
    assert prefix == str(workspace / 'install' / 'quad_cbf_ros')
    exe = os.path.join(prefix, 'lib', 'quad_cbf_ros', 'cbf_filter')
    params = os.path.join(prefix, 'share', 'quad_cbf_ros', 'config', 'cbf_filter.yaml')
    proc = _sourced(workspace, f'exec {exe} --ros-args --params-file {params} '
                    '-r __ns:=/colcon_test')
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from nav_msgs.msg import Odometry
    from quad_cbf_ros.core.model.dynamics import State
    from quad_cbf_ros.nodes.common import ns_to_stamp, state_to_odometry
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('colcon_probe', namespace='/colcon_test', context=ctx)
    try:
        got = []
        odom = node.create_publisher(Odometry, 'odom', 10)
        cmd = node.create_publisher(WrenchStamped, 'wrench_nominal', 10)
        node.create_subscription(WrenchStamped, 'wrench_safe', got.append, 10)
        from rclpy.executors import SingleThreadedExecutor
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        end = time.monotonic() + 60
        while node.count_subscribers('/colcon_test/wrench_nominal') < 1 or \
                node.count_publishers('/colcon_test/wrench_safe') < 1:
            assert proc.poll() is None, proc.stdout.read()
            assert time.monotonic() < end, 'installed cbf_filter never came up'
            ex.spin_once(timeout_sec=0.1)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        o = Odometry()
        o.header.frame_id, o.child_frame_id = 'world', 'base_link'
        ns_to_stamp(7_000_000, o.header.stamp)
        state_to_odometry(State(position_m=(0.0, 0.0, 5.9),
                                velocity_mps=(0.0, 0.0, 0.4)).to_array(), o)
        w = WrenchStamped()
        w.header.frame_id = 'base_link'
        ns_to_stamp(7_000_000, w.header.stamp)
        w.wrench.force.z = 30.0
        odom.publish(o)
        cmd.publish(w)
        end = time.monotonic() + 20
        while not got:
            assert time.monotonic() < end, 'no wrench_safe from the installed node'
            ex.spin_once(timeout_sec=0.05)
        out = got[0]
        assert out.header.stamp.nanosec == 7_000_000
        assert out.wrench.force.z < 1.5 * 9.81     # it braked at the ceiling
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        import signal
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
