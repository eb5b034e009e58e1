"""harness.core.metrics: evo as the oracle for ATE/rotation/RPE, known answers for the rest."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from harness.core import geometry as g
from harness.core import metrics as m
from tests.conftest import require_data

evo_traj = pytest.importorskip("evo.core.trajectory")
evo_metrics = pytest.importorskip("evo.core.metrics")

REL = 1e-6  # relative agreement with evo (both are float64; observed differences are ~1e-14)


# --------------------------------------------------------------------------------------------------
# helpers


def random_trajectory(rng: np.random.Generator, n: int, step: float = 0.3) -> np.ndarray:
    """A smooth-ish random walk of world_from_cam poses (n, 4, 4)."""
    poses = [g.make_pose(g.so3_exp(rng.normal(size=3)), rng.normal(size=3))]
    for _ in range(n - 1):
        poses.append(poses[-1] @ g.se3_exp(np.r_[rng.normal(size=3) * step, rng.normal(size=3) * 0.1]))
    return np.stack(poses)


def random_sim3(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    return g.so3_exp(rng.normal(size=3) * 2.0), rng.normal(size=3) * 5.0, float(np.exp(rng.normal()))


def perturb(rng: np.random.Generator, poses: np.ndarray, sigma_t: float, sigma_r: float) -> np.ndarray:
    noise = g.se3_exp(np.column_stack([rng.normal(size=(len(poses), 3)) * sigma_t,
                                       rng.normal(size=(len(poses), 3)) * sigma_r]))
    return poses @ noise


def evo_numbers(est: np.ndarray, ref: np.ndarray, delta: int = 1) -> dict:
    """evo's ATE rmse, APE rotation mean, RPE rmse after align(correct_scale=True)."""
    traj_est = evo_traj.PosePath3D(poses_se3=list(est))
    traj_ref = evo_traj.PosePath3D(poses_se3=list(ref))
    traj_est.align(traj_ref, correct_scale=True)
    PR, ST = evo_metrics.PoseRelation, evo_metrics.StatisticsType
    out = {}
    for key, metric, stat in [
        ("ate_rmse", evo_metrics.APE(PR.translation_part), ST.rmse),
        ("rot_err_deg", evo_metrics.APE(PR.rotation_angle_deg), ST.mean),
        ("rpe_trans", evo_metrics.RPE(PR.translation_part, delta, evo_metrics.Unit.frames), ST.rmse),
        ("rpe_rot_deg", evo_metrics.RPE(PR.rotation_angle_deg, delta, evo_metrics.Unit.frames), ST.rmse),
    ]:
        metric.process_data((traj_ref, traj_est))
        out[key] = metric.get_statistic(stat)
    return out


def assert_matches_evo(ours: dict, theirs: dict) -> None:
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, rel=REL, abs=1e-12), key


# --------------------------------------------------------------------------------------------------
# against evo


@pytest.mark.parametrize("seed", range(8))
def test_random_trajectories_match_evo(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 60))
    ref = random_trajectory(rng, n)
    R, t, s = random_sim3(rng)
    est = perturb(rng, g.apply_sim3_to_poses(ref, R, t, s), sigma_t=0.05 * s, sigma_r=0.03)
    ours = m.evaluate_poses(est, ref, np.ones(n, bool))
    assert_matches_evo(ours, evo_numbers(est, ref))


@pytest.mark.parametrize("delta", [2, 3])
def test_rpe_delta_matches_evo(delta):
    rng = np.random.default_rng(100 + delta)
    ref = random_trajectory(rng, 25)
    est = perturb(rng, g.apply_sim3_to_poses(ref, *random_sim3(rng)), 0.1, 0.05)
    ours = m.evaluate_poses(est, ref, np.ones(25, bool), rpe_delta=delta)
    assert_matches_evo(ours, evo_numbers(est, ref, delta))


def test_align_sim3_matches_evo():
    rng = np.random.default_rng(7)
    ref = random_trajectory(rng, 20)
    est = perturb(rng, g.apply_sim3_to_poses(ref, *random_sim3(rng)), 0.1, 0.05)
    R, t, s = m.align_sim3(est, ref, np.ones(20, bool))
    traj_est = evo_traj.PosePath3D(poses_se3=list(est))
    r_evo, t_evo, s_evo = traj_est.align(evo_traj.PosePath3D(poses_se3=list(ref)), correct_scale=True)
    np.testing.assert_allclose(R, r_evo, atol=1e-10)
    np.testing.assert_allclose(t, t_evo, atol=1e-9)
    assert s == pytest.approx(s_evo, rel=1e-10)
    aligned = g.apply_sim3_to_poses(est, R, t, s)
    np.testing.assert_allclose(aligned, np.stack(traj_est.poses_se3), atol=1e-9)
    R1, _, s1 = m.align_sim3(est, ref, np.ones(20, bool), with_scale=False)
    assert s1 == 1.0 and g.is_rotation(R1)


def _load_tum_pair(folder, ref_name, est_name):
    from evo.core import sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(folder / ref_name))
    est = file_interface.read_tum_trajectory_file(str(folder / est_name))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    return np.stack(est.poses_se3), np.stack(ref.poses_se3)


@pytest.mark.real_data
@pytest.mark.parametrize(
    "ref_name, est_name",
    [
        ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-rgbdslam.txt"),
        ("freiburg1_xyz-groundtruth.txt", "freiburg1_xyz-ORB_kf_mono.txt"),
        ("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt"),
        ("fr2_desk_groundtruth.txt", "fr2_desk_ORB_kf_mono.txt"),
    ],
)
def test_tum_files_match_evo(ref_name, est_name):
    folder = require_data("trajectories/evo_testdata")
    est, ref = _load_tum_pair(folder, ref_name, est_name)
    ours = m.evaluate_poses(est, ref, np.ones(len(est), bool))
    assert ours["n_registered"] == len(est) > 10
    assert_matches_evo(ours, evo_numbers(est, ref))


@pytest.mark.real_data
@pytest.mark.parametrize("est_name", ["KITTI_00_ORB.txt", "KITTI_00_SPTAM.txt"])
def test_kitti_files_match_evo(est_name):
    from evo.tools import file_interface

    folder = require_data("trajectories/evo_testdata")
    # every 4th of the 4541 frames: the all-pairs AUC is O(N^2) and evo's loops are slow; still real data
    ref = np.stack(file_interface.read_kitti_poses_file(str(folder / "KITTI_00_gt.txt")).poses_se3)[::4]
    est = np.stack(file_interface.read_kitti_poses_file(str(folder / est_name)).poses_se3)[::4]
    ours = m.evaluate_poses(est, ref, np.ones(len(est), bool))
    assert_matches_evo(ours, evo_numbers(est, ref))
    assert 0.0 < ours["ate_rel"] < 1.0


# --------------------------------------------------------------------------------------------------
# known answers


def test_identity_gives_zero():
    rng = np.random.default_rng(1)
    ref = random_trajectory(rng, 12)
    out = m.evaluate_poses(ref, ref, np.ones(12, bool))
    for key in ("ate_rmse", "ate_rel", "rot_err_deg", "rpe_trans", "rpe_rot_deg", "barf_rot_deg", "barf_trans_x100"):
        assert out[key] == pytest.approx(0.0, abs=1e-7), key
    assert out["auc_rot_5"] == out["auc_rot_15"] == out["auc_rot_30"] == 1.0
    assert out["n_registered"] == 12 and out["registration_rate"] == 1.0
    assert set(out) == set(m.METRIC_KEYS)


def test_pure_sim3_of_reference_gives_zero_and_recovers_scale():
    rng = np.random.default_rng(2)
    ref = random_trajectory(rng, 15)
    R, t, s = random_sim3(rng)
    est = g.apply_sim3_to_poses(ref, R, t, s)  # est centres = s R ref + t
    R_a, t_a, s_a = m.align_sim3(est, ref, np.ones(15, bool))
    assert s_a == pytest.approx(1.0 / s, rel=1e-10)
    np.testing.assert_allclose(R_a, R.T, atol=1e-10)
    out = m.evaluate_poses(est, ref, np.ones(15, bool))
    for key in ("ate_rmse", "rot_err_deg", "rpe_trans", "rpe_rot_deg", "barf_rot_deg", "barf_trans_x100"):
        assert out[key] == pytest.approx(0.0, abs=1e-6), key


def test_one_camera_rotated_about_its_centre():
    rng = np.random.default_rng(3)
    n, k = 10, 4
    ref = random_trajectory(rng, n)
    est = g.apply_sim3_to_poses(ref, *random_sim3(rng))
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    est[k, :3, :3] = est[k, :3, :3] @ g.so3_exp(np.radians(10.0) * axis)  # centre unchanged
    out = m.evaluate_poses(est, ref, np.ones(n, bool))
    assert out["rot_err_deg"] == pytest.approx(10.0 / n, abs=1e-9)
    assert out["barf_rot_deg"] == pytest.approx(10.0 / n, abs=1e-9)
    assert out["ate_rmse"] == pytest.approx(0.0, abs=1e-9)
    # frame k takes part in RPE pairs (k-1, k) and (k, k+1), each with a 10 degree rotation error
    assert out["rpe_rot_deg"] == pytest.approx(np.sqrt(2 * 10.0**2 / (n - 1)), rel=1e-9)
    errors = m.relative_rotation_errors(est, ref, np.ones(n, bool))
    i, j = np.triu_indices(n, 1)
    involved = (i == k) | (j == k)
    np.testing.assert_allclose(errors[involved], 10.0, atol=1e-9)
    np.testing.assert_allclose(errors[~involved], 0.0, atol=1e-6)
    p = len(errors)
    n_zero = p - (n - 1)
    assert out["auc_rot_5"] == pytest.approx(n_zero / p, abs=1e-6)
    # recall is interpolated linearly between the last zero error and the first 10-degree error
    expected_15 = (10.0 * (n_zero / p + (n_zero + 1) / p) / 2 + 5.0) / 15.0
    assert out["auc_rot_15"] == pytest.approx(expected_15, abs=1e-6)


def _octahedron_with_noise(sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Reference centres at +-e_k (each twice) and estimate centres offset by +-sigma e_{k+1}.

    The offsets have zero mean and zero cross-covariance with the centres, so Umeyama's rotation is I,
    its scale 1 / (1 + sigma^2), and ATE = sigma / sqrt(1 + sigma^2) exactly.
    """
    ref_c, est_c = [], []
    for k in range(3):
        for sign_c in (1.0, -1.0):
            for sign_d in (1.0, -1.0):
                c = np.zeros(3)
                c[k] = sign_c
                d = np.zeros(3)
                d[(k + 1) % 3] = sign_d * sigma
                ref_c.append(c)
                est_c.append(c + d)
    eye = np.eye(3)
    return g.make_pose(np.broadcast_to(eye, (12, 3, 3)), np.array(est_c)), g.make_pose(
        np.broadcast_to(eye, (12, 3, 3)), np.array(ref_c)
    )


@pytest.mark.parametrize("sigma", [0.01, 0.1, 0.5])
def test_translation_noise_of_known_magnitude(sigma):
    est, ref = _octahedron_with_noise(sigma)
    reg = np.ones(12, bool)
    R, t, s = m.align_sim3(est, ref, reg)
    np.testing.assert_allclose(R, np.eye(3), atol=1e-12)
    assert s == pytest.approx(1.0 / (1.0 + sigma**2), rel=1e-12)
    out = m.evaluate_poses(est, ref, reg)
    assert out["ate_rmse"] == pytest.approx(sigma / np.sqrt(1.0 + sigma**2), rel=1e-12)
    assert out["ate_rel"] == pytest.approx(out["ate_rmse"], rel=1e-12)  # reference RMS spread is 1
    assert out["rot_err_deg"] == pytest.approx(0.0, abs=1e-12)
    # BARF scales by the ratio of RMS spreads: s = 1 / sqrt(1 + sigma^2); with R = I every camera's
    # world-to-camera translation error is |(s - 1) c + s d| = sqrt((1 - s)^2 + s^2 sigma^2)
    s_barf = 1.0 / np.sqrt(1.0 + sigma**2)
    assert m.barf_alignment(est, ref, reg)[2] == pytest.approx(s_barf, rel=1e-12)
    expected = 100.0 * np.sqrt((1.0 - s_barf) ** 2 + s_barf**2 * sigma**2)
    assert out["barf_trans_x100"] == pytest.approx(expected, rel=1e-10)
    assert m.align_sim3(est, ref, reg, with_scale=False)[2] == 1.0


def _barf_reference(est_w2c: np.ndarray, ref_w2c: np.ndarray) -> tuple[float, float]:
    """A transcription of BARF's prealign_cameras + evaluate_camera_alignment (numpy, (N, 3, 4) w2c)."""
    center_pred = -np.einsum("nji,nj->ni", est_w2c[:, :, :3], est_w2c[:, :, 3])
    center_gt = -np.einsum("nji,nj->ni", ref_w2c[:, :, :3], ref_w2c[:, :, 3])
    X0, X1 = center_gt, center_pred
    t0, t1 = X0.mean(0, keepdims=True), X1.mean(0, keepdims=True)
    X0c, X1c = X0 - t0, X1 - t1
    s0, s1 = np.sqrt((X0c**2).sum(-1).mean()), np.sqrt((X1c**2).sum(-1).mean())
    U, _, Vh = np.linalg.svd((X0c / s0).T @ (X1c / s1))
    R = U @ Vh
    assert np.linalg.det(R) > 0  # BARF's row flip for reflections is not exercised here
    center_aligned = (X1 - t1) / s1 @ R.T * s0 + t0
    R_aligned = est_w2c[:, :, :3] @ R.T
    t_aligned = -np.einsum("nij,nj->ni", R_aligned, center_aligned)
    trace = np.einsum("nij,nij->n", R_aligned, ref_w2c[:, :, :3])  # trace(R1 R2^T)
    r_err = np.arccos(np.clip((trace - 1) / 2, -1, 1))
    t_err = np.linalg.norm(t_aligned - ref_w2c[:, :, 3], axis=-1)
    return float(np.degrees(r_err.mean())), float(t_err.mean())


@pytest.mark.parametrize("seed", range(4))
def test_barf_matches_transcription_of_barf_code(seed):
    rng = np.random.default_rng(50 + seed)
    ref = random_trajectory(rng, 20)
    est = perturb(rng, g.apply_sim3_to_poses(ref, *random_sim3(rng)), 0.2, 0.05)
    rot, trans = _barf_reference(g.invert_pose(est)[:, :3], g.invert_pose(ref)[:, :3])
    out = m.evaluate_poses(est, ref, np.ones(20, bool))
    assert out["barf_rot_deg"] == pytest.approx(rot, rel=1e-8)
    assert out["barf_trans_x100"] == pytest.approx(100.0 * trans, rel=1e-8)


def test_pose_auc_known_values():
    errors = np.array([4.0, 1.0, 3.0, 2.0])
    # recall points (0,0) (1,.25) (2,.5) (3,.75) (4,1) then flat: area to 5 is 3.0
    assert m.pose_auc(errors, [5.0]) == pytest.approx([0.6])
    # to 2: (0,0)-(1,.25)-(2,.25): an error equal to the threshold is not yet counted (SuperGlue's rule)
    assert m.pose_auc(errors, [2.0]) == pytest.approx([0.1875])
    assert m.pose_auc(np.zeros(5), [5, 15, 30]) == pytest.approx([1.0, 1.0, 1.0])
    assert m.pose_auc(np.full(5, np.inf), [5, 30]) == [0.0, 0.0]
    assert m.pose_auc(np.array([0.0, 0.0, np.inf, np.nan]), [5.0]) == pytest.approx([0.5])
    assert m.pose_auc(np.array([]), [5.0]) == [0.0]
    assert m.pose_auc(np.array([10.0]), [5.0]) == [0.0]


def test_unregistered_images_are_excluded_and_fail_auc():
    rng = np.random.default_rng(4)
    n = 12
    ref = random_trajectory(rng, n)
    est = perturb(rng, g.apply_sim3_to_poses(ref, *random_sim3(rng)), 0.05, 0.02)
    reg = np.ones(n, bool)
    reg[[3, 7]] = False
    est_nan = est.copy()
    est_nan[~reg] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = m.evaluate_poses(est_nan, ref, reg)
    assert out["n_registered"] == 10 and out["registration_rate"] == pytest.approx(10 / 12)
    # alignment and absolute errors are those of the registered subset alone
    subset = m.evaluate_poses(est[reg], ref[reg], np.ones(10, bool))
    for key in ("ate_rmse", "ate_rel", "rot_err_deg", "barf_rot_deg", "barf_trans_x100"):
        assert out[key] == pytest.approx(subset[key], rel=1e-12), key
    # RPE uses only consecutive pairs of the full sequence where both frames are registered
    pairs = m.rpe_pairs(reg)
    assert [tuple(p) for p in pairs] == [(0, 1), (1, 2), (4, 5), (5, 6), (8, 9), (9, 10), (10, 11)]
    # pairs with an unregistered image are failures
    errors = m.relative_rotation_errors(est_nan, ref, reg)
    i, j = np.triu_indices(n, 1)
    assert np.all(np.isinf(errors[~reg[i] | ~reg[j]]))
    assert np.all(np.isfinite(errors[reg[i] & reg[j]]))
    fraction_ok = 45 / 66  # C(10, 2) of C(12, 2)
    assert out["auc_rot_30"] <= fraction_ok + 1e-12
    assert out["auc_rot_30"] == pytest.approx(m.pose_auc(errors, [30.0])[0])


def test_fewer_than_three_registered_gives_none():
    rng = np.random.default_rng(5)
    ref = random_trajectory(rng, 6)
    est = ref.copy()
    reg = np.zeros(6, bool)
    reg[[1, 2]] = True
    est[~reg] = np.nan
    out = m.evaluate_poses(est, ref, reg)
    for key in ("ate_rmse", "ate_rel", "rot_err_deg", "rpe_trans", "rpe_rot_deg", "barf_rot_deg", "barf_trans_x100"):
        assert out[key] is None, key
    assert out["n_registered"] == 2
    assert out["auc_rot_5"] == pytest.approx(1.0 / 15.0)  # one good pair of 15
    with pytest.raises(ValueError):
        m.align_sim3(est, ref, reg)
    none_registered = m.evaluate_poses(np.full_like(ref, np.nan), ref, np.zeros(6, bool))
    assert none_registered["auc_rot_30"] == 0.0 and none_registered["ate_rmse"] is None


def test_bad_inputs_raise():
    ref = random_trajectory(np.random.default_rng(6), 5)
    with pytest.raises(ValueError):
        m.evaluate_poses(ref[:4], ref, np.ones(4, bool))
    with pytest.raises(ValueError):
        m.evaluate_poses(ref, ref, np.ones(4, bool))
    est = ref.copy()
    est[2] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        m.evaluate_poses(est, ref, np.ones(5, bool))
    # registered=None means "rows with finite poses"
    assert m.evaluate_poses(est, ref, None)["n_registered"] == 4


def test_translation_direction_error():
    a = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 2.0, 0], [1.0, 1.0, 0], [0, 0, 0], [1e-9, 0, 0]])
    b = np.array([[3.0, 0, 0], [-1.0, 0, 0], [0, 0, 5.0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 1e-12, 0]])
    err = m.translation_direction_error_deg(a, b)
    np.testing.assert_allclose(err[[0, 1, 2, 3]], [0.0, 180.0, 90.0, 45.0], atol=1e-12)
    assert np.isnan(err[4])
    assert err[5] == pytest.approx(np.degrees(1e-12), rel=1e-6)  # accurate at tiny angles
    # relative translations: scale-free, invariant to a global similarity
    rng = np.random.default_rng(8)
    ref = random_trajectory(rng, 8)
    est = g.apply_sim3_to_poses(ref, *random_sim3(rng))
    errors = m.relative_translation_direction_errors(est, ref, np.ones(8, bool))
    np.testing.assert_allclose(errors, 0.0, atol=1e-5)
    reg = np.ones(8, bool)
    reg[0] = False
    assert np.isinf(m.relative_translation_direction_errors(est, ref, reg)[:7]).all()


def test_collapsed_estimate_gives_relative_ate_one():
    # e.g. a NeRF run initialised at identity that never moved: every centre at one point
    rng = np.random.default_rng(9)
    ref = random_trajectory(rng, 10)
    est = np.broadcast_to(np.eye(4), (10, 4, 4)).copy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = m.evaluate_poses(est, ref, np.ones(10, bool))
    assert out["ate_rel"] == pytest.approx(1.0, rel=1e-12)
    assert np.isfinite(out["barf_trans_x100"]) and np.isfinite(out["rot_err_deg"])


def test_without_reference_only_counts():
    est = random_trajectory(np.random.default_rng(10), 4)
    est[1] = np.nan
    out = m.evaluate_poses(est, None)
    assert out["n_registered"] == 3 and out["registration_rate"] == 0.75
    assert all(out[key] is None for key in m.METRIC_KEYS if key not in ("n_registered", "registration_rate"))
    with pytest.raises(ValueError):
        m.rpe_pairs(np.ones(4, bool), delta=0)


def test_barf_rotation_modes_recover_a_common_rotation_and_a_toe_gain():
    # a forward-facing 5 x 4 grid of cameras (world axes = the mean camera's), each turned by a common rotation
    # (pitch 0.6, yaw -0.3, roll 0.2 deg) and toed out by 0.25 deg per unit of offset, one camera also by 0.5 deg
    # of its own: the modes come back, the remainder is that camera's alone
    rng = np.random.default_rng(0)
    xs, ys = np.meshgrid(np.linspace(-2, 2, 5), np.linspace(-1, 1, 4))
    centres = np.column_stack([xs.ravel(), ys.ravel(), 0.1 * rng.standard_normal(20)])
    ref = np.stack([g.make_pose(g.so3_exp(np.radians(rng.normal(0, 2, 3))), c) for c in centres])
    common, toe = np.array([0.6, -0.3, 0.2]), 0.25
    own = np.zeros((20, 3))
    own[7] = [0.0, 0.0, 0.5]
    est = ref.copy()
    for i, c in enumerate(centres - centres.mean(0)):
        # offset c in the camera's axes is (nearly) c itself: every camera looks within a few degrees of +z
        w = common + toe * np.array([-c[1], c[0], 0.0]) + own[i]
        est[i, :3, :3] = ref[i, :3, :3] @ g.so3_exp(np.radians(w))
    modes = m.barf_rotation_modes(est, ref)
    np.testing.assert_allclose(modes["common_deg"], common, atol=0.03)
    assert modes["toe_deg_per_unit"] == pytest.approx(toe, abs=0.01)
    assert modes["remainder_deg"][7] == pytest.approx(0.5, abs=0.05)
    assert np.delete(modes["remainder_deg"], 7).max() < 0.06
    # no error, no modes
    exact = m.barf_rotation_modes(ref, ref)
    assert np.abs(exact["common_deg"]).max() < 1e-9 and abs(exact["toe_deg_per_unit"]) < 1e-9


def test_barf_orientation_alignment_removes_a_common_turn_that_the_centres_book_as_rotation_error():
    # the forward-facing grid of the test above, seen through a Sim(3) (rotation, shift, scale 2.5); the
    # estimate's orientations then all turned by 0.5 deg about x in the world (centres kept): BARF's alignment
    # fits the centres exactly and books the turn on every camera, the orientation alignment takes it out and
    # pays for it in the centres' fit (the turn about x moves the grid's centres, spread in y, by 0.5 deg)
    rng = np.random.default_rng(1)
    xs, ys = np.meshgrid(np.linspace(-2, 2, 5), np.linspace(-1, 1, 4))
    centres = np.column_stack([xs.ravel(), ys.ravel(), 0.1 * rng.standard_normal(20)])
    ref = np.stack([g.make_pose(g.so3_exp(np.radians(rng.normal(0, 2, 3))), c) for c in centres])
    R, t, s = g.so3_exp(np.array([0.3, -0.2, 0.5])), np.array([1.0, -2.0, 0.5]), 2.5
    est = g.apply_sim3_to_poses(ref, R.T, -R.T @ t / s, 1.0 / s)  # ref = s R est + t
    exact = m.barf_orientation_alignment(est, ref)
    assert exact["rot_deg"].max() < 1e-6 and exact["angle_deg"] < 1e-6
    assert max(exact["centre_rms"]) < 1e-9
    turned = est.copy()
    turned[:, :3, :3] = g.so3_exp(np.radians(0.5) * (R.T @ np.array([1.0, 0.0, 0.0]))) @ est[:, :3, :3]
    barf_rot, _ = m.barf_errors(turned, ref)
    np.testing.assert_allclose(barf_rot, 0.5, atol=1e-6)
    check = m.barf_orientation_alignment(turned, ref)
    assert check["rot_deg"].max() < 1e-6
    assert check["angle_deg"] == pytest.approx(0.5, abs=1e-6)
    rms_barf, rms_orient = check["centre_rms"]
    # the y spread of the grid (rms 0.75) turned by 0.5 deg: about 0.0065 units
    assert rms_barf < 1e-9 and rms_orient == pytest.approx(np.radians(0.5) * np.sqrt(np.mean(
        np.sum((centres - centres.mean(0))[:, 1:] ** 2, axis=1))), rel=0.02)
