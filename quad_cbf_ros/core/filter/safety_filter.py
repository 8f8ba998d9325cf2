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
eq. (5) (see :mod:`quad_cbf_ros.core.filter.barriers`) and ``W = weights`` (the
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

Solvers. The QP above is solved by ``solver='dense'`` (the default), the
package's dual active-set method (:func:`.kernel.qp_solve`, exact to
rounding), and then the whole step up to its decision (rows, observer,
pass-through test, thrust interval, the QP's assembly, the rotor regions,
recovery and verification of the command) runs as one compiled kernel,
:func:`.kernel.filter_step`: the same QP and the same steps as the
methods below, in plain floats (``test/test_dense_qp.py`` holds the two
against each other). ``'osqp'`` (ADMM, with the exact DAQP rescue) and
``'daqp'`` solve the same QP through the methods below.

The step, cheapest first:

1. **pass_through**: u0 inside the input box and on the safe side of every
   true row: ``u* = u0`` exactly, no solve.
2. **active**: the QP's answer satisfies every true row to
   ``row_tolerance`` (row units) and lies in the input box; ``guarantee`` is
   True.
3. **relaxed**: no command meets every true row. **The CBF guarantee is
   off for that step** (``guarantee`` is False) and ``slack_m`` reports the
   largest true-row violation of the returned command in metres (row
   divided by Q_k). If the least relaxation cuts the thrust to zero, no
   row depends on the torque any more; the filter then returns a righting
   torque (an attitude PD toward upright) instead of the nominal's, so an
   inverted vehicle does not fall inverted.
4. **fallback**: the solver failed (error, iteration limit). The filter
   returns the candidate with the smallest true-row violation among the
   last returned command, ``clip(u0)``, hover thrust with zero torque and
   zero thrust; ``guarantee`` is False.

A command is never NaN and always inside the input box.

Recoverability barriers (optional, off by default)
--------------------------------------------------
Two more barriers keep an aggressive nominal (the barrel roll) from
driving the vehicle into states where no command meets the box rows
(see :mod:`quad_cbf_ros.core.filter.extra_barriers` and docs/barrel_roll.md):

* ``rate_limit_rps``: ``h_i = omega_max^2 - omega_i^2`` (body x, y). Its
  condition is a bound on tau_i alone, enforced by tightening the torque
  box of the step: rows 7-10 read ``f_T lo_i <= w_i <= f_T hi_i`` with the
  tightened bounds, exact in the lifted variables, and at f_T = 0 tau is
  clipped to them.
* ``flip_guard_tilt_deg``: the flip gate. Its row ``c0 + c_f f_T + c . tau
  >= 0`` is either thrust-only (then intersected with the thrust interval)
  or QP row 14, the row times f_T with the f_T^2 term bounded by its
  secant (c_f < 0) or its tangent at f_ref (c_f > 0): sufficient, affine.
  The row has no slack: it is written only when some admissible input
  meets it, and left out when none does.

Both are verified on their true form after the solve, like the box rows:
a step is active (guarantee True) only if every enforced row of all three
kinds holds to row_tolerance; if the box rows hold but a rate or gate row
cannot, the step is relaxed with ``slack_m = 0`` and the violation (N m of
torque) in ``max_residual``. With both options off (the default) the QP,
its rows and the step are exactly as above.
"""

from dataclasses import dataclass, field, fields
import enum
from functools import cached_property
import math
import time

import numpy as np

from . import kernel as fk
from .barriers import BarrierGains, BarrierModel, FACES, SafeBox
from .extra_barriers import BodyRateBarrier, FlipGate
from .observer import DisturbanceEstimate, DisturbanceObserver
from .qp import available_backends, INF, make_backend, QPStatus
from .rotor_set import RotorInputSet
from ..model.vehicle import _scalar, _vec, VehicleParams
from ..scenarios.controllers import BackupController


#: the filter's input sets, see FilterConfig.input_model
INPUT_MODELS = ('rotors', 'box')
#: the QP solvers, see FilterConfig.solver
SOLVERS = ('dense', 'osqp', 'daqp')
#: what relaxed steps return, see FilterConfig.recovery
RECOVERIES = ('backup', 'least_violation')
#: a nominal passes through unchanged only with its rotors in range to this, N
PASS_THROUGH_ROTOR_N = 1e-9
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)


class FilterStatus(enum.Enum):
    """What the filter did with a nominal command."""

    PASS_THROUGH = 'pass_through'
    ACTIVE = 'active'
    RELAXED = 'relaxed'
    FALLBACK = 'fallback'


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
        Mass, inertia, the input box u_min, u_max and the rotors.
    input_model : str
        'rotors' (default): every command is one the vehicle's four rotors
        can make (``f_min <= (A^-1 u)_i <= f_max``) and inside the input
        box. 'box': the input box alone, as in the paper (Table I).
    weights : tuple of 4 floats > 0
        W of the objective for (f_T, tau_x, tau_y, tau_z).
    slack_penalty : float > 0
        rho of the slack cost ``rho * (s + s^2 / 1 mm)`` per row (s in m).
    margin_m : float >= 0
        The box is shrunk by this much on every face.
    solver : str
        'dense' (default): the package's dual active-set solver
        (:func:`.kernel.qp_solve`, exact, compiled with numba when
        installed), and without the rate and gate rows the whole step as
        one compiled kernel (:func:`.kernel.filter_step`); 'osqp'
        (the paper reproduction's: ADMM with the DAQP rescue) or 'daqp'.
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
        the same QP with DAQP (if installed) before falling back; with
        ``solver='dense'``: when the compiled step's solver fails (reports
        an always-feasible QP infeasible, rounding on nearly dependent
        rows), the same with DAQP. ``FilterResult.rescued`` says so.
    rate_limit_rps : float > 0 or None
        omega_max of the body-rate barrier ``h_i = omega_max^2 - omega_i^2``
        (i = x, y); None (default) leaves it out. See :mod:`.extra_barriers`.
    rate_gain : float > 0
        alpha of that barrier's condition ``dh_i/dt + alpha h_i >= 0``
        (1/s).
    flip_guard_tilt_deg : float in (0, 90) or None
        theta_g of the flip gate (:class:`.extra_barriers.FlipGate`): the
        vehicle tilts past it only on a flip whose free-fall budget covers
        the whole inverted phase. None (default) leaves the gate out.
    flip_exit_tilt_deg : float in (0, 180)
        theta_e: the tilt on the far side of a flip from which thrust is
        counted on again.
    flip_commit_rate_rps : float > 0
        omega_c: the body rate the gate's backup flip holds (rad/s); below
        ``rate_limit_rps``.
    flip_commit_accel_rps2 : float > 0
        a_c: the rate the backup flip spins up at (rad/s^2); below the
        torque authority tau_max / J.
    flip_brake_decel_rps2 : float > 0
        a: the deceleration of the body rate the brake assumes (rad/s^2);
        below the torque authority.
    flip_gains : tuple of 2 floats > 0
        alpha of the brake and of the flip-budget conditions (1/s).
    disturbance_observer : bool
        Estimate the external force (:mod:`.observer`) from the states and
        commands, shift the rows by it and tighten them by its error bound.
        Needs the state's time: ``SafetyFilter.step(x, u, t_s)``; without
        ``t_s`` the filter behaves as without the observer.
    disturbance_bandwidth_rps : float > 0
        L of the observer, rad/s (its estimate follows d with ``1 / L``).
    disturbance_rate_bound_nps : float >= 0
        Assumed bound on |d'| per axis, N/s; adds ``b_d / L`` to the bound
        (default 1 N/s: gusts; 0 for a force held constant, as the paper
        scenarios' ideal model has none).
    disturbance_initial_bound_n : float >= 0
        Assumed bound on |d| per axis when the observer (re)starts, N.
    disturbance_timeout_s : float > 0
        A gap between states longer than this restarts the observer, s.
    disturbance_noise_sigmas : float >= 0
        The bound's noise term is this many standard deviations of the
        estimate's noise (estimated online from the innovations).
    recovery : str
        What a relaxed step returns when no command meets the rows:
        'backup' (default): near the rows (least relaxation's slack up to
        0.1 m) the QP's least relaxation, but never less thrust than
        attitude control needs at the vehicle's tilt, with the levelling
        torques of :class:`.controllers.BackupController`; beyond, and
        until a step meets the rows again, the backup's level-and-brake
        command itself (the force estimate compensated; on rotors made
        realizable attitude first: roll/pitch torque, then thrust, then
        yaw); 'least_violation': the least relaxation alone (and, at zero
        thrust with the input box, a righting torque).

    """

    box: SafeBox = field(default_factory=SafeBox)
    gains: BarrierGains = field(default_factory=BarrierGains)
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    input_model: str = 'rotors'
    weights: tuple = (1.0, 1.0, 1.0, 1.0)
    slack_penalty: float = 1.0e5
    margin_m: float = 0.0
    solver: str = 'dense'
    row_tolerance: float = 1.0e-6
    thrust_floor_n: float = 1.0
    objective_refinements: int = 3
    buffer_m: float = 1.0e-3
    max_iterations: int = 500
    exact_rescue: bool = True
    rate_limit_rps: object = None
    rate_gain: float = 10.0
    flip_guard_tilt_deg: object = None
    flip_exit_tilt_deg: float = 90.0
    flip_commit_rate_rps: float = 8.0
    flip_commit_accel_rps2: float = 60.0
    flip_brake_decel_rps2: float = 60.0
    flip_gains: tuple = (10.0, 10.0)
    disturbance_observer: bool = True
    disturbance_bandwidth_rps: float = 3.0
    disturbance_rate_bound_nps: float = 1.0
    disturbance_initial_bound_n: float = 2.0
    disturbance_timeout_s: float = 0.1
    disturbance_noise_sigmas: float = 3.0
    recovery: str = 'backup'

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
        if self.input_model not in INPUT_MODELS:
            raise ValueError(f'input_model: expected one of {list(INPUT_MODELS)}, '
                             f'got {self.input_model!r}')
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
        if self.solver not in SOLVERS:
            raise ValueError(f'solver: expected one of {list(SOLVERS)}, got '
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
        if self.rate_limit_rps is not None:
            val = _scalar('rate_limit_rps', self.rate_limit_rps)
            if val <= 0.0:
                raise ValueError('rate_limit_rps: expected a value > 0 '
                                 f'(rad/s) or null, got {val!r}')
            object.__setattr__(self, 'rate_limit_rps', val)
        gain = _scalar('rate_gain', self.rate_gain)
        if gain <= 0.0:
            raise ValueError(f'rate_gain: expected a value > 0, got {gain!r}')
        object.__setattr__(self, 'rate_gain', gain)
        self._validate_flip_gate()
        if self.recovery not in RECOVERIES:
            raise ValueError(f'recovery: expected one of {list(RECOVERIES)}, got '
                             f'{self.recovery!r}')
        if not isinstance(self.disturbance_observer, bool):
            raise ValueError('disturbance_observer: expected true or false, got '
                             f'{self.disturbance_observer!r}')
        for name, positive in (('disturbance_bandwidth_rps', True),
                               ('disturbance_rate_bound_nps', False),
                               ('disturbance_initial_bound_n', False),
                               ('disturbance_timeout_s', True),
                               ('disturbance_noise_sigmas', False)):
            val = _scalar(name, getattr(self, name))
            if val < 0.0 or (positive and val == 0.0):
                raise ValueError(f'{name}: expected a value {">" if positive else ">="}'
                                 f' 0, got {val!r}')
            object.__setattr__(self, name, val)

    def _validate_flip_gate(self):
        """Validate the flip_* fields; raise ValueError naming the field."""
        if self.flip_guard_tilt_deg is not None:
            val = _scalar('flip_guard_tilt_deg', self.flip_guard_tilt_deg)
            if not 0.0 < val < 90.0:
                raise ValueError('flip_guard_tilt_deg: expected a tilt in '
                                 f'(0, 90) deg or null, got {val!r}')
            object.__setattr__(self, 'flip_guard_tilt_deg', val)
        val = _scalar('flip_exit_tilt_deg', self.flip_exit_tilt_deg)
        if not 0.0 < val < 180.0:
            raise ValueError('flip_exit_tilt_deg: expected a tilt in '
                             f'(0, 180) deg, got {val!r}')
        object.__setattr__(self, 'flip_exit_tilt_deg', val)
        for name in ('flip_commit_rate_rps', 'flip_commit_accel_rps2',
                     'flip_brake_decel_rps2'):
            val = _scalar(name, getattr(self, name))
            if val <= 0.0:
                raise ValueError(f'{name}: expected a value > 0, got {val!r}')
            object.__setattr__(self, name, val)
        if isinstance(self.flip_gains, str):     # _vec would read characters
            raise ValueError('flip_gains: expected a list of 2 numbers, got '
                             f'{self.flip_gains!r}')
        try:
            fg = _vec('flip_gains', self.flip_gains, 2)
        except ValueError as exc:
            if str(exc).startswith('flip_gains'):
                raise
            raise ValueError('flip_gains: expected a list of 2 numbers, got '
                             f'{self.flip_gains!r}') from None
        if min(fg) <= 0.0:
            raise ValueError(f'flip_gains: expected two values > 0, got '
                             f'{list(fg)!r}')
        object.__setattr__(self, 'flip_gains', fg)
        if self.flip_guard_tilt_deg is None or self.rate_limit_rps is None:
            return
        if self.flip_commit_rate_rps >= self.rate_limit_rps:
            raise ValueError(
                'flip_commit_rate_rps: expected a rate below rate_limit_rps '
                f'({self.rate_limit_rps!r}), got {self.flip_commit_rate_rps!r}')
        # leaving a flip at the exit tilt, the brake must still be satisfied
        stop = ((self.rate_limit_rps + FlipGate.RATE_MARGIN) ** 2
                / (2.0 * self.flip_brake_decel_rps2))
        room = math.radians(self.flip_guard_tilt_deg + self.flip_exit_tilt_deg)
        if stop >= room:
            raise ValueError(
                f'flip_brake_decel_rps2: braking from rate_limit_rps takes '
                f'{math.degrees(stop):.0f} deg, expected less than '
                'flip_guard_tilt_deg + flip_exit_tilt_deg = '
                f'{math.degrees(room):.0f} deg')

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
        Largest box-row violation of ``command``, divided by Q_k (m);
        0 when the guarantee holds (and when only a rate or flip-gate row
        fails).
    max_residual : float
        Largest true-row violation in row units (0 when all hold); the
        rate and flip-gate rows count in N m of torque.
    solve_time_s : float
        Wall time of the whole step (rows, solves, checks).
    qp_iterations : int
        Iterations of the QP solves of this step.
    solver_message : str
        Status text of the last QP solve, '' when none ran.
    rescued : bool
        True when OSQP gave no verified answer and the exact dense solver
        (DAQP) supplied the command instead.
    rotor_violation_n : float
        How far (N) the command's rotor thrusts ``A^-1 u`` lie outside the
        rotors' range: at most 1e-6 with ``input_model='rotors'``; with
        'box' it tells whether the rotors could make the command.
    disturbance_n : ndarray (3,)
        The observer's force estimate the rows used (world frame, N); zeros
        without the observer or without ``t_s``.
    disturbance_bound_n : ndarray (3,)
        Its error bound per world axis (N) by which the rows were tightened.
    tightening_m : float
        The largest row tightening in force this step, m (rows divided by
        Q_k): how much of the box the uncertainty costs.
    disturbance_beyond_authority : bool
        True when holding the vehicle against the estimate would take more
        thrust than the rotors have (``|m G z_I - d_hat| > f_T,max``): the
        observer sees a force the vehicle cannot reject.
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
    rotor_violation_n: float
    disturbance_n: np.ndarray
    disturbance_bound_n: np.ndarray
    tightening_m: float
    disturbance_beyond_authority: bool
    state: np.ndarray
    _rows: np.ndarray = field(repr=False)
    _filter: object = field(repr=False)
    _bounds: tuple = field(repr=False)

    @cached_property
    def barriers(self):
        """v_0..v_4 per face at ``command``, shape (6, 5), FACES order."""
        model = self._filter.model
        lo, hi = self._bounds
        out = np.empty((6, 5))
        out[:, 0:2] = model.state_barriers(self.state)
        out[0::2, 2:5] = (self._rows - lo).reshape(3, 3)
        out[1::2, 2:5] = (hi - self._rows).reshape(3, 3)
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
        row_lo, row_hi = self._bounds
        # the QP aims buffer_m inside the rows: count that as "at the bound"
        near = -(filt.config.buffer_m * filt.row_scale
                 + 10.0 * filt.config.row_tolerance)
        axis = np.repeat(np.arange(3), 3)
        lo = axis[(row_lo - self._rows) >= near] * 2
        hi = axis[(self._rows - row_hi) >= near] * 2 + 1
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
        #: the input box of this step: ``_limits`` unless the rate barrier
        #: tightens the torque box (see _set_rate_box)
        self._tbox = self._limits
        self._rate = None
        self._rate_bounds = None
        if cfg.rate_limit_rps is not None:
            self._rate = BodyRateBarrier(cfg.rate_limit_rps, cfg.rate_gain,
                                         veh)
        self._gate = None
        #: the gate's row of this step, (c0, c_f, c_x, c_y) in N m: a
        #: thrust-only row (c_x = c_y = 0) goes to the thrust interval, any
        #: other to QP row 14
        self._gate_row = None
        self._gate_tau = False
        #: False while the step is solved without the recoverability rows
        self._gate_active = False
        self._gate_buf = cfg.buffer_m
        if cfg.flip_guard_tilt_deg is not None:
            self._gate = FlipGate(
                math.radians(cfg.flip_guard_tilt_deg),
                math.radians(cfg.flip_exit_tilt_deg),
                cfg.flip_commit_rate_rps, cfg.flip_commit_accel_rps2,
                cfg.flip_brake_decel_rps2, cfg.flip_gains, veh, self.box,
                cfg.gains)
        orders = np.array([2, 3, 4] * 3)
        #: Q_k of each of the 9 rows: row / Q_k is in metres
        self.row_scale = self.model.q[np.repeat(np.arange(3), 3), orders]
        self._inv_scale = 1.0 / self.row_scale
        self._rotors = None
        #: thrust range of the step (the box's; with rotors, also theirs)
        self._thrust_limits = (veh.u_min[0], veh.u_max[0])
        #: the torque rows the QP carries: (tau_x, tau_y), and with rotors
        #: tau_z; with rotors whose set lies inside the torque box, the box
        #: rows are left open unless the rate barrier tightens them
        self._torque_rows_open = False
        if cfg.input_model == 'rotors':
            self._rotors = RotorInputSet(veh)
            lo_r, hi_r = self._rotors.thrust_range
            self._thrust_limits = (max(veh.u_min[0], lo_r),
                                   min(veh.u_max[0], hi_r))
            if self._thrust_limits[0] > self._thrust_limits[1]:
                raise ValueError(
                    f'input_model: the rotors make {lo_r:g}..{hi_r:g} N of '
                    f'thrust, outside the input box {veh.u_min[0]:g}..'
                    f'{veh.u_max[0]:g} N')
            self._torque_rows_open = self._rotors.implies_torque_box(
                veh.u_min, veh.u_max)
            #: the thrust region of the rotor rows' secant (see rotor_set)
            self._region = self._thrust_limits
        #: reports rotor_violation_n in either input model
        self._rotor_check = self._rotors or RotorInputSet(veh)
        self._observer = None
        if cfg.disturbance_observer:
            self._observer = DisturbanceObserver(
                veh, cfg.disturbance_bandwidth_rps, cfg.disturbance_rate_bound_nps,
                cfg.disturbance_initial_bound_n, cfg.disturbance_timeout_s,
                cfg.disturbance_noise_sigmas)
        #: the rows' bounds of this step (tightened by the observer's bound)
        self._row_lo, self._row_hi = self.model.row_lower, self.model.row_upper
        self._est = None
        self._backup = None
        if cfg.recovery == 'backup':
            self._backup = BackupController(veh, self.box)
        #: in recovery: from a relaxed step with a large slack until a step
        #: meets the rows again
        self._recovering = False
        self._build_problem()
        self._f_interval = self._thrust_limits
        self._last_command = self.hover_command()
        self._kernel = None
        if cfg.solver == 'dense':
            self._setup_kernel()

    def _setup_kernel(self):
        """
        Set up the compiled step (:func:`.kernel.filter_step`).

        It implements :meth:`step` up to the decision (rows, observer,
        pass-through test, the attempts and their QPs, solved with
        :func:`.kernel.qp_solve`, and without the recoverability
        rows when they cannot be met); the rate barrier's torque box and
        the gate's row are formed here (:meth:`_set_rate_box`,
        :meth:`_set_gate_row`), and the decision, the recovery and the
        fallback stay here too. One step on a hover state, on scratch
        copies of the workspaces, compiles (or loads) the machine code now
        rather than on the first real step.
        """
        self._kernel = fk.kernels()
        self._kernel_qp = self._qp
        self._cst = fk.constants(self)
        self._ws = np.zeros(fk.W_SIZE)
        sin = np.zeros(fk.S_SIZE)
        sin[fk.S_TLO:fk.S_TLO + 4] = self._limits[0]
        sin[fk.S_THI:fk.S_THI + 4] = self._limits[1]
        sin[fk.S_HAS_RATE] = self._rate is not None
        sin[fk.S_HAS_GATE] = self._gate is not None
        self._sin = sin
        obs = self._observer
        self._obs_arrays = ((obs.params, obs.state) if obs is not None else
                            (np.zeros(fk.OP_SIZE), np.zeros(fk.OS_SIZE)))
        x = np.zeros(13)
        x[2] = 0.5 * (self.box.min_m[2] + self.box.max_m[2])
        x[9] = 1.0
        out = np.empty(fk.O_SIZE)
        prm, ost = self._obs_arrays
        self._kernel.filter_step(x, self.hover_command(), 0.0,
                                 obs is not None, self._last_command.copy(),
                                 self._cst, sin.copy(), prm.copy(),
                                 ost.copy(), self._ws.copy(), out)

    # -- set-up ----------------------------------------------------------
    def _build_problem(self):
        """
        Set up the QP in (f_T, v_x, v_y, sigma_1..3), s = k_s * sigma.

        Rows (14 with ``input_model='box'``)::

            0-2   order-4 rows - k_s sigma <= u
            3-5   order-4 rows + k_s sigma >= l
            6     F_lo <= f_T <= F_hi       (thrust interval / region)
            7-10  v - (tau_max / f_ref) f_T <= 0 ;  v - (tau_min / f_ref) f_T >= 0
            rotors only: the projected rotor rows G (f_T, v) <= h
                  (:meth:`RotorInputSet.lifted_rows`, 12 for a '+' frame)
            then  sigma >= 0 (3 rows)

        With ``k_s = sqrt(1 mm / rho)`` the quadratic slack cost is
        ``sigma^2`` and the linear one ``rho k_s sigma``.

        With the flip gate, one more row, without slack::

            last  lin f_T / f_ref + c . v >= rhs / f_ref

        (the gate's torque row ``c0 + c_f f_T + c . tau >= 0`` times
        f_T / f_ref, see :meth:`_fill_gate_row`). It is written only when
        some admissible input meets it, so the QP stays feasible (the box
        rows keep their slack), and left out otherwise.
        """
        rho = self.config.slack_penalty
        k_s = math.sqrt(self._SLACK_QUAD_M / rho)
        gate = self._gate is not None
        n_rot = self._rotors.rows if self._rotors is not None else 0
        n = 6
        i_rot = 11                               # first rotor row
        i_sl = i_rot + n_rot                     # first slack row
        m = i_sl + 3 + gate
        self._i_gate = i_sl + 3
        a_qp = np.zeros((m, n))
        eye = np.eye(3)
        a_qp[0:3, 3:6] = -k_s * eye
        a_qp[3:6, 3:6] = k_s * eye
        a_qp[6, 0] = 1.0
        a_qp[7, 1] = a_qp[8, 1] = 1.0
        a_qp[9, 2] = a_qp[10, 2] = 1.0
        a_qp[i_sl:i_sl + 3, 3:6] = eye
        mask = a_qp != 0.0
        mask[0:6, 0:3] = True                   # filled on every step
        mask[7:11, 0] = True
        mask[i_rot:i_sl, 0:3] = True
        if gate:
            mask[m - 1, 0:3] = True
        self._a_qp = a_qp
        self._l_qp = np.array([-INF] * 3 + [0.0] * 3 + [0.0]
                              + [-INF, 0.0, -INF, 0.0] + [-INF] * n_rot
                              + [0.0] * 3 + [-INF] * gate)
        self._u_qp = np.array([0.0] * 3 + [INF] * 3 + [0.0]
                              + [0.0, INF, 0.0, INF] + [INF] * n_rot
                              + [INF] * 3 + [INF] * gate)
        self._p_qp = np.full(n, 2.0)
        self._q_qp = np.array([0.0] * 3 + [rho * k_s] * 3)
        if n_rot:
            # views: RotorInputSet.lifted_rows writes the rows in place
            self._rot_rows = (a_qp[i_rot:i_sl, 0:3], self._u_qp[i_rot:i_sl])
            if self._torque_rows_open and self._rate is None:
                # the rotor set lies inside the torque box: its rows are
                # redundant (kept, open, so the layout does not change)
                self._l_qp[7:11] = -INF
                self._u_qp[7:11] = INF
        iters = self.config.max_iterations
        self._qp = make_backend(self.config.solver, n, mask, max_iter=iters)
        self._rescue = None
        if (self.config.solver == 'osqp' and self.config.exact_rescue
                and 'daqp' in available_backends()):
            self._rescue = make_backend('daqp', n, mask, max_iter=iters)
        # the compiled step's rescue when its dense solver fails (rare)
        self._exact = None
        if (self.config.solver == 'dense' and self.config.exact_rescue
                and 'daqp' in available_backends()):
            self._exact = make_backend('daqp', n, mask, max_iter=iters)

    def hover_command(self):
        """
        Hover thrust m G with zero torque, shape (4,), clipped to the inputs.

        With rotors: clipped to their thrust range too (and then what the
        rotors make of it).
        """
        veh = self.config.vehicle
        u = veh.clip([veh.hover_thrust_n, 0.0, 0.0, 0.0])
        if self._rotors is not None:
            lo, hi = self._thrust_limits
            u[0] = min(max(u[0], lo), hi)
            u = veh.clip(self._rotors.saturate(u))
        return u

    # -- the step --------------------------------------------------------
    def step(self, x, u_nominal, t_s=None):
        """
        Filter one nominal command.

        Parameters
        ----------
        x : array (13,)
            Flat state (see :mod:`quad_cbf_ros.core.model.dynamics`), finite, unit
            quaternion.
        u_nominal : array (4,)
            Nominal [f_T (N), tau_x, tau_y, tau_z (N m, body)], finite.
        t_s : float or None
            The time of the state x, s (any epoch). With it the disturbance
            observer (if configured) takes x and the last returned command,
            and the rows use its estimate and bound; without it the filter
            works on its own model alone.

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
        if self._kernel is not None and self._qp is self._kernel_qp:
            # (a backend put in place of the filter's own, as the tests do
            # with a failing one, is used through the Python step)
            return self._step_kernel(x, u_nominal, t_s, t0)
        x = np.asarray(x, dtype=float)
        u0 = np.asarray(u_nominal, dtype=float)
        if x.shape != (13,) or u0.shape != (4,):
            raise ValueError(f'filter: expected x (13,) and u (4,), got '
                             f'{x.shape} and {u0.shape}')
        if not math.isfinite(float(x.sum()) + float(u0.sum())):
            raise ValueError('filter: state or nominal command is not finite')
        c, a = self.model.lifted_rows(x)
        est = None
        if t_s is not None and self._observer is not None:
            est = self._observer.update(t_s, x, self._last_command)
            c, lo, hi = self._robust_rows(c, est)
        else:
            lo, hi = self.model.row_lower, self.model.row_upper
        self._row_lo, self._row_hi = lo, hi
        self._est = est
        rate = self._rate
        if rate is not None:
            self._set_rate_box(x)
        gate = self._gate
        if gate is not None:
            self._set_gate_row(x)
        extra = rate is not None or gate is not None
        if (u0 >= self._u_min).all() and (u0 <= self._u_max).all() and (
                self._rotors is None
                or self._rotors.violation(u0) <= PASS_THROUGH_ROTOR_N):
            g = self._rows_at(c, a, u0)
            if (g >= lo).all() and (g <= hi).all() and (
                    not extra or self._extra_residual(u0) == 0.0):
                self._recovering = False
                return self._result(x, u0.copy(), FilterStatus.PASS_THROUGH,
                                    g, t0, 0, '')
        cmd, g, verified, converged, iters, message, rescued = \
            self._solve_step_rows(c, a, u0, extra)
        return self._conclude(x, c, a, u0, cmd, g, verified, converged, iters,
                              message, rescued, extra, t0)

    def _solve_step_rows(self, c, a, u0, extra):
        """
        Solve the step's rows, with the recoverability rows if ``extra``.

        Returns what :meth:`_attempt` returns, iterations summed.
        """
        a_s = a * self._inv_scale[:, None]
        cmd, g, verified, converged, iters, message, rescued = \
            self._solve_rows(c, a, a_s, u0)
        if extra and not (cmd is not None and verified):
            # The recoverability rows are helpers of the box: they must never
            # cost a box row. Solve again without them; if the box then
            # holds, the step is relaxed (a helper fails) but the box exact.
            self._tbox = self._limits
            self._gate_active = False
            alt = self._solve_rows(c, a, a_s, u0)
            iters += alt[4]
            if alt[0] is not None and (
                    cmd is None or alt[2]
                    or self._violation(alt[1]) < self._violation(g)):
                cmd, g, verified, converged, _, message, rescued = alt
                message = f'{message}; without the recoverability rows'
        return cmd, g, verified, converged, iters, message, rescued

    def _conclude(self, x, c, a, u0, cmd, g, verified, converged, iters,
                  message, rescued, extra, t0):
        """Decide the status of a solved step, recover or fall back; the result."""
        if cmd is not None and verified and (
                not extra or self._extra_residual(cmd)
                <= self.config.row_tolerance):
            status = FilterStatus.ACTIVE
        elif cmd is not None and verified:
            status = FilterStatus.RELAXED      # the box holds, a helper not
        elif cmd is not None and converged:
            status = FilterStatus.RELAXED      # the least relaxation
            slack = float((np.maximum(self._row_lo - g, g - self._row_hi)
                           * self._inv_scale).max())
            backup = None if self._backup is None else self._backup_command(x)
            if backup is not None and (
                    self._recovering or slack > self._RECOVERY_SLACK_M):
                # far from any command that meets the rows, the least
                # relaxation is myopic (full thrust sideways, say): level and
                # brake, back toward the box, until the rows can be met again
                self._recovering = True
                cmd = self._admissible(backup)
                g = self._rows_at(c, a, cmd)
                message = f'{message}; recovery: backup (level and brake)'
            elif backup is not None and cmd[0] < self._backup.last_floor_n:
                # The least relaxation cuts the thrust below what attitude
                # control needs (rotors make no torque without thrust): an
                # inverted vehicle would fall inverted. Keep that thrust and
                # level with the backup's torques (the rows barely depend
                # on torque at such a thrust).
                cmd = self._admissible(np.array((
                    self._backup.last_floor_n, *backup[1:4])))
                g = self._rows_at(c, a, cmd)
                message = f'{message}; recovery: thrust floor and backup torques'
            elif cmd[0] <= 1e-9 and self._rotors is None:
                # The least relaxation cut the thrust: then no box row
                # depends on the torque, and the nominal's torque can hold
                # an inverted vehicle inverted while it falls. Use that
                # freedom to turn the thrust back up (rows unchanged).
                cmd = cmd.copy()
                cmd[1:3] = self._righting_torque(x)
                message = f'{message}; righting torque at zero thrust'
        else:
            cmd, g = self._fallback(c, a, u0, cmd)
            status = FilterStatus.FALLBACK
            if self._recovering:
                # the solver failed during a recovery: keep recovering
                cmd = self._admissible(self._backup_command(x))
                g = self._rows_at(c, a, cmd)
                message = f'{message}; recovery: backup (level and brake)'
        if status is FilterStatus.ACTIVE:
            self._recovering = False
        return self._result(x, cmd, status, g, t0, iters, message, rescued)

    def _step_kernel(self, x, u_nominal, t_s, t0):
        """:meth:`step` through the compiled kernel (see _setup_kernel)."""
        # copies: the kernel takes writable contiguous float64 arrays
        x = np.array(x, dtype=float)
        u0 = np.array(u_nominal, dtype=float)
        if x.shape != (13,) or u0.shape != (4,):
            raise ValueError(f'filter: expected x (13,) and u (4,), got '
                             f'{x.shape} and {u0.shape}')
        out = np.empty(fk.O_SIZE)
        prm, ost = self._obs_arrays
        use_obs = t_s is not None and self._observer is not None
        sin = self._sin
        extra = self._rate is not None or self._gate is not None
        if extra:
            if not math.isfinite(float(x.sum()) + float(u0.sum())):
                raise ValueError('filter: state or nominal command is not '
                                 'finite')
            if self._rate is not None:
                self._set_rate_box(x)
                b = self._rate_bounds
                sin[fk.S_RATE:fk.S_RATE + 4] = (b[0], b[1], b[2], b[3])
            lo_t, hi_t = self._tbox
            sin[fk.S_TLO:fk.S_TLO + 4] = lo_t
            sin[fk.S_THI:fk.S_THI + 4] = hi_t
            sin[fk.S_GATE_ACTIVE] = True      # the rows in force
            if self._gate is not None:
                self._set_gate_row(x)
                sin[fk.S_GATE:fk.S_GATE + 4] = self._gate_row
                sin[fk.S_GATE_TAU] = self._gate_tau
        self._kernel.filter_step(x, u0, float(t_s) if use_obs else 0.0,
                                 use_obs, self._last_command, self._cst, sin,
                                 prm, ost, self._ws, out)
        kind = out[fk.O_KIND]
        if kind < 0.0:
            raise ValueError('filter: state or nominal command is not finite')
        lo = out[fk.O_LO:fk.O_LO + 9]
        hi = out[fk.O_HI:fk.O_HI + 9]
        g = out[fk.O_G:fk.O_G + 9]
        self._row_lo, self._row_hi = lo, hi
        if extra and sin[fk.S_GATE_ACTIVE] == 0.0:
            # solved without the recoverability rows: as _solve_rows leaves it
            self._tbox = self._limits
            self._gate_active = False
        if kind == 0.0 or (kind == 1.0 and out[fk.O_VERIFIED] == 1.0 and (
                not extra
                or out[fk.O_EXTRA] <= self.config.row_tolerance)):
            # pass_through or active: the kernel summarised the command
            self._recovering = False
            cmd = out[fk.O_CMD:fk.O_CMD + 4]
            self._last_command = cmd
            max_res, slack, rotor, tight, beyond, res_x = \
                out[fk.O_MAX_RES:fk.O_EXTRA + 1].tolist()
            max_res = max(max_res, res_x)
            if use_obs:
                dist = out[fk.O_EST:fk.O_EST + 3]
                bound = out[fk.O_EST + 3:fk.O_EST + 6]
                beyond = beyond == 1.0
            else:
                dist = bound = _ZERO3
                tight, beyond = 0.0, False
            if kind == 0.0:
                status, iters, message = FilterStatus.PASS_THROUGH, 0, ''
            else:
                status = FilterStatus.ACTIVE
                iters = int(out[fk.O_ITERS])
                message = fk.MESSAGES[int(out[fk.O_MESSAGE])]
                if sin[fk.S_WITHOUT] == 1.0:
                    message = f'{message}; without the recoverability rows'
            return _new_result(cmd, status, True, 0.0, max_res,
                               time.perf_counter() - t0, iters, message,
                               False, rotor, dist, bound, tight, beyond, x, g,
                               self, (lo, hi))
        self._est = None
        if use_obs:
            self._est = DisturbanceEstimate(
                out[fk.O_EST:fk.O_EST + 3], out[fk.O_EST + 3:fk.O_EST + 6],
                True, '')
        c = out[fk.O_C:fk.O_C + 9]
        a = out[fk.O_A:fk.O_A + 27].reshape(9, 3)
        cmd = out[fk.O_CMD:fk.O_CMD + 4] if kind == 1.0 else None
        message = fk.MESSAGES[int(out[fk.O_MESSAGE])]
        if sin[fk.S_WITHOUT] == 1.0:
            message = f'{message}; without the recoverability rows'
        verified = out[fk.O_VERIFIED] == 1.0
        converged = out[fk.O_CONVERGED] == 1.0
        iters = int(out[fk.O_ITERS])
        rescued = False
        if (cmd is None or not converged) and self._exact is not None:
            # The dense solver failed on the step's always-feasible QP (a
            # dependency decided by rounding on nearly dependent rotor rows,
            # found by the realizability property test): the exact DAQP
            # solves the same QPs through the Python step's methods, on the
            # rows (and observer estimate) the kernel formed.
            alt = self._exact_rescue(c, a, u0, extra)
            if alt is not None:
                cmd, g, verified, converged, more, msg = alt
                iters += more
                rescued = True
                message = f'{message}; exact rescue: {msg}'
        return self._conclude(x, c, a, u0, cmd, g, verified, converged,
                              iters, message, rescued, extra, t0)

    def _exact_rescue(self, c, a, u0, extra):
        """
        Solve the step's QPs again with DAQP; None if it finds no command.

        Returns (cmd, rows at cmd, verified, converged, iterations, message).
        """
        own = self._qp
        self._qp = self._exact
        try:
            cmd, g, verified, converged, iters, message, _ = \
                self._solve_step_rows(c, a, u0, extra)
        finally:
            self._qp = own
        if cmd is None:
            return None
        return cmd, g, verified, converged, iters, message

    #: a least relaxation missing the rows by more than this (m) hands over
    #: to the backup controller
    _RECOVERY_SLACK_M = 0.1

    def _backup_command(self, x):
        """Return the backup controller's command (4,), given the force estimate."""
        est = self._est
        return self._backup(0.0, x, None if est is None else est.force_n)

    def _admissible(self, u):
        """
        Return the backup's u (4,) made admissible.

        With rotors, the priority mixer with attitude first: the backup
        must turn the vehicle, and at full thrust the rotors have no torque
        left (the thrust gives way instead).
        """
        veh = self.config.vehicle
        if self._rotors is not None:
            return self._rotors.allocate(u, veh.u_min, veh.u_max,
                                         priority='attitude')
        return veh.clip(u)

    #: natural frequency (rad/s) and damping of the righting torque
    _RIGHTING_WN = 8.0
    _RIGHTING_ZETA = 0.9

    def _righting_torque(self, x):
        """
        Return (tau_x, tau_y) (N m) that turn z_B back toward the world z.

        An attitude PD on the tilt about the axis ``z_B x z_I`` (any body
        horizontal axis when upside down), rate damping and the gyroscopic
        term, ``J (w_n^2 theta a - 2 zeta w_n omega) + omega x J omega``,
        clipped to the torque box of the step.
        """
        from ..model.rotation import rotation_matrix
        R = rotation_matrix(x[6:10])
        z_b = R[:, 2]
        axis = np.array((z_b[1], -z_b[0], 0.0))          # z_B x z_I (world)
        s = float(np.linalg.norm(axis))
        tilt = math.atan2(s, float(z_b[2]))
        axis_b = R.T @ axis / s if s > 1e-9 else np.array((1.0, 0.0, 0.0))
        j = np.asarray(self.config.vehicle.inertia_kgm2)
        w = np.asarray(x[10:13], dtype=float)
        wn, zeta = self._RIGHTING_WN, self._RIGHTING_ZETA
        tau = j * (wn * wn * tilt * axis_b - 2.0 * zeta * wn * w) + np.cross(w, j * w)
        lo, hi = self._tbox
        return (min(max(float(tau[0]), lo[1]), hi[1]),
                min(max(float(tau[1]), lo[2]), hi[2]))

    def _robust_rows(self, c, est):
        """
        Shift the rows by the force estimate, tighten them by its bound.

        Returns ``(c, lo, hi)`` (9,) each: ``c + G d_hat`` and the bounds
        moved inwards by ``|G| e_bar`` per row, ``G = Gamma_k2 / m`` of the
        row's axis.
        """
        axis = np.repeat(np.arange(3), 3)
        gain = self.model.force_gain
        c = c + gain * est.force_n[axis]
        tight = np.abs(gain) * est.bound_n[axis]
        lo = self.model.row_lower + tight
        hi = self.model.row_upper - tight
        # a bound wider than the row's range pins the row at its middle
        mid = 0.5 * (self.model.row_lower + self.model.row_upper)
        lo = np.minimum(lo, mid)
        hi = np.maximum(hi, mid)
        return c, lo, hi

    def _solve_rows(self, c, a, a_s, u0):
        """
        Attempt with the buffer, then (if that fails) without it.

        Returns what :meth:`_attempt` returns, iterations summed.
        """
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
        return cmd, g, verified, converged, iters, message, rescued

    def _attempt(self, c, a, a_s, u0, buf):
        """
        Solve for rows tightened by ``buf`` (m); verify on the true rows.

        Returns (cmd or None, rows at cmd, verified, converged, iterations,
        message, rescued).
        """
        scale = self._inv_scale
        lo_s = (self._row_lo - c) * scale + buf
        hi_s = (self._row_hi - c) * scale - buf
        thr = self._THRUST_ROWS
        a_f, lo_t, hi_t = a_s[thr, 0], lo_s[thr], hi_s[thr]
        f_lo, f_hi, ok = self._thrust_interval(a_f, lo_t, hi_t)
        if not ok and buf > 0.0:
            # A row with a near-zero thrust coefficient (x and y at a level
            # attitude: thrust barely moves x) cannot be pushed buf inside
            # by thrust; the true rows may still all hold. Take their exact
            # interval before settling for the least violation.
            f_lo0, f_hi0, ok0 = self._thrust_interval(a_f, lo_t - buf, hi_t + buf)
            if ok0:
                f_lo, f_hi = f_lo0, f_hi0
        if f_hi - f_lo < 1e-4 * self._limits[1][0]:
            # a (nearly) pinned thrust: make it an equality, which OSQP
            # treats as such (a sliver of an inequality stalls its ADMM)
            f_lo = f_hi = 0.5 * (f_lo + f_hi)
        self._gate_buf = buf
        if self._gate_active and not self._gate_tau:
            f_lo, f_hi = self._gate_interval(f_lo, f_hi, buf)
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
        solve = self._solve
        if self._rotors is not None:
            solve = self._solve_rotors
            self._step_rows = (c, a)
        cmd, converged, iters, message = solve(self._qp, a_snap, u0, f_ref)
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
            cmd_r, conv_r, it_r, msg_r = solve(self._rescue, a_snap, u0,
                                               f_ref)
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
        lo, hi = self._tbox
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

    #: half-width of the rotor rows' first thrust region, fraction of f_ref
    _REGION_FRACTION = 0.2
    #: ... and at least this, N
    _REGION_MIN_N = 0.5
    #: a rotor within this of its range (N) makes the region shrink
    _ROTOR_ACTIVE_N = 1e-3
    #: thrust segments searched when the rows cannot be met near the start
    _SEGMENTS = 8
    #: an answer this close (relative) to its region's end lies on it
    _AT_END = 1e-9

    def _solve_rotors(self, backend, a_snap, u0, f_ref):
        """
        Solve the QP with the rotor rows, refining them around the answer.

        The rotor rows (:meth:`RotorInputSet.lifted_rows`) are sufficient
        on a thrust region ``[s_lo, s_hi]`` (within the thrust interval), to
        which the QP's thrust is restricted, with the tangent at the
        region's centre. The first region is ``f_ref +- 20 %``. If the rows
        cannot be met there, the thrust interval is searched in
        ``_SEGMENTS`` regions (the feasible thrusts can be a narrow sliver
        far from the nominal's, and a single loose region misses it); the
        best candidate is then refined: each re-solve moves the region and
        the objective's torque guess to the last answer, and shrinks the
        region by 4 while the answer stays inside it or a rotor is at its
        range (which makes the rows exact there). Every candidate is checked
        on the true rows; the best checked one is returned: meeting the rows
        first, then the true objective, else the least violation. Returns
        what :meth:`_solve` returns.
        """
        f_lo, f_hi = self._f_interval
        if f_hi <= 1e-9 and self._rotors.f_min == 0.0:
            # thrust pinned at zero: the rotors are off and there is no
            # torque; nothing to solve (and a degenerate QP for the solvers)
            return (self._realizable(np.zeros(4)), True, 0,
                    'thrust pinned at zero: rotors off')
        floor = self.config.thrust_floor_n
        lo, hi = self._tbox
        tau0 = tuple(min(max(float(u0[i]), lo[i]), hi[i]) for i in (1, 2))
        half = max(self._REGION_MIN_N, self._REGION_FRACTION * f_ref)
        # f_ref is at least thrust_floor_n; the region is centred on the
        # thrust the solve starts from, inside the interval
        centre = min(max(f_ref, f_lo), f_hi)
        region = (max(f_lo, centre - half), min(f_hi, centre + half))
        best = self._rotor_try(backend, a_snap, u0, f_ref, tau0, region, None)
        iters = best[4]
        if not best[2] and region != (f_lo, f_hi):
            edges = np.linspace(f_lo, f_hi, self._SEGMENTS + 1).tolist()
            for s_lo, s_hi in zip(edges[:-1], edges[1:]):
                mid = 0.5 * (s_lo + s_hi)
                cand = self._rotor_try(backend, a_snap, u0, max(mid, floor),
                                       tau0, (s_lo, s_hi), best)
                iters += cand[4]
                best = cand
            half = 0.5 * (f_hi - f_lo) / self._SEGMENTS
        # refine around the best candidate
        for _ in range(1 + self.config.objective_refinements):
            cmd, conv = best[1], best[3]
            if cmd is None or not conv:
                break
            new_ref = max(float(cmd[0]), floor)
            # as with the input box: a thrust that stays where the surrogate
            # objective is exact ends the refinement (the torque guess only
            # adds the first-order term of the objective)
            moved = abs(new_ref - f_ref) > 1e-4 * f_ref
            thrusts = self._rotors.thrusts(cmd)
            at_range = (thrusts.max() > self._rotors.f_max - self._ROTOR_ACTIVE_N
                        or thrusts.min() < self._rotors.f_min + self._ROTOR_ACTIVE_N)
            reg = best[7]
            # strictly inside the region (by more than rounding: an answer
            # on a region's end is there to the solver's last bits only)
            tol = self._AT_END * max(1.0, float(cmd[0]))
            interior = (reg[0] + tol < cmd[0] < reg[1] - tol
                        or reg == (f_lo, f_hi))
            if not moved and not (at_range and half > 1e-3 * f_ref):
                break
            if not moved or interior:
                half *= 0.25
            f_ref = new_ref
            centre = min(max(float(cmd[0]), f_lo), f_hi)
            region = (max(f_lo, centre - half), min(f_hi, centre + half))
            nxt = self._rotor_try(backend, a_snap, u0, f_ref,
                                  (float(cmd[1]), float(cmd[2])), region, best)
            iters += nxt[4]
            if nxt is best:         # no better candidate: stop here
                break
            best = nxt
        if best[1] is None:
            return None, False, iters, best[5]
        return best[1], best[3], iters, best[5]

    def _rotor_try(self, backend, a_snap, u0, f_ref, tau, region, best):
        """
        Solve once on a thrust region; return the better of it and ``best``.

        A candidate is ``(rank, cmd, ok, converged, iterations, message,
        torque guess, region)``; rank orders commands meeting the rows by
        the true objective before the others by their violation. The
        iterations of the returned tuple are this solve's.
        """
        c, a = self._step_rows
        self._region = region
        self._tangent = 0.5 * (region[0] + region[1]) if best is not None \
            else min(max(f_ref, region[0]), region[1])
        self._fill(a_snap, u0, f_ref, tau)
        sol = backend.solve(self._p_qp, self._q_qp, self._a_qp, self._l_qp,
                            self._u_qp)
        cand = None
        if sol.x is not None:
            cmd = self._recover(sol.x, u0, f_ref)
            viol = self._violation(self._rows_at(c, a, cmd))
            ok = viol <= self.config.row_tolerance
            rank = (0, self._cost(cmd, u0)) if ok else (1, viol)
            cand = (rank, cmd, ok, sol.status is QPStatus.SOLVED,
                    sol.iterations, sol.message, tau, region)
        if best is None:
            return cand or ((2, 0.0), None, False, False, sol.iterations,
                            sol.message, tau, region)
        if cand is not None and cand[0] < best[0]:
            return cand
        return best[:4] + (sol.iterations,) + best[5:]

    def _cost(self, u, u0):
        """Return the QP's objective at u (4,): weighted squares of f_T, tau_x, tau_y."""
        w0, w1, w2 = self._wt[:3]
        return (w0 * (u[0] - u0[0]) ** 2 + w1 * (u[1] - u0[1]) ** 2
                + w2 * (u[2] - u0[2]) ** 2)

    # -- helpers ---------------------------------------------------------
    def _thrust_interval(self, a_f, lo, hi):
        """
        Return the thrust interval (N) meeting, or least violating, 1-D rows.

        Rows ``lo_i <= a_i f <= hi_i`` (scaled, m). Returns ``(f_lo, f_hi,
        True)``, the interval of f in [f_min, f_max] where all hold; if
        there is none, ``(f_lo, f_hi, False)`` with the interval minimising
        ``sum_i violation_i(f)`` (convex, piecewise linear, so its
        minimisers form an interval between breakpoints).
        """
        f_lo, f_hi = self._thrust_limits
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
            return f_lo, f_hi, True
        f_min, f_max = self._thrust_limits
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
        return min(at), max(at), False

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
        tx, ty = tau[0], tau[1]
        q[0] = -2.0 * w0 * u0[0] - 2.0 * (w1 * (tx - u0[1]) * tx
                                          + w2 * (ty - u0[2]) * ty) / f_ref
        q[1] = -2.0 * w1 * u0[1]
        q[2] = -2.0 * w2 * u0[2]
        a_qp[0:3, 0] = a_snap[:, 0]
        a_qp[0:3, 1:3] = a_snap[:, 1:3] * f_ref
        a_qp[3:6, 0:3] = a_qp[0:3, 0:3]
        lo, hi = self._tbox
        inv = 1.0 / f_ref
        a_qp[7, 0] = -hi[1] * inv
        a_qp[8, 0] = -lo[1] * inv
        a_qp[9, 0] = -hi[2] * inv
        a_qp[10, 0] = -lo[2] * inv
        if self._rotors is not None:
            self._fill_rotors(f_ref)
        if self._gate is not None:
            if self._gate_active and self._gate_tau:
                self._fill_gate_row(inv)
            else:
                self._l_qp[self._i_gate] = -INF

    def _fill_rotors(self, f_ref):
        """Write the thrust region and the rotor rows of this solve."""
        s_lo, s_hi = self._region
        self._l_qp[6] = s_lo
        self._u_qp[6] = s_hi
        # the tangent touches at the region's centre (f_ref has a floor)
        self._rotors.lifted_rows(f_ref, self._tangent, s_lo, s_hi,
                                 *self._rot_rows)

    def _fill_gate_row(self, inv):
        """
        Write QP row 14: the gate's torque row times f_T / f_ref.

        ``(c0 - buf) f + c_f f^2 + c . w >= 0``; the f^2 term is bounded
        below by its secant over the thrust interval [f_lo, f_hi] when
        c_f < 0 and by its tangent at f_ref (clipped to the interval) when
        c_f > 0 (``f^2 >= 2 t f - t^2``): a sufficient affine row, exact at
        the ends of the interval when c_f < 0 and at f_T = f_ref when
        c_f > 0 (the refinements move f_ref to the answer). The row is hard
        (no slack) and written only when some torque meets the true row at
        f_lo, so the QP stays feasible (a soft
        lifted row would scale with f_T and let the QP escape to a tiny
        thrust where breaking it costs nothing). When no torque meets it the
        row is left out (l = -inf): a helper that cannot hold must not pull
        the thrust down; the step will not verify.
        """
        c0, c_f, c_x, c_y = self._gate_row
        c0 -= self._gate_buffer
        f_lo, f_hi = self._f_interval
        if c_f >= 0.0:
            # tangent of f^2 at t: the help of thrust, counted where it is
            # exact (with rotors the torque needs thrust, so dropping it
            # would force torque that only a thrust the box rows refuse
            # can make)
            t = min(max(1.0 / inv, f_lo), f_hi)
            lin, rhs = c0 + 2.0 * c_f * t, c_f * t * t
        else:
            lin, rhs = c0 + c_f * (f_lo + f_hi), c_f * f_lo * f_hi
        lo, hi = self._tbox
        best = (max(c_x * lo[1], c_x * hi[1]) + max(c_y * lo[2], c_y * hi[2]))
        i = self._i_gate
        if c0 + min(c_f, 0.0) * f_lo + best < 0.0:
            self._l_qp[i] = -INF
            return
        a_qp = self._a_qp
        a_qp[i, 0] = lin * inv
        a_qp[i, 1] = c_x
        a_qp[i, 2] = c_y
        self._l_qp[i] = rhs * inv

    def _recover(self, z, u0, f_ref):
        """Command (4,) in the input box from a solution (f_T, v_x, v_y)."""
        lo, hi = self._tbox
        # The thrust interval is a bound on f_T alone: clipping to it makes
        # the order-2 and order-3 rows exact whatever the solver tolerance.
        f_lo, f_hi = self._f_interval
        f = min(max(float(z[0]), f_lo, lo[0]), f_hi, hi[0])
        if self._rotors is not None:
            return self._recover_rotors(f, z, u0, f_ref)
        if f > 1e-9:
            k = f_ref / f
            tx, ty = float(z[1]) * k, float(z[2]) * k
        else:                      # no box row depends on tau when f_T = 0
            tx, ty = float(u0[1]), float(u0[2])
            if self._gate_active and self._gate_tau:
                tx, ty = self._gate_torque(tx, ty)
        return np.array((f, min(max(tx, lo[1]), hi[1]),
                         min(max(ty, lo[2]), hi[2]),
                         min(max(float(u0[3]), lo[3]), hi[3])))

    def _recover_rotors(self, f, z, u0, f_ref):
        """
        Command (4,) the rotors can make, from a solution (f_T, v_x, v_y).

        tau = v f_ref / f_T (zero at zero thrust: with f_min = 0 the rotors
        have no torque then); tau_z is then the nominal's clipped into the
        interval the rotors leave it (:meth:`RotorInputSet.yaw_interval`).
        Solver tolerance can leave a rotor a hair outside its range: the
        rotors' own saturation (``A clip(A^-1 u)``) takes it back.
        """
        lo, hi = self._tbox
        rot = self._rotors
        if f > 1e-9:
            k = f_ref / f
            tx, ty = float(z[1]) * k, float(z[2]) * k
        else:
            tx = ty = 0.0
        tx = min(max(tx, lo[1]), hi[1])
        ty = min(max(ty, lo[2]), hi[2])
        z_lo, z_hi = rot.yaw_interval(f, tx, ty)
        z_lo, z_hi = max(z_lo, lo[3]), min(z_hi, hi[3])
        if z_lo <= z_hi:
            tz = min(max(float(u0[3]), z_lo), z_hi)
        else:
            # solver tolerance or rounding left (f_T, tau_x, tau_y) a hair
            # outside the projection: the middle of the (crossed) interval
            # misses the rotors' range by as little, saturated below
            tz = min(max(0.5 * (z_lo + z_hi), lo[3]), hi[3])
        cmd = np.array((f, tx, ty, tz))
        if rot.violation(cmd) > 0.0:
            cmd = np.minimum(np.maximum(rot.saturate(cmd), lo), hi)
        return cmd

    def _realizable(self, u):
        """Return u (4,) clipped to the inputs (with rotors: what they make)."""
        veh = self.config.vehicle
        u = veh.clip(u)
        if self._rotors is not None and self._rotors.violation(u) > 0.0:
            u = veh.clip(self._rotors.saturate(u))
        return u

    @staticmethod
    def _rows_at(c, a, u):
        f = float(u[0])
        return c + a @ np.array((f, f * u[1], f * u[2]))

    def _violation(self, g):
        """Largest true-row violation (row units), <= 0 when all hold."""
        return float(np.maximum(self._row_lo - g,
                                g - self._row_hi).max())

    def _fallback(self, c, a, u0, iterate=None):
        """Least-violating (in metres) of a few always-available commands."""
        cands = [self._last_command, self._realizable(u0),
                 self.hover_command(), self._realizable([0.0, 0.0, 0.0, 0.0])]
        if iterate is not None:
            cands.insert(0, iterate)
        if self._rate is not None:     # torques into this step's torque box
            lo, hi = self._tbox
            cands = [np.minimum(np.maximum(u, lo), hi) for u in cands]
            if self._rotors is not None:
                cands = [self._realizable(u) for u in cands]
        best = None
        for u in cands:
            g = self._rows_at(c, a, u)
            viol = float((np.maximum(self._row_lo - g,
                                     g - self._row_hi)
                          * self._inv_scale).max())
            if best is None or viol < best[0]:
                best = (viol, np.array(u, dtype=float), g)
        return best[1], best[2]

    def _set_rate_box(self, x):
        """
        Intersect the torque box with the rate barrier's bounds at x.

        Sets ``_tbox`` (the input box of this step) and ``_rate_bounds``.
        Where the bounds leave no torque in the box (the rate is beyond what
        the torque can bring back at rate alpha), the box end closest to
        them is used and the step cannot be verified.
        """
        lo, hi = self._limits
        bounds = self._rate.torque_bounds(x)
        self._rate_bounds = bounds
        t_lo = list(lo)
        t_hi = list(hi)
        for i in (1, 2):
            b_lo, b_hi = bounds[2 * i - 2], bounds[2 * i - 1]
            new_lo = max(lo[i], b_lo)
            new_hi = min(hi[i], b_hi)
            if new_lo > new_hi:
                new_lo = new_hi = hi[i] if b_lo > hi[i] else lo[i]
            t_lo[i] = new_lo
            t_hi[i] = new_hi
        self._tbox = (tuple(t_lo), tuple(t_hi))

    @property
    def _gate_buffer(self):
        """Buffer of the gate's row in this attempt (N m; the box's, in m)."""
        return self._gate_buf

    def _set_gate_row(self, x):
        """Form the flip gate's row of this step (see ``_gate_row``)."""
        row = self._gate.rows(x)[1]
        self._gate_row = row
        self._gate_tau = abs(row[2]) + abs(row[3]) > 1e-12
        self._gate_active = True

    def _gate_interval(self, f_lo, f_hi, buf):
        """
        Intersect the thrust interval with the gate's thrust-only row.

        The row ``c0 + c_f f >= 0`` is aimed ``buf`` inside. If that leaves
        no thrust, the gate gives way (the box rows keep their interval)
        and the step cannot be verified.
        """
        c0, c_f = self._gate_row[0:2]
        c0 -= buf
        lo, hi = f_lo, f_hi
        if c_f > 0.0:
            lo = max(lo, -c0 / c_f)
        elif c_f < 0.0:
            hi = min(hi, -c0 / c_f)
        elif c0 < 0.0:
            return f_lo, f_hi
        return (lo, hi) if lo <= hi else (f_lo, f_hi)

    def _gate_torque(self, tx, ty):
        """
        Torque (tau_x, tau_y) meeting the gate's torque row, near (tx, ty).

        Used at f_T = 0, where tau is not set by the lifted variables: the
        projection onto the row's half-plane, clipped to the torque box; if
        the clip breaks the row, the box corner that best meets it.
        """
        c0, _, c_x, c_y = self._gate_row
        lo, hi = self._tbox
        short = self._gate_buffer - (c0 + c_x * tx + c_y * ty)
        if short > 0.0:                      # step along the normal
            k = short / (c_x * c_x + c_y * c_y)
            tx += k * c_x
            ty += k * c_y
        tx = min(max(tx, lo[1]), hi[1])
        ty = min(max(ty, lo[2]), hi[2])
        if c0 + c_x * tx + c_y * ty < 0.0:
            tx = hi[1] if c_x > 0.0 else lo[1]
            ty = hi[2] if c_y > 0.0 else lo[2]
        return tx, ty

    def _extra_residual(self, u):
        """Largest violation of the rate and gate rows at u (>= 0)."""
        out = 0.0
        if self._rate is not None:
            out = self._rate_residual(u)
        if self._gate is not None:
            c0, c_f, c_x, c_y = self._gate_row
            out = max(out, -(c0 + c_f * float(u[0]) + c_x * float(u[1])
                             + c_y * float(u[2])))
        return out

    def _rate_residual(self, u):
        """Largest violation (N m of torque) of the rate rows at u, >= 0."""
        bx_lo, bx_hi, by_lo, by_hi = self._rate_bounds
        tx, ty = float(u[1]), float(u[2])
        return max(bx_lo - tx, tx - bx_hi, by_lo - ty, ty - by_hi, 0.0)

    def _result(self, x, cmd, status, g, t0, iters, message, rescued=False):
        d = np.maximum(self._row_lo - g, g - self._row_hi)
        max_res = max(float(d.max()), 0.0)
        if self._rate is not None or self._gate is not None:
            max_res = max(max_res, self._extra_residual(cmd))
        if status is FilterStatus.FALLBACK:
            # a fallback command is checked like any other
            guarantee = max_res <= self.config.row_tolerance
        else:
            guarantee = status is not FilterStatus.RELAXED
        slack = 0.0 if guarantee else max(float((d * self._inv_scale).max()),
                                          0.0)
        rotor = self._rotor_check.violation(cmd)
        self._last_command = cmd
        est = self._est
        if est is None:
            dist = bound = _ZERO3
            tight, beyond = 0.0, False
        else:
            dist, bound = est.force_n, est.bound_n
            tight = float(((self._row_lo - self.model.row_lower)
                           * self._inv_scale).max())
            veh = self.config.vehicle
            need = np.array((-dist[0], -dist[1], veh.hover_thrust_n - dist[2]))
            beyond = float(np.linalg.norm(need)) > self._thrust_limits[1]
        return _new_result(cmd, status, guarantee, slack, max_res,
                           time.perf_counter() - t0, iters, message, rescued,
                           rotor, dist, bound, tight, beyond, x, g, self,
                           (self._row_lo, self._row_hi))


_RESULT_FIELDS = tuple(f.name for f in fields(FilterResult))


def _new_result(*values):
    """
    Build a FilterResult from its field values, in order, without __init__.

    The frozen dataclass's __init__ sets each of the 18 fields through
    ``object.__setattr__`` (a few microseconds a step); this fills the
    instance's __dict__ at once, with the same result.
    """
    res = object.__new__(FilterResult)
    res.__dict__.update(zip(_RESULT_FIELDS, values))
    return res
