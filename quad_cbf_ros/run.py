"""
``quad_cbf_run``: run a scenario end to end and write log, metrics, figures.

Exit codes: 0 success; 1 the run failed (a node or the simulator died, the
run stalled, a signal); 2 bad arguments or scenario; 3 the run completed but
a node died on the way (named on stderr and in metrics.json).

Examples::

    quad_cbf_run --scenario spiral --out out/spiral
    quad_cbf_run --config my_scenario.yaml --duration 10 --out out/mine

Writes into ``--out``: ``log.csv`` (one row per control step),
``metrics.json``, the paper's figures as PNG and, with ``--animate``,
``animation.gif``. A scenario with several vehicles (``two_vehicles``)
writes each vehicle's ``log.csv`` and figures into ``--out/<vehicle>/``,
and ``metrics.json`` (each vehicle's under ``vehicles``, the worst of
them and the separation at the top level), ``fleet_top_view.png`` and
``separation.png`` into ``--out``.
"""

import argparse
import json
import os
import sys
import time

BACKENDS = ('ros', 'offline')
#: written into the output directory by ``--animate``
ANIMATION_FILE = 'animation.gif'


def build_parser():
    """Return the argparse parser of quad_cbf_run."""
    from .core.scenarios.scenario import BUILTIN_SCENARIOS
    p = argparse.ArgumentParser(
        prog='quad_cbf_run',
        description='Run a quadrotor CBF scenario and write log.csv, '
                    'metrics.json and figures.')
    src = p.add_mutually_exclusive_group()
    src.add_argument('--scenario', default=None,
                     help='built-in scenario: ' + ', '.join(BUILTIN_SCENARIOS)
                          + ' (default: spiral)')
    src.add_argument('--config', default=None, metavar='FILE',
                     help='scenario YAML file')
    p.add_argument('--backend', choices=BACKENDS, default=BACKENDS[0],
                   help='ros (default): quad_sim (PyBullet, lockstep), the '
                        'nominal node and cbf_filter as separate processes; '
                        'offline: ROS-free RK4 simulation in this process')
    rec = p.add_mutually_exclusive_group()
    rec.add_argument('--record', nargs='+', metavar='TOPIC', default=None,
                     help='topics to record into DIR/bag (ROS backend; default: '
                          'odom wrench_nominal wrench_safe cbf_status '
                          '/diagnostics /clock safe_box_markers; also '
                          'cbf_status_marker)')
    rec.add_argument('--no-record', action='store_true',
                     help='do not record a bag')
    p.add_argument('--namespace', default='',
                   help='run the graph in this ROS namespace (ROS backend)')
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help="simulated seconds (default: the scenario's)")
    p.add_argument('--control-rate', type=float, default=None, metavar='HZ',
                   help="control rate in Hz (default: the scenario's)")
    p.add_argument('--out', default=None, metavar='DIR',
                   help='output directory (default: out/<scenario name>)')
    p.add_argument('--no-plots', action='store_true',
                   help='skip the figures')
    p.add_argument('--animate', action='store_true',
                   help='also write DIR/animation.gif: the vehicle (arms, rotors, z_B) '
                        'in the box, from the log, 10 frames per simulated second')
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    return p


class ProgressBar:
    """A progress bar on stderr, in simulated time."""

    def __init__(self, label, enabled=True, stream=None):
        """Show progress for ``label`` unless disabled."""
        self.label = label
        self.enabled = enabled
        self.stream = stream or sys.stderr
        self._tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self._last_decile = -1
        self._t0 = time.perf_counter()

    def __call__(self, sim_s, total_s):
        """Update to ``sim_s`` of ``total_s`` simulated seconds."""
        if not self.enabled or total_s <= 0:
            return
        frac = min(1.0, sim_s / total_s)
        wall = time.perf_counter() - self._t0
        text = (f'{self.label}: [{"#" * int(frac * 30):<30}] '
                f'{sim_s:6.1f}/{total_s:.1f} s sim, {wall:5.1f} s wall')
        if self._tty:
            self.stream.write('\r' + text)
            if frac >= 1.0:
                self.stream.write('\n')
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile:
                self._last_decile = decile
                self.stream.write(text + '\n')
                self.stream.flush()


def write_outputs(log, scenario, out_dir, wall_time_s, plots=True, extra=None):
    """Write log.csv, metrics.json and figures; return the metrics dict."""
    from .core.scenarios.metrics import compute_metrics
    os.makedirs(out_dir, exist_ok=True)
    log.write_csv(os.path.join(out_dir, 'log.csv'))
    metrics = compute_metrics(log, scenario.filter_config.box,
                              1.0 / scenario.control_rate_hz, wall_time_s,
                              safe_set=scenario.safe_set(),
                              ground_z_m=scenario.plant.ground_z_m,
                              land_at_s=scenario.land_at_s)
    metrics['scenario'] = scenario.name
    if extra:
        metrics.update(extra)
    with open(os.path.join(out_dir, 'metrics.json'), 'w',
              encoding='utf-8') as fh:
        json.dump(metrics, fh, indent=2, sort_keys=True)
        fh.write('\n')
    if plots and len(log):
        from .plots import write_figures
        veh = scenario.vehicle
        write_figures(log, scenario.filter_config.box, out_dir, scenario.name,
                      limits=(veh.u_min, veh.u_max), rotors=veh,
                      safe_set=scenario.safe_set())
    return metrics


def write_fleet_outputs(logs, scenario, out_dir, wall_time_s, plots=True, extra=None):
    """
    Write a multi-vehicle run's logs, metrics and figures; return the metrics.

    ``logs``: {vehicle name: RunLog}; see the module docstring for the
    layout.
    """
    from .core.scenarios.metrics import compute_metrics, fleet_metrics
    os.makedirs(out_dir, exist_ok=True)
    dt = 1.0 / scenario.control_rate_hz
    safe_set = scenario.safe_set()
    per = {}
    for name, log in logs.items():
        vdir = os.path.join(out_dir, name)
        os.makedirs(vdir, exist_ok=True)
        log.write_csv(os.path.join(vdir, 'log.csv'))
        per[name] = compute_metrics(log, scenario.filter_config.box, dt, wall_time_s,
                                    safe_set=safe_set,
                                    ground_z_m=scenario.plant.ground_z_m)
    metrics = fleet_metrics(per, logs, scenario.separation_m, dt, wall_time_s)
    metrics['scenario'] = scenario.name
    metrics['vehicle_model'] = scenario.actuator
    if extra:
        metrics.update(extra)
    with open(os.path.join(out_dir, 'metrics.json'), 'w', encoding='utf-8') as fh:
        json.dump(metrics, fh, indent=2, sort_keys=True)
        fh.write('\n')
    if plots and logs and all(len(lg) for lg in logs.values()):
        from .plots import write_figures, write_fleet_figures
        veh = scenario.vehicle
        for name, log in logs.items():
            write_figures(log, scenario.filter_config.box, os.path.join(out_dir, name),
                          f'{scenario.name} {name}', limits=(veh.u_min, veh.u_max),
                          rotors=veh, safe_set=safe_set)
        write_fleet_figures(logs, safe_set, scenario.separation_m, out_dir, scenario.name)
    return metrics


def summary_line(metrics):
    """One human line of the key metrics."""
    first = metrics.get('first_active_s')
    first = 'never' if first is None else f'{first:.2f} s'
    return (f"{metrics['scenario']} [{metrics.get('backend')}]: max violation "
            f"{metrics['max_violation_m'] * 1e3:.3f} mm, min margin "
            f"{metrics['min_margin_m'] * 1e3:.1f} mm, first active {first}, "
            f"relaxed {metrics['relaxed_steps']}, fallback "
            f"{metrics['fallback_steps']}, rolls {metrics['rolls']}, "
            f"max tilt {metrics['max_tilt_deg']:.1f} deg, RTF "
            f"{metrics['real_time_factor']:.1f}"
            + ('' if metrics.get('min_separation_m') is None else
               f", min separation {metrics['min_separation_m']:.3f} m "
               f"(D {metrics['separation_m']:g} m) at "
               f"{metrics['closest_approach_s']:.2f} s"))


def main(argv=None):
    """Entry point of quad_cbf_run; returns the process exit code."""
    args = build_parser().parse_args(argv)
    from .core.scenarios.scenario import load_scenario
    try:
        scenario = load_scenario(args.config or args.scenario or 'spiral')
        scenario = scenario.with_overrides(args.duration, args.control_rate)
    except ValueError as exc:
        print(f'quad_cbf_run: {exc}', file=sys.stderr)
        return 2
    out = args.out or os.path.join('out', scenario.name)
    os.makedirs(out, exist_ok=True)
    bar = ProgressBar(f'{scenario.name} ({args.backend})', enabled=not args.quiet)
    code = 0
    if args.backend == 'offline':
        from .core.scenarios.simulation import timed_run_offline
        log, wall = timed_run_offline(scenario, progress=bar)
        extra = {}
    else:
        from .orchestrator import DEFAULT_RECORD, run_ros, RunDegraded, RunFailed
        record = () if args.no_record else (args.record or DEFAULT_RECORD)
        try:
            log, wall, extra = run_ros(
                scenario, out, record=record, namespace=args.namespace,
                progress=bar,
                on_event=lambda text: print(f'\nquad_cbf_run: {text}', file=sys.stderr))
        except RunFailed as exc:
            print(f'\nquad_cbf_run: {exc}', file=sys.stderr)
            log, wall, extra = exc.log, exc.wall, dict(exc.extra, failure=str(exc))
            code = 3 if isinstance(exc, RunDegraded) else 1
    extra['backend'] = args.backend
    if scenario.vehicles:
        metrics = write_fleet_outputs(log, scenario, out, wall,
                                      plots=not args.no_plots and code == 0, extra=extra)
        if metrics['steps']:
            print(summary_line(metrics))
        print(f'wrote {out}')
        return code
    metrics = write_outputs(log, scenario, out, wall, plots=not args.no_plots and code == 0,
                            extra=extra)
    if args.animate and code == 0 and len(log):
        from .animation import write_animation
        gif = os.path.join(out, ANIMATION_FILE)
        frames = write_animation(log, scenario.filter_config.box, gif,
                                 title=f'{scenario.name} ({args.backend}): the vehicle '
                                       'in the safe box')
        print(f'wrote {gif} ({frames} frames)')
    if len(log):
        print(summary_line(metrics))
    print(f'wrote {out}')
    return code


if __name__ == '__main__':
    sys.exit(main())
