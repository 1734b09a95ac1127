"""Properties of the gimbaled camera model (thesis eqs 10-18)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from cotrack.camera import (
    R_CAM_FROM_GIMBAL,
    R_body_from_ned,
    R_gimbal_from_body,
    body_from_ned_matrix,
    cam_from_ned_matrix,
    detect,
    focal_px,
    gimbal_from_body_matrix,
    noisy_los,
    noisy_pixels,
    pixels_to_az_el,
    pixels_to_los_ned,
    project,
)
from cotrack.config import CameraConfig
from cotrack.geometry import los_az_el, wrap_angle

CFG = CameraConfig()
SETTINGS = settings(derandomize=True, deadline=None, max_examples=150)

angle = st.floats(-math.pi, math.pi, allow_nan=False)
small_roll = st.floats(-math.radians(35), math.radians(35), allow_nan=False)
small_pitch = st.floats(-math.radians(15), math.radians(15), allow_nan=False)
gimbal_el = st.floats(-math.radians(30), math.pi / 2, allow_nan=False)
unit = st.floats(-1.0, 1.0, allow_nan=False)


def _assert_rotation(m: np.ndarray) -> None:
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-12)


def _eq12_corrected(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Eq 12 as printed, with the last entry of the third row set to c_phi c_theta."""
    cf, sf = math.cos(roll), math.sin(roll)
    ct, st_ = math.cos(pitch), math.sin(pitch)
    cp, sp = math.cos(yaw), math.sin(yaw)
    return np.array([
        [ct * cp, ct * sp, -st_],
        [sf * st_ * cp - cf * sp, sf * st_ * sp + cf * cp, sf * ct],
        [cf * st_ * cp + sf * sp, cf * st_ * sp - sf * cp, cf * ct],
    ])


def _eq11_el_down(az: float, el: float) -> np.ndarray:
    """R_b^g = R_y(-el) R_z(az): eq 11 made a rotation, elevation positive down."""
    ca, sa, ce, se = math.cos(az), math.sin(az), math.cos(el), math.sin(el)
    return np.array([[ce * ca, ce * sa, se], [-sa, ca, 0.0], [-se * ca, -se * sa, ce]])


def _target_in_camera(p_uav, att, tx, ty, rng_m):
    """A target at tangent-plane offsets (tx, ty) and slant range rng_m from the camera."""
    m = cam_from_ned_matrix(*att)
    d_c = np.array([tx, ty, 1.0]) / math.sqrt(tx * tx + ty * ty + 1.0)
    return np.asarray(p_uav) + rng_m * (m.T @ d_c)


# ------------------------------------------------------------------ rotations


@SETTINGS
@given(angle, angle, angle, angle, angle)
def test_every_rotation_is_proper_orthonormal(roll, pitch, yaw, az, el) -> None:
    for m in (R_body_from_ned(roll, pitch, yaw).as_matrix(), R_gimbal_from_body(az, el).as_matrix(),
              R_CAM_FROM_GIMBAL.as_matrix(), cam_from_ned_matrix(roll, pitch, yaw, az, el)):
        _assert_rotation(m)


@SETTINGS
@given(angle, angle, angle)
def test_body_rotation_is_eq12_corrected(roll, pitch, yaw) -> None:
    np.testing.assert_allclose(R_body_from_ned(roll, pitch, yaw).as_matrix(),
                               _eq12_corrected(roll, pitch, yaw), atol=1e-12)


@SETTINGS
@given(angle, angle)
def test_gimbal_rotation_puts_the_optical_axis_below_for_positive_el(az, el) -> None:
    m = R_gimbal_from_body(az, el).as_matrix()
    np.testing.assert_allclose(m, _eq11_el_down(az, el), atol=1e-12)
    axis_body = m.T @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(axis_body, [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                           math.sin(el)], atol=1e-12)


def test_camera_rotation_is_eq10_and_vectorised_stacks_agree() -> None:
    np.testing.assert_array_equal(R_CAM_FROM_GIMBAL.as_matrix().round(15),
                                  [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    rng = np.random.default_rng(0)
    a = rng.uniform(-math.pi, math.pi, (4, 6, 5))  # (4, 6) attitudes x five angles
    m = cam_from_ned_matrix(*a.transpose(2, 0, 1))
    assert m.shape == (4, 6, 3, 3)
    i, j = 2, 3
    single = (R_CAM_FROM_GIMBAL * R_gimbal_from_body(a[i, j, 3], a[i, j, 4])
              * R_body_from_ned(*a[i, j, :3])).as_matrix()
    np.testing.assert_allclose(m[i, j], single, atol=1e-12)
    np.testing.assert_allclose(R_body_from_ned(a[..., 0], a[..., 1], a[..., 2]).as_matrix()[7],
                               _eq12_corrected(*a.reshape(-1, 5)[7, :3]), atol=1e-12)


# ------------------------------------------------------------------ projection


def test_focal_length_eq13() -> None:
    assert focal_px(CFG) == pytest.approx(CFG.image_px / (2 * math.tan(math.radians(25))))
    assert focal_px(CFG) == pytest.approx(CFG.focal_px)


def test_projection_axes_for_a_level_camera_looking_down() -> None:
    p = np.array([0.0, 0.0, -100.0])
    f = focal_px(CFG)
    tgt = np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0], [10.0, 0.0, 0.0]])
    px, vis = project(p, 0.0, 0.0, 0.0, 0.0, math.pi / 2, tgt, CFG)
    assert vis.all()
    np.testing.assert_allclose(px[0], [0.0, 0.0], atol=1e-9)  # on the optical axis
    np.testing.assert_allclose(px[1], [f * 0.1, 0.0], atol=1e-9)  # image x toward the right wing (east)
    np.testing.assert_allclose(px[2], [0.0, -f * 0.1], atol=1e-9)  # image y toward the tail


@SETTINGS
@given(small_roll, small_pitch, angle, angle, gimbal_el,
       st.floats(-0.95, 0.95), st.floats(-0.95, 0.95), st.floats(5.0, 199.0))
def test_project_then_invert_returns_the_true_bearing(roll, pitch, yaw, az, el, fx, fy, r) -> None:
    att = (roll, pitch, yaw, az, el)
    t = math.tan(CFG.fov_rad / 2)
    p_uav = np.array([12.0, -30.0, -120.0])
    tgt = _target_in_camera(p_uav, att, fx * t, fy * t, r)
    px, vis = project(p_uav, *att, tgt, CFG)
    assert vis
    az_true, el_true = los_az_el(p_uav, tgt)
    az_m, el_m = pixels_to_az_el(px, *att, CFG)
    assert abs(el_m - el_true) < 1e-9
    # Azimuth is defined up to cos(el) near the nadir; compare the horizontal angle.
    assert abs(wrap_angle(az_m - az_true)) * math.cos(el_true) < 1e-9
    los = pixels_to_los_ned(px, *att, CFG)
    np.testing.assert_allclose(los, (tgt - p_uav) / np.linalg.norm(tgt - p_uav), atol=1e-12)


@SETTINGS
@given(small_roll, small_pitch, angle, angle, gimbal_el,
       st.sampled_from(["behind", "fov_x", "fov_y", "range"]), unit, unit, st.floats(1.02, 5.0))
def test_targets_behind_outside_fov_or_beyond_range_are_never_reported(
        roll, pitch, yaw, az, el, case, a, b, k) -> None:
    att = (roll, pitch, yaw, az, el)
    t = math.tan(CFG.fov_rad / 2)
    p_uav = np.array([0.0, 0.0, -100.0])
    if case == "behind":  # any direction with l_z^c < 0
        m = cam_from_ned_matrix(*att)
        d_c = np.array([a, b, -0.05 - abs(a * b)])
        tgt = p_uav + 100.0 * (m.T @ (d_c / np.linalg.norm(d_c)))
    elif case == "fov_x":
        tgt = _target_in_camera(p_uav, att, math.copysign(k * t, a), b * t * 0.99, 100.0)
    elif case == "fov_y":
        tgt = _target_in_camera(p_uav, att, a * t * 0.99, math.copysign(k * t, b), 100.0)
    else:
        tgt = _target_in_camera(p_uav, att, a * t * 0.99, b * t * 0.99, CFG.range_m * (1 + (k - 1) / 10))
    _, vis = project(p_uav, *att, tgt, CFG)
    assert not vis
    out = detect(p_uav[None], *([x] for x in att), tgt[None], CFG, np.random.default_rng(0))
    assert out[0][0].size == 0


def test_field_of_view_edge_and_range_edge() -> None:
    att = (0.0, 0.0, 0.0, 0.0, math.pi / 2)
    p = np.array([0.0, 0.0, -100.0])
    t = math.tan(CFG.fov_rad / 2)
    inside = _target_in_camera(p, att, t * (1 - 1e-6), 0.0, 150.0)
    outside = _target_in_camera(p, att, t * (1 + 1e-6), 0.0, 150.0)
    near = _target_in_camera(p, att, 0.0, 0.0, CFG.range_m - 1e-6)
    far = _target_in_camera(p, att, 0.0, 0.0, CFG.range_m + 1e-6)
    _, vis = project(p, *att, np.stack([inside, outside, near, far]), CFG)
    np.testing.assert_array_equal(vis, [True, False, True, False])


def test_project_broadcasts_over_uavs_and_targets() -> None:
    rng = np.random.default_rng(4)
    u, t = 4, 6
    p_u = np.column_stack([rng.uniform(0, 100, (u, 2)), -rng.uniform(80, 120, u)])
    att = [rng.uniform(-0.3, 0.3, u), np.zeros(u), rng.uniform(-3, 3, u),
           rng.uniform(-3, 3, u), rng.uniform(0.5, 1.5, u)]
    p_t = np.column_stack([rng.uniform(0, 100, (t, 2)), np.zeros(t)])
    px, vis = project(p_u[:, None], *(a[:, None] for a in att), p_t[None], CFG)
    assert px.shape == (u, t, 2) and vis.shape == (u, t)
    for i in range(u):
        for j in range(t):
            pij, vij = project(p_u[i], *(a[i] for a in att), p_t[j], CFG)
            np.testing.assert_allclose(px[i, j], pij, atol=1e-9)
            assert vis[i, j] == vij


# ------------------------------------------------------------------ noise


def _perp_components(true: np.ndarray, noisy: np.ndarray, rng: np.random.Generator):
    """Angular error components about an arbitrary basis perpendicular to the true ray."""
    helper = rng.standard_normal(true.shape)
    v1 = np.cross(true, helper)
    v1 /= np.linalg.norm(v1, axis=-1, keepdims=True)
    v2 = np.cross(true, v1)
    perp = noisy - np.sum(noisy * true, axis=-1, keepdims=True) * true
    s = np.linalg.norm(perp, axis=-1)
    theta = np.arctan2(s, np.sum(noisy * true, axis=-1))
    return theta * np.sum(perp * v1, -1) / s, theta * np.sum(perp * v2, -1) / s


def _check_isotropic_gaussian(d1: np.ndarray, d2: np.ndarray, sigma: float) -> None:
    n = d1.size
    lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], n)
    for d in (d1, d2):
        assert abs(d.mean()) < 4.5 * sigma / math.sqrt(n)
        assert lo < np.sum(d**2) / sigma**2 < hi  # chi-square with n degrees of freedom
    assert abs(np.corrcoef(d1, d2)[0, 1]) < 4.5 / math.sqrt(n)
    # The total angle squared over sigma^2 is chi-square with 2 degrees of freedom.
    ks = stats.kstest((d1**2 + d2**2) / sigma**2, stats.chi2(2).cdf)
    assert ks.pvalue > 1e-4


def test_noisy_los_has_per_axis_std_sigma_and_unit_norm() -> None:
    rng = np.random.default_rng(11)
    n = 20000
    true = rng.standard_normal((n, 3))
    true /= np.linalg.norm(true, axis=-1, keepdims=True)
    sigma = math.radians(5.0)
    noisy = noisy_los(true, sigma, rng)
    np.testing.assert_allclose(np.linalg.norm(noisy, axis=-1), 1.0, atol=1e-12)
    d1, d2 = _perp_components(true, noisy, np.random.default_rng(12))
    _check_isotropic_gaussian(d1, d2, sigma)
    # Zero sigma leaves the ray untouched.
    np.testing.assert_allclose(noisy_los(true[:10], 0.0, rng), true[:10], atol=1e-15)


def test_noisy_pixels_carry_the_same_angular_error() -> None:
    rng = np.random.default_rng(21)
    n = 20000
    t = math.tan(CFG.fov_rad / 2)
    px = rng.uniform(-t, t, (n, 2)) * focal_px(CFG)
    att = (0.1, 0.05, 0.7, -0.4, 0.9)
    true = pixels_to_los_ned(px, *att, CFG)
    noisy = pixels_to_los_ned(noisy_pixels(px, CFG, rng), *att, CFG)
    d1, d2 = _perp_components(true, noisy, np.random.default_rng(22))
    _check_isotropic_gaussian(d1, d2, CFG.noise_rad)


# ------------------------------------------------------------------ detection


def _scene(rng: np.random.Generator, u: int = 3, t: int = 40):
    p_u = np.column_stack([rng.uniform(-50, 50, (u, 2)), np.full(u, -120.0)])
    att = [np.zeros(u), np.zeros(u), rng.uniform(-3, 3, u), np.zeros(u), np.full(u, math.pi / 2)]
    p_t = np.column_stack([rng.uniform(-120, 120, (t, 2)), np.zeros(t)])
    return p_u, att, p_t


def test_detect_reports_exactly_the_visible_targets_with_true_pixels_when_noise_free() -> None:
    rng = np.random.default_rng(31)
    p_u, att, p_t = _scene(rng)
    cfg = CameraConfig(noise_deg=0.0)
    out = detect(p_u, *att, p_t, cfg, rng)
    px, vis = project(p_u[:, None], *(a[:, None] for a in att), p_t[None], cfg)
    assert len(out) == len(p_u)
    for i, (idx, pix) in enumerate(out):
        np.testing.assert_array_equal(idx, np.nonzero(vis[i])[0])
        np.testing.assert_allclose(pix, px[i, idx], atol=1e-8)
    assert 0 < sum(len(idx) for idx, _ in out) < vis.size  # the scene tests both outcomes


def test_detect_drops_occluded_targets_and_decides_on_true_geometry() -> None:
    rng = np.random.default_rng(32)
    p_u, att, p_t = _scene(rng)

    def wall_at_east_zero(p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
        # An infinitely high wall along e = 0 blocks every segment that crosses it.
        return np.sign(p_from[..., 1]) == np.sign(p_to[..., 1])

    clear = detect(p_u, *att, p_t, CFG, np.random.default_rng(1))
    blocked = detect(p_u, *att, p_t, CFG, np.random.default_rng(1),
                     line_of_sight=wall_at_east_zero)
    n_dropped = 0
    for i, ((idx_c, px_c), (idx_b, px_b)) in enumerate(zip(clear, blocked)):
        same_side = np.sign(p_t[idx_c, 1]) == np.sign(p_u[i, 1])
        np.testing.assert_array_equal(idx_b, idx_c[same_side])
        n_dropped += int((~same_side).sum())
        # Reported pixels are noisy views of the right targets (5 sigma: P ~ 4e-6 each).
        los = pixels_to_los_ned(px_b, *(a[i] for a in att), CFG)
        true = p_t[idx_b] - p_u[i]
        true /= np.linalg.norm(true, axis=-1, keepdims=True)
        err = np.arccos(np.clip(np.sum(los * true, axis=-1), -1.0, 1.0))
        assert np.all(err < 5 * CFG.noise_rad)
    assert n_dropped > 0
    # Visibility uses the true geometry: noise never adds or removes a target.
    for seed in range(5):
        again = detect(p_u, *att, p_t, CFG, np.random.default_rng(100 + seed))
        for (idx_a, _), (idx_c, _) in zip(again, clear):
            np.testing.assert_array_equal(idx_a, idx_c)


# ------------------------------------------------- closed forms of the hot paths


def _rotation_matrices(roll, pitch, yaw, az, el):
    """The definitions: scipy Rotations of eqs 11, 12 and 14, broadcast and flattened."""
    r, p, y, a, e = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (roll, pitch, yaw, az, el)))
    body = R_body_from_ned(r.ravel(), p.ravel(), y.ravel())
    gimbal = R_gimbal_from_body(a.ravel(), e.ravel())
    return (body.as_matrix().reshape(r.shape + (3, 3)), gimbal.as_matrix().reshape(r.shape + (3, 3)),
            (R_CAM_FROM_GIMBAL * gimbal * body).as_matrix().reshape(r.shape + (3, 3)))


@pytest.mark.parametrize("shape", [(), (1,), (5,), (16,), (17,), (300,), (3, 4)])
def test_closed_form_matrices_equal_the_rotation_objects(shape) -> None:
    """The quaternion closed forms (one attitude in floats, a few in a loop, many in numpy) are the Rotations."""
    rng = np.random.default_rng(len(shape) * 100 + sum(shape))
    roll, pitch, yaw, az, el = (rng.uniform(-4.0, 4.0, shape) for _ in range(5))
    if shape:
        pitch[..., ::2] = 0.0  # the project's level flight, exact zeros included
    body, gimbal, cam = _rotation_matrices(roll, pitch, yaw, az, el)
    tol = dict(rtol=0.0, atol=1e-15)
    np.testing.assert_allclose(body_from_ned_matrix(roll, pitch, yaw), body, **tol)
    np.testing.assert_allclose(gimbal_from_body_matrix(az, el), gimbal, **tol)
    np.testing.assert_allclose(cam_from_ned_matrix(roll, pitch, yaw, az, el), cam, **tol)
    if shape == ():  # plain Python floats take the no-numpy path
        args = [float(v) for v in (roll, pitch, yaw, az, el)]
        np.testing.assert_allclose(cam_from_ned_matrix(*args), cam, **tol)
        np.testing.assert_allclose(body_from_ned_matrix(*args[:3]), body, **tol)


def test_closed_form_matrices_broadcast_like_the_angles() -> None:
    rng = np.random.default_rng(5)
    roll, yaw, el = rng.uniform(-1, 1, (4, 1)), rng.uniform(-3, 3, (1, 3)), rng.uniform(0, 1.5, (4, 3))
    m = cam_from_ned_matrix(roll, 0.0, yaw, 0.3, el)
    assert m.shape == (4, 3, 3, 3)
    for i in range(4):
        for j in range(3):
            one = cam_from_ned_matrix(float(roll[i, 0]), 0.0, float(yaw[0, j]), 0.3, float(el[i, j]))
            np.testing.assert_array_equal(m[i, j], one)  # the same operations on the same numbers
    assert cam_from_ned_matrix(np.zeros(0), 0.0, 0.0, 0.0, 0.0).shape == (0, 3, 3)
    assert body_from_ned_matrix(np.zeros((2, 0)), 0.0, 0.0).shape == (2, 0, 3, 3)


@pytest.mark.parametrize("sigma", [CFG.noise_rad, 1.5])
def test_noisy_pixels_of_a_few_rays_equal_the_array_code(sigma) -> None:
    """The per-ray float path draws the same normals and returns the array path's pixels (NaN alike)."""
    from cotrack import camera

    f = focal_px(CFG)
    half = CFG.image_px / 2.0
    n_nan = 0
    for k in range(1, camera._FEW_RAYS + 1):
        rng = np.random.default_rng(k)
        px = rng.uniform(-half, half, (k, 2))
        px[0] = 0.0 if k % 3 == 0 else px[0]  # the principal point: a tie in the basis choice
        fast = noisy_pixels(px, CFG, np.random.default_rng(1000 + k), sigma=sigma)
        ref = camera._pixels_from_cam(camera.noisy_los(camera._cam_unit_from_pixels(px, f), sigma,
                                                       np.random.default_rng(1000 + k)), f)
        np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
        np.testing.assert_allclose(fast, ref, rtol=1e-13, atol=1e-9)
        n_nan += int(np.isnan(fast[:, 0]).sum())
    if sigma > 1.0:
        assert n_nan > 0  # the large noise exercises the behind-the-image branch
    # The generator advanced by exactly the 2 K normals of the array code.
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    noisy_pixels(np.zeros((4, 2)), CFG, a)
    b.standard_normal((2, 4))
    assert a.random() == b.random()


def test_detect_groups_each_uavs_detections() -> None:
    rng = np.random.default_rng(41)
    p_u, att, p_t = _scene(rng)
    got = detect(p_u, *att, p_t, CFG, np.random.default_rng(3))
    px, vis = project(p_u[:, None], *(np.asarray(a)[:, None] for a in att), p_t[None], CFG)
    assert len(got) == len(p_u)
    for i, (idx, pix) in enumerate(got):
        np.testing.assert_array_equal(idx, np.flatnonzero(vis[i]))
        assert idx.dtype == np.int64 and pix.shape == (len(idx), 2)
