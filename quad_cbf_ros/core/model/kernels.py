"""
Scalar kernels of the simulation: RK4 of eq. (1), and the rotors with it.

The reference model is :func:`.dynamics.rk4_step` (numpy) and
:class:`.actuator.RotorActuator`; the kernels here compute exactly the same
floating-point operations in the same order on plain floats, so their
results are bit-identical to the reference (``test/test_fast_sim.py``
checks it, with and without compilation). They read their vector arguments
by index (float64 arrays when compiled, lists of floats when not: see
``kernels().arg``), work on tuples of floats and return tuples:

* state ``x``: 13 numbers in the layout of :mod:`.dynamics`;
* wrench ``w`` / command ``u``: ``(f_T N, tau_x, tau_y, tau_z N m)``;
* body ``p``: ``(mass kg, gravity m/s^2, J_xx, J_yy, J_zz kg m^2)``
  (:func:`body_params`).

Compilation. With numba installed the kernels are compiled when
:func:`kernels` is first called (the first simulation step), not at
import: a process that never simulates (a ROS node, most tests) imports
neither numba nor LLVM. The machine code is cached on disk (numba's cache:
the ``__pycache__`` beside this file when writable, else
``NUMBA_CACHE_DIR`` or the user's cache directory), so only the first
process after a change of this file pays the compilation (about 1.5 s on
two cores); later ones load it (about 0.5 s, mostly importing numba).
Without numba, with a numba that fails to compile them (a warning says
so), or with the environment variable ``QUAD_CBF_JIT=0``, the same
functions run as plain Python (about 15x slower, same results).
``QUAD_CBF_JIT=1`` makes a missing or failing numba an error.
"""

import math
import threading
import types
import warnings

import numpy as np

from ..jit import _jit_all, _mode, JIT_ENV  # noqa: F401 - JIT_ENV re-exported


def body_params(vehicle):
    """Return ``p = (m, g, J_xx, J_yy, J_zz)`` of a VehicleParams."""
    jx, jy, jz = vehicle.inertia_kgm2
    return (float(vehicle.mass_kg), float(vehicle.gravity_mps2),
            float(jx), float(jy), float(jz))


def clip_box(u, lo, hi):
    """
    Return u (4 floats) clipped to ``[lo, hi]`` as ``VehicleParams.clip``.

    ``np.minimum(np.maximum(u, lo), hi)``, element by element, including
    its NaN propagation and which zero it returns on a tie of 0.0 and -0.0.
    """
    out = []
    for v, a, b in zip(u, lo, hi):
        v = v if (v > a or v != v) else a
        out.append(v if (v < b or v != v) else b)
    return out


# -- the kernels (plain Python; compiled by numba when available) ----------
def _deriv(x, w, p):
    """Return dx/dt (13-tuple) at x under the wrench w: ``dynamics.derivative``."""
    m, g, jx, jy, jz = p
    qx = x[6]
    qy = x[7]
    qz = x[8]
    qw = x[9]
    wx = x[10]
    wy = x[11]
    wz = x[12]
    k = w[0] / m
    bx = jx * wx
    by = jy * wy
    bz = jz * wz
    return (x[3], x[4], x[5],
            k * (2.0 * (qx * qz + qw * qy)),
            k * (2.0 * (qy * qz - qw * qx)),
            k * (1.0 - 2.0 * (qx * qx + qy * qy)) - g,
            0.5 * (qw * wx + qy * wz - qz * wy),
            0.5 * (qw * wy + qz * wx - qx * wz),
            0.5 * (qw * wz + qx * wy - qy * wx),
            0.5 * (-qx * wx - qy * wy - qz * wz),
            (w[1] - (wy * bz - wz * by)) / jx,
            (w[2] - (wz * bx - wx * bz)) / jy,
            (w[3] - (wx * by - wy * bx)) / jz)


def _axpy(x, a, k):
    """Return ``x + a k`` for 13-tuples x, k and a float a."""
    return (x[0] + a * k[0], x[1] + a * k[1], x[2] + a * k[2],
            x[3] + a * k[3], x[4] + a * k[4], x[5] + a * k[5],
            x[6] + a * k[6], x[7] + a * k[7], x[8] + a * k[8],
            x[9] + a * k[9], x[10] + a * k[10], x[11] + a * k[11],
            x[12] + a * k[12])


def _rk4(x, w, dt, p):
    """Return one RK4 step of dt (s) from x with w held: ``dynamics.rk4_step``."""
    h2 = 0.5 * dt
    k1 = _deriv(x, w, p)
    k2 = _deriv(_axpy(x, h2, k1), w, p)
    k3 = _deriv(_axpy(x, h2, k2), w, p)
    k4 = _deriv(_axpy(x, dt, k3), w, p)
    h6 = dt / 6.0
    y = (x[0] + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
         x[1] + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
         x[2] + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
         x[3] + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
         x[4] + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]),
         x[5] + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5]),
         x[6] + h6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6]),
         x[7] + h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7]),
         x[8] + h6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8]),
         x[9] + h6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9]),
         x[10] + h6 * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10]),
         x[11] + h6 * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11]),
         x[12] + h6 * (k1[12] + 2.0 * k2[12] + 2.0 * k3[12] + k4[12]))
    n = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
    return (y[0], y[1], y[2], y[3], y[4], y[5],
            y[6] / n, y[7] / n, y[8] / n, y[9] / n, y[10], y[11], y[12])


def _state(x):
    """Return the 13 numbers of x (array, list or tuple) as a tuple."""
    return (x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8], x[9],
            x[10], x[11], x[12])


def rk4_hold(x, w, n_steps, params):
    """
    Return the state after ``n_steps`` RK4 steps with the wrench w held.

    Parameters
    ----------
    x : 13 floats (array, list or tuple)
        Start state.
    w : 4 floats
        Wrench [f_T (N), tau (N m, body)] applied on every step.
    n_steps : int
        Number of steps (0 returns x).
    params : 6 floats
        ``(dt (s), *body_params(vehicle))`` (:func:`hold_params`).

    Returns
    -------
    13-tuple of floats

    """
    dt = params[0]
    p = (params[1], params[2], params[3], params[4], params[5])
    ws = (w[0], w[1], w[2], w[3])
    xs = _state(x)
    for _ in range(n_steps):
        xs = _rk4(xs, ws, dt, p)
    return xs


def _commanded(params, i, u, lo, hi):
    """Return rotor i's commanded thrust ``clip((A^-1 u)_i, lo, hi)``, N."""
    j = 8 + 4 * i
    v = (params[j] * u[0] + params[j + 1] * u[1] + params[j + 2] * u[2]
         + params[j + 3] * u[3])
    v = lo if v < lo else v
    return hi if v > hi else v


def rk4_rotors(x, f, u, powers, params, lagged):
    """
    Fly ``len(powers)`` physics steps through the rotors with u held.

    Per step, as :meth:`.actuator.RotorActuator.wrenches` then
    :func:`.dynamics.rk4_step`: the commanded rotor thrusts
    ``f_cmd = clip(A^-1 u, lo, hi)``, the lagged thrusts
    ``f_cmd + powers[k] (f - f_cmd)`` (``f_cmd`` itself when not
    ``lagged``), the wrench ``A f_k`` and an RK4 step with it.

    Parameters
    ----------
    x : 13 floats (array, list or tuple)
        Start state.
    f : 4 floats
        Rotor thrusts (N) before the first step.
    u : 4 floats
        Command [f_T (N), tau (N m, body)].
    powers : n floats
        ``decay ** (1 .. n)`` (:meth:`.actuator.RotorActuator.decay_powers`).
    params : 40 floats
        ``(dt (s), *body_params(vehicle), f_min, f_max (N), *A^-1, *A)``,
        the matrices row-major (:func:`rotor_params`).
    lagged : bool
        False when the rotors have no lag (decay 0).

    Returns
    -------
    x : 13-tuple of floats
        The state after the steps.
    f : 4-tuple of floats
        The rotor thrusts (N) of the last step (``f`` if there is none).

    """
    dt = params[0]
    p = (params[1], params[2], params[3], params[4], params[5])
    lo = params[6]
    hi = params[7]
    c0 = _commanded(params, 0, u, lo, hi)
    c1 = _commanded(params, 1, u, lo, hi)
    c2 = _commanded(params, 2, u, lo, hi)
    c3 = _commanded(params, 3, u, lo, hi)
    fs = (f[0], f[1], f[2], f[3])
    d0, d1, d2, d3 = fs[0] - c0, fs[1] - c1, fs[2] - c2, fs[3] - c3
    a = params[24:40]
    xs = _state(x)
    for i in range(len(powers)):
        if lagged:
            k = powers[i]
            fs = (c0 + k * d0, c1 + k * d1, c2 + k * d2, c3 + k * d3)
        else:
            fs = (c0, c1, c2, c3)
        w = (a[0] * fs[0] + a[1] * fs[1] + a[2] * fs[2] + a[3] * fs[3],
             a[4] * fs[0] + a[5] * fs[1] + a[6] * fs[2] + a[7] * fs[3],
             a[8] * fs[0] + a[9] * fs[1] + a[10] * fs[2] + a[11] * fs[3],
             a[12] * fs[0] + a[13] * fs[1] + a[14] * fs[2] + a[15] * fs[3])
        xs = _rk4(xs, w, dt, p)
    return xs, fs


def hold_params(dt_s, vehicle):
    """Return the ``params`` of :func:`rk4_hold`: dt (s) and the body, list."""
    return [float(dt_s), *body_params(vehicle)]


def rotor_params(dt_s, vehicle, actuator):
    """
    Return the ``params`` of :func:`rk4_rotors` (a list of 40 floats).

    From the RotorActuator ``actuator`` (its thrust range and allocation)
    and the vehicle's body, for physics steps of dt_s (s).
    """
    lo, hi = actuator.thrust_range_n
    return (hold_params(dt_s, vehicle) + [float(lo), float(hi)]
            + actuator.allocation_inverse.ravel().tolist()
            + actuator.allocation.ravel().tolist())


# -- compilation -------------------------------------------------------------
#: the functions compiled, helpers first (a kernel calls only those above it)
_COMPILED = ('_deriv', '_axpy', '_rk4', '_state', '_commanded', 'rk4_hold',
             'rk4_rotors')
_lock = threading.Lock()
_active = None


def _as_list(v):
    """Return the numbers of v as a list of Python floats."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    return [float(c) for c in v]


def _as_array(v):
    """Return v as a contiguous float64 array (v itself when it is one)."""
    return np.ascontiguousarray(v, dtype=np.float64)


def python_kernels():
    """
    Return the kernels as plain Python functions (a namespace).

    ``arg`` converts an argument to the kernels' preferred form (a list
    of Python floats: numpy scalars are slower in plain Python).
    """
    return types.SimpleNamespace(compiled=False, rk4_hold=rk4_hold,
                                 rk4_rotors=rk4_rotors, arg=_as_list)


def _jit_kernels():
    """
    Compile the kernels with numba; return them (a namespace).

    Each function is compiled from a copy that sees the compiled helpers
    in place of the Python ones; this module's functions stay plain Python.
    """
    out = _jit_all({name: globals()[name] for name in _COMPILED})
    k = types.SimpleNamespace(compiled=True, rk4_hold=out['rk4_hold'],
                              rk4_rotors=out['rk4_rotors'], arg=_as_array)
    # compile (or load) now, for the argument types of dynamics and plant
    x = np.zeros(13)
    x[9] = 1.0
    u = np.array([1.0, 0.0, 0.0, 0.0])
    params = np.ones(40)
    k.rk4_hold(x, u, 1, tuple(params[:6].tolist()))
    k.rk4_hold(x, tuple(u.tolist()), 1, params[:6].copy())
    k.rk4_rotors(x, u, u, np.ones(1), params, True)
    return k


def kernels():
    """
    Return the kernels in use: compiled with numba if possible (a namespace).

    The first call decides (see the module docstring) and compiles or loads
    the cached machine code on first use of each kernel; attributes:
    ``compiled`` (bool), ``rk4_hold``, ``rk4_rotors`` and ``arg``, which
    converts a vector argument to the form the kernels are fastest with
    (a float64 array when compiled, a list of floats when not).
    """
    global _active
    if _active is not None:
        return _active
    with _lock:
        if _active is None:
            mode = _mode()
            if mode == 'off':
                _active = python_kernels()
            else:
                try:
                    _active = _jit_kernels()
                except ImportError:
                    if mode == 'on':
                        raise
                    _active = python_kernels()
                except Exception as exc:   # numba failed to compile them
                    if mode == 'on':
                        raise
                    warnings.warn(f'quad_cbf_ros: numba could not compile the '
                                  f'simulation kernels ({exc!r:.200}); running '
                                  'them as plain Python (same results, '
                                  'slower)', RuntimeWarning, stacklevel=2)
                    _active = python_kernels()
    return _active
