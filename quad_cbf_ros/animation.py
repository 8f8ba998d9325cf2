"""
An animated GIF of a run: the vehicle flying in its safe box, from the log.

:func:`write_animation` draws two views side by side:

* left, a fixed 3-D view of the safe box (dashed edges), the path flown so
  far and its shadow on the floor;
* right, a close-up side view (x-z or y-z, the plane the vehicle moves in,
  as the attitude strip picks it) framing the whole path, with the box's
  faces where they come into view;

and in both the vehicle as the paper's Fig. 7 draws it: a cross of arms
(the +x_B arm red), a rotor disc at the end of each arm in the body x-y
plane and the z_B axis as a yellow arrow, all from the log's body-to-world
quaternions. Each frame says the simulation time and the filter's status.

Frames are taken every ``1 / fps`` simulated seconds and played at ``fps``,
so the GIF runs in real time; a run too long for ``max_frames`` is sampled
more sparsely and played faster, and it says how much. The vehicle is not to
scale (so it stays visible in any box).

Rendering: matplotlib's Agg canvas on a :class:`~matplotlib.figure.Figure`
(no pyplot, no display). The axes, the box and the shadow are drawn once;
each frame restores that background and draws only what moves, then the
frames share one palette and Pillow (which comes with matplotlib) writes
the GIF, as :class:`matplotlib.animation.PillowWriter` does, minus its full
redraw and its palette per frame, keeping of each frame only the pixels that
changed. A 20 s run at the default 10 frames per second renders in a few
seconds into about 0.5 MB.
"""

import os

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from .plots import _box_arrays, _check_log, _rotation_matrices, _strip_plane

#: frames per simulated second and per second of playback (10: GIF frame
#: durations are whole centiseconds, so 10 fps plays exactly in real time)
DEFAULT_FPS = 10.0
#: at most this many frames; a longer run is sampled more sparsely
DEFAULT_MAX_FRAMES = 300
#: height of the GIF, pixels (the width is about twice that)
DEFAULT_HEIGHT_PX = 380
#: colours of the shared palette (index 255, never a colour, marks the
#: pixels a frame leaves unchanged)
PALETTE_COLOURS = 96
_UNCHANGED = 255

_DPI = 100
_ARM_COLOR = '#1b1b1b'
_FRONT_COLOR = '#d62728'
_ROTOR_COLOR = '#3d6cb9'
_ZB_COLOR = '#f2c200'
_BOX_COLOR = '#555555'
_PATH_COLOR = '#2a9d8f'
_SHADOW_COLOR = '#b8c2cc'
_STATUS_COLOR = {'relaxed': '#e76f51', 'fallback': '#d62728', 'stale': '#d62728',
                 'no_command': '#d62728'}
_ROTOR_POINTS = 20
#: most points of the drawn path
_PATH_POINTS = 1500


def frame_rows(t, fps=DEFAULT_FPS, max_frames=DEFAULT_MAX_FRAMES):
    """
    Return the log rows shown as frames, and the simulated time per frame.

    Parameters
    ----------
    t : array_like (n,)
        The log's times, s, increasing.
    fps : float
        Frames per simulated second (> 0).
    max_frames : int
        Most frames (>= 2); a longer run is sampled every
        ``duration / (max_frames - 1)`` s instead of every ``1 / fps`` s.

    Returns
    -------
    rows : numpy.ndarray of int
        Increasing row indices, the first row first: the first row at or
        after each sampling instant ``t[0] + k * step`` up to ``t[-1]``
        (duplicates, where the log is sparser than the frames, removed).
    step_s : float
        Simulated seconds between frames.

    """
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        raise ValueError('animation: the run log is empty')
    if not fps > 0:
        raise ValueError(f'fps: expected > 0, got {fps!r}')
    if int(max_frames) < 2:
        raise ValueError(f'max_frames: expected >= 2, got {max_frames!r}')
    span = float(t[-1] - t[0])
    step = 1.0 / float(fps)
    if span / step + 1 > int(max_frames):
        step = span / (int(max_frames) - 1)
    count = int(np.floor(span / step + 1e-9)) + 1
    instants = t[0] + step * np.arange(count)
    rows = np.searchsorted(t, instants - 1e-9 * max(1.0, span), side='left')
    return np.unique(np.minimum(rows, len(t) - 1)), step


def _box_segments(lo, hi):
    """Return the 12 edges of the box as a (12, 2, 3) array."""
    corners = np.array([[(hi if i & bit else lo)[a] for a, bit in enumerate((1, 2, 4))]
                        for i in range(8)])
    return np.array([(corners[a], corners[a | bit]) for bit in (1, 2, 4)
                     for a in range(8) if not a & bit])


def _polyline(pieces):
    """Join 3-D point lists into one (m, 3) array with NaN breaks."""
    gap = np.full((1, 3), np.nan)
    out = []
    for p in pieces:
        out += [np.asarray(p, dtype=float), gap]
    return np.concatenate(out[:-1])


def vehicle_geometry(position_m, rotation, arm_m):
    """
    Return the drawn vehicle: arm, rotor and z_B arrow polylines (world frame).

    Parameters
    ----------
    position_m : array_like (3,)
        Centre, m.
    rotation : array_like (3, 3)
        Body-to-world rotation matrix.
    arm_m : float
        Drawn arm length, m.

    Returns
    -------
    dict
        ``front`` (the +x_B arm), ``arms`` (the other three), ``rotors``
        (four discs of radius 0.45 arm at the arm tips, in the body x-y
        plane) and ``z_axis`` (shaft and head, 1.6 arm long), each an
        (m, 3) array of points with NaN between separate pieces.

    """
    c = np.asarray(position_m, dtype=float)
    rot = np.asarray(rotation, dtype=float)
    xb, yb, zb = rot[:, 0], rot[:, 1], rot[:, 2]
    tips = [c + arm_m * xb, c - arm_m * xb, c + arm_m * yb, c - arm_m * yb]
    theta = np.linspace(0.0, 2.0 * np.pi, _ROTOR_POINTS + 1)[:, None]
    ring = 0.45 * arm_m * (np.cos(theta) * xb + np.sin(theta) * yb)
    top = c + 1.6 * arm_m * zb
    back = top - 0.4 * arm_m * zb
    head = [[top, back + 0.18 * arm_m * d] for d in (xb, -xb, yb, -yb)]
    return {'front': np.array([c, tips[0]]),
            'arms': _polyline([[c, tip] for tip in tips[1:]]),
            'rotors': _polyline([tip + ring for tip in tips]),
            'z_axis': _polyline([[c, top]] + head)}


def _vehicle_artists(ax, three_d):
    """Create the (animated) line artists of the vehicle on ``ax``."""
    empty = ([], [], []) if three_d else ([], [])
    style = {'rotors': (_ROTOR_COLOR, 1.1), 'arms': (_ARM_COLOR, 2.0),
             'front': (_FRONT_COLOR, 2.4), 'z_axis': (_ZB_COLOR, 2.2)}   # drawn in order
    return {name: ax.plot(*empty, color=color, lw=lw, animated=True,
                          solid_capstyle='round')[0]
            for name, (color, lw) in style.items()}


def _closeup_limits(r, h, arm):
    """Return the square (h, z) window of the side view around the whole path."""
    pts = r[:, [h, 2]]
    mid = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    half = 0.5 * float(np.ptp(pts, axis=0).max()) + 2.2 * arm
    return np.stack([mid - half, mid + half], axis=1)


def _palette_image(frames):
    """Return a P image whose palette covers the colours of a sample of frames."""
    from PIL import Image
    pick = frames[::max(1, len(frames) // 8)][:8] + [frames[-1]]
    w, h = pick[0].size
    sheet = Image.new('RGB', (w, h * len(pick)))
    for k, im in enumerate(pick):
        sheet.paste(im, (0, h * k))
    return sheet.quantize(colors=PALETTE_COLOURS, method=Image.Quantize.MEDIANCUT)


def write_animation(log, box, path, fps=DEFAULT_FPS, max_frames=DEFAULT_MAX_FRAMES,
                    title=None, height_px=DEFAULT_HEIGHT_PX):
    """
    Write an animated GIF of the vehicle in the box.

    Parameters
    ----------
    log : RunLog
        The run (with rows).
    box : SafeBox
        The safe box.
    path : str or path-like
        Output GIF (its directory is created).
    fps : float
        Frames per simulated second, and of playback.
    max_frames : int
        Most frames (see :func:`frame_rows`).
    title : str, optional
        Title above the views.
    height_px : int
        Height of the GIF, pixels; it is about twice as wide.

    Returns
    -------
    int
        The number of frames written (``len(frame_rows(log.t, ...)[0])``).

    Raises
    ------
    ValueError
        If the log is empty (nothing is written then).

    """
    from PIL import Image
    n = _check_log(log)
    lo, hi = _box_arrays(box)
    rows, step = frame_rows(log.t, fps, max_frames)
    r = np.asarray(log.state[:, 0:3], dtype=float)
    t = np.asarray(log.t, dtype=float)
    rot = _rotation_matrices(log.state[rows, 6:10])
    speed = step * float(fps)

    # the 3-D overview: box and path, the vehicle 6 % of the largest side
    vlo, vhi = np.minimum(lo, r.min(axis=0)), np.maximum(hi, r.max(axis=0))
    arm3 = 0.06 * float((vhi - vlo).max())
    pad = 0.04 * (vhi - vlo) + 1.8 * arm3
    lim3 = np.stack([vlo - pad, vhi + pad], axis=1)
    # the close-up side view: the whole path, the vehicle 12 % of it
    h = _strip_plane(r, _rotation_matrices(log.state[::max(1, n // 2000), 6:10])[:, :, 2],
                     lo, hi)
    reach = max(float(np.ptp(r[:, [h, 2]], axis=0).max()), 0.5)
    arm2 = 0.12 * reach
    lim2 = _closeup_limits(r, h, arm2)

    size = (2.0 * height_px / _DPI, height_px / _DPI)
    fig = Figure(figsize=size, dpi=_DPI)
    canvas = FigureCanvasAgg(fig)
    ax3 = fig.add_axes([-0.03, 0.03, 0.56, 0.87], projection='3d')
    for setter, (a, b) in zip((ax3.set_xlim, ax3.set_ylim, ax3.set_zlim), lim3):
        setter(a, b)
    ax3.set_box_aspect(lim3[:, 1] - lim3[:, 0])
    ax3.view_init(elev=18.0, azim=-62.0)
    for name, label in zip('xyz', (ax3.set_xlabel, ax3.set_ylabel, ax3.set_zlabel)):
        label(f'{name} (m)', fontsize=7, labelpad=-6)
    ax3.tick_params(labelsize=6, pad=-2)
    for a, b in _box_segments(lo, hi):
        ax3.plot(*zip(a, b), color=_BOX_COLOR, ls='--', lw=0.8)
    floor = lim3[2, 0]
    every = max(1, n // 3000)
    ax3.plot(r[::every, 0], r[::every, 1], np.full(len(r[::every]), floor),
             color=_SHADOW_COLOR, lw=0.6)
    path3, = ax3.plot([], [], [], color=_PATH_COLOR, lw=1.0, animated=True)
    spot, = ax3.plot([], [], [], 'o', color='#6c757d', ms=3, animated=True)
    parts3 = _vehicle_artists(ax3, True)

    ax2 = fig.add_axes([0.6, 0.16, 0.37, 0.7])
    ax2.set_xlim(*lim2[0])
    ax2.set_ylim(*lim2[1])
    ax2.set_aspect('equal', adjustable='box')
    ax2.set_xlabel(f'{"xyz"[h]} (m)', fontsize=7)
    ax2.set_ylabel('z (m)', fontsize=7)
    ax2.tick_params(labelsize=6)
    ax2.set_title(f'close-up, {"xyz"[h]}-z side view', fontsize=8)
    from matplotlib.patches import Rectangle
    ax2.add_patch(Rectangle((lo[h], lo[2]), hi[h] - lo[h], hi[2] - lo[2], fill=False,
                            ec=_BOX_COLOR, ls='--', lw=1.0))
    ax2.plot(r[::every, h], r[::every, 2], color=_SHADOW_COLOR, lw=0.6)
    path2, = ax2.plot([], [], color=_PATH_COLOR, lw=1.0, animated=True)
    parts2 = _vehicle_artists(ax2, False)

    fig.suptitle(title or 'The vehicle in the safe box', fontsize=9, y=0.985)
    clock = fig.text(0.02, 0.91, '', fontsize=8, family='monospace', animated=True)
    state = fig.text(0.56, 0.91, '', fontsize=8, ha='right', animated=True)
    notes = 'red: +x_B arm, yellow: z_B axis, not to scale'
    if abs(speed - 1.0) > 1e-6:
        notes += f'; {speed:.1f}x real time'
    fig.text(0.985, 0.012, notes, fontsize=6, ha='right', color='#555555')

    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    frames = []
    for j, i in enumerate(rows):
        canvas.restore_region(background)
        past = r[np.append(np.arange(0, i, max(1, i // _PATH_POINTS)), i)]
        path3.set_data_3d(past[:, 0], past[:, 1], past[:, 2])
        spot.set_data_3d([r[i, 0]], [r[i, 1]], [floor])
        path2.set_data(past[:, h], past[:, 2])
        for name, pts in vehicle_geometry(r[i], rot[j], arm3).items():
            parts3[name].set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])
        for name, pts in vehicle_geometry(r[i], rot[j], arm2).items():
            parts2[name].set_data(pts[:, h], pts[:, 2])
        clock.set_text(f't = {t[i]:6.2f} s')
        status = str(log.status[i])
        state.set_text(f'filter: {status}')
        state.set_color(_STATUS_COLOR.get(status, '#1b1b1b'))
        for artist in [path3, spot, *parts3.values()]:
            ax3.draw_artist(artist)
        for artist in [path2, *parts2.values()]:
            ax2.draw_artist(artist)
        fig.draw_artist(clock)
        fig.draw_artist(state)
        frames.append(Image.frombuffer('RGBA', canvas.get_width_height(),
                                       bytes(canvas.buffer_rgba()), 'raw', 'RGBA', 0, 1)
                      .convert('RGB'))
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    _save_gif(frames, path, duration_ms=int(round(1000.0 / fps)))
    return len(rows)


def _save_gif(frames, path, duration_ms):
    """
    Write RGB frames as a looping GIF with one palette and frame deltas.

    Every frame after the first keeps only the pixels that changed; the
    others are transparent over the previous frame (disposal 1), which
    makes the file about ten times smaller than whole frames.
    """
    from PIL import Image
    palette = _palette_image(frames)
    indexed = [np.asarray(im.quantize(palette=palette, dither=Image.Dither.NONE))
               for im in frames]
    colours = palette.getpalette()
    out = []
    for k, pixels in enumerate(indexed):
        if k:
            pixels = pixels.copy()
            pixels[indexed[k - 1] == pixels] = _UNCHANGED
        im = Image.fromarray(pixels, 'P')
        im.putpalette(colours)
        out.append(im)
    out[0].save(path, save_all=True, append_images=out[1:], duration=duration_ms,
                loop=0, transparency=_UNCHANGED, disposal=1, optimize=False)
