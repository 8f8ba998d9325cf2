"""Print the physics steps per second of the PyBullet quadrotor simulator."""

import time

from quad_cbf_ros.core.model.dynamics import State
from quad_cbf_ros.core.model.vehicle import IF750A
from quad_cbf_ros.sim.pybullet_sim import PyBulletQuadSim


def measure_steps_per_s(n_steps=20000, steps_per_call=1):
    """
    Return physics steps per second of ``PyBulletQuadSim.step``.

    Parameters
    ----------
    n_steps : int
        Physics steps to time.
    steps_per_call : int
        Physics steps per ``step`` call (the state is read once per call).

    Returns
    -------
    float
        Steps per second of wall-clock time.

    """
    u = [19.67, 0.0, -5.13, 0.0]
    with PyBulletQuadSim(IF750A, State()) as sim:
        calls = max(1, n_steps // steps_per_call)
        start_s = time.perf_counter()
        for _ in range(calls):
            sim.step(u, steps_per_call)
        elapsed_s = time.perf_counter() - start_s
    return calls * steps_per_call / elapsed_s


def main():
    """Print steps per second for a few steps-per-call settings."""
    for per_call in (1, 10, 100):
        rate = measure_steps_per_s(steps_per_call=per_call)
        print(f'{per_call:4d} physics steps per step(): {rate:10.0f} steps/s '
              f'({rate / 1000.0:.1f}x real time at 1 kHz)')


if __name__ == '__main__':
    main()
