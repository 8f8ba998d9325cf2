"""Bag replay as a regression test (test/data/replay, made by scripts/make_test_bag.py)."""

import os

import numpy as np
import pytest

pytest.importorskip('rclpy')

from quad_cbf_ros import replay  # noqa: E402, I100
from quad_cbf_ros.bag import topic_counts  # noqa: E402
from quad_cbf_ros.core.filter.barriers import BarrierModel  # noqa: E402
from quad_cbf_ros.nodes.cbf_filter_node import PARAMETERS, settings_from_parameters  # noqa: E402
from quad_cbf_ros.nodes.common import odometry_fields_to_state  # noqa: E402

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data', 'replay')
BAG = os.path.join(DATA, 'bag')
LOW = os.path.join(DATA, 'params_low_ceiling', 'cbf_filter.yaml')


@pytest.fixture(scope='module')
def recorded():
    return replay.load_bag(BAG)


def safe_of(rec):
    return [(s, u) for s, (u, _) in rec['safe']]


def test_the_bag_holds_a_short_filtered_run(recorded):
    counts = topic_counts(BAG)
    assert counts['/odom'] == counts['/wrench_nominal'] == counts['/wrench_safe'] == 500
    nominal = {s: u for s, (u, _) in recorded['nominal']}
    acted = [not np.array_equal(u, nominal[s]) for s, u in safe_of(recorded)]
    assert 50 < sum(acted) < 500        # both pass-through and filtered steps


@pytest.mark.slow
def test_replay_into_a_fresh_filter_node_is_identical(recorded):
    got = replay.replay_node(recorded, replay.default_params(BAG))
    report = replay.compare(safe_of(recorded), got, tolerance=1e-9)
    assert report['missing'] == 0
    assert report['replayed'] == 500
    assert report['max_difference'] <= 1e-9
    assert report['identical']


def test_replay_into_the_core_is_identical(recorded):
    got = replay.replay_core(recorded, replay.default_params(BAG))
    report = replay.compare(safe_of(recorded), got, tolerance=1e-9)
    assert report['identical'] and report['replayed'] == 500


def test_a_lower_ceiling_diverges_where_it_should(recorded):
    got = replay.replay_core(recorded, LOW)
    report = replay.compare(safe_of(recorded), got, tolerance=1e-9)
    first = report['first_divergence']
    assert not report['identical'] and first['index'] > 0
    # at the first divergence the recorded command breaks the lower
    # ceiling's rows and the replayed one keeps them
    values = {k: v for k, (v, _) in PARAMETERS.items()}
    values.update(replay.parameter_values(LOW))
    cfg, _ = settings_from_parameters(values)
    model = BarrierModel(cfg.box, cfg.gains, cfg.vehicle)
    odom = {s: raw for s, (raw, _, _) in recorded['odom']}
    x = odometry_fields_to_state(tuple(odom[first['stamp_ns']]))
    assert model.row_residuals(x, np.array(first['recorded'])).max() > 1e-6
    assert model.row_residuals(x, np.array(first['replayed'])).max() <= 1e-6
    assert first['replayed'][0] < first['recorded'][0]          # less thrust


def test_cli_reports_and_exits_by_outcome(tmp_path, capsys):
    assert replay.main([BAG, '--core']) == 0
    out = tmp_path / 'r.json'
    assert replay.main([BAG, '--core', '--params', LOW, '--json', str(out)]) == 1
    assert 'first divergence at message' in capsys.readouterr().out
    assert out.exists()
