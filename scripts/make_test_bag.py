"""
Record the small bag of test/data/replay/ used by the replay regression test.

Runs ``test/data/replay_scenario.yaml`` (2.5 s) through the ROS graph and keeps
its bag and parameter files; also writes the parameter file of the same
filter with a lower ceiling (``params_low_ceiling/cbf_filter.yaml``), whose
replay must diverge. Run from the repository root::

    python scripts/make_test_bag.py
"""

import os
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEST = os.path.join(ROOT, 'test', 'data', 'replay')


def main():
    """Record, then copy the bag and the parameter files into test/data."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    out = tempfile.mkdtemp(prefix='replay_bag_')
    cmd = [sys.executable, '-m', 'quad_cbf_ros.run', '--config',
           os.path.join(ROOT, 'test', 'data', 'replay_scenario.yaml'), '--quiet',
           '--no-plots', '--out', out, '--record', 'odom', 'wrench_nominal',
           'wrench_safe', '/clock']
    subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=ROOT))
    shutil.rmtree(DEST, ignore_errors=True)
    shutil.copytree(os.path.join(out, 'bag'), os.path.join(DEST, 'bag'))
    shutil.copytree(os.path.join(out, 'params'), os.path.join(DEST, 'params'))
    low = os.path.join(DEST, 'params_low_ceiling')
    os.makedirs(low)
    text = open(os.path.join(DEST, 'params', 'cbf_filter.yaml'), encoding='utf-8').read()
    marker = 'safe_box.max: [1.0, 1.0, 6.0]'
    assert marker in text, 'unexpected parameter file layout'
    with open(os.path.join(low, 'cbf_filter.yaml'), 'w', encoding='utf-8') as fh:
        fh.write(text.replace(marker, 'safe_box.max: [1.0, 1.0, 5.7]'))
    print(f'wrote {DEST}')


if __name__ == '__main__':
    main()
