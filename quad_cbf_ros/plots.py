"""
Figures of a run log, in the layout of the paper's Simulations section.

Each ``plot_*`` function writes one PNG, returns its path and closes its
figure; :func:`write_figures` writes all of them with stable file names:

======================  ===================================================
``trajectory_3d.png``   3-D position and the safe box (paper Figs. 3, 6)
``positions.png``       x, y, z against time with their bounds (Fig. 4)
``inputs.png``          nominal and safe [f_T, tau_x, tau_y, tau_z] against
                        time, filter relaxations shaded (Figs. 5, 8)
``euler.png``           Z-Y-X roll, pitch, yaw in deg, unwrapped (Fig. 7)
``attitude_strip.png``  side-view snapshots of the vehicle and its z_B axis
                        (Fig. 9)
``top_view.png``        with a polygon fence or obstacles only: the x-y
                        plane with the polygon, the obstacles (grown by the
                        vehicle's radius, dashed) and the path flown
======================  ===================================================

Several vehicles (:func:`write_fleet_figures`): each vehicle's figures in
``<out>/<vehicle>/``, and in ``<out>/``:

======================  ===================================================
``fleet_top_view.png``  every vehicle's path in the fence, the vehicles at
                        the closest approach and a circle of radius D
                        around the first of the closest pair
``separation.png``      each pair's centre distance against time, D marked
======================  ===================================================

With a polygon fence or obstacles (``safe_set``, a
:class:`quad_cbf_ros.core.filter.safe_set.SafeSet`) the 3-D figure draws
the prism (floor and ceiling outlines and a vertical edge at every vertex)
and every sphere and pillar instead of the box; the user's geometry comes
from ``safe_set.geofence`` and ``safe_set.obstacles``, the grown one from
``safe_set.spheres`` and ``safe_set.cylinders``. The side views and the
position bounds use the prism's extent then. A box fence without obstacles
draws as before.

The figures are drawn on :class:`matplotlib.figure.Figure` objects rendered
by the Agg canvas, never through ``pyplot``: no display is needed, nothing
is registered in pyplot's figure manager and the process-wide backend is
left alone. A log with no rows raises ``ValueError`` instead of producing
empty figures.
"""

import os

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import MaxNLocator, MultipleLocator
import numpy as np

#: Resolution of every PNG written here.
DPI = 120
#: File names written by :func:`write_figures`, in order.
FIGURE_FILES = ('trajectory_3d.png', 'positions.png', 'inputs.png',
                'euler.png', 'attitude_strip.png')
#: Most points drawn per time series (longer series are strided).
MAX_SERIES_POINTS = 4000
#: Most points drawn on the 3-D trajectory line.
MAX_3D_POINTS = 1500
#: The top view, written with a polygon fence or obstacles.
TOP_VIEW_FILE = 'top_view.png'
_OBSTACLE_COLOR = '#e63946'
#: The multi-vehicle figures (:func:`write_fleet_figures`).
FLEET_TOP_VIEW_FILE = 'fleet_top_view.png'
SEPARATION_FILE = 'separation.png'
_VEHICLE_COLORS = ('#d62728', '#2ca02c', '#9467bd', '#ff7f0e', '#8c564b')
_FENCE_COLOR = '#1d5fa8'

_AXES = 'xyz'
_INPUT_LABELS = (r'$f_T$ (N)', r'$\tau_x$ (N m)', r'$\tau_y$ (N m)',
                 r'$\tau_z$ (N m)')
#: Filter statuses shaded on the input figure, with their colours.
_SHADED_STATUS = (('relaxed', '#f4a261', 'relaxed (slack > 0)'),
                  ('fallback', '#e63946', 'fallback'))
_NOM_COLOR = '#1f77b4'
_SAFE_COLOR = '#d62728'
_BOUND_COLOR = '#555555'
_ROTOR_COLORS = ('#2ca02c', '#9467bd', '#ff7f0e', '#8c564b')
_ZB_COLOR = '#f2c200'


# --------------------------------------------------------------- helpers

def _check_log(log):
    """Raise ValueError unless ``log`` has rows and consistent shapes."""
    n = len(log.t)
    if n == 0:
        raise ValueError('plots: the run log is empty (0 rows); refusing to '
                         'write empty figures')
    for name, cols in (('state', 13), ('u_nom', 4), ('u_safe', 4)):
        arr = np.asarray(getattr(log, name))
        if arr.shape != (n, cols):
            raise ValueError(f'plots: log.{name} has shape {arr.shape}, '
                             f'expected ({n}, {cols})')
    if len(log.status) != n:
        raise ValueError(f'plots: log.status has {len(log.status)} rows, '
                         f'expected {n}')
    return n


def _box_arrays(box):
    """Return (lo, hi) float arrays (3,) of a SafeBox-like object."""
    try:
        lo = np.asarray(box.min_m, dtype=float).reshape(3)
        hi = np.asarray(box.max_m, dtype=float).reshape(3)
    except (AttributeError, ValueError, TypeError):
        raise ValueError('plots: box must have min_m and max_m of 3 values '
                         f'(a SafeBox), got {box!r}') from None
    return lo, hi


def _limit_arrays(limits):
    """Return (u_min, u_max) arrays (4,) from VehicleParams or a pair, or None."""
    if limits is None:
        return None
    if hasattr(limits, 'u_min') and hasattr(limits, 'u_max'):
        lo, hi = limits.u_min, limits.u_max
    else:
        try:
            lo, hi = limits
        except (TypeError, ValueError):
            raise ValueError('plots: limits must be (u_min, u_max) or have '
                             f'u_min/u_max attributes, got {limits!r}') from None
    try:
        lo = np.asarray(lo, dtype=float).reshape(4)
        hi = np.asarray(hi, dtype=float).reshape(4)
    except ValueError:
        raise ValueError('plots: limits need 4 values each (f_T, tau_x, '
                         f'tau_y, tau_z), got {limits!r}') from None
    return lo, hi


def _stride_index(n, max_points):
    """Return indices 0..n-1 strided to at most ``max_points``, last kept."""
    if n <= max_points:
        return np.arange(n)
    step = int(np.ceil(n / max_points))
    idx = np.arange(0, n, step)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def _rotation_matrices(quats):
    """
    Body-to-world matrices (N, 3, 3) of (N, 4) xyzw quaternions.

    Same formula as :func:`quad_cbf_ros.core.model.rotation.rotation_matrix`,
    vectorised; the quaternions are normalised first.
    """
    q = np.asarray(quats, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    rot = np.empty((len(q), 3, 3))
    rot[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    rot[:, 0, 1] = 2.0 * (x * y - w * z)
    rot[:, 0, 2] = 2.0 * (x * z + w * y)
    rot[:, 1, 0] = 2.0 * (x * y + w * z)
    rot[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    rot[:, 1, 2] = 2.0 * (y * z - w * x)
    rot[:, 2, 0] = 2.0 * (x * z - w * y)
    rot[:, 2, 1] = 2.0 * (y * z + w * x)
    rot[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return rot


def euler_angles(quats):
    """
    Return unwrapped Z-Y-X Euler angles (N, 3) in rad of (N, 4) quaternions.

    Parameters
    ----------
    quats : array_like, shape (N, 4)
        Body-to-world unit quaternions (x, y, z, w).

    Returns
    -------
    ndarray, shape (N, 3)
        Columns roll, pitch, yaw, from the formula of
        :func:`quad_cbf_ros.core.model.rotation.euler_from_quaternion` followed by
        ``np.unwrap`` on each column. Unwrapping removes the 2 pi jumps of
        roll and yaw at +-180 deg, so a complete roll about x climbs through
        360 deg as one continuous line. Pitch lives in [-90, 90] deg and is
        never wrapped; a rotation through pitch +-90 deg (gimbal lock) shows
        as pitch turning back while roll and yaw both step by 180 deg.

    """
    q = np.asarray(quats, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.column_stack([np.unwrap(roll), np.unwrap(pitch), np.unwrap(yaw)])


def status_spans(t, status, value):
    """
    Return [(start, width), ...] time spans where ``status == value``.

    Row i is taken to hold from t[i] to t[i + 1] (zero-order hold; the last
    row lasts as long as the one before it), so an isolated row still gives
    a visible span.
    """
    t = np.asarray(t, dtype=float)
    mask = np.asarray(status).astype(str) == value
    if not mask.any():
        return []
    dt = float(t[-1] - t[-2]) if len(t) > 1 else 0.0
    t_end = np.append(t[1:], t[-1] + dt)
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    stops = np.flatnonzero(edges == -1) - 1
    return [(float(t[a]), float(t_end[b] - t[a])) for a, b in zip(starts, stops)]


def _new_figure(figsize, layout=None):
    fig = Figure(figsize=figsize, dpi=DPI, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    """Write ``fig`` to ``path`` as PNG, release it and return the path."""
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    os.makedirs(parent, exist_ok=True)
    fig.savefig(path, dpi=DPI, format='png')
    fig.clear()
    return path


def _pad_limits(lo, hi, frac=0.06, min_span=1e-3):
    span = max(hi - lo, min_span)
    mid = 0.5 * (lo + hi)
    half = 0.5 * span * (1.0 + 2.0 * frac)
    return mid - half, mid + half


def needs_geometry(safe_set):
    """Tell whether ``safe_set`` is more than a box: a polygon or obstacles."""
    return safe_set is not None and (safe_set.is_polygon
                                     or bool(safe_set.obstacle_names()))


def fence_geometry(safe_set):
    """
    Return the fence a figure draws, from a SafeSet.

    ``(vertices (N, 2), z_min, z_max)``: the user's polygon and floor and
    ceiling (``safe_set.geofence``), or the box's corners and z range when
    the fence is the box (as given, not shrunk by the vehicle's radius).
    """
    fence = safe_set.geofence
    if fence.is_polygon:
        verts = np.asarray(fence.polygon_xy_m, dtype=float).reshape(-1, 2)
        return verts, float(fence.z_min_m), float(fence.z_max_m)
    inset = safe_set.radius_m
    lo = np.asarray(safe_set.box.min_m, dtype=float) - inset
    hi = np.asarray(safe_set.box.max_m, dtype=float) + inset
    verts = np.array([(lo[0], lo[1]), (hi[0], lo[1]), (hi[0], hi[1]), (lo[0], hi[1])])
    return verts, float(lo[2]), float(hi[2])


def fence_extent(safe_set):
    """Return a SafeBox around the drawn fence (its bounding box)."""
    from .core.filter.barriers import SafeBox
    verts, z0, z1 = fence_geometry(safe_set)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    return SafeBox((float(lo[0]), float(lo[1]), z0), (float(hi[0]), float(hi[1]), z1))


def _pillar_range(safe_set, z_lo, z_hi):
    """Heights a pillar is drawn over: from the ground (or the floor) to the ceiling."""
    fence = safe_set.geofence
    bottom = min(float(fence.ground_z_m), z_lo) if fence.is_polygon else z_lo
    return bottom, z_hi


def draw_geometry_3d(ax, safe_set):
    """
    Draw the fence prism and the obstacles on a 3-D axis.

    Returns ``{'floor': Line3D, 'ceiling': Line3D, 'edges': [Line3D],
    'spheres': [surface], 'pillars': [surface]}``: the outlines closed
    (first vertex repeated), one vertical edge per vertex, one wireframe
    surface per obstacle at its own (not grown) radius.
    """
    verts, z0, z1 = fence_geometry(safe_set)
    ring = np.vstack([verts, verts[:1]])
    out = {'edges': [], 'spheres': [], 'pillars': []}
    (out['floor'],) = ax.plot(ring[:, 0], ring[:, 1], np.full(len(ring), z0),
                              color=_FENCE_COLOR, lw=1.0, ls='--', label='geofence')
    (out['ceiling'],) = ax.plot(ring[:, 0], ring[:, 1], np.full(len(ring), z1),
                                color=_FENCE_COLOR, lw=1.0, ls='--')
    for x, y in verts:
        (edge,) = ax.plot([x, x], [y, y], [z0, z1], color=_FENCE_COLOR, lw=0.8, ls='--')
        out['edges'].append(edge)
    u = np.linspace(0.0, 2.0 * np.pi, 25)
    v = np.linspace(0.0, np.pi, 13)
    first = True
    for s in safe_set.obstacles.spheres():
        cx, cy, cz, r = s
        xs = cx + r * np.outer(np.cos(u), np.sin(v))
        ys = cy + r * np.outer(np.sin(u), np.sin(v))
        zs = cz + r * np.outer(np.ones_like(u), np.cos(v))
        out['spheres'].append(ax.plot_wireframe(
            xs, ys, zs, color=_OBSTACLE_COLOR, lw=0.5, alpha=0.6,
            label='obstacle' if first else None))
        first = False
    bottom, top = _pillar_range(safe_set, z0, z1)
    for c in safe_set.obstacles.cylinders():
        cx, cy, r = c
        zz = np.linspace(bottom, top, 6)
        xs = cx + r * np.outer(np.cos(u), np.ones_like(zz))
        ys = cy + r * np.outer(np.sin(u), np.ones_like(zz))
        zs = np.outer(np.ones_like(u), zz)
        out['pillars'].append(ax.plot_wireframe(
            xs, ys, zs, color=_OBSTACLE_COLOR, lw=0.5, alpha=0.6,
            label='obstacle' if first else None))
        first = False
    return out


def draw_top_view(ax, safe_set, positions=None):
    """
    Draw the fence polygon, the obstacles and a path on an x-y axis.

    Returns ``{'fence': Line2D, 'kept_in': Line2D or None, 'obstacles':
    [Circle], 'grown': [Circle], 'path': Line2D or None}``: the polygon
    closed (first vertex repeated); with a vehicle radius > 0 the polygon
    the centre is kept in and each obstacle grown by the radius, dashed;
    a sphere drawn at its radius (its widest section), a pillar at its
    radius.
    """
    from matplotlib.patches import Circle
    verts, _, _ = fence_geometry(safe_set)
    ring = np.vstack([verts, verts[:1]])
    out = {'kept_in': None, 'obstacles': [], 'grown': [], 'path': None}
    (out['fence'],) = ax.plot(ring[:, 0], ring[:, 1], color=_FENCE_COLOR, lw=1.4,
                              label='geofence')
    grown = safe_set.radius_m > 0.0
    if grown:
        inner = np.vstack([safe_set.vertices_xy, safe_set.vertices_xy[:1]])
        (out['kept_in'],) = ax.plot(inner[:, 0], inner[:, 1], color=_FENCE_COLOR, lw=1.0,
                                    ls='--', label='kept in (radius)')
    user = ([(s[0:2], s[3]) for s in safe_set.obstacles.spheres()]
            + [(c[0:2], c[2]) for c in safe_set.obstacles.cylinders()])
    big = ([(c[0:2], r) for c, r in safe_set.spheres]
           + [(c, r) for c, r in safe_set.cylinders])
    for i, (c, r) in enumerate(user):
        patch = Circle((float(c[0]), float(c[1])), float(r), facecolor=_OBSTACLE_COLOR,
                       alpha=0.35, edgecolor=_OBSTACLE_COLOR,
                       label='obstacle' if i == 0 else None)
        ax.add_patch(patch)
        out['obstacles'].append(patch)
    if grown:
        for i, (c, r) in enumerate(big):
            patch = Circle((float(c[0]), float(c[1])), float(r), fill=False,
                           edgecolor=_OBSTACLE_COLOR, ls='--', lw=1.0,
                           label='kept out (radius)' if i == 0 else None)
            ax.add_patch(patch)
            out['grown'].append(patch)
    if positions is not None and len(positions):
        r = np.asarray(positions, dtype=float)
        idx = _stride_index(len(r), MAX_SERIES_POINTS)
        (out['path'],) = ax.plot(r[idx, 0], r[idx, 1], color=_SAFE_COLOR, lw=1.3,
                                 label='position')
        ax.plot(*r[0, 0:2], 'o', color='#2a9d8f', ms=5, label='start')
        ax.plot(*r[-1, 0:2], 'x', color='black', ms=6, label='end')
    return out


# --------------------------------------------------------------- figures

def plot_trajectory_3d(log, box, path, title=None, safe_set=None):
    """
    Plot the 3-D position and the safe box as a wireframe (Figs. 3, 6).

    With ``safe_set`` holding a polygon or obstacles (:func:`needs_geometry`)
    the prism and the obstacles are drawn instead of ``box``
    (:func:`draw_geometry_3d`).

    Parameters
    ----------
    log : RunLog
        The run; positions are ``log.state[:, 0:3]`` in m (world, z up).
    box : SafeBox
        Safe box drawn as its 12 edges.
    path : str or path-like
        Output PNG.
    title : str, optional
        Figure title (default 'Position of the quadrotor').
    safe_set : SafeSet, optional
        With a polygon or obstacles: drawn instead of ``box``.

    Returns
    -------
    str
        ``path``.

    Raises
    ------
    ValueError
        If the log is empty or the box malformed.

    """
    n = _check_log(log)
    lo, hi = _box_arrays(box)
    r = np.asarray(log.state[:, 0:3], dtype=float)
    idx = _stride_index(n, MAX_3D_POINTS)

    fig = _new_figure((7.0, 6.6))
    ax = fig.add_subplot(projection='3d')
    if needs_geometry(safe_set):
        draw_geometry_3d(ax, safe_set)
        ext = fence_extent(safe_set)
        lo, hi = np.asarray(ext.min_m), np.asarray(ext.max_m)
        lo[2] = min(lo[2], _pillar_range(safe_set, lo[2], hi[2])[0])
        for c, rad in ((s[0:3], s[3]) for s in safe_set.obstacles.spheres()):
            lo = np.minimum(lo, np.asarray(c) - rad)
            hi = np.maximum(hi, np.asarray(c) + rad)
    else:
        corners = np.array([[lo[0] if i & 1 == 0 else hi[0],
                             lo[1] if i & 2 == 0 else hi[1],
                             lo[2] if i & 4 == 0 else hi[2]] for i in range(8)])
        first = True
        for a in range(8):
            for bit in (1, 2, 4):
                b = a | bit
                if b == a:
                    continue
                seg = corners[[a, b]]
                ax.plot(seg[:, 0], seg[:, 1], seg[:, 2], color=_BOUND_COLOR,
                        lw=0.9, ls='--', label='safe box' if first else None)
                first = False
    ax.plot(r[idx, 0], r[idx, 1], r[idx, 2], color=_SAFE_COLOR, lw=1.3,
            label='position')
    ax.scatter(*r[0], color='#2a9d8f', s=30, depthshade=False, label='start',
               zorder=5)
    ax.scatter(*r[-1], color='black', marker='x', s=40, depthshade=False,
               label='end', zorder=5)

    vlo = np.minimum(lo, r.min(axis=0))
    vhi = np.maximum(hi, r.max(axis=0))
    pad = 0.04 * (vhi - vlo)
    vlo, vhi = vlo - pad, vhi + pad
    ax.set_xlim(vlo[0], vhi[0])
    ax.set_ylim(vlo[1], vhi[1])
    ax.set_zlim(vlo[2], vhi[2])
    ax.set_box_aspect(tuple(vhi - vlo), zoom=0.92)  # equal scale on x, y, z
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4 if axis is not ax.zaxis else 6))
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.set_zlabel('z (m)')
    ax.set_title(title or 'Position of the quadrotor')
    ax.legend(loc='upper left', fontsize=8, framealpha=0.8)
    fig.subplots_adjust(left=0.0, right=0.93, bottom=0.04, top=0.94)
    return _save(fig, path)


def plot_positions(log, box, path, title=None, bound_label='box bounds'):
    """
    Plot x, y, z against time with their box bounds dashed (Fig. 4).

    Parameters
    ----------
    log : RunLog
        The run.
    box : SafeBox
        Its min/max on each axis are drawn as dashed lines.
    path : str or path-like
        Output PNG.
    title : str, optional
        Figure title.
    bound_label : str
        Legend entry of the dashed lines.

    Returns
    -------
    str
        ``path``.

    """
    n = _check_log(log)
    lo, hi = _box_arrays(box)
    idx = _stride_index(n, MAX_SERIES_POINTS)
    t = np.asarray(log.t, dtype=float)[idx]
    r = np.asarray(log.state[:, 0:3], dtype=float)

    fig = _new_figure((8.0, 6.6))
    axes = fig.subplots(3, 1, sharex=True)
    for a, ax in enumerate(axes):
        ax.plot(t, r[idx, a], color=_SAFE_COLOR, lw=1.3, label='position')
        ax.axhline(hi[a], color=_BOUND_COLOR, ls='--', lw=1.0,
                   label=bound_label)
        ax.axhline(lo[a], color=_BOUND_COLOR, ls='--', lw=1.0)
        ax.set_ylim(*_pad_limits(min(lo[a], r[:, a].min()),
                                 max(hi[a], r[:, a].max())))
        ax.set_ylabel(f'{_AXES[a]} (m)')
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('t (s)')
    axes[-1].set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1e-3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc='upper right', ncol=2, fontsize=9,
               bbox_to_anchor=(0.98, 0.995), frameon=False)
    fig.suptitle(title or 'Position of the quadrotor', x=0.1, ha='left',
                 y=0.985)
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.08, top=0.92,
                        hspace=0.12)
    return _save(fig, path)


def plot_inputs(log, path, limits=None, title=None, rotors=None):
    """
    Plot nominal (dashed) and safe (solid) inputs against time (Figs. 5, 8).

    Four stacked axes: f_T (N), tau_x, tau_y, tau_z (N m, body frame); with
    ``rotors`` a fifth: the rotor thrusts ``A^-1 u`` of the safe command
    (N, one line per rotor) between the rotors' limits, which shows whether
    the vehicle's four rotors can make each command.
    Time spans where the filter status was 'relaxed' (the box constraint
    needed slack) or 'fallback' (no QP solution, a fallback command was
    used) are shaded in the background of every axis.

    Parameters
    ----------
    log : RunLog
        The run.
    path : str or path-like
        Output PNG.
    limits : VehicleParams or (u_min, u_max), optional
        Input box drawn as thin dotted lines. The vertical range is widened
        to a limit only when the limit is within one data span of the data
        or the input is constant (a far-away limit would flatten the
        curves); other limits are named above the axis as 'off scale'.
    title : str, optional
        Figure title.
    rotors : VehicleParams, optional
        The vehicle whose rotors make the commands (allocation and range).

    Returns
    -------
    str
        ``path``.

    """
    n = _check_log(log)
    lim = _limit_arrays(limits)
    idx = _stride_index(n, MAX_SERIES_POINTS)
    t_full = np.asarray(log.t, dtype=float)
    t = t_full[idx]
    u0 = np.asarray(log.u_nom, dtype=float)
    us = np.asarray(log.u_safe, dtype=float)
    spans = [(value, color, label, status_spans(t_full, log.status, value))
             for value, color, label in _SHADED_STATUS]
    min_width = 0.003 * float(t_full[-1] - t_full[0])

    fig = _new_figure((8.0, 10.2 if rotors is not None else 8.4))
    axes = fig.subplots(5 if rotors is not None else 4, 1, sharex=True)
    shown_limits = False
    for k, ax in enumerate(axes[:4]):
        for _, color, _, sp in spans:
            if sp:
                # at least 0.3 % of the time axis wide, so one row shows
                sp = [(a, max(w, min_width)) for a, w in sp]
                ax.broken_barh(sp, (0.0, 1.0), facecolors=color, alpha=0.35,
                               edgecolor='none',
                               transform=ax.get_xaxis_transform(), zorder=0)
        ax.plot(t, us[idx, k], color=_SAFE_COLOR, lw=1.3, label='safe $u$',
                zorder=3)
        ax.plot(t, u0[idx, k], color=_NOM_COLOR, lw=1.3, ls='--',
                label='nominal $u_0$', zorder=4)
        d_lo = float(min(u0[:, k].min(), us[:, k].min()))
        d_hi = float(max(u0[:, k].max(), us[:, k].max()))
        flat = d_hi - d_lo < 1e-9 * (1.0 + abs(d_lo) + abs(d_hi))
        if flat:  # constant input: centre it, ignore round-off noise
            d_lo = d_hi = 0.5 * (d_lo + d_hi)
        v_lo, v_hi = d_lo, d_hi
        if lim is not None:
            off = []
            for val, name in ((lim[0][k], 'min'), (lim[1][k], 'max')):
                # show a limit near the data, or any limit of a flat input
                if flat or d_lo - (d_hi - d_lo) <= val <= d_hi + (d_hi - d_lo):
                    ax.axhline(val, color=_BOUND_COLOR, lw=0.8, ls=':',
                               zorder=2)
                    shown_limits = True
                    v_lo, v_hi = min(v_lo, val), max(v_hi, val)
                else:
                    off.append(f'{name} {val:g}')
            if off:
                ax.text(1.0, 1.01, 'limits off scale: ' + ', '.join(off),
                        transform=ax.transAxes, ha='right', va='bottom',
                        fontsize=7, color=_BOUND_COLOR)
        if v_hi - v_lo < 1e-9:
            half = 0.1 * abs(v_lo) if abs(v_lo) > 1e-9 else 1.0
            v_lo, v_hi = v_lo - half, v_hi + half
        ax.set_ylim(*_pad_limits(v_lo, v_hi, frac=0.08))
        ax.set_ylabel(_INPUT_LABELS[k])
        ax.grid(alpha=0.3)
    if rotors is not None:
        ax = axes[4]
        f = us[idx] @ rotors.allocation_inverse().T
        for i in range(4):
            ax.plot(t, f[:, i], lw=1.0, color=_ROTOR_COLORS[i],
                    label=f'rotor {i + 1}')
        for val in (rotors.rotor_thrust_min_n, rotors.rotor_thrust_max_n):
            ax.axhline(val, color=_BOUND_COLOR, lw=0.8, ls=':', zorder=2)
        lo = min(float(f.min()), rotors.rotor_thrust_min_n)
        hi = max(float(f.max()), rotors.rotor_thrust_max_n)
        ax.set_ylim(*_pad_limits(lo, hi, frac=0.08))
        ax.set_ylabel('rotors, safe $u$\n$f_i$ (N)')
        ax.grid(alpha=0.3)
        ax.legend(loc='upper right', ncol=4, fontsize=7, frameon=False)
    axes[-1].set_xlabel('t (s)')
    axes[-1].set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1e-3)

    handles = [Line2D([], [], color=_NOM_COLOR, ls='--', lw=1.3),
               Line2D([], [], color=_SAFE_COLOR, lw=1.3)]
    labels = ['nominal $u_0$', 'safe $u$']
    if shown_limits:
        handles.append(Line2D([], [], color=_BOUND_COLOR, ls=':', lw=0.8))
        labels.append('input limits')
    for _, color, label, sp in spans:
        if sp:
            handles.append(Patch(facecolor=color, alpha=0.35))
            labels.append(label)
    fig.legend(handles, labels, loc='upper center', ncol=len(handles),
               fontsize=8, bbox_to_anchor=(0.55, 0.965), frameon=False)
    fig.suptitle(title or 'Control inputs', y=0.99)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.07, top=0.9,
                        hspace=0.2)
    fig.align_ylabels(axes)
    return _save(fig, path)


def plot_euler(log, path, title=None):
    """
    Plot roll, pitch and yaw in degrees against time (Fig. 7).

    The angles are the Z-Y-X Euler angles of the package (``R = Rz(yaw)
    Ry(pitch) Rx(roll)``), each unwrapped with ``np.unwrap`` over the full
    log before any striding, so a complete roll about x is one continuous
    line through +-180 deg and beyond (see :func:`euler_angles` for what
    happens at pitch +-90 deg).

    Parameters
    ----------
    log : RunLog
        The run.
    path : str or path-like
        Output PNG.
    title : str, optional
        Figure title.

    Returns
    -------
    str
        ``path``.

    """
    n = _check_log(log)
    ang = np.degrees(euler_angles(log.state[:, 6:10]))
    idx = _stride_index(n, MAX_SERIES_POINTS)
    t = np.asarray(log.t, dtype=float)[idx]

    fig = _new_figure((8.0, 6.6))
    axes = fig.subplots(3, 1, sharex=True)
    names = (r'roll $\phi$ (deg)', r'pitch $\theta$ (deg)',
             r'yaw $\psi$ (deg)')
    for k, ax in enumerate(axes):
        ax.plot(t, ang[idx, k], color=('#1f77b4', '#2a9d8f', '#7b2cbf')[k],
                lw=1.3)
        a_lo, a_hi = float(ang[:, k].min()), float(ang[:, k].max())
        ax.set_ylim(*_pad_limits(a_lo, a_hi, min_span=2.0))
        if a_hi - a_lo > 200.0:
            ax.yaxis.set_major_locator(MultipleLocator(
                180.0 if a_hi - a_lo < 1500.0 else 360.0))
        ax.set_ylabel(names[k])
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('t (s)')
    axes[-1].set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1e-3)
    fig.suptitle(title or 'Euler angles (Z-Y-X, unwrapped)', x=0.1,
                 ha='left', y=0.985)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.08, top=0.93,
                        hspace=0.12)
    return _save(fig, path)


def _strip_plane(r, zb, lo, hi):
    """
    Pick the horizontal axis (0 = x, 1 = y) of the side view.

    The one along which the position moves more (relative to the box); on a
    tie (e.g. a hover) the one along which z_B swings more.
    """
    ext = np.maximum(hi - lo, 1e-9)
    move = np.ptp(r[:, :2], axis=0) / ext[:2]
    if abs(move[0] - move[1]) > 1e-3:
        return int(np.argmax(move))
    return int(np.argmax(np.ptp(zb[:, :2], axis=0)))


def _snapshot_rows(quats, n_snapshots):
    """Return the row indices of the snapshots (see plot_attitude_strip)."""
    q = np.asarray(quats, dtype=float)
    n = len(q)
    cos_tilt = 1.0 - 2.0 * (q[:, 0] ** 2 + q[:, 1] ** 2)
    over = np.nonzero(cos_tilt < 0.0)[0]
    lo, hi = 0, n - 1
    if len(over):
        upright = cos_tilt > np.cos(np.radians(20.0))
        before = np.nonzero(upright[:over[0]])[0]
        after = np.nonzero(upright[over[0]:])[0]
        lo = int(before[-1]) if len(before) else 0
        hi = int(over[0] + after[0]) if len(after) else n - 1
    return np.unique(np.round(np.linspace(lo, hi, n_snapshots)).astype(int))


def plot_attitude_strip(log, box, path, n_snapshots=8, title=None,
                        arm_length_m=None):
    """
    Draw side-view snapshots of the vehicle (Fig. 9).

    When the vehicle turns past 90 deg at some point, the panels span the
    first such manoeuvre (from the last upright sample before it to the
    first upright one after it), so the strip shows a roll; otherwise they
    are spread evenly over the run.

    Each panel is an orthographic side view (x-z or y-z, whichever plane
    the horizontal motion is in) with the safe box, the path flown so far
    (faint), the vehicle as a cross of arms projected on the plane (the
    +x_B arm red, the others black) and its z_B axis as a yellow arrow, as
    in the paper. The time is in each panel's title.

    Parameters
    ----------
    log : RunLog
        The run.
    box : SafeBox
        Drawn as a rectangle.
    path : str or path-like
        Output PNG.
    n_snapshots : int
        Number of panels (>= 1), at ``linspace`` indices over the first
        roll, or over the whole log (first and last row included).
    title : str, optional
        Figure title.
    arm_length_m : float, optional
        Drawn arm length in m; default 6 % of the larger box side in the
        view, so the vehicle stays visible in any box (it is not to scale).

    Returns
    -------
    str
        ``path``.

    """
    n = _check_log(log)
    n_snapshots = int(n_snapshots)
    if n_snapshots < 1:
        raise ValueError(f'n_snapshots: expected >= 1, got {n_snapshots}')
    lo, hi = _box_arrays(box)
    r = np.asarray(log.state[:, 0:3], dtype=float)
    t = np.asarray(log.t, dtype=float)
    idx = _snapshot_rows(log.state[:, 6:10], n_snapshots)
    rot = _rotation_matrices(log.state[idx, 6:10])
    h = _strip_plane(r, _rotation_matrices(
        log.state[_stride_index(n, 2000), 6:10])[:, :, 2], lo, hi)
    hname = _AXES[h]

    vlo = np.minimum([lo[h], lo[2]], [r[:, h].min(), r[:, 2].min()])
    vhi = np.maximum([hi[h], hi[2]], [r[:, h].max(), r[:, 2].max()])
    arm = float(arm_length_m) if arm_length_m else 0.06 * float(max(vhi - vlo))
    pad = 0.05 * (vhi - vlo) + 1.6 * arm
    vlo, vhi = vlo - pad, vhi + pad

    ncols = min(len(idx), 4)
    nrows = int(np.ceil(len(idx) / ncols))
    aspect = (vhi[1] - vlo[1]) / (vhi[0] - vlo[0])
    pw = 2.6
    ph = float(np.clip(pw * aspect, 1.6, 5.5))
    fig = _new_figure((pw * ncols + 0.6, ph * nrows + 1.0),
                      layout='constrained')
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    trail = _stride_index(n, 2000)
    for j, ax in enumerate(axes):
        if j >= len(idx):
            ax.set_visible(False)
            continue
        i = idx[j]
        c = r[i]
        ax.add_patch(Rectangle((lo[h], lo[2]), hi[h] - lo[h], hi[2] - lo[2],
                               fill=False, ec=_BOUND_COLOR, ls='--', lw=1.0))
        past = trail[trail <= i]
        ax.plot(r[past, h], r[past, 2], color='#9aa5b1', lw=0.8)
        rm = rot[j]
        for col, sign, color in ((0, 1.0, _SAFE_COLOR), (0, -1.0, 'black'),
                                 (1, 1.0, 'black'), (1, -1.0, 'black')):
            tip = c + sign * arm * rm[:, col]
            ax.plot([c[h], tip[h]], [c[2], tip[2]], color=color, lw=2.0,
                    solid_capstyle='round', zorder=4)
            ax.plot(tip[h], tip[2], 'o', color=color, ms=3.5, zorder=4)
        zb = 1.5 * arm * rm[:, 2]
        ax.annotate('', xy=(c[h] + zb[h], c[2] + zb[2]), xytext=(c[h], c[2]),
                    arrowprops={'arrowstyle': '-|>', 'color': _ZB_COLOR,
                                'lw': 2.2, 'mutation_scale': 12,
                                'shrinkA': 0, 'shrinkB': 0},
                    zorder=5)
        ax.set_xlim(vlo[0], vhi[0])
        ax.set_ylim(vlo[1], vhi[1])
        ax.set_aspect('equal', adjustable='box')
        ax.set_title(f't = {t[i]:.2f} s', fontsize=9)
        ax.tick_params(labelsize=7)
        ax.xaxis.set_major_locator(MaxNLocator(4, steps=[1, 2, 5, 10]))
        ax.yaxis.set_major_locator(MaxNLocator(6))
        if j % ncols == 0:
            ax.set_ylabel('z (m)', fontsize=8)
        if j // ncols == nrows - 1 or j + ncols >= len(idx):
            ax.set_xlabel(f'{hname} (m)', fontsize=8)
    handles = [Line2D([], [], color=_SAFE_COLOR, lw=2.0),
               Line2D([], [], color='black', lw=2.0),
               Line2D([], [], color=_ZB_COLOR, lw=2.2, marker='>', ms=6),
               Line2D([], [], color=_BOUND_COLOR, ls='--', lw=1.0),
               Line2D([], [], color='#9aa5b1', lw=0.8)]
    labels = ['+$x_B$ arm', 'other arms', '$z_B$ axis', 'safe box',
              'path so far']
    fig.legend(handles, labels, loc='outside lower center', ncol=5,
               fontsize=8, frameon=False)
    fig.suptitle(title or f'Attitude snapshots ({hname}-z side view, '
                 'arms not to scale)', fontsize=11)
    return _save(fig, path)


def plot_top_view(log, safe_set, path, title=None):
    """
    Plot the x-y plane: the fence polygon, the obstacles and the path.

    Drawn by :func:`draw_top_view` (with a vehicle radius > 0 the polygon
    the centre is kept in and the grown obstacles dashed), equal scale on
    x and y.

    Parameters
    ----------
    log : RunLog
        The run.
    safe_set : SafeSet
        The fence and obstacles (``Scenario.safe_set()``).
    path : str or path-like
        Output PNG.
    title : str, optional
        Figure title.

    Returns
    -------
    str
        ``path``.

    """
    _check_log(log)
    r = np.asarray(log.state[:, 0:3], dtype=float)
    fig = _new_figure((7.0, 6.6))
    ax = fig.add_subplot()
    draw_top_view(ax, safe_set, r)
    ax.set_aspect('equal', adjustable='datalim')
    ax.autoscale_view()
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8, framealpha=0.8)
    ax.set_title(title or 'Top view')
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.08, top=0.93)
    return _save(fig, path)


def write_figures(log, box, out_dir, scenario_name, limits=None, rotors=None,
                  safe_set=None):
    """
    Write the five figures of a run into ``out_dir`` (six with a polygon or obstacles).

    Parameters
    ----------
    log : RunLog
        The run (must have rows).
    box : SafeBox
        The safe box of the filter.
    out_dir : str or path-like
        Directory, created if missing.
    scenario_name : str
        Put in the figure titles.
    limits : VehicleParams or (u_min, u_max), optional
        Input limits for the input figure.
    rotors : VehicleParams, optional
        Adds the rotor-thrust panel to the input figure.
    safe_set : SafeSet, optional
        ``Scenario.safe_set()``: with a polygon fence or obstacles the 3-D
        figure draws them, the side views and position bounds use the
        fence's extent, and :data:`TOP_VIEW_FILE` is written too.

    Returns
    -------
    list of str
        Paths, in the order of :data:`FIGURE_FILES` (then the top view).

    Raises
    ------
    ValueError
        If the log is empty (nothing is written then).

    """
    _check_log(log)
    _box_arrays(box)
    _limit_arrays(limits)
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    p = [os.path.join(out_dir, name) for name in FIGURE_FILES]
    s = str(scenario_name)
    geometry = needs_geometry(safe_set)
    extent = fence_extent(safe_set) if geometry else box
    paths = [
        plot_trajectory_3d(log, box, p[0], title=f'{s}: position',
                           safe_set=safe_set if geometry else None),
        plot_positions(log, extent, p[1], title=f'{s}: position against time',
                       bound_label='fence extent' if geometry else 'box bounds'),
        plot_inputs(log, p[2], limits=limits, title=f'{s}: control inputs',
                    rotors=rotors),
        plot_euler(log, p[3],
                   title=f'{s}: Euler angles (Z-Y-X, unwrapped)'),
        plot_attitude_strip(log, extent, p[4], title=f'{s}: attitude snapshots'),
    ]
    if geometry:
        paths.append(plot_top_view(log, safe_set, os.path.join(out_dir, TOP_VIEW_FILE),
                                   title=f'{s}: top view'))
    return paths


def _closest(logs):
    """Return (tick time, pair, distance) of the closest approach."""
    from .core.scenarios.metrics import separations
    t, pairs, d = separations(logs)
    if not len(t) or not pairs:
        raise ValueError('the vehicles share no tick to measure a separation')
    k, p = np.unravel_index(int(np.argmin(d)), d.shape)
    return float(t[k]), pairs[p], float(d[k, p])


def plot_fleet_top_view(logs, safe_set, separation_m, path, title=None):
    """
    Plot the x-y plane with every vehicle's path and the closest approach.

    ``logs``: {vehicle name: RunLog}. The fence (:func:`draw_top_view`),
    each path in its own colour with its start (o) and end (x), the
    vehicles' positions at the closest approach (filled dots, joined) and
    the circle of radius ``separation_m`` (D) around the first of the pair:
    the other's centre must stay outside it.
    """
    from matplotlib.patches import Circle
    for lg in logs.values():
        _check_log(lg)
    t_c, pair, dist = _closest(logs)
    fig = _new_figure((7.0, 6.6))
    ax = fig.add_subplot()
    draw_top_view(ax, safe_set)
    at = {}
    for i, (name, lg) in enumerate(logs.items()):
        r = np.asarray(lg.state[:, 0:3], dtype=float)
        color = _VEHICLE_COLORS[i % len(_VEHICLE_COLORS)]
        idx = _stride_index(len(r), MAX_SERIES_POINTS)
        ax.plot(r[idx, 0], r[idx, 1], color=color, lw=1.3, label=name)
        ax.plot(*r[0, 0:2], 'o', color=color, ms=5, mfc='white')
        ax.plot(*r[-1, 0:2], 'x', color=color, ms=6)
        k = int(np.argmin(np.abs(lg.t - t_c)))
        at[name] = r[k, 0:2]
        ax.plot(*at[name], 'o', color=color, ms=7)
    a, b = at[pair[0]], at[pair[1]]
    ax.plot([a[0], b[0]], [a[1], b[1]], color='black', lw=0.8)
    ax.add_patch(Circle((float(a[0]), float(a[1])), float(separation_m), fill=False,
                        edgecolor='black', ls=':', lw=1.2,
                        label=f'D = {separation_m:g} m at the closest approach'))
    ax.set_aspect('equal', adjustable='datalim')
    ax.autoscale_view()
    ax.set_xlabel('x (m)')
    ax.set_ylabel('y (m)')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8, framealpha=0.8)
    ax.set_title(title or f'Top view: closest approach {dist:.3f} m at {t_c:.2f} s')
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.08, top=0.93)
    return _save(fig, path)


def plot_separation(logs, separation_m, path, title=None):
    """Plot each pair's centre distance against time, with D marked."""
    from .core.scenarios.metrics import separations
    for lg in logs.values():
        _check_log(lg)
    t, pairs, d = separations(logs)
    if not len(t) or not pairs:
        raise ValueError('the vehicles share no tick to measure a separation')
    t_c, _, dist = _closest(logs)
    fig = _new_figure((8.0, 4.2))
    ax = fig.add_subplot()
    idx = _stride_index(len(t), MAX_SERIES_POINTS)
    for j, (a, b) in enumerate(pairs):
        ax.plot(t[idx], d[idx, j], color=_VEHICLE_COLORS[j % len(_VEHICLE_COLORS)],
                lw=1.3, label=f'|r_{a} - r_{b}|')
    ax.axhline(separation_m, color=_BOUND_COLOR, ls='--', lw=1.0,
               label=f'D = {separation_m:g} m')
    ax.plot([t_c], [dist], 'o', color='black', ms=5,
            label=f'closest: {dist:.3f} m at {t_c:.2f} s')
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel('t (s)')
    ax.set_ylabel('centre distance (m)')
    ax.grid(alpha=0.3)
    ax.legend(loc='best', fontsize=8, framealpha=0.8)
    ax.set_title(title or 'Separation of the vehicles')
    fig.subplots_adjust(left=0.09, right=0.97, bottom=0.13, top=0.9)
    return _save(fig, path)


def write_fleet_figures(logs, safe_set, separation_m, out_dir, scenario_name):
    """
    Write the two multi-vehicle figures into ``out_dir``; return their paths.

    :data:`FLEET_TOP_VIEW_FILE` and :data:`SEPARATION_FILE` (the vehicles'
    own figures are :func:`write_figures`' in their directories).
    """
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    s = str(scenario_name)
    return [plot_fleet_top_view(logs, safe_set, separation_m,
                                os.path.join(out_dir, FLEET_TOP_VIEW_FILE),
                                title=None),
            plot_separation(logs, separation_m, os.path.join(out_dir, SEPARATION_FILE),
                            title=f'{s}: separation of the vehicles')]
