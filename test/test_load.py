"""Load: odometry and commands at 1 kHz for 30 s through a free-running filter."""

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


def test_one_kilohertz_for_thirty_seconds_loses_and_reorders_nothing():
    bench = load_bench()
    r = bench.run_latency(1000.0, 30.0, bench.make_states())
    assert r['sent'] == 30_000
    assert r['lost'] == 0 and r['received'] == 30_000
    assert r['reordered'] == 0
    assert r['achieved_rate_hz'] > 900.0
    # no queue growth: the latency at the end is that of the start
    assert r['last_tenth_median_ms'] < r['first_tenth_median_ms'] + 2.0
    assert r['median_ms'] < 20.0
    assert 0.0 < r['filter_cpu_percent'] < 200.0
    print(f"1 kHz load: median {r['median_ms']:.2f} ms, p99 {r['p99_ms']:.2f} ms, "
          f"filter CPU {r['filter_cpu_percent']:.0f} %")
