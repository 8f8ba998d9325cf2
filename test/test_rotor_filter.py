"""
The safety filter on the rotor input set (``input_model='rotors'``, default).

Every returned command must be one the four rotors can make (thrusts in
range to 1e-6 N, checked on ``A^-1 u``) and lie in the input box; a step is
relaxed only when an LP over the rotor set proves that no realizable command
meets the rows (:func:`quad_cbf_ros.core.filter.feasibility.row_margin`); the rest
as for the input box.
"""

from dataclasses import replace

from hypothesis import example, given, HealthCheck, settings, strategies as st
import numpy as np
import pytest
from quad_cbf_ros.core.filter.barriers import BarrierGains, BarrierModel, SafeBox
from quad_cbf_ros.core.filter.feasibility import row_margin
from quad_cbf_ros.core.filter.qp import available_backends
from quad_cbf_ros.core.filter.rotor_set import RotorInputSet
from quad_cbf_ros.core.filter.safety_filter import FilterConfig, FilterStatus, SafetyFilter
from quad_cbf_ros.core.model.dynamics import State
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout, VehicleParams
from scipy.optimize import linprog
from strategies import nominal_inputs, states_in

BOX = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
GAINS = BarrierGains()
TOL_N = 1e-6     # a rotor thrust may be this far outside its range, N
TOL = 1e-6       # largest accepted true-row violation (row units)
SOLVERS = ['dense', 'osqp'] + (['daqp'] if 'daqp' in available_backends() else [])


def x_layout():
    pos, dirs = quad_layout('x', 0.4)
    return replace(IF750A, rotor_positions_m=pos, rotor_directions=dirs)


def asymmetric():
    """Return a '+'-like frame with unequal arms and drag, a raised idle thrust."""
    return replace(IF750A, rotor_positions_m=((0.6, 0.05), (-0.02, 0.45),
                                              (-0.5, -0.03), (0.04, -0.55)),
                   km_over_kf_m=2.0e-3, rotor_thrust_min_n=0.3,
                   rotor_thrust_max_n=11.0)


GEOMETRIES = {'plus': IF750A, 'x': x_layout(), 'asymmetric': asymmetric()}


def in_box(u, vehicle):
    return bool(np.all(u >= np.array(vehicle.u_min) - 1e-12)
                and np.all(u <= np.array(vehicle.u_max) + 1e-12))


def true_residual(x, u, vehicle):
    model = BarrierModel(BOX, GAINS, vehicle)
    return max(0.0, float(-model.barrier_values(x, u)[:, 2:5].min()))


# -- the projection of the rotor set ----------------------------------------

@pytest.mark.parametrize('name', sorted(GEOMETRIES))
def test_projection_is_exactly_the_set_with_some_yaw_torque(name):
    """(f, tx, ty) meets the projected rows iff some tau_z makes it realizable."""
    veh = GEOMETRIES[name]
    rot = RotorInputSet(veh)
    rng = np.random.default_rng(4)
    inv = veh.allocation_inverse()
    agree = inside = 0
    for _ in range(400):
        p = np.array([rng.uniform(0, 42), *rng.uniform(-6, 6, 2)])
        proj = float((rot.proj_g @ p - rot.proj_c).max())
        # LP over tau_z (within its box): largest uniform rotor margin
        rows = [[-inv[i, 3], 1.0] for i in range(4)] + \
               [[inv[i, 3], 1.0] for i in range(4)]
        base = inv[:, 0:3] @ p
        rhs = list(base - veh.rotor_thrust_min_n) + \
            list(veh.rotor_thrust_max_n - base)
        res = linprog([0.0, -1.0], A_ub=rows, b_ub=rhs,
                      bounds=[(veh.u_min[3], veh.u_max[3]), (None, 50.0)],
                      method='highs')
        margin = -res.fun
        if abs(margin) > 1e-6 and abs(proj) > 1e-6:
            agree += (margin > 0) == (proj < 0)
            inside += margin > 0
        z_lo, z_hi = rot.yaw_interval(*p)
        z_lo, z_hi = max(z_lo, veh.u_min[3]), min(z_hi, veh.u_max[3])
        assert (z_lo <= z_hi + 1e-9) == (proj <= 1e-9)
    assert agree >= 390 and inside > 20


def test_plus_frame_rows_are_pair_sums_and_the_torque_box():
    rot = RotorInputSet(IF750A)
    assert rot.rows == 12
    # |tau_x|, |tau_y| <= L (f_max - f_min) = 5.13 N m: exactly Table I's box
    lin = [(g, c) for g, c in zip(rot.proj_g, rot.proj_c) if g[0] == 0.0]
    assert len(lin) == 4
    for g, c in lin:
        assert c / np.abs(g).max() == pytest.approx(5.13, rel=1e-12)


# -- properties of the filter ----------------------------------------------

state_strategy = states_in(BOX)
input_strategy = nominal_inputs()
_FILTERS = {}


def _filter(name, solver):
    key = (name, solver)
    if key not in _FILTERS:
        _FILTERS[key] = SafetyFilter(FilterConfig(
            box=BOX, gains=GAINS, vehicle=GEOMETRIES[name], solver=solver))
    return _FILTERS[key]


@pytest.mark.parametrize('solver', SOLVERS)
@settings(max_examples=120, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=st.sampled_from(sorted(GEOMETRIES)), x=state_strategy,
       u0=input_strategy)
# found on a fresh clone: relaxed where the 48-segment LP bound was +0.85 mm
@example(name='plus', x=np.array([0.0, 0.0, 4.0, 0.0, 0.35351562, 1.0, 0.0, 0.0,
                                  0.9701425, 0.24253563, 3.828125, 0.0, 3.875]),
         u0=np.zeros(4))
def test_every_command_is_realizable(solver, name, x, u0):
    veh = GEOMETRIES[name]
    f = _filter(name, solver)
    res = f.step(x, u0)
    cmd = res.command
    assert cmd.shape == (4,) and np.all(np.isfinite(cmd))
    assert veh.rotor_violation(cmd) <= TOL_N, veh.rotor_thrusts(cmd)
    assert in_box(cmd, veh)
    assert res.rotor_violation_n <= TOL_N
    resid = true_residual(x, cmd, veh)
    assert res.status is not FilterStatus.FALLBACK, res.solver_message
    if res.guarantee:
        assert resid <= TOL
        assert res.slack_m == 0.0
    else:
        assert res.status is FilterStatus.RELAXED
        assert res.slack_m > 0.0
        # relaxed only when no realizable command meets the rows. The LP
        # is an outer bound, the finer its thrust segments the tighter: 48
        # segments first, 1000 when those leave a margin (a case hypothesis
        # found on a fresh clone: +0.85 mm at 48, -2.7 mm at 1000)
        model = BarrierModel(BOX, GAINS, veh)
        margin = row_margin(x, model, veh)
        if margin >= 1e-6:
            margin = row_margin(x, model, veh, segments=1000)
        assert margin < 1e-6
    if in_box(u0, veh) and veh.rotor_violation(u0) == 0.0 and \
            true_residual(x, u0, veh) == 0.0:
        assert res.status is FilterStatus.PASS_THROUGH
        assert np.array_equal(cmd, u0)


def test_an_unrealizable_nominal_is_not_passed_and_yaw_gives_way():
    """
    A nominal the box passes but the rotors cannot make: roll is kept.

    At 4 N of thrust, 1.5 N m of roll torque takes rotor 2 at 2.85 N and
    rotor 4 off, which leaves no room for the nominal's yaw torque: the
    filter keeps thrust and roll torque exactly and gives the yaw torque
    the most the rotors allow (here even of the other sign).
    """
    big = SafeBox((-4, -4, 2), (4, 4, 13))
    x = State(position_m=(0.0, 0.0, 7.0)).to_array()
    u0 = np.array([4.0, 1.5, 0.0, 0.02])
    assert not IF750A.is_realizable(u0)
    box = SafetyFilter(FilterConfig(box=big, input_model='box'))
    assert box.step(x, u0).status is FilterStatus.PASS_THROUGH
    f = SafetyFilter(FilterConfig(box=big))
    res = f.step(x, u0)
    assert res.status is FilterStatus.ACTIVE and res.guarantee
    assert IF750A.rotor_violation(res.command) <= TOL_N
    assert res.command[0:3] == pytest.approx(u0[0:3], abs=1e-6)
    lo, hi = RotorInputSet(IF750A).yaw_interval(*res.command[0:3])
    assert hi < 0.0
    assert res.command[3] == pytest.approx(hi, abs=1e-9)
    # with authority to spare the yaw torque passes as it is
    u1 = np.array([4.0, 0.3, 0.0, 0.002])
    assert f.step(x, u1).status is FilterStatus.PASS_THROUGH


def test_zero_thrust_means_zero_torque():
    # leaving fast through the ceiling: the least relaxation cuts the
    # thrust, and the rotors are off: no torque either
    f = SafetyFilter(FilterConfig(box=BOX, recovery='least_violation'))
    x = State(position_m=(0.0, 0.0, 5.99), velocity_mps=(0.0, 0.0, 3.0)
              ).to_array()
    res = f.step(x, np.array([30.0, 2.0, -1.0, 0.01]))
    assert res.status is FilterStatus.RELAXED and not res.guarantee
    assert np.array_equal(res.command, np.zeros(4))


def test_the_rotor_set_must_reach_the_thrust_box():
    veh = replace(IF750A, u_min=(40.0, -5.13, -5.13, -0.024),
                  u_max=(45.0, 5.13, 5.13, 0.024))
    with pytest.raises(ValueError, match='input_model'):
        SafetyFilter(FilterConfig(box=BOX, vehicle=veh))
    with pytest.raises(ValueError, match='input_model'):
        FilterConfig(box=BOX, input_model='rotor')


def test_vehicle_geometry_is_validated_by_name():
    for kw, needle in [({'rotor_positions_m': ((0.5, 0.0),) * 4},
                        'rotor_positions_m'),
                       ({'rotor_positions_m': ((0.5, 0.0), (0.0, 0.5))},
                        'rotor_positions_m'),
                       ({'rotor_directions': (1, 1, 1, 1)}, 'rotor_positions_m'),
                       ({'rotor_directions': (1, -1, 2, -1)}, 'rotor_directions'),
                       ({'rotor_thrust_min_n': -0.1}, 'rotor_thrust_min_n'),
                       ({'rotor_thrust_max_n': 0.0}, 'rotor_thrust_max_n'),
                       ({'km_over_kf_m': 0.0}, 'km_over_kf_m'),
                       ({'motor_time_constant_s': -0.01},
                        'motor_time_constant_s')]:
        with pytest.raises(ValueError, match=needle):
            VehicleParams(**kw)


def test_allocation_is_equation_three():
    a = IF750A.allocation_matrix()
    arm, k = 5.13 / 9.75, 0.024 / 19.5
    f = np.array([1.0, 2.0, 3.0, 4.0])
    f_t, tx, ty, tz = a @ f
    assert f_t == pytest.approx(10.0)
    assert tx == pytest.approx(arm * (2.0 - 4.0))
    assert ty == pytest.approx(arm * (3.0 - 1.0))
    assert tz == pytest.approx(k * (1.0 - 2.0 + 3.0 - 4.0))
    assert np.allclose(IF750A.rotor_thrusts(a @ f), f)
    # Table I's box corners need rotor thrusts outside [0, 9.75] N
    assert IF750A.rotor_violation([39.0, 5.13, 0.0, 0.0]) > 1.0
    assert IF750A.rotor_violation([0.0, 0.0, 0.0, 0.024]) > 1.0
    assert IF750A.is_realizable([IF750A.hover_thrust_n, 0.0, 0.0, 0.0])


# -- the mixer of the recovery -------------------------------------------------

@pytest.mark.parametrize('name', sorted(GEOMETRIES))
def test_attitude_priority_gives_thrust_for_torque(name):
    """
    At full thrust no torque is left: the attitude-first mixer lowers it.

    The thrust-first mixer keeps the asked thrust and scales the torque to
    zero at full thrust; the attitude-first one keeps the roll/pitch torque
    whenever some thrust makes it, at the thrust nearest the one asked, and
    otherwise keeps the largest fraction of it that any thrust makes.
    """
    veh = GEOMETRIES[name]
    rs = RotorInputSet(veh)
    # the most thrust with no roll/pitch torque (all rotors at their top
    # on a symmetric frame)
    f_max = rs._thrust_window(0.0, 0.0, 0.0, *rs.thrust_range)[1]
    u = np.array([f_max, 1.0, -0.6, 0.0])
    thrust_first = rs.allocate(u)
    assert thrust_first[0] == pytest.approx(f_max, abs=1e-9)
    assert abs(thrust_first[1]) + abs(thrust_first[2]) < 1e-6
    out = rs.allocate(u, priority='attitude')
    assert veh.rotor_violation(out) <= TOL_N
    assert out[1:3] == pytest.approx(u[1:3], abs=1e-9)
    # the thrust moved only as far as the torque needs: to the top of the
    # thrusts that make it
    lo, hi = rs._thrust_window(1.0, u[1], u[2], *rs.thrust_range)
    assert lo <= hi < f_max - 0.1
    assert out[0] == pytest.approx(hi, abs=1e-9)
    # a torque no thrust makes: the largest realizable fraction, direction kept
    huge = np.array([0.5 * f_max, 40.0, 25.0, 0.0])
    out = rs.allocate(huge, priority='attitude')
    assert veh.rotor_violation(out) <= TOL_N
    s = out[1] / huge[1]
    assert 0.0 < s < 1.0 and out[2] == pytest.approx(s * huge[2], rel=1e-9)
    lo, hi = rs._thrust_window(s * (1.0 + 1e-6), huge[1], huge[2], *rs.thrust_range)
    assert lo > hi
    with pytest.raises(ValueError, match='priority'):
        rs.allocate(u, priority='yaw')
