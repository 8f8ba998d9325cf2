"""
URDF of an IF750A-shaped quadrotor built from :class:`VehicleParams`.

The robot is a single link whose ``<inertial>`` carries exactly the
vehicle's mass and diagonal inertia, with its origin at the centre of mass
(the link frame *is* the body frame of the dynamics). Everything else is
cosmetic: a central box, an arm from the centre to each of the vehicle's
rotor positions (``vehicle.rotor_positions_m``) and a rotor disc at its end,
all as visuals (the simulator applies each rotor's force at its position
itself). The collision shape is a
small sphere; nothing in the simulator collides.

This module needs no pybullet; :mod:`quad_cbf_ros.sim.pybullet_sim` is the
only module that uses it.
"""

import math
import os
import tempfile

_BODY_SIZE_M = (0.20, 0.20, 0.08)
_ARM_WIDTH_M = 0.03
_ROTOR_THICKNESS_M = 0.01
_ROTOR_RADIUS_PER_ARM = 0.36
_COLLISION_RADIUS_M = 0.05


def _num(value):
    """Return the shortest decimal text that round-trips ``value`` exactly."""
    return repr(float(value))


def _xyz(*values):
    return ' '.join(_num(v) for v in values)


def is_physical_inertia(inertia_kgm2, rel_margin=1e-9):
    """
    Return True if a principal inertia diagonal satisfies the triangle inequality.

    Every rigid body has ``J_i <= J_j + J_k`` for its principal moments.
    PyBullet's URDF importer rejects a diagonal that violates it and sets the
    inertia to zero (``BulletUrdfImporter::getMassAndInertia2``). The
    IF750A values of Table I (0.039, 0.051, 0.102) do violate it
    (0.102 > 0.039 + 0.051), so the simulator sets them with
    ``changeDynamics`` instead.

    Parameters
    ----------
    inertia_kgm2 : sequence of 3 floats
        Principal moments in kg m^2.
    rel_margin : float
        Relative margin kept from the boundary ``J_i = J_j + J_k``.

    Returns
    -------
    bool
        True if all three moments are > 0 and satisfy the inequality.

    """
    a, b, c = (float(v) for v in inertia_kgm2)
    if min(a, b, c) <= 0.0:
        return False
    k = 1.0 - rel_margin
    return a <= k * (b + c) and b <= k * (a + c) and c <= k * (a + b)


def quadrotor_urdf(vehicle, name='if750a', inertia_kgm2=None):
    """
    Return the URDF text of a quadrotor with the vehicle's mass properties.

    Parameters
    ----------
    vehicle : VehicleParams
        Supplies ``mass_kg``, ``inertia_kgm2`` (written verbatim, with
        ``ixy = ixz = iyz = 0``) and ``rotor_positions_m`` (visual geometry).
    name : str
        Robot name.
    inertia_kgm2 : sequence of 3 floats or None
        Diagonal to write instead of ``vehicle.inertia_kgm2`` (None: the
        vehicle's). The simulator uses this for a placeholder when the
        vehicle's diagonal is not physical (see :func:`is_physical_inertia`).

    Returns
    -------
    str
        The URDF document.

    """
    arm_m = vehicle.arm_length_m
    if inertia_kgm2 is None:
        inertia_kgm2 = vehicle.inertia_kgm2
    ixx, iyy, izz = (float(v) for v in inertia_kgm2)
    rotor_radius_m = _ROTOR_RADIUS_PER_ARM * arm_m
    body_top_m = 0.5 * _BODY_SIZE_M[2]
    lines = [
        '<?xml version="1.0"?>',
        f'<robot name="{name}">',
        '  <material name="grey"><color rgba="0.3 0.3 0.3 1"/></material>',
        '  <material name="red"><color rgba="0.8 0.1 0.1 1"/></material>',
        '  <material name="rotor"><color rgba="0.2 0.4 0.9 0.5"/></material>',
        '  <link name="base_link">',
        '    <inertial>',
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <mass value="{_num(vehicle.mass_kg)}"/>',
        f'      <inertia ixx="{_num(ixx)}" ixy="0" ixz="0" '
        f'iyy="{_num(iyy)}" iyz="0" izz="{_num(izz)}"/>',
        '    </inertial>',
        '    <visual>',
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <geometry><box size="{_xyz(*_BODY_SIZE_M)}"/></geometry>',
        '      <material name="grey"/>',
        '    </visual>',
    ]
    for px, py in vehicle.rotor_positions_m:
        length = math.hypot(px, py)
        yaw = math.atan2(py, px)
        # arms pointing forward (+x) are red
        colour = 'red' if px > 0.5 * length else 'grey'
        lines += [
            '    <visual>',
            f'      <origin xyz="{_xyz(0.5 * px, 0.5 * py, 0.0)}" '
            f'rpy="0 0 {_num(yaw)}"/>',
            f'      <geometry><box size="{_xyz(length, _ARM_WIDTH_M, _ARM_WIDTH_M)}"/>'
            '</geometry>',
            f'      <material name="{colour}"/>',
            '    </visual>',
            '    <visual>',
            f'      <origin xyz="{_xyz(px, py, body_top_m)}" rpy="0 0 0"/>',
            f'      <geometry><cylinder radius="{_num(rotor_radius_m)}" '
            f'length="{_num(_ROTOR_THICKNESS_M)}"/></geometry>',
            '      <material name="rotor"/>',
            '    </visual>',
        ]
    lines += [
        '    <collision>',
        '      <origin xyz="0 0 0" rpy="0 0 0"/>',
        f'      <geometry><sphere radius="{_num(_COLLISION_RADIUS_M)}"/></geometry>',
        '    </collision>',
        '  </link>',
        '</robot>',
        '',
    ]
    return '\n'.join(lines)


def write_quadrotor_urdf(vehicle, path=None, name='if750a', inertia_kgm2=None):
    """
    Write :func:`quadrotor_urdf` to a file and return its path.

    Parameters
    ----------
    vehicle : VehicleParams
        See :func:`quadrotor_urdf`.
    path : str or None
        Destination; None creates a new temporary ``.urdf`` file that the
        caller must delete.
    name : str
        See :func:`quadrotor_urdf`.
    inertia_kgm2 : sequence of 3 floats or None
        See :func:`quadrotor_urdf`.

    Returns
    -------
    str
        Path of the written file.

    """
    text = quadrotor_urdf(vehicle, name=name, inertia_kgm2=inertia_kgm2)
    if path is None:
        fd, path = tempfile.mkstemp(prefix='quad_cbf_', suffix='.urdf')
        with os.fdopen(fd, 'w') as f:
            f.write(text)
    else:
        with open(path, 'w') as f:
            f.write(text)
    return path
