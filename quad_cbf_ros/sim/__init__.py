"""
PyBullet simulator of the quadrotor (the package's only pybullet user).

``PyBulletQuadSim`` is imported lazily, so :mod:`quad_cbf_ros.sim.urdf`
works without pybullet installed.
"""

__all__ = ['PyBulletQuadSim']


def __getattr__(name):
    """Return ``PyBulletQuadSim`` on first use (imports pybullet)."""
    if name == 'PyBulletQuadSim':
        from .pybullet_sim import PyBulletQuadSim
        return PyBulletQuadSim
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
