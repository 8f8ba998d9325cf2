"""The fast simulation path equals the reference model, bit for bit."""

from dataclasses import replace
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter.safety_filter import SafetyFilter
from quad_cbf_ros.core.model import kernels
from quad_cbf_ros.core.model.actuator import apply_matrix, make_actuator, RotorActuator
from quad_cbf_ros.core.model.dynamics import rk4_hold_fast, rk4_step, rk4_step_fast
from quad_cbf_ros.core.model.plant import Plant
from quad_cbf_ros.core.model.rotation import (normalize_quaternion, quaternion_conjugate,
                                              quaternion_from_rotvec, quaternion_multiply,
                                              rotation_matrix, rotvec_from_quaternion)
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout, VehicleParams
from quad_cbf_ros.core.scenarios.controllers import (HoverController, PDGains, PDTracker,
                                                     SpiralReference)
from quad_cbf_ros.core.scenarios.metrics import body_rotation_total, count_rolls
from quad_cbf_ros.core.scenarios.runlog import RunLog
from quad_cbf_ros.core.scenarios.scenario import load_scenario
from quad_cbf_ros.core.scenarios.simulation import run_offline

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DT_S = 1e-3
LAGGED = replace(IF750A, motor_time_constant_s=0.03)


def _numba_or_skip():
    pytest.importorskip('numba')
    return kernels._jit_kernels()


@pytest.fixture(params=['python', 'numba'])
def kernel_set(request, monkeypatch):
    """Make kernels.kernels() return the plain-Python or the numba kernels."""
    k = kernels.python_kernels() if request.param == 'python' \
        else _numba_or_skip()
    monkeypatch.setattr(kernels, '_active', k)
    return k


def _random_vehicle(rng):
    """Return a random four-rotor vehicle ('+' or 'x', lag or none)."""
    mass = rng.uniform(0.5, 5.0)
    inertia = tuple(rng.uniform(0.01, 0.2, 3))
    f_max = rng.uniform(1.5, 4.0) * mass * 9.81 / 4.0
    arm = rng.uniform(0.1, 0.6)
    tau_xy = arm * f_max
    tau_z = rng.uniform(0.005, 0.05) * f_max
    layout = '+' if rng.random() < 0.5 else 'x'
    return VehicleParams(
        mass_kg=mass, inertia_kgm2=inertia, u_min=(0.0, -tau_xy, -tau_xy, -tau_z),
        u_max=(4 * f_max, tau_xy, tau_xy, tau_z),
        rotor_positions_m=quad_layout(layout, arm)[0],
        rotor_thrust_min_n=rng.choice([0.0, 0.1 * f_max]),
        rotor_thrust_max_n=f_max, km_over_kf_m=tau_z / (2 * f_max),
        motor_time_constant_s=rng.choice([0.0, rng.uniform(0.005, 0.08)]))


def _random_state(rng):
    x = rng.normal(size=13) * rng.uniform(0.1, 10.0)
    x[6:10] = normalize_quaternion(x[6:10])
    return x


def _random_command(rng, vehicle):
    lo, hi = np.array(vehicle.u_min), np.array(vehicle.u_max)
    span = hi - lo
    return rng.uniform(lo - 0.3 * span, hi + 0.3 * span)


# -- the RK4 step ------------------------------------------------------------
def test_fast_step_is_bit_identical_to_the_reference(kernel_set):
    rng = np.random.default_rng(5)
    for _ in range(300):
        veh = _random_vehicle(rng)
        x = _random_state(rng)
        u = rng.normal(size=4) * 10.0
        dt = rng.choice([1e-3, 5e-3, 1e-4])
        assert np.array_equal(rk4_step_fast(x, u, dt, veh),
                              rk4_step(x, u, dt, veh))
        ref = x
        for _ in range(4):
            ref = rk4_step(ref, u, dt, veh)
        assert np.array_equal(rk4_hold_fast(x, u, dt, 4, veh), ref)
    # lists and tuples are accepted like arrays
    x, u = _random_state(rng), rng.normal(size=4)
    assert np.array_equal(rk4_step_fast(x.tolist(), tuple(u), DT_S, IF750A),
                          rk4_step(x, u, DT_S, IF750A))
    assert np.array_equal(rk4_hold_fast(x, u, DT_S, 0, IF750A), x)


def test_reference_quaternion_norm_is_the_rounding_of_numpys():
    """rk4_step normalises with a fixed-order sum: numpy's norm to 1 ulp."""
    rng = np.random.default_rng(6)
    for _ in range(200):
        x, u = _random_state(rng), rng.normal(size=4) * 10.0
        out = rk4_step(x, u, DT_S, IF750A)
        assert np.linalg.norm(out[6:10]) == pytest.approx(1.0, abs=4e-16)


# -- rotors and plant ----------------------------------------------------------
def _reference_flight(vehicle, kind, x, commands, n):
    act = make_actuator(kind, vehicle, DT_S)
    xs, fs = [], []
    for u in commands:
        for w in act.wrenches(u, n):
            x = rk4_step(x, w, DT_S, vehicle)
        xs.append(x)
        fs.append(np.array(getattr(act, 'thrusts_n', np.zeros(4))))
    return xs, fs


@pytest.mark.parametrize('kind', ['rotors', 'wrench'])
def test_plant_is_bit_identical_to_actuator_and_rk4(kernel_set, kind):
    rng = np.random.default_rng(7)
    for trial in range(30):
        veh = (IF750A, LAGGED)[trial % 2] if trial < 4 else _random_vehicle(rng)
        x0 = _random_state(rng)
        n = int(rng.integers(1, 8))
        commands = [_random_command(rng, veh) for _ in range(15)]
        ref_x, ref_f = _reference_flight(veh, kind, x0, commands, n)
        plant = Plant(veh, kind, DT_S)
        x = x0
        for u, want_x, want_f in zip(commands, ref_x, ref_f):
            x = plant.advance(x, u, n)
            assert np.array_equal(x, want_x)
            if kind == 'rotors':
                assert np.array_equal(plant.actuator.thrusts_n, want_f)
    # no step: nothing moves
    plant = Plant(LAGGED, 'rotors', DT_S)
    f0 = plant.actuator.thrusts_n.copy()
    assert np.array_equal(plant.advance(x0, [30.0, 0, 0, 0], 0), x0)
    assert np.array_equal(plant.actuator.thrusts_n, f0)


def test_plant_takes_an_actuator_object():
    act = RotorActuator(LAGGED, DT_S, thrusts_n=[1.0, 2.0, 3.0, 4.0])
    plant = Plant(LAGGED, act, DT_S)
    assert plant.actuator is act
    ref = RotorActuator(LAGGED, DT_S, thrusts_n=[1.0, 2.0, 3.0, 4.0])
    x = np.array([0, 0, 3, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0])
    want = x
    for w in ref.wrenches([20.0, 0.5, -0.5, 0.01], 5):
        want = rk4_step(want, w, DT_S, LAGGED)
    assert np.array_equal(plant.advance(x, [20.0, 0.5, -0.5, 0.01], 5), want)
    assert np.array_equal(act.thrusts_n, ref.thrusts_n)
    with pytest.raises(ValueError, match='actuator'):
        Plant(LAGGED, RotorActuator(LAGGED, 2e-3), DT_S)


def test_rotor_products_are_numpys_to_rounding():
    """The fixed-order A^-1 u and A f of the actuator equal BLAS's to 1e-12."""
    rng = np.random.default_rng(8)
    for _ in range(200):
        veh = _random_vehicle(rng)
        act = RotorActuator(veh, DT_S, thrusts_n=rng.uniform(0.0, 5.0, 4))
        u = _random_command(rng, veh)
        f0 = act.thrusts_n.copy()
        f_cmd = np.clip(veh.allocation_inverse() @ u, veh.rotor_thrust_min_n,
                        veh.rotor_thrust_max_n)
        assert np.allclose(act.commanded_thrusts(u), f_cmd, rtol=1e-12,
                           atol=1e-12)
        f = act.thrusts(u, 5)
        k = np.exp(-DT_S / veh.motor_time_constant_s) \
            if veh.motor_time_constant_s > 0 else 0.0
        want = f_cmd + (k ** np.arange(1, 6))[:, None] * (f0 - f_cmd)
        assert np.allclose(f, want, rtol=1e-12, atol=1e-12)
        a = veh.allocation_matrix()
        assert np.allclose(apply_matrix(a, f), f @ a.T, rtol=1e-12,
                           atol=1e-12)
        assert np.array_equal(act.wrenches(u, 0), np.zeros((0, 4)))


# -- nominal controllers -------------------------------------------------------
def _track_numpy(pd, x, pos_d, vel_d, acc_d, kp, kd):
    """Return the tracker's command as computed on numpy arrays before."""
    veh = pd.vehicle
    r, v = x[0:3], x[3:6]
    R = rotation_matrix(x[6:10])
    w_b = x[10:13]
    acc_cmd = (np.asarray(acc_d) + np.asarray(kp) * (np.asarray(pos_d) - r)
               + np.asarray(kd) * (np.asarray(vel_d) - v))
    acc_cmd[2] += veh.gravity_mps2
    f_t = veh.mass_kg * float(acc_cmd @ R[:, 2])
    n = float(np.linalg.norm(acc_cmd))
    z_d = acc_cmd / n if n > 1e-6 else np.array([0.0, 0.0, 1.0])
    x_c = np.array([math.cos(pd._yaw), math.sin(pd._yaw), 0.0])
    y_d = np.cross(z_d, x_c)
    ny = float(np.linalg.norm(y_d))
    y_d = y_d / ny if ny > 1e-6 else np.array([0.0, 1.0, 0.0])
    x_d = np.cross(y_d, z_d)
    r_d = np.column_stack((x_d, y_d, z_d))
    e_mat = r_d.T @ R - R.T @ r_d
    e_r = 0.5 * np.array([e_mat[2, 1], e_mat[0, 2], e_mat[1, 0]])
    j = np.asarray(veh.inertia_kgm2)
    k_r = np.array(pd._k_r)
    k_w = np.array(pd._k_w)
    tau = -k_r * e_r - k_w * w_b + np.cross(w_b, j * w_b)
    return veh.clip(np.concatenate(([f_t], tau)))


def _close(a, b):
    """Equal to rounding: 1e-12 relative to the size of the terms."""
    return np.allclose(a, b, rtol=1e-12, atol=1e-11)


def test_pd_tracker_equals_the_numpy_formulation():
    rng = np.random.default_rng(9)
    for i in range(400):
        veh = IF750A if i < 50 else _random_vehicle(rng)
        ref = SpiralReference(yaw_rad=rng.uniform(-3.0, 3.0))
        gains = PDGains(kp_pos=tuple(rng.uniform(0.5, 8.0, 3)),
                        kd_pos=tuple(rng.uniform(0.5, 8.0, 3)),
                        att_freq_rps=tuple(rng.uniform(2.0, 30.0, 3)))
        pd = PDTracker(ref, gains, veh)
        x = _random_state(rng) * np.r_[np.full(6, 1.0), np.ones(4),
                                       np.full(3, 0.5)]
        x[6:10] = normalize_quaternion(x[6:10])
        t = rng.uniform(0.0, 100.0)
        got = pd(t, x)
        assert isinstance(got, np.ndarray) and got.shape == (4,)
        want = _track_numpy(pd, x, *ref(t), gains.kp_pos, gains.kd_pos)
        assert _close(got, want), (got, want)
    # the degenerate branches: no acceleration asked, thrust along the yaw
    pd = PDTracker(vehicle=IF750A)
    x = np.array([0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0, 0.3, -0.2, 0.1])
    zero = np.zeros(3)
    for acc in ([0.0, 0.0, -IF750A.gravity_mps2], [5.0, 0.0, -9.81]):
        got = pd.track(x, zero, zero, np.array(acc), (1, 1, 1), (1, 1, 1))
        want = _track_numpy(pd, x, zero, zero, np.array(acc), (1, 1, 1),
                            (1, 1, 1))
        assert _close(got, want)


def test_hover_controller_equals_the_numpy_formulation():
    rng = np.random.default_rng(10)
    for _ in range(200):
        veh = _random_vehicle(rng)
        hover = HoverController(veh)
        x = _random_state(rng)
        got = hover(0.0, x)
        yaw = math.atan2(2.0 * (x[9] * x[8] + x[6] * x[7]),
                         1.0 - 2.0 * (x[7] ** 2 + x[8] ** 2))
        assert hover._pd._yaw == yaw
        zero = np.zeros(3)
        want = _track_numpy(hover._pd, x, x[0:3], zero, zero, zero, hover.kd)
        assert _close(got, want), (got, want)


# -- the offline run -------------------------------------------------------------
def _reference_run(scenario):
    """run_offline as it was: the actuator's wrenches, then rk4_step."""
    veh = scenario.vehicle
    filt = SafetyFilter(scenario.filter_config)
    nominal = scenario.nominal.build(veh)
    n, sub = scenario.steps, scenario.substeps
    dt_c = 1.0 / scenario.control_rate_hz
    dt_p = dt_c / sub
    t = np.arange(n) * dt_c
    states, u_nom, u_safe = np.empty((n, 13)), np.empty((n, 4)), np.empty((n, 4))
    slack, ftime = np.empty(n), np.empty(n)
    status = np.empty(n, dtype=object)
    x = scenario.initial_state.to_array()
    actuator = make_actuator(scenario.actuator, veh, dt_p)
    for k in range(n):
        u0 = nominal(t[k], x)
        res = filt.step(x, u0, t_s=t[k])
        states[k], u_nom[k], u_safe[k] = x, u0, res.command
        slack[k], status[k] = res.slack_m, res.status.value
        ftime[k] = res.solve_time_s
        for wrench in actuator.wrenches(res.command, sub):
            x = rk4_step(x, wrench, dt_p, veh)
    return RunLog(t, states, u_nom, u_safe, slack, status, ftime)


@pytest.mark.parametrize('name', ['spiral', 'spiral_paper', 'barrel_roll',
                                  'barrel_roll_paper'])
def test_offline_log_is_identical_to_the_reference_loop(tmp_path, kernel_set,
                                                        name):
    """log.csv of run_offline is the old loop's, byte for byte."""
    sc = load_scenario(name).with_overrides(duration_s=0.5)
    fast, slow = run_offline(sc), _reference_run(sc)
    fast.write_csv(tmp_path / 'fast.csv')
    slow.write_csv(tmp_path / 'slow.csv')
    assert (tmp_path / 'fast.csv').read_bytes() == \
        (tmp_path / 'slow.csv').read_bytes()
    if name.startswith('barrel'):
        assert set(fast.status) != {'pass_through'}   # the filter acts


def test_rolls_are_counted_as_by_the_per_row_loop():
    """The vectorised body-rotation sum equals the old loop to rounding."""
    rng = np.random.default_rng(11)

    def loop(q):
        total = np.zeros(3)
        for a, b in zip(q[:-1], q[1:]):
            total += rotvec_from_quaternion(
                quaternion_multiply(quaternion_conjugate(a), b))
        return total

    for _ in range(20):
        rates = rng.normal(size=3) * rng.uniform(0.0, 20.0)
        q = [normalize_quaternion(rng.normal(size=4))]
        for _ in range(int(rng.integers(2, 400))):
            step = quaternion_from_rotvec(rates * 0.005 + rng.normal(size=3) * 0.01)
            q.append(quaternion_multiply(q[-1], step) * rng.choice([1.0, -1.0]))
        q = np.array(q)
        want = loop(q)
        assert np.allclose(body_rotation_total(q), want, rtol=1e-12, atol=1e-12)
        assert count_rolls(q) == int(np.max(np.floor(np.abs(want) / (2 * math.pi))))
    # no rotation at all; a single sample
    assert count_rolls(np.tile([0.0, 0.0, 0.0, 1.0], (5, 1))) == 0
    assert count_rolls(np.array([[0.0, 0.0, 0.0, 1.0]])) == 0


# -- costs -----------------------------------------------------------------------
def _python(code, **env):
    proc = subprocess.run([sys.executable, '-c', code],
                          env=dict(os.environ, PYTHONPATH=ROOT, **env),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout


def test_importing_and_controlling_loads_no_compiler():
    """A node (controllers, filter, scenario) never imports numba."""
    out = _python(
        'import sys\n'
        'from quad_cbf_ros.core.model import dynamics, plant\n'
        'from quad_cbf_ros.core.scenarios import (controllers, '
        'scenario, simulation)\n'
        'import numpy as np\n'
        'x = np.array([0, 0, 3, 0, 0, 0, 0, 0, 0, 1.0, 0, 0, 0])\n'
        'controllers.PDTracker()(1.0, x)\n'
        'controllers.HoverController()(1.0, x)\n'
        'print("numba" in sys.modules, "llvmlite" in sys.modules)\n')
    assert out.split() == ['False', 'False']


def test_without_numba_the_kernels_are_plain_python():
    out = _python(
        'import sys\n'
        'from quad_cbf_ros.core.model import kernels\n'
        'from quad_cbf_ros.core.scenarios import scenario, simulation\n'
        's = scenario.load_scenario("spiral").with_overrides(duration_s=0.05)\n'
        'simulation.run_offline(s)\n'
        'print(kernels.kernels().compiled, "numba" in sys.modules)\n',
        QUAD_CBF_JIT='0')
    assert out.split() == ['False', 'False']


def test_a_numba_that_fails_to_compile_falls_back_to_python(monkeypatch):
    def broken():
        raise TypeError('cannot compile')

    monkeypatch.setattr(kernels, '_active', None)
    monkeypatch.setattr(kernels, '_jit_kernels', broken)
    monkeypatch.delenv(kernels.JIT_ENV, raising=False)
    with pytest.warns(RuntimeWarning, match='plain Python'):
        assert kernels.kernels().compiled is False
    monkeypatch.setattr(kernels, '_active', None)
    monkeypatch.setenv(kernels.JIT_ENV, '1')
    with pytest.raises(TypeError):
        kernels.kernels()
    monkeypatch.setattr(kernels, '_active', None)


def test_speed_benchmark_writes_its_json(tmp_path, capsys):
    bench = os.path.join(ROOT, 'bench')
    sys.path.insert(0, bench)
    try:
        import offline_speed
    finally:
        sys.path.remove(bench)
    path = tmp_path / 'speed.json'
    assert offline_speed.main(['--scenarios', 'spiral', 'spiral_paper',
                               '--duration-s', '0.2', '--repeat', '1',
                               '--json', str(path)]) == 0
    data = json.loads(path.read_text())
    names = [r['scenario'] for r in data['results']]
    assert names == ['spiral', 'spiral_paper']
    for r in data['results']:
        assert r['control_steps'] == 40 and r['rtf_best'] > 0.0
        assert r['pass_through_rtf_best'] > 0.0
        assert set(r['per_step_cpu_us']) == {
            'filter', 'filter_replayed', 'nominal', 'physics',
            'physics_reference_numpy', 'loop_and_log', 'total',
            'total_pass_through'}
    assert 'RTF' in capsys.readouterr().out
