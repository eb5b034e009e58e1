"""Rigid-body geometry and pose conventions, pure numpy (no I/O).

Convention: a pose is `world_from_cam`, a (4, 4) float64 camera-to-world matrix with OpenCV camera
axes (x right, y down, z forward). `cam_from_world` is its inverse. Intrinsics `K` are (3, 3) in pixels
of the image actually loaded, principal point in the pixel-centre convention (pixel (0, 0) has its
centre at (0, 0)). Batched functions accept leading dimensions `(..., 4, 4)`.

Quaternions: `wxyz` (scalar first) unless a name says `xyzw`. Rerun and scipy use xyzw; COLMAP, kornia
and evo use wxyz.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12

# --------------------------------------------------------------------------------------------------
# Small helpers


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrices of vectors. v: (..., 3) -> (..., 3, 3), hat(a) @ b == cross(a, b)."""
    v = np.asarray(v, dtype=np.float64)
    zero = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([zero, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], zero, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], zero], -1),
        ],
        -2,
    )


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into (..., 4, 4) homogeneous matrices."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4): `cam_from_world = invert_pose(world_from_cam)`."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def camera_centres(world_from_cam: np.ndarray) -> np.ndarray:
    """Camera centres in world coordinates. (..., 4, 4) -> (..., 3)."""
    return np.asarray(world_from_cam)[..., :3, 3].copy()


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to points (N, 3) -> (N, 3)."""
    return points_b @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def project_rotation(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to each (..., 3, 3) matrix, via SVD with det fixed to +1."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros(M.shape[:-2] + (3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return U @ D @ Vt


def is_rotation(R: np.ndarray, atol: float = 1e-6) -> bool:
    """True if every (..., 3, 3) matrix is orthonormal with determinant +1 to `atol`."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    return bool(
        np.allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=atol)
        and np.allclose(np.linalg.det(R), 1.0, atol=atol)
    )


# --------------------------------------------------------------------------------------------------
# SO(3) / SE(3)


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: axis-angle vectors (..., 3) [radians] -> rotations (..., 3, 3)."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    W = hat(omega)
    W2 = W @ W
    small = theta < 1e-8
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    return np.eye(3) + a * W + b * W2


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) -> axis-angle vectors (..., 3), angle in [0, pi].

    Stable near 0 and near pi (uses the symmetric part there instead of dividing by sin).
    """
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    vee = np.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    # atan2(sin, cos) instead of arccos(cos): arccos loses half the digits near 0 and near pi
    # (an error of ~1e-8 rad at pi - 1e-8), atan2 keeps full precision everywhere
    theta = np.arctan2(0.5 * np.linalg.norm(vee, axis=-1), cos)
    sin = np.sin(theta)
    out = np.empty(R.shape[:-2] + (3,))
    small = theta < 1e-6
    near_pi = theta > np.pi - 1e-3
    regular = ~small & ~near_pi
    th = theta[..., None]
    out[regular] = (vee * (th / (2.0 * np.where(sin == 0, 1.0, sin))[..., None]))[regular]
    out[small] = (0.5 * vee * (1.0 + theta[..., None] ** 2 / 6.0))[small]
    if np.any(near_pi):
        # R = I + sin W + (1-cos) W^2 with W = hat(axis); near pi, (R + R^T)/2 - cos I = (1-cos) a a^T
        Rn = R[near_pi]
        cn = cos[near_pi]
        B = (Rn + np.swapaxes(Rn, -1, -2)) / 2.0 - cn[:, None, None] * np.eye(3)
        B = B / (1.0 - cn)[:, None, None]
        idx = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(idx)), idx] / np.sqrt(
            np.maximum(B[np.arange(len(idx)), idx, idx], _EPS)
        )[:, None]
        # fix the sign with the antisymmetric part (sin > 0 for theta < pi)
        sgn = np.sign(np.einsum("ni,ni->n", axis, vee[near_pi]))
        sgn[sgn == 0] = 1.0
        axis = axis * sgn[:, None]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[near_pi] = axis * theta[near_pi][:, None]
    return out


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Geodesic angle [radians] of rotations (..., 3, 3), in [0, pi]."""
    return np.linalg.norm(so3_log(R), axis=-1)


def rotation_angle_between(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle [radians] between rotations: angle(R_a^T R_b). Shapes (..., 3, 3) -> (...)."""
    return rotation_angle(np.swapaxes(R_a, -1, -2) @ R_b)


def _so3_left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(omega, axis=-1)[..., None, None]
    W = hat(omega)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(th)) / th**2)
    b = np.where(small, 1.0 / 6.0 - theta**2 / 120.0, (th - np.sin(th)) / th**3)
    return np.eye(3) + a * W + b * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twists (..., 6) ordered [rho (translation part), omega (rotation)] -> (..., 4, 4)."""
    xi = np.asarray(xi, dtype=np.float64)
    rho, omega = xi[..., :3], xi[..., 3:]
    R = so3_exp(omega)
    t = np.einsum("...ij,...j->...i", _so3_left_jacobian(omega), rho)
    return make_pose(R, t)


def se3_log(T: np.ndarray) -> np.ndarray:
    """Rigid transforms (..., 4, 4) -> twists (..., 6) [rho, omega]; inverse of `se3_exp`."""
    T = np.asarray(T, dtype=np.float64)
    omega = so3_log(T[..., :3, :3])
    J = _so3_left_jacobian(omega)
    rho = np.linalg.solve(J, T[..., :3, 3][..., None])[..., 0]
    return np.concatenate([rho, omega], -1)


# --------------------------------------------------------------------------------------------------
# Quaternions


def quat_wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) -> unit quaternions (..., 4) in wxyz order with w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], -1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape(R.shape[:-2] + (4,))


def rotation_from_quat_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) wxyz (normalised here) -> rotations (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_xyzw_from_wxyz(q: np.ndarray) -> np.ndarray:
    """Reorder quaternions (..., 4) from wxyz to xyzw (Rerun, scipy)."""
    q = np.asarray(q)
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


# --------------------------------------------------------------------------------------------------
# Similarity alignment


def umeyama_alignment(
    source: np.ndarray, target: np.ndarray, with_scale: bool = True
) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares similarity (R, t, s) with target ~= s * R @ source + t (Umeyama 1991).

    source, target: (N, 3) corresponding points, N >= 3 for a unique rotation (N >= 2 with scale
    gives a rotation about the line that is arbitrary but still minimises the error).
    Returns R (3, 3), t (3,), s (float; 1.0 if `with_scale` is False). Matches evo's
    `geometry.umeyama_alignment` (same formula, same reflection handling).
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"umeyama_alignment: need two (N, 3) arrays, got {source.shape}, {target.shape}")
    n = source.shape[0]
    mu_s = source.mean(0)
    mu_t = target.mean(0)
    var_s = np.sum((source - mu_s) ** 2) / n
    cov = (target - mu_t).T @ (source - mu_s) / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > _EPS else 1.0
    t = mu_t - s * R @ mu_s
    return R, t, s


def sim3_matrix(R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """(4, 4) similarity x -> s R x + t."""
    T = make_pose(s * np.asarray(R), t)
    return T


def apply_sim3_to_poses(
    world_from_cam: np.ndarray, R: np.ndarray, t: np.ndarray, s: float
) -> np.ndarray:
    """Map camera poses (N, 4, 4) through x -> s R x + t: rotations become R @ R_i, centres s R c_i + t.

    The result is again a rigid `world_from_cam` (scale acts on positions only), as evo does for Sim(3).
    """
    out = np.array(world_from_cam, dtype=np.float64, copy=True)
    out[..., :3, :3] = R @ out[..., :3, :3]
    out[..., :3, 3] = s * out[..., :3, 3] @ R.T + t
    return out


# --------------------------------------------------------------------------------------------------
# Projection and epipolar geometry


def project(K: np.ndarray, cam_from_world: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) into a pinhole camera. Returns pixels (N, 2) and depths z (N,)."""
    p_cam = transform_points(cam_from_world, points_world)
    z = p_cam[:, 2]
    uv = p_cam @ np.asarray(K).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uv[:, :2] / uv[:, 2:3]
    return uv, z


def projection_matrix(K: np.ndarray, cam_from_world: np.ndarray) -> np.ndarray:
    """P = K [R | t] (3, 4) from intrinsics and a cam_from_world (4, 4)."""
    return np.asarray(K) @ np.asarray(cam_from_world)[:3, :]


def relative_pose(world_from_cam_a: np.ndarray, world_from_cam_b: np.ndarray) -> np.ndarray:
    """`b_from_a`: maps points in camera a's frame to camera b's frame. (4, 4) each -> (4, 4)."""
    return invert_pose(world_from_cam_b) @ world_from_cam_a


def essential_from_pose(b_from_a: np.ndarray) -> np.ndarray:
    """E with x_b^T E x_a = 0 for normalised coordinates, from the relative pose b_from_a (4, 4)."""
    return hat(b_from_a[:3, 3]) @ b_from_a[:3, :3]


def fundamental_from_poses(
    K_a: np.ndarray, world_from_cam_a: np.ndarray, K_b: np.ndarray, world_from_cam_b: np.ndarray
) -> np.ndarray:
    """F (3, 3) with [u_b, v_b, 1] F [u_a, v_a, 1]^T = 0, from two calibrated cameras."""
    E = essential_from_pose(relative_pose(world_from_cam_a, world_from_cam_b))
    return np.linalg.inv(K_b).T @ E @ np.linalg.inv(K_a)


def symmetric_epipolar_distance(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Mean of the two point-to-epipolar-line distances [px] for matches uv_a, uv_b: (N, 2) -> (N,)."""
    xa = np.column_stack([uv_a, np.ones(len(uv_a))])
    xb = np.column_stack([uv_b, np.ones(len(uv_b))])
    lb = xa @ F.T  # lines in image b
    la = xb @ F  # lines in image a
    r = np.abs(np.sum(xb * lb, 1))
    return 0.5 * (r / np.hypot(lb[:, 0], lb[:, 1]) + r / np.hypot(la[:, 0], la[:, 1]))


# --------------------------------------------------------------------------------------------------
# Conversions from dataset conventions (each returns world_from_cam in OpenCV axes)

# OpenGL/Blender camera axes are (right, up, back); OpenCV are (right, down, forward).
OPENCV_FROM_OPENGL_CAM = np.diag([1.0, -1.0, -1.0, 1.0])


def world_from_cam_from_opengl(c2w_gl: np.ndarray) -> np.ndarray:
    """Blender/NeRF/OpenGL camera-to-world (..., 4, 4) (or (..., 3, 4)) -> OpenCV world_from_cam."""
    c2w_gl = np.asarray(c2w_gl, dtype=np.float64)
    if c2w_gl.shape[-2:] == (3, 4):
        c2w_gl = make_pose(c2w_gl[..., :3, :3], c2w_gl[..., :3, 3])
    return c2w_gl @ OPENCV_FROM_OPENGL_CAM


def opengl_from_world_from_cam(world_from_cam: np.ndarray) -> np.ndarray:
    """Inverse of `world_from_cam_from_opengl`: OpenCV world_from_cam -> OpenGL camera-to-world."""
    return np.asarray(world_from_cam, dtype=np.float64) @ OPENCV_FROM_OPENGL_CAM


def world_from_cam_from_llff(poses_3x5: np.ndarray) -> np.ndarray:
    """LLFF `poses_bounds.npy` rows reshaped (N, 3, 5) -> OpenCV world_from_cam (N, 4, 4).

    LLFF rotation columns are the camera's (down, right, back) axes in world coordinates, so the OpenCV
    axes (right, down, forward) are (c1, c0, -c2). Column 3 is the centre, column 4 is hwf (ignored here).
    """
    p = np.asarray(poses_3x5, dtype=np.float64)
    R = np.stack([p[:, :, 1], p[:, :, 0], -p[:, :, 2]], -1)
    return make_pose(R, p[:, :, 3])


def world_from_cam_from_cam_from_world(R_cw: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
    """COLMAP / Middlebury style x_cam = R X + t (R (..., 3, 3), t (..., 3)) -> world_from_cam."""
    return invert_pose(make_pose(R_cw, t_cw))


def world_from_cam_from_colmap(quat_wxyz: np.ndarray, t_cw: np.ndarray) -> np.ndarray:
    """COLMAP images.txt (QW QX QY QZ, TX TY TZ) cam_from_world -> world_from_cam (..., 4, 4)."""
    return world_from_cam_from_cam_from_world(rotation_from_quat_wxyz(quat_wxyz), t_cw)


def world_from_cam_from_strecha(R_c2w: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Strecha .camera: R is camera-to-world (OpenCV axes), C the centre -> world_from_cam (4, 4)."""
    return make_pose(R_c2w, centre)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float | None = None) -> np.ndarray:
    """Intrinsics for an image resized by (sx, sy) with the pixel-centre convention.

    u' = sx (u + 0.5) - 0.5, so cx' = sx (cx + 0.5) - 0.5; focal lengths scale by sx, sy.
    """
    sy = sx if sy is None else sy
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[..., 0, 0] *= sx
    K2[..., 0, 1] *= sx
    K2[..., 1, 1] *= sy
    K2[..., 0, 2] = sx * (K2[..., 0, 2] + 0.5) - 0.5
    K2[..., 1, 2] = sy * (K2[..., 1, 2] + 0.5) - 0.5
    return K2


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) pinhole intrinsics."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV world_from_cam (4, 4) for a camera at `centre` looking at `target`; `up` is world-up.

    The camera's -y (image up) is aligned as closely as possible with `up`.
    """
    centre = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.column_stack([x, y, z]), centre)
