"""
The safety filter with the paper's input box: exactness, bounds, statuses.

These run ``input_model='box'`` (Table I's box, the paper's formulation);
test_rotor_filter.py covers the rotor input set, the default.
"""

from dataclasses import replace

from hypothesis import given, HealthCheck, settings
import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import BarrierModel, SafeBox
from quad_cbf_ros.core.filter.qp import available_backends, QPSolution, QPStatus
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.dynamics import State
from quad_cbf_ros.core.model.vehicle import IF750A
from scipy.optimize import linprog
from strategies import nominal_inputs, states_in

BOX = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
SOLVERS = [{'solver': 'dense'}, {'solver': 'osqp'},
           {'solver': 'osqp', 'exact_rescue': False}]
if 'daqp' in available_backends():
    SOLVERS.append({'solver': 'daqp'})
IDS = ['dense', 'osqp+rescue', 'osqp', 'daqp'][:len(SOLVERS)]
U_MIN = np.array(IF750A.u_min)
U_MAX = np.array(IF750A.u_max)
TOL = 1e-6      # largest accepted true-row violation (row units)


def make_filter(**kw):
    kw.setdefault('input_model', 'box')
    return SafetyFilter(FilterConfig(box=BOX, **kw))


def true_residual(x, u, box=BOX):
    """Largest violation of the rows, computed from barrier_values alone."""
    model = BarrierModel(box, FilterConfig().gains, IF750A)
    v = model.barrier_values(x, u)[:, 2:5]
    return max(0.0, float(-v.min()))


def lp_margin(x, box=BOX):
    """
    Largest uniform margin (m, scaled rows) any admissible u achieves.

    > 0: some u meets every true row strictly; < 0: no u meets them all.
    """
    filt = SafetyFilter(FilterConfig(box=box, input_model='box'))
    c, a = filt.model.lifted_rows(x)
    s = filt._inv_scale
    lo, hi = filt.model.row_lower, filt.model.row_upper
    a_s = a * s[:, None]
    # variables (f, wx, wy, t); maximise t
    rows, rhs = [], []
    for i in range(9):
        rows.append([*(-a_s[i]), 1.0])
        rhs.append((c[i] - lo[i]) * s[i])
        rows.append([*a_s[i], 1.0])
        rhs.append((hi[i] - c[i]) * s[i])
    for j in range(2):
        e = [0.0, 0.0]
        e[j] = 1.0
        rows.append([-U_MAX[1 + j], *e, 0.0])
        rhs.append(0.0)
        rows.append([U_MIN[1 + j], *(-np.array(e)), 0.0])
        rhs.append(0.0)
    res = linprog([0, 0, 0, -1.0], A_ub=rows, b_ub=rhs,
                  bounds=[(U_MIN[0], U_MAX[0]), (None, None), (None, None),
                          (None, 1.0)], method='highs')
    assert res.status == 0, res.message
    return -res.fun


def hover_state(z=4.0):
    return State(position_m=(0.0, 0.0, z)).to_array()


@pytest.mark.parametrize('kw', SOLVERS, ids=IDS)
def test_safe_nominal_passes_through_exactly(kw):
    f = make_filter(**kw)
    u0 = np.array([IF750A.hover_thrust_n, 0.01, -0.02, 0.003])
    res = f.step(hover_state(), u0)
    assert res.status is FilterStatus.PASS_THROUGH
    assert np.array_equal(res.command, u0)
    assert res.guarantee and res.slack_m == 0.0 and res.qp_iterations == 0


@pytest.mark.parametrize('kw', SOLVERS, ids=IDS)
def test_climbing_at_the_ceiling_is_regulated(kw):
    f = make_filter(**kw)
    x = State(position_m=(0.0, 0.0, 5.95), velocity_mps=(0.0, 0.0, 0.3)
              ).to_array()
    u0 = np.array([25.0, 0.0, 0.0, 0.0])
    res = f.step(x, u0)
    assert res.status is FilterStatus.ACTIVE
    assert res.guarantee
    assert res.command[0] < IF750A.hover_thrust_n          # brakes
    assert 'z_max' in res.active_faces
    assert true_residual(x, res.command) <= TOL
    assert res.barriers.shape == (6, 5)
    assert res.barriers[:, 2:].min() >= -TOL      # the enforced orders
    # v_1 = -z' + p_1 (z_max - z) < 0: this start lies outside C_1
    assert res.barriers[5, 1] == pytest.approx(-0.3 + 0.05)
    assert res.min_barrier == pytest.approx(-0.25)


@pytest.mark.parametrize('kw', SOLVERS, ids=IDS)
def test_leaving_fast_is_relaxed_and_reported(kw):
    f = make_filter(recovery='least_violation', **kw)
    x = State(position_m=(0.0, 0.0, 5.99), velocity_mps=(0.0, 0.0, 3.0)
              ).to_array()
    assert lp_margin(x) < 0.0                 # really no admissible command
    res = f.step(x, np.array([30.0, 0.0, 0.0, 0.0]))
    assert res.status is FilterStatus.RELAXED
    assert not res.guarantee
    assert res.slack_m > 0.0
    assert res.command[0] == pytest.approx(0.0, abs=1e-6)   # cuts thrust
    assert np.all(res.command >= U_MIN) and np.all(res.command <= U_MAX)


@pytest.mark.parametrize('kw', SOLVERS, ids=IDS)
def test_nominal_outside_the_input_box_is_filtered(kw):
    f = make_filter(**kw)
    u0 = np.array([60.0, 9.0, -9.0, 1.0])
    res = f.step(hover_state(), u0)
    assert res.status is not FilterStatus.PASS_THROUGH
    assert np.all(res.command >= U_MIN) and np.all(res.command <= U_MAX)
    assert res.command[3] == U_MAX[3]


def test_non_finite_input_is_refused():
    f = make_filter()
    with pytest.raises(ValueError, match='not finite'):
        f.step(hover_state(), [np.nan, 0, 0, 0])
    x = hover_state()
    x[3] = np.inf
    with pytest.raises(ValueError, match='not finite'):
        f.step(x, [10.0, 0, 0, 0])
    with pytest.raises(ValueError, match='expected x'):
        f.step(x[:12], [10.0, 0, 0, 0])


class _Broken:
    """A backend that always fails, as a crashed or diverged solver would."""

    def __init__(self, status):
        self.status = status

    def solve(self, *args):
        return QPSolution(self.status, None, 7, 0.0, 'broken on purpose')


@pytest.mark.parametrize('status', [QPStatus.ERROR, QPStatus.MAX_ITER,
                                    QPStatus.INFEASIBLE])
def test_solver_failure_gives_the_documented_fallback(status):
    f = SafetyFilter(FilterConfig(box=BOX, input_model='box', exact_rescue=False),
                     backend=_Broken(status))
    x = State(position_m=(0.0, 0.0, 5.9), velocity_mps=(0.0, 0.0, 0.5)
              ).to_array()
    u0 = np.array([30.0, 1.0, 0.0, 0.0])
    res = f.step(x, u0)
    assert res.status is FilterStatus.FALLBACK
    cands = [f.hover_command(), IF750A.clip(u0), np.zeros(4)]
    assert any(np.array_equal(res.command, c) for c in cands)
    assert np.all(np.isfinite(res.command))
    assert res.guarantee == (true_residual(x, res.command) <= TOL)
    assert 'broken on purpose' in res.solver_message


def test_osqp_backend_reports_garbage_as_a_status():
    from quad_cbf_ros.core.filter.qp import OsqpBackend
    b = OsqpBackend(2, np.ones((1, 2), dtype=bool))
    sol = b.solve(np.array([2.0, 2.0]), np.zeros(2), np.array([[np.nan, 1.0]]),
                  np.array([0.0]), np.array([1.0]))
    assert sol.status is not QPStatus.SOLVED and sol.x is None


def test_solvers_agree_on_active_steps():
    if len(SOLVERS) < 4:
        pytest.skip('daqp not installed')
    rng = np.random.default_rng(3)
    fo, fd = make_filter(solver='osqp', exact_rescue=False), \
        make_filter(solver='daqp')
    n_active = 0
    for _ in range(300):
        x = State.from_euler(rng.uniform([-0.9, -0.9, 2.1], [0.9, 0.9, 5.9]),
                             rng.uniform(-0.5, 0.5, 3),
                             rng.uniform(-0.3, 0.3, 3),
                             rng.uniform(-1, 1, 3)).to_array()
        u0 = np.array([rng.uniform(5, 30), *rng.uniform(-2, 2, 3)])
        ro, rd = fo.step(x, u0), fd.step(x, u0)
        if rd.status is FilterStatus.ACTIVE and ro.status is FilterStatus.ACTIVE \
                and 'maximum' not in ro.solver_message:
            n_active += 1
            w = np.array([1.0, 1.0, 1.0, 1.0])
            jo = float(w @ (ro.command - u0) ** 2)
            jd = float(w @ (rd.command - u0) ** 2)
            assert jo == pytest.approx(jd, rel=1e-2, abs=1e-3)
    assert n_active > 20


@pytest.mark.parametrize('kw', SOLVERS[-1:], ids=IDS[-1:])
def test_each_weighting_is_optimal_for_its_own_norm(kw):
    """
    Check that each weighting's answer is the best in its own norm.

    Weights (1,1,1,1) and (30,1,1,1): both answers are admissible for the
    other problem, so this checks optimality (to 1 %) and that the weights
    are used.
    """
    rng = np.random.default_rng(11)
    wa, wb = np.array([1.0, 1.0, 1.0, 1.0]), np.array([30.0, 1.0, 1.0, 1.0])
    fa = make_filter(weights=tuple(wa), **kw)
    fb = make_filter(weights=tuple(wb), **kw)
    checked = differ = 0
    for _ in range(400):
        x = State.from_euler(rng.uniform([-0.9, -0.9, 2.1], [0.9, 0.9, 5.9]),
                             rng.uniform(-0.3, 0.3, 3),
                             rng.uniform(-0.2, 0.2, 3),
                             rng.uniform(-1, 1, 3)).to_array()
        u0 = np.array([rng.uniform(5, 30), *rng.uniform(-3, 3, 2), 0.0])
        ra, rb = fa.step(x, u0), fb.step(x, u0)
        if not (ra.status is rb.status is FilterStatus.ACTIVE):
            continue
        checked += 1
        ja = lambda u: float(wa @ (u - u0) ** 2)   # noqa: E731
        jb = lambda u: float(wb @ (u - u0) ** 2)   # noqa: E731
        assert ja(ra.command) <= ja(rb.command) * 1.01 + 1e-6
        assert jb(rb.command) <= jb(ra.command) * 1.01 + 1e-6
        differ += not np.allclose(ra.command, rb.command, atol=1e-3)
    assert checked > 20 and differ > 5


# -- properties over random states in the safe set -------------------------

state_strategy = states_in(BOX)
input_strategy = nominal_inputs()


@pytest.mark.parametrize('kw', SOLVERS, ids=IDS)
@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(x=state_strategy, u0=input_strategy)
def test_filter_properties(kw, x, u0):
    f = _FILTERS.setdefault(repr(kw), make_filter(**kw))
    res = f.step(x, u0)
    cmd = res.command
    assert cmd.shape == (4,) and np.all(np.isfinite(cmd))
    assert np.all(cmd >= U_MIN) and np.all(cmd <= U_MAX)
    resid = true_residual(x, cmd)
    if res.status is FilterStatus.FALLBACK:
        # plain OSQP may stop short (iteration limit) on the degenerate or
        # infeasible QPs; with the exact rescue or DAQP it must not.
        assert kw.get('exact_rescue') is False, res.solver_message
        assert res.guarantee == (resid <= TOL)
    elif res.guarantee:
        assert resid <= TOL
        assert res.slack_m == 0.0
    else:
        assert res.status is FilterStatus.RELAXED
        assert res.slack_m > 0.0
        # relaxed only when no admissible command meets the rows
        assert lp_margin(x) < 1e-7
    in_box = np.all(u0 >= U_MIN) and np.all(u0 <= U_MAX)
    if in_box and true_residual(x, u0) == 0.0:
        assert res.status is FilterStatus.PASS_THROUGH
        assert np.array_equal(cmd, u0)


_FILTERS = {}


def test_config_validation_names_the_field():
    for kw, needle in [({'weights': (1, 1, 1)}, 'weights'),
                       ({'weights': (1, 0, 1, 1)}, 'weights'),
                       ({'slack_penalty': -1.0}, 'slack_penalty'),
                       ({'margin_m': -0.1}, 'margin_m'),
                       ({'margin_m': 1.5}, 'margin_m'),
                       ({'solver': 'cvx'}, 'solver'),
                       ({'max_iterations': 0}, 'max_iterations'),
                       ({'buffer_m': -1e-3}, 'buffer_m')]:
        with pytest.raises(ValueError, match=needle):
            FilterConfig(box=BOX, **kw)


def test_margin_shrinks_the_enforced_box():
    f = make_filter(margin_m=0.2)
    assert f.box.max_m == pytest.approx((0.8, 0.8, 5.8))
    x = State(position_m=(0.0, 0.0, 5.75), velocity_mps=(0.0, 0.0, 0.2)
              ).to_array()
    res = f.step(x, np.array([20.0, 0.0, 0.0, 0.0]))
    assert res.status is not FilterStatus.PASS_THROUGH
    assert replace(f.config, margin_m=0.0).effective_box() == BOX
