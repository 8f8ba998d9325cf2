"""
PyBullet rigid-body simulator of the quadrotor of eq. (1).

This is the only module of the package that imports :mod:`pybullet`.

The vehicle is a single free-floating link (a ``btMultiBody`` with no
joints) whose inertial frame is the body frame of
:mod:`quad_cbf_ros.core.model.dynamics`. PyBullet integrates semi-implicit Euler,
so expect ``O(dt)`` differences from the RK4 model of the core. What it
takes to make PyBullet simulate exactly eq. (1):

* Actuation (``actuator='rotors'``, the default): the command goes through
  the rotors of :class:`quad_cbf_ros.core.model.actuator.RotorActuator` (allocation
  inverse, first-order lag, thrust range), and on every physics step
  (PyBullet clears external forces after each ``stepSimulation``) each
  rotor's thrust is applied along body z *at its arm position* and the
  rotors' drag torque ``sum_i d_i (k_M/k_F) f_i`` about body z; the torque
  of the thrusts comes from PyBullet's own ``r x F``. With
  ``actuator='wrench'`` (the paper's idealisation) the collective thrust
  ``u[0]`` along the body z axis and the body torques ``u[1:4]`` are
  applied as they are, at the centre of mass. Both are rotated into the
  world frame here and applied with ``WORLD_FRAME``. ``LINK_FRAME`` torques
  on the base were applied in the world frame by older PyBullet releases
  (bullet3 issue #1949, fixed by pull request #3950); rotating ourselves
  works with every release.
* Gyroscopic term: ``omega x J omega`` is part of Bullet's articulated-body
  forward dynamics of a free base (``btMultiBody::m_useGyroTerm``, true by
  default), so no flag is needed; the tests check it against RK4.
* Damping: PyBullet's default linear and angular damping (0.04 each, a drag
  that eq. (1) does not have) is switched off.
* Velocity clamp: ``btMultiBody`` clamps every velocity coordinate, the
  base's included, to ``maxJointVelocity`` (default 100, i.e. 100 m/s and
  100 rad/s); the barrel roll exceeds 100 rad/s, so the limit is raised.
* Inertia: PyBullet's URDF importer replaces an inertia diagonal that
  violates the triangle inequality by zero. Table I's (0.039, 0.051, 0.102)
  does (0.102 > 0.039 + 0.051), so the exact diagonal is always set with
  ``changeDynamics`` after loading and read back.
* Sleeping (deactivation) is disabled.
* Ground (``ground_z_m``): flat ground with the offline simulation's
  contact, :func:`quad_cbf_ros.core.scenarios.simulation.on_ground` (one
  contact model): after each :meth:`PyBulletQuadSim.step` (a control step
  in ``quad_sim``, as the offline loop checks after each control step) a
  centre below the ground is put on it at rest, and the body is reset to
  that state. The world has no ground body: nothing else touches.
"""

import math
import os

import numpy as np
import pybullet as p

from .urdf import is_physical_inertia, write_quadrotor_urdf
from ..core.model.actuator import make_actuator
from ..core.model.dynamics import OMEGA, POS, QUAT, State, STATE_SIZE, VEL
from ..core.model.rotation import rotation_matrix
from ..core.scenarios.simulation import on_ground

# Limit on every velocity coordinate (m/s, rad/s) instead of Bullet's 100.
MAX_VELOCITY = 1e9


def _as_state_array(state):
    """Return ``state`` (State or flat (13,)) as a validated flat array."""
    if isinstance(state, State):
        return state.to_array()
    x = np.asarray(state, dtype=float)
    if x.shape != (STATE_SIZE,):
        raise ValueError(f'state: expected a State or shape ({STATE_SIZE},), '
                         f'got shape {x.shape}')
    return State.from_array(x).to_array()


class PyBulletQuadSim:
    """
    Quadrotor in its own PyBullet physics server (``DIRECT`` mode).

    Parameters
    ----------
    vehicle : VehicleParams
        Mass, inertia and gravity of the simulated body.
    initial_state : State or array_like of shape (13,)
        Start state in the layout of :mod:`quad_cbf_ros.core.model.dynamics`.
    physics_rate_hz : float
        Physics steps per second; the step is ``1 / physics_rate_hz`` s.
    actuator : str
        'rotors' (default: four lagging, saturating rotors, each force at
        its arm) or 'wrench' (the command, clipped to the input box, at the
        centre of mass).
    external_force_n : array_like of shape (3,)
        A constant force on the centre of mass (wind), world frame, N.
    ground_z_m : float or None
        Height of the centre standing on flat ground (m), None: no ground.
        The initial state may stand on it (not below).

    Notes
    -----
    Each instance owns one physics client, so several instances in one
    process are independent. Call :meth:`close` (or use ``with``) to free it.

    """

    def __init__(self, vehicle, initial_state, physics_rate_hz=1000.0,
                 actuator='rotors', external_force_n=(0.0, 0.0, 0.0),
                 ground_z_m=None):
        """Connect a DIRECT physics client and load the vehicle."""
        rate = float(physics_rate_hz)
        if not math.isfinite(rate) or rate <= 0.0:
            raise ValueError('physics_rate_hz: expected a finite value > 0, '
                             f'got {physics_rate_hz!r}')
        x0 = _as_state_array(initial_state)
        if ground_z_m is not None:
            ground_z_m = float(ground_z_m)
            if not math.isfinite(ground_z_m):
                raise ValueError('ground_z_m: expected a finite height or None, '
                                 f'got {ground_z_m!r}')
            if x0[2] < ground_z_m:
                raise ValueError(f'initial_state: the centre at z = {x0[2]!r} m is '
                                 f'below the ground (ground_z_m {ground_z_m!r})')
        self._ground = ground_z_m
        self._actuator = make_actuator(actuator, vehicle, 1.0 / rate)
        force = np.asarray(external_force_n, dtype=float).reshape(3)
        if not np.all(np.isfinite(force)):
            raise ValueError('external_force_n: expected 3 finite numbers, got '
                             f'{force.tolist()!r}')
        self._force = force.tolist() if force.any() else None
        self._client = None
        self._vehicle = vehicle
        self._rate_hz = rate
        self._dt_s = 1.0 / rate
        self._steps = 0
        client = p.connect(p.DIRECT)
        if client < 0:
            raise RuntimeError('pybullet.connect(DIRECT) failed')
        self._client = client
        try:
            self._setup(vehicle)
            self.reset(x0)
        except BaseException:
            self.close()
            raise

    def _setup(self, vehicle):
        cid = self._client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -vehicle.gravity_mps2, physicsClientId=cid)
        # numSubSteps=0: each stepSimulation is exactly one step of dt.
        p.setPhysicsEngineParameter(fixedTimeStep=self._dt_s, numSubSteps=0,
                                    physicsClientId=cid)
        inertia = tuple(vehicle.inertia_kgm2)
        # PyBullet's URDF importer zeroes a non-physical inertia (one that
        # violates the triangle inequality, as Table I's does) with a
        # misleading warning; load a placeholder then and set the exact
        # diagonal below (changeDynamics does not check it).
        load_inertia = (inertia if is_physical_inertia(inertia)
                        else (sum(inertia) / 3.0,) * 3)
        path = write_quadrotor_urdf(vehicle, inertia_kgm2=load_inertia)
        try:
            self._body = p.loadURDF(path, flags=p.URDF_USE_INERTIA_FROM_FILE,
                                    physicsClientId=cid)
        finally:
            os.unlink(path)
        if self._body < 0:
            raise RuntimeError('pybullet.loadURDF failed for the quadrotor')
        p.changeDynamics(self._body, -1, localInertiaDiagonal=list(inertia),
                         linearDamping=0.0, angularDamping=0.0,
                         maxJointVelocity=MAX_VELOCITY,
                         activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                         physicsClientId=cid)
        mass_kg, inertia_read = self.mass_and_inertia()
        if mass_kg != vehicle.mass_kg or inertia_read != inertia:
            raise RuntimeError(
                f'PyBullet simulates mass {mass_kg!r} kg and inertia '
                f"{inertia_read!r} kg m^2 instead of the vehicle's "
                f'{vehicle.mass_kg!r} and {inertia!r}')

    @property
    def actuator(self):
        """Return the actuator the commands go through (see core.actuator)."""
        return self._actuator

    @property
    def vehicle(self):
        """Return the VehicleParams of the simulated body."""
        return self._vehicle

    @property
    def physics_rate_hz(self):
        """Return the physics steps per second."""
        return self._rate_hz

    @property
    def time_s(self):
        """Return the simulated time in s: physics steps since the last reset / rate."""
        return self._steps / self._rate_hz

    @property
    def ground_z_m(self):
        """Return the ground's height (m), or None when there is none."""
        return self._ground

    @property
    def client_id(self):
        """Return the PyBullet client id of this instance (None once closed)."""
        return self._client

    def _cid(self):
        if self._client is None:
            raise RuntimeError('PyBulletQuadSim is closed')
        return self._client

    def reset(self, state):
        """
        Set pose and velocities to ``state`` and restart the clock at 0.

        The rotors (if any) restart at hover thrust.

        Parameters
        ----------
        state : State or array_like of shape (13,)
            New state; body rates are converted to the world-frame angular
            velocity that PyBullet expects.

        """
        self._actuator.reset()
        self._set_body(_as_state_array(state))
        self._steps = 0

    def _set_body(self, x):
        """Put the body in state x (13,), the clock and the rotors as they are."""
        cid = self._cid()
        q = x[QUAT]
        omega_world = rotation_matrix(q) @ x[OMEGA]
        p.resetBasePositionAndOrientation(self._body, x[POS].tolist(), q.tolist(),
                                          physicsClientId=cid)
        p.resetBaseVelocity(self._body, x[VEL].tolist(), omega_world.tolist(),
                            physicsClientId=cid)

    def step(self, u, n_steps=1):
        """
        Advance ``n_steps`` physics steps with ``u`` held on each.

        Parameters
        ----------
        u : array_like of shape (4,)
            ``[f_T (N) along body z, tau_x, tau_y, tau_z (N m, body frame)]``;
            must be finite. The actuator decides what the vehicle gets
            (rotors: their saturation and lag; wrench: the input box).
        n_steps : int
            Number of physics steps, >= 0.

        Returns
        -------
        numpy.ndarray of shape (13,)
            The state after the last step; with a ground, stopped on it
            (:func:`~quad_cbf_ros.core.scenarios.simulation.on_ground`) when
            the centre ended below it, and the body reset to that state.

        """
        self._cid()                       # raises once closed
        u = np.asarray(u, dtype=float)
        if u.shape != (4,):
            raise ValueError(f'u: expected shape (4,), got {u.shape}')
        if not np.all(np.isfinite(u)):
            raise ValueError(f'u: expected finite values, got {u.tolist()!r}')
        if isinstance(n_steps, bool) or int(n_steps) != n_steps or n_steps < 0:
            raise ValueError(f'n_steps: expected an integer >= 0, got {n_steps!r}')
        n = int(n_steps)
        if self._actuator.kind == 'rotors':
            self._step_rotors(self._actuator.thrusts(u, n))
        else:
            self._step_wrench(self._actuator.wrenches(u, n))
        x = self.state()
        if self._ground is not None and x[2] < self._ground:
            x = on_ground(x, self._ground)
            self._set_body(x)
            # what PyBullet holds now (its quaternion normalised as state() does)
            x = self.state()
        return x

    def _step_wrench(self, wrenches):
        """Apply each row [f_T, tau] (body) at the centre of mass for a step."""
        cid, body = self._client, self._body
        for w in wrenches:
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            rot = rotation_matrix(quat)
            # External forces are cleared after every stepSimulation.
            p.applyExternalForce(body, -1, (rot[:, 2] * w[0]).tolist(), pos,
                                 p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(body, -1, (rot @ w[1:4]).tolist(),
                                  p.WORLD_FRAME, physicsClientId=cid)
            if self._force is not None:
                p.applyExternalForce(body, -1, self._force, pos, p.WORLD_FRAME,
                                     physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            self._steps += 1

    def _step_rotors(self, thrusts):
        """Apply each rotor's thrust at its arm, plus the drag torque, per step."""
        cid, body = self._client, self._body
        veh = self._vehicle
        arms = np.array([(x, y, 0.0) for x, y in veh.rotor_positions_m])
        drag = np.array(veh.rotor_directions, dtype=float) * veh.km_over_kf_m
        for f in thrusts:
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            rot = rotation_matrix(quat)
            z_b = rot[:, 2]
            points = np.asarray(pos) + arms @ rot.T
            for fi, point in zip(f.tolist(), points.tolist()):
                p.applyExternalForce(body, -1, (z_b * fi).tolist(), point,
                                     p.WORLD_FRAME, physicsClientId=cid)
            p.applyExternalTorque(body, -1, (z_b * float(drag @ f)).tolist(),
                                  p.WORLD_FRAME, physicsClientId=cid)
            if self._force is not None:
                p.applyExternalForce(body, -1, self._force, pos, p.WORLD_FRAME,
                                     physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            self._steps += 1

    def state(self):
        """
        Return the flat (13,) state in the package conventions.

        Returns
        -------
        numpy.ndarray of shape (13,)
            ``[r, v (world), q (x y z w, body-to-world, unit), omega_B]``.

        """
        cid = self._cid()
        pos, quat = p.getBasePositionAndOrientation(self._body, physicsClientId=cid)
        lin, ang = p.getBaseVelocity(self._body, physicsClientId=cid)
        q = np.asarray(quat, dtype=float)
        q /= np.linalg.norm(q)
        x = np.empty(STATE_SIZE)
        x[POS] = pos
        x[VEL] = lin
        x[QUAT] = q
        x[OMEGA] = rotation_matrix(q).T @ np.asarray(ang, dtype=float)
        return x

    def mass_and_inertia(self):
        """
        Return the mass and local inertia diagonal PyBullet simulates.

        Returns
        -------
        tuple
            ``(mass_kg, (ixx, iyy, izz))`` from ``getDynamicsInfo``.

        """
        info = p.getDynamicsInfo(self._body, -1, physicsClientId=self._cid())
        return float(info[0]), tuple(float(v) for v in info[2])

    def close(self):
        """Disconnect the physics client; calling it again does nothing."""
        if self._client is not None:
            try:
                p.disconnect(physicsClientId=self._client)
            finally:
                self._client = None

    def __enter__(self):
        """Return self for use in a ``with`` block."""
        return self

    def __exit__(self, exc_type, exc, tb):
        """Close the simulator on leaving the ``with`` block."""
        self.close()
        return False

    def __del__(self):
        """Close the physics client if the caller forgot to."""
        try:
            self.close()
        except Exception:
            pass
