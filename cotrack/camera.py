"""Gimbaled pinhole camera: frames, projection, inversion and noise.

Implements the sensor model of J. Oh, master's thesis, 2021, eqs 10-18,
with the errata of eqs 11 and 12 corrected (see docs/architecture.md,
Decisions).

Frames and conventions
----------------------
* NED (inertial, "i"): ``[north, east, down]``.
* Body ("b"): x forward (nose), y right wing, z down; reached from NED by the
  3-2-1 Euler sequence yaw, pitch, roll (eq 12 corrected).
* Gimbal ("g"): x is the optical axis.  Its direction in the body frame is
  ``[cos el cos az, cos el sin az, sin el]``: azimuth ``az`` is measured from
  the nose, positive toward the right wing; elevation ``el`` is positive
  toward the body's down axis (``el = pi/2`` looks straight down).  The
  thesis' eq 11 and eq 25 use opposite elevation signs; the project uses
  "positive down" in both (the same sign as the NED elevation of eq 18).
  ``R_gimbal_from_body = R_y(-el) R_z(az)`` (passive), i.e. rows
  ``[c_el c_az, c_el s_az, s_el]``, ``[-s_az, c_az, 0]``,
  ``[-s_el c_az, -s_el s_az, c_el]``.
* Camera ("c", eq 10): z is the optical axis (gimbal x), x = gimbal y,
  y = gimbal z.  Pixel coordinates ``(eps_x, eps_y)`` are centred on the
  principal point (eq 15), ``eps_x`` along camera x, ``eps_y`` along camera
  y; the image is square, ``M = cfg.image_px`` pixels on a side, and
  ``cfg.fov_deg`` is the full angle across a side (eq 13).

Every ``Rotation`` returned here is *passive* in the sense of the thesis'
matrices: ``R_a_from_b(...).apply(v_b)`` gives the components of the same
vector in frame ``a`` and ``.as_matrix()`` is the thesis' ``R_b^a``.

Array functions broadcast their position arguments (``(..., 3)``) and angle
arguments (``(...)``) together under numpy rules: pass ``p_uav[:, None]``,
``roll[:, None]``, ... and ``p_target[None]`` for a UAVs x targets table.
"""

from __future__ import annotations

import itertools
import math
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from cotrack.config import CameraConfig
from cotrack.geometry import los_az_el

__all__ = [
    "R_body_from_ned",
    "R_gimbal_from_body",
    "R_CAM_FROM_GIMBAL",
    "cam_from_ned_matrix",
    "body_from_ned_matrix",
    "gimbal_from_body_matrix",
    "focal_px",
    "project",
    "pixels_to_los_ned",
    "pixels_to_az_el",
    "noisy_los",
    "noisy_pixels",
    "detect",
]

LineOfSight = Callable[[NDArray[np.float64], NDArray[np.float64]], ArrayLike]

# ------------------------------------------------------------------ rotations


def _euler_rows(*angles: ArrayLike) -> tuple[tuple[int, ...], NDArray[np.float64]]:
    """Broadcast angle arrays together; return their shape and an (N, k) stack."""
    arrs = np.broadcast_arrays(*[np.asarray(a, dtype=float) for a in angles])
    shape = arrs[0].shape
    return shape, np.stack([a.reshape(-1) for a in arrs], axis=-1)


def R_body_from_ned(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Rotation:
    """Rotation from the NED frame to the body frame (thesis, eq 12 corrected).

    The 3-2-1 (yaw, pitch, roll) direction-cosine matrix; the erratum of
    eq 12 is fixed (third row, last entry ``c_phi c_theta``).

    Parameters
    ----------
    roll, pitch, yaw : array_like
        Radians; broadcast together.  Scalars give a single rotation, arrays
        a flat stack in C order of the broadcast shape.

    Returns
    -------
    Rotation
        ``.apply(v_ned)`` gives body components; ``.as_matrix()`` is
        ``R_i^b``.
    """
    shape, ypr = _euler_rows(yaw, pitch, roll)
    # from_euler("ZYX") is the active body-to-NED rotation; its inverse is the
    # passive NED-to-body DCM of eq 12.
    r = Rotation.from_euler("ZYX", ypr).inv()
    return r[0] if shape == () else r


def R_gimbal_from_body(az: ArrayLike, el: ArrayLike) -> Rotation:
    """Rotation from the body frame to the gimbal frame (thesis, eq 11 corrected).

    ``R_b^g = R_y(-el) R_z(az)`` (passive), chosen so that the optical axis
    (gimbal x) lies along ``[cos el cos az, cos el sin az, sin el]`` in the
    body frame with elevation positive toward the body's down axis.  (The
    matrix printed as eq 11 is not a rotation; eq 25's sign convention is the
    one kept.)

    Parameters
    ----------
    az, el : array_like
        Gimbal azimuth (from the nose, positive right) and elevation
        (positive down), radians; broadcast together.

    Returns
    -------
    Rotation
        ``.apply(v_body)`` gives gimbal components.
    """
    shape, ae = _euler_rows(az, -np.asarray(el, dtype=float))
    # Active body-to-gimbal-axes rotation: turn about body z by az, then about
    # the new y by -el (a positive y rotation would tilt x *up*).
    r = Rotation.from_euler("ZY", ae).inv()
    return r[0] if shape == () else r


#: Gimbal to camera frame, thesis eq 10: camera x = gimbal y, camera y =
#: gimbal z, camera z = gimbal x (the optical axis).  A cyclic permutation, so
#: a proper rotation (det +1).
R_CAM_FROM_GIMBAL: Rotation = Rotation.from_matrix(
    np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
)
_Q_CAM_FROM_GIMBAL: tuple[float, float, float, float] = tuple(
    float(v) for v in R_CAM_FROM_GIMBAL.as_quat(canonical=False))


# Closed forms of the same rotations for the hot paths (simulator, agents).
#
# scipy builds a Rotation from Euler angles by composing elementary
# quaternions; ``inv`` conjugates, ``*`` composes and normalises, and
# ``as_matrix`` expands the quaternion.  Constructing a Rotation costs ~50 us
# per call, far more than the arithmetic, so the functions below carry out
# exactly those floating-point operations, in the same order, on plain floats
# (one attitude: pure Python) or on numpy arrays (many attitudes).  The
# matrices are the Rotation ones to the last bit with scipy 1.17 (tested to
# 1e-15 against the Rotation objects above, which stay the definition).
# Quaternions are scipy's scalar-last ``(x, y, z, w)`` 4-tuples of floats or
# arrays; products with the elementary quaternions' zeros are kept so that
# even the signs of zero entries match.

#: Below this many attitudes a Python loop over floats beats numpy's per-call overhead.
_SCALAR_LOOP_MAX = 16

_Q = tuple  # (x, y, z, w), floats or arrays


def _q_elementary(axis: int, angle, sin: Callable, cos: Callable) -> _Q:
    """Quaternion of a rotation by ``angle`` about coordinate axis ``axis`` (0 x, 1 y, 2 z)."""
    s, c = sin(angle / 2.0), cos(angle / 2.0)
    return (s if axis == 0 else 0.0, s if axis == 1 else 0.0, s if axis == 2 else 0.0, c)


def _q_compose(p: _Q, q: _Q) -> _Q:
    """Hamilton product ``p q`` (the rotation ``q`` first), scipy's arithmetic order."""
    p0, p1, p2, p3 = p
    q0, q1, q2, q3 = q
    return (p3 * q0 + q3 * p0 + (p1 * q2 - p2 * q1),
            p3 * q1 + q3 * p1 + (p2 * q0 - p0 * q2),
            p3 * q2 + q3 * p2 + (p0 * q1 - p1 * q0),
            p3 * q3 - p0 * q0 - p1 * q1 - p2 * q2)


def _q_normalised(q: _Q, sqrt: Callable) -> _Q:
    x, y, z, w = q
    n = sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def _q_conj(q: _Q) -> _Q:
    x, y, z, w = q
    return (-x, -y, -z, w)


def _q_matrix(q: _Q) -> tuple:
    """The nine entries (row-major) of the rotation matrix of a unit quaternion."""
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return (x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
            2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
            2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2)


def _q_body_from_ned(roll, pitch, yaw, sin: Callable, cos: Callable) -> _Q:
    """Quaternion of :func:`R_body_from_ned` (eq 12 corrected): ``from_euler("ZYX").inv()``."""
    q = _q_compose(_q_elementary(2, yaw, sin, cos), _q_elementary(1, pitch, sin, cos))
    return _q_conj(_q_compose(q, _q_elementary(0, roll, sin, cos)))


def _q_gimbal_from_body(az, el, sin: Callable, cos: Callable) -> _Q:
    """Quaternion of :func:`R_gimbal_from_body` (eq 11 corrected): ``from_euler("ZY", [az, -el]).inv()``."""
    return _q_conj(_q_compose(_q_elementary(2, az, sin, cos), _q_elementary(1, -el, sin, cos)))


def _q_cam_from_ned(roll, pitch, yaw, az, el, sin: Callable, cos: Callable, sqrt: Callable) -> _Q:
    """Quaternion of ``R_CAM_FROM_GIMBAL * R_gimbal_from_body * R_body_from_ned`` (eq 14).

    Evaluated left to right like the Rotation product, normalising after each
    composition as ``Rotation.__mul__`` does.
    """
    q = _q_normalised(_q_compose(_Q_CAM_FROM_GIMBAL, _q_gimbal_from_body(az, el, sin, cos)), sqrt)
    return _q_normalised(_q_compose(q, _q_body_from_ned(roll, pitch, yaw, sin, cos)), sqrt)


def _matrices(quat: Callable[..., _Q], angles: tuple[ArrayLike, ...]) -> NDArray[np.float64]:
    """Matrices of ``quat(*angles)``, shape ``broadcast(*angles).shape + (3, 3)``."""
    if all(isinstance(a, (float, int)) for a in angles):  # one attitude: no numpy at all
        return np.array(_q_matrix(quat(*(float(a) for a in angles), math.sin, math.cos, math.sqrt)),
                        dtype=float).reshape(3, 3)
    arrs = [np.asarray(a, dtype=float) for a in angles]
    shapes = {a.shape for a in arrs if a.shape != ()}
    shape = shapes.pop() if len(shapes) == 1 else np.broadcast_shapes(*(a.shape for a in arrs))
    n = math.prod(shape)
    if n == 0:
        return np.empty(shape + (3, 3))
    if n <= _SCALAR_LOOP_MAX:
        # One list per angle; a scalar angle repeats (no numpy broadcasting).
        cols = [itertools.repeat(float(a), n) if a.shape == () else
                (a if a.shape == shape else np.broadcast_to(a, shape)).ravel().tolist() for a in arrs]
        rows = [_q_matrix(quat(*a, math.sin, math.cos, math.sqrt)) for a in zip(*cols)]
        return np.array(rows, dtype=float).reshape(shape + (3, 3))
    flat = [np.broadcast_to(a, shape).reshape(-1) for a in arrs]
    m = _q_matrix(quat(*flat, np.sin, np.cos, np.sqrt))
    return np.stack([np.broadcast_to(v, (n,)) for v in m], axis=-1).reshape(shape + (3, 3))


def _q_body_from_ned_any(roll, pitch, yaw, sin: Callable, cos: Callable, sqrt: Callable) -> _Q:
    return _q_body_from_ned(roll, pitch, yaw, sin, cos)


def _q_gimbal_from_body_any(az, el, sin: Callable, cos: Callable, sqrt: Callable) -> _Q:
    return _q_gimbal_from_body(az, el, sin, cos)


def body_from_ned_matrix(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> NDArray[np.float64]:
    """``R_i^b`` (eq 12 corrected) as an array of shape ``broadcast(roll, pitch, yaw).shape + (3, 3)``.

    Equal to ``R_body_from_ned(roll, pitch, yaw).as_matrix()``, without
    building a Rotation (closed form, see above).
    """
    return _matrices(_q_body_from_ned_any, (roll, pitch, yaw))


def gimbal_from_body_matrix(az: ArrayLike, el: ArrayLike) -> NDArray[np.float64]:
    """``R_b^g`` (eq 11 corrected) as an array of shape ``broadcast(az, el).shape + (3, 3)``.

    Equal to ``R_gimbal_from_body(az, el).as_matrix()`` (closed form).
    """
    return _matrices(_q_gimbal_from_body_any, (az, el))


def cam_from_ned_matrix(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
                        gimbal_az: ArrayLike, gimbal_el: ArrayLike) -> NDArray[np.float64]:
    """``R_g^c R_b^g R_i^b`` (eq 14) as an array of shape ``(..., 3, 3)``.

    The leading shape is the broadcast shape of the five angles, so a table
    of positions can share one matrix per attitude.  Equal to
    ``(R_CAM_FROM_GIMBAL * R_gimbal_from_body(az, el) * R_body_from_ned(roll,
    pitch, yaw)).as_matrix()`` (closed form).
    """
    return _matrices(_q_cam_from_ned, (roll, pitch, yaw, gimbal_az, gimbal_el))


# ------------------------------------------------------------------ projection


def focal_px(cfg: CameraConfig) -> float:
    """Focal length in pixels, thesis eq 13: ``f = M / (2 tan(fov / 2))``."""
    return cfg.image_px / (2.0 * np.tan(cfg.fov_rad / 2.0))


def _apply(m: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``m @ v`` with broadcasting over leading axes; ``m`` (..., 3, 3), ``v`` (..., 3)."""
    return np.einsum("...ij,...j->...i", m, v)


def _apply_t(m: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
    """``m.T @ v`` (the inverse of a rotation) with broadcasting."""
    return np.einsum("...ji,...j->...i", m, v)


def _pixels_from_cam(l_c: NDArray[np.float64], f: float) -> NDArray[np.float64]:
    """Eq 15: ``eps = f (l_x, l_y) / l_z``; NaN where the point is not in front."""
    lz = l_c[..., 2]
    front = lz > 0.0
    safe = np.where(front, lz, 1.0)
    px = f * l_c[..., :2] / safe[..., None]
    return np.where(front[..., None], px, np.nan)


def project(p_uav_ned: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
            gimbal_az: ArrayLike, gimbal_el: ArrayLike, p_target_ned: ArrayLike,
            cfg: CameraConfig) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Pixel coordinates of targets and whether the camera sees them (eqs 14-15).

    Parameters
    ----------
    p_uav_ned : array_like, shape (..., 3)
        Camera positions (the camera sits at the UAV's centre of mass).
    roll, pitch, yaw, gimbal_az, gimbal_el : array_like, shape (...)
        Attitude and gimbal angles, radians.
    p_target_ned : array_like, shape (..., 3)
        Target positions.
    cfg : CameraConfig
        Image size, field of view and slant range.

    Returns
    -------
    px : ndarray, shape (..., 2)
        ``(eps_x, eps_y)`` in pixels about the principal point; NaN for
        points not in front of the camera.
    visible : ndarray of bool, shape (...)
        In front (``l_z^c > 0``), inside the square image (``|eps| <= M/2``
        on both axes) and within the slant range ``cfg.range_m``.
        Occlusion is not considered here (see :func:`detect`).
    """
    m = cam_from_ned_matrix(roll, pitch, yaw, gimbal_az, gimbal_el)
    l = np.asarray(p_target_ned, dtype=float) - np.asarray(p_uav_ned, dtype=float)
    l_c = _apply(m, l)
    px = _pixels_from_cam(l_c, focal_px(cfg))
    half = cfg.image_px / 2.0
    with np.errstate(invalid="ignore"):
        in_image = (np.abs(px) <= half).all(axis=-1)  # NaN compares False
    in_range = np.sqrt((l * l).sum(axis=-1)) <= cfg.range_m  # numpy.linalg.norm's own arithmetic
    visible = (l_c[..., 2] > 0.0) & in_image & in_range
    return px, visible


def _cam_unit_from_pixels(px: ArrayLike, f: float) -> NDArray[np.float64]:
    """Eq 16: unit vector ``(eps_x, eps_y, f) / sqrt(eps_x^2 + eps_y^2 + f^2)``."""
    px = np.asarray(px, dtype=float)
    v = np.concatenate([px, np.full(px.shape[:-1] + (1,), f)], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def pixels_to_los_ned(px: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
                      gimbal_az: ArrayLike, gimbal_el: ArrayLike,
                      cfg: CameraConfig) -> NDArray[np.float64]:
    """Unit line of sight in NED from pixel coordinates (eqs 16-17).

    Parameters
    ----------
    px : array_like, shape (..., 2)
        Pixel coordinates about the principal point.
    roll, pitch, yaw, gimbal_az, gimbal_el : array_like, shape (...)
        Attitude and gimbal angles at the frame's time, radians.
    cfg : CameraConfig

    Returns
    -------
    ndarray, shape (..., 3)
        Unit vector from the camera toward the target, NED.
    """
    m = cam_from_ned_matrix(roll, pitch, yaw, gimbal_az, gimbal_el)
    return _apply_t(m, _cam_unit_from_pixels(px, focal_px(cfg)))


def pixels_to_az_el(px: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
                    gimbal_az: ArrayLike, gimbal_el: ArrayLike,
                    cfg: CameraConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Bearing measurement from pixels (eqs 16-18, sign-fixed).

    ``az = atan2(l_E, l_N)``, ``el = atan2(l_D, hypot(l_N, l_E))`` positive
    below the horizon: the :func:`cotrack.geometry.los_az_el` convention,
    which the filter's measurement model also uses.
    """
    l = pixels_to_los_ned(px, roll, pitch, yaw, gimbal_az, gimbal_el, cfg)
    return los_az_el(np.zeros(3), l)


# ------------------------------------------------------------------ noise


def _perpendicular_basis(l: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors ``u1, u2`` with ``(u1, u2, l)`` a right-handed orthonormal triad."""
    # Cross with the coordinate axis least aligned with l: never degenerate.
    axis = np.argmin(np.abs(l), axis=-1)
    helper = _EYE3[axis]
    u1 = _cross(l, helper)
    u1 /= np.linalg.norm(u1, axis=-1, keepdims=True)
    u2 = _cross(l, u1)
    return u1, u2


_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _cross(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """``numpy.cross`` of (..., 3) stacks, the same products and differences without its overhead."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def noisy_los(los_unit: ArrayLike, sigma: ArrayLike, rng: np.random.Generator) -> NDArray[np.float64]:
    """Perturb unit lines of sight by two perpendicular angular errors.

    The camera noise of the thesis (section 5: 5 deg): two independent
    zero-mean Gaussian angles of standard deviation ``sigma`` about two axes
    perpendicular to the true line of sight.  The ray is turned by the angle
    ``sigma * hypot(a, b)`` toward ``a u1 + b u2`` (``a, b ~ N(0, 1)``), so the
    error components along ``u1`` and ``u2`` are exactly ``sigma a`` and
    ``sigma b`` and the result stays a unit vector.

    Parameters
    ----------
    los_unit : array_like, shape (..., 3)
        True unit lines of sight (any frame).
    sigma : array_like
        Per-axis standard deviation, radians; broadcasts with ``(...)``.
    rng : numpy.random.Generator
        Draws ``2 * prod(...)`` standard normals.

    Returns
    -------
    ndarray, shape (..., 3)
        Noisy unit lines of sight.
    """
    l = np.asarray(los_unit, dtype=float)
    l = l / np.linalg.norm(l, axis=-1, keepdims=True)
    u1, u2 = _perpendicular_basis(l)
    ab = rng.standard_normal((2,) + l.shape[:-1])
    d = ab[0][..., None] * u1 + ab[1][..., None] * u2
    r = np.linalg.norm(d, axis=-1, keepdims=True)
    d = d / np.where(r > 0.0, r, 1.0)
    theta = np.asarray(sigma, dtype=float)[..., None] * r
    out = l * np.cos(theta) + d * np.sin(theta)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def noisy_pixels(px: ArrayLike, cfg: CameraConfig, rng: np.random.Generator,
                 sigma: float | None = None) -> NDArray[np.float64]:
    """Noisy pixel coordinates consistent with the camera.

    The pixel's ray (eq 16) gets the perpendicular angular error of
    :func:`noisy_los` in the camera frame (the error is isotropic about the
    ray, so the frame does not matter) and is projected back with eq 15.
    A noisy ray that leaves the image keeps its (out-of-image) pixel
    coordinates; one turned to or behind the image plane (``l_z^c <= 0``,
    only possible for rays near 90 deg off-axis) has no pixel coordinates
    and is returned as NaN.

    Parameters
    ----------
    px : array_like, shape (..., 2)
        True pixel coordinates.
    cfg : CameraConfig
    rng : numpy.random.Generator
    sigma : float, optional
        Per-axis standard deviation in radians; default ``cfg.noise_rad``.
    """
    f = focal_px(cfg)
    s = cfg.noise_rad if sigma is None else sigma
    px = np.asarray(px, dtype=float)
    if px.ndim == 2 and 0 < px.shape[0] <= _FEW_RAYS and np.ndim(s) == 0:
        return _noisy_pixels_few(px, float(f), float(s), rng)
    l_c = noisy_los(_cam_unit_from_pixels(px, f), s, rng)
    return _pixels_from_cam(l_c, f)


#: Up to this many rays noisy_pixels works on plain floats (a camera frame's few detections).
_FEW_RAYS = 16


def _noisy_pixels_few(px: NDArray[np.float64], f: float, s: float,
                      rng: np.random.Generator) -> NDArray[np.float64]:
    """:func:`noisy_pixels` of ``(K, 2)`` pixels, the same operations one ray at a time.

    Eq 16's unit ray, :func:`noisy_los` (normalise, perpendicular basis,
    ``2 K`` standard normals drawn exactly as there, turn by ``sigma r``)
    and eq 15, on Python floats: each step is the same IEEE operation in the
    same order as the array code (norms sum the squares left to right, as
    numpy's three-element reductions do; the cosines and sines come from
    numpy), so the pixels are the array code's, at a fraction of the ~35
    numpy calls for a handful of rays.
    """
    k = px.shape[0]
    ab = rng.standard_normal((2, k)).tolist()
    rays = []
    for (ex, ey), a, b in zip(px.tolist(), ab[0], ab[1]):
        n = math.sqrt(ex * ex + ey * ey + f * f)  # eq 16
        l0, l1, l2 = ex / n, ey / n, f / n
        n = math.sqrt(l0 * l0 + l1 * l1 + l2 * l2)  # noisy_los normalises again
        l0, l1, l2 = l0 / n, l1 / n, l2 / n
        # _perpendicular_basis: cross with the axis least aligned with l (first minimum).
        m0, m1, m2 = abs(l0), abs(l1), abs(l2)
        h0, h1, h2 = (1.0, 0.0, 0.0) if (m0 <= m1 and m0 <= m2) else ((0.0, 1.0, 0.0) if m1 <= m2 else (0.0, 0.0, 1.0))
        u0, u1, u2 = l1 * h2 - l2 * h1, l2 * h0 - l0 * h2, l0 * h1 - l1 * h0
        n = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        u0, u1, u2 = u0 / n, u1 / n, u2 / n
        v0, v1, v2 = l1 * u2 - l2 * u1, l2 * u0 - l0 * u2, l0 * u1 - l1 * u0
        d0, d1, d2 = a * u0 + b * v0, a * u1 + b * v1, a * u2 + b * v2
        r = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        q = r if r > 0.0 else 1.0
        rays.append((l0, l1, l2, d0 / q, d1 / q, d2 / q, s * r))
    theta = np.array([ray[6] for ray in rays])
    cos, sin = np.cos(theta).tolist(), np.sin(theta).tolist()
    out = np.empty((k, 2))
    for j, ((l0, l1, l2, d0, d1, d2, _), c, sn) in enumerate(zip(rays, cos, sin)):
        o0, o1, o2 = l0 * c + d0 * sn, l1 * c + d1 * sn, l2 * c + d2 * sn
        n = math.sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        o0, o1, o2 = o0 / n, o1 / n, o2 / n
        if o2 > 0.0:  # eq 15; a ray turned to or behind the image plane has no pixels
            out[j, 0], out[j, 1] = f * o0 / o2, f * o1 / o2
        else:
            out[j] = np.nan
    return out


# ------------------------------------------------------------------ detection


def _column(a: ArrayLike, n: int) -> NDArray[np.float64]:
    """``a`` as an ``(n, 1)`` column (a scalar repeated), for a UAVs x targets table."""
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        return np.full((n, 1), float(a))
    return (a if a.shape == (n,) else np.broadcast_to(a, (n,)))[:, None]


def detect(p_uav_ned: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike,
           gimbal_az: ArrayLike, gimbal_el: ArrayLike, p_targets_ned: ArrayLike,
           cfg: CameraConfig, rng: np.random.Generator,
           line_of_sight: LineOfSight | None = None,
           ) -> list[tuple[NDArray[np.int64], NDArray[np.float64]]]:
    """Every target each UAV's camera sees in one frame, with noisy pixels.

    Visibility is decided on the true geometry (in front, inside the image,
    slant range <= ``cfg.range_m``, eqs 14-15, and unoccluded when
    ``line_of_sight`` is given); only the reported pixels carry the noise
    (:func:`noisy_pixels`, ``cfg.noise_rad``).  A detection whose noisy ray
    has no pixel coordinates (see :func:`noisy_pixels`) is dropped.

    Parameters
    ----------
    p_uav_ned : array_like, shape (U, 3)
    roll, pitch, yaw, gimbal_az, gimbal_el : array_like, shape (U,)
    p_targets_ned : array_like, shape (T, 3)
    cfg : CameraConfig
    rng : numpy.random.Generator
        Noise source; draws ``2 K`` normals for the ``K`` visible pairs, in
        UAV-major order.
    line_of_sight : callable, optional
        ``line_of_sight(p_from (K, 3), p_to (K, 3)) -> bool (K,)``, True
        where nothing blocks the segment (the simulator passes
        ``functools.partial(cotrack.world.line_of_sight, city)``).

    Returns
    -------
    list of (ndarray of int, ndarray of float)
        Per UAV: target indices (ascending) and their noisy pixels ``(k, 2)``.
    """
    p_u = np.atleast_2d(np.asarray(p_uav_ned, dtype=float))
    p_t = np.asarray(p_targets_ned, dtype=float).reshape(-1, 3)
    n_uav = p_u.shape[0]
    angles = [_column(a, n_uav) for a in (roll, pitch, yaw, gimbal_az, gimbal_el)]
    px, visible = project(p_u[:, None, :], *angles, p_t[None, :, :], cfg)
    ui, ti = np.nonzero(visible)  # UAV-major, targets ascending
    if line_of_sight is not None and ui.size:
        clear = np.broadcast_to(np.asarray(line_of_sight(p_u[ui], p_t[ti]), dtype=bool), ui.shape)
        ui, ti = ui[clear], ti[clear]
    noisy = noisy_pixels(px[ui, ti], cfg, rng) if ui.size else np.empty((0, 2))
    ok = np.all(np.isfinite(noisy), axis=-1)
    ui, ti, noisy = ui[ok], ti[ok], noisy[ok]
    # ui is sorted (UAV-major): each UAV's detections are one slice.
    bounds = np.searchsorted(ui, np.arange(n_uav + 1)).tolist()
    ti = ti.astype(np.int64)
    return [(ti[b0:b1].copy(), noisy[b0:b1].copy()) for b0, b1 in zip(bounds[:-1], bounds[1:])]
