r"""
Other vehicles: the inter-vehicle barrier's configuration and inputs.

For a neighbour j at ``r_j`` the filter of vehicle i keeps
``h = |r_i - r_j|^2 - D^2 >= 0`` (D = ``separation_m``, centre to centre)
with the rows of orders 2, 3 and 4 of an obstacle (:mod:`.safe_set`),
x-y gains, built from the relative position ``e = r_i - r_j`` and
velocity ``w = v_i - v_j`` (:func:`.kernel.output_rows` writes them).

Responsibility (Wang, Ames and Egerstedt 2017, here for relative degree
4). With ``alpha`` the accelerations, ``J`` the jerks and ``S`` the snaps::

    h'    = 2 e.w
    h''   = 2 w.w + 2 e.(alpha_i - alpha_j)
    h'''  = 6 w.(alpha_i - alpha_j) + 2 e.(J_i - J_j)
    h'''' = 6 |alpha_i - alpha_j|^2 + 8 w.(J_i - J_j) + 2 e.(S_i - S_j)

and ``v_k = sum_j Gamma_k,j h^(j)`` splits into a part ``P_k`` of the
relative position and velocity alone (``h, h'`` and ``2 w.w``), a part of
each vehicle's own motion (``alpha, J, S`` of its thrust, torque and
force estimate, gravity included), and ``6 |alpha_i - alpha_j|^2 >= 0``.

* ``share = 0.5`` (default; both vehicles run this filter): vehicle i
  enforces ``own_i,k + P_k / 2 >= 0``; j enforces the same with e and w
  negated. The two rows add up to ``v_k`` less the non-negative square,
  so while both filters' commands meet their rows every ``v_k >= 0`` of
  the pair, and the separation is kept (as Theorem 1 for a face; the
  same gains ``p_xy``, ``separation_m`` and input sampling on both, the
  state exchanged without delay). Nothing of j's command is needed: its
  odometry is enough.
* ``share = 1.0`` (the neighbour does not run a filter: a vehicle flown
  by hand, a target): vehicle i takes all of ``v_k``, the neighbour's
  motion assumed from :class:`NeighborState` (its acceleration, jerk and
  snap at its last command when its wrench is known, else zero: constant
  velocity), and the square kept (by its tangent, like an obstacle's).
  Guaranteed only while the neighbour moves as assumed.

With another share (0 < share < 1) the two filters' shares must add up
to 1 for the sum argument. When only one of two vehicles runs the filter
with ``share = 0.5`` nothing is guaranteed: the other must do its half.

A neighbour whose state is older than ``timeout_s`` (stale) is a ball
around its last position growing at its last speed: ``R = D + s age``
with ``s = |v_j|``, rows with full responsibility (share 1, the neighbour
at rest in its ball); it covers the neighbour as long as it does not
speed up. A neighbour never heard from (``None``) has no rows: reported
as 'unknown' in :attr:`.safety_filter.FilterResult.neighbor_status`.
"""

from dataclasses import dataclass
import math

import numpy as np

from .barriers import flat_derivatives
from ..model.vehicle import _set_scalar, _vec

#: the kind of a neighbour's output in the step's tables (after
#: .safe_set.EDGE, SPHERE, CYLINDER)
NEIGHBOR = 3
#: what FilterResult.neighbor_status reports per neighbour
FRESH = 'fresh'
STALE = 'stale'
UNKNOWN = 'unknown'

#: the per-step data of one neighbour in the step's input (``sin``)
NB_POS = 0         # 3: centre (extrapolated to the step's time), m
NB_VEL = 3         # 3: its velocity, m/s
NB_ACC = 6         # 3: assumed acceleration (share 1), m/s^2
NB_JERK = 9        # 3: assumed jerk, m/s^3
NB_SNAP = 12       # 3: assumed snap, m/s^4
NB_R = 15          # the ball's radius, m (D, or grown when stale)
NB_GROW = 16       # its growth rate, m/s (0 unless stale)
NB_SHARE = 17      # share of P_k this filter takes
NB_QUAD = 18       # 1.0: keep 6 |alpha_i - alpha_j|^2 (share 1)
NB_ACTIVE = 19     # 1.0: rows in force; 0.0: unknown, rows open
NB_SIZE = 20
#: the row of a neighbour not known: its rows open
_CLOSED = (0.0,) * NB_SIZE


@dataclass(frozen=True)
class Neighbors:
    """
    Other vehicles the filter keeps its distance from.

    Attributes
    ----------
    count : int >= 0
        How many neighbours (each gets its three rows).
    separation_m : float > 0
        D: the least distance between the vehicles' centres, m. Covers
        both vehicles' sizes (``vehicle.radius_m`` is not added to it).
    timeout_s : float > 0
        A neighbour state older than this is stale (a growing ball).
    share : float in (0, 1]
        Fraction of the relative-state part of the rows this filter takes:
        0.5 when every neighbour runs the filter too, 1.0 when none does.

    """

    count: int = 0
    separation_m: float = 1.0
    timeout_s: float = 0.5
    share: float = 0.5

    def __post_init__(self):
        """Validate; raise ValueError naming the field."""
        n = self.count
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f'neighbors.count: expected an integer >= 0, '
                             f'got {n!r}')
        _set_scalar(self, 'separation_m', 0.0)
        _set_scalar(self, 'timeout_s', 0.0)
        val = _set_scalar(self, 'share', 0.0)
        if val > 1.0:
            raise ValueError(f'neighbors.share: expected a value in (0, 1], '
                             f'got {val!r}')

    def __len__(self):
        """Return the number of neighbours."""
        return self.count


@dataclass(frozen=True)
class NeighborState:
    """
    What the filter knows of one neighbour at its step (world frame, SI).

    Attributes
    ----------
    position_m, velocity_mps : array (3,)
        Its centre and velocity when measured.
    age_s : float >= 0
        How old that measurement is at the filter's step, s.
    acceleration_mps2, jerk_mps3, snap_mps4 : array (3,)
        Its motion assumed with ``share = 1`` (zeros: constant velocity);
        :func:`neighbor_state` computes them from its state and command.

    """

    position_m: tuple
    velocity_mps: tuple
    age_s: float = 0.0
    acceleration_mps2: tuple = (0.0, 0.0, 0.0)
    jerk_mps3: tuple = (0.0, 0.0, 0.0)
    snap_mps4: tuple = (0.0, 0.0, 0.0)

    def __post_init__(self):
        """Validate (finite, shapes); raise ValueError naming the field."""
        for name in ('position_m', 'velocity_mps', 'acceleration_mps2',
                     'jerk_mps3', 'snap_mps4'):
            object.__setattr__(self, name, _vec(name, getattr(self, name), 3))
        _set_scalar(self, 'age_s', 0.0, strict=False)


def neighbor_state(x, u=None, vehicle=None, age_s=0.0):
    """
    Return the NeighborState of a vehicle at flat state x (13,).

    With its command u (4,: f_T N, body torques N m) and its
    VehicleParams, also its acceleration, jerk and snap by eq. (5),
    thrust held (:func:`.barriers.flat_derivatives`); without, zeros.
    """
    x = np.asarray(x, dtype=float)
    if u is None or vehicle is None:
        return NeighborState(tuple(x[0:3]), tuple(x[3:6]), age_s)
    acc, jerk, snap = flat_derivatives(x, u, vehicle)
    return NeighborState(tuple(x[0:3]), tuple(x[3:6]), age_s, tuple(acc),
                         tuple(jerk), tuple(snap))


def pack(cfg, states, out):
    """
    Write the step's neighbour data (count x NB_SIZE) into out; statuses.

    ``cfg``: :class:`Neighbors`; ``states``: a sequence of ``count``
    NeighborState or None (unknown), or None (all unknown). Returns the
    tuple of FRESH / STALE / UNKNOWN per neighbour.
    """
    n = cfg.count
    if states is None:
        states = (None,) * n
    if len(states) != n:
        raise ValueError(f'filter: expected {n} neighbour states, got '
                         f'{len(states)}')
    status = []
    zero = (0.0, 0.0, 0.0)
    for j, s in enumerate(states):
        # one row of plain floats, written at once (a few us per neighbour)
        if s is None:
            row = _CLOSED
            status.append(UNKNOWN)
        else:
            px, py, pz = s.position_m
            vx, vy, vz = s.velocity_mps
            age = s.age_s
            if age > cfg.timeout_s:
                speed = math.sqrt(vx * vx + vy * vy + vz * vz)
                row = ((px, py, pz) + zero * 4
                       + (cfg.separation_m + speed * age, speed, 1.0, 1.0, 1.0))
                status.append(STALE)
            else:
                full = cfg.share >= 1.0
                row = ((px + vx * age, py + vy * age, pz + vz * age, vx, vy, vz)
                       + (s.acceleration_mps2 + s.jerk_mps3 + s.snap_mps4
                          if full else zero * 3)
                       + (cfg.separation_m, 0.0, cfg.share, 1.0 if full else 0.0,
                          1.0))
                status.append(FRESH)
        out[j * NB_SIZE:(j + 1) * NB_SIZE] = row
    return tuple(status)
