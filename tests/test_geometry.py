"""harness.core.geometry: Lie groups, quaternions, Umeyama, conventions, epipolar geometry (known answers)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from harness.core import geometry as g


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------------
# SO(3)


def test_hat_is_cross_product():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", g.hat(a), b), np.cross(a, b), atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-9, 1e-7, 1e-6, 1e-4, 0.3, 1.0, 2.5, np.pi - 1e-2,
                                   np.pi - 1e-3, np.pi - 1e-5, np.pi - 1e-8])
def test_so3_exp_log_round_trip(angle):
    rng = np.random.default_rng(1)
    axes = unit(rng.normal(size=(20, 3)))
    omega = axes * angle
    R = g.so3_exp(omega)
    assert g.is_rotation(R, atol=1e-12)
    np.testing.assert_allclose(R, Rotation.from_rotvec(omega).as_matrix(), atol=1e-14)
    back = g.so3_log(R)
    # near pi the rotation fixes the axis only up to sign noise of order (pi - angle); compare rotations
    # and angles there, vectors elsewhere
    np.testing.assert_allclose(g.so3_exp(back), R, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), angle, atol=1e-9 if angle > 1 else 1e-15 + 1e-9 * angle)
    if angle < np.pi - 1e-6:
        np.testing.assert_allclose(back, omega, atol=1e-9 * max(angle, 1e-6))


def test_so3_log_matches_scipy_and_exact_pi():
    rng = np.random.default_rng(2)
    R = random_rotations(rng, 200)
    np.testing.assert_allclose(g.so3_log(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-10)
    for axis in (np.array([1.0, 0, 0]), unit([1.0, 2.0, -3.0])):
        R_pi = g.so3_exp(np.pi * axis)
        w = g.so3_log(R_pi)
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-9)
        assert abs(np.dot(unit(w), axis)) == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(g.so3_exp(w), R_pi, atol=1e-12)


def test_so3_single_matrix_shapes():
    R = g.so3_exp(np.array([0.1, 0.2, 0.3]))
    assert R.shape == (3, 3)
    assert g.so3_log(R).shape == (3,)
    assert g.so3_log(np.eye(3)).shape == (3,)
    np.testing.assert_allclose(g.so3_log(np.eye(3)), 0.0)
    assert g.so3_log(g.so3_exp(np.array([np.pi, 0, 0]))).shape == (3,)
    assert float(g.rotation_angle(R)) == pytest.approx(np.linalg.norm([0.1, 0.2, 0.3]), rel=1e-12)


def test_rotation_angle_between():
    rng = np.random.default_rng(3)
    A = random_rotations(rng, 10)
    omega = unit(rng.normal(size=(10, 3))) * 0.4
    B = A @ g.so3_exp(omega)
    np.testing.assert_allclose(g.rotation_angle_between(A, B), 0.4, atol=1e-12)


def test_project_rotation():
    rng = np.random.default_rng(4)
    R = random_rotations(rng, 5)
    np.testing.assert_allclose(g.project_rotation(R), R, atol=1e-12)
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    assert g.is_rotation(g.project_rotation(noisy), atol=1e-12)
    assert g.is_rotation(g.project_rotation(-R), atol=1e-12)  # det -1 input still gives a rotation
    assert not g.is_rotation(noisy)


# --------------------------------------------------------------------------------------------------
# SE(3)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.5, 2.0, 3.0])
def test_se3_exp_log_round_trip(angle):
    rng = np.random.default_rng(5)
    xi = np.column_stack([rng.normal(size=(15, 3)), unit(rng.normal(size=(15, 3))) * angle])
    T = g.se3_exp(xi)
    assert g.is_rotation(T[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (15, 1)))
    np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-9)
    np.testing.assert_allclose(g.se3_exp(g.se3_log(T)), T, atol=1e-12)


def test_se3_exp_matches_matrix_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(6)
    for _ in range(5):
        xi = rng.normal(size=6)
        twist = np.zeros((4, 4))
        twist[:3, :3] = g.hat(xi[3:])
        twist[:3, 3] = xi[:3]
        np.testing.assert_allclose(g.se3_exp(xi), expm(twist), atol=1e-12)


def test_invert_pose_and_relative_pose():
    rng = np.random.default_rng(7)
    T = g.make_pose(random_rotations(rng, 6), rng.normal(size=(6, 3)))
    np.testing.assert_allclose(g.invert_pose(T) @ T, np.broadcast_to(np.eye(4), (6, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(g.invert_pose(T), np.linalg.inv(T), atol=1e-12)
    np.testing.assert_allclose(g.invert_pose(T[0]), np.linalg.inv(T[0]), atol=1e-12)
    # b_from_a maps points in camera a to camera b
    p_world = rng.normal(size=(4, 3))
    p_a = g.transform_points(g.invert_pose(T[0]), p_world)
    p_b = g.transform_points(g.invert_pose(T[1]), p_world)
    np.testing.assert_allclose(g.transform_points(g.relative_pose(T[0], T[1]), p_a), p_b, atol=1e-12)
    np.testing.assert_allclose(g.camera_centres(T), T[:, :3, 3])


# --------------------------------------------------------------------------------------------------
# quaternions


def test_quaternions_match_scipy():
    rng = np.random.default_rng(8)
    R = random_rotations(rng, 50)
    xyzw = Rotation.from_matrix(R).as_quat()
    wxyz = g.quat_wxyz_from_rotation(R)
    assert np.all(wxyz[:, 0] >= 0)
    sign = np.sign(xyzw[:, 3:] + 1e-300)
    np.testing.assert_allclose(wxyz, sign * np.column_stack([xyzw[:, 3], xyzw[:, :3]]), atol=1e-12)
    np.testing.assert_allclose(g.rotation_from_quat_wxyz(wxyz), R, atol=1e-12)
    np.testing.assert_allclose(g.rotation_from_quat_wxyz(-3.0 * wxyz), R, atol=1e-12)  # sign and norm free
    np.testing.assert_allclose(Rotation.from_quat(g.quat_xyzw_from_wxyz(wxyz)).as_matrix(), R, atol=1e-12)
    np.testing.assert_allclose(g.quat_wxyz_from_rotation(np.eye(3)), [1.0, 0, 0, 0])
    # 90 degrees about z: w = cos 45, z = sin 45
    Rz = g.so3_exp(np.array([0, 0, np.pi / 2]))
    np.testing.assert_allclose(g.quat_wxyz_from_rotation(Rz), [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


# --------------------------------------------------------------------------------------------------
# Umeyama


@pytest.mark.parametrize("seed", range(5))
def test_umeyama_recovers_known_sim3(seed):
    rng = np.random.default_rng(10 + seed)
    src = rng.normal(size=(int(rng.integers(3, 40)), 3))
    R = random_rotations(rng, 1)[0]
    t = rng.normal(size=3) * 4
    s = float(np.exp(rng.normal()))
    dst = s * src @ R.T + t
    R_e, t_e, s_e = g.umeyama_alignment(src, dst)
    np.testing.assert_allclose(R_e, R, atol=1e-10)
    np.testing.assert_allclose(t_e, t, atol=1e-9)
    assert s_e == pytest.approx(s, rel=1e-10)
    R_r, t_r, s_r = g.umeyama_alignment(src, src @ R.T + t, with_scale=False)
    assert s_r == 1.0
    np.testing.assert_allclose(R_r, R, atol=1e-10)
    np.testing.assert_allclose(t_r, t, atol=1e-9)
    # applying the Sim(3) to poses moves centres like points and keeps rotations orthonormal
    poses = g.make_pose(random_rotations(rng, len(src)), src)
    moved = g.apply_sim3_to_poses(poses, R, t, s)
    np.testing.assert_allclose(g.camera_centres(moved), dst, atol=1e-10)
    assert g.is_rotation(moved[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(g.sim3_matrix(R, t, s)[:3] @ np.r_[src[0], 1.0], dst[0], atol=1e-10)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(20)
    src = rng.normal(size=(10, 3))
    mirrored = src * np.array([1.0, 1.0, -1.0])
    R, _, _ = g.umeyama_alignment(src, mirrored)
    assert g.is_rotation(R, atol=1e-10)
    with pytest.raises(ValueError):
        g.umeyama_alignment(src, src[:5])


def test_umeyama_matches_evo():
    evo_geometry = pytest.importorskip("evo.core.geometry")
    rng = np.random.default_rng(21)
    src = rng.normal(size=(30, 3))
    dst = 2.0 * src @ random_rotations(rng, 1)[0].T + 1.0 + 0.1 * rng.normal(size=(30, 3))
    for with_scale in (True, False):
        ours = g.umeyama_alignment(src, dst, with_scale)
        theirs = evo_geometry.umeyama_alignment(src.T, dst.T, with_scale)
        np.testing.assert_allclose(ours[0], theirs[0], atol=1e-12)
        np.testing.assert_allclose(ours[1], theirs[1], atol=1e-12)
        assert ours[2] == pytest.approx(theirs[2], rel=1e-12)


# --------------------------------------------------------------------------------------------------
# cameras


def test_look_at_is_orthonormal_and_looks_at_target():
    rng = np.random.default_rng(30)
    for _ in range(20):
        centre, target = rng.normal(size=(2, 3)) * 3
        T = g.look_at(centre, target)
        assert g.is_rotation(T[:3, :3], atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], centre)
        p_cam = g.transform_points(g.invert_pose(T), target[None])[0]
        np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-12)  # on the optical axis
        assert p_cam[2] == pytest.approx(np.linalg.norm(target - centre), rel=1e-12)  # in front
        # image up (-y) points as much as possible towards world up (+z): the camera has no roll
        assert -T[2, 1] >= 0.0
        assert abs(T[2, 0]) < 1e-12  # x axis horizontal
    # horizontal view along +y with z up: x right = +x, y down = -z
    T = g.look_at([0, 0, 0], [0, 5, 0])
    np.testing.assert_allclose(T[:3, :3], np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), atol=1e-15)
    with pytest.raises(ValueError):
        g.look_at([0, 0, 0], [0, 0, 1])


def test_scale_intrinsics_pixel_centre_convention():
    K = g.intrinsics_matrix(500.0, 400.0, 319.5, 239.5)  # centre of a 640 x 480 image
    K2 = g.scale_intrinsics(K, 0.5)
    np.testing.assert_allclose(K2, g.intrinsics_matrix(250.0, 200.0, 159.5, 119.5))  # centre of 320 x 240
    K3 = g.scale_intrinsics(K, 2.0, 0.25)
    np.testing.assert_allclose(K3[[0, 1], [0, 1]], [1000.0, 100.0])
    np.testing.assert_allclose(K3[:2, 2], [2 * 320.0 - 0.5, 0.25 * 240.0 - 0.5])
    # a point projects to the same relative place: u' = sx (u + 0.5) - 0.5
    X = np.array([[0.3, -0.2, 2.0]])
    uv, _ = g.project(K, np.eye(4), X)
    uv2, _ = g.project(K3, np.eye(4), X)
    np.testing.assert_allclose(uv2, np.array([2.0, 0.25]) * (uv + 0.5) - 0.5, atol=1e-12)
    assert np.array_equal(K, g.intrinsics_matrix(500.0, 400.0, 319.5, 239.5))  # input untouched
    batch = g.scale_intrinsics(np.stack([K, K]), 0.5)
    np.testing.assert_allclose(batch[1], K2)


def test_project_and_projection_matrix():
    rng = np.random.default_rng(31)
    K = g.intrinsics_matrix(300.0, 310.0, 160.0, 120.0)
    world_from_cam = g.look_at([0, -4, 1], [0, 0, 0])
    cam_from_world = g.invert_pose(world_from_cam)
    X = rng.normal(size=(30, 3)) * 0.5
    uv, z = g.project(K, cam_from_world, X)
    x_h = np.column_stack([X, np.ones(30)]) @ g.projection_matrix(K, cam_from_world).T
    np.testing.assert_allclose(uv, x_h[:, :2] / x_h[:, 2:], atol=1e-10)
    np.testing.assert_allclose(z, x_h[:, 2], atol=1e-12)
    assert np.all(z > 0)


def test_fundamental_from_poses_zero_epipolar_error():
    rng = np.random.default_rng(32)
    K_a = g.intrinsics_matrix(500.0, 510.0, 320.0, 240.0)
    K_b = g.intrinsics_matrix(450.0, 455.0, 300.0, 250.0)
    X = rng.normal(size=(50, 3))
    wfc_a = g.look_at([4.0, -3.0, 1.0], [0, 0, 0])
    wfc_b = g.look_at([-2.0, -4.5, 2.0], [0.2, 0, 0])
    uv_a, z_a = g.project(K_a, g.invert_pose(wfc_a), X)
    uv_b, z_b = g.project(K_b, g.invert_pose(wfc_b), X)
    assert np.all(z_a > 0) and np.all(z_b > 0)
    F = g.fundamental_from_poses(K_a, wfc_a, K_b, wfc_b)
    np.testing.assert_allclose(g.symmetric_epipolar_distance(F, uv_a, uv_b), 0.0, atol=1e-9)
    # swapped roles break it (F must be used as x_b^T F x_a)
    assert np.median(g.symmetric_epipolar_distance(F, uv_b, uv_a)) > 1.0
    # matches the OpenCV-style F from projection matrices up to scale
    b_from_a = g.relative_pose(wfc_a, wfc_b)
    E = g.essential_from_pose(b_from_a)
    xa = np.column_stack([uv_a, np.ones(50)]) @ np.linalg.inv(K_a).T
    xb = np.column_stack([uv_b, np.ones(50)]) @ np.linalg.inv(K_b).T
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", xb, E, xa), 0.0, atol=1e-12)
    # an off-line point is as far as its offset perpendicular to the epipolar line
    line_b = F @ np.r_[uv_a[0], 1.0]
    normal = line_b[:2] / np.linalg.norm(line_b[:2])
    shifted = uv_b[:1] + 2.0 * normal
    d = g.symmetric_epipolar_distance(F, uv_a[:1], shifted)[0]
    line_a = F.T @ np.r_[shifted[0], 1.0]
    r = abs(line_a @ np.r_[uv_a[0], 1.0])
    assert d == pytest.approx(0.5 * (2.0 + r / np.hypot(*line_a[:2])), rel=1e-9)


# --------------------------------------------------------------------------------------------------
# dataset conventions


def test_opengl_conversion_known_case():
    # an OpenGL camera at the origin looks down -z with +y up; in OpenCV axes it looks down world -z
    # with image-down = world -y
    c2w_gl = np.eye(4)
    wfc = g.world_from_cam_from_opengl(c2w_gl)
    np.testing.assert_allclose(wfc[:3, 2], [0, 0, -1])  # forward
    np.testing.assert_allclose(wfc[:3, 1], [0, -1, 0])  # down
    np.testing.assert_allclose(wfc[:3, 0], [1, 0, 0])  # right
    rng = np.random.default_rng(40)
    T = g.make_pose(random_rotations(rng, 4), rng.normal(size=(4, 3)))
    np.testing.assert_allclose(g.opengl_from_world_from_cam(g.world_from_cam_from_opengl(T)), T, atol=1e-15)
    np.testing.assert_allclose(g.world_from_cam_from_opengl(T[:, :3, :]), g.world_from_cam_from_opengl(T))
    # a point in front of the OpenGL camera (negative z_gl) has positive OpenCV depth
    p_world = g.transform_points(T[0], np.array([[0.1, 0.2, -3.0]]))
    depth = g.transform_points(g.invert_pose(g.world_from_cam_from_opengl(T[0])), p_world)[0, 2]
    assert depth == pytest.approx(3.0, rel=1e-12)


def test_llff_conversion_known_case():
    # LLFF columns are (down, right, back) and then centre, hwf
    down, right, back = np.array([0, 0, -1.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0])
    centre = np.array([1.0, 2.0, 3.0])
    row = np.column_stack([down, right, back, centre, [378.0, 504.0, 400.0]])[None]
    wfc = g.world_from_cam_from_llff(row)
    np.testing.assert_allclose(wfc[0, :3, 0], right)
    np.testing.assert_allclose(wfc[0, :3, 1], down)
    np.testing.assert_allclose(wfc[0, :3, 2], -back)  # forward
    np.testing.assert_allclose(wfc[0, :3, 3], centre)
    assert g.is_rotation(wfc[0, :3, :3])


@pytest.mark.real_data
def test_llff_file_gives_rotations():
    from tests.conftest import require_data

    path = require_data("nerf_llff_data/fern/poses_bounds.npy")
    rows = np.load(path)[:, :15].reshape(-1, 3, 5)
    wfc = g.world_from_cam_from_llff(rows)
    assert g.is_rotation(wfc[:, :3, :3], atol=1e-4)


def test_colmap_middlebury_strecha_conventions():
    rng = np.random.default_rng(41)
    R_cw = random_rotations(rng, 1)[0]
    t_cw = rng.normal(size=3)
    wfc = g.world_from_cam_from_cam_from_world(R_cw, t_cw)
    np.testing.assert_allclose(g.invert_pose(wfc), g.make_pose(R_cw, t_cw), atol=1e-12)
    np.testing.assert_allclose(
        g.world_from_cam_from_colmap(g.quat_wxyz_from_rotation(R_cw), t_cw), wfc, atol=1e-12
    )
    np.testing.assert_allclose(g.world_from_cam_from_strecha(R_cw.T, -R_cw.T @ t_cw), wfc, atol=1e-12)
