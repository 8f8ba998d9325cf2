"""
Quaternion and rotation helpers.

Conventions used throughout the package:

* Quaternions are stored ``(x, y, z, w)`` (the ROS ``geometry_msgs`` order)
  and rotate body-frame vectors into the world frame.
* ``R = rotation_matrix(q)`` is the 3x3 body-to-world rotation, so the body
  z axis expressed in the world is ``R[:, 2]``.
* Euler angles are the Z-Y-X sequence of the paper: roll ``phi`` about x,
  pitch ``theta`` about y, yaw ``psi`` about z, ``R = Rz(psi) Ry(theta)
  Rx(phi)``.
"""

import math

import numpy as np


def normalize_quaternion(q):
    """
    Return ``q / |q|`` as a float array of shape (4,).

    Raise ``ValueError`` for a zero or non-finite quaternion.
    """
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f'quaternion {q.tolist()} cannot be normalised')
    return q / n


def rotation_matrix(q):
    """Body-to-world rotation matrix (3, 3) of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(c) for c in q)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return np.array([
        [1.0 - 2.0 * (yy + zz), 2.0 * (xy - wz), 2.0 * (xz + wy)],
        [2.0 * (xy + wz), 1.0 - 2.0 * (xx + zz), 2.0 * (yz - wx)],
        [2.0 * (xz - wy), 2.0 * (yz + wx), 1.0 - 2.0 * (xx + yy)],
    ])


def quaternion_multiply(a, b):
    """Hamilton product ``a * b`` of two (x, y, z, w) quaternions, shape (4,)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def quaternion_conjugate(q):
    """Conjugate (inverse for a unit quaternion) of (x, y, z, w), shape (4,)."""
    return np.array([-q[0], -q[1], -q[2], q[3]], dtype=float)


def quaternion_from_euler(roll, pitch, yaw):
    """Return the unit quaternion (x, y, z, w) of Z-Y-X Euler angles (rad)."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def euler_from_quaternion(q):
    """
    Z-Y-X Euler angles (roll, pitch, yaw) in rad of a unit quaternion.

    Pitch is in [-pi/2, pi/2]; roll and yaw in (-pi, pi].
    """
    x, y, z, w = (float(c) for c in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = max(-1.0, min(1.0, 2.0 * (w * y - z * x)))
    pitch = math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def quaternion_from_rotvec(rotvec):
    """Return the unit quaternion (x, y, z, w) of a rotation vector (rad)."""
    rv = np.asarray(rotvec, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return normalize_quaternion(np.array([0.5 * rv[0], 0.5 * rv[1],
                                              0.5 * rv[2], 1.0]))
    s = math.sin(0.5 * angle) / angle
    return np.array([rv[0] * s, rv[1] * s, rv[2] * s, math.cos(0.5 * angle)])


def rotvec_from_quaternion(q):
    """Rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion."""
    q = np.asarray(q, dtype=float)
    if q[3] < 0.0:
        q = -q
    v = q[:3]
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        return 2.0 * v
    angle = 2.0 * math.atan2(s, q[3])
    return v * (angle / s)


def skew(v):
    """Return the cross-product matrix S (3, 3) of v, with S @ b = v x b."""
    return np.array([[0.0, -v[2], v[1]],
                     [v[2], 0.0, -v[0]],
                     [-v[1], v[0], 0.0]])


def tilt_angle(q):
    """Angle in rad between the body z axis and the world z axis."""
    x, y = float(q[0]), float(q[1])
    c = 1.0 - 2.0 * (x * x + y * y)
    return math.acos(max(-1.0, min(1.0, c)))
