"""
Test set-up: keep DDS on this machine and on a domain of our own.

These variables must be set before anything imports rclpy, which is why
they live here (pytest imports conftest.py first).
"""

import os
import sys

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('ROS_DOMAIN_ID', os.environ.get(
    'QUAD_CBF_TEST_DOMAIN_ID', '73'))
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('MPLBACKEND', 'Agg')

# Property tests draw the same examples on every run (CI is reproducible);
# QUAD_CBF_HYPOTHESIS=explore draws new ones each run, to search further.
try:
    from hypothesis import settings as _hypothesis_settings
except ImportError:                      # pragma: no cover - a test dependency
    _hypothesis_settings = None
if _hypothesis_settings is not None:
    _hypothesis_settings.register_profile('fixed', derandomize=True)
    _hypothesis_settings.register_profile('explore', derandomize=False)
    _hypothesis_settings.load_profile(
        'explore' if os.environ.get('QUAD_CBF_HYPOTHESIS') == 'explore' else 'fixed')

# Run against the source tree when the package is not installed.
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
