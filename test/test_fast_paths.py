"""Per-tick shortcuts compute exactly what the plain numpy code computed."""

import numpy as np
import pytest

from quad_cbf_ros.core.filter.recovery import _cross
from quad_cbf_ros.core.model.rotation import rotation_matrix


def test_cross_is_np_cross_bit_for_bit():
    rng = np.random.default_rng(0)
    for _ in range(20000):
        a = rng.normal(size=3) * 10.0 ** rng.integers(-4, 4)
        b = rng.normal(size=3) * 10.0 ** rng.integers(-4, 4)
        assert np.array_equal(_cross(a, b), np.cross(a, b))


def test_pybullet_step_is_the_rotate_with_numpy_step_bit_for_bit():
    p = pytest.importorskip('pybullet')
    from quad_cbf_ros.core.model.dynamics import State
    from quad_cbf_ros.core.model.vehicle import IF750A
    from quad_cbf_ros.sim.pybullet_sim import PyBulletQuadSim
    start = State.from_euler((0.0, 0.0, 3.0), (0.2, -0.1, 0.0), (0.3, -0.2, 0.5),
                             (1.0, -2.0, 0.5))
    rng = np.random.default_rng(2)
    with PyBulletQuadSim(IF750A, start, actuator='wrench') as fast, \
            PyBulletQuadSim(IF750A, start, actuator='wrench') as ref:
        cid, body = ref.client_id, ref._body
        for _ in range(200):
            u = np.array([rng.uniform(0.0, 30.0), *rng.uniform(-1.0, 1.0, size=2),
                          rng.uniform(-0.02, 0.02)])          # in the input box
            x_fast = fast.step(u, 5)
            for _ in range(5):                    # the loop as it was
                pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
                rot = rotation_matrix(quat)
                p.applyExternalForce(body, -1, (rot @ np.array([0.0, 0.0, u[0]])).tolist(),
                                     pos, p.WORLD_FRAME, physicsClientId=cid)
                p.applyExternalTorque(body, -1, (rot @ u[1:4]).tolist(), p.WORLD_FRAME,
                                      physicsClientId=cid)
                p.stepSimulation(physicsClientId=cid)
            assert np.array_equal(x_fast, ref.state())
