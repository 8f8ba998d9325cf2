"""
Box barriers of the non-cascaded CBF: the families v0..v4 of the paper.

For each axis a in {x, y, z} the box ``r_min <= r <= r_max`` gives two
barrier candidates, ``h_max = r_max,a - r_a`` and ``h_min = r_a - r_min,a``
(eq. hx). With gains ``p_1..p_4 > 0`` per axis each generates the family::

    v_0 = h,   v_k = d/dt v_{k-1} + p_k v_{k-1}   (k = 1..4)

which expands to ``v_k = sum_j e_{k-j}(p_1..p_k) h^(j)`` with ``e_i`` the
elementary symmetric polynomials. Writing ``X_a = [r, r', r'', r''', r'''']_a``
and ``Gamma_k`` for the row of those coefficients, the two faces give
``v_k = Q_k r_max - Gamma_k X`` and ``v_k = Gamma_k X - Q_k r_min`` with
``Q_k = p_1 ... p_k`` (for k = 2, 3, 4 these are the rows of the paper's
Gamma and Q).

The derivatives of r come from the flat-output relations of eq. (5), thrust
held (``f_T' = 0``)::

    m r''   = -m G z_I + f_T z_B
    m r'''  = f_T  w_I x z_B
    m r'''' = f_T (w_I' x z_B + w_I x (w_I x z_B)),
    w_I = R w_B,  w_I' = R J^-1 (tau - w_B x J w_B)

so ``v_0, v_1`` depend on the state only, ``v_2, v_3`` are affine in f_T and
``v_4`` is bilinear in (f_T, tau). With the lifted input
``z = (f_T, w_x, w_y)``, ``w = f_T tau``, every row is affine in z (tau_z
does not enter: a yaw torque cannot tilt the thrust), see
:func:`lifted_rows`.
"""

from dataclasses import dataclass
import itertools
import math

import numpy as np

from ..model.vehicle import _vec

#: Face order used by every (6, ...) array in the package.
FACES = ('x_min', 'x_max', 'y_min', 'y_max', 'z_min', 'z_max')
#: Orders of the rows that depend on the input, enforced by the filter.
ROW_ORDERS = (2, 3, 4)


def elementary_symmetric(values, k):
    """Elementary symmetric polynomial e_k of ``values`` (e_0 = 1)."""
    if k == 0:
        return 1.0
    return float(sum(math.prod(c)
                     for c in itertools.combinations(values, k)))


def ecbf_coefficients(gains):
    """
    Coefficients of v_0..v_4 for one axis.

    Parameters
    ----------
    gains : sequence of 4 floats
        p_1..p_4 of that axis.

    Returns
    -------
    gamma : ndarray, shape (5, 5)
        ``gamma[k, j]`` multiplies the j-th derivative of r in v_k.
    q : ndarray, shape (5,)
        ``q[k] = p_1 ... p_k`` (q[0] = 1), the factor of the box bound.

    """
    p = [float(v) for v in gains]
    gamma = np.zeros((5, 5))
    q = np.zeros(5)
    for k in range(5):
        for j in range(k + 1):
            gamma[k, j] = elementary_symmetric(p[:k], k - j)
        q[k] = math.prod(p[:k])
    return gamma, q


@dataclass(frozen=True)
class SafeBox:
    """Axis-aligned safe box in the world frame (m): min < max element-wise."""

    min_m: tuple = (-1.0, -1.0, 2.0)
    max_m: tuple = (1.0, 1.0, 6.0)

    def __post_init__(self):
        """Validate shapes and ordering; raise ValueError naming the field."""
        object.__setattr__(self, 'min_m', _vec('safe_box.min', self.min_m, 3))
        object.__setattr__(self, 'max_m', _vec('safe_box.max', self.max_m, 3))
        for i, (lo, hi) in enumerate(zip(self.min_m, self.max_m)):
            if not lo < hi:
                raise ValueError(
                    f'safe_box: expected min < max on axis {"xyz"[i]}, got '
                    f'min {lo!r} >= max {hi!r}')

    def shrunk(self, margin_m):
        """Return the box shrunk by margin_m on every face (m, >= 0)."""
        margin_m = float(margin_m)
        if not margin_m >= 0.0:
            raise ValueError(f'margin_m: expected >= 0, got {margin_m!r}')
        return SafeBox(tuple(v + margin_m for v in self.min_m),
                       tuple(v - margin_m for v in self.max_m))

    def margins(self, position):
        """Signed distances (6,) to the faces in FACES order, > 0 inside."""
        r = np.asarray(position, dtype=float)
        lo, hi = np.asarray(self.min_m), np.asarray(self.max_m)
        return np.array([r[0] - lo[0], hi[0] - r[0], r[1] - lo[1],
                         hi[1] - r[1], r[2] - lo[2], hi[2] - r[2]])

    def violation(self, position):
        """Euclidean distance (m) from position to the box, 0 inside."""
        r = np.asarray(position, dtype=float)
        out = np.maximum(np.asarray(self.min_m) - r, 0.0) + \
            np.maximum(r - np.asarray(self.max_m), 0.0)
        return float(np.linalg.norm(out))


@dataclass(frozen=True)
class BarrierGains:
    """ECBF gains p_1..p_4 per axis (all > 0); x and y share ``p_xy``."""

    p_xy: tuple = (1.0, 4.0, 5.0, 5.0)
    p_z: tuple = (1.0, 5.0, 10.0, 10.0)

    def __post_init__(self):
        """Validate: four finite gains > 0 per group."""
        for name in ('p_xy', 'p_z'):
            vals = _vec(f'gains.{name}', getattr(self, name), 4)
            if min(vals) <= 0.0:
                raise ValueError(f'gains.{name}: expected four gains > 0, '
                                 f'got {list(vals)!r}')
            object.__setattr__(self, name, vals)

    def per_axis(self):
        """Gains as an array of shape (3, 4): rows x, y, z."""
        return np.array([self.p_xy, self.p_xy, self.p_z])


def flat_derivatives(x, u, vehicle):
    """
    Acceleration, jerk and snap of r (world, SI) by eq. (5), f_T held.

    Parameters
    ----------
    x : array (13,)
        Flat state, see :mod:`quad_cbf_ros.core.model.dynamics`.
    u : array (4,)
        [f_T (N), tau (N m, body)].
    vehicle : VehicleParams
        Mass, inertia and gravity.

    Returns
    -------
    tuple of three arrays (3,)
        r'', r''', r'''' in m/s^2, m/s^3, m/s^4.

    """
    from ..model.rotation import rotation_matrix
    R = rotation_matrix(x[6:10])
    w_b = np.asarray(x[10:13], dtype=float)
    j = np.asarray(vehicle.inertia_kgm2)
    f_t = float(u[0])
    tau = np.asarray(u[1:4], dtype=float)
    m = vehicle.mass_kg
    z_b = R[:, 2]
    w_i = R @ w_b
    w_i_dot = R @ ((tau - np.cross(w_b, j * w_b)) / j)
    acc = f_t / m * z_b - np.array([0.0, 0.0, vehicle.gravity_mps2])
    jerk = f_t / m * np.cross(w_i, z_b)
    snap = f_t / m * (np.cross(w_i_dot, z_b)
                      + np.cross(w_i, np.cross(w_i, z_b)))
    return acc, jerk, snap


class BarrierModel:
    """
    Precomputed rows of the box CBF for one box, gain set and vehicle.

    Build once (construction validates nothing new: it takes already
    validated dataclasses) and call :meth:`lifted_rows` every control step.
    """

    def __init__(self, box, gains, vehicle):
        """Precompute coefficient tables for ``box`` (SafeBox), ``gains``."""
        self.box = box
        self.gains = gains
        self.vehicle = vehicle
        gam = []
        qs = []
        for p in gains.per_axis():
            g, q = ecbf_coefficients(p)
            gam.append(g)
            qs.append(q)
        #: gamma[a, k, j]: coefficient of the j-th derivative of r_a in v_k
        self.gamma = np.array(gam)
        #: q[a, k] = p_1..p_k of axis a
        self.q = np.array(qs)
        lo = np.asarray(box.min_m)
        hi = np.asarray(box.max_m)
        ks = list(ROW_ORDERS)
        # Row index i = 3 * axis + (k - 2): rows enforced by the filter.
        self.row_lower = (self.q[:, ks] * lo[:, None]).reshape(-1)
        self.row_upper = (self.q[:, ks] * hi[:, None]).reshape(-1)
        g = self.gamma[:, ks, :]                      # (3 axes, 3 orders, 5)
        eye = np.eye(3)
        # const = K_rv @ [r, v] + k_g ;  coef_f = K_f @ [z_B/m, b3, a4]
        self._k_rv = np.concatenate(
            [(g[:, :, 0][:, :, None] * eye[:, None, :]).reshape(9, 3),
             (g[:, :, 1][:, :, None] * eye[:, None, :]).reshape(9, 3)],
            axis=1)
        self._k_g = (-vehicle.gravity_mps2 * g[:, :, 2]
                     * eye[2][:, None]).reshape(9)
        self._k_f = np.concatenate(
            [(g[:, :, d][:, :, None] * eye[:, None, :]).reshape(9, 3)
             for d in (2, 3, 4)], axis=1)
        self._k_snap = (g[:, :, 4][:, :, None] * eye[:, None, :]).reshape(9, 3)
        #: per row, Gamma_k2 / m (1/kg): how the row moves per N of an
        #: external force on the row's axis (it enters r'' only)
        self.force_gain = (self.gamma[np.repeat(np.arange(3), 3),
                                      np.array(ks * 3), 2] / vehicle.mass_kg)
        self._jt = tuple(vehicle.inertia_kgm2)
        self._ijt = tuple(1.0 / j for j in vehicle.inertia_kgm2)
        self._m_inv = 1.0 / vehicle.mass_kg
        #: the tables in the layout of the filter step's constants
        #: (:func:`model_constants`)
        self.constants = model_constants(self)

    def lifted_rows(self, x):
        """
        Rows of the filter's constraints, affine in z = (f_T, w_x, w_y).

        Parameters
        ----------
        x : array (13,)
            Flat state.

        Returns
        -------
        c : ndarray (9,)
            Constant part of ``Gamma_k X_a`` for rows i = 3 a + (k - 2).
        a : ndarray (9, 3)
            Coefficients of (f_T, w_x, w_y); ``w = f_T * tau`` (N^2 m).
            Column 0 is the thrust coefficient, in (row units)/N.

        The filter requires ``row_lower <= c + a @ z <= row_upper``. The
        rows are the filter step's own (:func:`lifted_rows`).

        """
        c = np.empty(9)
        a = np.empty((9, 3))
        from .kernel import kernels
        kernels().lifted_rows(np.ascontiguousarray(x, dtype=float),
                              self.constants, c, a, np.empty(15))
        return c, a

    def row_values(self, x, u):
        """Return the true (bilinear) row values Gamma_k X_a (9,) at input u (4,)."""
        c, a = self.lifted_rows(x)
        f_t = float(u[0])
        return c + a @ np.array([f_t, f_t * u[1], f_t * u[2]])

    def row_residuals(self, x, u):
        """Violation of each row (9,), >= 0; zero where the row holds."""
        g = self.row_values(x, u)
        return np.maximum(np.maximum(self.row_lower - g, g - self.row_upper),
                          0.0)

    def barrier_values(self, x, u):
        """
        v_0..v_4 of every face at state x and input u.

        Returns
        -------
        ndarray, shape (6, 5)
            ``[face, k]`` with faces in :data:`FACES` order; all >= 0 means
            x lies in the intersection of C_0..C_4 for every face.

        """
        acc, jerk, snap = flat_derivatives(x, u, self.vehicle)
        big_x = np.stack([x[0:3], x[3:6], acc, jerk, snap], axis=1)  # (3, 5)
        g = np.einsum('akj,aj->ak', self.gamma, big_x)               # (3, 5)
        lo = np.asarray(self.box.min_m)[:, None] * self.q
        hi = np.asarray(self.box.max_m)[:, None] * self.q
        out = np.empty((6, 5))
        out[0::2] = g - lo
        out[1::2] = hi - g
        return out

    def state_barriers(self, x):
        """v_0 and v_1 of every face (6, 2): they do not depend on u."""
        r = x[0:3]
        v = x[3:6]
        p1 = self.gains.per_axis()[:, 0]
        lo = np.asarray(self.box.min_m)
        hi = np.asarray(self.box.max_m)
        out = np.empty((6, 2))
        out[0::2, 0] = r - lo
        out[1::2, 0] = hi - r
        out[0::2, 1] = v + p1 * (r - lo)
        out[1::2, 1] = -v + p1 * (hi - r)
        return out


def barrier_values(x, u, vehicle, box, gains):
    """
    v_0..v_4 (6 faces, 5 orders) at state x (13,) and input u (4,).

    Convenience wrapper around :class:`BarrierModel` (which is faster when
    called repeatedly with the same box and gains).
    """
    return BarrierModel(box, gains, vehicle).barrier_values(
        np.asarray(x, dtype=float), np.asarray(u, dtype=float))


# -- the rows in plain floats (compiled with the filter's step) --------------
#: the model's part of the step's constant vector ``cst``: offsets
C_KRV = 0          # 9 x 6: const = K_rv [r, v] + k_g
C_KG = 54          # 9
C_KF = 63          # 9 x 9: thrust coefficients from [z_B / m, b3, a4]
C_KSNAP = 144      # 9 x 3
C_IJ = 171         # 3: 1 / J
C_J = 174          # 3: J
C_MINV = 177
MODEL_SIZE = 178


def model_constants(model):
    """
    Pack a BarrierModel's tables: the first ``MODEL_SIZE`` entries of ``cst``.

    What :func:`lifted_rows` reads: K_rv, k_g, K_f, K_snap, 1/J, J, 1/m.
    """
    cst = np.zeros(MODEL_SIZE)
    cst[C_KRV:C_KRV + 54] = model._k_rv.reshape(54)
    cst[C_KG:C_KG + 9] = model._k_g
    cst[C_KF:C_KF + 81] = model._k_f.reshape(81)
    cst[C_KSNAP:C_KSNAP + 27] = model._k_snap.reshape(27)
    cst[C_IJ:C_IJ + 3] = model._ijt
    cst[C_J:C_J + 3] = model._jt
    cst[C_MINV] = model._m_inv
    return cst


def flat_terms(x, cst, t):
    """
    Write the flat-output terms of the state x into t (15,).

    With f_T held, in the world frame and per kg: the acceleration is
    ``f_T t[0:3] - G z_I`` (t[0:3] = z_B / m), the jerk ``f_T t[3:6]``
    (``(w_I x z_B) / m``) and the snap ``f_T t[6:9] + S w`` with
    ``w = f_T (tau_x, tau_y)`` and ``S = [[t[9], t[10]], [t[11], t[12]],
    [t[13], t[14]]]``.
    """
    qx, qy, qz, qw, p, q, r = x[6], x[7], x[8], x[9], x[10], x[11], x[12]
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    ix = cst[C_IJ]
    iy = cst[C_IJ + 1]
    iz = cst[C_IJ + 2]
    jx = cst[C_J]
    jy = cst[C_J + 1]
    jz = cst[C_J + 2]
    m_inv = cst[C_MINV]
    wi0 = r00 * p + r01 * q + r02 * r
    wi1 = r10 * p + r11 * q + r12 * r
    wi2 = r20 * p + r21 * q + r22 * r
    c0 = wi1 * r22 - wi2 * r12
    c1 = wi2 * r02 - wi0 * r22
    c2 = wi0 * r12 - wi1 * r02
    d0 = (q * jz * r - r * jy * q) * ix
    d1 = (r * jx * p - p * jz * r) * iy
    d2 = (p * jy * q - q * jx * p) * iz
    e0 = r00 * d0 + r01 * d1 + r02 * d2
    e1 = r10 * d0 + r11 * d1 + r12 * d2
    e2 = r20 * d0 + r21 * d1 + r22 * d2
    t[0] = r02 * m_inv
    t[1] = r12 * m_inv
    t[2] = r22 * m_inv
    t[3] = c0 * m_inv
    t[4] = c1 * m_inv
    t[5] = c2 * m_inv
    t[6] = (wi1 * c2 - wi2 * c1 - (e1 * r22 - e2 * r12)) * m_inv
    t[7] = (wi2 * c0 - wi0 * c2 - (e2 * r02 - e0 * r22)) * m_inv
    t[8] = (wi0 * c1 - wi1 * c0 - (e0 * r12 - e1 * r02)) * m_inv
    sx = ix * m_inv
    sy = iy * m_inv
    t[9] = -r01 * sx
    t[10] = r00 * sy
    t[11] = -r11 * sx
    t[12] = r10 * sy
    t[13] = -r21 * sx
    t[14] = r20 * sy


def lifted_rows(x, cst, c, a, t):
    """
    Write the rows c (9,) and a (9, 3) of BarrierModel.lifted_rows.

    And the state's flat terms into t (15,), see :func:`flat_terms`.
    """
    flat_terms(x, cst, t)
    for i in range(9):
        acc = 0.0
        for j in range(6):
            acc += cst[C_KRV + 6 * i + j] * x[j]
        c[i] = acc + cst[C_KG + i]
        acc = 0.0
        for j in range(9):
            acc += cst[C_KF + 9 * i + j] * t[j]
        a[i, 0] = acc
        k0 = cst[C_KSNAP + 3 * i]
        k1 = cst[C_KSNAP + 3 * i + 1]
        k2 = cst[C_KSNAP + 3 * i + 2]
        a[i, 1] = k0 * t[9] + k1 * t[11] + k2 * t[13]
        a[i, 2] = k0 * t[10] + k1 * t[12] + k2 * t[14]


#: the rows' kernels, compiled with the filter's step
KERNELS = ('flat_terms', 'lifted_rows')
