"""The ament pep257 (docstring) linter over the package."""

import os

from ament_pep257.main import main
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PATHS = [os.path.join(ROOT, p) for p in ('quad_cbf_ros', 'test', 'bench', 'scripts',
                                         'setup.py')]


@pytest.mark.linter
@pytest.mark.pep257
def test_pep257():
    rc = main(argv=[p for p in PATHS if os.path.exists(p)])
    assert rc == 0, 'Found code style errors / warnings'
