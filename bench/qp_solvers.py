r"""
The QP solvers on the filter's own QPs: the dense solver, fixed, and DAQP.

Measures, in one run and on one corpus, what issue 16 item 2 asks to
decide by: per-QP solve time, failures and the rescues the step would need,
for the dense solver before the fix, the dense solver of this checkout and
DAQP, through its Python wrapper and called from numba without Python in
between; then the filter's step time and rescues with each compiled into
the step. ``docs/qp_solver.md`` holds the decision and the figures.

The corpus is recorded by running the filter (``solver='daqp'``, every QP
handed to a recorder: ``SafetyFilter(cfg, backend=...)``, or the
filter's ``_qp`` where the constructor takes no backend) over

* ``scenarios``: the built-in scenarios, offline (``run_offline``);
* ``hypothesis``: the property tests' draws (``test/strategies.py``: any
  attitude, body rates up to 4 rad/s, nominals beyond every input limit)
  on the IF750A '+', an 'x' and the asymmetric frame of
  ``test/test_rotor_filter.py``, rotor set and input box, one persistent
  filter per configuration as the property tests keep them;
* ``falsify``: draws in the manner of ``bench/falsification`` (box, gains
  and vehicle around the IF750A +-30 %) on random rotor frames ('+', 'x'
  and asymmetric: arms 0.6..1.4 times, angles +-15 deg off, an idle
  thrust, other drag ratios) with random filter options (input model,
  recovery, the rate barrier, the flip gate, the observer); states near a
  face, level, tilted up to upside down or uniform over SO(3), a quarter
  fast (up to 8 m/s, 8 rad/s); each set-up stepped on 60 independent draws,
  then flown closed-loop for 1 s.

Every QP is then solved, in the recorded order, by

* ``daqp-py``: DAQP 0.11 through its Python wrapper, as the filter's
  ``DaqpBackend`` calls it (the reference, and today's rescue);
* ``daqp-c``: the same ``daqp_quadprog`` called from numba
  (:func:`daqp_qp_solve`: option (a), the dense solver's signature);
* ``dense-old``: ``qp_solve`` before the fix (:data:`OLD_COMMIT`, from
  git), hinted by the previous QP's active set and, when that fails,
  unhinted, as the compiled step did;
* ``dense``: ``qp_solve`` of this checkout, the same way (option (b)).

Per solver: time per QP (compiled ones timed by ``clock_gettime`` inside a
compiled loop), outcomes, *failures* (not solved on a feasible QP -- one
that some solver solved to a point meeting every row to 1e-9, or that
HiGHS finds feasible -- on the first, hinted try and after the step's
unhinted retry; or solved on an infeasible one) and *wrong answers* (see
:func:`summarise`: a dense answer must pass its KKT certificate,
:func:`certify`; DAQP's must meet the rows and the dense optimum's cost to
its own accuracy, 1e-6). Per step (one subprocess per solver, the solver
compiled into the step in place of ``qp_solve``, numba's cache in a
scratch directory; the processes take turns): the step time on the rotor
spiral (median, p99, best of SPIRAL_REPEATS rounds, as
``bench/filter_latency.py``) and fallbacks and rescues on draws as above.

Usage::

    PYTHONPATH=. python bench/qp_solvers.py --qps 400000 --json /tmp/qp.json
    PYTHONPATH=. python bench/qp_solvers.py --corpus /tmp/qp_corpus.npz

``--corpus F`` loads F if it exists, else records the corpus and saves it
there (a data file: keep it out of the repository). ``QP_BENCH_GIT``
names the git checkout to read :data:`OLD_COMMIT` from when this file runs
from a copy of the tree (default: the tree it is in).
"""

import argparse
from dataclasses import replace
import inspect
import json
import math
import os
import platform
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from falsification.draws import _qmul  # noqa: E402, I100 - the campaign's own
from quad_cbf_ros.core.filter import qp as qpmod  # noqa: E402
from quad_cbf_ros.core.filter.barriers import BarrierGains, SafeBox  # noqa: E402
from quad_cbf_ros.core.filter.safety_filter import (FilterConfig,  # noqa: E402
                                                    SafetyFilter)
from quad_cbf_ros.core.model.dynamics import rk4_hold_fast  # noqa: E402
from quad_cbf_ros.core.model.rotation import (normalize_quaternion,  # noqa: E402
                                              quaternion_from_rotvec)
from quad_cbf_ros.core.model.vehicle import IF750A, quad_layout, VehicleParams  # noqa: E402

#: the commit whose qp_solve is measured as ``dense-old``
OLD_COMMIT = 'b08728b'
#: the sources of the corpus, by id
SOURCES = ('hypothesis', 'falsify', 'scenarios')
#: the property tests' box and the asymmetric frame of test_rotor_filter.py
TEST_BOX = SafeBox((-1.0, -1.0, 2.0), (1.0, 1.0, 6.0))
ASYMMETRIC = {'rotor_positions_m': ((0.6, 0.05), (-0.02, 0.45), (-0.5, -0.03), (0.04, -0.55)),
              'km_over_kf_m': 2.0e-3, 'rotor_thrust_min_n': 0.3, 'rotor_thrust_max_n': 11.0}
PAPER_P_XY = (1.0, 4.0, 5.0, 5.0)
PAPER_P_Z = (1.0, 5.0, 10.0, 10.0)


# -- recording the filter's QPs ---------------------------------------------

class Corpus:
    """QPs of several sizes, stored flat: row ``start[k] + i`` of QP k."""

    def __init__(self):
        """Start empty."""
        self.p, self.q, self.a, self.lo, self.hi = [], [], [], [], []
        self.m, self.seq, self.src = [], [], []
        self._seq = -1

    def new_sequence(self):
        """Start a new warm-start chain (a new filter); return its id."""
        self._seq += 1
        return self._seq

    def add(self, p, q, a, lo, hi, src):
        """Record one QP of source ``src`` (an index of :data:`SOURCES`)."""
        self.p.append(np.array(p, dtype=float))
        self.q.append(np.array(q, dtype=float))
        self.a.append(np.array(a, dtype=float))
        self.lo.append(np.array(lo, dtype=float))
        self.hi.append(np.array(hi, dtype=float))
        self.m.append(len(lo))
        self.seq.append(self._seq)
        self.src.append(src)

    def __len__(self):
        """Return the number of QPs."""
        return len(self.m)

    def arrays(self):
        """Return the corpus as one dict of flat numpy arrays, as saved."""
        m = np.array(self.m, dtype=np.int64)
        start = np.concatenate(([0], np.cumsum(m)[:-1])).astype(np.int64)
        return {'p': np.array(self.p), 'q': np.array(self.q),
                'a': np.concatenate(self.a), 'lo': np.concatenate(self.lo),
                'hi': np.concatenate(self.hi), 'm': m, 'start': start,
                'seq': np.array(self.seq, dtype=np.int64),
                'src': np.array(self.src, dtype=np.int64)}


class Recorder:
    """
    A QP backend that records every QP it is handed, then solves it.

    ``inner`` solves (default: DAQP through :class:`..qp.DaqpBackend`); the
    step gets its answer, so the filter runs as with that solver.
    """

    name = 'recorder'

    def __init__(self, corpus, src, inner=None):
        """Record into ``corpus`` as source ``src``."""
        self.corpus = corpus
        self.src = src
        self.inner = inner

    def solve(self, p, q, a, lower, upper):
        """Record, then solve with the inner backend."""
        self.corpus.add(p, q, a, lower, upper, self.src)
        if self.inner is None:
            self.inner = qpmod.DaqpBackend(len(p), np.ones(np.shape(a), dtype=bool))
        return self.inner.solve(p, q, a, lower, upper)


def recording_filter(cfg, corpus, src, inner=None):
    """
    Return a SafetyFilter on ``cfg`` whose every QP goes to a Recorder.

    Handed as ``SafetyFilter(cfg, backend=...)`` when the constructor takes
    a backend, else put in place of the filter's own (``f._qp``), which
    makes the step run in Python on it.
    """
    corpus.new_sequence()
    rec = Recorder(corpus, src, inner)
    cfg = replace(cfg, solver='daqp')
    if 'backend' in inspect.signature(SafetyFilter).parameters:
        return SafetyFilter(cfg, backend=rec)
    f = SafetyFilter(cfg)
    f._qp = rec
    return f


# -- what the filter is run on ------------------------------------------------

def _log_uniform(rng, lo, hi, size=None):
    return np.exp(rng.uniform(math.log(lo), math.log(hi), size))


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def draw_vehicle(rng):
    """
    Return a vehicle around the IF750A (as bench/falsify.py) on a random frame.

    '+' or 'x' (symmetric), or asymmetric: every arm 0.6..1.4 times and
    +-15 deg off the '+' frame's, an idle thrust up to 8 % of a rotor's
    maximum and the drag ratio 0.5..2 times.
    """
    mass = IF750A.mass_kg * rng.uniform(0.7, 1.3)
    inertia = np.array(IF750A.inertia_kgm2) * rng.uniform(0.7, 1.3, 3)
    f_max = max(IF750A.u_max[0] * rng.uniform(0.7, 1.3),
                1.3 * mass * IF750A.gravity_mps2)
    tau = np.array(IF750A.u_max[1:]) * rng.uniform(0.7, 1.3, 3)
    arm = tau[0] / (f_max / 4.0)
    km = tau[2] / (f_max / 2.0)
    kind = rng.choice(['+', 'x', 'asymmetric'])
    f_idle = 0.0
    if kind == 'asymmetric':
        pos, dirs = quad_layout('+', arm)
        ang = np.radians([0.0, 90.0, 180.0, 270.0]) + np.radians(rng.uniform(-15, 15, 4))
        rad = arm * rng.uniform(0.6, 1.4, 4)
        pos = tuple((float(r * math.cos(t)), float(r * math.sin(t)))
                    for r, t in zip(rad, ang))
        f_idle = rng.uniform(0.0, 0.08) * f_max / 4.0
        km *= rng.uniform(0.5, 2.0)
    else:
        pos, dirs = quad_layout(str(kind), arm)
    return VehicleParams(
        mass_kg=mass, inertia_kgm2=tuple(inertia), u_min=(0.0, *(-tau)),
        u_max=(f_max, *tau), rotor_positions_m=pos, rotor_directions=dirs,
        rotor_thrust_min_n=f_idle, rotor_thrust_max_n=f_max / 4.0,
        km_over_kf_m=km)


def draw_config(rng):
    """Return a FilterConfig: a falsify-style box, gains, vehicle, options."""
    size = _log_uniform(rng, 1.0, 10.0, 3)
    centre = rng.uniform(-20.0, 20.0, 3)
    box = SafeBox(tuple(centre - size / 2), tuple(centre + size / 2))
    gains = BarrierGains(tuple(np.array(PAPER_P_XY) * _log_uniform(rng, 0.4, 2.5, 4)),
                         tuple(np.array(PAPER_P_Z) * _log_uniform(rng, 0.4, 2.5, 4)))
    opts = {}
    if rng.random() < 0.3:
        opts['rate_limit_rps'] = float(rng.uniform(6.0, 20.0))
    if rng.random() < 0.2:
        opts['flip_guard_tilt_deg'] = float(rng.uniform(3.0, 60.0))
    cfg = dict(box=box, gains=gains, vehicle=draw_vehicle(rng),
               input_model='box' if rng.random() < 0.25 else 'rotors',
               recovery=str(rng.choice(['backup', 'least_violation'])),
               disturbance_observer=bool(rng.random() < 0.5),
               weights=(float(rng.choice([1.0, 0.2, 3.0])), 1.0, 1.0, 1.0), **opts)
    try:
        return FilterConfig(**cfg)
    except ValueError:          # a flip gate this vehicle cannot brake for
        cfg.pop('flip_guard_tilt_deg')
        return FilterConfig(**cfg)


def draw_state(rng, box):
    """
    Return a state in or near ``box`` (as bench/falsify.py draws them, faster).

    Half near a face; level-ish, tilted up to upside down or uniform over
    SO(3) (a third each); velocity up to 3 m/s (a quarter: up to 8 m/s);
    body rates up to 6 rad/s (a quarter: up to 8).
    """
    lo, hi = np.array(box.min_m), np.array(box.max_m)
    pos = rng.uniform(lo, hi)
    if rng.random() < 0.5:
        axis = int(rng.integers(3))
        depth = min(rng.uniform(-0.05, 0.5), (hi[axis] - lo[axis]) / 2)
        pos[axis] = lo[axis] + depth if rng.random() < 0.5 else hi[axis] - depth
    fast = rng.random() < 0.25
    vel = _unit(rng) * rng.uniform(0.0, 8.0 if fast else 3.0)
    mode = rng.random()
    if mode < 2.0 / 3.0:
        axis = np.array([*_unit(rng)[:2], 0.0])
        axis /= max(np.linalg.norm(axis), 1e-12)
        tilt = (rng.uniform(0.0, math.radians(30.0)) if mode < 1.0 / 3.0
                else rng.uniform(math.radians(30.0), math.pi))
        quat = _qmul(quaternion_from_rotvec(axis * tilt),
                     quaternion_from_rotvec([0.0, 0.0, rng.uniform(-math.pi, math.pi)]))
    else:
        quat = normalize_quaternion(rng.normal(size=4))
    rates = _unit(rng) * rng.uniform(0.0, 8.0 if fast else 6.0)
    return np.concatenate((pos, vel, quat, rates))


def draw_nominal(rng, veh):
    """Return a nominal command, up to 1.5 times beyond every input limit."""
    u_min, u_max = np.array(veh.u_min), np.array(veh.u_max)
    span = u_max - u_min
    u = rng.uniform(u_min - 0.5 * span, u_max + 0.5 * span)
    if rng.random() < 0.2:
        u[0] = veh.hover_thrust_n * rng.uniform(0.8, 1.2)
    return u


def record_hypothesis(corpus, n_examples, seed):
    """Step the property tests' draws through persistent filters."""
    sys.path.insert(0, os.path.join(ROOT, 'test'))
    from strategies import nominal_inputs, states_in
    x_pos, x_dirs = quad_layout('x', 0.4)
    vehicles = {'plus': IF750A,
                'x': replace(IF750A, rotor_positions_m=x_pos, rotor_directions=x_dirs),
                'asymmetric': replace(IF750A, **ASYMMETRIC)}
    k = 0
    for name, veh in vehicles.items():
        for im in ('rotors', 'box'):
            f = recording_filter(FilterConfig(box=TEST_BOX, vehicle=veh, input_model=im),
                                 corpus, SOURCES.index('hypothesis'))

            _run_examples(f, n_examples, seed * 1000 + k, states_in(TEST_BOX),
                          nominal_inputs())
            k += 1


def _run_examples(f, n_examples, seed, states, nominals):
    from hypothesis import HealthCheck, given, Phase, settings
    from hypothesis import seed as hseed

    @hseed(seed)
    @settings(max_examples=n_examples, deadline=None, database=None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(x=states, u0=nominals)
    def run(x, u0):
        f.step(x, u0)

    run()


def record_falsify(corpus, n_setups, seed, steps=60, flown_s=1.0):
    """Draw ``n_setups`` set-ups; step each on draws, then fly it 1 s."""
    rng = np.random.default_rng(seed)
    src = SOURCES.index('falsify')
    for _ in range(n_setups):
        cfg = draw_config(rng)
        veh = cfg.vehicle
        try:
            SafetyFilter(replace(cfg, solver='daqp'))
        except ValueError:      # a flip gate these rotors cannot spin up for
            cfg = replace(cfg, flip_guard_tilt_deg=None)
        f = recording_filter(cfg, corpus, src)
        obs = cfg.disturbance_observer
        for k in range(steps):
            f.step(draw_state(rng, cfg.box), draw_nominal(rng, veh),
                   t_s=0.005 * k if obs else None)
        f = recording_filter(cfg, corpus, src)
        x = draw_state(rng, cfg.box)
        u0 = draw_nominal(rng, veh)
        for k in range(int(round(flown_s * 200))):
            if rng.random() < 0.05:
                u0 = draw_nominal(rng, veh)
            cmd = f.step(x, u0, t_s=0.005 * k if obs else None).command
            x = rk4_hold_fast(x, cmd, 0.001, 5, veh)
            if not np.all(np.isfinite(x)) or np.abs(x[0:6]).max() > 1e3:
                break


def record_scenarios(corpus, names=('spiral', 'barrel_roll', 'spiral_paper',
                                    'barrel_roll_paper'), duration_s=None):
    """Run the built-in scenarios offline on recording filters."""
    from quad_cbf_ros.core.scenarios.scenario import load_scenario
    from quad_cbf_ros.core.scenarios.simulation import run_offline
    src = SOURCES.index('scenarios')
    for name in names:
        sc = load_scenario(name)
        if duration_s is not None:
            sc = sc.with_overrides(duration_s=duration_s)
        run_offline(sc, safety_filter=recording_filter(sc.filter_config, corpus, src))


def record_corpus(n_qps, seed, log=print):
    """
    Record at least ``n_qps`` QPs.

    The scenarios, the property tests' draws (``n_qps / 200`` examples per
    configuration, about an eighth of the QPs), then falsify-style set-ups
    (20 at a time, seeded ``[seed, k]``) up to ``n_qps``.
    """
    corpus = Corpus()
    t0 = time.perf_counter()
    record_scenarios(corpus)
    log(f'scenarios: {len(corpus)} QPs, {time.perf_counter() - t0:.0f} s')
    n0 = len(corpus)
    record_hypothesis(corpus, max(50, n_qps // 200), seed)
    log(f'hypothesis: {len(corpus) - n0} QPs, {time.perf_counter() - t0:.0f} s')
    k = 0
    while len(corpus) < n_qps:
        n0 = len(corpus)
        record_falsify(corpus, 20, [seed, k])
        k += 1
        log(f'falsify {k}: {len(corpus) - n0} QPs, total {len(corpus)}, '
            f'{time.perf_counter() - t0:.0f} s')
    return corpus


def save(corpus, path):
    """Save a corpus (dict of arrays or Corpus) as .npz."""
    arr = corpus.arrays() if isinstance(corpus, Corpus) else corpus
    np.savez_compressed(path, **arr)


def load(path):
    """Load a corpus saved by :func:`save` (a dict of arrays)."""
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


# -- DAQP from compiled code (option a) ---------------------------------------

#: the daqp version whose struct layouts are written below (read from the
#: wheel's debug information: ``gdb -batch -ex 'ptype /o DAQPProblem'
#: -ex 'ptype /o DAQPSettings' -ex 'ptype /o DAQPResult' daqp.*.so``; 0.11
#: added ``w_soft``, ``eq_reduction`` and ``presolve`` to 0.9's settings)
DAQP_VERSION = '0.11.0'
DAQP_INF = 1.0e30
#: struct sizes in int64 words and offsets: ``I_*`` in int32 units, ``W_*``
#: in int64 words
PROBLEM_WORDS = 10      # DAQPProblem, 80 bytes
SETTINGS_WORDS = 17     # DAQPSettings, 136 bytes
RESULT_WORDS = 8        # DAQPResult, 64 bytes
I_PROB_N, I_PROB_M, I_PROB_MS = 0, 1, 2          # int n, m, ms
W_PROB_H, W_PROB_F, W_PROB_A = 2, 3, 4           # c_float *H, *f, *A
W_PROB_BU, W_PROB_BL, W_PROB_SENSE = 5, 6, 7     # *bupper, *blower, int *sense
I_SET_ITER_LIMIT = 11                            # int iter_limit (byte 44)
W_RES_X, W_RES_LAM = 0, 1                        # c_float *x, *lam
I_RES_EXITFLAG, I_RES_ITER = 8, 9                # int exitflag, iter
EXIT_INFEASIBLE, EXIT_CYCLE, EXIT_ITERLIMIT = -1, -2, -4


def _daqp_library():
    """Return ctypes' handle on the daqp 0.11.0 extension module, or None."""
    import ctypes
    import importlib.metadata
    import importlib.util
    try:
        if importlib.metadata.version('daqp') != DAQP_VERSION:
            return None, None
        path = importlib.util.find_spec('daqp').origin
        lib = ctypes.CDLL(path)
        lib.daqp_quadprog.argtypes = [ctypes.c_void_p] * 3
        lib.daqp_quadprog.restype = None
        lib.daqp_default_settings.argtypes = [ctypes.c_void_p]
        lib.daqp_default_settings.restype = None
    except (ImportError, AttributeError, OSError, ValueError):
        return None, None
    return lib, path


_DAQP_LIB, _DAQP_PATH = _daqp_library()


def c_quadprog(result, problem, settings):
    """``daqp_quadprog`` on the structs at these addresses (ctypes)."""
    _DAQP_LIB.daqp_quadprog(result, problem, settings)


def c_default_settings(settings):
    """``daqp_default_settings`` on the struct at this address (ctypes)."""
    _DAQP_LIB.daqp_default_settings(settings)


def _register_daqp_for_numba():
    """Compiled, the two calls go to the C symbols (cacheable: by name)."""
    import llvmlite.binding as llvm
    from numba import types
    from numba.extending import overload
    llvm.load_library_permanently(_DAQP_PATH)
    ptr = types.intp
    quadprog = types.ExternalFunction('daqp_quadprog', types.void(ptr, ptr, ptr))
    defaults = types.ExternalFunction('daqp_default_settings', types.void(ptr))

    @overload(c_quadprog)
    def _quadprog(result, problem, settings):
        def impl(result, problem, settings):
            quadprog(result, problem, settings)
        return impl

    @overload(c_default_settings)
    def _defaults(settings):
        def impl(settings):
            defaults(settings)
        return impl


if _DAQP_LIB is not None:
    _register_daqp_for_numba()


def daqp_qp_solve(p, q, a, lo, hi, m, max_iter, x, hint, n_hint, act_out):
    """
    Solve the QP of ``dense_qp.qp_solve`` with DAQP, with its signature.

    Option (a): compiled with numba, a call of ``daqp_quadprog`` with no
    Python in between (plain Python: through ctypes). The data as the
    filter's DaqpBackend hands it (dense ``H = diag(p)``, every row two-sided,
    no sense flags), DAQP's default settings with ``iter_limit =
    max_iter``. Returns ``(status, iterations, n_act)`` with the dense
    solver's codes (DAQP's cycling is MAX_ITER); ``hint`` is not used; the
    rows with a non-zero multiplier are written to ``act_out``.
    """
    n = p.shape[0]
    for i in range(n):
        if not (math.isfinite(q[i]) and p[i] > 0.0 and p[i] < math.inf):
            return 3, 0, 0
    for i in range(m):
        if math.isnan(lo[i]) or math.isnan(hi[i]):
            return 3, 0, 0
        for k in range(n):
            if not math.isfinite(a[i, k]):
                return 3, 0, 0
    # one float buffer (H, f, A, bounds, multipliers, x, int32 sense flags)
    # and one int64 buffer (the three structs), both read after the call so
    # both stay alive while DAQP uses them
    mm = max(m, 1)
    o_f = n * n
    o_a = o_f + n
    o_bl = o_a + mm * n
    o_bu = o_bl + mm
    o_lam = o_bu + mm
    o_x = o_lam + mm
    o_sense = o_x + n
    buf = np.zeros(o_sense + (mm + 1) // 2)
    for i in range(n):
        buf[i * n + i] = p[i]
        buf[o_f + i] = q[i]
    for i in range(m):
        for k in range(n):
            buf[o_a + i * n + k] = a[i, k]
        buf[o_bl + i] = max(lo[i], -DAQP_INF)
        buf[o_bu + i] = min(hi[i], DAQP_INF)
    ctl = np.zeros(PROBLEM_WORDS + SETTINGS_WORDS + RESULT_WORDS, dtype=np.int64)
    prob = ctl[0:PROBLEM_WORDS]
    sett = ctl[PROBLEM_WORDS:PROBLEM_WORDS + SETTINGS_WORDS]
    res = ctl[PROBLEM_WORDS + SETTINGS_WORDS:]
    c_default_settings(sett.ctypes.data)
    sett.view(np.int32)[I_SET_ITER_LIMIT] = max_iter
    pi = prob.view(np.int32)
    pi[I_PROB_N] = n
    pi[I_PROB_M] = m
    pi[I_PROB_MS] = 0
    base = buf.ctypes.data
    prob[W_PROB_H] = base
    prob[W_PROB_F] = base + 8 * o_f
    prob[W_PROB_A] = base + 8 * o_a
    prob[W_PROB_BL] = base + 8 * o_bl
    prob[W_PROB_BU] = base + 8 * o_bu
    prob[W_PROB_SENSE] = base + 8 * o_sense
    res[W_RES_X] = base + 8 * o_x
    res[W_RES_LAM] = base + 8 * o_lam
    c_quadprog(res.ctypes.data, prob.ctypes.data, sett.ctypes.data)
    ri = res.view(np.int32)
    flag = int(ri[I_RES_EXITFLAG])
    iters = int(ri[I_RES_ITER])
    if flag == EXIT_INFEASIBLE:
        return 1, iters, 0
    if flag == EXIT_ITERLIMIT or flag == EXIT_CYCLE:
        return 2, iters, 0
    if flag < 1:
        return 3, iters, 0
    n_act = 0
    for i in range(m):
        lam = buf[o_lam + i]
        if lam != 0.0 and n_act < act_out.shape[0]:
            act_out[n_act] = 2 * i + (1 if lam > 0.0 else 0)
            n_act += 1
    for i in range(n):
        x[i] = buf[o_x + i]
    return 0, iters, n_act


# -- the dense solvers --------------------------------------------------------

DENSE_PATH = 'quad_cbf_ros/core/filter/dense_qp.py'


def dense_source(which):
    """Return the source of dense_qp.py: 'old' (OLD_COMMIT) or 'new' (this checkout)."""
    if which == 'old':
        repo = os.environ.get('QP_BENCH_GIT', ROOT)
        return subprocess.run(['git', '-C', repo, 'show', f'{OLD_COMMIT}:{DENSE_PATH}'],
                              capture_output=True, text=True, check=True).stdout
    with open(os.path.join(ROOT, DENSE_PATH), encoding='utf-8') as fh:
        return fh.read()


def dense_namespace(which, jit=True):
    """
    Exec a dense_qp.py source; with ``jit`` its KERNELS njit-ed, calling each other.

    The old source is written to a file of its own first (the kernels'
    compiler stamps its cache with the functions' source files).
    """
    import numba
    import tempfile
    src = dense_source(which)
    path = os.path.join(ROOT, DENSE_PATH)
    if which == 'old':
        path = os.path.join(tempfile.gettempdir(), f'qp_bench_dense_qp_{OLD_COMMIT}.py')
        with open(path, 'w', encoding='utf-8') as fh:
            fh.write(src)
    space = {'__name__': f'dense_qp_{which}'}
    exec(compile(src, path, 'exec'), space)  # noqa: S102 - this project's own file
    if jit:
        for name in space['KERNELS']:
            space[name] = numba.njit(space[name])
    return space


# -- replaying the corpus ------------------------------------------------------

def _make_clock():
    from numba import types
    return types.ExternalFunction('clock_gettime', types.int32(types.int32, types.intp))


def make_replay():
    """
    Return a compiled ``replay(solve, corpus arrays..., retry, outputs...)``.

    Solves every QP in order with ``solve`` (a compiled function of
    ``qp_solve``'s signature), hinted by the active set of the last QP
    solved in the same sequence (one filter), as the compiled step's
    ``_qp``; with ``retry`` a hinted solve that ends neither SOLVED nor
    INVALID is solved again unhinted, as the step did before the fix.
    Writes per QP the first and final status, the iterations, the
    solution, the active set and the wall time (ns, both calls).
    """
    import numba
    clock = _make_clock()

    @numba.njit
    def replay(solve, p, q, a, lo, hi, m, start, seq, k0, k1, max_iter, retry,
               first, final, iters, xs, acts, n_acts, ns):
        ts = np.zeros(2, dtype=np.int64)
        hint = np.zeros(6, dtype=np.int64)
        act = np.zeros(6, dtype=np.int64)
        n_hint = 0
        last = -1
        x = np.empty(6)
        for k in range(k0, k1):
            if seq[k] != last:
                n_hint = 0
                last = seq[k]
            s = start[k]
            ak = a[s:s + m[k]]
            lk = lo[s:s + m[k]]
            hk = hi[s:s + m[k]]
            clock(1, ts.ctypes.data)
            t0 = ts[0] * 1000000000 + ts[1]
            st, it, na = solve(p[k], q[k], ak, lk, hk, m[k], max_iter, x, hint,
                               n_hint, act)
            first[k] = st
            if retry and st != 0 and st != 3 and n_hint > 0:
                st, more, na = solve(p[k], q[k], ak, lk, hk, m[k], max_iter, x,
                                     hint, 0, act)
                it += more
            clock(1, ts.ctypes.data)
            ns[k] = ts[0] * 1000000000 + ts[1] - t0
            final[k] = st
            iters[k] = it
            n_acts[k] = na if st == 0 else 0
            for i in range(6):
                xs[k, i] = x[i] if st == 0 else np.nan
                acts[k, i] = act[i] if (st == 0 and i < na) else -1
            if st == 0:
                for i in range(na):
                    hint[i] = act[i]
                n_hint = na
    return replay


def replay_daqp_py(c, k0, k1, out_flag, out_x, out_ns):
    """Solve QPs k0..k1 with DAQP's Python wrapper as the filter's DaqpBackend does."""
    import daqp
    for k in range(k0, k1):
        s, mk = c['start'][k], c['m'][k]
        h = np.diag(c['p'][k])
        t0 = time.perf_counter_ns()
        x, _, flag, _ = daqp.solve(h, c['q'][k], c['a'][s:s + mk], c['hi'][s:s + mk],
                                   c['lo'][s:s + mk], np.zeros(mk, dtype=np.int32),
                                   iter_limit=500)
        out_ns[k] = time.perf_counter_ns() - t0
        out_flag[k] = flag
        out_x[k] = x if flag >= 1 else np.nan


# -- certificates ----------------------------------------------------------------

#: a bound of at least this magnitude is no bound (as dense_qp.BIG)
BIG_BOUND = 1.0e29


def certify(p, q, a, lo, hi, m, x, act, n_act, z):
    """
    Return the residuals of x's KKT conditions, and how far z undercuts x.

    ``act`` (``2 * row + side`` as qp_solve writes it) holds independent
    normals ``n_j = +a_j`` (side 0, the lower bound) or ``-a_j`` (side 1);
    the multipliers ``lam`` solve ``min |P x + q - sum_j lam_j n_j|`` (QR by
    modified Gram-Schmidt, twice). Returns, each about 1e-16 at an exact
    optimum:

    * stationarity: that fit's residual over ``1 + max|P x| + max|q| +
      sum_j |lam_j| max|n_j|``;
    * dual: the most negative multiplier of an inequality over ``1 +
      max|lam|`` (0 if none);
    * primal: the largest row violation over ``1 + |bound| + sum_k |a_ik
      x_k|``;
    * undercut: ``cost(x) - cost(z) - sum_j lam_j v_j(z)``, ``v_j(z)``
      z's violation of active row j, over the size of the terms (``1 +
      sum_k (p_k x_k^2 / 2 + |q_k x_k|) + sum_j |lam_j| (|b_j| + sum_k
      |n_jk x_k|)``: the rounding of x's own rows, times its multipliers,
      moves the costs by that much times eps). By convexity ``cost(z) >=
      cost(x) - sum_j lam_j v_j(z)`` for every z when x is optimal: another
      solver's answer z (NaN: skipped) may be cheaper only by as much as it
      violates x's active rows.
    """
    n = p.shape[0]
    g = np.empty(n)
    gmag = 1.0
    for i in range(n):
        g[i] = p[i] * x[i] + q[i]
        gmag = max(gmag, 1.0 + abs(p[i] * x[i]) + abs(q[i]))
    k = n_act
    kk = max(k, 1)
    nm = np.zeros((n, kk))
    qm = np.zeros((n, kk))
    rm = np.zeros((kk, kk))
    for j in range(k):
        i = act[j] // 2
        s = 1.0 if act[j] % 2 == 0 else -1.0
        for c in range(n):
            nm[c, j] = s * a[i, c]
            qm[c, j] = nm[c, j]
    for j in range(k):
        for _ in range(2):
            for t in range(j):
                d = 0.0
                for c in range(n):
                    d += qm[c, t] * qm[c, j]
                rm[t, j] += d
                for c in range(n):
                    qm[c, j] -= d * qm[c, t]
        nrm = 0.0
        for c in range(n):
            nrm += qm[c, j] * qm[c, j]
        nrm = math.sqrt(nrm)
        rm[j, j] = nrm
        if nrm > 0.0:
            for c in range(n):
                qm[c, j] /= nrm
    lam = np.zeros(kk)
    for j in range(k - 1, -1, -1):
        d = 0.0
        for c in range(n):
            d += qm[c, j] * g[c]
        for t in range(j + 1, k):
            d -= rm[j, t] * lam[t]
        lam[j] = d / rm[j, j] if rm[j, j] != 0.0 else 0.0
    scale = gmag
    lmax = 0.0
    for j in range(k):
        nmax = 0.0
        for c in range(n):
            nmax = max(nmax, abs(nm[c, j]))
        scale += abs(lam[j]) * nmax
        lmax = max(lmax, abs(lam[j]))
    res = 0.0
    for c in range(n):
        r = g[c]
        for j in range(k):
            r -= lam[j] * nm[c, j]
        res = max(res, abs(r))
    dual = 0.0
    for j in range(k):
        i = act[j] // 2
        if lo[i] != hi[i]:
            dual = min(dual, lam[j])
    primal = 0.0
    for i in range(m):
        ax = 0.0
        mag = 1.0
        for c in range(n):
            ax += a[i, c] * x[c]
            mag += abs(a[i, c] * x[c])
        if lo[i] > -BIG_BOUND:
            primal = max(primal, (lo[i] - ax) / (mag + abs(lo[i])))
        if hi[i] < BIG_BOUND:
            primal = max(primal, (ax - hi[i]) / (mag + abs(hi[i])))
    under = 0.0
    if not math.isnan(z[0]):
        cx = 0.0
        cz = 0.0
        size = 1.0
        for c in range(n):
            cx += 0.5 * p[c] * x[c] * x[c] + q[c] * x[c]
            cz += 0.5 * p[c] * z[c] * z[c] + q[c] * z[c]
            size += 0.5 * p[c] * x[c] * x[c] + abs(q[c] * x[c])
        allow = 0.0
        for j in range(k):
            i = act[j] // 2
            nz = 0.0
            nx = 0.0
            for c in range(n):
                nz += nm[c, j] * z[c]
                nx += abs(nm[c, j] * x[c])
            beta = lo[i] if act[j] % 2 == 0 else -hi[i]
            if lo[i] == hi[i]:                  # an equality: either side
                allow += abs(lam[j]) * abs(beta - nz)
            else:
                allow += abs(lam[j]) * max(0.0, beta - nz)
            size += abs(lam[j]) * (abs(beta) + nx)
        under = (cx - cz - allow) / size
    return res / scale, dual / (1.0 + lmax), primal, under


def make_certify_all():
    """Return a compiled ``certify_all(corpus arrays, k0, k1, xs, acts, n_acts, zs, out)``."""
    import numba
    cert = numba.njit(certify)

    @numba.njit
    def certify_all(p, q, a, lo, hi, m, start, k0, k1, xs, acts, n_acts, zs, out):
        for k in range(k0, k1):
            if math.isnan(xs[k, 0]):
                for j in range(4):
                    out[k, j] = np.nan
                continue
            s = start[k]
            r = cert(p[k], q[k], a[s:s + m[k]], lo[s:s + m[k]], hi[s:s + m[k]], m[k],
                     xs[k], acts[k], n_acts[k], zs[k])
            for j in range(4):
                out[k, j] = r[j]
    return certify_all


def lp_feasible(a, lo, hi):
    """Return the largest margin t with lo + t <= A z <= hi - t (equalities exact), by HiGHS."""
    from scipy.optimize import linprog
    rows, rhs, eq, eq_rhs = [], [], [], []
    for i in range(len(lo)):
        if lo[i] == hi[i]:
            eq.append(np.r_[a[i], 0.0])
            eq_rhs.append(lo[i])
            continue
        if hi[i] < BIG_BOUND:
            rows.append(np.r_[a[i], 1.0])
            rhs.append(hi[i])
        if lo[i] > -BIG_BOUND:
            rows.append(np.r_[-a[i], 1.0])
            rhs.append(-lo[i])
    n = a.shape[1]
    res = linprog(np.r_[np.zeros(n), -1.0], A_ub=np.array(rows), b_ub=np.array(rhs),
                  A_eq=np.array(eq) if eq else None, b_eq=np.array(eq_rhs) if eq else None,
                  bounds=[(None, None)] * n + [(None, 1.0)], method='highs')
    return -res.fun if res.status == 0 else -math.inf


# -- the QP-level measurement ---------------------------------------------------

SOLVERS = ('daqp-py', 'daqp-c', 'dense-old', 'dense')
#: a point meets the QP when no row is violated by more than this (relative
#: to ``1 + |bound| + sum_k |a_k z_k|``); the dense answers meet it to 1e-10
FEASIBLE_RTOL = 1.0e-9
#: KKT tolerances of a right answer (see certify); exact answers are ~1e-16
STATIONARITY_RTOL = 1.0e-8
DUAL_RTOL = 1.0e-12
UNDERCUT_RTOL = 1.0e-9


def measure_qps(c, chunk=20000, log=print):
    """
    Solve the corpus with every solver of :data:`SOLVERS`; return per-QP arrays.

    The solvers take turns on chunks of ``chunk`` QPs (so that a busy
    machine slows all of them alike); every chunk warm-starts from an empty
    hint (a new chain) for every solver alike.
    """
    import numba
    n = len(c['m'])
    out = {}
    for name in SOLVERS:
        out[name] = {'first': np.zeros(n, np.int64), 'final': np.zeros(n, np.int64),
                     'iters': np.zeros(n, np.int64), 'x': np.full((n, 6), np.nan),
                     'act': np.full((n, 6), -1, np.int64), 'n_act': np.zeros(n, np.int64),
                     'ns': np.zeros(n, np.int64)}
    funcs = {'daqp-c': numba.njit(daqp_qp_solve),
             'dense-old': dense_namespace('old')['qp_solve'],
             'dense': dense_namespace('new')['qp_solve']}
    replay = make_replay()
    seq = c['seq'].copy()
    args = (c['p'], c['q'], c['a'], c['lo'], c['hi'], c['m'], c['start'])
    # compile (and warm) on the first QPs
    for name, fn in funcs.items():
        o = out[name]
        replay(fn, *args, seq, 0, min(n, 50), 500, name == 'dense-old', o['first'],
               o['final'], o['iters'], o['x'], o['act'], o['n_act'], o['ns'])
    t0 = time.perf_counter()
    for k0 in range(0, n, chunk):
        k1 = min(n, k0 + chunk)
        seq[k0] = -1 - k0 // chunk          # a chunk starts a new chain
        for name in SOLVERS:
            o = out[name]
            if name == 'daqp-py':
                o['flag'] = o.get('flag', np.zeros(n, np.int64))
                replay_daqp_py(c, k0, k1, o['flag'], o['x'], o['ns'])
                fl = o['flag'][k0:k1]
                o['final'][k0:k1] = np.where(fl >= 1, 0, np.where(fl == -1, 1, np.where(
                    (fl == -4) | (fl == -2), 2, 3)))
                o['first'][k0:k1] = o['final'][k0:k1]
                continue
            replay(funcs[name], *args, seq, k0, k1, 500, name == 'dense-old',
                   o['first'], o['final'], o['iters'], o['x'], o['act'], o['n_act'],
                   o['ns'])
        log(f'  solved {k1}/{n} QPs, {time.perf_counter() - t0:.0f} s')
    return out


def assess(c, out, log=print):
    """
    Decide, per QP, feasibility and each solver's failures and wrong answers.

    A QP is feasible when some solver's answer meets every row to
    FEASIBLE_RTOL, else when HiGHS finds a margin >= 0 (the rest are
    infeasible). A dense answer is wrong when its KKT residuals (certify)
    exceed the tolerances above or it undercuts nothing yet costs more than
    DAQP's feasible answer; DAQP's answers are checked against the dense
    solver's KKT point (DAQP meets rows to its primal_tol 1e-6 only).
    """
    import numba
    n = len(c['m'])
    cert_all = make_certify_all()
    args = (c['p'], c['q'], c['a'], c['lo'], c['hi'], c['m'], c['start'])
    primal = {}
    for name in SOLVERS:
        o = out[name]
        cert = np.full((n, 4), np.nan)
        ref = out['daqp-py']['x'] if name != 'daqp-py' else np.full((n, 6), np.nan)
        if name.startswith('daqp'):
            # a zero-size active set: only the primal residual is meaningful
            cert_all(*args, 0, n, o['x'], o['act'], np.zeros(n, np.int64), ref, cert)
        else:
            cert_all(*args, 0, n, o['x'], o['act'], o['n_act'], ref, cert)
        o['cert'] = cert
        primal[name] = np.where(o['final'] == 0, cert[:, 2], np.inf)
    feasible = np.zeros(n, dtype=bool)
    for name in SOLVERS:
        feasible |= primal[name] <= FEASIBLE_RTOL
    unknown = np.nonzero(~feasible)[0]
    log(f'  LP on {len(unknown)} QPs no solver solved to {FEASIBLE_RTOL:g}')
    margin = np.full(n, np.nan)
    for k in unknown:
        s, mk = c['start'][k], c['m'][k]
        margin[k] = lp_feasible(c['a'][s:s + mk], c['lo'][s:s + mk], c['hi'][s:s + mk])
    feasible[unknown] = margin[unknown] >= 0.0
    del numba
    return feasible, margin


def summarise(c, out, feasible):
    """
    Return the table's rows: per solver, times, outcomes, failures, wrong answers.

    A dense answer is wrong when its KKT certificate (:func:`certify`)
    fails: stationarity beyond STATIONARITY_RTOL, a negative multiplier
    beyond DUAL_RTOL, a row violated beyond FEASIBLE_RTOL, or DAQP's answer
    cheaper by more than its violations allow (UNDERCUT_RTOL). A DAQP
    answer is wrong, to DAQP's own accuracy, when it violates a row by more
    than 1e-6 (relative) or costs more than the dense KKT point by more
    than 1e-6 of the terms' size.
    """
    n = len(c['m'])
    rows = {}
    for name in SOLVERS:
        o = out[name]
        fin = o['final']
        solved = fin == 0
        cert = o['cert']
        fail_feasible = feasible & ~solved
        fail_infeasible = ~feasible & solved
        if name.startswith('dense'):
            wrong = solved & feasible & ((cert[:, 0] > STATIONARITY_RTOL)
                                         | (cert[:, 1] < -DUAL_RTOL)
                                         | (cert[:, 2] > FEASIBLE_RTOL)
                                         | (np.nan_to_num(cert[:, 3]) > UNDERCUT_RTOL))
            excess = np.zeros(n)
        else:
            # DAQP's answer against the dense KKT point, to DAQP's own
            # accuracy: a row violated beyond its primal_tol (1e-6), or a
            # cost above the KKT point's by more than 1e-6 of the terms' size
            dense = out['dense']
            ok = solved & feasible & (dense['final'] == 0)
            p, q, xd = c['p'], c['q'], dense['x']
            cost = np.sum(0.5 * p * o['x'] ** 2 + q * o['x'], axis=1)
            cref = np.sum(0.5 * p * xd ** 2 + q * xd, axis=1)
            size = 1.0 + np.sum(0.5 * p * xd ** 2 + np.abs(q * xd), axis=1)
            excess = np.where(ok, (cost - cref) / size, 0.0)
            wrong = ok & ((excess > 1e-6) | (cert[:, 2] > 1e-6))
        us = o['ns'] / 1e3
        rows[name] = {
            'qps': int(n),
            'median_us': float(np.median(us)), 'p99_us': float(np.percentile(us, 99)),
            'max_us': float(us.max()), 'mean_us': float(us.mean()),
            'solved': int(solved.sum()),
            'infeasible': int((fin == 1).sum()), 'max_iter': int((fin == 2).sum()),
            'invalid': int((fin == 3).sum()),
            'first_try_failures': int((feasible & (o['first'] != 0)).sum()),
            'failures': int(fail_feasible.sum() + fail_infeasible.sum()),
            'failures_on_feasible': int(fail_feasible.sum()),
            'solved_infeasible': int(fail_infeasible.sum()),
            'wrong': int(wrong.sum()),
            'max_primal_rel': float(np.nanmax(np.where(solved, cert[:, 2], np.nan))),
            'max_cost_excess_rel': float(excess.max()),
        }
        if name.startswith('dense'):
            rows[name]['max_stationarity_rel'] = float(np.nanmax(
                np.where(solved, cert[:, 0], np.nan)))
            rows[name]['min_dual_rel'] = float(np.nanmin(np.where(solved, cert[:, 1], np.nan)))
            rows[name]['max_undercut_rel'] = float(np.nanmax(
                np.where(solved, cert[:, 3], np.nan)))
    both = (out['dense']['final'] == 0) & (out['daqp-py']['final'] == 0)
    xd, xr = out['dense']['x'][both], out['daqp-py']['x'][both]
    dev = np.abs(xd - xr).max(axis=1) / (1.0 + np.abs(xr).max(axis=1))
    rows['dense']['max_dev_from_daqp'] = float(dev.max()) if len(dev) else 0.0
    return rows


# -- the step-level measurement -----------------------------------------------

STEP_CODE = r"""
import json, os, sys, time, types
import numpy as np
sys.path.insert(0, {bench!r})
import qp_solvers as qs
from quad_cbf_ros.core.filter import dense_qp, kernel
which = {which!r}
if which == 'dense-old':
    space = qs.dense_namespace('old', jit=False)
    for name in space['KERNELS']:
        setattr(dense_qp, name, space[name])
    kernel.qp_solve = space['qp_solve']
elif which == 'daqp-c':
    # named qp_solve: the kernels' compiler replaces a global by its name
    solve = types.FunctionType(qs.daqp_qp_solve.__code__, qs.daqp_qp_solve.__globals__,
                               'qp_solve')
    dense_qp.qp_solve = solve
    kernel.qp_solve = solve
bench = qs.StepBench()
print('READY ' + json.dumps({{'compile_s': bench.compile_s}}), flush=True)
for line in sys.stdin:
    cmd = line.split()
    if not cmd or cmd[0] == 'quit':
        break
    out = bench.spiral() if cmd[0] == 'spiral' else bench.draws(int(cmd[1]), int(cmd[2]))
    print('RESULT ' + json.dumps(out), flush=True)
"""

#: the spiral is stepped this many times per solver, the solvers taking
#: turns; the best median and the best p99 are reported (a shared machine
#: only ever slows a run down)
SPIRAL_REPEATS = 5


class StepBench:
    """
    The default filter's step with this process's ``qp_solve`` (see measure_steps).

    Set-up compiles the step (timed) and flies the rotor spiral (80 s, the
    default configuration: rotors, observer, ``solver='dense'``) offline
    once; :meth:`spiral` steps its states, times and nominals again with a
    fresh filter, each step timed (as bench/filter_latency.py);
    :meth:`draws` steps the draws of :func:`draw_steps` and counts
    fallbacks, rescues and relaxed steps.
    """

    def __init__(self):
        """Compile the step, fly the spiral once, warm up."""
        from quad_cbf_ros.core.scenarios.scenario import load_scenario
        from quad_cbf_ros.core.scenarios.simulation import run_offline
        t0 = time.perf_counter()
        SafetyFilter(FilterConfig())
        self.compile_s = time.perf_counter() - t0
        sc = load_scenario('spiral')
        self.cfg = sc.filter_config
        log = run_offline(sc)
        self.steps = list(zip(log.state, log.u_nom, log.t.tolist()))
        f = SafetyFilter(self.cfg)
        for x, u0, t in self.steps[:2000]:
            f.step(x, u0, t)

    def spiral(self):
        """Step the spiral once; return its step times (us) and the active steps."""
        from quad_cbf_ros.core.filter.safety_filter import FilterStatus
        f = SafetyFilter(self.cfg)
        ns = np.empty(len(self.steps))
        active = np.zeros(len(self.steps), dtype=bool)
        for i, (x, u0, t) in enumerate(self.steps):
            t1 = time.perf_counter_ns()
            res = f.step(x, u0, t)
            ns[i] = time.perf_counter_ns() - t1
            active[i] = res.status is not FilterStatus.PASS_THROUGH
        return {'steps': len(ns), 'active': int(active.sum()),
                'median_us': float(np.median(ns) / 1e3),
                'p99_us': float(np.percentile(ns, 99) / 1e3),
                'active_median_us': float(np.median(ns[active]) / 1e3)
                if active.any() else None}

    def draws(self, n_draws, seed):
        """Step the draws; return counts and the step times (us)."""
        from quad_cbf_ros.core.filter.safety_filter import FilterStatus
        counts = {'steps': 0, 'fallback': 0, 'rescued': 0, 'relaxed': 0}
        ns = []
        for cfg, draws in draw_steps(n_draws, seed):
            f = SafetyFilter(cfg)
            for x, u0, t in draws:
                t1 = time.perf_counter_ns()
                res = f.step(x, u0, t)
                ns.append(time.perf_counter_ns() - t1)
                counts['steps'] += 1
                counts['fallback'] += res.status is FilterStatus.FALLBACK
                counts['relaxed'] += res.status is FilterStatus.RELAXED
                counts['rescued'] += bool(res.rescued)
        counts['median_us'] = float(np.median(ns) / 1e3)
        counts['p99_us'] = float(np.percentile(ns, 99) / 1e3)
        return counts


def draw_steps(n_draws, seed):
    """Yield (FilterConfig, [(x, u0, t_s)]): the test box frames, then falsify-style set-ups."""
    rng = np.random.default_rng(seed)
    x_pos, x_dirs = quad_layout('x', 0.4)
    for veh in (IF750A, replace(IF750A, rotor_positions_m=x_pos, rotor_directions=x_dirs),
                replace(IF750A, **ASYMMETRIC)):
        cfg = FilterConfig(box=TEST_BOX, vehicle=veh)
        yield cfg, [(draw_state(rng, TEST_BOX), draw_nominal(rng, veh), None)
                    for _ in range(n_draws)]
    for _ in range(10):
        cfg = draw_config(rng)
        try:
            SafetyFilter(replace(cfg, solver='daqp'))
        except ValueError:
            cfg = replace(cfg, flip_guard_tilt_deg=None)
        cfg = replace(cfg, solver='dense')
        obs = cfg.disturbance_observer
        yield cfg, [(draw_state(rng, cfg.box), draw_nominal(rng, cfg.vehicle),
                     0.005 * k if obs else None) for k in range(n_draws // 3)]


STEP_SOLVERS = ('dense-old', 'dense', 'daqp-c')


def measure_steps(n_draws, seed, log=print):
    """
    Time the step with each solver compiled in; count fallbacks and rescues.

    One subprocess per solver (:data:`STEP_SOLVERS`; numba's cache in a
    scratch directory each, so no compiled copy lands in the checkout's
    cache), all set up at once; they then take turns: SPIRAL_REPEATS
    rounds of one spiral each (best median and best p99 kept), then the
    draws.
    """
    import tempfile
    out = {}
    with tempfile.TemporaryDirectory() as scratch:
        procs = {}
        for which in STEP_SOLVERS:
            code = STEP_CODE.format(bench=os.path.dirname(os.path.abspath(__file__)),
                                    which=which)
            cache = os.path.join(scratch, which)
            env = dict(os.environ, NUMBA_CACHE_DIR=cache, QUAD_CBF_JIT='1',
                       PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
            procs[which] = subprocess.Popen([sys.executable, '-c', code], env=env, text=True,
                                            stdin=subprocess.PIPE, stdout=subprocess.PIPE)

        def reply(which, tag):
            for line in procs[which].stdout:
                if line.startswith(tag + ' '):
                    return json.loads(line[len(tag) + 1:])
            raise RuntimeError(f'{which}: the step process ended early')

        def ask(which, cmd):
            procs[which].stdin.write(cmd + '\n')
            procs[which].stdin.flush()
            return reply(which, 'RESULT')

        try:
            t0 = time.perf_counter()
            for which in STEP_SOLVERS:
                out[which] = reply(which, 'READY')
            log(f'  step processes ready, {time.perf_counter() - t0:.0f} s')
            rounds = {w: [] for w in STEP_SOLVERS}
            for _ in range(SPIRAL_REPEATS):
                for which in STEP_SOLVERS:
                    rounds[which].append(ask(which, 'spiral'))
            for which in STEP_SOLVERS:
                r = rounds[which]
                out[which].update(
                    spiral_steps=r[0]['steps'], spiral_active_steps=r[0]['active'],
                    spiral_median_us=min(v['median_us'] for v in r),
                    spiral_p99_us=min(v['p99_us'] for v in r),
                    spiral_active_median_us=min(v['active_median_us'] for v in r),
                    spiral_repeats_median_us=[v['median_us'] for v in r],
                    spiral_repeats_p99_us=[v['p99_us'] for v in r])
                d = ask(which, f'draws {n_draws} {seed}')
                out[which].update({k: d[k] for k in ('steps', 'fallback', 'rescued',
                                                     'relaxed')},
                                  draws_median_us=d['median_us'], draws_p99_us=d['p99_us'])
                log(f'  {which}: spiral and draws done')
        except (RuntimeError, ValueError, OSError) as exc:
            for which in STEP_SOLVERS:
                out.setdefault(which, {})['error'] = repr(exc)
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    proc.stdin.close()
                    proc.wait(timeout=120)
    return out


# -- a stream of the filter's QPs, checked as it goes (test_qp_corpus.py) ----

#: rows a QP of the filter has at most (11 + 20 rotor rows + 3 + the gate)
MAX_ROWS = 40
#: one QP and the dense answer as one row of floats: p, q, m, status, x, the
#: active set, its size, then A (MAX_ROWS x 6), lo and hi (MAX_ROWS each)
C_P, C_Q, C_M, C_ST, C_X, C_ACT, C_NACT, C_A = 0, 6, 12, 13, 14, 20, 26, 27
C_LO = C_A + 6 * MAX_ROWS
C_HI = C_LO + MAX_ROWS
ROW = C_HI + MAX_ROWS
#: the dense answer lies within this of DAQP's, relative to 1 + max|x_daqp|:
#: DAQP meets rows to its primal_tol 1e-6 only, and a slack sigma enters its
#: rows times k_s = 1e-4, so DAQP's sigma may be off by 1e-6 / k_s = 1e-2
DEV_RTOL = 1.0e-2


def solve_and_keep(solve, p, q, a, lo, hi, hint, x, buf, k):
    """
    Solve with ``solve`` hinted by ``hint`` ([n, codes...]); keep QP and answer in ``buf[k]``.

    Compiled with numba (one call per QP from the backend). Updates the
    hint to the new active set when SOLVED; returns (status, iterations).
    """
    m = lo.shape[0]
    act = np.zeros(6, dtype=np.int64)
    h = np.zeros(6, dtype=np.int64)
    n_hint = hint[0]
    for i in range(n_hint):
        h[i] = hint[1 + i]
    st, it, na = solve(p, q, a, lo, hi, m, 500, x, h, n_hint, act)
    row = buf[k]
    for i in range(6):
        row[C_P + i] = p[i]
        row[C_Q + i] = q[i]
        row[C_X + i] = x[i] if st == 0 else np.nan
        row[C_ACT + i] = act[i]
    row[C_M] = m
    row[C_ST] = st
    row[C_NACT] = na if st == 0 else 0
    for i in range(m):
        for j in range(6):
            row[C_A + 6 * i + j] = a[i, j]
        row[C_LO + i] = lo[i]
        row[C_HI + i] = hi[i]
    if st == 0:
        hint[0] = na
        for i in range(na):
            hint[1 + i] = act[i]
    return st, it


def _check_rows(buf, n, out):
    """Per kept QP: DAQP's status, the dense answer's KKT residuals, its distance to DAQP's."""
    xd = np.empty(6)
    actd = np.zeros(6, dtype=np.int64)
    act = np.zeros(6, dtype=np.int64)
    for k in range(n):
        row = buf[k]
        m = int(row[C_M])
        p = row[C_P:C_P + 6]
        q = row[C_Q:C_Q + 6]
        a = row[C_A:C_A + 6 * m].reshape((m, 6))
        lo = row[C_LO:C_LO + m]
        hi = row[C_HI:C_HI + m]
        sd, _, _ = _daqp_jit(p, q, a, lo, hi, m, 500, xd, actd, 0, actd)
        out[k, 0] = sd
        if sd != 0:
            for i in range(6):
                xd[i] = np.nan
        if row[C_ST] != 0.0:
            continue
        x = row[C_X:C_X + 6]
        for i in range(6):
            act[i] = int(row[C_ACT + i])
        r = _certify_jit(p, q, a, lo, hi, m, x, act, int(row[C_NACT]), xd)
        for j in range(4):
            out[k, 1 + j] = r[j]
        if sd == 0:
            dev = 0.0
            big = 0.0
            for i in range(6):
                dev = max(dev, abs(x[i] - xd[i]))
                big = max(big, abs(xd[i]))
            out[k, 5] = dev / (1.0 + big)


_JIT = {}
_daqp_jit = _certify_jit = None


def _jitted():
    """
    Return the compiled (keep, check), once per process.

    ``check`` (DAQP and the certificate, this file's code) is cached by
    numba; ``keep`` calls the package's compiled qp_solve and is compiled
    here, never cached, so that it always runs this checkout's solver.
    """
    global _daqp_jit, _certify_jit
    if not _JIT:
        import numba
        from quad_cbf_ros.core.filter import kernel
        dense = kernel.kernels().qp_solve
        keep = numba.njit(solve_and_keep)
        _daqp_jit = numba.njit(cache=True)(daqp_qp_solve)
        _certify_jit = numba.njit(cache=True)(certify)

        @numba.njit
        def keep_dense(p, q, a, lo, hi, hint, x, buf, k):
            return keep(dense, p, q, a, lo, hi, hint, x, buf, k)

        _JIT['keep'] = keep_dense
        _JIT['check'] = numba.njit(cache=True)(_check_rows)
    return _JIT['keep'], _JIT['check']


class CheckedStore:
    """
    The QPs of a stream with the dense answers, checked a chunk at a time.

    :meth:`flush` solves the kept QPs with DAQP (:func:`daqp_qp_solve`,
    compiled) and certifies the dense answers (:func:`certify`); the
    figures accumulate in :attr:`summary` (see :func:`fold`).
    """

    def __init__(self, chunk=10000):
        """Allocate a buffer of ``chunk`` QPs."""
        self.chunk = chunk
        self.buf = np.zeros((chunk, ROW))
        self.n = 0
        self.total = 0
        self.summary = {'qps': 0, 'dense': {}, 'daqp': {}, 'pairs': {}, 'worst': {},
                        'bad': 0, 'examples': []}
        self.keep, self._check = _jitted()
        self.seconds_checking = 0.0

    def flush(self):
        """Check the kept QPs; fold their figures into the summary."""
        n = self.n
        if n == 0:
            return
        t0 = time.perf_counter()
        out = np.full((n, 6), np.nan)
        self._check(self.buf, n, out)
        fold(self.summary, self.buf[:n], out)
        self.n = 0
        self.seconds_checking += time.perf_counter() - t0


def fold(summary, rows, out):
    """
    Accumulate one chunk's figures into ``summary``.

    Counts of the dense and DAQP outcomes and of their pairs, the worst
    stationarity, dual, primal, undercut (:func:`certify`) and distance to
    DAQP's answer, and the QPs that break the property (``bad``; the first
    five kept whole in ``examples``): a dense outcome other than SOLVED or
    INFEASIBLE, INFEASIBLE where DAQP does not say so, or a solved one beyond
    STATIONARITY_RTOL, DUAL_RTOL, FEASIBLE_RTOL, UNDERCUT_RTOL or DEV_RTOL.
    """
    st = rows[:, C_ST].astype(np.int64)
    sd = out[:, 0].astype(np.int64)
    summary['qps'] += len(st)
    for key, vals in (('dense', st), ('daqp', sd)):
        for code, cnt in zip(*np.unique(vals, return_counts=True)):
            summary[key][int(code)] = summary[key].get(int(code), 0) + int(cnt)
    pairs, counts = np.unique(np.stack([st, sd], 1), axis=0, return_counts=True)
    for (a_, b_), cnt in zip(pairs, counts):
        key = f'{int(a_)},{int(b_)}'
        summary['pairs'][key] = summary['pairs'].get(key, 0) + int(cnt)
    solved = st == 0
    names = ('stationarity', 'dual', 'primal', 'undercut', 'dev_from_daqp')
    for j, name in enumerate(names, start=1):
        col = out[solved, j]
        col = col[~np.isnan(col)]
        if len(col) == 0:
            continue
        worst = float(col.min() if name == 'dual' else col.max())
        old = summary['worst'].get(name)
        if old is None or (worst < old if name == 'dual' else worst > old):
            summary['worst'][name] = worst
    fig = np.nan_to_num(out[:, 1:6])
    bad = (st > 1) | ((st == 1) & (sd != 1)) | (solved & (
        (fig[:, 0] > STATIONARITY_RTOL) | (fig[:, 1] < -DUAL_RTOL)
        | (fig[:, 2] > FEASIBLE_RTOL) | (fig[:, 3] > UNDERCUT_RTOL)
        | (fig[:, 4] > DEV_RTOL)))
    for k in np.nonzero(bad)[0][:max(0, 5 - len(summary['examples']))]:
        m = int(rows[k, C_M])
        summary['examples'].append({
            'dense': int(st[k]), 'daqp': int(sd[k]), 'figures': out[k, 1:6].tolist(),
            'p': rows[k, C_P:C_P + 6].tolist(), 'q': rows[k, C_Q:C_Q + 6].tolist(),
            'a': rows[k, C_A:C_A + 6 * m].reshape(m, 6).tolist(),
            'lo': rows[k, C_LO:C_LO + m].tolist(), 'hi': rows[k, C_HI:C_HI + m].tolist()})
    summary['bad'] += int(bad.sum())


class _Solution:
    """A QPSolution's fields, reused from solve to solve (the step copies x)."""

    __slots__ = ('status', 'x', 'iterations', 'solve_time_s', 'message')


class StreamBackend:
    """
    A QP backend: the compiled dense solver, hinted as the compiled step hints it.

    Every QP and the solver's outcome go to a :class:`CheckedStore`; the
    step gets the dense answer, so the filter runs as the default one does.
    One solve per QP, hinted by the last active set, never retried.
    """

    name = 'dense-checked'

    def __init__(self, store):
        """Keep every QP in ``store``."""
        self.store = store
        self._hint = np.zeros(7, dtype=np.int64)
        self._x = np.empty(6)
        self._sol = _Solution()
        self._sol.solve_time_s = 0.0

    def solve(self, p, q, a, lower, upper):
        """Solve once, hinted by the last active set, and keep QP and answer."""
        store = self.store
        st, iters = store.keep(p, q, a, lower, upper, self._hint, self._x, store.buf,
                               store.n)
        store.n += 1
        store.total += 1
        if store.n == store.chunk:
            store.flush()
        sol = self._sol
        sol.iterations = iters
        if st == 0:
            sol.status, sol.x, sol.message = qpmod.QPStatus.SOLVED, self._x, 'solved'
        else:
            sol.status = qpmod.QPStatus.INFEASIBLE if st == 1 else qpmod.QPStatus.ERROR
            sol.x, sol.message = None, f'dense status {st}'
        return sol


def stream_filter(cfg, store):
    """Return a SafetyFilter on cfg whose every QP goes to a StreamBackend."""
    backend = StreamBackend(store)
    if 'backend' in inspect.signature(SafetyFilter).parameters:
        return SafetyFilter(cfg, backend=backend)
    f = SafetyFilter(replace(cfg, solver='daqp'))
    f._qp = backend
    return f


def test_box_draw(rng):
    """Return (x, u0) in test/strategies.py's ranges (numpy draws, not hypothesis)."""
    lo = np.array(TEST_BOX.min_m) + 0.02
    hi = np.array(TEST_BOX.max_m) - 0.02
    while True:
        quat = rng.uniform(-1.0, 1.0, 4)
        if np.linalg.norm(quat) > 0.1:
            break
    x = np.concatenate((rng.uniform(lo, hi), rng.uniform(-1.5, 1.5, 3),
                        quat / np.linalg.norm(quat), rng.uniform(-4.0, 4.0, 3)))
    u0 = np.array([rng.uniform(-5.0, 45.0), *rng.uniform(-6.0, 6.0, 2),
                   rng.uniform(-0.05, 0.05)])
    return x, u0


def check_stream(n_qps, seed, chunk=10000, recovery='least_violation'):
    """
    Step the filter until ``n_qps`` of its QPs are solved and checked; return the summary.

    Deterministic in ``seed`` (an int or a list of ints): the three frames
    of the property tests on the rotor set and the input box (200 draws
    each, persistent filters), then falsify-style set-ups (60 draws, 1 s
    flown), round after round.
    """
    store = CheckedStore(chunk)
    rng = np.random.default_rng(seed)
    x_pos, x_dirs = quad_layout('x', 0.4)
    frames = (IF750A, replace(IF750A, rotor_positions_m=x_pos, rotor_directions=x_dirs),
              replace(IF750A, **ASYMMETRIC))
    t0 = time.perf_counter()
    filters = [stream_filter(FilterConfig(box=TEST_BOX, vehicle=veh, input_model=im,
                                          recovery=recovery), store)
               for veh in frames for im in ('rotors', 'box')]
    while store.total < n_qps:
        for f in filters:
            for _ in range(200):
                f.step(*test_box_draw(rng))
        for _ in range(10):
            if store.total >= n_qps:
                break
            cfg = draw_config(rng)
            if recovery is not None:
                cfg = replace(cfg, recovery=recovery)
            try:
                SafetyFilter(replace(cfg, solver='daqp'))
            except ValueError:          # a flip gate these rotors cannot spin up for
                cfg = replace(cfg, flip_guard_tilt_deg=None)
            obs = cfg.disturbance_observer
            f = stream_filter(cfg, store)
            for k in range(60):
                f.step(draw_state(rng, cfg.box), draw_nominal(rng, cfg.vehicle),
                       t_s=0.005 * k if obs else None)
            f = stream_filter(cfg, store)
            x = draw_state(rng, cfg.box)
            u0 = draw_nominal(rng, cfg.vehicle)
            for k in range(200):
                if rng.random() < 0.05:
                    u0 = draw_nominal(rng, cfg.vehicle)
                cmd = f.step(x, u0, t_s=0.005 * k if obs else None).command
                x = rk4_hold_fast(x, cmd, 0.001, 5, cfg.vehicle)
                if not np.all(np.isfinite(x)) or np.abs(x[0:6]).max() > 1e3:
                    break
    store.flush()
    out = store.summary
    out['seconds'] = time.perf_counter() - t0
    out['seconds_checking'] = store.seconds_checking
    return out


# -- the report ---------------------------------------------------------------

def print_table(rows, steps, n_feasible, n_qps, out=sys.stdout):
    """Print the QP-level and the step-level table."""
    w = out.write
    w(f'\n{n_qps} QPs of the filter, {n_feasible} feasible, '
      f'{n_qps - n_feasible} infeasible\n\n')
    w(f'{"solver":10s} {"median":>7s} {"p99":>7s} {"mean":>7s} {"solved":>8s} '
      f'{"fail":>6s} {"fail":>6s} {"wrong":>6s} {"max viol":>9s}\n')
    w(f'{"":10s} {"us":>7s} {"us":>7s} {"us":>7s} {"":>8s} {"1st":>6s} {"final":>6s}\n')
    for name, r in rows.items():
        w(f'{name:10s} {r["median_us"]:7.2f} {r["p99_us"]:7.2f} {r["mean_us"]:7.2f} '
          f'{r["solved"]:8d} {r["first_try_failures"]:6d} {r["failures"]:6d} '
          f'{r["wrong"]:6d} {r["max_primal_rel"]:9.1e}\n')
    w('\nfail 1st: not solved on a feasible QP on the first (hinted) try; fail final: '
      "after the\nstep's unhinted retry (dense-old), or solved on an infeasible QP: "
      'what the step hands to\nthe rescue; wrong: a solved answer off the optimum '
      '(see summarise); max viol: the largest\nrow violation of a solved answer, '
      'relative to 1 + |bound| + sum |a_k x_k|\n\n')
    w(f'{"step":10s} {"spiral":>8s} {"spiral":>8s} {"draws":>8s} {"draws":>8s} '
      f'{"steps":>7s} {"fallback":>9s} {"rescued":>8s} {"relaxed":>8s}\n')
    w(f'{"":10s} {"med us":>8s} {"p99 us":>8s} {"med us":>8s} {"p99 us":>8s}   '
      f'(spiral: best of {SPIRAL_REPEATS})\n')
    for name, r in steps.items():
        if 'error' in r:
            w(f'{name:10s} error: {r["error"].splitlines()[-1] if r["error"] else "?"}\n')
            continue
        w(f'{name:10s} {r["spiral_median_us"]:8.1f} {r["spiral_p99_us"]:8.1f} '
          f'{r["draws_median_us"]:8.1f} {r["draws_p99_us"]:8.1f} {r["steps"]:7d} '
          f'{r["fallback"]:9d} {r["rescued"]:8d} {r["relaxed"]:8d}\n')


def _machine():
    import numba
    repo = os.environ.get('QP_BENCH_GIT', ROOT)
    commit = subprocess.run(['git', '-C', repo, 'rev-parse', 'HEAD'], capture_output=True,
                            text=True).stdout.strip()
    dirty = subprocess.run(['git', '-C', repo, 'status', '--porcelain'], capture_output=True,
                           text=True).stdout.split('\n')
    return {'python': platform.python_version(), 'machine': platform.machine(),
            'cpus': os.cpu_count(), 'numpy': np.__version__, 'numba': numba.__version__,
            'daqp': DAQP_VERSION if _DAQP_LIB is not None else None, 'commit': commit,
            'modified': [ln[3:] for ln in dirty if ln.strip()]}


def main(argv=None):
    """Record (or load) the corpus, measure every solver, print, write JSON."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--qps', type=int, default=400000, help='QPs to record (at least)')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--corpus', help='.npz to load, or to save the recorded corpus to')
    ap.add_argument('--step-draws', type=int, default=600,
                    help='draws per configuration for the step figures (0: none)')
    ap.add_argument('--json', help='write the figures here')
    args = ap.parse_args(argv)
    if _DAQP_LIB is None:
        raise SystemExit(f'daqp {DAQP_VERSION} is needed')
    t0 = time.perf_counter()
    if args.corpus and os.path.exists(args.corpus):
        c = load(args.corpus)
        print(f'corpus: {args.corpus}, {len(c["m"])} QPs')
    else:
        c = record_corpus(args.qps, args.seed).arrays()
        if args.corpus:
            save(c, args.corpus)
    print(f'measuring {len(c["m"])} QPs')
    out = measure_qps(c)
    feasible, margin = assess(c, out)
    rows = summarise(c, out, feasible)
    steps = measure_steps(args.step_draws, args.seed) if args.step_draws else {}
    print_table(rows, steps, int(feasible.sum()), len(c['m']))
    by_src = {SOURCES[s]: int((c['src'] == s).sum()) for s in range(len(SOURCES))}
    doc = {'command': ' '.join(['python3', 'bench/qp_solvers.py'] + (argv or sys.argv[1:])),
           'machine': _machine(), 'qps': len(c['m']), 'by_source': by_src,
           'feasible': int(feasible.sum()), 'solvers': rows, 'steps': steps,
           'elapsed_s': time.perf_counter() - t0}
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as fh:
            json.dump(doc, fh, indent=1)
    return doc


if __name__ == '__main__':
    main()
