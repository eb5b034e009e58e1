"""Pose-accuracy metrics, pure numpy (no I/O): ATE, rotation error, RPE, BARF's protocol, pose AUC.

Convention: every pose argument is `world_from_cam`, (N, 4, 4) float64 camera-to-world with OpenCV camera
axes, as everywhere in the harness. `registered` is an (N,) bool mask; rows of the estimate that are not
registered may hold NaN and are never read. Estimated and reference rows correspond one to one.

Alignment: the estimate is mapped onto the reference by the Sim(3) `x -> s R x + t` that Umeyama's method
fits from estimated to reference camera centres (registered images only), exactly as
`evo.core.trajectory.PosePath3D.align(ref, correct_scale=True)`; the aligned poses stay rigid (scale
acts on positions only). ATE/rotation/RPE numbers equal evo's APE/RPE statistics on the same poses.
"""

from __future__ import annotations

import numpy as np

from harness.core.geometry import (
    apply_sim3_to_poses,
    camera_centres,
    invert_pose,
    project_rotation,
    rotation_angle,
    rotation_angle_between,
    so3_log,
    umeyama_alignment,
)

# Alignment-based metrics need a well-defined Sim(3): at least 3 registered centres.
MIN_REGISTERED_FOR_ALIGNMENT = 3

METRIC_KEYS = (
    "ate_rmse",
    "ate_rel",
    "rot_err_deg",
    "rpe_trans",
    "rpe_rot_deg",
    "barf_rot_deg",
    "barf_trans_x100",
    "auc_rot_5",
    "auc_rot_15",
    "auc_rot_30",
    "n_registered",
    "registration_rate",
)

AUC_THRESHOLDS_DEG = (5.0, 15.0, 30.0)

_PAIR_CHUNK = 200_000


def _check_inputs(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    ref = np.asarray(ref_world_from_cam, dtype=np.float64)
    if est.ndim != 3 or est.shape[1:] != (4, 4) or ref.shape != est.shape:
        raise ValueError(f"poses must be two (N, 4, 4) arrays of equal N, got {est.shape} and {ref.shape}")
    n = est.shape[0]
    if registered is None:
        reg = np.all(np.isfinite(est), axis=(1, 2))
    else:
        reg = np.asarray(registered, dtype=bool)
        if reg.shape != (n,):
            raise ValueError(f"registered must have shape ({n},), got {reg.shape}")
    if not np.all(np.isfinite(est[reg])):
        bad = np.flatnonzero(reg & ~np.all(np.isfinite(est), axis=(1, 2)))
        raise ValueError(f"estimated poses of registered images {bad.tolist()} are not finite")
    if not np.all(np.isfinite(ref)):
        raise ValueError("reference poses are not finite")
    return est, ref, reg


def align_sim3(
    est_world_from_cam: np.ndarray,
    ref_world_from_cam: np.ndarray,
    registered: np.ndarray | None = None,
    with_scale: bool = True,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Umeyama Sim(3) (R (3, 3), t (3,), s) with ref_centre ~= s R est_centre + t, registered images only.

    est_world_from_cam, ref_world_from_cam: (N, 4, 4); registered: (N,) bool (None: rows with finite poses).
    `with_scale=False` fits SE(3) (s = 1). Needs >= 3 registered images (ValueError otherwise); apply the
    result with `harness.core.geometry.apply_sim3_to_poses`.
    """
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    if reg.sum() < MIN_REGISTERED_FOR_ALIGNMENT:
        raise ValueError(f"align_sim3: need >= {MIN_REGISTERED_FOR_ALIGNMENT} registered images, got {reg.sum()}")
    return umeyama_alignment(camera_centres(est[reg]), camera_centres(ref[reg]), with_scale=with_scale)


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def rpe_pairs(registered: np.ndarray, delta: int = 1) -> np.ndarray:
    """Index pairs (P, 2) for the RPE: evo's consecutive pairs (0, d), (d, 2d), ... kept where both are registered.

    evo with delta_unit=frames and all_pairs=False steps by `delta` (non-overlapping pairs); we do the same
    on the full index range so that a fully registered sequence gives exactly evo's pairs.
    """
    reg = np.asarray(registered, dtype=bool)
    if delta < 1:
        raise ValueError(f"rpe delta must be >= 1 frame, got {delta}")
    ids = np.arange(0, len(reg), delta)
    pairs = np.column_stack([ids[:-1], ids[1:]]).astype(int).reshape(-1, 2)
    return pairs[reg[pairs[:, 0]] & reg[pairs[:, 1]]]


def rpe_errors(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, pairs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose errors for index pairs (P, 2): translation norms (P,) and rotation angles (P,) [degrees].

    Following evo / the TUM RGB-D benchmark: E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with Q the reference and P the
    (already aligned) estimate, both world_from_cam; the errors are |t(E)| and angle(R(E)).
    """
    est = np.asarray(est_world_from_cam, dtype=np.float64)
    ref = np.asarray(ref_world_from_cam, dtype=np.float64)
    i, j = pairs[:, 0], pairs[:, 1]
    ref_rel = invert_pose(ref[i]) @ ref[j]
    est_rel = invert_pose(est[i]) @ est[j]
    err = invert_pose(ref_rel) @ est_rel
    return np.linalg.norm(err[:, :3, 3], axis=-1), np.degrees(rotation_angle(err[:, :3, :3]))


def barf_alignment(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """BARF's Procrustes Sim(3) (R, t, s), ref_centre ~= s R est_centre + t, on registered centres.

    BARF (`camera.procrustes_analysis`) centres both point sets, scales each to unit RMS distance from its
    mean and fits R by SVD; so s = RMS_ref / RMS_est (not Umeyama's least-squares scale, which shrinks with
    noise) and t = mean_ref - s R mean_est. R equals Umeyama's rotation (scale does not change it); the
    reflection case uses Umeyama's proper fix rather than BARF's row flip (they differ only for estimates
    whose centres fit a mirror image better, i.e. failed runs).
    """
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    c_est = camera_centres(est[reg])
    c_ref = camera_centres(ref[reg])
    R, _, _ = umeyama_alignment(c_est, c_ref, with_scale=False)
    mu_est, mu_ref = c_est.mean(0), c_ref.mean(0)
    rms_est = np.sqrt(np.mean(np.sum((c_est - mu_est) ** 2, -1)))
    rms_ref = np.sqrt(np.mean(np.sum((c_ref - mu_ref) ** 2, -1)))
    s = float(rms_ref / rms_est) if rms_est > 0 else 1.0
    return R, mu_ref - s * R @ mu_est, s


def _barf_aligned(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(estimate after `barf_alignment`, reference), both world_from_cam (M, 4, 4) of the registered images."""
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    R, t, s = barf_alignment(est, ref, reg)
    return apply_sim3_to_poses(est[reg], R, t, s), ref[reg]


def barf_errors(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """BARF's per-image errors after `barf_alignment`: rotation angles (M,) [degrees] and translation errors (M,).

    The translation error compares world-to-camera translations, |t_cw_aligned - t_cw_ref| with
    t_cw = -R_cw C, in reference units (BARF reports the mean x100). M = number of registered images.
    """
    aligned, ref = _barf_aligned(est_world_from_cam, ref_world_from_cam, registered)
    aligned_cw, ref_cw = invert_pose(aligned), invert_pose(ref)
    rot = np.degrees(rotation_angle_between(aligned_cw[:, :3, :3], ref_cw[:, :3, :3]))
    trans = np.linalg.norm(aligned_cw[:, :3, 3] - ref_cw[:, :3, 3], axis=-1)
    return rot, trans


def barf_rotation_modes(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> dict:
    """BARF's rotation errors split into the two modes a forward-facing capture constrains weakly, and the rest.

    After `barf_alignment` (centres only), each registered camera's residual rotation w_i = log(R_ref_i^T
    R_aligned_i) (camera axes, degrees) is fitted as w_0 + B c_i, where c_i is the camera's reference centre
    offset from the mean centre in the mean reference camera's axes (x, y: across the view) and B (3, 2) a
    least-squares gain. Returned:
    - "common_deg" (3,): w_0, the rotation every camera shares (x = pitch, y = yaw, z = roll): the centre
      layout turned against the orientations, which moves the cameras along their optical axes only;
    - "toe_deg_per_unit": (B_yx - B_xy) / 2, each camera turned about the axis across its offset by this much
      per reference unit of offset (> 0: away from the others). To first order it images the same as the scene
      with every disparity (1 / depth) lower by this gain in radians;
    - "remainder_deg" (M,): |w_i - w_0 - B c_i|, what the two modes (and B's other entries) leave per camera.
    """
    aligned, ref = _barf_aligned(est_world_from_cam, ref_world_from_cam, registered)
    w = np.degrees(so3_log(np.swapaxes(ref[:, :3, :3], -1, -2) @ aligned[:, :3, :3]))
    R_mean = project_rotation(ref[:, :3, :3].mean(0))
    offsets = (ref[:, :3, 3] - ref[:, :3, 3].mean(0)) @ R_mean  # rows: offsets in the mean camera's axes
    A = np.column_stack([np.ones(len(w)), offsets[:, :2]])
    coef = np.linalg.lstsq(A, w, rcond=None)[0]  # (3, 3): rows w_0, d w / d c_x, d w / d c_y
    remainder = np.linalg.norm(w - A @ coef, axis=1)
    return {"common_deg": coef[0], "toe_deg_per_unit": float((coef[1, 1] - coef[2, 0]) / 2),
            "remainder_deg": remainder}


def barf_orientation_alignment(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> dict:
    """BARF's alignment with its rotation fitted to the orientations instead of the centres: a check of how much
    of BARF's rotation error the centres-only alignment decides.

    R_o is the rotation that best maps the estimated orientations onto the reference's (the chordal mean of
    R_ref_i R_est_i^T over registered images); scale and shift are BARF's for that rotation (s = RMS_ref /
    RMS_est, t = mean_ref - s R_o mean_est). Returned:
    - "rot_deg" (M,): each registered camera's rotation error after that alignment (degrees);
    - "centre_rms": (BARF's, this one's) RMS distance of the aligned centres from the reference's, in reference
      units: how much worse the centres fit when the orientations choose the rotation;
    - "angle_deg": the angle between the two alignments' rotations.
    On a forward-facing capture a common rotation of the orientations against the centre layout is BARF's
    rotation error's largest part (barf_rotation_modes): it vanishes here, and centre_rms says whether the
    centres pin the alignment (a large rise) or barely see it (no rise).
    """
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    R, t, s = barf_alignment(est, ref, reg)
    R_o = project_rotation(np.einsum("nij,nkj->ik", ref[reg, :3, :3], est[reg, :3, :3]))
    c_ref = camera_centres(ref[reg])
    t_o = c_ref.mean(0) - s * R_o @ camera_centres(est[reg]).mean(0)
    barf_aligned, aligned = (apply_sim3_to_poses(est[reg], Ra, ta, s) for Ra, ta in ((R, t), (R_o, t_o)))
    rms = tuple(_rmse(np.linalg.norm(camera_centres(a) - c_ref, axis=-1)) for a in (barf_aligned, aligned))
    return {"rot_deg": np.degrees(rotation_angle_between(aligned[:, :3, :3], ref[reg, :3, :3])),
            "centre_rms": rms,
            "angle_deg": float(np.degrees(rotation_angle_between(R, R_o)))}


def relative_rotation_errors(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> np.ndarray:
    """Relative-rotation errors [degrees] for all pairs i < j, in `np.triu_indices(N, 1)` order: (N(N-1)/2,).

    error_ij = angle((R_i^T R_j)_est^-1 (R_i^T R_j)_ref) with R the world_from_cam rotations; it needs no
    alignment (invariant to any global similarity). Pairs with an unregistered image get +inf (failures).
    """
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    i, j = np.triu_indices(len(est), 1)
    errors = np.full(len(i), np.inf)
    ok = np.flatnonzero(reg[i] & reg[j])
    R_est, R_ref = est[:, :3, :3], ref[:, :3, :3]
    # O(N^2) pairs: work in chunks so long sequences (thousands of frames) stay within memory
    for start in range(0, len(ok), _PAIR_CHUNK):
        sel = ok[start : start + _PAIR_CHUNK]
        a, b = i[sel], j[sel]
        rel_est = np.swapaxes(R_est[a], -1, -2) @ R_est[b]
        rel_ref = np.swapaxes(R_ref[a], -1, -2) @ R_ref[b]
        errors[sel] = np.degrees(rotation_angle_between(rel_est, rel_ref))
    return errors


def translation_direction_error_deg(t_est: np.ndarray, t_ref: np.ndarray) -> np.ndarray:
    """Angle [degrees, 0..180] between translation directions t_est, t_ref: (N, 3) -> (N,).

    For relative poses whose translation is known only up to scale (essential matrix, TransformationNet).
    Uses atan2(|a x b|, a . b), accurate at small angles. NaN where either vector is zero or not finite.
    """
    a = np.asarray(t_est, dtype=np.float64)
    b = np.asarray(t_ref, dtype=np.float64)
    angle = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))
    degenerate = (np.linalg.norm(a, axis=-1) == 0) | (np.linalg.norm(b, axis=-1) == 0)
    return np.where(degenerate, np.nan, angle)


def relative_translation_direction_errors(
    est_world_from_cam: np.ndarray, ref_world_from_cam: np.ndarray, registered: np.ndarray | None = None
) -> np.ndarray:
    """Direction errors [degrees] of the relative translations t of j_from_i for all pairs i < j: (N(N-1)/2,).

    Order as `relative_rotation_errors`; +inf for pairs with an unregistered image; scale-free, so it needs
    no alignment. NaN where a relative translation is zero (coincident centres).
    """
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    i, j = np.triu_indices(len(est), 1)
    errors = np.full(len(i), np.inf)
    ok = reg[i] & reg[j]
    i, j = i[ok], j[ok]
    t_est = (invert_pose(est[j]) @ est[i])[:, :3, 3]
    t_ref = (invert_pose(ref[j]) @ ref[i])[:, :3, 3]
    errors[ok] = translation_direction_error_deg(t_est, t_ref)
    return errors


def pose_auc(errors: np.ndarray, thresholds) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by it (in [0, 1]).

    The SuperGlue / LoFTR / PixSfM `pose_auc`: sort the errors, recall(e) = fraction of errors <= e, integrate
    recall from 0 to the threshold with the trapezoid rule (recall is a step function on the sorted errors,
    linearly interpolated between them). +inf or NaN errors count as failures. errors: (P,), any unit
    matching `thresholds`. Empty `errors` gives 0.
    """
    errors = np.asarray(errors, dtype=np.float64).ravel()
    if errors.size == 0:
        return [0.0 for _ in thresholds]
    errors = np.sort(np.where(np.isnan(errors), np.inf, errors))
    recall = (np.arange(len(errors)) + 1) / len(errors)
    errors = np.concatenate([[0.0], errors])
    recall = np.concatenate([[0.0], recall])
    aucs = []
    for thr in thresholds:
        last = np.searchsorted(errors, thr)
        r = np.concatenate([recall[:last], [recall[last - 1]]])
        e = np.concatenate([errors[:last], [thr]])
        aucs.append(float(np.trapezoid(r, x=e) / thr))
    return aucs


def evaluate_poses(
    est_world_from_cam: np.ndarray,
    ref_world_from_cam: np.ndarray | None,
    registered: np.ndarray | None = None,
    rpe_delta: int = 1,
) -> dict:
    """All pose metrics of DESIGN.md for one run, as a dict with the keys `METRIC_KEYS`.

    est_world_from_cam, ref_world_from_cam: (N, 4, 4) world_from_cam; registered: (N,) bool (None: rows
    with finite poses). Metrics (reference units, degrees):
      ate_rmse:        RMSE of centre errors after the Umeyama Sim(3) of `align_sim3` (= evo APE
                       translation_part rmse after align(correct_scale=True)).
      ate_rel:         ate_rmse / RMS distance of the registered reference centres from their mean
                       (None if that spread is 0).
      rot_err_deg:     mean geodesic angle between aligned estimated and reference rotations
                       (= evo APE rotation_angle_deg mean).
      rpe_trans, rpe_rot_deg: RMSE of evo's RPE (translation_part, rotation_angle_deg) over `rpe_pairs`
                       with `rpe_delta` frames, on the same aligned poses (None if no pair qualifies).
      barf_rot_deg, barf_trans_x100: BARF's protocol (`barf_errors`): mean rotation angle and 100 x mean
                       world-to-camera translation error.
      auc_rot_5/15/30: `pose_auc` of `relative_rotation_errors` over all N(N-1)/2 pairs (unregistered = fail).
      n_registered, registration_rate: count and fraction of registered images.
    With fewer than 3 registered images every alignment-based metric (ate_*, rot_err_deg, rpe_*, barf_*) is
    None; the AUCs and counts are still given. Without reference poses (`ref_world_from_cam` None) every
    metric but the counts is None.
    """
    if ref_world_from_cam is None:
        est = np.asarray(est_world_from_cam, dtype=np.float64)
        reg = np.all(np.isfinite(est), axis=(1, 2)) if registered is None else np.asarray(registered, bool)
        out = {key: None for key in METRIC_KEYS}
        out["n_registered"] = int(reg.sum())
        out["registration_rate"] = float(reg.mean()) if len(reg) else 0.0
        return out
    est, ref, reg = _check_inputs(est_world_from_cam, ref_world_from_cam, registered)
    n = len(est)
    n_reg = int(reg.sum())
    out: dict = {key: None for key in METRIC_KEYS}
    out["n_registered"] = n_reg
    out["registration_rate"] = float(n_reg / n) if n else 0.0
    aucs = pose_auc(relative_rotation_errors(est, ref, reg), AUC_THRESHOLDS_DEG) if n >= 2 else [0.0] * 3
    out["auc_rot_5"], out["auc_rot_15"], out["auc_rot_30"] = aucs
    if n_reg < MIN_REGISTERED_FOR_ALIGNMENT:
        return out

    R, t, s = align_sim3(est, ref, reg)
    aligned = apply_sim3_to_poses(est[reg], R, t, s)
    ref_reg = ref[reg]
    c_ref = camera_centres(ref_reg)
    out["ate_rmse"] = _rmse(np.linalg.norm(camera_centres(aligned) - c_ref, axis=-1))
    spread = _rmse(np.linalg.norm(c_ref - c_ref.mean(0), axis=-1))
    out["ate_rel"] = out["ate_rmse"] / spread if spread > 0 else None
    out["rot_err_deg"] = float(
        np.mean(np.degrees(rotation_angle_between(ref_reg[:, :3, :3], aligned[:, :3, :3])))
    )

    pairs = rpe_pairs(reg, rpe_delta)
    if len(pairs):
        aligned_all = np.array(est, copy=True)
        aligned_all[reg] = aligned
        trans, rot = rpe_errors(aligned_all, ref, pairs)
        out["rpe_trans"] = _rmse(trans)
        out["rpe_rot_deg"] = _rmse(rot)

    barf_rot, barf_trans = barf_errors(est, ref, reg)
    out["barf_rot_deg"] = float(np.mean(barf_rot))
    out["barf_trans_x100"] = float(100.0 * np.mean(barf_trans))
    return out
