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
view too) and a table of fence, obstacle and landing metrics. Then
``two_vehicles`` (issue 18: two vehicles, each with its filter, in one
fence), on both backends, and the control, offline without the neighbour
rows (``Scenario.without_neighbors()``, in this process), with the fleet's
figures (its top view and the separation against time) and a table of
separation and per-vehicle metrics.
Run from the repository root (it takes about ten minutes)::

    python scripts/make_docs.py [--out out/docs_runs]

``--reuse`` takes the runs already in ``--out`` and runs only the missing
ones; ``--only SCENARIO`` (repeatable) runs just those scenarios again and
takes the others from ``--out`` (with ``--reuse`` too, it runs them only
if they are not there: ``--reuse --only two_vehicles`` rewrites that
section from its runs). A section whose runs are not all there is kept as
it stands in the results file (each section is rewritten only from its own
runs), so a partial regeneration does not drop the others::

    python scripts/make_docs.py --only two_vehicles --out out/docs_runs
"""

import argparse
import collections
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
#: issue 18: several vehicles in one fence (a fleet run: --out/<vehicle>/)
FLEET_SCENARIOS = ('two_vehicles',)
#: the fleet's own figures, in the run's directory (each vehicle's in its own)
FLEET_FIGURES = ('fleet_top_view.png', 'separation.png')
#: every scenario, in the order of the results
ALL_SCENARIOS = SCENARIOS + FENCE_SCENARIOS + FLEET_SCENARIOS
#: two_vehicles: the head-on encounter is in the first 7 s, the crossing after
HEAD_ON_UNTIL_S = 7.0
#: written beside each run's metrics.json by this script: commit, load, command
RUN_INFO = 'make_docs.json'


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
    write_run_info(out, ['quad_cbf_run'] + cmd[3:])
    with open(os.path.join(out, 'metrics.json'), encoding='utf-8') as fh:
        return json.load(fh)


def source_commit():
    """Return the short commit of the checkout, '+' if its code or config differ."""
    def git(*args):
        proc = subprocess.run(['git', '-C', ROOT] + list(args), capture_output=True,
                              text=True)
        return proc.stdout.strip() if proc.returncode == 0 else None
    head = git('rev-parse', '--short', 'HEAD')
    if head is None:
        return None
    dirty = git('status', '--porcelain', '--', 'quad_cbf_ros', 'config')
    return head + ('+' if dirty else '')


def write_run_info(out, command):
    """Write RUN_INFO beside a run: the commit it ran at, the load after it, its command."""
    info = {'commit': source_commit(), 'load_1min': os.getloadavg()[0],
            'cpus': os.cpu_count(), 'command': command}
    with open(os.path.join(out, RUN_INFO), 'w', encoding='utf-8') as fh:
        json.dump(info, fh, indent=2)
        fh.write('\n')


def read_run_info(out):
    """Return a run's RUN_INFO, or {} (a run not made by this script)."""
    path = os.path.join(out, RUN_INFO)
    if not os.path.exists(path):
        return {}
    with open(path, encoding='utf-8') as fh:
        return json.load(fh)


def run_control(name, out):
    """
    Fly a fleet scenario offline without the neighbour rows; return its metrics.

    The control: ``Scenario.without_neighbors()`` through
    ``run_offline_fleet`` in this process (no ROS), the same filters and
    nominal paths with nothing keeping the vehicles apart; its logs and
    metrics are written as a fleet run's (no figures).
    """
    from quad_cbf_ros.core.scenarios.simulation import timed_run_offline
    from quad_cbf_ros.run import write_fleet_outputs
    sc = load_scenario(name).without_neighbors()
    logs, wall = timed_run_offline(sc)
    metrics = write_fleet_outputs(logs, sc, out, wall, plots=False,
                                  extra={'backend': 'offline', 'control': 'without_neighbors'})
    write_run_info(out, [f'load_scenario({name!r}).without_neighbors() through '
                         'run_offline_fleet'])
    return metrics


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


FLEET_TEXT = (
    '`two_vehicles` (issue 18): two rotor-level IF750A (the default vehicle model: '
    'four rotors in [0, 9.75] N with a 30 ms lag, the filter on the rotor set, '
    'observer on; radius 0.5 m), each with its own `cbf_filter` and `pd_tracker` '
    '(namespaces `/quad1`, `/quad2`), one `quad_sim` flying both bodies on one '
    "`/clock` (lockstep: a tick's two odometries, then both commands), in a 10 m "
    'square fence (floor 1 m, ceiling 5 m). The waypoint paths collide: head-on '
    'along x (0.2 m apart sideways, 1 m/s each, meeting at 3 s), then crossing at '
    'right angles at (0, -2.5) at 11.4 s. Each filter has the other vehicle as its '
    'neighbour (`neighbors.separation_m` D = 1.0 m centre to centre, share 0.5: each '
    "takes half; through the graph `neighbors.odom_topics: ['/quad2/odom']` and the "
    "other's `wrench_safe`, resp. quad1's); offline each filter is given the other's "
    'state of the same tick (age 0). Measured with')

#: after the table; the {fields} are the runs' (see _fleet_discussion)
FLEET_DISCUSSION = (
    'With the default x-y gains (`p_xy` {p_xy}) the order-4 barrier on '
    '`|r_1 - r_2|^2 - D^2` starts steering at a distance of several metres when the '
    'two close at 2 m/s, so the vehicles pass well outside D ({head_on} head-on, '
    '{crossing} crossing): the barrier is conservative here, not tight; the 1 mm / '
    '1 cm tolerances of `test/test_two_vehicles.py` are far from binding. In the '
    "crossing quad1 is pushed towards the fence's south edge (its smallest margin, "
    '{quad1_margin}) and waits there until quad2 has turned east past it; '
    '{relaxed}. Through the graph: {misses} lockstep misses, the bag {bag} ({counts}), '
    'real-time factor {rtf} (loop {loop}; two filters and two trackers on {cpus} '
    'cores{load}), filter step in the node median / p99 {filter_steps}. Unlike a '
    "single vehicle's, two lockstep runs of the pair are not bit-identical (two ROS "
    'runs at 6bf6570: 0.77 / 0.47 mm apart at most, the least distance the same to '
    '10 um): a filter takes the newest odometry of its neighbour, and when its own '
    "odometry of a tick arrives before the neighbour's it uses the tick before (5 ms "
    'old, extrapolated at its velocity), which one depending on delivery order. So '
    'the largest distance between the two flights moves by about a millimetre from '
    'one ROS run to the next (quad1: 4.42 mm at 6bf6570, 4.77 and 5.46 mm in two '
    'runs at bd5c6ce, those two 0.91 / 0.77 mm apart).')


def fleet_logs(out, metrics):
    """Return {vehicle name: RunLog} of a fleet run in ``out``."""
    return {v: RunLog.read_csv(os.path.join(out, v, 'log.csv'))
            for v in sorted(metrics['vehicles'])}


def _least(t, d, keep):
    """Return (least distance, its time) of the ticks ``keep``, or (None, None)."""
    if not keep.any():
        return None, None
    k = int(np.argmin(np.where(keep, d, np.inf)))
    return float(d[k]), float(t[k])


def encounters(logs):
    """Return the least distance and its time: overall, head-on and crossing."""
    from quad_cbf_ros.core.scenarios.metrics import separations
    t, _, d = separations(logs)
    d = d.min(axis=1)
    every = np.ones(len(t), dtype=bool)
    return {'least': _least(t, d, every),
            'head_on': _least(t, d, t < HEAD_ON_UNTIL_S),
            'crossing': _least(t, d, t >= HEAD_ON_UNTIL_S)}


def fleet_gap(a, b):
    """Return the largest distance (m) between two logs' positions at the ticks both have."""
    ka = np.round(a.t * 1e9).astype(np.int64)
    kb = np.round(b.t * 1e9).astype(np.int64)
    common = np.intersect1d(ka, kb)
    pa = a.state[np.searchsorted(ka, common), 0:3]
    pb = b.state[np.searchsorted(kb, common), 0:3]
    return float(np.linalg.norm(pa - pb, axis=1).max())


def neighbor_statuses(out, vehicles):
    """
    Return {vehicle: Counter of cbf_status' ``neighbors`` values} of a ROS run's bag.

    None if the run has no bag (or no cbf_status in it).
    """
    from quad_cbf_ros.bag import read_bag
    bag = os.path.join(out, 'bag')
    topics = {f'/{v}/cbf_status': v for v in vehicles}
    if not os.path.isdir(bag):
        return None
    counts = {v: collections.Counter() for v in vehicles}
    try:
        for topic, _, msg in read_bag(bag, topics=list(topics)):
            vals = {kv.key: kv.value for kv in msg.status[0].values}
            counts[topics[topic]][vals.get('neighbors', 'none')] += 1
    except KeyError:
        return None
    return counts


def fleet_facts(runs_dir, name, m):
    """Return what the two-vehicle section reports, from the runs of ``name``."""
    kinds = {'ros': f'{name}_ros', 'offline': f'{name}_offline', 'control': f'{name}_control'}
    metrics = {'ros': m[('ros', name)], 'offline': m[('offline', name)],
               'control': m[('control', name)]}
    logs = {k: fleet_logs(os.path.join(runs_dir, d), metrics[k]) for k, d in kinds.items()}
    vehicles = sorted(metrics['ros']['vehicles'])
    return {'metrics': metrics, 'vehicles': vehicles,
            'encounters': {k: encounters(lg) for k, lg in logs.items()},
            'gaps': {v: fleet_gap(logs['ros'][v], logs['offline'][v]) for v in vehicles},
            'status': neighbor_statuses(os.path.join(runs_dir, kinds['ros']), vehicles),
            'info': {k: read_run_info(os.path.join(runs_dir, d)) for k, d in kinds.items()},
            'out': {k: _shown(os.path.join(runs_dir, d)) for k, d in kinds.items()}}


def _shown(path):
    """Return ``path`` relative to the repository if it is in it, else absolute."""
    path = os.path.abspath(path)
    rel = os.path.relpath(path, ROOT)
    return path if rel.startswith('..') else rel


def _status_text(status, steps):
    """Return the neighbour statuses of a ROS run's cbf_status in words."""
    if status is None:
        return 'n/a (no bag)'
    if all(set(c) == {'fresh'} and c['fresh'] == steps[v] for v, c in status.items()):
        return 'fresh at every step (both)' if len(status) == 2 else 'fresh at every step'
    return '; '.join(f'{v}: ' + ', '.join(f'{n} {k}' for k, n in sorted(c.items()))
                     for v, c in status.items())


def _fleet_rows(f):
    """Table rows of the two-vehicle run: ROS, offline, the control."""
    ms = f['metrics']
    vs = f['vehicles']
    enc = f['encounters']
    cols = ('ros', 'offline', 'control')
    D = ms['ros']['separation_m']

    def at(pair):
        d, t = pair
        return 'n/a' if d is None else f'{fmt(d, " m", 3)} at {fmt(t, " s")}'

    def per(kind, key, digits=0, scale=1.0):
        vals = [ms[kind]['vehicles'][v][key] for v in vs]
        if digits == 0 and scale == 1.0:
            return ' / '.join(str(x) for x in vals)
        return ' / '.join(fmt(x * scale, '', digits) for x in vals)

    def row(label, cells):
        return f'| {label} |' + ''.join(f' {c} |' if c else ' |' for c in cells)

    steps = ms['ros']['vehicles'][vs[0]]['steps']
    rows = [
        row(f'least centre distance (D = {fmt(D, " m", 1)})',
            [at(enc[k]['least']) for k in cols]),
        row('separation violation, max(0, D - distance)',
            [fmt(ms[k]['separation_violation_m'], ' m', 3) for k in cols]),
        row(f'head-on: least distance (first {HEAD_ON_UNTIL_S:g} s)',
            [at(enc[k]['head_on']) for k in cols]),
        row(f'crossing: least distance (after {HEAD_ON_UNTIL_S:g} s)',
            [at(enc[k]['crossing']) for k in cols]),
    ]
    for v in vs:
        cells = []
        for k in ('ros', 'offline'):
            mv = ms[k]['vehicles'][v]
            cells.append(f"{fmt(mv['max_fence_violation_m'] * 1e3, ' mm', 3)} / "
                         f"{fmt(mv['min_margin_m'] * 1e3, ' mm', 1)}")
        rows.append(row(f'{v}: outside the fence, largest / smallest margin', cells + ['']))
    names = ' / '.join(vs)
    rows += [
        row(f'{names}: relaxed steps (of {steps} each)',
            [per(k, 'relaxed_steps') for k in cols]),
        row(f'{names}: fallback steps', [per(k, 'fallback_steps') for k in cols]),
        row(f'{names}: largest tilt',
            [per(k, 'max_tilt_deg', 1) + ' deg' for k in ('ros', 'offline')] + ['']),
        row('neighbour status in cbf_status',
            [_status_text(f['status'], {v: ms['ros']['vehicles'][v]['steps'] for v in vs}),
             '', '']),
        row(f'largest distance between the two flights ({names})',
            [' / '.join(fmt(f['gaps'][v] * 1e3, '', 2) for v in vs) + ' mm', '', '']),
    ]
    return rows


def _fleet_discussion(f):
    """FLEET_DISCUSSION with the runs' figures."""
    ms = f['metrics']
    r = ms['ros']
    vs = f['vehicles']
    enc = f['encounters']['ros']
    steps = {v: r['vehicles'][v]['steps'] for v in vs}
    counts = r.get('bag_counts') or {}
    kinds = ('odom', 'wrench_nominal', 'wrench_safe', 'cbf_status')
    per_topic = {f'/{v}/{k}': counts.get(f'/{v}/{k}') for v in vs for k in kinds}
    if len(set(steps.values())) == 1 and all(
            c == steps[vs[0]] for c in per_topic.values()):
        bag = (f"both namespaces' `{'`, `'.join(kinds)}`: {steps[vs[0]]} each, "
               f"{'one' if counts.get('/clock') == steps[vs[0]] else counts.get('/clock')}"
               ' `/clock`')
    else:
        bag = ', '.join(f'`{t}` {c}' for t, c in per_topic.items())
        bag += f", `/clock` {counts.get('/clock')}"
    relaxed = (r['relaxed_steps'], r['fallback_steps'],
               ms['offline']['relaxed_steps'], ms['offline']['fallback_steps'])
    info = f['info']['ros']
    load = info.get('load_1min')
    relaxed_text = ('nothing is relaxed' if not any(relaxed) else
                    f'{relaxed[0]} / {relaxed[1]} relaxed / fallback steps through the '
                    f'graph, {relaxed[2]} / {relaxed[3]} offline')
    return FLEET_DISCUSSION.format(
        p_xy='[' + ', '.join(f'{g:g}' for g in
                             load_scenario('two_vehicles').filter_config.gains.p_xy) + ']',
        head_on=fmt(enc['head_on'][0], ' m', 1), crossing=fmt(enc['crossing'][0], ' m', 1),
        quad1_margin=fmt(r['vehicles'][vs[0]]['min_margin_m'], ' m'),
        relaxed=relaxed_text, misses=r.get('lockstep_misses'),
        bag='complete' if r.get('bag_complete') else 'NOT complete', counts=bag,
        rtf=fmt(r.get('real_time_factor')), loop=fmt(r.get('loop_real_time_factor')),
        cpus=info.get('cpus') or os.cpu_count(),
        load='' if load is None else f', load about {load:.0f}',
        filter_steps=', '.join(
            f"{fmt(r['vehicles'][v].get('filter_median_us'), '', 0)} / "
            f"{fmt(r['vehicles'][v].get('filter_p99_us'), '', 0)} us ({v})" for v in vs))


def fleet_section(f, name='two_vehicles'):
    """Return the lines of the two-vehicle section (without its heading)."""
    out = f['out']
    commits = sorted({i.get('commit') or 'an unknown commit' for i in f['info'].values()})
    vs = f['vehicles']
    lines = [FLEET_TEXT, '', '```bash',
             f"quad_cbf_run --scenario {name} --quiet --out {out['ros']}  # ROS",
             f'quad_cbf_run --scenario {name} --backend offline --quiet --no-plots '
             f"--out {out['offline']}", '```', '',
             f"(at {', '.join(commits)}; the control is `Scenario.without_neighbors()` "
             'through `run_offline_fleet`, the same filters without the neighbour rows, '
             f"in `scripts/make_docs.py`, logs in `{out['control']}`). Separation is the "
             'centre distance at every tick '
             f"({f['metrics']['ros']['separation_ticks']} of "
             f"{fmt(f['metrics']['ros']['sim_time_s'], ' s', 0)}).", '',
             '| | ROS (PyBullet) | offline (RK4) | offline, no neighbour rows (control) |',
             '| --- | --- | --- | --- |'] + _fleet_rows(f) + ['', _fleet_discussion(f), '']
    lines += [f'![{name} {fig}](figures/{name}/{fig})' for fig in FLEET_FIGURES]
    lines += ['', "Each vehicle's own figures (the paper's set and its top view) are in "
              + ' and '.join(f"`{out['ros']}/{v}/`" for v in vs) + '.']
    return lines


def split_sections(text):
    """Return {'## heading': its lines up to the next heading (without it)} of a results file."""
    out, cur = {}, None
    for line in text.splitlines():
        if line.startswith('## '):
            cur = line
            out[cur] = []
        elif cur is not None:
            out[cur].append(line)
    for lines in out.values():
        while lines and not lines[-1].strip():
            lines.pop()
        while lines and not lines[0].strip():
            lines.pop(0)
    return out


IDEAL = '## Ideal actuators: the paper as published'
ROTORS = '## Rotor-level IF750A'
FENCES = '## Fences beyond the box: obstacles, takeoff and landing'
FLEET = '## Two vehicles in one fence'
DISAGREE_HEAD = '## Where we disagree with the paper, and why'
FIGURES_HEAD = '## Figures (ROS backend)'
RUN_FACTS = '## Run facts'
#: heading -> the scenarios whose runs (every backend) it is written from
SECTION_RUNS = {IDEAL: SCENARIOS[:2], ROTORS: SCENARIOS[2:], FENCES: FENCE_SCENARIOS,
                FLEET: FLEET_SCENARIOS}


def _run_facts_row(name, mm):
    """Return the Run facts row of a ROS run (a fleet's: steps, filter step per vehicle)."""
    if 'vehicles' in mm:
        per = mm['vehicles']
        steps = ' + '.join(str(per[v]['steps']) for v in sorted(per))
        step = ', '.join(f"{fmt(per[v].get('filter_median_us'), ' us', 0)} / "
                         f"{fmt(per[v].get('filter_p99_us'), ' us', 0)} ({v})"
                         for v in sorted(per))
    else:
        steps = mm['steps']
        step = (f"{fmt(mm.get('filter_median_us'), ' us', 0)} / "
                f"{fmt(mm.get('filter_p99_us'), ' us', 0)}")
    return (f"| {name} (ROS) | {steps} | {fmt(mm['real_time_factor'])} "
            f"(loop {fmt(mm.get('loop_real_time_factor'))}) | "
            f"{mm.get('lockstep_misses')} | {mm.get('bag_complete')} | {step} |")


def write_results(m, reg, use, path, gaps=None, fleet=None, old=None):
    """
    Write docs/results.md from the metrics.

    ``m``: {(backend, scenario): metrics} of the runs there are; a section
    (SECTION_RUNS) is written from its runs when they are all in ``m`` (and
    ``gaps``, ``fleet`` for theirs), else copied from ``old`` (the text of
    the results file so far), else left out; so are the Run facts rows.
    """
    old = split_sections(old or '')
    have = {h: all(('ros', n) in m and ('offline', n) in m for n in names)
            for h, names in SECTION_RUNS.items()}
    have[FENCES] = have[FENCES] and gaps is not None
    have[FLEET] = have[FLEET] and fleet is not None
    head = ['| | paper | ROS (PyBullet) | offline (RK4) |', '| --- | --- | --- | --- |']
    new = {}
    if have[IDEAL]:
        new[IDEAL] = [
            '`spiral_paper`, `barrel_roll_paper`: thrust and torques are independent inputs '
            "in Table I's box and the simulators apply the commanded wrench; the filter "
            'enforces the box (`input_model: box`). The disturbance observer is on and '
            'finds nothing to estimate (the model is exact).',
            '',
        ] + head + _rows(m, reg, use, 'several', 'spiral_paper', 'barrel_roll_paper')
    if have[ROTORS]:
        new[ROTORS] = [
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
    if have[FENCES]:
        new[FENCES] = [FENCE_TEXT, '', '| | ROS (PyBullet) | offline (RK4) |',
                       '| --- | --- | --- |'] + _fence_rows(m, use, gaps)
    if have[FLEET]:
        new[FLEET] = fleet_section(fleet)
    for h in SECTION_RUNS:
        if h not in new and h in old:
            print(f'keeping "{h[3:]}" as it was: not all of its runs are there '
                  f'({", ".join(SECTION_RUNS[h])})')
            new[h] = old[h]
    lines = [
        '# Results: the paper reproduced, on ideal actuators and on rotors',
        '',
        'Generated by `python scripts/make_docs.py` (ROS backend: `quad_sim` with '
        'PyBullet in lockstep at 200 Hz control / 1 kHz physics, the nominal node and '
        '`cbf_filter` as separate processes; offline backend: RK4 in one process). '
        'Numbers are from `metrics.json` and `log.csv` of these runs. "Commands the '
        'rotors cannot make" counts the rows of log.csv whose safe command needs a rotor '
        'thrust `A^-1 u` outside [0, 9.75] N (eq. 3, by more than 1e-6 N).',
    ]
    for h in SECTION_RUNS:
        if h in new:
            lines += ['', h, ''] + new[h]
    lines += ['', DISAGREE_HEAD, '', DISAGREE.strip(), '', FIGURES_HEAD, '']
    shown = [n for h, names in SECTION_RUNS.items() if h in new and h != FLEET
             for n in names]
    for name in shown:
        lines += [f'### {name}', '']
        for fig in (FENCE_FIGURES if name in FENCE_SCENARIOS else FIGURES):
            lines.append(f'![{name} {fig}](figures/{name}/{fig})')
            if fig == 'attitude_strip.png' and name in ANIMATIONS:
                lines.append(f'![{name} animation](figures/{name}/{ANIMATIONS[name]})')
        lines.append('')
    lines += [RUN_FACTS, '', '| run | steps | real-time factor | lockstep misses | '
              'bag complete | filter step in the node: median / p99 |',
              '| --- | --- | --- | --- | --- | --- |']
    old_rows = {r.split('|')[1].strip(): r for r in old.get(RUN_FACTS, ())
                if r.startswith('| ') and r.split('|')[1].strip().endswith(' (ROS)')}
    for name in shown + [n for n in FLEET_SCENARIOS if FLEET in new]:
        if ('ros', name) in m:
            lines.append(_run_facts_row(name, m[('ros', name)]))
        elif f'{name} (ROS)' in old_rows:
            lines.append(old_rows[f'{name} (ROS)'])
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


def _read_json(path):
    """Return the JSON in ``path``."""
    with open(path, encoding='utf-8') as fh:
        return json.load(fh)


def main(argv=None):
    """Run everything (or what --reuse / --only leave to run) and write docs/."""
    p = argparse.ArgumentParser(description='Reproduce the paper into docs/.')
    p.add_argument('--out', default=os.path.join(ROOT, 'out', 'docs_runs'),
                   help='directory of the runs (<scenario>_<backend>/)')
    p.add_argument('--reuse', action='store_true',
                   help='reuse runs already in --out, run only the missing ones (with '
                        '--only: of those scenarios)')
    p.add_argument('--only', action='append', choices=ALL_SCENARIOS, metavar='SCENARIO',
                   help='run this scenario again (on both backends; repeatable) and take '
                        'the others from --out; a section whose runs are not there is kept '
                        'as it stands in the results file. Scenarios: '
                        + ', '.join(ALL_SCENARIOS))
    p.add_argument('--results', default=os.path.join(ROOT, 'docs', 'results.md'),
                   metavar='PATH',
                   help='results file to write (default docs/results.md); figures/ and '
                        'metrics.json go beside it; the sections it keeps come from it '
                        'if it exists, else from docs/results.md')
    args = p.parse_args(argv)
    only = set(args.only or ())
    metrics, reg, use = {}, {}, {}
    kinds = [('ros', n) for n in ALL_SCENARIOS] + [('offline', n) for n in ALL_SCENARIOS]
    kinds += [('control', n) for n in FLEET_SCENARIOS]
    for backend, name in kinds:
        out = os.path.join(args.out, f'{name}_{backend}')
        done = os.path.join(out, 'metrics.json')
        wanted = not only or name in only
        if wanted and not (args.reuse and os.path.exists(done)):
            print(f'running {name} ({backend}) ...', flush=True)
            metrics[(backend, name)] = (run_control(name, out) if backend == 'control'
                                        else run(name, backend, out))
        elif os.path.exists(done):
            metrics[(backend, name)] = _read_json(done)
        else:
            print(f'no run of {name} ({backend}) in {args.out}: not running it (not --only)')
            continue
        if name in FLEET_SCENARIOS:
            continue
        use[(backend, name)] = rotor_usage(out, name)
        if name.startswith('spiral'):
            reg[(backend, name)] = thrust_regulation(out)
    docs = os.path.dirname(os.path.abspath(args.results))
    for name in ALL_SCENARIOS:
        if ('ros', name) not in metrics:
            continue
        dst = os.path.join(docs, 'figures', name)
        os.makedirs(dst, exist_ok=True)
        figs = (FLEET_FIGURES if name in FLEET_SCENARIOS else
                FENCE_FIGURES if name in FENCE_SCENARIOS else FIGURES)
        for fig in figs:
            shutil.copy2(os.path.join(args.out, f'{name}_ros', fig), os.path.join(dst, fig))
    if all(('ros', n) in metrics for n in ANIMATIONS):
        write_animations(args.out, docs)
    base = args.results if os.path.exists(args.results) else os.path.join(
        ROOT, 'docs', 'results.md')
    old = open(base, encoding='utf-8').read() if os.path.exists(base) else ''
    mpath = os.path.join(docs, 'metrics.json')
    mbase = mpath if os.path.exists(mpath) else os.path.join(ROOT, 'docs', 'metrics.json')
    # the runs there are replace theirs; the others' stay (as their sections do)
    allm = _read_json(mbase) if os.path.exists(mbase) else {}
    allm.update({f'{b}/{n}': v for (b, n), v in metrics.items()})
    with open(mpath, 'w', encoding='utf-8') as fh:
        json.dump(allm, fh, indent=2, sort_keys=True)
    gaps = None
    if all((b, n) in metrics for b in ('ros', 'offline') for n in FENCE_SCENARIOS):
        gaps = {name: backend_gap(args.out, name) for name in FENCE_SCENARIOS}
    fleet = None
    if all((b, n) in metrics for b in ('ros', 'offline', 'control')
           for n in FLEET_SCENARIOS):
        fleet = fleet_facts(args.out, FLEET_SCENARIOS[0], metrics)
    write_results(metrics, reg, use, args.results, gaps, fleet, old)
    print(f'wrote {args.results}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
