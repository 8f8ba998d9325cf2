"""The animated GIF of a run: frame count, timing, the vehicle moving, the CLI."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from quad_cbf_ros import animation  # noqa: I100
from quad_cbf_ros.core.filter.barriers import SafeBox
from quad_cbf_ros.core.model.rotation import quaternion_from_euler, rotation_matrix
from quad_cbf_ros.core.scenarios.runlog import RunLog

Image = pytest.importorskip('PIL.Image')

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BOX = SafeBox((-4.0, -4.0, 2.0), (4.0, 4.0, 13.0))


def roll_log(duration_s=2.0, rate_hz=200.0):
    """One roll about y while moving along x: a 200 Hz log."""
    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    pitch = 2.0 * math.pi * t / t[-1]
    state = np.zeros((n, 13))
    state[:, 0] = np.linspace(-1.0, 1.0, n)
    state[:, 2] = 8.0 + 0.5 * np.sin(pitch)
    state[:, 6:10] = [quaternion_from_euler(0.0, p, 0.0) for p in pitch]
    u = np.tile([19.67, 0.0, -5.13, 0.0], (n, 1))
    status = np.array(['active'] * n, dtype=object)
    status[100:150] = 'relaxed'
    return RunLog(t, state, u, u.copy(), np.zeros(n), status, np.full(n, np.nan))


def read_gif(path):
    """Return (frames as RGB arrays, durations ms, loop) of a GIF."""
    with Image.open(path) as im:
        assert im.format == 'GIF'
        frames, durations = [], []
        for k in range(im.n_frames):
            im.seek(k)
            durations.append(im.info['duration'])
            frames.append(np.asarray(im.convert('RGB')))
        return frames, durations, im.info.get('loop')


def test_frame_rows():
    t = np.arange(400) / 200.0                    # 0 .. 1.995 s
    rows, step = animation.frame_rows(t, fps=10.0)
    assert step == 0.1
    assert list(rows) == list(range(0, 400, 20))  # 0.0, 0.1, ..., 1.9 s
    rows, step = animation.frame_rows(np.arange(16000) / 200.0, fps=10.0, max_frames=300)
    assert len(rows) == 300 and rows[0] == 0 and rows[-1] == 15999
    assert step == pytest.approx(79.995 / 299)
    sparse = np.arange(10) / 5.0                   # a 5 Hz log: every row once
    assert list(animation.frame_rows(sparse, fps=10.0)[0]) == list(range(10))
    with pytest.raises(ValueError):
        animation.frame_rows([], fps=10.0)


def test_vehicle_geometry_follows_the_attitude():
    q = quaternion_from_euler(0.3, -1.2, 2.0)
    rot = rotation_matrix(q)
    g = animation.vehicle_geometry([1.0, 2.0, 3.0], rot, 0.5)
    np.testing.assert_allclose(g['front'][1] - g['front'][0], 0.5 * rot[:, 0])
    shaft = g['z_axis'][:2]
    np.testing.assert_allclose(shaft[1] - shaft[0], 0.8 * rot[:, 2])
    discs = g['rotors'][~np.isnan(g['rotors'][:, 0])]
    assert len(discs) == 4 * 21
    # every rotor point lies in the body x-y plane through the centre
    np.testing.assert_allclose((discs - [1.0, 2.0, 3.0]) @ rot[:, 2], 0.0, atol=1e-12)


def test_write_animation_writes_the_expected_frames(tmp_path):
    log = roll_log()
    path = tmp_path / 'sub' / 'roll.gif'
    n = animation.write_animation(log, BOX, path, fps=10.0, title='roll')
    assert n == 20
    frames, durations, loop = read_gif(path)
    assert len(frames) == 20
    assert set(durations) == {100}                 # 10 fps: real time
    assert loop == 0
    h, w, _ = frames[0].shape
    assert h == animation.DEFAULT_HEIGHT_PX and w == 2 * h
    # the vehicle moves: the close-up (right half) changes between frames,
    # and the last frame is not the first
    right = [f[:, w // 2:] for f in frames]
    assert all(np.any(a != b) for a, b in zip(right[:-1], right[1:]))
    assert np.any(frames[0] != frames[-1])
    # the z_B arrow (yellow) is drawn in every frame
    yellow = np.array([0xf2, 0xc2, 0x00])
    for f in frames:
        assert np.sum(np.all(np.abs(f.astype(int) - yellow) < 40, axis=-1)) > 20


def test_a_long_run_is_sampled_to_max_frames(tmp_path):
    log = roll_log(duration_s=10.0, rate_hz=50.0)
    n = animation.write_animation(log, BOX, tmp_path / 'long.gif', fps=10.0, max_frames=25)
    frames, durations, _ = read_gif(tmp_path / 'long.gif')
    assert n == len(frames) == 25
    assert set(durations) == {100}


def test_an_empty_log_is_refused(tmp_path):
    empty = RunLog(np.zeros(0), np.zeros((0, 13)), np.zeros((0, 4)), np.zeros((0, 4)),
                   np.zeros(0), np.zeros(0, dtype=object), np.zeros(0))
    with pytest.raises(ValueError):
        animation.write_animation(empty, BOX, tmp_path / 'none.gif')
    assert not (tmp_path / 'none.gif').exists()


def test_quad_cbf_run_animate_writes_the_gif(tmp_path):
    out = tmp_path / 'run'
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get('PYTHONPATH', ''))
    proc = subprocess.run([sys.executable, '-m', 'quad_cbf_ros.run', '--scenario',
                           'barrel_roll', '--backend', 'offline', '--duration', '1.5',
                           '--no-plots', '--quiet', '--animate', '--out', str(out)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    frames, durations, _ = read_gif(out / 'animation.gif')
    assert len(frames) == 15                       # 0.0 .. 1.4 s of 0 .. 1.495 s
    assert 'animation.gif (15 frames)' in proc.stdout
