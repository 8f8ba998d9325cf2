"""
The dense QP solver on a million of the filter's own QPs, against DAQP.

The filter is stepped (two worker processes, each from its own seed) over
the property tests' draws on the three frames of test_rotor_filter.py
(rotor set and input box) and over falsify-style set-ups: random
vehicles on '+', 'x' and asymmetric rotor frames, random options (rate
barrier, flip gate, observer, input model), states near a face, tilted
up to upside down, fast, stepped on draws and flown closed-loop
(``bench/qp_solvers.py``: :func:`check_stream`). Every QP the step
assembles goes to a backend that solves it once with the package's
compiled ``qp_solve``, hinted by the last active set as the compiled step
hints it, never retried, and keeps it; each QP is then solved by DAQP
(its C solver, as the filter's DaqpBackend calls it) and the dense answer
certified. The property, on every QP:

* the dense solver ends SOLVED or INFEASIBLE, on the first (hinted) try:
  no retry, no rescue; INFEASIBLE only where DAQP says infeasible too;
* a SOLVED answer is a KKT point: rows met to 1e-9 of ``1 + |bound| +
  sum |a_k x_k|``, the gradient a combination of the active normals to
  1e-8 of its size, the inequalities' multipliers >= 0 (to 1e-12);
* where DAQP solves too, the dense answer is DAQP's optimum: within 1e-2
  of it relative to ``1 + max|x|`` (DAQP meets rows only to its primal_tol
  1e-6, which a slack, entering its rows times k_s = 1e-4, turns into
  1e-2), and DAQP's cost undercuts it by no more than DAQP's own violations
  of the active rows, weighted by the multipliers (to 1e-9 of the size of
  the terms: by convexity no point can do better).

Where DAQP reports infeasible (or cycles) on a QP the dense solver solves,
the dense answer meets every row to 1e-9 (so DAQP is wrong there) and is a
KKT point; such QPs are counted, not failed.
"""

from concurrent.futures import ProcessPoolExecutor
import multiprocessing
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, 'bench')
if BENCH not in sys.path:
    sys.path.insert(0, BENCH)

#: QPs checked, at least, and the seed; each worker streams its share
N_QPS = 1_000_000
SEED = 20261219
WORKERS = 2


def _stream(args):
    import qp_solvers
    n, seed = args
    return qp_solvers.check_stream(n, seed)


@pytest.mark.slow
def test_a_million_of_the_filters_qps_are_solved_as_daqp_solves_them():
    pytest.importorskip('numba')
    pytest.importorskip('daqp')
    import qp_solvers
    if qp_solvers._DAQP_LIB is None:
        pytest.skip(f'daqp {qp_solvers.DAQP_VERSION} is not installed')
    share = -(-N_QPS // WORKERS)
    jobs = [(share, [SEED, i]) for i in range(WORKERS)]
    ctx = multiprocessing.get_context('spawn')
    with ProcessPoolExecutor(WORKERS, mp_context=ctx) as pool:
        parts = list(pool.map(_stream, jobs))
    total = sum(p['qps'] for p in parts)
    bad = sum(p['bad'] for p in parts)
    pairs = {}
    worst = {}
    for p in parts:
        for key, cnt in p['pairs'].items():
            pairs[key] = pairs.get(key, 0) + cnt
        for key, val in p['worst'].items():
            worst[key] = val if key not in worst else (
                min(worst[key], val) if key == 'dual' else max(worst[key], val))
    examples = [e for p in parts for e in p['examples']]
    report = (f'{total} QPs; (dense, daqp) outcomes {pairs}; worst {worst}; '
              f'{bad} break the property, e.g. {examples[:1]}')
    assert total >= N_QPS, report
    assert bad == 0, report
    # dense outcomes are only SOLVED (0) and INFEASIBLE (1), INFEASIBLE only
    # where DAQP says infeasible too (1, 1)
    assert set(pairs) <= {'0,0', '0,1', '0,2', '0,3', '1,1'}, report
    assert worst['primal'] <= qp_solvers.FEASIBLE_RTOL, report
    assert worst['stationarity'] <= qp_solvers.STATIONARITY_RTOL, report
    assert worst['dual'] >= -qp_solvers.DUAL_RTOL, report
    assert worst['undercut'] <= qp_solvers.UNDERCUT_RTOL, report
    assert worst['dev_from_daqp'] <= qp_solvers.DEV_RTOL, report
    # the property is not empty: DAQP solves most, the dense solver all of those
    assert pairs.get('0,0', 0) >= 0.9 * total, report
