"""The runner's probe: scores what a method reports during its run against the reference the method never sees.

See `harness.core.probe` for the protocol. Everything here is timed (`time_s`) so the runner can leave it out of
the method's time, and summarised for the results JSON's "evaluation" (flow EPE, per-pair relative-pose errors,
pose-error curves along `step`, and what `evaluate` callbacks return).

Logged to the recording (at the method's current frame/step):
    metrics/eval/flow_epe_px, metrics/eval/pair_rot_err_deg, metrics/eval/pair_tdir_err_deg (consecutive pairs),
    metrics/eval/<protocol>_<name> for pose curves (barf_rot_deg, barf_trans_x100, ate_rel, rot_err_deg),
    metrics/modes/barf_common_deg, barf_toe_deg_per_unit, barf_remainder_deg: where BARF's rotation error lies
    (harness.core.metrics.barf_rotation_modes; the curves also keep barf_pitch_deg, barf_yaw_deg, barf_roll_deg),
    pair/ref_j and pair/baseline_ref: the reference camera j in camera i's frame, at unit baseline (grey).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from typing import Any

import numpy as np

from harness.core.geometry import invert_pose, rotation_angle_between
from harness.core.metrics import barf_errors, barf_rotation_modes, evaluate_poses, translation_direction_error_deg
from harness.core.scene import Reference

REF_COLOR = (150, 150, 150)


class RunProbe:
    """Scores a run's intermediate results against `reference` (see the module docstring).

    reference: the scene's Reference (None: every call is a cheap no-op). K: (N, 3, 3) of the images;
    sizes: N (width, height); recorder: the run's recorder (or a NullRecorder).
    """

    def __init__(self, reference: Reference | None, K: np.ndarray, sizes: list[tuple[int, int]], recorder) -> None:
        self.reference = reference
        self.K = K
        self.sizes = sizes
        self.recorder = recorder
        self.active = reference is not None and reference.world_from_cam is not None
        self.time_s = 0.0
        self._epe: list[dict] = []
        self._pairs: list[tuple[int, int, float, float]] = []
        self._curves: dict[str, list] = {}
        self._extra: dict[str, Any] = {}

    @contextmanager
    def _timed(self):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.time_s += time.perf_counter() - t0

    def flow(self, i: int, j: int, flow: np.ndarray) -> None:
        """End-point error of flow (H, W, 2) i -> j against the flow the reference depth and poses imply."""
        ref = self.reference
        if not self.active or ref.depth is None:
            return
        from datasets.raycast import flow_from_depth
        from methods.flow.dense import endpoint_error

        with self._timed():
            P = ref.world_from_cam
            gt, valid = flow_from_depth(ref.depth[i], self.K[i], P[i], self.K[j], P[j], ref.depth[j], 0.01)
            e = endpoint_error(flow, gt, valid)
            self._epe.append(e)
            self.recorder.log_scalar("eval/flow_epe_px", float(e["epe_mean"]))

    def relative_pose(self, i: int, j: int, est_i_from_j: np.ndarray | None) -> None:
        """Rotation and translation-direction error of an estimated i_from_j (4, 4) against the reference's;
        draws the reference camera j into the `pair/` view (consecutive pairs)."""
        if not self.active:
            return
        with self._timed():
            P = self.reference.world_from_cam
            ref = invert_pose(P[i]) @ P[j]
            if j == i + 1:
                self._log_pair_reference(i, j, ref)
            if est_i_from_j is None or not np.isfinite(est_i_from_j).all():
                return
            rot = float(np.degrees(rotation_angle_between(est_i_from_j[None, :3, :3], ref[None, :3, :3]))[0])
            tdir = float(translation_direction_error_deg(est_i_from_j[None, :3, 3], ref[None, :3, 3])[0])
            self._pairs.append((int(i), int(j), rot, tdir))
            if j == i + 1:
                self.recorder.log_scalar("eval/pair_rot_err_deg", rot)
                self.recorder.log_scalar("eval/pair_tdir_err_deg", tdir)

    def _log_pair_reference(self, i: int, j: int, ref_i_from_j: np.ndarray) -> None:
        rec = self.recorder
        if not rec.enabled:
            return
        import rerun as rr

        from methods.flow.visual import unit_baseline

        root = rec.namespaced("pair")
        ref = unit_baseline(ref_i_from_j)
        rec.log_camera_at(f"{root}/ref_j", ref, self.K[j], self.sizes[j], 0.5, REF_COLOR)
        rec.log(f"{root}/baseline_ref", rr.LineStrips3D([np.stack([np.zeros(3), ref[:3, 3]])], colors=[REF_COLOR]))

    def poses(self, world_from_cam: np.ndarray, registered: np.ndarray, step: int | None = None,
              protocol: str = "ate") -> None:
        """Score the current poses (N, 4, 4), method frame, and keep the curve.

        protocol "barf": BARF's rotation (deg) and translation (x100) errors over `registered`, and the rotation
        error's split into its common rotation, toe gain and per-camera remainder (barf_rotation_modes);
        "ate": ate_rel and rot_err_deg after the Sim(3) alignment.
        """
        if not self.active:
            return
        with self._timed():
            ref = self.reference.world_from_cam
            reg = np.asarray(registered, bool)
            modes: dict[str, float] = {}  # logged as modes/<key>
            curve_only: dict[str, float] = {}  # in the results JSON's curve, not in the recording
            if protocol == "barf":
                rot, trans = barf_errors(world_from_cam, ref, reg)
                values = {"barf_rot_deg": float(rot.mean()), "barf_trans_x100": float(100 * trans.mean())}
                # where that rotation error lies (metrics.barf_rotation_modes): on a forward-facing capture the
                # common rotation and the toe gain are the weakly constrained modes, slow to settle along a run
                split = barf_rotation_modes(world_from_cam, ref, reg)
                modes = {"barf_common_deg": float(np.linalg.norm(split["common_deg"])),
                         "barf_toe_deg_per_unit": split["toe_deg_per_unit"],
                         "barf_remainder_deg": float(split["remainder_deg"].mean())}
                curve_only = {f"barf_{axis}_deg": float(v) for axis, v in zip(("pitch", "yaw", "roll"),
                                                                               split["common_deg"])}
            else:
                m = evaluate_poses(world_from_cam, ref, reg)
                values = {"ate_rel": m["ate_rel"], "rot_err_deg": m["rot_err_deg"]}
            curve = self._curves.setdefault(protocol, {"step": []})
            curve["step"].append(step)
            for key, value in {**values, **modes, **curve_only}.items():
                curve.setdefault(key, []).append(None if value is None or not np.isfinite(value) else float(value))
            for key, value in values.items():
                if value is not None and np.isfinite(value):
                    self.recorder.log_scalar(f"eval/{key}", float(value))
            # in the metrics tab, not under the comparison (eval/...): a plot each beside the method's own curves
            for key, value in modes.items():
                if np.isfinite(value):
                    self.recorder.log_scalar(f"modes/{key}", value)

    def evaluate(self, name: str, fn: Callable[[Reference], dict]) -> None:
        """Run `fn(reference) -> dict` as evaluation (timed as the probe's, stored under "evaluation"[name]).

        For scores that need the method's model, such as NeRF's PSNR on held-out views rendered at their aligned
        reference poses. The callback's result goes to the results JSON only, never back into the estimate.
        """
        if not self.active:
            return
        with self._timed():
            self._extra[name] = fn(self.reference)

    def summary(self) -> dict:
        """The results JSON's "evaluation": scores of the intermediate results, and the probe's own time."""
        out: dict[str, Any] = {"time_s": self.time_s}
        if self._epe:
            out["flow_epe_mean_px"] = float(np.mean([e["epe_mean"] for e in self._epe]))
            out["flow_epe_median_px"] = float(np.median([e["epe_median"] for e in self._epe]))
            out["flow_outlier_3px"] = float(np.mean([e["outlier_3px"] for e in self._epe]))
            out["flow_pairs"] = len(self._epe)
        if self._pairs:
            arr = np.array([(i, j, r, t) for i, j, r, t in self._pairs], dtype=np.float64)
            consecutive = arr[:, 1] == arr[:, 0] + 1
            for tag, sel in (("", np.ones(len(arr), bool)), ("_consecutive", consecutive)):
                if sel.any():
                    out[f"pair_rot_err_deg_mean{tag}"] = float(np.mean(arr[sel, 2]))
                    out[f"pair_rot_err_deg_median{tag}"] = float(np.median(arr[sel, 2]))
                    out[f"pair_tdir_err_deg_mean{tag}"] = float(np.nanmean(arr[sel, 3]))
                    out[f"pair_tdir_err_deg_median{tag}"] = float(np.nanmedian(arr[sel, 3]))
            out["pairs"] = [[int(i), int(j), r, t] for i, j, r, t in self._pairs]
        if self._curves:
            out["curves"] = self._curves
        out.update(self._extra)
        return out
