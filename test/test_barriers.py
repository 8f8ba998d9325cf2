"""The barrier rows against derivatives of simulated trajectories."""

from math import factorial

import numpy as np
import pytest

from quad_cbf_ros.core.filter.barriers import (BarrierGains, BarrierModel, ecbf_coefficients,
                                               FACES, flat_derivatives, SafeBox)
from quad_cbf_ros.core.model.dynamics import rk4_step, State
from quad_cbf_ros.core.model.vehicle import IF750A

BOX = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
GAINS = BarrierGains()
H = 2e-3          # sample spacing of the finite differences, s
DT = 1e-4         # RK4 step inside each sample, s


def random_state(rng):
    return State.from_euler(
        rng.uniform([-0.8, -0.8, 2.5], [0.8, 0.8, 5.5]),
        rng.uniform(-1.5, 1.5, 3),
        rng.uniform([-1.2, -1.2, -3.0], [1.2, 1.2, 3.0]),
        rng.uniform(-4.0, 4.0, 3)).to_array()


def random_input(rng):
    return np.array([rng.uniform(0.0, 39.0), *rng.uniform(-5.13, 5.13, 2),
                     rng.uniform(-0.024, 0.024)])


def trajectory(x, u, n_side=4):
    """States at t = -n_side*H .. n_side*H, u held (RK4 forward/backward)."""
    fwd, bwd = [x], [x]
    for _ in range(n_side):
        for seq, sign in ((fwd, 1.0), (bwd, -1.0)):
            s = seq[-1]
            for _ in range(int(round(H / DT))):
                s = rk4_step(s, u, sign * DT, IF750A)
            seq.append(s)
    return np.array(bwd[::-1] + fwd[1:])


def derivatives(samples):
    """Return derivatives 0..4 at the centre by a degree-8 polynomial fit."""
    n = len(samples)
    t = (np.arange(n) - n // 2) * H
    coef = np.polynomial.polynomial.polyfit(t, samples, n - 1)
    return np.array([coef[k] * factorial(k) for k in range(5)])


def test_gamma_and_q_are_the_papers_matrices():
    p = [1.3, 4.1, 5.7, 2.9]
    gamma, q = ecbf_coefficients(p)
    p1, p2, p3, p4 = p
    assert np.allclose(gamma[2], [p1 * p2, p1 + p2, 1, 0, 0])
    assert np.allclose(gamma[3], [p1 * p2 * p3, p1 * p2 + p1 * p3 + p2 * p3,
                                  p1 + p2 + p3, 1, 0])
    e3 = p1 * p2 * p3 + p1 * p2 * p4 + p1 * p3 * p4 + p2 * p3 * p4
    e2 = p1 * p2 + p1 * p3 + p1 * p4 + p2 * p3 + p2 * p4 + p3 * p4
    assert np.allclose(gamma[4], [p1 * p2 * p3 * p4, e3, e2,
                                  p1 + p2 + p3 + p4, 1])
    assert np.allclose(q, [1, p1, p1 * p2, p1 * p2 * p3, p1 * p2 * p3 * p4])


@pytest.mark.parametrize('seed', range(6))
def test_flat_derivatives_match_a_simulated_trajectory(seed):
    """
    r'', r''', r'''' of eq. (5) vs finite differences of an RK4 run.

    Tolerances (relative to the magnitude of each derivative, plus a floor)
    come from the fit error of the degree-8 stencil with H = 2 ms: 1e-7 on
    the acceleration, 1e-5 on jerk, 1e-3 on snap.
    """
    rng = np.random.default_rng(seed)
    x, u = random_state(rng), random_input(rng)
    d = derivatives(trajectory(x, u)[:, 0:3])
    acc, jerk, snap = flat_derivatives(x, u, IF750A)
    assert np.allclose(d[0], x[0:3], atol=1e-12)
    assert np.allclose(d[1], x[3:6], atol=1e-9)
    for got, want, rel in ((acc, d[2], 1e-7), (jerk, d[3], 1e-5),
                           (snap, d[4], 1e-3)):
        scale = np.abs(want).max() + 1.0
        assert np.abs(got - want).max() <= rel * scale, (got, want)


@pytest.mark.parametrize('seed', range(4))
def test_v_family_recursion_along_a_trajectory(seed):
    """
    v_k = d/dt v_(k-1) + p_k v_(k-1) for every face, k = 1..4.

    d/dt v_(k-1) is a finite difference of the model's own v_(k-1) along an
    RK4 trajectory with u held; relative tolerance 1e-5 (1e-3 for k = 4,
    which differentiates the snap-free v_3 numerically).
    """
    rng = np.random.default_rng(100 + seed)
    x, u = random_state(rng), random_input(rng)
    model = BarrierModel(BOX, GAINS, IF750A)
    traj = trajectory(x, u)
    v = np.array([model.barrier_values(s, u) for s in traj])   # (9, 6, 5)
    dv = derivatives(v.reshape(len(traj), -1))[1].reshape(6, 5)
    p = GAINS.per_axis()
    for face in range(6):
        axis = face // 2
        for k in range(1, 5):
            want = dv[face, k - 1] + p[axis, k - 1] * v[4, face, k - 1]
            tol = (1e-3 if k == 4 else 1e-5) * (abs(want) + 1.0)
            assert abs(v[4, face, k] - want) <= tol, (FACES[face], k)


def test_lifted_rows_equal_the_bilinear_rows():
    rng = np.random.default_rng(7)
    model = BarrierModel(BOX, GAINS, IF750A)
    for _ in range(50):
        x, u = random_state(rng), random_input(rng)
        bv = model.barrier_values(x, u)
        g = model.row_values(x, u)
        for a in range(3):
            for j, k in enumerate((2, 3, 4)):
                i = 3 * a + j
                assert bv[2 * a, k] == pytest.approx(g[i] - model.row_lower[i],
                                                     abs=1e-9)
                assert bv[2 * a + 1, k] == pytest.approx(
                    model.row_upper[i] - g[i], abs=1e-9)
        sb = model.state_barriers(x)
        assert np.allclose(sb, bv[:, 0:2], atol=1e-12)


def test_box_and_gains_validation():
    with pytest.raises(ValueError, match='axis z'):
        SafeBox((0, 0, 5), (1, 1, 5))
    with pytest.raises(ValueError, match='safe_box.min'):
        SafeBox((0, 0), (1, 1, 1))
    with pytest.raises(ValueError, match='gains.p_z'):
        BarrierGains(p_z=(1, 2, 0, 4))
    with pytest.raises(ValueError, match='gains.p_xy'):
        BarrierGains(p_xy=(1, 2, 3))
    assert BOX.violation((0, 0, 4)) == 0.0
    assert BOX.violation((1.3, 0, 6.4)) == pytest.approx(0.5)
