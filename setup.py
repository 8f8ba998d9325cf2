"""ament_python package definition of quad_cbf_ros."""

from glob import glob
import os

from setuptools import find_packages, setup

PACKAGE = 'quad_cbf_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test', 'test.*', 'bench']),
    data_files=[
        ('share/ament_index/resource_index/packages',
         [os.path.join('resource', PACKAGE)]),
        (os.path.join('share', PACKAGE), ['package.xml']),
        (os.path.join('share', PACKAGE, 'config'), glob('config/*.yaml')),
    ],
    # rclpy and the message packages come from ROS 2 (apt or the
    # ros-jazzy-* wheels), never from install_requires; see requirements.txt.
    install_requires=['setuptools', 'numpy', 'scipy', 'pyyaml', 'osqp>=1.0',
                      'matplotlib'],
    extras_require={'sim': ['pybullet'], 'bag': ['rosbags'],
                    'exact': ['daqp'], 'fast': ['numba']},
    zip_safe=True,
    maintainer='quad_cbf_ros maintainers',
    maintainer_email='maintainers@users.noreply.quadcbfros.example',
    description='Non-cascaded CBF safety filter for quadrotors (ROS 2 Jazzy)',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [
            'quad_cbf_run = quad_cbf_ros.run:main',
            'quad_cbf_replay = quad_cbf_ros.replay:main',
            'cbf_filter = quad_cbf_ros.nodes.cbf_filter_node:main',
            'quad_sim = quad_cbf_ros.nodes.quad_sim_node:main',
            'pd_tracker = quad_cbf_ros.nodes.nominal_nodes:main_pd_tracker',
            'barrel_roll = quad_cbf_ros.nodes.nominal_nodes:main_barrel_roll',
        ],
    },
)
