r"""
The non-cascaded CBF safety filter (paper, Section III-B).

The QP
------
Given the state x (position r, velocity v, attitude R, body rates w_B) and a
nominal command ``u0 = [f0, tau0]``, the filter returns::

    u* = argmin_u  sum_i W_i (u_i - u0_i)^2
         s.t.      Q_k r_min,a  <=  Gamma_k X_a(x, u)  <=  Q_k r_max,a
                       for every axis a in {x, y, z} and order k in {2, 3, 4}
                   u_min <= u <= u_max

with ``X_a = [r, r', r'', r''', r'''']_a`` from the flat-output relations of
eq. (5) (see :mod:`quad_cbf_ros.core.barriers`) and ``W = weights`` (the
paper's unweighted norm is ``W = (1, 1, 1, 1)``). The box may be shrunk by
``margin_m`` on every face.

How it is solved exactly
------------------------
The k = 4 rows contain the product ``f_T * tau``. With the lifted variable
``z = (f_T, w_x, w_y)``, ``w = f_T * tau``, every row is affine in z, and the
torque box becomes ``f_T tau_min <= w <= f_T tau_max`` (linear because
``f_T >= 0``). tau_z never enters a row (a yaw torque cannot tilt the thrust),
so ``tau_z* = clip(tau0_z)``. The lifted feasible set is exactly the image of
the true one, so the command recovered as ``tau = w / f_T`` satisfies the true
bilinear rows; for ``f_T = 0`` every row is independent of tau and
``tau* = clip(tau0)``. The objective on w uses ``tau ~ w / f_ref`` with
``f_ref = max(f0, thrust_floor)``; ``objective_refinements`` re-solves with
``f_ref = f_T*`` so the objective matches the paper's at the answer. Each
row is divided by ``Q_k`` so that rows and slack are in metres.

Exact handling of the thrust-only rows. The rows of order 2 and 3 do not
depend on torque: each is ``lo <= c + a f_T <= hi``, an interval on f_T.
They are intersected in closed form instead of being handed to the solver.
That is exact, and it matters: at a level attitude the x and y rows have
``a ~ 1e-5`` (thrust barely moves x when z_B is vertical), and such rows
make OSQP's scaling and convergence collapse (thousands of iterations, or a
false "primal infeasible"). The solver then sees a small, well-scaled QP in
``(f_T, v_x, v_y)`` with ``v = w / f_ref``: the three order-4 rows, the thrust
interval and the torque box.

Robust to sampling and to solver tolerance: the filter aims ``buffer_m``
(m, after dividing each row by Q_k) inside every row, while the answer is
checked against the rows themselves. A zero-order-hold controller drifts by
a few micrometres between samples and an iterative solver stops within its
tolerance; the buffer absorbs both, so the true rows hold exactly.

When the rows cannot all be met, the filter relaxes them in order of
priority, lowest order first (they are closest to the position itself):

* the thrust interval becomes the set of f_T that minimise the summed
  violation of the order-2 and order-3 rows (a convex piecewise-linear
  function of f_T, minimised exactly over its breakpoints);
* each order-4 row gets a slack ``s >= 0`` (m), costing
  ``slack_penalty * (s + s^2 / 1 mm)``. The linear part is an exact penalty:
  with ``slack_penalty`` above the rows' Lagrange multipliers (tens to
  hundreds of N^2/m here) the slack is zero whenever the rows can be met.

So there is one always-feasible QP per step, and no solver infeasibility
detection (slow and unreliable on these nearly degenerate problems).

The step, cheapest first:

1. **pass_through**: u0 inside the input box and on the safe side of every
   true row: ``u* = u0`` exactly, no solve.
2. **active**: the QP's answer satisfies every true row to
   ``row_tolerance`` (row units) and lies in the input box; ``guarantee`` is
   True.
3. **relaxed**: no command meets every true row. **The CBF guarantee is
   off for that step** (``guarantee`` is False) and ``slack_m`` reports the
   largest true-row violation of the returned command in metres (row
   divided by Q_k).
4. **fallback**: the solver failed (error, iteration limit). The filter
   returns the candidate with the smallest true-row violation among the
   last returned command, ``clip(u0)``, hover thrust with zero torque and
   zero thrust; ``guarantee`` is False.

A command is never NaN and always inside the input box.
"""

from dataclasses import dataclass, field
import enum
from functools import cached_property
import math
import time

import numpy as np

from .barriers import BarrierGains, BarrierModel, FACES, SafeBox
from .qp import available_backends, INF, make_backend, QPStatus
from .vehicle import _scalar, _vec, VehicleParams


class FilterStatus(enum.Enum):
    """What the filter did with a nominal command."""

    PASS_THROUGH = 'pass_through'
    ACTIVE = 'active'
    RELAXED = 'relaxed'
    FALLBACK = 'fallback'


#: Numeric codes for logs and messages, in the order of severity.
STATUS_CODE = {FilterStatus.PASS_THROUGH: 0, FilterStatus.ACTIVE: 1,
               FilterStatus.RELAXED: 2, FilterStatus.FALLBACK: 3}


@dataclass(frozen=True)
class FilterConfig:
    """
    Everything the filter needs; validated on construction.

    Attributes
    ----------
    box : SafeBox
        Safe box (m, world frame).
    gains : BarrierGains
        ECBF gains p_1..p_4 per axis.
    vehicle : VehicleParams
        Mass, inertia and the input box u_min, u_max.
    weights : tuple of 4 floats > 0
        W of the objective for (f_T, tau_x, tau_y, tau_z).
    slack_penalty : float > 0
        rho of the slack cost ``rho * (s + s^2 / 1 mm)`` per row (s in m).
    margin_m : float >= 0
        The box is shrunk by this much on every face.
    solver : str
        'osqp' (default) or 'daqp'.
    row_tolerance : float > 0
        Largest true-row violation (row units) accepted as satisfied.
    thrust_floor_n : float > 0
        Smallest f_ref used to weigh torques in the lifted objective (N).
    objective_refinements : int >= 0
        At most this many re-solves that make the objective exact at the
        answer (they stop once f_T* and tau* settle).
    buffer_m : float >= 0
        How far inside every (scaled) row the QP aims, in m.
    max_iterations : int > 0
        Iteration limit of the QP solver (bounds the step's time).
    exact_rescue : bool
        With ``solver='osqp'``: when OSQP returns no verified command, solve
        the same QP with DAQP (if installed) before falling back.

    """

    box: SafeBox = field(default_factory=SafeBox)
    gains: BarrierGains = field(default_factory=BarrierGains)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    weights: tuple = (1.0, 1.0, 1.0, 1.0)
    slack_penalty: float = 1.0e5
    margin_m: float = 0.0
    solver: str = 'osqp'
    row_tolerance: float = 1.0e-6
    thrust_floor_n: float = 1.0
    objective_refinements: int = 3
    buffer_m: float = 1.0e-3
    max_iterations: int = 500
    exact_rescue: bool = True

    def __post_init__(self):
        """Validate every field; raise ValueError naming the first bad one."""
        for name, cls in (('box', SafeBox), ('gains', BarrierGains),
                          ('vehicle', VehicleParams)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f'{name}: expected a {cls.__name__}, got '
                                 f'{type(getattr(self, name)).__name__}')
        w = _vec('weights', self.weights, 4)
        if min(w) <= 0.0:
            raise ValueError(f'weights: expected four values > 0, got '
                             f'{list(w)!r}')
        object.__setattr__(self, 'weights', w)
        for name in ('slack_penalty', 'row_tolerance', 'thrust_floor_n'):
            val = _scalar(name, getattr(self, name))
            if val <= 0.0:
                raise ValueError(f'{name}: expected a value > 0, got {val!r}')
            object.__setattr__(self, name, val)
        buf = _scalar('buffer_m', self.buffer_m)
        if buf < 0.0:
            raise ValueError(f'buffer_m: expected a value >= 0, got {buf!r}')
        object.__setattr__(self, 'buffer_m', buf)
        margin = _scalar('margin_m', self.margin_m)
        if margin < 0.0:
            raise ValueError(f'margin_m: expected a value >= 0, got {margin!r}')
        object.__setattr__(self, 'margin_m', margin)
        self.effective_box()  # raises if the margin leaves an empty box
        if self.solver not in ('osqp', 'daqp'):
            raise ValueError("solver: expected 'osqp' or 'daqp', got "
                             f'{self.solver!r}')
        for name, least in (('objective_refinements', 0),
                            ('max_iterations', 1)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or \
                    val < least:
                raise ValueError(f'{name}: expected an integer >= {least}, '
                                 f'got {val!r}')
        if not isinstance(self.exact_rescue, bool):
            raise ValueError('exact_rescue: expected true or false, got '
                             f'{self.exact_rescue!r}')

    def effective_box(self):
        """Return the box the filter enforces: ``box`` shrunk by ``margin_m``."""
        if self.margin_m == 0.0:
            return self.box
        try:
            return self.box.shrunk(self.margin_m)
        except ValueError:
            raise ValueError(
                f'margin_m: {self.margin_m!r} m leaves no box inside '
                f'min {list(self.box.min_m)} max {list(self.box.max_m)}'
            ) from None


@dataclass(frozen=True, eq=False)
class FilterResult:
    """
    Outcome of one filter step.

    Attributes
    ----------
    command : ndarray (4,)
        Safe command [f_T (N), tau_x, tau_y, tau_z (N m, body)], finite and
        inside the input box.
    status : FilterStatus
    guarantee : bool
        True when every CBF row holds for ``command``: always for
        pass_through and active, never for relaxed, and for fallback when
        the fallback command happens to meet the rows (it is checked). When
        False the forward-invariance argument does not cover this step.
    slack_m : float
        Largest true-row violation of ``command``, divided by Q_k (m);
        0 when the guarantee holds.
    max_residual : float
        Largest true-row violation in row units (0 when all hold).
    solve_time_s : float
        Wall time of the whole step (rows, solves, checks).
    qp_iterations : int
        Iterations of the QP solves of this step.
    solver_message : str
        Status text of the last QP solve, '' when none ran.
    rescued : bool
        True when OSQP gave no verified answer and the exact dense solver
        (DAQP) supplied the command instead.
    state : ndarray (13,)
        The state the command was computed for.

    The barrier values and active faces are computed on first access, so
    the hot path does not pay for them.

    """

    command: np.ndarray
    status: FilterStatus
    guarantee: bool
    slack_m: float
    max_residual: float
    solve_time_s: float
    qp_iterations: int
    solver_message: str
    rescued: bool
    state: np.ndarray
    _rows: np.ndarray = field(repr=False)
    _filter: object = field(repr=False)

    @cached_property
    def barriers(self):
        """v_0..v_4 per face at ``command``, shape (6, 5), FACES order."""
        model = self._filter.model
        out = np.empty((6, 5))
        out[:, 0:2] = model.state_barriers(self.state)
        out[0::2, 2:5] = (self._rows - model.row_lower).reshape(3, 3)
        out[1::2, 2:5] = (model.row_upper - self._rows).reshape(3, 3)
        return out

    @property
    def min_barrier(self):
        """Smallest barrier value over faces and orders at ``command``."""
        return float(np.min(self.barriers))

    @cached_property
    def active_faces(self):
        """
        Faces (tuple of FACES names) with a row at its bound or violated.

        "At its bound" means within ``buffer_m`` (scaled to row units) plus
        10 * row_tolerance of it.
        """
        filt = self._filter
        model = filt.model
        # the QP aims buffer_m inside the rows: count that as "at the bound"
        near = -(filt.config.buffer_m * filt.row_scale
                 + 10.0 * filt.config.row_tolerance)
        axis = np.repeat(np.arange(3), 3)
        lo = axis[(model.row_lower - self._rows) >= near] * 2
        hi = axis[(self._rows - model.row_upper) >= near] * 2 + 1
        return tuple(FACES[i] for i in sorted(set(lo.tolist())
                                              | set(hi.tolist())))


class SafetyFilter:
    """
    Exponential-CBF safety filter for a box, one instance per vehicle.

    Build it once from a :class:`FilterConfig`; call :meth:`step` on every
    control step. Not thread-safe (the QP workspaces are reused).
    """

    _ROWS = 9           # barrier rows: 3 axes x orders 2, 3, 4
    #: rows of order 2 and 3 (thrust only) and of order 4, in the 9-row order
    _THRUST_ROWS = np.array([0, 1, 3, 4, 6, 7])
    _SNAP_ROWS = np.array([2, 5, 8])
    #: the quadratic slack cost is slack_penalty * s^2 / _SLACK_QUAD_M
    _SLACK_QUAD_M = 1.0e-3

    def __init__(self, config=None):
        """Set up the QP once for ``config`` (default FilterConfig())."""
        self.config = config if config is not None else FilterConfig()
        cfg = self.config
        veh = cfg.vehicle
        self.box = cfg.effective_box()
        self.model = BarrierModel(self.box, cfg.gains, veh)
        self._u_min = np.array(veh.u_min)
        self._u_max = np.array(veh.u_max)
        self._wt = tuple(cfg.weights)
        self._limits = (tuple(veh.u_min), tuple(veh.u_max))
        orders = np.array([2, 3, 4] * 3)
        #: Q_k of each of the 9 rows: row / Q_k is in metres
        self.row_scale = self.model.q[np.repeat(np.arange(3), 3), orders]
        self._inv_scale = 1.0 / self.row_scale
        self._build_problem()
        self._f_interval = (veh.u_min[0], veh.u_max[0])
        self._last_command = self.hover_command()

    # -- set-up ----------------------------------------------------------
    def _build_problem(self):
        """
        Set up the QP in (f_T, v_x, v_y, sigma_1..3), s = k_s * sigma.

        Rows (14)::

            0-2   order-4 rows - k_s sigma <= u
            3-5   order-4 rows + k_s sigma >= l
            6     F_lo <= f_T <= F_hi       (thrust interval)
            7-10  v - (tau_max / f_ref) f_T <= 0 ;  v - (tau_min / f_ref) f_T >= 0
            11-13 sigma >= 0

        With ``k_s = sqrt(1 mm / rho)`` the quadratic slack cost is
        ``sigma^2`` and the linear one ``rho k_s sigma``.
        """
        rho = self.config.slack_penalty
        k_s = math.sqrt(self._SLACK_QUAD_M / rho)
        a_qp = np.zeros((14, 6))
        eye = np.eye(3)
        a_qp[0:3, 3:6] = -k_s * eye
        a_qp[3:6, 3:6] = k_s * eye
        a_qp[6, 0] = 1.0
        a_qp[7, 1] = a_qp[8, 1] = 1.0
        a_qp[9, 2] = a_qp[10, 2] = 1.0
        a_qp[11:14, 3:6] = eye
        mask = a_qp != 0.0
        mask[0:6, 0:3] = True                   # filled on every step
        mask[7:11, 0] = True
        self._a_qp = a_qp
        self._l_qp = np.array([-INF] * 3 + [0.0] * 3 + [0.0]
                              + [-INF, 0.0, -INF, 0.0] + [0.0] * 3)
        self._u_qp = np.array([0.0] * 3 + [INF] * 3 + [0.0]
                              + [0.0, INF, 0.0, INF] + [INF] * 3)
        self._p_qp = np.full(6, 2.0)
        self._q_qp = np.array([0.0] * 3 + [rho * k_s] * 3)
        iters = self.config.max_iterations
        self._qp = make_backend(self.config.solver, 6, mask, max_iter=iters)
        self._rescue = None
        if (self.config.solver == 'osqp' and self.config.exact_rescue
                and 'daqp' in available_backends()):
            self._rescue = make_backend('daqp', 6, mask, max_iter=iters)

    def hover_command(self):
        """Hover thrust m G (clipped to the box) with zero torque, shape (4,)."""
        return self.config.vehicle.clip(
            [self.config.vehicle.hover_thrust_n, 0.0, 0.0, 0.0])

    # -- the step --------------------------------------------------------
    def step(self, x, u_nominal):
        """
        Filter one nominal command.

        Parameters
        ----------
        x : array (13,)
            Flat state (see :mod:`quad_cbf_ros.core.dynamics`), finite, unit
            quaternion.
        u_nominal : array (4,)
            Nominal [f_T (N), tau_x, tau_y, tau_z (N m, body)], finite.

        Returns
        -------
        FilterResult

        Raises
        ------
        ValueError
            If x or u_nominal has the wrong shape or a non-finite entry:
            input validation belongs to the caller, and garbage is refused
            rather than filtered.

        """
        t0 = time.perf_counter()
        x = np.asarray(x, dtype=float)
        u0 = np.asarray(u_nominal, dtype=float)
        if x.shape != (13,) or u0.shape != (4,):
            raise ValueError(f'filter: expected x (13,) and u (4,), got '
                             f'{x.shape} and {u0.shape}')
        if not math.isfinite(float(x.sum()) + float(u0.sum())):
            raise ValueError('filter: state or nominal command is not finite')
        c, a = self.model.lifted_rows(x)
        lo = self.model.row_lower
        hi = self.model.row_upper
        if (u0 >= self._u_min).all() and (u0 <= self._u_max).all():
            g = self._rows_at(c, a, u0)
            if (g >= lo).all() and (g <= hi).all():
                return self._result(x, u0.copy(), FilterStatus.PASS_THROUGH,
                                    g, t0, 0, '')
        a_s = a * self._inv_scale[:, None]
        buf = self.config.buffer_m
        att = self._attempt(c, a, a_s, u0, buf)
        cmd, g, verified, converged, iters, message, rescued = att
        if not verified and buf > 0.0:
            # The buffered rows could not be met; the true ones may still be
            # (the buffer only guards against sampling and solver error).
            att0 = self._attempt(c, a, a_s, u0, 0.0)
            iters += att0[4]
            if att0[0] is not None and (
                    cmd is None or att0[2]
                    or self._violation(att0[1]) < self._violation(g)):
                cmd, g, verified, converged, _, message, rescued = att0
        if cmd is not None and verified:
            status = FilterStatus.ACTIVE
        elif cmd is not None and converged:
            status = FilterStatus.RELAXED      # the least relaxation
        else:
            cmd, g = self._fallback(c, a, u0, cmd)
            status = FilterStatus.FALLBACK
        self._last_command = cmd
        return self._result(x, cmd, status, g, t0, iters, message, rescued)

    def _attempt(self, c, a, a_s, u0, buf):
        """
        Solve for rows tightened by ``buf`` (m); verify on the true rows.

        Returns (cmd or None, rows at cmd, verified, converged, iterations,
        message, rescued).
        """
        scale = self._inv_scale
        lo_s = (self.model.row_lower - c) * scale + buf
        hi_s = (self.model.row_upper - c) * scale - buf
        thr = self._THRUST_ROWS
        f_lo, f_hi = self._thrust_interval(a_s[thr, 0], lo_s[thr], hi_s[thr])
        snap = self._SNAP_ROWS
        self._u_qp[0:3] = hi_s[snap]
        self._l_qp[3:6] = lo_s[snap]
        self._l_qp[6] = f_lo
        self._u_qp[6] = f_hi
        self._f_interval = (f_lo, f_hi)
        a_snap = a_s[snap]
        # f_T* usually sits at an end of the thrust interval when that is
        # what regulates it: start the objective's f_ref there.
        f_ref = max(min(max(float(u0[0]), f_lo), f_hi),
                    self.config.thrust_floor_n)
        tol = self.config.row_tolerance
        cmd, converged, iters, message = self._solve(self._qp, a_snap, u0,
                                                     f_ref)
        g = None
        verified = False
        if cmd is not None:
            g = self._rows_at(c, a, cmd)
            verified = self._violation(g) <= tol
        rescued = False
        if not (verified and converged) and self._rescue is not None:
            # OSQP stopped short, or its answer fails the check: the exact
            # solver decides between a verified command and a relaxation.
            # (Without a rescue a verified iterate is still a safe answer.)
            cmd_r, conv_r, it_r, msg_r = self._solve(self._rescue, a_snap,
                                                     u0, f_ref)
            iters += it_r
            message = f'{message}; exact rescue: {msg_r}'
            if cmd_r is not None:
                rescued = True
                cmd, converged = cmd_r, conv_r
                g = self._rows_at(c, a, cmd)
                verified = self._violation(g) <= tol
        return cmd, g, verified, converged, iters, message, rescued

    def _solve(self, backend, a_snap, u0, f_ref):
        """
        Solve the QP on ``backend``, re-solving to make the objective exact.

        Each re-solve moves f_ref to the last f_T* and adds the first-order
        term the surrogate lacks (the true torque ``v f_ref / f_T`` depends
        on f_T); at a fixed point the answer is a KKT point of the true
        objective. Returns (command or None, converged, iterations,
        message); an unconverged iterate is returned for the caller to
        verify.
        """
        iters = 0
        cmd = None
        lo, hi = self._limits
        tau = (min(max(float(u0[1]), lo[1]), hi[1]),
               min(max(float(u0[2]), lo[2]), hi[2]))
        for _ in range(1 + self.config.objective_refinements):
            self._fill(a_snap, u0, f_ref, tau)
            sol = backend.solve(self._p_qp, self._q_qp, self._a_qp,
                                self._l_qp, self._u_qp)
            iters += sol.iterations
            if sol.x is None:
                return None, False, iters, sol.message
            prev = cmd
            cmd = self._recover(sol.x, u0, f_ref)
            if sol.status is not QPStatus.SOLVED:
                return cmd, False, iters, sol.message
            if prev is not None and abs(cmd[0] - prev[0]) <= 1e-4 * f_ref \
                    and np.abs(cmd[1:3] - prev[1:3]).max() <= 1e-4:
                break
            new_ref = max(float(cmd[0]), self.config.thrust_floor_n)
            if prev is None and abs(new_ref - f_ref) <= 1e-4 * f_ref:
                break
            f_ref = new_ref
            tau = (float(cmd[1]), float(cmd[2]))
        return cmd, True, iters, sol.message

    # -- helpers ---------------------------------------------------------
    def _thrust_interval(self, a_f, lo, hi):
        """
        Thrust interval (N) meeting, or least violating, 1-D rows.

        Rows ``lo_i <= a_i f <= hi_i`` (scaled, m). Returns the interval of
        f in [f_min, f_max] where all hold; if there is none, the interval
        minimising ``sum_i violation_i(f)`` (convex, piecewise linear, so
        its minimisers form an interval between breakpoints).
        """
        f_lo, f_hi = self._limits[0][0], self._limits[1][0]
        rows = list(zip(a_f.tolist(), lo.tolist(), hi.tolist()))
        ok = True
        for ai, li, hi_ in rows:          # plain floats: 6 rows, no numpy
            if ai > 0.0:
                f_lo = max(f_lo, li / ai)
                f_hi = min(f_hi, hi_ / ai)
            elif ai < 0.0:
                f_lo = max(f_lo, hi_ / ai)
                f_hi = min(f_hi, li / ai)
            elif li > 0.0 or hi_ < 0.0:
                ok = False
        if ok and f_lo <= f_hi:
            return f_lo, f_hi
        f_min, f_max = self._limits[0][0], self._limits[1][0]
        pts = {f_min, f_max}
        for ai, li, hi_ in rows:
            if ai != 0.0:
                pts.update(min(max(v / ai, f_min), f_max) for v in (li, hi_))

        def violation(f):
            return sum(max(li - ai * f, ai * f - hi_, 0.0)
                       for ai, li, hi_ in rows)

        scored = sorted((violation(f), f) for f in pts)
        best = scored[0][0]
        at = [f for v, f in scored if v <= best + 1e-12 * max(1.0, best)]
        return min(at), max(at)

    def _fill(self, a_snap, u0, f_ref, tau):
        """
        Write the QP data that depend on f_ref (N) and the torque guess.

        The solver's variables are ``(f_T, v_x, v_y, sigma)`` with
        ``v = w / f_ref`` (N m, a torque): ``W (v - tau0)^2`` is the torque
        term of the objective exactly at ``f_T = f_ref``, and the columns of
        A are of similar size. ``tau`` (2,) is the current torque guess: the
        true torque cost changes with f_T at fixed w by
        ``-2 W (tau - tau0) tau / f_ref`` per N, added to q[0].
        """
        w0, w1, w2 = self._wt[:3]
        p, q, a_qp = self._p_qp, self._q_qp, self._a_qp
        p[0] = 2.0 * w0
        p[1] = 2.0 * w1
        p[2] = 2.0 * w2
        tx, ty = tau
        q[0] = -2.0 * w0 * u0[0] - 2.0 * (w1 * (tx - u0[1]) * tx
                                          + w2 * (ty - u0[2]) * ty) / f_ref
        q[1] = -2.0 * w1 * u0[1]
        q[2] = -2.0 * w2 * u0[2]
        a_qp[0:3, 0] = a_snap[:, 0]
        a_qp[0:3, 1:3] = a_snap[:, 1:3] * f_ref
        a_qp[3:6, 0:3] = a_qp[0:3, 0:3]
        lo, hi = self._limits
        inv = 1.0 / f_ref
        a_qp[7, 0] = -hi[1] * inv
        a_qp[8, 0] = -lo[1] * inv
        a_qp[9, 0] = -hi[2] * inv
        a_qp[10, 0] = -lo[2] * inv

    def _recover(self, z, u0, f_ref):
        """Command (4,) in the input box from a solution (f_T, v_x, v_y)."""
        lo, hi = self._limits
        # The thrust interval is a bound on f_T alone: clipping to it makes
        # the order-2 and order-3 rows exact whatever the solver tolerance.
        f_lo, f_hi = self._f_interval
        f = min(max(float(z[0]), f_lo, lo[0]), f_hi, hi[0])
        if f > 1e-9:
            k = f_ref / f
            tx, ty = float(z[1]) * k, float(z[2]) * k
        else:                      # no row depends on tau when f_T = 0
            tx, ty = float(u0[1]), float(u0[2])
        return np.array((f, min(max(tx, lo[1]), hi[1]),
                         min(max(ty, lo[2]), hi[2]),
                         min(max(float(u0[3]), lo[3]), hi[3])))

    @staticmethod
    def _rows_at(c, a, u):
        f = float(u[0])
        return c + a @ np.array((f, f * u[1], f * u[2]))

    def _violation(self, g):
        """Largest true-row violation (row units), <= 0 when all hold."""
        return float(np.maximum(self.model.row_lower - g,
                                g - self.model.row_upper).max())

    def _fallback(self, c, a, u0, iterate=None):
        """Least-violating (in metres) of a few always-available commands."""
        veh = self.config.vehicle
        cands = [self._last_command, veh.clip(u0), self.hover_command(),
                 veh.clip([0.0, 0.0, 0.0, 0.0])]
        if iterate is not None:
            cands.insert(0, iterate)
        best = None
        for u in cands:
            g = self._rows_at(c, a, u)
            viol = float((np.maximum(self.model.row_lower - g,
                                     g - self.model.row_upper)
                          * self._inv_scale).max())
            if best is None or viol < best[0]:
                best = (viol, np.array(u, dtype=float), g)
        return best[1], best[2]

    def _result(self, x, cmd, status, g, t0, iters, message, rescued=False):
        d = np.maximum(self.model.row_lower - g, g - self.model.row_upper)
        max_res = max(float(d.max()), 0.0)
        if status is FilterStatus.FALLBACK:
            # a fallback command is checked like any other
            guarantee = max_res <= self.config.row_tolerance
        else:
            guarantee = status is not FilterStatus.RELAXED
        slack = 0.0 if guarantee else max(float((d * self._inv_scale).max()),
                                          0.0)
        return FilterResult(cmd, status, guarantee, slack, max_res,
                            time.perf_counter() - t0, iters, message, rescued,
                            x, g, self)
