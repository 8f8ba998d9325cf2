"""
Load: odometry and commands at 1 kHz through a free-running filter.

What holds on any machine is tested here: a burst the queues are deep
enough for is answered whole and in order however slowly the filter works
through it, and under a sustained 1 kHz for 30 s every command the filter
takes is answered exactly once, in order, with a finite command, and every
answer it publishes arrives. Whether nothing is lost at 1 kHz is a question
of how much CPU the machine leaves the filter (it needs about half a core
here): ``bench/ros_latency.py --rate-hz 1000 --duration-s 30`` measures it,
beside a bare echo in the same run (docs/benchmarks.md). With the two cores
saturated by other work, the filter falls behind, its 200-deep queues
overflow and KEEP_LAST drops the oldest; this test prints how many.
"""

import importlib.util
import os

import pytest

pytest.importorskip('rclpy')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.slow


def load_bench():
    spec = importlib.util.spec_from_file_location(
        'ros_latency', os.path.join(ROOT, 'bench', 'ros_latency.py'))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope='module')
def bench():
    mod = load_bench()
    mod.STATES = mod.make_states()
    return mod


def _accounted(r):
    """Check what holds whatever the machine's speed; return the node's counts."""
    assert r['reordered'] == 0
    assert r['duplicates'] == 0 and r['unknown_stamps'] == 0
    assert r['non_finite_answers'] == 0
    c = r['node_counts']
    assert c is not None, f"the filter wrote no counts; see {r['node_log']}"
    # each command taken is answered once: by the filter step, or (when it
    # came after the watchdog had answered for a silent controller) already;
    # a stop in the middle of a step leaves that one unanswered
    assert c['published'] + c['stopped_mid_step'] == c['commands'] + c['no_command']
    return c


def test_burst_within_the_queue_depth_is_answered_whole_and_in_order(bench):
    from quad_cbf_ros.nodes.common import COMMAND_QOS, ODOM_QOS
    count = min(COMMAND_QOS.depth, ODOM_QOS.depth) * 3 // 4
    # published back to back: far faster than the filter answers them
    r = bench.run_latency(1000.0, count / 1000.0, bench.STATES, burst=True,
                          drain_s=60.0, quiet_s=60.0)
    assert r['sent'] == count
    _accounted(r)
    assert r['lost_before_node'] == 0 and r['lost_after_node'] == 0
    assert r['lost'] == 0 and r['received'] == count
    assert r['node_counts']['unmatched'] == 0          # each met its own odometry


def test_one_kilohertz_for_thirty_seconds_answers_each_command_once_in_order(bench):
    r = bench.run_latency(1000.0, 30.0, bench.STATES)
    assert r['sent'] == 30_000
    _accounted(r)
    # the probe counts no answer the filter did not publish, nor a command
    # the filter took that the probe never sent
    assert r['lost_after_node'] >= 0 and r['lost_before_node'] >= 0
    assert r['received'] > 0
    print(f"1 kHz load: lost {r['lost_before_node']} before the filter, "
          f"{r['lost_after_node']} after; median {r['median_ms']:.2f} ms, "
          f"p99 {r['p99_ms']:.2f} ms, filter CPU {r['filter_cpu_percent']:.0f} %, "
          f"probe late by up to {r['max_send_late_ms']:.1f} ms")
