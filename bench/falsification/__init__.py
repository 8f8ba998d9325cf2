"""
The falsification campaign of ``bench/falsify.py`` (its command line), by concern.

* :mod:`.draws`: a trial's seed, box, gains, vehicle and initial state;
* :mod:`.safe_set`: the LP that tells whether some admissible command
  meets every row at a state;
* :mod:`.nominals`: the adversarial nominal controllers;
* :mod:`.trial`: one trial drawn and flown, its record;
* :mod:`.engines`: the campaign, run here, in local processes or on a Dask
  cluster;
* :mod:`.report`: the summary, its printing and saving, a replay's diagnosis.

Imported as the top-level package ``falsification`` (``bench/`` on
``sys.path``, as ``bench/falsify.py`` has it), with ``quad_cbf_ros``
importable.
"""

import sys

# A Dask worker imports this package from each campaign's upload (a zip, see
# engines._upload_package); distributed reloads the package, not its
# modules: drop those of an earlier upload, the tasks import this one's.
for _module in [name for name in sys.modules if name.startswith(__name__ + '.')]:
    del sys.modules[_module]
