"""
Which parameter file documents which node: config/<file> -> table.

Used by scripts/make_param_files.py (renders the files) and by the test
that checks the committed files match the defaults. Importing this module
does not import rclpy.
"""

from .cbf_filter_node import PARAMETERS as FILTER_PARAMETERS
from .nominal_nodes import BARREL_PARAMETERS, PD_PARAMETERS
from .quad_sim_node import PARAMETERS as SIM_PARAMETERS

_RUN = 'Run: ros2 run quad_cbf_ros {node} --ros-args --params-file config/{file}'
NODE_PARAMETER_FILES = {
    'cbf_filter.yaml': ('cbf_filter', FILTER_PARAMETERS,
                        "Parameters of the cbf_filter node (defaults; the paper's "
                        'spiral box).\nThe node refuses to start without a fence: '
                        'safe_box.min and safe_box.max,\nor geofence.polygon_xy_m.\n'
                        + _RUN.format(node='cbf_filter', file='cbf_filter.yaml')
                        + '\nTopics: odom, wrench_nominal in; wrench_safe, '
                        'cbf_status, /diagnostics,\n        safe_box_markers '
                        '(RViz/Foxglove: fence, obstacles), cbf_status_marker out.'),
    'quad_sim.yaml': ('quad_sim', SIM_PARAMETERS,
                      'Parameters of the quad_sim node (PyBullet, IF750A).\n'
                      + _RUN.format(node='quad_sim', file='quad_sim.yaml')
                      + '\nTopics: wrench_safe in; odom, /clock out.'),
    'pd_tracker.yaml': ('pd_tracker', PD_PARAMETERS,
                        "Parameters of the pd_tracker node (the paper's spiral).\n"
                        + _RUN.format(node='pd_tracker', file='pd_tracker.yaml')
                        + '\nTopics: odom in; wrench_nominal out.'),
    'barrel_roll_node.yaml': ('barrel_roll', BARREL_PARAMETERS,
                              "Parameters of the barrel_roll node (the paper's "
                              'constant command).\n'
                              + _RUN.format(node='barrel_roll',
                                            file='barrel_roll_node.yaml')
                              + '\nTopics: odom in; wrench_nominal out.'),
}
