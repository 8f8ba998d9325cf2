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

One implementation. The step up to its decision (rows, observer,
pass-through test, thrust interval, the QP's assembly, the rotor regions,
the attempts, the command's recovery and verification) is written once, in
plain floats, in :mod:`.kernel` (:func:`.kernel.filter_step`), compiled by
numba when it is installed and run as the same plain Python otherwise.
:class:`SafetyFilter` is the configuration, the decision (status, recovery,
fallback) and the result around it. The QP solver is a part the step is
handed: ``solver='dense'`` (the default) is the package's dual active-set
method (:func:`.dense_qp.qp_solve`, exact to rounding, compiled with the
step); ``'osqp'`` (ADMM, the paper reproduction's) and ``'daqp'`` solve the
same assembled QP as :mod:`.qp` backends, which the compiled step calls
through numba's object mode. With ``exact_rescue`` DAQP solves a QP again
when the solver fails on it (and, for OSQP, when its answer stops short of
the rows).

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

Fences beyond the box, obstacles, takeoff and landing
-----------------------------------------------------
``geofence`` with a polygon makes the fence a convex prism and
``obstacles`` adds keep-out spheres and vertical cylinders
(:mod:`.safe_set`; ``vehicle.radius_m`` shrinks the fence and grows the
obstacles). Each is one more output of relative degree 4 with the x-y
gains ``p_xy``, and adds its three rows (orders 2, 3, 4) after the box
axes' nine (:func:`.kernel.output_rows`)::

    edge  n . r <= d:      Gamma_k (n . X)          <=  Q_k d
    obstacle:              v_k(|P (r - c)|^2 - R^2)  >=  0

An edge's rows are ``n_x`` times the x rows plus ``n_y`` times the y rows
(exact: with a polygon the box's x and y rows are left open and the floor
and ceiling are the box's z rows). An obstacle's rows are affine in the
lifted variables except a term ``q f_T^2`` (q >= 0) in order 4, from
``6 |P r''|^2``; the QP takes it by its tangent at the thrust it expects
(below ``q f_T^2`` everywhere: sufficient). With the observer, the
estimate enters the obstacle's acceleration and its error ``delta``
(``|delta_i| <= b_i``) moves row k by ``s(f_T) . delta`` plus, in order
4, ``6 |P delta|^2 / m^2 >= 0``; each row is written less
``sum_i b_i |s_i(f_T)|`` (robust for every such error; the QP bounds that
term by its secant over the thrust range it allows, the check takes it
exactly). Orders 2 and 3 join the thrust interval; every order-4 row is
one QP row, with one slack ``sigma_4`` shared by all of them (seven
variables instead of six)::

    edge:      a_e (f_T, v) - k_s sigma_4 <= u_e
    obstacle:  a_o (f_T, v) + k_s sigma_4 >= l_o,   sigma_4 >= 0

Every command is checked on the true rows (exact f_T^2 and robust term),
like the box's. **What is guaranteed**: while a command meets every row
(status pass_through or active), every face's and every obstacle's set
C_0..C_4 is forward invariant under the model (thrust held over a step,
the force within the observer's bound), exactly as the box's in Theorem 1;
where the fence and the obstacles leave no command (a corner, a
deadlock between obstacles, a start too near an obstacle for the
observer's first bound) the step is relaxed and reported like any other,
and the recovery applies. Without a polygon and obstacles the QP, its rows
and every result are exactly the box filter's.

Other vehicles (``neighbors``, :mod:`.neighbors`): each neighbour adds
the rows of orders 2-4 of ``h = |r - r_j|^2 - D^2`` with its state given
to :meth:`SafetyFilter.step`, built like an obstacle's from the relative
position and velocity; with the default ``share = 0.5`` the filter takes
its half of the relative-state part and leaves the other half and the
neighbour's own motion to the neighbour's filter (the two halves add up
to the barrier's condition less ``6 |alpha_i - alpha_j|^2 >= 0``:
sufficient). The guarantee of the pair holds while both filters' commands
meet their rows; ``neighbor_status`` reports stale and unknown
neighbours, whose rows are a growing ball and open.

The floor has three modes (:class:`.safe_set.FenceMode`, reported as
``FilterResult.fence_mode``): with ``geofence.floor_auto_enable`` a
vehicle that starts below the floor takes off with every face but the
floor in force, and the floor is enforced from the first step its centre
is at or above it (ArduPilot's FENCE_AUTOENABLE);
:meth:`SafetyFilter.set_landing` moves the floor rows to ``z_g =
ground_z_m - touchdown_speed_mps / p_1`` (z gains), so that
``v_1 = z' + p_1 (z - z_g) >= 0`` holds the descent at the ground to
``touchdown_speed_mps``.

Recoverability barriers
-----------------------
Two more barriers keep an aggressive nominal (the barrel roll) from
driving the vehicle into states where no command meets the box rows
(see :mod:`quad_cbf_ros.core.filter.extra_barriers` and docs/barrel_roll.md).
The rate barrier is on by default with the rotor input model (10 rad/s,
``rate_limit_rps='auto'``), off with the input box; the gate is off by
default:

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
torque) in ``max_residual``. With both options off (``rate_limit_rps``
None, or 'auto' on the input box) the QP, its rows and the step are
exactly as above.
"""

from dataclasses import dataclass, field, fields
import enum
from functools import cached_property
import itertools
import math
import time
import weakref

import numpy as np

from . import kernel as fk
from . import neighbors as nb
from .barriers import BarrierGains, BarrierModel, FACES, SafeBox
from .extra_barriers import BodyRateBarrier, FlipGate
from .neighbors import Neighbors
from .observer import DisturbanceObserver, OP_SIZE, OS_SIZE
from .qp import available_backends, INF, make_backend
from .recovery import attitude_torque, BackupController, PredictiveBackup
from .rotor_set import RotorInputSet
from .safe_set import (CYLINDER, EDGE, FenceMode, Geofence, Obstacles,
                       SafeSet, SPHERE)
from ..model.rotation import rotation_matrix
from ..model.vehicle import _one_of, _scalar, _set_scalar, _vec, VehicleParams


#: the filter's input sets, see FilterConfig.input_model
INPUT_MODELS = ('rotors', 'box')
#: the QP solvers, see FilterConfig.solver
SOLVERS = ('dense', 'osqp', 'daqp')
#: what relaxed steps return, see FilterConfig.recovery
RECOVERIES = ('backup', 'least_violation')
#: a nominal passes through unchanged only with its rotors in range to this, N
PASS_THROUGH_ROTOR_N = 1e-9
#: FilterConfig.rate_limit_rps 'auto' (the default): this with
#: input_model='rotors', off (None) with 'box'; see FilterConfig.rate_limit
AUTO_RATE_LIMIT_RPS = {'rotors': 10.0, 'box': None}
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
_ZERO6 = np.zeros(6)
_Z_WORLD = np.array((0.0, 0.0, 1.0))
#: keys of the Python QP backends handed to the kernel (.kernel.BACKENDS)
_BACKEND_KEYS = itertools.count(1)


class FilterStatus(enum.Enum):
    """
    What the filter did with a nominal command (see the module docstring).

    PASS_THROUGH: the nominal met every row and went out unchanged;
    ACTIVE: the QP's answer, verified on the true rows (guarantee holds);
    RELAXED: no command meets every row (or the gatekeeper flies a backup
    that does not), the guarantee is off for the step;
    FALLBACK: the solver failed, the least-violating fallback went out.
    """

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
        The QP solver the step (:func:`.kernel.filter_step`) is handed:
        'dense' (default): the package's dual active-set solver
        (:func:`.dense_qp.qp_solve`, exact, compiled with the step);
        'osqp' (the paper reproduction's: ADMM with the DAQP rescue) or
        'daqp'.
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
        ``solver='dense'``: when the dense solver fails (reports an
        always-feasible QP infeasible, rounding on nearly dependent rows),
        the same with DAQP. ``FilterResult.rescued`` says so.
    rate_limit_rps : float > 0, None or 'auto'
        omega_max of the body-rate barrier ``h_i = omega_max^2 - omega_i^2``
        (i = x, y); None leaves it out. 'auto' (default): 10 rad/s with
        ``input_model='rotors'``, none with 'box'
        (:data:`AUTO_RATE_LIMIT_RPS`, resolved by :meth:`rate_limit`, so a
        ``dataclasses.replace`` of the input model follows it). Measured
        (docs/falsification.md): on rotors it keeps a tumbling vehicle
        from spinning its yaw up beyond what the yaw torque can brake; on
        the ideal wrench the same barrier makes a campaign's worst trial
        far worse. See :mod:`.extra_barriers`.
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
    geofence : Geofence
        The fence when it has a polygon (a convex prism; then ``box`` is not
        used), and for either fence the takeoff and landing parameters
        (:mod:`.safe_set`).
    obstacles : Obstacles
        Keep-out spheres and vertical cylinders; each adds rows of orders
        2-4 like a face (see the module docstring).
    neighbors : Neighbors
        Other vehicles to keep ``separation_m`` from (:mod:`.neighbors`);
        each adds rows of orders 2-4 like an obstacle, their states given
        to :meth:`SafetyFilter.step` on every step.
    recovery : str
        What a relaxed step returns when no command meets the rows:
        'backup' (default): near the rows (least relaxation's slack up to
        0.1 m) the QP's least relaxation, but never less thrust than
        attitude control needs at the vehicle's tilt, with the levelling
        torques of :class:`.recovery.BackupController`; beyond, and
        until a step meets the rows again, the backup's level-and-brake
        command itself (the force estimate compensated; on rotors made
        realizable attitude first: roll/pitch torque, then thrust, then
        yaw); 'least_violation': the least relaxation alone (and, at zero
        thrust with the input box, a righting torque).
    predictive_recovery : bool
        With ``recovery: backup`` and the box fence (no polygon, obstacles
        or neighbours): the backup law is chosen among a few variants by
        flying each from the state on the filter's model, rotors and lag
        included (:class:`.recovery.PredictiveBackup`, 1.5 s ahead, chosen
        again every 10 steps of a recovery): the one predicted to leave the
        box least. False: the default law alone.
    gatekeeper : bool
        With the predictive recovery: on every step that meets the rows,
        fly the filtered command for one control period and then each
        backup variant on the filter's model (1.5 s ahead); if none keeps
        the vehicle within 1 cm of the box while a backup flown from the
        state now leaves it by at least 1 cm less, refuse the command and
        fly that backup's command instead, and go on flying it for 20
        steps (``FilterResult.gated``; status
        active if it meets every row, else relaxed). Off by default: each
        check flies one to eight rollouts (on the rotor spiral a step
        costs a median of about 0.2 ms with it).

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
    rate_limit_rps: object = 'auto'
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
    predictive_recovery: bool = True
    gatekeeper: bool = False
    geofence: Geofence = field(default_factory=Geofence)
    obstacles: Obstacles = field(default_factory=Obstacles)
    neighbors: Neighbors = field(default_factory=Neighbors)

    def __post_init__(self):
        """Validate every field; raise ValueError naming the first bad one."""
        for name, cls in (('box', SafeBox), ('gains', BarrierGains),
                          ('vehicle', VehicleParams), ('geofence', Geofence),
                          ('obstacles', Obstacles), ('neighbors', Neighbors)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f'{name}: expected a {cls.__name__}, got '
                                 f'{type(getattr(self, name)).__name__}')
        w = _vec('weights', self.weights, 4)
        if min(w) <= 0.0:
            raise ValueError(f'weights: expected four values > 0, got '
                             f'{list(w)!r}')
        object.__setattr__(self, 'weights', w)
        _one_of('input_model', self.input_model, INPUT_MODELS)
        for name in ('slack_penalty', 'row_tolerance', 'thrust_floor_n'):
            _set_scalar(self, name, 0.0)
        for name in ('buffer_m', 'margin_m'):
            _set_scalar(self, name, 0.0, strict=False)
        self.safe_set()  # raises if radius and margin leave nothing inside
        _one_of('solver', self.solver, SOLVERS)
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
        if self.rate_limit_rps is not None and self.rate_limit_rps != 'auto':
            if isinstance(self.rate_limit_rps, str):
                raise ValueError('rate_limit_rps: expected a value > 0 (rad/s), '
                                 f"null or 'auto', got {self.rate_limit_rps!r}")
            val = _scalar('rate_limit_rps', self.rate_limit_rps)
            if val <= 0.0:
                raise ValueError('rate_limit_rps: expected a value > 0 '
                                 f"(rad/s), null or 'auto', got {val!r}")
            object.__setattr__(self, 'rate_limit_rps', val)
        _set_scalar(self, 'rate_gain', 0.0)
        self._validate_flip_gate()
        _one_of('recovery', self.recovery, RECOVERIES)
        if not isinstance(self.predictive_recovery, bool):
            raise ValueError('predictive_recovery: expected true or false, got '
                             f'{self.predictive_recovery!r}')
        if not isinstance(self.gatekeeper, bool):
            raise ValueError(f'gatekeeper: expected true or false, got {self.gatekeeper!r}')
        if self.gatekeeper and not (self.predictive_recovery and self.recovery == 'backup'):
            raise ValueError('gatekeeper: needs recovery backup and predictive_recovery '
                             f'true, got recovery {self.recovery!r} and predictive_recovery '
                             f'{self.predictive_recovery!r}')
        if self.gatekeeper and (self.geofence.is_polygon or self.obstacles.spheres_m
                                or self.obstacles.cylinders_m or self.neighbors.count):
            raise ValueError('gatekeeper: needs the box fence (no polygon, obstacles or '
                             'neighbours): its rollouts know the box only')
        if not isinstance(self.disturbance_observer, bool):
            raise ValueError('disturbance_observer: expected true or false, got '
                             f'{self.disturbance_observer!r}')
        for name, positive in (('disturbance_bandwidth_rps', True),
                               ('disturbance_rate_bound_nps', False),
                               ('disturbance_initial_bound_n', False),
                               ('disturbance_timeout_s', True),
                               ('disturbance_noise_sigmas', False)):
            _set_scalar(self, name, 0.0, strict=positive)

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
            _set_scalar(self, name, 0.0)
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
        if self.flip_guard_tilt_deg is not None and (
                self.geofence.is_polygon or len(self.obstacles)
                or len(self.neighbors)):
            raise ValueError('flip_guard_tilt_deg: the flip gate works on the '
                             'box fence alone; expected null with a polygon '
                             'geofence, obstacles or neighbors')
        rate = self.rate_limit()
        if self.flip_guard_tilt_deg is None or rate is None:
            return
        if self.flip_commit_rate_rps >= rate:
            raise ValueError(
                'flip_commit_rate_rps: expected a rate below rate_limit_rps '
                f'({rate!r}), got {self.flip_commit_rate_rps!r}')
        # leaving a flip at the exit tilt, the brake must still be satisfied
        stop = ((rate + FlipGate.RATE_MARGIN) ** 2
                / (2.0 * self.flip_brake_decel_rps2))
        room = math.radians(self.flip_guard_tilt_deg + self.flip_exit_tilt_deg)
        if stop >= room:
            raise ValueError(
                f'flip_brake_decel_rps2: braking from rate_limit_rps takes '
                f'{math.degrees(stop):.0f} deg, expected less than '
                'flip_guard_tilt_deg + flip_exit_tilt_deg = '
                f'{math.degrees(room):.0f} deg')

    def rate_limit(self):
        """
        Return the body-rate barrier's omega_max in force (rad/s), or None.

        ``rate_limit_rps`` itself, or with 'auto' the input model's
        (:data:`AUTO_RATE_LIMIT_RPS`).
        """
        if self.rate_limit_rps == 'auto':
            return AUTO_RATE_LIMIT_RPS[self.input_model]
        return self.rate_limit_rps

    def effective_box(self):
        """
        Return the box the filter enforces: ``box`` shrunk by ``margin_m``.

        (And by the vehicle's radius.) With a polygon geofence: the
        bounding box of the prism the filter enforces.
        """
        return self.safe_set().box

    def safe_set(self):
        """Return the :class:`.safe_set.SafeSet` the filter enforces."""
        if self.margin_m > 0.0 and not self.geofence.is_polygon:
            try:
                self.box.shrunk(self.margin_m)
            except ValueError:
                raise ValueError(
                    f'margin_m: {self.margin_m!r} m leaves no box inside '
                    f'min {list(self.box.min_m)} max {list(self.box.max_m)}'
                ) from None
        return SafeSet(self.box, self.geofence, self.obstacles,
                       self.vehicle.radius_m, self.margin_m)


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
        True when the solver failed (OSQP: or gave no verified answer) and
        the exact rescue (DAQP) supplied the command instead.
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
    fence_mode : str
        Which floor was in force (:class:`.safe_set.FenceMode`: 'takeoff',
        'fenced', 'landing').
    neighbor_status : tuple of str
        Per neighbour: 'fresh', 'stale' (older than ``timeout_s``: a
        growing ball) or 'unknown' (no state: its rows were open, the
        separation from it not enforced); () without neighbours.
    state : ndarray (13,)
        The state the command was computed for.
    gated : bool
        True when the gatekeeper (``FilterConfig.gatekeeper``) refused the
        nominal's filtered command: ``command`` is then the backup's
        command filtered the same way (its status and guarantee those of
        that solve).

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
    fence_mode: str
    neighbor_status: tuple
    state: np.ndarray
    gated: bool
    _rows: np.ndarray = field(repr=False)
    _filter: object = field(repr=False)
    _bounds: tuple = field(repr=False)
    _neighbors: object = field(repr=False)

    @cached_property
    def barriers(self):
        """v_0..v_4 per face at ``command``, shape (6, 5), FACES order."""
        model = self._filter.model
        lo, hi = self._bounds
        out = np.empty((6, 5))
        out[:, 0:2] = model.state_barriers(self.state)
        out[0::2, 2:5] = (self._rows[:9] - lo[:9]).reshape(3, 3)
        out[1::2, 2:5] = (hi[:9] - self._rows[:9]).reshape(3, 3)
        return out

    @property
    def min_barrier(self):
        """
        Smallest barrier value over every constraint and order at ``command``.

        v_0 and v_1 of every constraint in force (:attr:`state_barriers`)
        and the margin of every row to its bound of this step (row units).
        """
        lo, hi = self._bounds
        rows = np.minimum(self._rows - lo, hi - self._rows)
        return float(min(self.state_barriers.min(), rows.min()))

    @cached_property
    def state_barriers(self):
        """
        v_0 and v_1 (h and ``h' + p_1 h``) of every constraint in force (k, 2).

        The box faces (with a polygon: floor and ceiling only; in takeoff
        without the floor, landing with the floor at the ground), then each
        edge and each obstacle (``h = |P (r - c)|^2 - R^2``, m^2), in
        ``row_names`` order of the outputs, then each neighbour whose
        state was known (``|r - r_j|^2 - R^2`` with the step's ball).
        """
        filt = self._filter
        x = self.state
        r, v = x[0:3], x[3:6]
        box = filt.model.state_barriers(x)
        keep = range(4, 6) if filt.safe_set.is_polygon else range(6)
        # the box's floor (face 4) only while it is the floor in force
        out = [box[i] for i in keep
               if i != 4 or self.fence_mode == FenceMode.FENCED]
        if self.fence_mode == FenceMode.LANDING:
            z_g = filt._landing_floor_m
            p1 = filt.config.gains.p_z[0]
            out.append(np.array([r[2] - z_g, v[2] + p1 * (r[2] - z_g)]))
        p1 = filt.config.gains.p_xy[0]
        for kind, a, b, c, d in filt._outputs:
            if kind == nb.NEIGHBOR:
                row = self._neighbors[int(a)]
                if row[nb.NB_ACTIVE] == 0.0:
                    continue
                e = r - row[nb.NB_POS:nb.NB_POS + 3]
                w = v - row[nb.NB_VEL:nb.NB_VEL + 3]
                rad, grow = row[nb.NB_R], row[nb.NB_GROW]
                h = float(e @ e) - rad * rad
                out.append(np.array([h, 2.0 * float(e @ w)
                                     - 2.0 * rad * grow + p1 * h]))
                continue
            if kind == EDGE:
                h = c - (a * r[0] + b * r[1])
                out.append(np.array([h, -(a * v[0] + b * v[1]) + p1 * h]))
                continue
            pz = 1.0 if kind == SPHERE else 0.0
            e = np.array([r[0] - a, r[1] - b, (r[2] - c) * pz])
            h = float(e @ e) - d * d
            out.append(np.array([h, 2.0 * (e[0] * v[0] + e[1] * v[1]
                                           + e[2] * v[2] * pz) + p1 * h]))
        return np.array(out).reshape(-1, 2)

    @property
    def in_safe_set(self):
        """
        Tell whether the state lies in the intersection of C_0..C_4.

        Every v_0, v_1 in force >= 0 and the command meets every enforced
        row (the guarantee holds): the condition of the paper's Theorem 1,
        for the box and for every fence edge and obstacle.
        """
        return bool(self.guarantee and self.state_barriers.min() >= 0.0)

    @cached_property
    def active_faces(self):
        """
        Constraints with a row at its bound or violated (tuple of names).

        The box's faces by FACES name (with a polygon, the floor and
        ceiling only), then the outputs': 'edge_i', 'sphere_i',
        'cylinder_i', 'neighbor_i'.

        "At its bound" means within ``buffer_m`` (scaled to row units) plus
        10 * row_tolerance of it.
        """
        filt = self._filter
        row_lo, row_hi = self._bounds
        hit_lo = np.flatnonzero(row_lo - self._rows >= filt._near)
        hit_hi = np.flatnonzero(self._rows - row_hi >= filt._near)
        if not (len(hit_lo) or len(hit_hi)):
            return ()
        ids = set(filt._lo_id[hit_lo].tolist()) | set(
            filt._hi_id[hit_hi].tolist())
        return tuple(filt._constraint_names[i] for i in sorted(ids))


class SafetyFilter:
    """
    Exponential-CBF safety filter for a box, one instance per vehicle.

    Build it once from a :class:`FilterConfig`; call :meth:`step` on every
    control step. Not thread-safe (the QP workspaces are reused).
    """

    _ROWS = 9           # barrier rows: 3 axes x orders 2, 3, 4
    #: the quadratic slack cost is slack_penalty * s^2 / _SLACK_QUAD_M
    _SLACK_QUAD_M = 1.0e-3

    def __init__(self, config=None, backend=None):
        """
        Set up the QP and the compiled step once for ``config``.

        ``config`` defaults to FilterConfig(). ``backend``: a QP backend
        (an object with ``solve(p, q, a, l, u) -> qp.QPSolution``, see
        :mod:`.qp`) that solves the step's QPs in place of the one
        ``config.solver`` names (tests give a failing one; a recorder can
        capture the QPs).
        """
        self.config = config if config is not None else FilterConfig()
        cfg = self.config
        veh = cfg.vehicle
        #: what the filter keeps the vehicle in (.safe_set.SafeSet)
        self.safe_set = cfg.safe_set()
        self.box = self.safe_set.box
        self.model = BarrierModel(self.box, cfg.gains, veh)
        self._wt = tuple(cfg.weights)
        self._limits = (tuple(veh.u_min), tuple(veh.u_max))
        #: the input box of this step: ``_limits`` unless the rate barrier
        #: tightens the torque box (BodyRateBarrier.torque_box)
        self._tbox = self._limits
        self._rate = None
        if cfg.rate_limit() is not None:
            self._rate = BodyRateBarrier(cfg.rate_limit(), cfg.rate_gain,
                                         veh)
        self._gate = None
        #: the gate's row of this step (see _set_gate_row)
        self._gate_row = None
        self._gate_tau = False
        #: False while the step is solved without the recoverability rows
        self._gate_active = False
        if cfg.flip_guard_tilt_deg is not None:
            self._gate = FlipGate(
                math.radians(cfg.flip_guard_tilt_deg),
                math.radians(cfg.flip_exit_tilt_deg),
                cfg.flip_commit_rate_rps, cfg.flip_commit_accel_rps2,
                cfg.flip_brake_decel_rps2, cfg.flip_gains, veh, self.box,
                cfg.gains)
        self._set_rows()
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
        #: reports rotor_violation_n in either input model
        self._rotor_check = self._rotors or RotorInputSet(veh)
        self._observer = None
        if cfg.disturbance_observer:
            self._observer = DisturbanceObserver(
                veh, cfg.disturbance_bandwidth_rps, cfg.disturbance_rate_bound_nps,
                cfg.disturbance_initial_bound_n, cfg.disturbance_timeout_s,
                cfg.disturbance_noise_sigmas)
        #: the rows' bounds of this step (tightened by the observer's bound)
        self._row_lo, self._row_hi = self._rows_lower, self._rows_upper
        self._est = None
        self._backup = None
        #: the backup chosen by prediction (box fences), else None
        self._predictive = None
        if cfg.recovery == 'backup':
            self._backup = BackupController(veh, self.box,
                                            reference=self._backup_reference())
            sset = self.safe_set
            if cfg.predictive_recovery and not (
                    sset.is_polygon or sset.obstacle_names() or cfg.neighbors.count):
                self._predictive = PredictiveBackup(veh, self.box)
        #: steps whose filtered command the gatekeeper refused
        self.gatekeeper_refusals = 0
        self._gate_hold = 0                 # steps the last refusal's backup still flies
        self._gate_variant = 0
        #: in recovery: from a relaxed step with a large slack until a step
        #: meets the rows again
        self._recovering = False
        #: which floor is in force; None: decided on the first step
        self._fence_mode = None
        self._build_problem(backend)
        self._last_command = self.hover_command()
        self._setup_kernel()

    def _set_rows(self):
        """
        Lay out the barrier rows: the box axes', then 3 per output.

        Outputs: a polygon's edges (then the box's x and y rows are open),
        then the spheres, the cylinders and the neighbours (a neighbour's
        scale: Q_k 2 D). Sets ``_outputs`` (kind and 4
        parameters each), the rows' bounds and ``row_scale`` (per row: Q_k;
        an obstacle's Q_k 2 R, so that every row / scale is in metres near
        its boundary), ``row_names``.
        """
        model = self.model
        sset = self.safe_set
        orders = np.array([2, 3, 4] * 3)
        scale = list(model.q[np.repeat(np.arange(3), 3), orders])
        lower = list(model.row_lower)
        upper = list(model.row_upper)
        names = [FACES[2 * (i // 3)][0] for i in range(9)]
        q_xy = model.q[0, 2:5]
        outs = []
        if sset.is_polygon:
            for i in range(6):                  # x and y: the edges decide
                lower[i], upper[i] = -fk.INF, fk.INF
            for (n, d), name in zip(sset.faces[:-2], sset.face_names[:-2]):
                outs.append((EDGE, n[0], n[1], d, 0.0))
                scale += list(q_xy)
                lower += [-fk.INF] * 3
                upper += list(q_xy * d)
                names += [name] * 3
        obstacles = [(SPHERE, *c, rad) for c, rad in sset.spheres]
        obstacles += [(CYLINDER, c[0], c[1], 0.0, rad)
                      for c, rad in sset.cylinders]
        for out, name in zip(obstacles, sset.obstacle_names()):
            outs.append(tuple(float(v) for v in out))
            scale += list(q_xy * 2.0 * out[4])
            lower += [0.0] * 3
            upper += [fk.INF] * 3
            names += [name] * 3
        sep = self.config.neighbors.separation_m
        for j in range(self.config.neighbors.count):
            outs.append((float(nb.NEIGHBOR), float(j), 0.0, 0.0, 0.0))
            scale += list(q_xy * 2.0 * sep)
            lower += [0.0] * 3
            upper += [fk.INF] * 3
            names += [f'neighbor_{j}'] * 3
        self._outputs = tuple(outs)
        #: rows: the 9 box axes' (3 axes x orders 2, 3, 4), then 3 per
        #: output (orders 2, 3, 4)
        self.n_rows = len(scale)
        #: per row, what divides it into metres (Q_k; an obstacle's Q_k 2 R)
        self.row_scale = np.array(scale)
        self._inv_scale = 1.0 / self.row_scale
        self._rows_lower = np.array(lower)
        self._rows_upper = np.array(upper)
        #: per row: 'x', 'y', 'z' (box axes) or the output's name
        self.row_names = tuple(names)
        # for FilterResult.active_faces: the constraint of each row's lower
        # and upper bound (the box faces, then one per output) and how near
        # a bound counts as at it (the QP aims buffer_m inside the rows)
        outputs = list(dict.fromkeys(names[9:]))
        self._constraint_names = FACES + tuple(outputs)
        axis = [2 * (i // 3) for i in range(9)]
        out_id = [6 + outputs.index(n) for n in names[9:]]
        self._lo_id = np.array(axis + out_id)
        self._hi_id = np.array([a + 1 for a in axis] + out_id)
        self._near = -(self.config.buffer_m * self.row_scale
                       + 10.0 * self.config.row_tolerance)

    #: how far inside the set the backup's reference lies, m
    _BACKUP_INSET_M = 0.3

    def _backup_reference(self):
        """
        Return the backup's reference ``position -> point``, or None (the box).

        With a polygon fence or obstacles: the nearest point of the safe set
        shrunk by _BACKUP_INSET_M (if that leaves room; else of the set).
        """
        sset = self.safe_set
        if not (sset.is_polygon or sset.obstacle_names()):
            return None
        cfg = self.config
        try:
            inset = SafeSet(cfg.box, cfg.geofence, cfg.obstacles,
                            cfg.vehicle.radius_m + self._BACKUP_INSET_M,
                            cfg.margin_m)
        except ValueError:
            inset = sset
        return inset.nearest_safe_point

    def _setup_kernel(self):
        """
        Set up the step (:func:`.kernel.filter_step`) and its workspaces.

        The solver handed to it: the compiled dense one (key 0) or a Python
        backend registered in :data:`.kernel.BACKENDS`, DAQP as the rescue.
        One step on a hover state, on scratch copies and with the dense
        solver, compiles (or loads) the machine code now, not on the first
        real step.
        """
        self._kernel = fk.kernels()
        self._cst = fk.constants(self)
        ws = np.zeros(fk.W_SIZE)
        scratch = ws.copy()
        ws[fk.W_SOLVER] = self._register(self._qp)
        ws[fk.W_RESCUE] = self._register(self._rescue)
        ws[fk.W_RESCUE_UNVERIFIED] = self.config.solver == 'osqp'
        self._ws = ws
        sin = np.zeros(fk.S_SIZE + nb.NB_SIZE * self.config.neighbors.count)
        sin[fk.S_TLO:fk.S_TLO + 4] = self._limits[0]
        sin[fk.S_THI:fk.S_THI + 4] = self._limits[1]
        sin[fk.S_HAS_RATE] = self._rate is not None
        sin[fk.S_HAS_GATE] = self._gate is not None
        self._sin = sin
        obs = self._observer
        self._obs_arrays = ((obs.params, obs.state) if obs is not None else
                            (np.zeros(OP_SIZE), np.zeros(OS_SIZE)))
        self._offsets = fk.out_offsets(self.n_rows)
        self._out = np.empty(self._offsets[-1])
        self._tight = 0.0
        x = np.zeros(13)
        x[2] = 0.5 * (self.box.min_m[2] + self.box.max_m[2])
        x[9] = 1.0
        prm, ost = self._obs_arrays
        self._nb_status = (nb.UNKNOWN,) * self.config.neighbors.count
        self._kernel.filter_step(x, self.hover_command(), 0.0,
                                 obs is not None, self._last_command.copy(),
                                 self._cst, sin.copy(), prm.copy(),
                                 ost.copy(), scratch,
                                 np.empty(self._offsets[-1]))
        # and the recovery's kernels (the backup law, the mixer, the
        # rollouts): compiled now, not on the first relaxed step
        if self._backup is not None:
            self._admissible(self._backup(0.0, x, None))
        if self._predictive is not None:
            self._predictive.predict(x, self.hover_command(), None,
                                     rotors=self._rotors is not None)

    def _register(self, backend):
        """Register a Python QP backend for the kernel; its key (0: none)."""
        if backend is None:
            return 0
        key = next(_BACKEND_KEYS)
        fk.BACKENDS[key] = backend
        weakref.finalize(self, fk.BACKENDS.pop, key, None)
        weakref.finalize(self, fk.BACKEND_MESSAGES.pop, key, None)
        return key

    # -- set-up ----------------------------------------------------------
    def _build_problem(self, backend):
        """
        Set up the QP in (f_T, v_x, v_y, sigma_1..3), s = k_s * sigma.

        Rows (14 with ``input_model='box'``)::

            0-2   order-4 rows - k_s sigma <= u
            3-5   order-4 rows + k_s sigma >= l
            6     F_lo <= f_T <= F_hi       (thrust interval / region)
            7-10  v - (tau_max / f_ref) f_T <= 0 ;  v - (tau_min / f_ref) f_T >= 0
            rotors only: the projected rotor rows G (f_T, v) <= h
                  (:func:`.kernel.fill_qp`, 12 for a '+' frame)
            outputs only: their order-4 rows, ``-+ k_s sigma_4`` (an edge's
                  at most its bound, an obstacle's at least), one slack
                  sigma_4 shared by all (7 variables)
            then  sigma >= 0 (3 rows; 4 with outputs)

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
        n_out = len(self._outputs)
        n_sl = 3 + (n_out > 0)                   # slack variables
        n = 3 + n_sl
        i_rot = 11                               # first rotor row
        self._i_ext = i_rot + n_rot              # the outputs' rows
        i_sl = self._i_ext + n_out               # first slack row
        m = i_sl + n_sl + gate
        self._i_gate = i_sl + n_sl
        a_qp = np.zeros((m, n))
        eye = np.eye(3)
        a_qp[0:3, 3:6] = -k_s * eye
        a_qp[3:6, 3:6] = k_s * eye
        a_qp[6, 0] = 1.0
        a_qp[7, 1] = a_qp[8, 1] = 1.0
        a_qp[9, 2] = a_qp[10, 2] = 1.0
        for j, out in enumerate(self._outputs):
            a_qp[self._i_ext + j, 6] = -k_s if out[0] == EDGE else k_s
        a_qp[i_sl:i_sl + n_sl, 3:n] = np.eye(n_sl)
        mask = a_qp != 0.0
        mask[0:6, 0:3] = True                   # filled on every step
        mask[7:11, 0] = True
        mask[i_rot:i_sl, 0:3] = True
        if gate:
            mask[m - 1, 0:3] = True
        self._a_qp = a_qp
        self._l_qp = np.array([-INF] * 3 + [0.0] * 3 + [0.0]
                              + [-INF, 0.0, -INF, 0.0] + [-INF] * n_rot
                              + [-INF] * n_out
                              + [0.0] * n_sl + [-INF] * gate)
        self._u_qp = np.array([0.0] * 3 + [INF] * 3 + [0.0]
                              + [0.0, INF, 0.0, INF] + [INF] * n_rot
                              + [INF] * n_out
                              + [INF] * n_sl + [INF] * gate)
        self._p_qp = np.full(n, 2.0)
        self._q_qp = np.array([0.0] * 3 + [rho * k_s] * n_sl)
        if n_rot and self._torque_rows_open and self._rate is None:
            # the rotor set lies inside the torque box: its rows are
            # redundant (kept, open, so the layout does not change)
            self._l_qp[7:11] = -INF
            self._u_qp[7:11] = INF
        iters = self.config.max_iterations
        #: the QP backend the step is handed; None: the compiled dense solver
        self._qp = backend
        if backend is None and self.config.solver != 'dense':
            self._qp = make_backend(self.config.solver, n, mask,
                                    max_iter=iters)
        #: DAQP, exact, for a QP the solver fails (OSQP: or stops short on)
        self._rescue = None
        if (self.config.exact_rescue and self.config.solver != 'daqp'
                and 'daqp' in available_backends()):
            self._rescue = make_backend('daqp', n, mask, max_iter=iters)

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
    def step(self, x, u_nominal, t_s=None, neighbors=None):
        """
        Filter one nominal command.

        Parameters
        ----------
        x : array (13,)
            Flat state (see :mod:`quad_cbf_ros.core.model.dynamics`),
            finite, unit quaternion.
        u_nominal : array (4,)
            Nominal [f_T (N), tau_x, tau_y, tau_z (N m, body)], finite.
        t_s : float or None
            The time of the state x, s (any epoch). With it the disturbance
            observer (if configured) takes x and the last returned command,
            and the rows use its estimate and bound; without it the filter
            works on its own model alone.
        neighbors : sequence of NeighborState or None, or None
            With ``config.neighbors.count`` > 0: the other vehicles' states
            at this step (:class:`.neighbors.NeighborState`, their ages
            measured to x's time), in order; an entry None (or None for
            all) is a neighbour not known, whose rows are left open and
            reported 'unknown' in ``neighbor_status``.

        Returns
        -------
        FilterResult

        Raises
        ------
        ValueError
            If x or u_nominal has the wrong shape or a non-finite entry, or
            ``neighbors`` has the wrong length: input validation belongs to
            the caller, and garbage is refused rather than filtered.

        """
        if not self.config.gatekeeper:
            return self._step(x, u_nominal, t_s, neighbors)
        t0 = time.perf_counter()
        applied = self._last_command
        res = self._step(x, u_nominal, t_s, neighbors)
        if res.status not in (FilterStatus.PASS_THROUGH, FilterStatus.ACTIVE):
            return res                  # relaxed: the recovery flies already
        return self._gatekeep(res, applied, t0)

    def _gatekeep(self, res, applied, t0):
        """Return res, or the best backup's command if the gatekeeper refuses res's."""
        x = res.state
        force = None if self._est is None else self._est[0:3].copy()
        rotors = self._rotors is not None
        pb = self._predictive
        if self._gate_hold > 0:
            # a refusal commits to its backup for a while: alternating the
            # nominal and the backup every step rides the edge of the
            # certified set, where the rotors' lag (not in the rollouts'
            # first period) leaks out of it
            self._gate_hold -= 1
            return self._fly_backup(res, applied, self._gate_variant, force, t0,
                                    f'{res.solver_message}; gatekeeper: holding the '
                                    f'backup ({self._gate_hold} steps left)')
        tol = self._GATE_MARGIN_M
        after = pb.predict(x, applied, force, rotors, first=res.command, until_m=tol)
        if min(after) > tol:
            now = pb.predict(x, applied, force, rotors, until_m=tol)
            if min(now) <= min(after) - self._GATE_MARGIN_M:
                return self._refuse(res, applied, after, now, force, t0)
        # accepted (or no backup does better from here): the step's time
        # includes the check (the result is this step's own, not shared yet)
        object.__setattr__(res, 'solve_time_s', time.perf_counter() - t0)
        return res

    def _refuse(self, res, applied, after, now, force, t0):
        """Return the result of flying the best backup instead of res's command."""
        self.gatekeeper_refusals += 1
        best = min(range(len(now)), key=lambda i: (now[i], i))
        self._gate_variant = best
        self._gate_hold = self._GATE_HOLD_STEPS
        return self._fly_backup(res, applied, best, force, t0,
                                f'{res.solver_message}; gatekeeper: the command leaves by '
                                f'{min(after):.3g} m on the model, the backup by '
                                f'{min(now):.3g} m')

    def _fly_backup(self, res, applied, variant, force, t0, message):
        """Return the result of flying backup ``variant`` instead of res's command."""
        x = res.state
        # the backup itself (its prediction is the promise; the rows are
        # those of this step, they do not depend on the command)
        backup = self._admissible(self._predictive.variants[variant](0.0, x, force))
        nr = self.n_rows
        _, _, _, o_c, o_a, _ = self._offsets
        out = self._step_out
        g = self._rows_at(out[o_c:o_c + nr],
                          out[o_a:o_a + fk.A_WIDTH * nr].reshape(nr, fk.A_WIDTH), backup)
        out = self._summarise(backup, g)
        status = FilterStatus.ACTIVE
        if max(out[fk.O_MAX_RES], out[fk.O_EXTRA]) > self.config.row_tolerance:
            # the backup does not meet every row: the CBF's guarantee is off
            status = FilterStatus.RELAXED
            message += ' (rows not met)'
        return self._result(x, backup, status, g, t0, res.qp_iterations, message,
                            res.rescued, out, gated=True)

    def _step(self, x, u_nominal, t_s, neighbors):
        """Filter one nominal command (:meth:`step` without the gatekeeper)."""
        t0 = time.perf_counter()
        # copies: the kernel takes writable contiguous float64 arrays
        x = np.array(x, dtype=float)
        u0 = np.array(u_nominal, dtype=float)
        if x.shape != (13,) or u0.shape != (4,):
            raise ValueError(f'filter: expected x (13,) and u (4,), got '
                             f'{x.shape} and {u0.shape}')
        out = np.empty(self._offsets[-1])
        prm, ost = self._obs_arrays
        use_obs = t_s is not None and self._observer is not None
        sin = self._sin
        if self._fence_mode is not FenceMode.FENCED:
            self._update_fence_mode(float(x[2]))
        n_nb = self.config.neighbors.count
        if n_nb:
            self._nb_status = nb.pack(self.config.neighbors, neighbors,
                                      sin[fk.S_SIZE:])
        elif neighbors:
            raise ValueError(f'filter: no neighbours configured, got '
                             f'{len(neighbors)} neighbour states')
        extra = self._rate is not None or self._gate is not None
        if extra:
            if not math.isfinite(float(x.sum()) + float(u0.sum())):
                raise ValueError('filter: state or nominal command is not '
                                 'finite')
            if self._rate is not None:
                self._tbox, b = self._rate.torque_box(x, self._limits)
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
        self._step_out = out
        kind = out[fk.O_KIND]
        if kind < 0.0:
            raise ValueError('filter: state or nominal command is not finite')
        nr = self.n_rows
        o_g, o_lo, o_hi, o_c, o_a, _ = self._offsets
        self._row_lo = out[o_lo:o_lo + nr]
        self._row_hi = out[o_hi:o_hi + nr]
        self._tight = out[fk.O_TIGHT]
        self._est = out[fk.O_EST:fk.O_EST + 6] if use_obs else None
        g = out[o_g:o_g + nr]
        if extra and sin[fk.S_GATE_ACTIVE] == 0.0:
            # solved without the recoverability rows: the step's torque box
            # is the input box again
            self._tbox = self._limits
            self._gate_active = False
        if kind == 0.0:
            self._end_recovery()
            return self._result(x, out[fk.O_CMD:fk.O_CMD + 4],
                                FilterStatus.PASS_THROUGH, g, t0, 0, '',
                                False, out)
        cmd = out[fk.O_CMD:fk.O_CMD + 4] if kind == 1.0 else None
        message = self._message(out, sin)
        rescued = out[fk.O_RESCUED] == 1.0
        if cmd is not None and out[fk.O_VERIFIED] == 1.0 and (
                not extra or out[fk.O_EXTRA] <= self.config.row_tolerance):
            # active: the kernel summarised the command
            self._end_recovery()
            return self._result(x, cmd, FilterStatus.ACTIVE, g, t0,
                                int(out[fk.O_ITERS]), message, rescued, out)
        iters = int(out[fk.O_ITERS])
        verified = out[fk.O_VERIFIED] == 1.0
        converged = out[fk.O_CONVERGED] == 1.0
        c = out[o_c:o_c + nr]
        a = out[o_a:o_a + fk.A_WIDTH * nr].reshape(nr, fk.A_WIDTH)
        if cmd is not None and verified:
            status = FilterStatus.RELAXED      # the box holds, a helper not
        elif cmd is not None and converged:
            status = FilterStatus.RELAXED      # the least relaxation
            cmd, g, message = self._recover(x, c, a, cmd, g, message)
        else:
            status = FilterStatus.FALLBACK
            cmd, g = self._fallback(c, a, u0, cmd)
            if self._recovering:
                # the solver failed during a recovery: keep recovering
                cmd = self._admissible(self._backup_command(x))
                g = self._rows_at(c, a, cmd)
                message = f'{message}; recovery: backup (level and brake)'
        return self._result(x, cmd, status, g, t0, iters, message, rescued)

    # -- takeoff and landing ------------------------------------------
    @property
    def fence_mode(self):
        """Which floor is in force: a :class:`.safe_set.FenceMode` value."""
        if self._fence_mode is None:
            return (FenceMode.TAKEOFF if self.config.geofence.floor_auto_enable
                    else FenceMode.FENCED)
        return self._fence_mode

    def _update_fence_mode(self, z_m):
        """
        Enforce the floor once the vehicle is inside (FENCE_AUTOENABLE).

        Before the first step the mode is undecided: a vehicle at or above
        the floor (or with ``floor_auto_enable`` off) is FENCED at once,
        one below it in TAKEOFF until its centre reaches the floor.
        """
        if self._fence_mode is FenceMode.LANDING or not math.isfinite(z_m):
            return
        sin = self._sin
        floor = self.safe_set.z_range[0]
        if z_m >= floor or not self.config.geofence.floor_auto_enable:
            self._fence_mode = FenceMode.FENCED
            sin[fk.S_FLOOR_SET] = 0.0
        else:
            self._fence_mode = FenceMode.TAKEOFF
            sin[fk.S_FLOOR_SET] = 1.0
            sin[fk.S_FLOOR:fk.S_FLOOR + 3] = -fk.INF

    def set_landing(self, on):
        """
        Lower the floor to the ground (``on``), or raise it again.

        Landing: the floor rows move to ``z_g = ground_z_m -
        touchdown_speed_mps / p_1`` (p_1 of the z gains), so that the
        order-1 barrier ``v_z + p_1 (z - z_g) >= 0`` allows at most
        ``touchdown_speed_mps`` of descent at ``ground_z_m``; every other
        face and every obstacle stay. Off: the floor is decided again as
        at the start (in force once the vehicle is inside).

        Raises
        ------
        ValueError
            If ``ground_z_m`` is not below the fence's floor.

        """
        geo = self.config.geofence
        floor = self.safe_set.z_range[0]
        sin = self._sin
        if not on:
            self._fence_mode = None
            sin[fk.S_FLOOR_SET] = 0.0
            return
        if not geo.ground_z_m < floor:
            raise ValueError(f'geofence.ground_z_m: expected a ground below '
                             f'the floor ({floor!r} m), got {geo.ground_z_m!r}')
        z_g = geo.ground_z_m - geo.touchdown_speed_mps / self.config.gains.p_z[0]
        #: the floor while landing, m
        self._landing_floor_m = z_g
        self._fence_mode = FenceMode.LANDING
        sin[fk.S_FLOOR_SET] = 1.0
        sin[fk.S_FLOOR:fk.S_FLOOR + 3] = self.model.q[2, 2:5] * z_g

    def _message(self, out, sin):
        """Return the status text of the step's last QP solve (see FilterResult)."""
        message = fk.MESSAGES[int(out[fk.O_MESSAGE])]
        if self._qp is None and out[fk.O_RESCUED] == 0.0 \
                and sin[fk.S_WITHOUT] == 0.0:
            return message                          # the dense solver's
        key = int(self._ws[fk.W_RESCUE if out[fk.O_RESCUED] else fk.W_SOLVER])
        if key and out[fk.O_MESSAGE] <= fk.MSG_INVALID \
                and key in fk.BACKEND_MESSAGES:
            message = fk.BACKEND_MESSAGES[key]      # the backend's own text
        if out[fk.O_RESCUED] == 1.0:
            message = f'exact rescue: {message}'
        if sin[fk.S_WITHOUT] == 1.0:
            message = f'{message}; without the recoverability rows'
        return message

    #: a least relaxation missing the rows by more than this (m) hands over
    #: to the backup controller
    _RECOVERY_SLACK_M = 0.1
    #: the gatekeeper accepts a command predicted to leave the box by at
    #: most this, and refuses one only for a backup better by this, m
    _GATE_MARGIN_M = 0.01
    #: steps a refusal keeps flying its backup before the nominal is checked again
    _GATE_HOLD_STEPS = 20

    def _recover(self, x, c, a, cmd, g, message):
        """
        Return what a relaxed step returns in place of the least relaxation.

        Returns (command, rows at it, message); see ``FilterConfig.recovery``.
        """
        backup = None if self._backup is None else self._backup_command(x)
        if backup is not None and (
                self._recovering or self._slack_m(g) > self._RECOVERY_SLACK_M):
            # far from any command that meets the rows, the least relaxation
            # is myopic (full thrust sideways, say): level and brake, back
            # toward the box, until the rows can be met again
            self._recovering = True
            cmd = self._admissible(backup)
            return (cmd, self._rows_at(c, a, cmd),
                    f'{message}; recovery: backup (level and brake)')
        if backup is not None and cmd[0] < self._backup_floor_n():
            # The least relaxation cuts the thrust below what attitude
            # control needs (rotors make no torque without thrust): an
            # inverted vehicle would fall inverted. Keep that thrust and
            # level with the backup's torques (the rows barely depend on
            # torque at such a thrust).
            cmd = self._admissible(np.array((
                self._backup_floor_n(), *backup[1:4])))
            return (cmd, self._rows_at(c, a, cmd),
                    f'{message}; recovery: thrust floor and backup torques')
        if cmd[0] <= 1e-9 and self._rotors is None:
            # The least relaxation cut the thrust: then no box row depends
            # on the torque, and the nominal's torque can hold an inverted
            # vehicle inverted while it falls. Use that freedom to turn the
            # thrust back up (rows unchanged).
            cmd = cmd.copy()
            cmd[1:3] = self._righting_torque(x)
            return cmd, g, f'{message}; righting torque at zero thrust'
        return cmd, g, message

    def _backup_command(self, x):
        """Return the backup controller's command (4,), given the force estimate."""
        est = self._est
        force = None if est is None else est[0:3]
        if self._predictive is not None:
            return self._predictive(x, self._last_command, force,
                                    rotors=self._rotors is not None)
        return self._backup(0.0, x, force)

    def _end_recovery(self):
        """Note that a step met the rows: a later recovery starts afresh."""
        self._recovering = False
        if self._predictive is not None:
            self._predictive.restart()

    def _backup_floor_n(self):
        """Return the thrust floor of the backup's last command, N."""
        if self._predictive is not None:
            return self._predictive.last_floor_n
        return self._backup.last_floor_n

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

        :func:`.recovery.attitude_torque` toward z_I, clipped to the
        torque box of the step.
        """
        tau, _ = attitude_torque(
            rotation_matrix(x[6:10]), np.asarray(x[10:13], dtype=float),
            _Z_WORLD, np.asarray(self.config.vehicle.inertia_kgm2),
            self._RIGHTING_WN, self._RIGHTING_ZETA)
        lo, hi = self._tbox
        return (min(max(float(tau[0]), lo[1]), hi[1]),
                min(max(float(tau[1]), lo[2]), hi[2]))

    def _rows_at(self, c, a, u):
        """Return the true rows (NR,) at the command u (:func:`.kernel.rows_at`)."""
        g = np.empty(self.n_rows)
        self._kernel.rows_at(c, a, np.asarray(u, dtype=float), g)
        return g

    def _slack_m(self, g):
        """Largest row violation of the rows g (NR,) in metres (row / scale)."""
        return float((np.maximum(self._row_lo - g, g - self._row_hi)
                      * self._inv_scale).max())

    def _realizable(self, u):
        """Return u (4,) clipped to the inputs (with rotors: what they make)."""
        out = np.empty(4)
        self._kernel.realizable(np.asarray(u, dtype=float), self._cst, out)
        return out

    def _fallback(self, c, a, u0, iterate=None):
        """Least-violating (in metres) of a few always-available commands."""
        cands = [self._last_command, self._realizable(u0),
                 self.hover_command(), self._realizable(np.zeros(4))]
        if iterate is not None:
            cands.insert(0, iterate)
        if self._rate is not None:     # torques into this step's torque box
            lo, hi = self._tbox
            cands = [np.minimum(np.maximum(u, lo), hi) for u in cands]
            if self._rotors is not None:
                cands = [self._realizable(u) for u in cands]
        rows = [self._rows_at(c, a, u) for u in cands]
        k = min(range(len(cands)), key=lambda i: self._slack_m(rows[i]))
        return np.array(cands[k], dtype=float), rows[k]

    def _set_gate_row(self, x):
        """
        Form the flip gate's row of this step, ``(c0, c_f, c_x, c_y)`` (N m).

        A thrust-only row (c_x = c_y = 0) goes to the thrust interval, any
        other to the QP's last row (:func:`.kernel.fill_gate_row`).
        """
        row = self._gate.rows(x)[1]
        self._gate_row = row
        self._gate_tau = abs(row[2]) + abs(row[3]) > 1e-12
        self._gate_active = True

    def _summarise(self, cmd, g):
        """Summarise the command (4,) and its rows g into the step's scratch output."""
        out = self._out
        out[fk.O_TIGHT] = self._tight
        lo, hi = self._row_lo, self._row_hi
        est = self._est if self._est is not None else _ZERO6
        self._kernel.summarise(cmd, g, lo, hi, est, self._cst, out)
        out[fk.O_EXTRA] = (self._kernel.extra_residual(self._sin, cmd)
                           if self._rate is not None
                           or self._gate is not None else 0.0)
        return out

    def _result(self, x, cmd, status, g, t0, iters, message, rescued,
                out=None, gated=False):
        """
        Build the step's FilterResult for the command (4,) and its rows g.

        ``out``: the kernel's output when it summarised this very command
        (pass-through, active), or :meth:`_summarise`'s; else the command is
        summarised here. ``gated``: the gatekeeper's backup (see
        ``FilterResult.gated``).
        """
        if out is None:
            out = self._summarise(cmd, g)
        max_res, slack, rotor, tight, beyond, res_x = \
            out[fk.O_MAX_RES:fk.O_EXTRA + 1].tolist()
        max_res = max(max_res, res_x)
        if status is FilterStatus.FALLBACK:
            # a fallback command is checked like any other
            guarantee = max_res <= self.config.row_tolerance
        else:
            guarantee = status is not FilterStatus.RELAXED
        slack = 0.0 if guarantee else max(slack, 0.0)
        est = self._est
        if est is None:
            dist = bound = _ZERO3
            tight, beyond = 0.0, False
        else:
            dist, bound = est[0:3], est[3:6]
            beyond = beyond == 1.0
        self._last_command = cmd
        return _new_result(cmd, status, guarantee, slack, max_res,
                           time.perf_counter() - t0, iters, message,
                           bool(rescued), rotor, dist, bound,
                           tight, beyond, self.fence_mode, self._nb_status,
                           x, gated, g, self, (self._row_lo, self._row_hi),
                           self._neighbor_data())

    def _neighbor_data(self):
        """Return a copy of this step's neighbour data (count, NB_SIZE), or None."""
        n_nb = self.config.neighbors.count
        if not n_nb:
            return None
        return self._sin[fk.S_SIZE:].reshape(n_nb, nb.NB_SIZE).copy()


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
