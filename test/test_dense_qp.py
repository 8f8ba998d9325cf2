"""
The dense solver (``solver='dense'``, the default) and the compiled step.

* :func:`qp_solve` against DAQP on thousands of the filter's own QPs
  (recorded from steps on random states: active, degenerate, relaxed, the
  rotor regions and the input box), and on hand-made degenerate ones;
* the step (:func:`filter_step`, one implementation) on the dense solver
  against the same step handed DAQP or OSQP for the same assembled QPs:
  the same statuses and commands, with and without the observer, rotors
  and input box, the rate barrier and the flip gate;
* without numba the same source gives the same answers, bit for bit;
* a process after the first loads the machine code from numba's cache.
"""

from dataclasses import replace
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from quad_cbf_ros.core.filter import dense_qp as dq
from quad_cbf_ros.core.filter import kernel as fk
from quad_cbf_ros.core.filter import qp
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.dynamics import State

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BOX = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
K = fk.kernels()


def random_pairs(rng, n, wild=False):
    """States in (or near) the box and nominal commands, as the tests draw them."""
    out = []
    for _ in range(n):
        if wild:
            x = State.from_euler(rng.uniform([-1.2, -1.2, 1.8], [1.2, 1.2, 6.2]),
                                 rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3),
                                 rng.uniform(-6, 6, 3)).to_array()
        else:
            x = State.from_euler(rng.uniform([-0.95, -0.95, 2.05], [0.95, 0.95, 5.95]),
                                 rng.uniform(-1.0, 1.0, 3), rng.uniform(-0.6, 0.6, 3),
                                 rng.uniform(-2, 2, 3)).to_array()
        u0 = np.array([rng.uniform(-5, 45), *rng.uniform(-6, 6, 2),
                       rng.uniform(-0.05, 0.05)])
        out.append((x, u0))
    return out


def recorded_qps():
    """Return the QPs the filter hands DAQP on random steps (rotors and box)."""
    pytest.importorskip('daqp')
    rec = []

    class Recorder(qp.DaqpBackend):
        def solve(self, p, q, a, lower, upper):
            sol = super().solve(p, q, a, lower, upper)
            rec.append((p.copy(), q.copy(), a.copy(), lower.copy(),
                        upper.copy(), sol))
            return sol

    rng = np.random.default_rng(5)
    for im in ('rotors', 'box'):
        for wild in (False, True):
            cfg = FilterConfig(box=BOX, solver='daqp', input_model=im)
            mask = SafetyFilter(cfg)._a_qp != 0.0
            f = SafetyFilter(cfg, backend=Recorder(6, mask))
            for x, u0 in random_pairs(rng, 500, wild):
                f.step(x, u0)
    return rec


@pytest.fixture(scope='module')
def qps():
    return recorded_qps()


def test_the_solver_is_exact_on_the_filters_qps(qps):
    assert len(qps) > 3000
    hint = np.zeros(6, dtype=np.int64)
    act = np.zeros(6, dtype=np.int64)
    n_hint = 0
    worse = 0
    for p, q, a, lo, hi, sol in qps:
        x = np.empty(6)
        status, iters, n_act = K.qp_solve(p, q, a, lo, hi, a.shape[0], 500, x,
                                          hint, n_hint, act)
        assert sol.status is qp.QPStatus.SOLVED
        assert status == dq.SOLVED and iters < 100
        g = a @ x
        scale = 1.0 + np.abs(a) @ np.abs(x)
        # feasible to rounding (DAQP's own answers miss by up to ~1e-6)
        assert np.all(g >= lo - 1e-11 * scale) and np.all(g <= hi + 1e-11 * scale)

        def cost(z):
            return 0.5 * z @ (p * z) + q @ z

        # the optimum: no worse than DAQP's (which may be infeasible by a
        # hair and so cheaper by as little), and equal to it
        assert cost(x) <= cost(sol.x) + 1e-7 * (1.0 + abs(cost(sol.x)))
        worse += cost(x) > cost(sol.x) + 1e-12 * (1.0 + abs(cost(sol.x)))
        assert np.abs(x - sol.x).max() <= 1e-3 * (1.0 + np.abs(sol.x).max())
        hint, n_hint = act.copy(), n_act          # warm start the next one
    assert worse <= 0.02 * len(qps)


def test_the_hint_changes_the_path_not_the_answer(qps):
    rng = np.random.default_rng(2)
    for k in rng.choice(len(qps), 300, replace=False):
        p, q, a, lo, hi, _ = qps[k]
        m = a.shape[0]
        x0, x1 = np.empty(6), np.empty(6)
        act = np.zeros(6, dtype=np.int64)
        K.qp_solve(p, q, a, lo, hi, m, 500, x0, act, 0, act)
        codes = rng.integers(0, 2 * m, 6)     # any rows, any sides
        assert K.qp_solve(p, q, a, lo, hi, m, 500, x1, codes, 6, act)[0] == dq.SOLVED
        assert np.abs(x1 - x0).max() <= 1e-9 * (1.0 + np.abs(x0).max())


# (x, u0) of four consecutive property-test examples on the asymmetric frame
HINT_SEQUENCE = [
    ([-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305,
      -1.1371256963407546, 0.025, 0.5058382693209403, 8.490963149339758e-305,
      -0.862628335548048, -4.902068811112585e-305, -1.2747684830594906e-167, 2.069373648218077,
      -0.024],
     [-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305]),
    ([-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305,
      -1.1371256963407546, 0.025, -1.0, -1.5478606171083683e-44, 0.0, -3.6432761990262987e-304,
      -1.2747684830594906e-167, 2.069373648218077, -0.024],
     [-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305]),
    ([-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305,
      -1.1371256963407546, 0.025, -1.0, -1.5478606171083683e-44, 0.0, -3.6432761990262987e-304,
      -4.970579948787262e-305, -1.1371256963407546, 0.025],
     [-0.1364315982992368, -2.1117709793653767e-45, 5.124746421402621, -4.970579948787262e-305]),
    ([0.03987639058187953, -3.940812127706583e-168, 2.558302819266941, -0.20787813562765267,
      0.6997710607194891, -0.4958536196834391, -0.80591779170563, -0.5913951508007164,
      -3.1927499626983224e-158, 0.027354864681052856, 4.0, 1.9209813119058573e-61,
      6.049403960721167e-276],
     [37.89215507368589, 6.28893849092937e-96, -1.0242611665961867, -2.60207409148579e-84]),
]


def test_a_hint_that_ends_infeasible_is_solved_again_without_it():
    """
    A property test's sequence on an asymmetric frame, once a fallback.

    After three relaxed steps the last active set, tried first on the
    fourth step's QP (nearly dependent rotor rows), made the hinted path end
    "primal infeasible" on a feasible QP; the step fell back. The unhinted
    path solves it: the fourth step is the answer of a filter without a
    hint, to rounding.
    """
    from quad_cbf_ros.core.model.vehicle import IF750A
    veh = replace(IF750A, rotor_positions_m=((0.6, 0.05), (-0.02, 0.45),
                                             (-0.5, -0.03), (0.04, -0.55)),
                  km_over_kf_m=2.0e-3, rotor_thrust_min_n=0.3,
                  rotor_thrust_max_n=11.0)
    cfg = FilterConfig(box=BOX, vehicle=veh, solver='dense')
    filt = SafetyFilter(cfg)
    for i, (x, u0) in enumerate(HINT_SEQUENCE):
        if i == len(HINT_SEQUENCE) - 1:
            # the state a fresh filter needs to fly the same recovery: the
            # recovery under way and the backup variant chosen for it
            pb = filt._predictive
            before = (filt._recovering, pb.choice, pb._since)
        res = filt.step(np.array(x), np.array(u0))
        assert res.status is not FilterStatus.FALLBACK, res.solver_message
    fresh = SafetyFilter(cfg)
    fresh._recovering, fresh._predictive.choice, fresh._predictive._since = before
    ref = fresh.step(np.array(HINT_SEQUENCE[-1][0]), np.array(HINT_SEQUENCE[-1][1]))
    assert res.status is ref.status
    assert np.abs(res.command - ref.command).max() <= 1e-9 * (1.0 + np.abs(ref.command).max())


def test_a_dense_failure_is_rescued_by_daqp():
    """
    An inverted vehicle 0.5 m above the floor, asymmetric frame: no rescue needed.

    The dense solver once reported this step's (feasible) QP infeasible
    and the compiled step handed the rows to DAQP (found by the
    realizability property test). A row the active rows decide is now held
    (dense_qp's docstring): the dense solver itself finds DAQP's least
    relaxation; the step is relaxed, not rescued nor a fallback, with or
    without the rescue, and its command realizable.
    """
    if 'daqp' not in qp.available_backends():
        pytest.skip('daqp not installed')
    from quad_cbf_ros.core.model.vehicle import IF750A
    veh = replace(IF750A, rotor_positions_m=((0.6, 0.05), (-0.02, 0.45),
                                             (-0.5, -0.03), (0.04, -0.55)),
                  km_over_kf_m=2.0e-3, rotor_thrust_min_n=0.3,
                  rotor_thrust_max_n=11.0)
    x = np.array([0.0, 0.0, 2.5, 0.0, 0.0, 0.0, 0.9544764364125844,
                  0.2982738863789326, 0.0027241581344718984, 0.0, 0.0, 0.0, 0.0])
    u0 = np.array([0.0, 1.0, 0.0, 0.0])
    ref = SafetyFilter(FilterConfig(box=BOX, vehicle=veh, solver='daqp',
                                    recovery='least_violation')).step(x, u0)
    for recovery in ('least_violation', 'backup'):
        res = SafetyFilter(FilterConfig(box=BOX, vehicle=veh, solver='dense',
                                        recovery=recovery)).step(x, u0)
        assert res.status is FilterStatus.RELAXED and not res.rescued
        assert veh.rotor_violation(res.command) <= 1e-6
        if recovery == 'least_violation':
            assert res.slack_m == pytest.approx(ref.slack_m, rel=1e-6)
    off = SafetyFilter(FilterConfig(box=BOX, vehicle=veh, solver='dense',
                                    exact_rescue=False)).step(x, u0)
    assert off.status is FilterStatus.RELAXED and not off.rescued


def solve(p, q, a, lo, hi):
    x = np.empty(len(p))
    act = np.zeros(len(p), dtype=np.int64)
    status, _, _ = K.qp_solve(np.asarray(p, float), np.asarray(q, float),
                              np.ascontiguousarray(a, float), np.asarray(lo, float),
                              np.asarray(hi, float), len(lo), 50, x, act, 0, act)
    return status, x


def test_degenerate_and_infeasible_qps():
    big = qp.INF
    # min |z - (3, 3)|^2: an equality, a duplicate row, a dependent row
    a = [[1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [2.0, 2.0], [0.0, 1.0]]
    status, x = solve([2, 2], [-6, -6], a, [1.0, -big, -big, -big, -big],
                      [1.0, 2.0, 2.0, 4.0, big])
    assert status == dq.SOLVED and np.allclose(x, (1.0, 1.0), atol=1e-12)
    # three rows through one vertex in 2-D (degenerate)
    a = [[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]
    status, x = solve([2, 2], [-6, -6], a, [-big] * 3, [0.0, 0.0, 0.0])
    assert status == dq.SOLVED and np.allclose(x, 0.0, atol=1e-12)
    # infeasible: z >= 1 and z <= 0; an all-zero row that cannot hold
    assert solve([2.0], [0.0], [[1.0], [1.0]], [1.0, -big], [big, 0.0])[0] == \
        dq.INFEASIBLE
    assert solve([2.0, 2.0], [0.0, 0.0], [[0.0, 0.0]], [1.0], [big])[0] == \
        dq.INFEASIBLE
    # the iteration limit is reported as such
    a = np.eye(2)
    x = np.empty(2)
    act = np.zeros(2, dtype=np.int64)
    assert K.qp_solve(np.ones(2), -np.ones(2) * 5, a, np.full(2, -big),
                      np.zeros(2), 2, 1, x, act, 0, act)[0] == dq.MAX_ITER


def test_the_dense_backend_reports_failures_as_statuses():
    b = qp.DenseBackend(2, np.ones((2, 2), dtype=bool))
    sol = b.solve(np.array([2.0, 2.0]), np.zeros(2), np.array([[1.0, 0.0], [1.0, 0.0]]),
                  np.array([1.0, -qp.INF]), np.array([qp.INF, 0.0]))
    assert sol.status is qp.QPStatus.INFEASIBLE and sol.x is None
    sol = b.solve(np.array([2.0, 2.0]), np.zeros(2), np.array([[np.nan, 1.0], [0.0, 1.0]]),
                  np.array([0.0, 0.0]), np.array([1.0, 1.0]))
    assert sol.status is not qp.QPStatus.SOLVED


# -- the step on the dense solver against the step handed another solver ----

def assert_same_steps(cfg, pairs, other='daqp', tol=1e-9, share=0.005):
    """
    Step the default filter and the same one on solver ``other``; compare.

    Both run the one step (:func:`.kernel.filter_step`) on the same
    assembled QPs; only the solver differs. Two exact solvers agree to
    rounding, and a decision on a knife edge (a region end, two candidates
    of equal cost) can then go the other way: at most ``share`` of the
    steps may differ by more than ``tol`` (each a valid answer of its own
    status). With OSQP (tolerance 1e-6) ``tol`` must be wider. Returns the
    statuses seen.
    """
    if other == 'daqp' and 'daqp' not in qp.available_backends():
        pytest.skip('daqp not installed')
    fk_, fp = SafetyFilter(cfg), SafetyFilter(replace(cfg, solver=other))
    assert fk_._qp is None and fp._qp is not None
    seen = set()
    differ = 0
    for i, (x, u0, t) in enumerate(pairs):
        rk, rp = fk_.step(x, u0, t), fp.step(x, u0, t)
        seen.add(rk.status)
        assert rk.rescued is False and type(rk.slack_m) is float
        assert rk.rotor_violation_n <= 1e-6 or cfg.input_model == 'box'
        if rk.guarantee:
            assert rk.max_residual <= cfg.row_tolerance and rk.slack_m == 0.0
        if rk.status is not rp.status or np.abs(rk.command - rp.command).max() > tol:
            differ += 1
            continue
        assert rk.guarantee == rp.guarantee
        for name in ('slack_m', 'max_residual', 'rotor_violation_n', 'tightening_m'):
            assert getattr(rk, name) == pytest.approx(getattr(rp, name), rel=1e-6, abs=1e-8), name
            assert type(getattr(rk, name)) is float
        assert rk.disturbance_beyond_authority == rp.disturbance_beyond_authority
        assert np.allclose(rk.disturbance_n, rp.disturbance_n, atol=1e-8)
        assert np.allclose(rk.disturbance_bound_n, rp.disturbance_bound_n, atol=1e-8)
        assert np.allclose(rk.barriers, rp.barriers, atol=1e-7)
        assert rk.active_faces == rp.active_faces
    assert differ <= share * len(pairs), differ
    return seen


@pytest.mark.parametrize('input_model', ['rotors', 'box'])
@pytest.mark.parametrize('recovery', ['backup', 'least_violation'])
def test_the_dense_step_is_the_daqp_step(input_model, recovery):
    cfg = FilterConfig(box=BOX, input_model=input_model, recovery=recovery)
    assert cfg.solver == 'dense'
    rng = np.random.default_rng(7)
    pairs = random_pairs(rng, 600) + random_pairs(rng, 300, True)
    for x, u0 in pairs[:150]:               # near hover, inside
        x[:] = State.from_euler(rng.uniform([-0.5, -0.5, 3.0], [0.5, 0.5, 5.0]),
                                rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.05, 0.05, 3),
                                rng.uniform(-0.1, 0.1, 3)).to_array()
        u0[:] = (rng.normal(14.7, 0.5), *rng.normal(0.0, 0.01, 2), 0.0)
    pairs = [(x, u0, 0.005 * i if i % 3 else None)   # with and without t_s
             for i, (x, u0) in enumerate(pairs)]
    seen = assert_same_steps(cfg, pairs)
    assert {FilterStatus.PASS_THROUGH, FilterStatus.ACTIVE,
            FilterStatus.RELAXED} <= seen


@pytest.fixture(scope='module')
def barrel_roll_steps():
    """Return the barrel roll's states, times and nominals (offline, 8 s)."""
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.core.scenarios.simulation import run_offline
    sc = load_scenario('barrel_roll').with_overrides(duration_s=8.0)
    log = run_offline(sc)
    return sc.filter_config, list(zip(log.state, log.u_nom, log.t.tolist()))


@pytest.mark.parametrize('rows', ['rate and gate', 'rate', 'gate', 'box input'])
def test_the_dense_step_with_the_recoverability_rows(barrel_roll_steps, rows):
    cfg, pairs = barrel_roll_steps
    cfg = {'rate and gate': cfg,
           'rate': replace(cfg, flip_guard_tilt_deg=None),
           'gate': replace(cfg, rate_limit_rps=None),
           'box input': replace(cfg, input_model='box')}[rows]
    seen = assert_same_steps(cfg, pairs)
    assert FilterStatus.ACTIVE in seen


def test_a_handed_backend_solves_every_qp_of_the_step():
    cfg = FilterConfig(box=BOX, rate_limit_rps=14.0)
    f = SafetyFilter(cfg)
    assert f._qp is None              # the compiled dense solver
    x = State(position_m=(0.0, 0.0, 5.95), velocity_mps=(0.0, 0.0, 0.3)).to_array()
    u0 = np.array([25.0, 0.0, 0.0, 0.0])
    res = f.step(x, u0)
    assert res.status is FilterStatus.ACTIVE and res.guarantee and res.qp_iterations > 0
    calls = []

    class Counting(qp.DenseBackend):
        def solve(self, *args):
            sol = super().solve(*args)
            calls.append(sol.iterations)
            return sol

    handed = SafetyFilter(cfg, backend=Counting(6, f._a_qp != 0.0))
    again = handed.step(x, u0)
    assert again.status is FilterStatus.ACTIVE
    assert np.allclose(again.command, res.command, atol=1e-9)
    # every QP of the step went to the backend, none to the compiled solver
    assert len(calls) >= 1 and sum(calls) == again.qp_iterations


def test_osqp_solves_the_same_assembled_qp(barrel_roll_steps):
    """OSQP, the design's named solver, on the default step's QPs."""
    cfg, pairs = barrel_roll_steps
    # without the state times (no observer): OSQP's answers, within its
    # tolerance, would otherwise feed back through the observer's estimate
    pairs = [(x, u0, None) for x, u0, _ in pairs]
    seen = assert_same_steps(cfg, pairs, other='osqp', tol=1e-3, share=0.02)
    assert FilterStatus.ACTIVE in seen


def _run_digest(jit):
    code = (
        'import hashlib, numpy as np\n'
        'from quad_cbf_ros.core.filter import kernel as filter_kernel\n'
        'from quad_cbf_ros.core.scenarios.scenario import load_scenario\n'
        'from quad_cbf_ros.core.scenarios.simulation import run_offline\n'
        's = load_scenario("spiral").with_overrides(duration_s=3.0)\n'
        'log = run_offline(s)\n'
        'st = {str(v) for v in log.status}\n'
        'print(filter_kernel.kernels().compiled, sorted(st), '
        'hashlib.sha256(np.ascontiguousarray(log.u_safe).tobytes()).hexdigest())\n')
    env = dict(os.environ, PYTHONPATH=ROOT, QUAD_CBF_JIT=jit)
    proc = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout.split(maxsplit=1)


def test_without_numba_the_same_source_gives_the_same_commands():
    pytest.importorskip('numba')
    compiled, rest = _run_digest('1')
    plain, rest_plain = _run_digest('0')
    assert (compiled, plain) == ('True', 'False')
    assert rest == rest_plain          # statuses and commands, bit for bit
    assert 'active' in rest


def test_a_second_process_loads_the_compiled_step_from_the_cache():
    pytest.importorskip('numba')
    code = (
        'import json\n'
        'from quad_cbf_ros.core.filter.safety_filter import SafetyFilter\n'
        'f = SafetyFilter()\n'
        'k = f._kernel.filter_step\n'
        'print(json.dumps([f._kernel.compiled, sum(k.stats.cache_hits.values()),'
        ' sum(k.stats.cache_misses.values())]))\n')
    env = dict(os.environ, PYTHONPATH=ROOT, QUAD_CBF_JIT='1')
    runs = []
    for _ in range(2):
        proc = subprocess.run([sys.executable, '-c', code], env=env,
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    # the first may compile (a fresh checkout); the second must not
    assert runs[1] == [True, 1, 0]


def test_a_paper_scenario_keeps_osqp():
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    for name in ('spiral_paper', 'barrel_roll_paper'):
        cfg = load_scenario(name).filter_config
        assert cfg.solver == 'osqp' and cfg.input_model == 'box'
    assert load_scenario('spiral').filter_config.solver == 'dense'
    assert replace(FilterConfig(), solver='osqp').solver == 'osqp'


def test_a_numba_that_fails_to_compile_falls_back_to_plain_python(monkeypatch):
    from quad_cbf_ros.core import jit

    def broken(functions):
        raise TypeError('cannot compile')

    monkeypatch.setattr(jit, '_jit_all', broken)
    monkeypatch.delenv(jit.JIT_ENV, raising=False)
    with pytest.warns(RuntimeWarning, match='plain Python'):
        space = jit.compiled('test-broken', {'violation': fk.violation})
    assert space.compiled is False and space.violation is fk.violation
    monkeypatch.setenv(jit.JIT_ENV, '1')
    with pytest.raises(TypeError):
        jit.compiled('test-broken-strict', {'violation': fk.violation})
    monkeypatch.setenv(jit.JIT_ENV, '0')
    assert jit.compiled('test-off', {'violation': fk.violation}).compiled is False


def test_the_step_leaves_the_torque_box_whatever_the_solver(barrel_roll_steps):
    """After a step the filter's torque box is the rate barrier's, or the input box."""
    if 'daqp' not in qp.available_backends():
        pytest.skip('daqp not installed')
    cfg, pairs = barrel_roll_steps
    for rows in ({'flip_guard_tilt_deg': None}, {}):
        c = replace(cfg, **rows)
        fk_, fp = SafetyFilter(c), SafetyFilter(replace(c, solver='daqp'))
        for x, u0, t in pairs[::4]:
            rk, rp = fk_.step(x, u0, t), fp.step(x, u0, t)
            if rk.status is rp.status and np.allclose(rk.command, rp.command, atol=1e-9):
                assert fk_._tbox == fp._tbox
                assert fk_._gate_active == fp._gate_active


def test_a_row_the_active_rows_decide_is_held_not_a_certificate():
    """
    The QPs of the two cases above on qp_solve itself: solved on the first try.

    Recorded from the steps (DAQP solving them), each QP is solved hinted
    by the active set of the QP before, as the step hints it, and
    unhinted. Before the fix the hinted path of the sequence's fourth step
    and the unhinted path of the inverted vehicle's first QP ended
    INFEASIBLE at DAQP's optimum: a rotor row tight at a degenerate vertex
    evaluated violated by 5e-12 and, dependent on the six active rows with
    no multiplier to drop, was taken for a certificate. Now both paths end
    SOLVED, on DAQP's answers.
    """
    pytest.importorskip('daqp')
    from quad_cbf_ros.core.model.vehicle import IF750A
    veh = replace(IF750A, rotor_positions_m=((0.6, 0.05), (-0.02, 0.45),
                                             (-0.5, -0.03), (0.04, -0.55)),
                  km_over_kf_m=2.0e-3, rotor_thrust_min_n=0.3,
                  rotor_thrust_max_n=11.0)
    rec = []

    class Recorder(qp.DaqpBackend):
        def solve(self, p, q, a, lower, upper):
            sol = super().solve(p, q, a, lower, upper)
            rec.append((p.copy(), q.copy(), a.copy(), lower.copy(), upper.copy(), sol))
            return sol

    inverted = (np.array([0.0, 0.0, 2.5, 0.0, 0.0, 0.0, 0.9544764364125844,
                          0.2982738863789326, 0.0027241581344718984, 0.0, 0.0, 0.0, 0.0]),
                np.array([0.0, 1.0, 0.0, 0.0]))
    for recovery, pairs in (('backup', HINT_SEQUENCE), ('least_violation', [inverted])):
        cfg = FilterConfig(box=BOX, vehicle=veh, recovery=recovery)
        f = SafetyFilter(cfg, backend=Recorder(6, np.ones((40, 6), dtype=bool)))
        for x, u0 in pairs:
            f.step(np.array(x), np.array(u0))
    assert len(rec) > 40
    hint = np.zeros(6, dtype=np.int64)
    n_hint = 0
    for p, q, a, lo, hi, sol in rec:
        assert sol.status is qp.QPStatus.SOLVED
        for hinted in (True, False):
            x = np.empty(6)
            act = np.zeros(6, dtype=np.int64)
            status, _, n_act = K.qp_solve(p, q, a, lo, hi, a.shape[0], 500, x, hint.copy(),
                                          n_hint if hinted else 0, act)
            assert status == dq.SOLVED, (hinted, len(lo))
            assert np.abs(x - sol.x).max() <= 1e-4 * (1.0 + np.abs(sol.x).max())
            if hinted:
                next_hint, next_n = act.copy(), n_act
        hint, n_hint = next_hint, next_n


def test_every_compiled_kernel_is_stamped_with_all_its_source_files():
    """
    A change in any file of the step's kernels recompiles all of them.

    A caller's cached machine code contains its callees (the step holds
    the dense solver, the rows and the observer's update, from three other
    files); stamped with its own file alone, as numba does, it would keep
    running the old callee after that callee's file changed.
    """
    pytest.importorskip('numba')
    from quad_cbf_ros.core import jit
    if not K.compiled:
        pytest.skip('kernels not compiled here')
    files = {getattr(K, name).py_func.__code__.co_filename
             for name in ('filter_step', 'qp_solve', 'lifted_rows', 'observer_update')}
    assert len(files) == 4
    stamp = jit._cache['filter'].filter_step._cache._cache_file._source_stamp
    assert stamp[0] == 'quad_cbf_ros' and len(stamp[1]) == 64
    for name in ('qp_solve', 'lifted_rows', 'observer_update', '_attempt'):
        assert getattr(K, name)._cache._cache_file._source_stamp == stamp, name
