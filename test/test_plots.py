"""Figures of a run log: files written, valid PNGs, errors on empty logs."""

import math
import os

import matplotlib
matplotlib.use('Agg')
import matplotlib.image as mpimg  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from quad_cbf_ros import plots  # noqa: E402
from quad_cbf_ros.core.filter.barriers import SafeBox  # noqa: E402
from quad_cbf_ros.core.model.rotation import (euler_from_quaternion,  # noqa: E402
                                              quaternion_from_euler)
from quad_cbf_ros.core.scenarios.runlog import RunLog  # noqa: E402
from quad_cbf_ros.core.scenarios.scenario import load_scenario  # noqa: E402
from quad_cbf_ros.core.scenarios.simulation import run_offline  # noqa: E402

PNG_SIGNATURE = b'\x89PNG\r\n\x1a\n'


@pytest.fixture(scope='module')
def barrel():
    scenario = load_scenario('barrel_roll').with_overrides(duration_s=1.0)
    return scenario, run_offline(scenario)


def _synthetic_roll(n=400, rate_hz=200.0):
    """Two complete rolls about x while circling in the y-z plane."""
    t = np.arange(n) / rate_hz
    roll = 2.0 * math.pi * t / (0.5 * t[-1])
    state = np.zeros((n, 13))
    state[:, 1] = 1.5 * np.sin(roll)
    state[:, 2] = 8.0 + 1.5 * (1.0 - np.cos(roll))
    state[:, 6:10] = [quaternion_from_euler(r, 0.1, 0.0) for r in roll]
    u_nom = np.tile([19.67, 5.13, 0.0, 0.0], (n, 1))
    u_safe = u_nom.copy()
    u_safe[:, 1] = 5.13 * np.cos(roll)
    status = np.array(['active'] * n, dtype=object)
    status[50:100] = 'relaxed'
    status[200] = 'fallback'
    return RunLog(t, state, u_nom, u_safe, np.zeros(n), status,
                  np.full(n, np.nan))


def _assert_png(path):
    assert os.path.isfile(path), path
    with open(path, 'rb') as fh:
        assert fh.read(8) == PNG_SIGNATURE, f'{path} is not a PNG'
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100, \
        f'{path}: unexpected image shape {img.shape}'


def test_write_figures_on_an_offline_run(barrel, tmp_path):
    scenario, log = barrel
    out = tmp_path / 'figs'
    paths = plots.write_figures(log, scenario.filter_config.box, out,
                                scenario.name, limits=scenario.vehicle)
    assert [os.path.basename(p) for p in paths] == list(plots.FIGURE_FILES)
    assert [os.path.basename(p) for p in paths] == [
        'trajectory_3d.png', 'positions.png', 'inputs.png', 'euler.png',
        'attitude_strip.png']
    for path in paths:
        assert os.path.dirname(path) == str(out)
        _assert_png(path)
    assert plt.get_fignums() == [], 'a figure was left open'


def test_inputs_figure_has_a_rotor_panel_with_the_limits(barrel, tmp_path):
    """With the vehicle, a fifth axis shows A^-1 u of the safe command."""
    from PIL import Image
    scenario, log = barrel
    plain = plots.plot_inputs(log, str(tmp_path / 'plain.png'), limits=scenario.vehicle)
    seen = {}
    real_plot = plt.Axes.plot

    def spy(ax, *args, **kw):
        if 'rotor' in str(kw.get('label', '')):
            seen[kw['label']] = np.asarray(args[1])
        return real_plot(ax, *args, **kw)
    plt.Axes.plot = spy
    try:
        rot = plots.plot_inputs(log, str(tmp_path / 'rotors.png'),
                                limits=scenario.vehicle, rotors=scenario.vehicle)
    finally:
        plt.Axes.plot = real_plot
    assert Image.open(rot).size[1] > Image.open(plain).size[1]
    assert sorted(seen) == [f'rotor {i}' for i in (1, 2, 3, 4)]
    # every point drawn is the rotor thrust of a logged safe command
    f = log.u_safe @ scenario.vehicle.allocation_inverse().T
    for i in range(4):
        assert np.all(np.isin(seen[f'rotor {i + 1}'], f[:, i]))


def test_write_figures_synthetic_roll_with_shaded_statuses(tmp_path):
    log = _synthetic_roll()
    box = SafeBox((-4.0, -4.0, 2.0), (4.0, 4.0, 13.0))
    limits = ((0.0, -5.13, -5.13, -0.024), (39.0, 5.13, 5.13, 0.024))
    paths = plots.write_figures(log, box, str(tmp_path), 'synthetic',
                                limits=limits)
    assert len(paths) == 5
    for path in paths:
        _assert_png(path)


def test_each_plot_function_returns_its_path(barrel, tmp_path):
    scenario, log = barrel
    box = scenario.filter_config.box
    calls = [
        (plots.plot_trajectory_3d, (log, box)),
        (plots.plot_positions, (log, box)),
        (plots.plot_inputs, (log,)),
        (plots.plot_euler, (log,)),
        (plots.plot_attitude_strip, (log, box)),
    ]
    for func, args in calls:
        path = str(tmp_path / 'sub' / f'{func.__name__}.png')
        assert func(*args, path) == path
        _assert_png(path)
    strip = str(tmp_path / 'strip3.png')
    assert plots.plot_attitude_strip(log, box, strip, n_snapshots=3) == strip
    _assert_png(strip)


def test_empty_log_raises_and_writes_nothing(tmp_path):
    box = SafeBox()
    out = tmp_path / 'empty'
    with pytest.raises(ValueError, match='empty'):
        plots.write_figures(RunLog.empty(), box, out, 'empty')
    assert not out.exists() or not list(out.iterdir())
    path = str(tmp_path / 'x.png')
    for func, args in ((plots.plot_trajectory_3d, (box,)),
                       (plots.plot_positions, (box,)),
                       (plots.plot_inputs, ()),
                       (plots.plot_euler, ()),
                       (plots.plot_attitude_strip, (box,))):
        with pytest.raises(ValueError, match='run log is empty'):
            func(RunLog.empty(), *args, path)
    assert not os.path.exists(path)


def test_bad_arguments_raise_value_error(barrel, tmp_path):
    scenario, log = barrel
    path = str(tmp_path / 'x.png')
    with pytest.raises(ValueError, match='box'):
        plots.plot_positions(log, object(), path)
    with pytest.raises(ValueError, match='limits'):
        plots.plot_inputs(log, path, limits=(1.0, 2.0))
    with pytest.raises(ValueError, match='n_snapshots'):
        plots.plot_attitude_strip(log, scenario.filter_config.box, path,
                                  n_snapshots=0)


def test_euler_angles_match_core_and_unwrap_a_complete_roll():
    log = _synthetic_roll()
    ang = plots.euler_angles(log.state[:, 6:10])
    wrapped = np.array([euler_from_quaternion(q) for q in log.state[:, 6:10]])
    # same angles as the core, modulo 2 pi
    diff = np.angle(np.exp(1j * (ang - wrapped)))
    assert np.max(np.abs(diff)) < 1e-9
    # two complete rolls: roll climbs continuously to 720 deg
    steps = np.abs(np.diff(np.degrees(ang[:, 0])))
    assert steps.max() < 5.0
    assert np.degrees(ang[-1, 0]) == pytest.approx(720.0, abs=1.0)
    assert np.allclose(ang[:, 1], 0.1)


def test_status_spans_merge_runs_and_keep_single_rows():
    t = np.arange(10) * 0.1
    status = np.array(['active', 'relaxed', 'relaxed', 'active', 'active',
                       'active', 'relaxed', 'active', 'fallback',
                       'fallback'], dtype=object)
    relaxed = plots.status_spans(t, status, 'relaxed')
    assert [(round(a, 9), round(w, 9)) for a, w in relaxed] == [
        (0.1, 0.2), (0.6, 0.1)]
    fallback = plots.status_spans(t, status, 'fallback')
    assert [(round(a, 9), round(w, 9)) for a, w in fallback] == [(0.8, 0.2)]
    assert plots.status_spans(t, status, 'pass_through') == []


@pytest.fixture(scope='module')
def obstacles_run():
    scenario = load_scenario('obstacles').with_overrides(duration_s=0.5)
    return scenario, run_offline(scenario)


def test_a_polygon_scenario_gets_the_prism_the_obstacles_and_a_top_view(
        obstacles_run, tmp_path):
    scenario, log = obstacles_run
    veh = scenario.vehicle
    paths = plots.write_figures(log, scenario.filter_config.box, tmp_path, 'obstacles',
                                limits=veh, rotors=veh, safe_set=scenario.safe_set())
    names = [os.path.basename(p) for p in paths]
    assert names == list(plots.FIGURE_FILES) + [plots.TOP_VIEW_FILE]
    for path in paths:
        _assert_png(path)


def test_the_top_view_draws_the_polygon_the_obstacles_and_their_grown_outlines(
        obstacles_run):
    scenario, log = obstacles_run
    safe = scenario.safe_set()
    fence = scenario.filter_config.geofence
    obst = scenario.filter_config.obstacles
    poly = np.asarray(fence.polygon_xy_m).reshape(-1, 2)
    fig = plt.figure()
    try:
        art = plots.draw_top_view(fig.add_subplot(), safe, log.state[:, 0:3])
        x, y = art['fence'].get_data()
        assert np.column_stack([x, y]) == pytest.approx(np.vstack([poly, poly[:1]]))
        # the polygon the centre is kept in: shrunk by the radius, dashed
        kx, ky = art['kept_in'].get_data()
        assert np.column_stack([kx, ky]) == pytest.approx(
            np.vstack([safe.vertices_xy, safe.vertices_xy[:1]]))
        assert art['kept_in'].get_linestyle() == '--'
        radius = scenario.vehicle.radius_m
        assert radius > 0
        given = [(s[0:2], s[3]) for s in obst.spheres()] + \
            [(c[0:2], c[2]) for c in obst.cylinders()]
        assert len(art['obstacles']) == len(art['grown']) == len(given) == 2
        for (c, r), disc, ring in zip(given, art['obstacles'], art['grown']):
            assert disc.center == pytest.approx(tuple(c)) and disc.radius == pytest.approx(r)
            assert ring.center == pytest.approx(tuple(c))
            assert ring.radius == pytest.approx(r + radius)
            assert ring.get_linestyle() == '--'
        px, py = art['path'].get_data()
        assert (px[0], py[0]) == pytest.approx(tuple(log.state[0, 0:2]))
    finally:
        plt.close(fig)


def test_the_3d_figure_draws_the_prism_and_every_obstacle(obstacles_run):
    scenario, _ = obstacles_run
    fence = scenario.filter_config.geofence
    poly = np.asarray(fence.polygon_xy_m).reshape(-1, 2)
    ring = np.vstack([poly, poly[:1]])
    fig = plt.figure()
    try:
        art = plots.draw_geometry_3d(fig.add_subplot(projection='3d'),
                                     scenario.safe_set())
        for key, z in (('floor', fence.z_min_m), ('ceiling', fence.z_max_m)):
            xs, ys, zs = art[key].get_data_3d()
            assert np.column_stack([xs, ys]) == pytest.approx(ring), key
            assert np.all(np.asarray(zs) == z), key
        assert len(art['edges']) == len(poly)
        for (x, y), edge in zip(poly, art['edges']):
            xs, ys, zs = edge.get_data_3d()
            assert list(xs) == [x, x] and list(ys) == [y, y]
            assert list(zs) == [fence.z_min_m, fence.z_max_m]
        assert len(art['spheres']) == 1 and len(art['pillars']) == 1
    finally:
        plt.close(fig)


def test_a_box_scenario_draws_as_before_and_gets_no_top_view(barrel, tmp_path):
    scenario, log = barrel
    safe = scenario.safe_set()
    assert not plots.needs_geometry(safe)
    paths = plots.write_figures(log, scenario.filter_config.box, tmp_path, 'b',
                                safe_set=safe)
    assert [os.path.basename(p) for p in paths] == list(plots.FIGURE_FILES)
    assert not (tmp_path / plots.TOP_VIEW_FILE).exists()
