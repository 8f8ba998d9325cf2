"""
Optional compilation of the filter's plain-Python kernels with numba.

The kernels (:mod:`.filter.dense_qp`, :mod:`.filter.kernel`, the observer's
update in :mod:`.filter.observer`) are ordinary Python functions on float64
arrays and floats. :func:`compiled` returns them compiled with numba when
numba is installed, else the same functions as they are: same source, same
floating-point operations in the same order (no ``fastmath``), so the
results agree to the last bit either way; only the speed differs (about
50-100x).

When. Nothing is compiled at import: a process that never builds a
:class:`.filter.SafetyFilter` with the dense solver imports neither numba
nor LLVM. The first :func:`compiled` call of a process compiles (or loads)
every kernel and runs each once. The machine code is cached on disk by
numba (``cache=True``: the ``__pycache__`` beside this package when it is
writable, else ``NUMBA_CACHE_DIR`` or the user's cache directory), so only
the first process after a change of a kernel's source pays the compilation
(about 10-20 s on two cores); later ones load it (about 0.5-1 s, mostly
importing numba).

The environment variable ``QUAD_CBF_JIT`` chooses: ``0`` never compiles
(plain Python), ``1`` must compile (a missing or failing numba is an
error), anything else (default) compiles when it can and otherwise warns
once and runs plain Python.
"""

import hashlib
import os
import threading
import types
import warnings

#: environment variable: '0' never compiles, '1' must compile, else auto
JIT_ENV = 'QUAD_CBF_JIT'

_lock = threading.RLock()
_cache = {}


class objmode:  # noqa: N801 - the name of numba's, which it stands for
    """
    Stand-in for ``numba.objmode`` in the plain-Python kernels.

    A kernel calls Python objects (a QP backend) inside
    ``with objmode(name='type'): ...``; run as plain Python the block just
    runs, compiled :func:`_jit_all` puts numba's object mode in its place.
    """

    def __init__(self, **types):
        """Take numba's output-variable types (unused here)."""

    def __enter__(self):
        """Enter: nothing to do in plain Python."""

    def __exit__(self, *exc):
        """Leave; exceptions propagate."""
        return False


def _mode():
    mode = os.environ.get(JIT_ENV, '').strip().lower()
    if mode in ('0', 'off', 'false', 'no'):
        return 'off'
    if mode in ('1', 'on', 'true', 'yes'):
        return 'on'
    return 'auto'


def _jit_all(functions):
    """
    Compile ``functions`` (name -> plain function) with numba, together.

    Each is compiled from a copy whose globals see the compiled versions of
    the others in place of the plain ones (so kernels call kernels), while
    the modules keep their plain functions.
    """
    import numba
    out = {}
    spaces = {}
    stamp = source_stamp(functions)
    for name, func in functions.items():
        space = spaces.setdefault(id(func.__globals__),
                                  dict(func.__globals__))
        copy = types.FunctionType(func.__code__, space, func.__name__,
                                  func.__defaults__, func.__closure__)
        copy.__qualname__ = func.__qualname__
        copy.__module__ = func.__module__
        copy.__doc__ = func.__doc__
        try:
            jitted = numba.njit(cache=True)(copy)
        except RuntimeError:              # no writable cache location
            jitted = numba.njit(copy)
        cache_file = getattr(getattr(jitted, '_cache', None), '_cache_file',
                             None)
        if cache_file is not None:
            # numba stamps a cached kernel with its own file only, but a
            # caller's machine code holds its callees: a change in any file
            # of the set must recompile them all
            cache_file._source_stamp = stamp
        out[name] = jitted
    for space in spaces.values():         # every copy calls compiled kernels
        for name, func in functions.items():
            if space.get(func.__name__) is func:
                space[func.__name__] = out[name]
        for key, val in list(space.items()):
            if val is objmode:                # and numba's object mode
                space[key] = numba.objmode
    return out


def source_stamp(functions):
    """
    Return the cache stamp of a kernel set: a digest of all its source files.

    Numba keeps a cached kernel while its own file is unchanged; the
    kernels here call each other across files (the step, the rows, the
    observer, the QP solver) and a caller's cached machine code contains its
    callees, so each kernel is stamped with every file of its set.
    """
    digest = hashlib.sha256()
    for path in sorted({f.__code__.co_filename for f in functions.values()}):
        with open(path, 'rb') as fh:
            digest.update(fh.read())
    return ('quad_cbf_ros', digest.hexdigest())


def loaded(key):
    """Return the namespace :func:`compiled` made for ``key``, or None if none yet."""
    return _cache.get(key)


def compiled(key, functions, warm_up=None):
    """
    Return ``functions`` (a dict name -> function) compiled if possible.

    Parameters
    ----------
    key : str
        Names this set of kernels (compiled once per process).
    functions : dict
        The plain functions; every function that another one calls must be
        in the set.
    warm_up : callable(namespace) or None
        Called with the result so that numba compiles (or loads from its
        cache) now rather than on the first real call.

    Returns
    -------
    types.SimpleNamespace
        The functions as attributes, and ``compiled`` (bool).

    """
    with _lock:
        if key in _cache:
            return _cache[key]
        mode = _mode()
        space = None
        if mode != 'off':
            try:
                space = types.SimpleNamespace(compiled=True,
                                              **_jit_all(functions))
                if warm_up is not None:
                    warm_up(space)
            except ImportError:
                if mode == 'on':
                    raise
                space = None
            except Exception as exc:   # noqa: BLE001 - numba failed
                if mode == 'on':
                    raise
                warnings.warn(f'quad_cbf_ros: numba could not compile the '
                              f'{key} kernels ({exc!r:.200}); running them '
                              'as plain Python (same results, slower)',
                              RuntimeWarning, stacklevel=2)
                space = None
        if space is None:
            space = types.SimpleNamespace(compiled=False, **functions)
        _cache[key] = space
        return space
