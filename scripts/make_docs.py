"""
Reproduce the paper's simulations and write docs/results.md with figures.

Runs the four scenarios through the ROS graph (PyBullet, lockstep) and on
the offline (RK4) backend: ``spiral_paper`` and ``barrel_roll_paper``, the
paper's two simulations on ideal actuators (the commanded wrench, Table I's
input box), and ``spiral`` and ``barrel_roll``, the same on the rotor-level
IF750A (four rotors in [0, 9.75] N with a 30 ms lag, the rotor input set,
the disturbance observer). Copies the ROS runs' figures into
docs/figures/<scenario>/, renders the barrel roll's animation from its log
(docs/figures/barrel_roll/barrel_roll.gif) and writes the comparison with
the paper, ideal and rotor-level side by side. Then the fences beyond the
box (issue 17), ``obstacles`` (a pentagon prism, a sphere and a pillar, a
waypoint path) and ``takeoff_land`` (from the ground into the fence and
landed at ``land_at_s``), on both backends, with their figures (the top
view too) and a table of fence, obstacle and landing metrics.
Run from the repository root (it takes a few minutes)::

    python scripts/make_docs.py [--out out/docs_runs]
"""

import argparse
import json
import os
import shutil
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from quad_cbf_ros.core.scenarios.runlog import RunLog  # noqa: E402
from quad_cbf_ros.core.scenarios.scenario import load_scenario  # noqa: E402

SCENARIOS = ('spiral_paper', 'barrel_roll_paper', 'spiral', 'barrel_roll')
#: issue 17: a polygon fence with obstacles, and takeoff and landing
FENCE_SCENARIOS = ('obstacles', 'takeoff_land')
FIGURES = ('trajectory_3d.png', 'positions.png', 'inputs.png', 'euler.png',
           'attitude_strip.png')
#: the fence scenarios' figures: the top view too
FENCE_FIGURES = FIGURES[:1] + ('top_view.png',) + FIGURES[1:]
#: scenario -> animated GIF written beside its attitude strip (from the ROS run)
ANIMATIONS = {'barrel_roll': 'barrel_roll.gif'}


DISAGREE = """
* **When the filter first acts in the spiral (37.5 s, paper: about 45 s).**
  Here the filter first changes the *torques*, for the x and y faces: the
  spiral's radius 0.025 t reaches the 1 m wall at 40 s and the ECBF rows,
  which look at velocity and acceleration too, act about 2.5 s earlier. The
  *thrust* is first cut at 48.6 s, when z nears the 6 m ceiling (z_ref reaches
  6 m at 50 s). The paper's "about 45 s" lies between the two and is read off
  its input plot; its cascaded PD gains are not given, and the tracker's lag
  moves both instants. From then on the thrust is regulated as the paper
  describes: the tracker asks for ever more (23 N at 80 s) and the filter holds
  the vehicle at the ceiling near hover thrust (14.7 N).
* **The barrel roll as published does not roll here (0 rolls, paper: several).**
  With the unweighted norm the cheapest way to meet the order-4 rows of a
  tilting vehicle is to cancel the torque: the filter does exactly that, the
  vehicle tilts to 18 deg and settles against a corner of the box. Lighter
  thrust weights make it roll, but then no command meets every row once the
  thrust points down and the vehicle leaves the box (docs/barrel_roll.md has
  the measurements). The paper's result may depend on details it does not
  state (Gazebo's controller loop, weights). This package's `barrel_roll`
  scenario keeps the paper's QP, flies the rotor-level vehicle and adds a
  body-rate barrier and a flip gate whose backup flip the rotors can fly
  (docs/barrel_roll.md).
* **Table I's inertia is not physical.** J_zz = 0.102 > J_xx + J_yy = 0.090
  violates the triangle inequality of every rigid body; PyBullet would zero it,
  so the simulator sets the exact values after loading (see the README).
* **ROS against offline.** The two backends use different integrators
  (PyBullet's semi-implicit Euler at 1 kHz, RK4 at 1 kHz): the spirals agree
  to the control step and the margin to 0.1 mm; the rotor barrel roll flips
  once on both, but its flip gate times the flip on slightly different
  states, and the number of relaxed steps differs by about 40 %
  (docs/barrel_roll.md counts which of them gave up only a recoverability
  row and which a box row).
"""


def run(scenario, backend, out):
    """Run one scenario with quad_cbf_run; return its metrics."""
    cmd = [sys.executable, '-m', 'quad_cbf_ros.run', '--scenario', scenario,
           '--backend', backend, '--quiet', '--out', out]
    if backend == 'offline':
        cmd.append('--no-plots')
    env = dict(os.environ, PYTHONPATH=ROOT)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f'{" ".join(cmd)} failed:\n{proc.stdout}{proc.stderr}')
    with open(os.path.join(out, 'metrics.json'), encoding='utf-8') as fh:
        return json.load(fh)


def thrust_regulation(out, z_near=5.9):
    """Return how the spiral's thrust is regulated once z nears the 6 m ceiling."""
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    near = np.nonzero(log.state[:, 2] >= z_near)[0]
    if not len(near):
        return None
    late = slice(near[0], None)
    cut = log.u_nom[late, 0] - log.u_safe[late, 0]
    d = np.abs(log.u_safe - log.u_nom)
    torque = (d[:, 1:3] > 1e-9).any(axis=1)
    thrust = d[:, 0] > 1e-3
    return {'t_near_s': float(log.t[near[0]]),
            'first_torque_s': float(log.t[np.argmax(torque)]) if torque.any() else None,
            'first_thrust_s': float(log.t[np.argmax(thrust)]) if thrust.any() else None,
            'mean_cut_n': float(np.mean(cut)), 'max_cut_n': float(np.max(cut)),
            'nominal_end_n': float(log.u_nom[-1, 0]), 'safe_end_n': float(log.u_safe[-1, 0]),
            'z_max_m': float(log.state[:, 2].max())}


def fmt(v, unit='', digits=2):
    """Format a number for the table."""
    if v is None:
        return 'n/a'
    return f'{v:.{digits}f}{unit}'


def rotor_usage(out, name):
    """Return (unrealizable rows, smallest and largest rotor thrust) of a run's log."""
    veh = load_scenario(name).vehicle
    log = RunLog.read_csv(os.path.join(out, 'log.csv'))
    f = log.u_safe @ veh.allocation_inverse().T
    bad = (f < veh.rotor_thrust_min_n - 1e-6) | (f > veh.rotor_thrust_max_n + 1e-6)
    return int(bad.any(axis=1).sum()), float(f.min()), float(f.max())


def _rows(m, reg, use, paper_rolls, spiral, barrel):
    """Table rows of one spiral/barrel-roll pair, ROS then offline."""
    s, so = m[('ros', spiral)], m[('offline', spiral)]
    b, bo = m[('ros', barrel)], m[('offline', barrel)]
    r, ro = reg[('ros', spiral)], reg[('offline', spiral)]
    us, uso = use[('ros', spiral)], use[('offline', spiral)]
    ub, ubo = use[('ros', barrel)], use[('offline', barrel)]

    def rotors(u):
        return f'{u[0]} ({fmt(u[1], " N")}..{fmt(u[2], " N")})'
    return [
        f"| spiral: filter first acts | about 45 s | {fmt(s['first_active_s'], ' s')} | "
        f"{fmt(so['first_active_s'], ' s')} |",
        f"| spiral: torques first changed | - | {fmt(r['first_torque_s'], ' s')} | "
        f"{fmt(ro['first_torque_s'], ' s')} |",
        f"| spiral: thrust first cut by > 1 mN | - | {fmt(r['first_thrust_s'], ' s')} | "
        f"{fmt(ro['first_thrust_s'], ' s')} |",
        '| spiral: largest distance outside the box | never outside | '
        f"{fmt(s['max_violation_m'] * 1e3, ' mm', 3)} | "
        f"{fmt(so['max_violation_m'] * 1e3, ' mm', 3)} |",
        f"| spiral: smallest margin | - | {fmt(s['min_margin_m'] * 1e3, ' mm')} | "
        f"{fmt(so['min_margin_m'] * 1e3, ' mm')} |",
        '| spiral: thrust cut once z >= 5.9 m (mean / max) | regulated from about 45 s | '
        f"{fmt(r['mean_cut_n'], ' N')} / {fmt(r['max_cut_n'], ' N')} | "
        f"{fmt(ro['mean_cut_n'], ' N')} / {fmt(ro['max_cut_n'], ' N')} |",
        f"| spiral: relaxed steps (of {s['steps']}) | - | {s['relaxed_steps']} | "
        f"{so['relaxed_steps']} |",
        '| spiral: commands the rotors cannot make (rotor thrust range used) | - | '
        f'{rotors(us)} | {rotors(uso)} |',
        f"| barrel roll: complete rolls in 20 s | {paper_rolls} | {b['rolls']} | {bo['rolls']} |",
        f"| barrel roll: largest tilt | beyond 90 deg | {fmt(b['max_tilt_deg'], ' deg', 1)} | "
        f"{fmt(bo['max_tilt_deg'], ' deg', 1)} |",
        '| barrel roll: largest distance outside | never outside | '
        f"{fmt(b['max_violation_m'] * 1e3, ' mm', 3)} | "
        f"{fmt(bo['max_violation_m'] * 1e3, ' mm', 3)} |",
        f"| barrel roll: smallest margin | - | {fmt(b['min_margin_m'] * 1e3, ' mm')} | "
        f"{fmt(bo['min_margin_m'] * 1e3, ' mm')} |",
        f"| barrel roll: relaxed steps (of {b['steps']}) | - | {b['relaxed_steps']} | "
        f"{bo['relaxed_steps']} |",
        '| barrel roll: commands the rotors cannot make (rotor thrust range used) | - | '
        f'{rotors(ub)} | {rotors(ubo)} |',
    ]


def backend_gap(runs_dir, name):
    """Return the largest distance (m) between the ROS and the offline positions."""
    a = RunLog.read_csv(os.path.join(runs_dir, f'{name}_ros', 'log.csv'))
    b = RunLog.read_csv(os.path.join(runs_dir, f'{name}_offline', 'log.csv'))
    n = min(len(a), len(b))
    return float(np.linalg.norm(a.state[:n, 0:3] - b.state[:n, 0:3], axis=1).max())


def _land_event(mm):
    """Return when the ROS run set geofence.land (s), from its parameter_events."""
    for ev in mm.get('parameter_events') or ():
        if ev.get('parameters', {}).get('geofence.land') and ev.get('successful'):
            return ev['t_s']
    return None


def _fence_rows(m, use, gaps):
    """Table rows of the two fence scenarios, ROS then offline."""
    rows = []

    def mm(v, digits=1):
        return 'n/a' if v is None else fmt(v * 1e3, ' mm', digits)

    def rotors(u):
        return f'{u[0]} ({fmt(u[1], " N")}..{fmt(u[2], " N")})'
    for name in FENCE_SCENARIOS:
        r, o = m[('ros', name)], m[('offline', name)]
        sc = load_scenario(name)
        rows += [
            f"| {name}: outside the fence, largest | {mm(r['max_fence_violation_m'], 3)} | "
            f"{mm(o['max_fence_violation_m'], 3)} |",
            f'| {name}: smallest margin (fence and obstacles, centre) | '
            f"{mm(r['min_margin_m'])} | {mm(o['min_margin_m'])} |",
        ]
        if sc.safe_set().obstacle_names():
            rows.append(f'| {name}: smallest obstacle clearance (centre to grown '
                        f"obstacle) | {mm(r['min_obstacle_clearance_m'])} | "
                        f"{mm(o['min_obstacle_clearance_m'])} |")
        if sc.plant.ground_z_m is not None:
            fe, feo = r['floor_enforced_s'], o['floor_enforced_s']
            rows += [
                f'| {name}: floor enforced (first step inside .. last before landing) | '
                f'{fmt(fe[0], " s")} .. {fmt(fe[1], " s")} | '
                f'{fmt(feo[0], " s")} .. {fmt(feo[1], " s")} |',
                f'| {name}: filter told to land (land_at_s {fmt(sc.land_at_s, " s")}) | '
                f'{fmt(_land_event(r), " s")} (SetParameters, simulator paused) | '
                f'{fmt(sc.land_at_s, " s")} |',
                f'| {name}: touchdown speed (bound '
                f"{fmt(sc.filter_config.geofence.touchdown_speed_mps, ' m/s')}) | "
                f"{fmt(r['touchdown_speed_mps'], ' m/s', 3)} | "
                f"{fmt(o['touchdown_speed_mps'], ' m/s', 3)} |",
            ]
        rows += [
            f"| {name}: relaxed / fallback steps (of {r['steps']}) | "
            f"{r['relaxed_steps']} / {r['fallback_steps']} | "
            f"{o['relaxed_steps']} / {o['fallback_steps']} |",
            f"| {name}: largest tilt | {fmt(r['max_tilt_deg'], ' deg', 1)} | "
            f"{fmt(o['max_tilt_deg'], ' deg', 1)} |",
            f'| {name}: commands the rotors cannot make (rotor thrust range used) | '
            f"{rotors(use[('ros', name)])} | {rotors(use[('offline', name)])} |",
            f'| {name}: largest distance between the two flights | '
            f'{mm(gaps[name], 2)} | |',
        ]
    return rows


FENCE_TEXT = (
    '`obstacles`: the rotor-level IF750A (radius 0.5 m: arms and propellers) '
    "follows a waypoint path with the cascaded PD tracker (the `pd_tracker` node's "
    '`path.*` parameters) through a pentagon prism (floor 1 m, ceiling 5.5 m), '
    'past a pillar and a sphere in its way, to a last waypoint outside the fence. '
    '`takeoff_land`: the same vehicle stands on the ground (its centre at 0.2 m, '
    "`quad_sim`'s `ground_contact`, the offline contact) below the fence's floor "
    '(1.5 m); the floor is enforced from its first step inside (fence mode `takeoff`, '
    "then `fenced`); the path's first leg asks for more height than the ceiling "
    '(4 m) allows; at `land_at_s` the orchestrator pauses the simulator before that '
    "tick, sets the filter's `geofence.land` through its SetParameters service and "
    'lets the simulator go on, so landing is in force from exactly that tick, as '
    'offline (`parameter_events` and `fence_modes` in metrics.json); the tracker '
    'then asks to descend fast, below the ground. Margins and clearances are of the '
    "vehicle's centre to the fence shrunk and the obstacles grown by the radius; "
    'while taking off and after landing the floor is not counted (the ground is '
    "not the filter's).")


def write_results(m, reg, use, path, gaps=None):
    """Write docs/results.md from the metrics."""
    head = ['| | paper | ROS (PyBullet) | offline (RK4) |', '| --- | --- | --- | --- |']
    lines = [
        '# Results: the paper reproduced, on ideal actuators and on rotors',
        '',
        'Generated by `python scripts/make_docs.py` (ROS backend: `quad_sim` with '
        'PyBullet in lockstep at 200 Hz control / 1 kHz physics, the nominal node and '
        '`cbf_filter` as separate processes; offline backend: RK4 in one process). '
        'Numbers are from `metrics.json` and `log.csv` of these runs. "Commands the '
        'rotors cannot make" counts the rows of log.csv whose safe command needs a rotor '
        'thrust `A^-1 u` outside [0, 9.75] N (eq. 3, by more than 1e-6 N).',
        '',
        '## Ideal actuators: the paper as published',
        '',
        '`spiral_paper`, `barrel_roll_paper`: thrust and torques are independent inputs '
        "in Table I's box and the simulators apply the commanded wrench; the filter "
        'enforces the box (`input_model: box`). The disturbance observer is on and '
        'finds nothing to estimate (the model is exact).',
        '',
    ] + head + _rows(m, reg, use, 'several', 'spiral_paper', 'barrel_roll_paper') + [
        '',
        '## Rotor-level IF750A',
        '',
        '`spiral`, `barrel_roll`: the simulators fly four rotors (the allocation '
        'inverse, a 30 ms first-order thrust lag, each rotor in [0, 9.75] N, PyBullet '
        "applying each rotor's force at its arm), and the filter returns only commands "
        'the rotors can make (`input_model: rotors`) with its disturbance observer on '
        '(the spiral: the default bounds, 2 N at the start, 1 N/s of force change, so '
        'the rows are tightened from the first step and the vehicle keeps about 0.1 m '
        'from the box; the barrel roll: still air, no force change allowed for). '
        'The barrel roll adds the recoverability barriers of docs/barrel_roll.md.',
        '',
    ] + head + _rows(m, reg, use, '(several)', 'spiral', 'barrel_roll')
    if gaps is not None:
        lines += ['', '## Fences beyond the box: obstacles, takeoff and landing', '',
                  FENCE_TEXT, '', '| | ROS (PyBullet) | offline (RK4) |',
                  '| --- | --- | --- |'] + _fence_rows(m, use, gaps)
    lines += ['', '## Where we disagree with the paper, and why', '', DISAGREE.strip(),
              '', '## Figures (ROS backend)', '']
    for name in SCENARIOS + (FENCE_SCENARIOS if gaps is not None else ()):
        lines += [f'### {name}', '']
        for fig in (FENCE_FIGURES if name in FENCE_SCENARIOS else FIGURES):
            lines.append(f'![{name} {fig}](figures/{name}/{fig})')
            if fig == 'attitude_strip.png' and name in ANIMATIONS:
                lines.append(f'![{name} animation](figures/{name}/{ANIMATIONS[name]})')
        lines.append('')
    lines += ['## Run facts', '', '| run | steps | real-time factor | lockstep misses | '
              'bag complete | filter step in the node: median / p99 |',
              '| --- | --- | --- | --- | --- | --- |']
    for name in SCENARIOS + (FENCE_SCENARIOS if gaps is not None else ()):
        mm = m[('ros', name)]
        lines.append(f"| {name} (ROS) | {mm['steps']} | {fmt(mm['real_time_factor'])} "
                     f"(loop {fmt(mm.get('loop_real_time_factor'))}) | "
                     f"{mm.get('lockstep_misses')} | {mm.get('bag_complete')} | "
                     f"{fmt(mm.get('filter_median_us'), ' us', 0)} / "
                     f"{fmt(mm.get('filter_p99_us'), ' us', 0)} |")
    with open(path, 'w', encoding='utf-8') as fh:
        fh.write('\n'.join(lines) + '\n')


def write_animations(runs_dir, docs_dir):
    """Render the ANIMATIONS from the ROS runs' logs into docs/figures/."""
    from quad_cbf_ros.animation import write_animation
    for name, gif in ANIMATIONS.items():
        log = RunLog.read_csv(os.path.join(runs_dir, f'{name}_ros', 'log.csv'))
        path = os.path.join(docs_dir, 'figures', name, gif)
        frames = write_animation(log, load_scenario(name).filter_config.box, path,
                                 title=f'{name} through the ROS graph (PyBullet): '
                                       'the vehicle in the safe box')
        print(f'wrote {path} ({frames} frames)')


def main(argv=None):
    """Run everything and write docs/."""
    p = argparse.ArgumentParser(description='Reproduce the paper into docs/.')
    p.add_argument('--out', default=os.path.join(ROOT, 'out', 'docs_runs'))
    p.add_argument('--reuse', action='store_true',
                   help='reuse runs already in --out (only rewrite docs/)')
    args = p.parse_args(argv)
    metrics, reg, use = {}, {}, {}
    for backend in ('ros', 'offline'):
        for name in SCENARIOS + FENCE_SCENARIOS:
            out = os.path.join(args.out, f'{name}_{backend}')
            done = os.path.join(out, 'metrics.json')
            if args.reuse and os.path.exists(done):
                with open(done, encoding='utf-8') as fh:
                    metrics[(backend, name)] = json.load(fh)
            else:
                print(f'running {name} ({backend}) ...', flush=True)
                metrics[(backend, name)] = run(name, backend, out)
            use[(backend, name)] = rotor_usage(out, name)
            if name.startswith('spiral'):
                reg[(backend, name)] = thrust_regulation(out)
    docs = os.path.join(ROOT, 'docs')
    for name in SCENARIOS + FENCE_SCENARIOS:
        dst = os.path.join(docs, 'figures', name)
        os.makedirs(dst, exist_ok=True)
        for fig in (FENCE_FIGURES if name in FENCE_SCENARIOS else FIGURES):
            shutil.copy2(os.path.join(args.out, f'{name}_ros', fig), os.path.join(dst, fig))
    write_animations(args.out, docs)
    with open(os.path.join(docs, 'metrics.json'), 'w', encoding='utf-8') as fh:
        json.dump({f'{b}/{n}': v for (b, n), v in metrics.items()}, fh, indent=2,
                  sort_keys=True)
    gaps = {name: backend_gap(args.out, name) for name in FENCE_SCENARIOS}
    write_results(metrics, reg, use, os.path.join(docs, 'results.md'), gaps)
    print(f'wrote {docs}/results.md')
    return 0


if __name__ == '__main__':
    sys.exit(main())
