"""
Small dense QP backends behind one interface.

Every backend solves::

    minimise    0.5 z' diag(p) z + q' z
    subject to  l <= A z <= u

for a fixed size and a fixed sparsity pattern of A, set up once and updated
in place on each call. A solve never raises for a numerical failure: the
outcome is a :class:`QPSolution` whose ``status`` says what happened.

* :class:`OsqpBackend` (default): OSQP 1.x, warm-started, eps 1e-6 (the
  default is 1e-3) with solution polishing and at most 500 iterations. Its
  answers are not trusted as such: the filter aims 1 mm inside every row,
  verifies each answer on the true rows, and hands the QP to DAQP when OSQP
  stops short (see :mod:`quad_cbf_ros.core.filter.safety_filter`).
* :class:`DaqpBackend`: DAQP, a dual active-set method that returns exact
  (machine-precision) solutions of small dense QPs; optional, used when the
  ``daqp`` module is installed and the filter is configured with
  ``solver='daqp'``.
* :class:`DenseBackend`: this package's dual active-set solver
  (:func:`.dense_qp.qp_solve`, Goldfarb-Idnani for a diagonal
  Hessian), exact like DAQP, warm-started from the last active set,
  compiled with numba when available; ``solver='dense'``.
"""

from dataclasses import dataclass
import enum
import math
import time

import numpy as np

INF = 1e30


class QPStatus(enum.Enum):
    """Outcome of one QP solve."""

    SOLVED = 'solved'
    INFEASIBLE = 'infeasible'
    MAX_ITER = 'max_iter'
    ERROR = 'error'


@dataclass(frozen=True)
class QPSolution:
    """
    Result of one QP solve.

    Attributes
    ----------
    status : QPStatus
    x : ndarray (n,) or None
        Primal solution when ``status`` is SOLVED; the last (finite) iterate
        when it is MAX_ITER, for a caller that verifies it; else None.
    iterations : int
    solve_time_s : float
        Wall time spent inside the backend.
    message : str
        The solver's own status text, for logs.

    """

    status: QPStatus
    x: object
    iterations: int
    solve_time_s: float
    message: str


class OsqpBackend:
    """OSQP, set up once for a dense-pattern A, updated on every solve."""

    name = 'osqp'

    #: Settings chosen for the filter: see the module docstring.
    SETTINGS = {'eps_abs': 1e-6, 'eps_rel': 1e-6, 'polishing': True,
                'polish_refine_iter': 5, 'max_iter': 500, 'verbose': False,
                'warm_starting': True, 'check_termination': 5}

    def __init__(self, n, mask, **settings):
        """Set up for n variables and a boolean (m, n) pattern of A."""
        import osqp
        from scipy import sparse
        self._osqp = osqp
        mask = np.asarray(mask, dtype=bool)
        self.n = n
        self.m = mask.shape[0]
        cols, rows = np.nonzero(mask.T)       # CSC order: by column, then row
        self._rows = rows
        self._cols = cols
        indptr = np.searchsorted(cols, np.arange(n + 1))
        a = sparse.csc_matrix((np.ones(len(rows)), rows, indptr),
                              shape=(self.m, n))
        p = sparse.csc_matrix((np.ones(n), np.arange(n), np.arange(n + 1)),
                              shape=(n, n))
        opts = dict(self.SETTINGS)
        opts.update(settings)
        self._solver = osqp.OSQP()
        self._solver.setup(p, np.zeros(n), a, -np.ones(self.m) * INF,
                           np.ones(self.m) * INF, **opts)
        # The extension object behind osqp.OSQP: calling it directly skips
        # ~30 us of Python bookkeeping per solve (derivative caches, an info
        # namespace) that the filter does not use.
        self._ext = self._solver._solver
        self._p_last = None
        status = osqp.SolverStatus
        self._solved = status.OSQP_SOLVED
        self._max_iter = status.OSQP_MAX_ITER_REACHED
        self._infeasible = (status.OSQP_PRIMAL_INFEASIBLE,
                            status.OSQP_PRIMAL_INFEASIBLE_INACCURATE)

    def solve(self, p_diag, q, a, lower, upper):
        """
        Solve with new data; a is dense (m, n) and must fit the pattern.

        The bounds must already lie in [-INF, INF].
        """
        t0 = time.perf_counter()
        ext = self._ext
        try:
            ext.update_data_vec(q=q, l=lower, u=upper)
            # P rarely changes (the filter's is constant): send it only then
            key = p_diag.tobytes()
            if key != self._p_last:
                self._p_last = key
                p_x = p_diag
            else:
                p_x = None
            ext.update_data_mat(P_x=p_x, P_i=None,
                                A_x=a[self._rows, self._cols], A_i=None)
            ext.solve()
            info = ext.info
            status = info.status_val
            x = ext.solution.x
        except Exception as exc:  # noqa: BLE001 - a failure is a status
            return QPSolution(QPStatus.ERROR, None, 0,
                              time.perf_counter() - t0, repr(exc))
        dt = time.perf_counter() - t0
        if status == self._solved and math.isfinite(float(x.sum())):
            return QPSolution(QPStatus.SOLVED, np.array(x), info.iter, dt,
                              'solved')
        if status == self._max_iter and math.isfinite(float(x.sum())):
            return QPSolution(QPStatus.MAX_ITER, np.array(x), info.iter, dt,
                              str(info.status))
        kind = (QPStatus.INFEASIBLE if status in self._infeasible
                else QPStatus.ERROR)
        return QPSolution(kind, None, info.iter, dt, str(info.status))


class DaqpBackend:
    """DAQP dual active-set solver (exact for these small strictly convex QPs)."""

    name = 'daqp'

    def __init__(self, n, mask, **settings):
        """Keep the sizes; DAQP needs no persistent set-up at this size."""
        import daqp
        self._daqp = daqp
        self.n = n
        self.m = np.asarray(mask).shape[0]
        self._settings = dict(settings)
        if 'max_iter' in self._settings:
            self._settings['iter_limit'] = self._settings.pop('max_iter')
        self._sense = np.zeros(self.m, dtype=np.int32)
        self._p_last = None
        self._h = None

    def solve(self, p_diag, q, a, lower, upper):
        """Solve with new data (dense a of shape (m, n))."""
        t0 = time.perf_counter()
        key = p_diag.tobytes()
        if key != self._p_last:
            self._p_last = key
            self._h = np.diag(p_diag)
        try:
            x, _, flag, info = self._daqp.solve(
                self._h, q, np.ascontiguousarray(a), upper, lower,
                self._sense, **self._settings)
        except Exception as exc:  # noqa: BLE001 - a failure is a status
            return QPSolution(QPStatus.ERROR, None, 0,
                              time.perf_counter() - t0, repr(exc))
        dt = time.perf_counter() - t0
        iters = int(info.get('iterations', 0))
        if flag >= 1 and math.isfinite(float(x.sum())):
            return QPSolution(QPStatus.SOLVED, x, iters, dt,
                              f'exitflag {flag}')
        if flag == -1:
            kind = QPStatus.INFEASIBLE
        elif flag == -4:
            kind = QPStatus.MAX_ITER
        else:
            kind = QPStatus.ERROR
        return QPSolution(kind, None, iters, dt, f'exitflag {flag}')


class DenseBackend:
    """The package's dense dual active-set solver (see :mod:`.dense_qp`)."""

    name = 'dense'

    _MESSAGES = {0: 'solved', 1: 'primal infeasible',
                 2: 'maximum iterations reached',
                 3: 'non-finite or invalid QP data'}
    _STATUS = {0: QPStatus.SOLVED, 1: QPStatus.INFEASIBLE,
               2: QPStatus.MAX_ITER, 3: QPStatus.ERROR}

    def __init__(self, n, mask, max_iter=500):
        """Keep the sizes; the solver needs no set-up."""
        from . import kernel
        self._solve = kernel.kernels().qp_solve
        self.n = n
        self.m = np.asarray(mask).shape[0]
        self._max_iter = int(max_iter)
        self._hint = np.zeros(n, dtype=np.int64)
        self._n_hint = 0
        self._act = np.zeros(n, dtype=np.int64)

    def solve(self, p_diag, q, a, lower, upper):
        """Solve with new data (dense a of shape (m, n))."""
        t0 = time.perf_counter()
        x = np.empty(self.n)
        try:
            status, iters, n_act = self._solve(
                np.ascontiguousarray(p_diag, dtype=float),
                np.ascontiguousarray(q, dtype=float),
                np.ascontiguousarray(a, dtype=float),
                np.ascontiguousarray(lower, dtype=float),
                np.ascontiguousarray(upper, dtype=float), self.m,
                self._max_iter, x, self._hint, self._n_hint, self._act)
        except Exception as exc:  # noqa: BLE001 - a failure is a status
            return QPSolution(QPStatus.ERROR, None, 0,
                              time.perf_counter() - t0, repr(exc))
        dt = time.perf_counter() - t0
        if status == 0 and math.isfinite(float(x.sum())):
            self._hint[:n_act] = self._act[:n_act]
            self._n_hint = n_act
            return QPSolution(QPStatus.SOLVED, x, iters, dt, 'solved')
        kind = self._STATUS.get(status, QPStatus.ERROR)
        return QPSolution(kind, None, iters, dt,
                          self._MESSAGES.get(status, 'error'))


BACKENDS = {'osqp': OsqpBackend, 'daqp': DaqpBackend, 'dense': DenseBackend}


def available_backends():
    """Names of the backends whose solver module imports here."""
    out = []
    for name in BACKENDS:
        if name == 'dense':        # plain Python without numba: always there
            out.append(name)
            continue
        try:
            __import__(name)
        except ImportError:
            continue
        out.append(name)
    return out


def make_backend(name, n, mask, **settings):
    """Build backend ``name`` ('osqp', 'daqp', 'dense') for n variables, pattern mask."""
    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ValueError(f'solver: expected one of {sorted(BACKENDS)}, '
                         f'got {name!r}') from None
    return cls(n, mask, **settings)
