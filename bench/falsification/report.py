"""A campaign's summary, its printing and saving; a replayed trial's diagnosis."""

import json
import os
import sys
import time

import numpy as np
from quad_cbf_ros.core.filter.barriers import FACES

from .fence import FENCE_KIND, STARTUP_S
from .nominals import FENCE_NOMINALS, NOMINAL_KINDS
from .oracle import STATUSES as LIMIT_STATUSES
from .pair import PAIR_KIND
from .trial import CONTROL_RATE_HZ, FEASIBLE_MARGIN_M, SUBSTEPS, VIOLATION_THRESHOLD_M

#: summary fields that say where and how fast a campaign ran, not what it
#: found: a Dask campaign's summary equals the local one's without them
RUN_FIELDS = ('elapsed_s', 'workers', 'engine')
#: per-trial record fields that are wall-clock times (the rest is a function
#: of the trial's seed, duration, solver and kind)
RECORD_TIMING_FIELDS = ('wall_s', 'max_step_time_s', 'limit_solve_s')


def summarize(records, seed, workers, elapsed_s, duration_s, solver,
              engine=None):
    """
    Return the campaign summary (a JSON-able dict) of the records.

    ``workers``, ``elapsed_s`` and ``engine`` (what ran the trials, a dict)
    are recorded as given: they are the :data:`RUN_FIELDS`.

    The physical limits (:mod:`.oracle`, in the records of the trials
    outside): 'limit_trials' (how many were computed), 'avoidable_trials'
    and their seeds (the filter outside by more than
    :data:`VIOLATION_THRESHOLD_M` where an optimal flight stayed within it),
    'max_excess_m' (the largest known excess of the filter over the limit;
    None when no limit is known), 'unknown_limits' and their seeds (solves
    that failed: neither avoidable nor not).
    """
    viol = [r for r in records if r['max_violation_m'] > VIOLATION_THRESHOLD_M]
    viol_nr = [r for r in viol if not r['relaxed']]
    relaxed = [r for r in records if r['relaxed']]
    never = [r for r in records if not r['relaxed']]
    rej01 = sum(r['rejected_c01'] for r in records)
    rejlp = sum(r['rejected_lp'] for r in records)
    draws = rej01 + rejlp + len(records)
    kinds = {}
    fence = [r for r in records if r['kind'] == FENCE_KIND]
    groups = [(k, [r for r in records if r['kind'] == k])
              for k in NOMINAL_KINDS + ('hover', FENCE_KIND, PAIR_KIND)]
    groups += [(f'{FENCE_KIND}.{k}', [r for r in fence if r['fence_nominal'] == k])
               for k in FENCE_NOMINALS]
    for kind, rs in groups:
        if kind not in NOMINAL_KINDS and not rs:
            continue
        kinds[kind] = {
            'trials': len(rs),
            'relaxed_trials': sum(r['relaxed'] for r in rs),
            'violating_trials': sum(r['max_violation_m'] > VIOLATION_THRESHOLD_M
                                    for r in rs),
            'max_violation_m': max((r['max_violation_m'] for r in rs),
                                   default=0.0)}
    limits = [r for r in viol if r.get('limit_status') in LIMIT_STATUSES]
    known = [r for r in limits if r['limit_m'] is not None]
    avoidable = [r for r in known if r['limit_m'] <= VIOLATION_THRESHOLD_M]
    unknown = [r for r in limits if r['limit_m'] is None]
    out = {
        'trials': len(records),
        'seed': seed,
        'solver': solver,
        'vehicle_model': sorted({r['vehicle_model'] for r in records}),
        'nominal_kinds': sorted({r['kind'] for r in records}),
        'duration_s': duration_s if duration_s is not None else 'drawn 5..10 s',
        'control_rate_hz': CONTROL_RATE_HZ,
        'physics_rate_hz': CONTROL_RATE_HZ * SUBSTEPS,
        'violation_threshold_m': VIOLATION_THRESHOLD_M,
        'violating_trials': len(viol),
        'violating_seeds': [r['seed'] for r in viol],
        'violating_without_relaxation': len(viol_nr),
        'violating_without_relaxation_seeds': [r['seed'] for r in viol_nr],
        'relaxed_trials': len(relaxed),
        'relaxed_seeds': [r['seed'] for r in relaxed],
        'fallback_trials': sum(r['fallback_steps'] > 0 for r in records),
        'fallback_seeds': [r['seed'] for r in records if r['fallback_steps']],
        'lost_but_feasible_trials': sum(bool(r['lost_but_feasible_t_s'])
                                        for r in records),
        'lost_but_feasible_seeds': [r['seed'] for r in records
                                    if r['lost_but_feasible_t_s']],
        'guarantee_broken_trials': sum(not r['guarantee_every_step']
                                       for r in records),
        'max_violation_m': max((r['max_violation_m'] for r in records),
                               default=0.0),
        'max_violation_never_relaxed_m': max(
            (r['max_violation_m'] for r in never), default=0.0),
        'min_barrier_never_relaxed_m': min(
            (r['min_barrier_m'] for r in never), default=0.0),
        'max_tilt_deg': max((r['max_tilt_deg'] for r in records), default=0.0),
        'limit_trials': len(limits),
        'avoidable_trials': len(avoidable),
        'avoidable_seeds': [r['seed'] for r in avoidable],
        'max_excess_m': max((r['excess_m'] for r in known), default=None),
        'unknown_limits': len(unknown),
        'unknown_limit_seeds': [r['seed'] for r in unknown],
        'control_steps': sum(r['control_steps'] for r in records),
        'sampling': {
            'state_draws': draws,
            'accepted': len(records),
            'rejected_c0_c1': rej01,
            'rejected_lp': rejlp,
            'rejection_rate': (rej01 + rejlp) / draws if draws else 0.0,
        },
        'initial_states': _initial_stats(records),
        'by_kind': kinds,
        'elapsed_s': elapsed_s,
        'workers': workers,
        'engine': engine if engine is not None else {'kind': 'local'},
    }
    if fence:
        out['fence'] = _fence_stats(fence, viol)
    pairs = [r for r in records if r['kind'] == PAIR_KIND]
    if pairs:
        out['pair'] = _pair_stats(pairs)
    return out


def _pair_stats(pairs):
    """Return the summary's 'pair' part: the separation of two-vehicle trials."""
    close = [r for r in pairs if r['separation_violation_m'] > VIOLATION_THRESHOLD_M]
    close_nr = [r for r in close if not r['relaxed']]
    return {
        'trials': len(pairs),
        'separation_violating_trials': len(close),
        'separation_violating_seeds': [r['seed'] for r in close],
        'separation_violating_without_relaxation': len(close_nr),
        'separation_violating_without_relaxation_seeds': [r['seed'] for r in close_nr],
        'max_separation_violation_m': max(r['separation_violation_m'] for r in pairs),
        'chase_nominals': sum(n['kind'] == 'chase' for r in pairs for n in r['nominal']),
    }


def _fence_stats(fence, viol):
    """Return the summary's 'fence' part: what only fence trials have."""
    viol = [r for r in viol if r['kind'] == FENCE_KIND]
    return {
        'trials': len(fence),
        'startup_relaxed_only_trials': sum(r['startup_relaxed_only'] for r in fence),
        'relaxed_after_startup_trials': sum(r['relaxed_after_startup_steps'] > 0
                                            for r in fence),
        'outside_fence_trials': sum(r['fence_violation_m'] > VIOLATION_THRESHOLD_M
                                    for r in fence),
        'into_obstacle_trials': sum(
            r['obstacle_penetration_m'] > VIOLATION_THRESHOLD_M for r in fence),
        'max_fence_violation_m': max(r['fence_violation_m'] for r in fence),
        'max_obstacle_penetration_m': max(r['obstacle_penetration_m']
                                          for r in fence),
        'violating_startup_relaxed_only': sum(r['startup_relaxed_only']
                                              for r in viol),
        'obstacles': sum(len(r['obstacles']['spheres_m']) // 4
                         + len(r['obstacles']['cylinders_m']) // 3 for r in fence),
        'max_radius_m': max(r['radius_m'] for r in fence),
    }


def _initial_stats(records):
    """Return how aggressive the accepted initial states are."""
    if not records:
        return {}
    x0 = np.array([r['initial_state'] for r in records])
    tilt = np.degrees(np.arccos(np.clip(
        1.0 - 2.0 * (x0[:, 6] ** 2 + x0[:, 7] ** 2), -1.0, 1.0)))
    speed = np.linalg.norm(x0[:, 3:6], axis=1)
    rate = np.linalg.norm(x0[:, 10:13], axis=1)
    return {'max_tilt_deg': float(tilt.max()),
            'tilt_over_60_deg': int((tilt > 60.0).sum()),
            'tilt_over_90_deg': int((tilt > 90.0).sum()),
            'max_speed_mps': float(speed.max()),
            'median_speed_mps': float(np.median(speed)),
            'max_body_rate_rps': float(rate.max()),
            'body_rate_over_3_rps': int((rate > 3.0).sum())}


def print_summary(summary, out=None):
    """Print a short human summary of a campaign."""
    out = sys.stdout if out is None else out
    s = summary
    smp = s['sampling']
    engine = s.get('engine') or {}
    where = (f" on the Dask cluster at {engine['scheduler']}"
             if engine.get('kind') == 'dask' else '')
    lines = [
        f"{s['trials']} trials (seed {s['seed']}, solver {s['solver']}, "
        f"{s['workers']} workers{where}) in {s['elapsed_s']:.1f} s",
        f"  violating (> {s['violation_threshold_m'] * 1e3:g} mm outside): "
        f"{s['violating_trials']}, of which never relaxed: "
        f"{s['violating_without_relaxation']}",
        f"  relaxed trials: {s['relaxed_trials']}; with fallbacks: "
        f"{s['fallback_trials']}; guarantee lost at some step: "
        f"{s['guarantee_broken_trials']}",
        '  steps without guarantee where the LP found the rows feasible '
        f"(> {FEASIBLE_MARGIN_M:g} m): in {s['lost_but_feasible_trials']} trials",
        f"  max violation: {s['max_violation_m']:.4g} m overall, "
        f"{s['max_violation_never_relaxed_m']:.4g} m in never-relaxed trials",
        f"  max tilt {s['max_tilt_deg']:.1f} deg; safe-set sampling rejected "
        f"{smp['rejected_c0_c1'] + smp['rejected_lp']} of {smp['state_draws']}"
        f" draws ({100 * smp['rejection_rate']:.1f} %: {smp['rejected_c0_c1']}"
        f" by v0/v1, {smp['rejected_lp']} by the LP)",
    ]
    if s.get('fence'):
        f = s['fence']
        lines.append(
            f"  fence trials: outside the fence {f['outside_fence_trials']} (max "
            f"{f['max_fence_violation_m']:.3g} m), into an obstacle "
            f"{f['into_obstacle_trials']} (max {f['max_obstacle_penetration_m']:.3g}"
            f' m); relaxed only in the first {STARTUP_S:g} s: '
            f"{f['startup_relaxed_only_trials']}, relaxed later: "
            f"{f['relaxed_after_startup_trials']}")
    if s.get('pair'):
        p = s['pair']
        lines.append(
            '  pair trials: closer than the separation by > '
            f"{s['violation_threshold_m'] * 1e3:g} mm: {p['separation_violating_trials']}"
            f" (max {p['max_separation_violation_m']:.3g} m), of which never relaxed: "
            f"{p['separation_violating_without_relaxation']}; chasing nominals "
            f"{p['chase_nominals']} of {2 * p['trials']}")
    if s.get('limit_trials'):
        excess = s['max_excess_m']
        lines.append(
            f"  physical limits of the {s['limit_trials']} trials outside: "
            'avoidable (an optimal flight stayed within '
            f"{s['violation_threshold_m'] * 1e3:g} mm) {s['avoidable_trials']}, "
            f"unknown {s['unknown_limits']}, max excess over the limit "
            + ('unknown' if excess is None else f'{excess:.4g} m'))
    ini = s['initial_states']
    if ini:
        lines.append(f"  initial states: tilt up to {ini['max_tilt_deg']:.0f} deg "
                     f"({ini['tilt_over_90_deg']} beyond 90 deg), speed up to "
                     f"{ini['max_speed_mps']:.2f} m/s, body rates up to "
                     f"{ini['max_body_rate_rps']:.1f} rad/s "
                     f"({ini['body_rate_over_3_rps']} over 3 rad/s)")
    for kind, k in s['by_kind'].items():
        lines.append(f"    {kind:25s} {k['trials']:5d} trials, "
                     f"{k['relaxed_trials']:4d} relaxed, "
                     f"{k['violating_trials']:4d} violating, max "
                     f"{k['max_violation_m']:.3g} m")
    if s.get('avoidable_seeds'):
        lines.append('  avoidable, replay with --replay: '
                     + ' '.join(map(str, s['avoidable_seeds'])))
    if s['violating_without_relaxation_seeds']:
        lines.append('  violating without relaxation, replay with --replay: '
                     + ' '.join(map(str, s['violating_without_relaxation_seeds'])))
    print('\n'.join(lines), file=out)


def diagnose(record, out=None):
    """
    Print where a traced trial lost safety (see run_trial's trace).

    For each order k = 0..4: the first physics step, before the first step
    without the guarantee, at which v_k (m, with the held command) of some
    face went negative, and its value at the control step's sample instant.
    v_4 dipping between samples is expected (the condition is enforced at
    the samples only); v_0..v_3 going negative there is what breaks the
    argument.
    """
    out = sys.stdout if out is None else out
    rows = record['trace']
    lost = next((r for r in rows if r[3] in ('relaxed', 'fallback')), None)
    when = 'none' if lost is None else f't = {lost[1]:.3f} s ({lost[3]})'
    print(f'first control step without the guarantee: {when}', file=out)
    sample = {}
    first = [None] * 5
    for row in rows:
        t, t_k, k, status, slack, bar = row[:6]
        if status in ('relaxed', 'fallback'):
            break
        if t == t_k:
            sample[k] = bar
        for order in range(5):
            neg = np.flatnonzero(bar[:, order] < -1e-9)
            if first[order] is None and neg.size:
                first[order] = (row, int(neg[0]), sample[k])
    for order, hit in enumerate(first):
        if hit is None:
            print(f'  v{order}: stayed >= 0 before that', file=out)
            continue
        row, face, at_k = hit
        t, t_k, k, status, slack, bar, x, cmd, u0 = row
        print(f'  v{order}: first negative at t = {t:.4f} s on {FACES[face]}: '
              f'{bar[face, order]:.3e} m (control step {k} at {t_k:.3f} s, '
              f'{status}: {at_k[face, order]:.3e} m at the sample)', file=out)
        if order < 4:
            print(f'    state {np.array2string(x, precision=4)}\n'
                  f'    command {np.array2string(cmd, precision=4)} nominal '
                  f'{np.array2string(u0, precision=4)}', file=out)
    worst = min(rows, key=lambda r: r[5].min())
    print(f'smallest barrier overall: {worst[5].min():.4g} m at t = '
          f'{worst[0]:.4f} s (status {worst[3]})', file=out)


def print_record(record, out=None):
    """Print a record's fields but its trace, one ``key: JSON`` a line."""
    out = sys.stdout if out is None else out
    for key, val in record.items():
        if key != 'trace':
            print(f'{key}: {json.dumps(val)}', file=out)


class Progress:
    """
    Print a campaign's progress to stderr as trials finish.

    A line every 5 % of the trials, and at least every ``every_s`` seconds,
    with the rate and the estimated time left.
    """

    def __init__(self, every_s=30.0, out=None):
        """Print to ``out`` (default stderr), at least every ``every_s`` s."""
        self.every_s = every_s
        self.out = out
        self.t0 = time.perf_counter()
        self.last = self.t0

    def __call__(self, done, total):
        """Report that ``done`` of ``total`` trials have finished."""
        now = time.perf_counter()
        if (done % max(1, total // 20) and done != total
                and now - self.last < self.every_s):
            return
        self.last = now
        rate = done / max(now - self.t0, 1e-9)
        left = f', {(total - done) / rate:.0f} s left' if done < total else ''
        print(f'  {done}/{total} trials ({rate:.2f}/s{left})',
              file=self.out if self.out is not None else sys.stderr,
              flush=True)


def write_json(path, summary, records):
    """Write ``{'summary': ..., 'trials': records}`` to ``path`` (its directory made)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, 'w') as fh:
        json.dump({'summary': summary, 'trials': records}, fh, indent=1)
