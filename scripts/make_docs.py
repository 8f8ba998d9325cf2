"""
Reproduce the paper's simulations and write docs/results.md with figures.

Runs the spiral, the barrel roll (this package's formulation) and the
barrel roll as published through the ROS graph (PyBullet, lockstep), and
the same three on the offline (RK4) backend; copies the ROS runs' figures
into docs/figures/<scenario>/, renders the barrel roll's animation from its
log (docs/figures/barrel_roll/barrel_roll.gif) and writes the comparison
with the paper.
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

from quad_cbf_ros.core.runlog import RunLog  # noqa: E402
from quad_cbf_ros.core.scenario import load_scenario  # noqa: E402

SCENARIOS = ('spiral', 'barrel_roll', 'barrel_roll_paper')
FIGURES = ('trajectory_3d.png', 'positions.png', 'inputs.png', 'euler.png',
           'attitude_strip.png')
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
  scenario keeps the paper's QP and adds a body-rate barrier and a flip gate:
  it rolls 10 times in 20 s and never relaxes.
* **Table I's inertia is not physical.** J_zz = 0.102 > J_xx + J_yy = 0.090
  violates the triangle inequality of every rigid body; PyBullet would zero it,
  so the simulator sets the exact values after loading (see the README).
* **ROS against offline.** The two backends use different integrators
  (PyBullet's semi-implicit Euler at 1 kHz, RK4 at 1 kHz): the spiral agrees to
  the control step, the barrel roll's smallest margin differs by about 0.2 m
  because each flip is timed by the flip gate on slightly different states.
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


def write_results(m, reg, path):
    """Write docs/results.md from the metrics."""
    s, b, p = (m[('ros', n)] for n in SCENARIOS)
    so, bo, po = (m[('offline', n)] for n in SCENARIOS)
    r, ro = reg['ros'], reg['offline']
    lines = [
        '# Results: the paper reproduced',
        '',
        'Generated by `python scripts/make_docs.py` (ROS backend: `quad_sim` with '
        'PyBullet in lockstep at 200 Hz control / 1 kHz physics, the nominal node and '
        '`cbf_filter` as separate processes; offline backend: RK4 in one process). '
        'Numbers are from `metrics.json` and `log.csv` of these runs.',
        '',
        '## Side by side',
        '',
        '| | paper | ROS (PyBullet) | offline (RK4) |',
        '| --- | --- | --- | --- |',
        f"| spiral: filter first acts | about 45 s | {fmt(s['first_active_s'], ' s')} | "
        f"{fmt(so['first_active_s'], ' s')} |",
        f"| spiral: torques first changed (x, y faces) | - | {fmt(r['first_torque_s'], ' s')} | "
        f"{fmt(ro['first_torque_s'], ' s')} |",
        f"| spiral: thrust first cut by > 1 mN (ceiling) | - | {fmt(r['first_thrust_s'], ' s')} | "
        f"{fmt(ro['first_thrust_s'], ' s')} |",
        '| spiral: largest distance outside the box | never outside | '
        f"{fmt(s['max_violation_m'] * 1e3, ' mm', 3)} | "
        f"{fmt(so['max_violation_m'] * 1e3, ' mm', 3)} |",
        f"| spiral: smallest margin | - | {fmt(s['min_margin_m'] * 1e3, ' mm')} | "
        f"{fmt(so['min_margin_m'] * 1e3, ' mm')} |",
        '| spiral: thrust cut once z >= 5.9 m (mean / max) | regulated from about 45 s | '
        f"{fmt(r['mean_cut_n'], ' N')} / {fmt(r['max_cut_n'], ' N')} | "
        f"{fmt(ro['mean_cut_n'], ' N')} / {fmt(ro['max_cut_n'], ' N')} |",
        f"| spiral: thrust at 80 s, nominal -> safe | - | {fmt(r['nominal_end_n'], ' N')} -> "
        f"{fmt(r['safe_end_n'], ' N')} | {fmt(ro['nominal_end_n'], ' N')} -> "
        f"{fmt(ro['safe_end_n'], ' N')} |",
        f"| spiral: relaxed steps | - | {s['relaxed_steps']} | {so['relaxed_steps']} |",
    ]
    for name, mm, mo, label in (('barrel_roll_paper', p, po, 'barrel roll, as published'),
                                ('barrel_roll', b, bo, 'barrel roll, this package')):
        paper = 'several' if name == 'barrel_roll_paper' else '(several)'
        lines += [
            f"| {label}: complete rolls in 20 s | {paper} | {mm['rolls']} | {mo['rolls']} |",
            f"| {label}: largest tilt | beyond 90 deg | {fmt(mm['max_tilt_deg'], ' deg', 1)} | "
            f"{fmt(mo['max_tilt_deg'], ' deg', 1)} |",
            f'| {label}: largest distance outside | never outside | '
            f"{fmt(mm['max_violation_m'] * 1e3, ' mm', 3)} | "
            f"{fmt(mo['max_violation_m'] * 1e3, ' mm', 3)} |",
            f"| {label}: smallest margin | - | {fmt(mm['min_margin_m'] * 1e3, ' mm')} | "
            f"{fmt(mo['min_margin_m'] * 1e3, ' mm')} |",
            f"| {label}: relaxed steps (of {mm['steps']}) | - | {mm['relaxed_steps']} | "
            f"{mo['relaxed_steps']} |",
        ]
    lines += ['', '## Where we disagree with the paper, and why', '', DISAGREE.strip(),
              '', '## Figures (ROS backend)', '']
    for name in SCENARIOS:
        lines += [f'### {name}', '']
        for fig in FIGURES:
            lines.append(f'![{name} {fig}](figures/{name}/{fig})')
            if fig == 'attitude_strip.png' and name in ANIMATIONS:
                lines.append(f'![{name} animation](figures/{name}/{ANIMATIONS[name]})')
        lines.append('')
    lines += ['## Run facts', '', '| run | steps | real-time factor | lockstep misses | '
              'bag complete |', '| --- | --- | --- | --- | --- |']
    for name in SCENARIOS:
        mm = m[('ros', name)]
        lines.append(f"| {name} (ROS) | {mm['steps']} | {fmt(mm['real_time_factor'])} "
                     f"(loop {fmt(mm.get('loop_real_time_factor'))}) | "
                     f"{mm.get('lockstep_misses')} | {mm.get('bag_complete')} |")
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
    metrics, reg = {}, {}
    for backend in ('ros', 'offline'):
        for name in SCENARIOS:
            out = os.path.join(args.out, f'{name}_{backend}')
            done = os.path.join(out, 'metrics.json')
            if args.reuse and os.path.exists(done):
                with open(done, encoding='utf-8') as fh:
                    metrics[(backend, name)] = json.load(fh)
                continue
            print(f'running {name} ({backend}) ...', flush=True)
            metrics[(backend, name)] = run(name, backend, out)
        reg[backend] = thrust_regulation(os.path.join(args.out, f'spiral_{backend}'))
    docs = os.path.join(ROOT, 'docs')
    for name in SCENARIOS:
        dst = os.path.join(docs, 'figures', name)
        os.makedirs(dst, exist_ok=True)
        for fig in FIGURES:
            shutil.copy2(os.path.join(args.out, f'{name}_ros', fig), os.path.join(dst, fig))
    write_animations(args.out, docs)
    with open(os.path.join(docs, 'metrics.json'), 'w', encoding='utf-8') as fh:
        json.dump({f'{b}/{n}': v for (b, n), v in metrics.items()}, fh, indent=2,
                  sort_keys=True)
    write_results(metrics, reg, os.path.join(docs, 'results.md'))
    print(f'wrote {docs}/results.md')
    return 0


if __name__ == '__main__':
    sys.exit(main())
