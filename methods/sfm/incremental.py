"""Incremental reconstruction: tracks from verified matches, initial pair, next-best-view registration by
PnP, triangulation of new points, outlier filtering and bundle adjustment as the model grows.

State convention: cam_from_world (N, 4, 4) for registered images (world = the first camera of the initial
pair, baseline of the initial pair = 1), points (T, 3) per track (NaN until triangulated).
Images that cannot be registered stay unregistered (`unregistered_reasons` says why); a scene without an
acceptable initial pair raises HarnessError naming the pairs tried and why each was refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from harness.core.errors import HarnessError
from harness.core.geometry import invert_pose
from harness.core.recorder import NullRecorder
from methods.sfm.bundle import bundle_adjust, bundle_adjust_colmap, bundle_adjust_schur
from methods.sfm.epipolar import disambiguate_pose, essential_from_fundamental
from methods.sfm.errors import DegenerateError
from methods.sfm.features import Correspondences, essential_cv2, seeded_order
from methods.sfm.pnp import normalised_coords, pnp_nonlinear, pnp_ransac_cv2, pnp_ransac_linear, reprojection_error_sq
from methods.sfm.triangulation import (
    max_ray_angles_grouped, triangulate_linear_grouped, triangulate_nonlinear, triangulate_linear,
)


@dataclass
class Tracks:
    """Multi-view tracks: observation o is keypoint obs_kp[o] of image obs_image[o] in track obs_track[o]."""

    obs_track: np.ndarray
    obs_image: np.ndarray
    obs_kp: np.ndarray
    n_tracks: int


def build_tracks(corr: Correspondences, kinds=("general", "planar")) -> Tracks:
    """Connected components of the verified-match graph (nodes = keypoints). A component holding two
    keypoints of one image is inconsistent there; only its first keypoint in that image is kept."""
    n_img = len(corr.keypoints)
    offs = np.concatenate([[0], np.cumsum([len(k) for k in corr.keypoints])])
    a_list, b_list = [], []
    for (i, j), pm in corr.pairs.items():
        if pm.kind not in kinds:
            continue
        a_list.append(offs[i] + pm.idx_i[pm.inliers])
        b_list.append(offs[j] + pm.idx_j[pm.inliers])
    n_nodes = int(offs[-1])
    if not a_list:
        return Tracks(np.zeros(0, int), np.zeros(0, int), np.zeros(0, int), 0)
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_nodes, n_nodes))
    _, label = connected_components(g, directed=False)
    deg = np.bincount(np.concatenate([a, b]), minlength=n_nodes)
    nodes = np.flatnonzero(deg > 0)
    image = np.searchsorted(offs, nodes, side="right") - 1
    kp = nodes - offs[image]
    lab = label[nodes]
    # one keypoint per (track, image): keep the first
    key = lab.astype(np.int64) * n_img + image
    _, first = np.unique(key, return_index=True)
    keep = np.zeros(len(nodes), bool)
    keep[first] = True
    lab, image, kp = lab[keep], image[keep], kp[keep]
    # tracks need >= 2 images; relabel densely
    counts = np.bincount(lab)
    ok = counts[lab] >= 2
    lab, image, kp = lab[ok], image[ok], kp[ok]
    uniq, dense = np.unique(lab, return_inverse=True)
    return Tracks(dense.ravel(), image, kp, len(uniq))


@dataclass
class Reconstruction:
    cam_from_world: np.ndarray  # (N, 4, 4)
    registered: np.ndarray  # (N,) bool
    points: np.ndarray  # (T, 3), NaN = not triangulated
    obs_active: np.ndarray  # (O,) bool
    order: list[int] = field(default_factory=list)  # registration order
    stats: dict = field(default_factory=dict)
    ba_costs: list = field(default_factory=list)
    reproj_history: list = field(default_factory=list)
    refusals: dict = field(default_factory=dict)  # view -> why its last registration attempt was refused


class IncrementalMapper:
    """Runs the reconstruction.

    cfg: the method's options (methods.sfm.method.SfMOptions, or a dict with the same keys), read as cfg["key"].
    recorder: a harness.core.recorder.RecorderLike (None: log nothing); images: the N RGB images (frustum sizes
    in the recording); log: where progress messages go.
    """

    def __init__(self, corr: Correspondences, K: np.ndarray, cfg, rng: np.random.Generator, recorder=None,
                 images=None, log=print, seed: int = 0):
        self.corr = corr
        self.K = np.asarray(K, np.float64)
        self.cfg = cfg
        self.rng = rng
        self.seed = int(seed)  # with the pair, it orders the matches cv2's estimators see (features.seeded_order)
        self.rec = recorder if recorder is not None else NullRecorder("sfm")
        self.images = images
        self.log = log
        self.tracks = build_tracks(corr)
        n = len(corr.keypoints)
        t = self.tracks
        self.obs_uv = np.zeros((len(t.obs_track), 2))
        for i in range(n):
            sel = t.obs_image == i
            self.obs_uv[sel] = corr.keypoints[i][t.obs_kp[sel]]
        self.obs_color = np.zeros((len(t.obs_track), 3), np.uint8)
        for i in range(n):
            sel = t.obs_image == i
            self.obs_color[sel] = corr.colors[i][t.obs_kp[sel]]
        self.r = Reconstruction(np.full((n, 4, 4), np.nan), np.zeros(n, bool), np.full((t.n_tracks, 3), np.nan),
                                np.ones(len(t.obs_track), bool))
        self.n_ba = 0
        self.n_local_ba = 0
        self.ba_step = 0

    # -- helpers -------------------------------------------------------------------------------------
    def _P(self, images: np.ndarray) -> np.ndarray:
        return self.K[images] @ self.r.cam_from_world[images, :3, :]

    def _centres(self, images: np.ndarray) -> np.ndarray:
        return invert_pose(self.r.cam_from_world[images])[:, :3, 3]

    def _obs_errors(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection error [px] and depth of observations `sel` (indices) of registered images."""
        t = self.tracks
        img = t.obs_image[sel]
        T = self.r.cam_from_world[img]
        p = np.einsum("mij,mj->mi", T[:, :3, :3], self.r.points[t.obs_track[sel]]) + T[:, :3, 3]
        h = np.einsum("mij,mj->mi", self.K[img], p)
        with np.errstate(divide="ignore", invalid="ignore"):
            e = np.linalg.norm(h[:, :2] / h[:, 2:3] - self.obs_uv[sel], axis=1)
        return np.where(np.isfinite(e), e, np.inf), p[:, 2]

    def _usable_obs(self) -> np.ndarray:
        t = self.tracks
        return self.r.registered[t.obs_image] & self.r.obs_active

    def triangulate(self, track_ids: np.ndarray | None = None, nonlinear: bool = False, log_name: str | None = None) -> int:
        """Triangulate tracks (default: every untriangulated track) from the active observations in
        registered images; keep points in front of all those cameras, with reprojection error below
        max_reproj_px in every view and a triangulation angle >= min_tri_angle_deg. Returns the count."""
        t = self.tracks
        cand = np.isnan(self.r.points[:, 0])
        if track_ids is not None:
            m = np.zeros(t.n_tracks, bool)
            m[track_ids] = True
            cand &= m
        use = self._usable_obs() & cand[t.obs_track]
        cnt = np.bincount(t.obs_track[use], minlength=t.n_tracks)
        cand &= cnt >= 2
        use &= cand[t.obs_track]
        sel = np.flatnonzero(use)
        if len(sel) == 0:
            return 0
        tracks_c = np.flatnonzero(cand)
        local = np.full(t.n_tracks, -1)
        local[tracks_c] = np.arange(len(tracks_c))
        grp = local[t.obs_track[sel]]
        img = t.obs_image[sel]
        X = triangulate_linear_grouped(self._P(img), self.obs_uv[sel], grp, len(tracks_c))
        if nonlinear:
            X_lin = X.copy()
            X = self._refine_points_nonlinear(X, sel, grp, img)
            if self.rec.enabled and log_name:
                okl = np.all(np.isfinite(X_lin), 1)
                self.rec.log_points(X_lin[okl], None, name=f"{log_name}_linear")
                self.rec.log_points(X[okl], None, name=f"{log_name}_nonlinear")
        self.r.points[tracks_c] = X
        e, z = self._obs_errors(sel)
        bad_obs = (e > self.cfg["max_reproj_px"]) | (z <= 0)
        bad = np.zeros(len(tracks_c), bool)
        np.logical_or.at(bad, grp, bad_obs)
        ang = max_ray_angles_grouped(self._centres(img), np.nan_to_num(X), grp)
        bad |= ~np.all(np.isfinite(X), 1) | (ang < self.cfg["min_tri_angle_deg"])
        self.r.points[tracks_c[bad]] = np.nan
        return int((~bad).sum())

    def _refine_points_nonlinear(self, X, sel, grp, img):
        # triangulate_nonlinear wants (V, N) arrays: views = the registered images involved
        views = np.unique(img)
        vpos = np.searchsorted(views, img)
        uv = np.zeros((len(views), len(X), 2))
        vis = np.zeros((len(views), len(X)), bool)
        uv[vpos, grp] = self.obs_uv[sel]
        vis[vpos, grp] = True
        return triangulate_nonlinear(self._P(views), uv, X, vis)

    def filter_points(self, track_ids: np.ndarray | None = None) -> int:
        """Deactivate observations with large reprojection error or behind the camera; drop points with
        < 2 active observations or a tiny triangulation angle. Returns the number of observations dropped.

        track_ids: only these tracks (after a registration without BA only the new view's tracks changed; the
        whole model is filtered after each global BA)."""
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        if track_ids is not None:
            only = np.zeros(t.n_tracks, bool)
            only[track_ids] = True
            has_pt &= only
        sel = np.flatnonzero(self._usable_obs() & has_pt[t.obs_track])
        e, z = self._obs_errors(sel)
        bad = (e > self.cfg["max_reproj_px"]) | (z <= 0)
        self.r.obs_active[sel[bad]] = False
        sel = sel[~bad]
        cnt = np.bincount(t.obs_track[sel], minlength=t.n_tracks)
        ang = np.zeros(t.n_tracks)
        if len(sel):
            tr = np.flatnonzero(cnt > 0)
            local = np.full(t.n_tracks, -1)
            local[tr] = np.arange(len(tr))
            ang[tr] = max_ray_angles_grouped(self._centres(t.obs_image[sel]), self.r.points[tr], local[t.obs_track[sel]])
        drop = has_pt & ((cnt < 2) | (ang < self.cfg["min_tri_angle_deg"]))
        self.r.points[drop] = np.nan
        return int(bad.sum())

    def bundle(self, max_nfev: int, ftol: float = 1e-6, free_views: np.ndarray | None = None) -> None:
        """Bundle adjustment of the model (`free_views` None: global) or of a part of it: the poses of
        `free_views` and every point they see, over all observations of those points; the other views that see
        them are held fixed (they and the first view fix the gauge). Counted in n_ba / n_local_ba."""
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        usable = self._usable_obs() & has_pt[t.obs_track]
        if free_views is not None:
            is_free = np.zeros(len(self.r.registered), bool)
            is_free[free_views] = True
            seen = np.zeros(t.n_tracks, bool)
            seen[t.obs_track[usable & is_free[t.obs_image]]] = True
            usable &= seen[t.obs_track]
        sel = np.flatnonzero(usable)
        if len(sel) == 0:
            return
        cams = np.unique(t.obs_image[sel]) if free_views is not None else np.flatnonzero(self.r.registered)
        cam_pos = -np.ones(len(self.r.registered), int)
        cam_pos[cams] = np.arange(len(cams))
        pts = np.unique(t.obs_track[sel])
        pt_pos = -np.ones(t.n_tracks, int)
        pt_pos[pts] = np.arange(len(pts))
        fixed = {int(cam_pos[self.r.order[0]])} if cam_pos[self.r.order[0]] >= 0 else set()
        if free_views is not None:
            fixed |= {int(cam_pos[c]) for c in cams if not is_free[c]}
        if len(fixed) == 0:
            fixed = {0}
        fixed = sorted(fixed)
        args = (self.r.cam_from_world[cams], self.r.points[pts], cam_pos[t.obs_image[sel]], pt_pos[t.obs_track[sel]],
                self.obs_uv[sel], self.K[cams])
        if self.cfg["ba_solver"] in ("schur", "colmap"):
            solver = bundle_adjust_schur if self.cfg["ba_solver"] == "schur" else bundle_adjust_colmap
            res = solver(*args, fixed_cams=fixed, loss=self.cfg["ba_loss"], f_scale=self.cfg["ba_f_scale"],
                         max_iters=max_nfev, ftol=ftol)
        else:  # "scipy" (the options' choices admit nothing else)
            res = bundle_adjust(*args, fixed_cams=fixed, loss=self.cfg["ba_loss"], f_scale=self.cfg["ba_f_scale"],
                                max_nfev=max_nfev, ftol=ftol, use_analytic=self.cfg["ba_jacobian"] == "analytic")
        self.r.cam_from_world[cams] = res.cam_from_world
        self.r.points[pts] = res.points
        if free_views is not None:
            self.n_local_ba += 1
            return
        self.n_ba += 1
        self.r.ba_costs.append((res.initial_cost, res.final_cost))
        self.rec.set_step(self.ba_step)
        self.rec.log_scalar("ba_cost_initial", res.initial_cost)
        self.rec.log_scalar("ba_cost", res.final_cost)
        self.rec.log_scalar("ba_rmse_px", res.final_rmse_px)
        self.ba_step += 1

    def local_views(self, img: int) -> np.ndarray:
        """`img` and the `ba_local_size` registered views sharing most triangulated points with it."""
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        usable = self._usable_obs() & has_pt[t.obs_track]
        mine = np.zeros(t.n_tracks, bool)
        mine[t.obs_track[usable & (t.obs_image == img)]] = True
        shared = np.bincount(t.obs_image[usable & mine[t.obs_track]], minlength=len(self.r.registered))
        shared[img] = 0
        nearest = np.argsort(-shared, kind="stable")[: int(self.cfg["ba_local_size"])]
        return np.concatenate([[img], nearest[shared[nearest] > 0]]).astype(int)

    def mean_reprojection_error(self) -> float:
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        sel = np.flatnonzero(self._usable_obs() & has_pt[t.obs_track])
        if len(sel) == 0:
            return float("nan")
        e, _ = self._obs_errors(sel)
        return float(np.mean(e))

    def _global_refine(self, max_nfev: int, rounds: int = 2, ftol: float | None = None) -> None:
        # intermediate BAs only need to be good enough for the next registrations: looser tolerance
        ftol = float(self.cfg["ba_ftol"]) if ftol is None else ftol
        for _ in range(rounds):
            self.bundle(max_nfev, ftol)
            self.triangulate()
            if self.filter_points() == 0:
                break

    # -- initial pair ------------------------------------------------------------------------------
    def _relative_pose(self, i: int, j: int, uv_i, uv_j, F):
        """b_from_a (4, 4) of image j w.r.t. i from inlier matches, by the configured estimator."""
        if self.cfg["init_pose"] == "from_f":
            if F is None:
                raise DegenerateError("no F for the pair")
            E = essential_from_fundamental(F, self.K[i], self.K[j])
            T, _, _ = disambiguate_pose(E, uv_i, uv_j, self.K[i], self.K[j])
            return T
        E, m = essential_cv2(uv_i, uv_j, self.K[i], self.K[j], "usac_magsac", self.cfg["verify_threshold_px"],
                             0.9999, seeded_order(self.seed, (i, j, 1), len(uv_i)))
        if E is None:
            raise DegenerateError("findEssentialMat failed")
        xi = normalised_coords(uv_i[m], self.K[i])
        xj = normalised_coords(uv_j[m], self.K[j])
        T, _, _ = disambiguate_pose(E, xi, xj, np.eye(3), np.eye(3))
        return T

    def _init_candidates(self, allowed: set | None) -> list[tuple[int, int]]:
        """Pairs to try as the initial pair, best first: the `init_candidates` general pairs with most inliers, then
        every general pair by inliers a homography does not explain (n_inliers * (1 - h_ratio)), then the planar
        pairs in that order.

        On long sequences the pairs with most inliers are all near neighbours, whose baseline is too small to
        triangulate from (50 forward-facing views: not one of the ten had 50 points at 1.5 degrees); the share a
        homography explains is high exactly there, so the second ranking reaches the pairs with parallax."""
        def ok(ij):
            return allowed is None or (ij[0] in allowed and ij[1] in allowed)

        general = [(ij, pm) for ij, pm in self.corr.pairs.items() if pm.kind == "general" and ok(ij)]
        planar = [(ij, pm) for ij, pm in self.corr.pairs.items() if pm.kind == "planar" and ok(ij)]
        by_inliers = [ij for ij, _ in sorted(general, key=lambda kv: (-kv[1].n_inliers, kv[0]))]
        by_parallax = [ij for ij, _ in sorted(general + planar,
                                              key=lambda kv: (-kv[1].n_inliers * (1.0 - kv[1].h_ratio), kv[0]))]
        # planar pairs (a homography explains most inliers) come last, by the same parallax ranking
        by_parallax = [ij for ij in by_parallax if self.corr.pairs[ij].kind == "general"] + \
                      [ij for ij in by_parallax if self.corr.pairs[ij].kind == "planar"]
        return list(dict.fromkeys(by_inliers[: int(self.cfg["init_candidates"])] + by_parallax))

    def _evaluate_init_pair(self, i: int, j: int):
        """(score, b_from_a, median angle, n good points) of pair (i, j) as the initial pair, or a str: why not."""
        pm = self.corr.pairs[(i, j)]
        uv_i = self.corr.keypoints[i][pm.idx_i[pm.inliers]]
        uv_j = self.corr.keypoints[j][pm.idx_j[pm.inliers]]
        try:
            T = self._relative_pose(i, j, uv_i, uv_j, pm.F)
        except DegenerateError as exc:
            return f"degenerate ({exc})"
        P = np.stack([self.K[i] @ np.eye(3, 4), self.K[j] @ T[:3]])
        X = triangulate_linear(P, np.stack([uv_i, uv_j]))
        Xb = X @ T[:3, :3].T + T[:3, 3]
        with np.errstate(invalid="ignore", divide="ignore"):
            e_i = np.linalg.norm(X[:, :2] / X[:, 2:3] @ self.K[i][:2, :2].T + self.K[i][:2, 2] - uv_i, axis=1)
            e_j = np.linalg.norm(Xb[:, :2] / Xb[:, 2:3] @ self.K[j][:2, :2].T + self.K[j][:2, 2] - uv_j, axis=1)
        C = -T[:3, :3].T @ T[:3, 3]
        r1 = X / np.linalg.norm(X, axis=1, keepdims=True)
        r2 = (X - C) / np.linalg.norm(X - C, axis=1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip(np.sum(r1 * r2, 1), -1, 1)))
        good = (X[:, 2] > 0) & (Xb[:, 2] > 0) & (e_i < self.cfg["max_reproj_px"]) & (e_j < self.cfg["max_reproj_px"])
        good &= ang >= self.cfg["min_tri_angle_deg"]
        n_good = int(good.sum())
        if n_good < self.cfg["init_min_points"]:
            return (f"{n_good} points at >= {self.cfg['min_tri_angle_deg']:g} deg in front of both "
                    f"(< init_min_points {self.cfg['init_min_points']})")
        med = float(np.median(ang[good]))
        score = n_good * min(1.0, med / self.cfg["init_angle_target_deg"])
        return score, T, med, n_good

    def initialise(self, allowed: set | None = None) -> bool:
        """Choose and triangulate the initial pair among `allowed` views (None: all): the best score (points x
        min(1, median angle / init_angle_target_deg)) among the first `init_candidates` acceptable candidates
        in `_init_candidates` order, trying at most `init_max_tries` pairs. Returns False when none is acceptable;
        `self.init_refusals` then says which pairs were tried and why each was refused."""
        self.init_refusals = []
        best = None
        n_ok = 0
        candidates = self._init_candidates(allowed)
        self.n_init_candidates = len(candidates)
        k = int(self.cfg["init_candidates"])
        for n_tried, (i, j) in enumerate(candidates):
            if n_tried >= int(self.cfg["init_max_tries"]) or (n_ok >= k and n_tried >= k):
                break
            found = self._evaluate_init_pair(i, j)
            if isinstance(found, str):
                self.init_refusals.append(((i, j), found))
                continue
            n_ok += 1
            score, T, med, n_good = found
            self.log(f"init candidate ({i},{j}): {self.corr.pairs[(i, j)].n_inliers} inliers, {n_good} points, "
                     f"median angle {med:.2f} deg")
            if best is None or score > best[0]:
                best = (score, i, j, T, med)
        if best is None:
            return False
        _, i, j, T, med = best
        self.r.cam_from_world[i] = np.eye(4)
        self.r.cam_from_world[j] = T
        self.r.registered[[i, j]] = True
        self.r.order += [i, j]
        self.r.stats["init_pair"] = (i, j)
        self.r.stats["init_median_angle_deg"] = med
        n = self.triangulate(nonlinear=self.cfg["nonlinear_triangulation"], log_name="init_points")
        self.log(f"initial pair ({i},{j}): {n} points")
        self._log_progress()
        self._global_refine(self.cfg["ba_max_nfev"])
        return True

    def no_initial_pair_message(self) -> str:
        """One line: why no initial pair was found (the pairs tried and each one's refusal, or why none was tried)."""
        pairs = self.corr.pairs
        n_verified = sum(pm.kind != "failed" for pm in pairs.values())
        if not pairs:
            return "sfm: no initial pair: the scene gave no image pairs with matches"
        if n_verified == 0:
            (i, j), pm = max(pairs.items(), key=lambda kv: kv[1].n_inliers)
            return (f"sfm: no initial pair: none of the {len(pairs)} pairs passed two-view verification (most "
                    f"inliers: ({i},{j}) with {pm.n_inliers}, min_pair_inliers {self.cfg['min_pair_inliers']})")
        tried = "; ".join(f"({i},{j}) {why}" for (i, j), why in self.init_refusals)
        more = self.n_init_candidates - len(self.init_refusals)
        rest = f"; {more} more candidates not tried (init_max_tries {self.cfg['init_max_tries']})" if more > 0 else ""
        return (f"sfm: no initial pair among {n_verified} verified pairs: tried {len(self.init_refusals)}: "
                f"{tried}{rest}")

    def unregistered_reasons(self) -> dict[int, str]:
        """{view: why it is not in the model} for every unregistered view of the current model."""
        reg = self.r.registered
        reasons: dict[int, str] = {}
        by_view: dict[int, list] = {}
        for (i, j), pm in self.corr.pairs.items():
            by_view.setdefault(i, []).append((j, pm))
            by_view.setdefault(j, []).append((i, pm))
        for img in map(int, np.flatnonzero(~reg)):
            pairs = by_view.get(img, [])
            verified = [(o, pm) for o, pm in pairs if pm.kind != "failed"]
            if not verified:
                best = max((pm.n_inliers for _, pm in pairs), default=0)
                reasons[img] = (f"no verified pair (most inliers with any view: {best}, min_pair_inliers "
                                f"{self.cfg['min_pair_inliers']})")
            elif not any(reg[o] for o, _ in verified):
                reasons[img] = (f"verified pairs only with unregistered views "
                                f"{sorted(o for o, _ in verified)[:8]}")
            elif img in self.r.refusals:
                reasons[img] = self.r.refusals[img]
            else:
                c = len(self._correspondences_2d3d(img))
                reasons[img] = (f"{c} 2D-3D matches to the model's points (< min_pnp_inliers "
                                f"{self.cfg['min_pnp_inliers']})")
        return reasons

    # -- registration ------------------------------------------------------------------------------
    def _correspondences_2d3d(self, img: int) -> np.ndarray:
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        return np.flatnonzero((t.obs_image == img) & has_pt[t.obs_track])

    def register_next(self, failed: dict) -> int | None:
        """Register the unregistered image with the most 2D-3D matches. Returns its index or None."""
        n = len(self.r.registered)
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        # 2D-3D matches of every image at once (one pass over the observations, not one per image)
        n_2d3d = np.bincount(t.obs_image[has_pt[t.obs_track]], minlength=n)
        counts = {}
        for img in map(int, np.flatnonzero(~self.r.registered)):
            c = int(n_2d3d[img])
            if c >= self.cfg["min_pnp_inliers"] and c > failed.get(img, -1):
                counts[img] = c
        for img in sorted(counts, key=lambda k: -counts[k]):
            sel = self._correspondences_2d3d(img)
            X = self.r.points[self.tracks.obs_track[sel]]
            uv = self.obs_uv[sel]
            try:
                if self.cfg["pnp"] == "linear":
                    T, inl = pnp_ransac_linear(X, uv, self.K[img], self.cfg["pnp_threshold_px"], self.rng)
                else:
                    T, inl = pnp_ransac_cv2(X, uv, self.K[img], self.cfg["pnp_threshold_px"], flag=self.cfg["pnp"],
                                            order=self.rng.permutation(len(X)))
                if self.cfg["pnp_refine"]:
                    # nonlinear refinement, then re-select inliers under the refined pose (a minimal 6-point
                    # DLT is unstable when the points' depth range is small, so RANSAC's inlier set can be
                    # far too small; this local optimisation recovers it)
                    thr2 = self.cfg["pnp_threshold_px"] ** 2
                    for _ in range(3):
                        if inl.sum() < 6:
                            break
                        T = pnp_nonlinear(X[inl], uv[inl], self.K[img], T)
                        new = reprojection_error_sq(T[None], X, uv, self.K[img])[0] < thr2
                        if new.sum() <= inl.sum():
                            inl = new if new.sum() >= 6 else inl
                            break
                        inl = new
            except DegenerateError as exc:
                self.log(f"image {img}: PnP failed ({exc})")
                self.r.refusals[img] = f"PnP failed on {len(sel)} 2D-3D matches ({exc})"
                failed[img] = counts[img]
                continue
            if inl.sum() < self.cfg["min_pnp_inliers"]:
                self.log(f"image {img}: only {inl.sum()} PnP inliers of {len(sel)}")
                self.r.refusals[img] = (f"{int(inl.sum())} PnP inliers of {len(sel)} 2D-3D matches (< min_pnp_inliers "
                                        f"{self.cfg['min_pnp_inliers']})")
                failed[img] = counts[img]
                continue
            self.r.cam_from_world[img] = T
            self.r.registered[img] = True
            self.r.refusals.pop(img, None)
            self.r.order.append(img)
            self.r.obs_active[sel[~inl]] = False
            self.r.obs_active[sel[inl]] = True
            self.log(f"registered image {img}: {inl.sum()}/{len(sel)} PnP inliers")
            return img
        return None

    def _reset(self) -> None:
        n = len(self.corr.keypoints)
        self.r = Reconstruction(np.full((n, 4, 4), np.nan), np.zeros(n, bool), np.full((self.tracks.n_tracks, 3), np.nan),
                                np.ones(len(self.tracks.obs_track), bool))

    def run(self) -> Reconstruction:
        """Grow a model from the best initial pair; if views stay unregistered, grow further models from
        initial pairs among those views (up to `max_models`, as COLMAP does when a model gets stuck, e.g. at a
        weak link of a sparse ring) and keep the model with the most registered views."""
        best = None
        seeds_used: set = set()
        n = len(self.corr.keypoints)
        for attempt in range(int(self.cfg["max_models"])):
            allowed = set(range(n)) - seeds_used
            if best is not None:
                allowed -= set(np.flatnonzero(best.registered))
            if len(allowed) < 2:
                break
            self._reset()
            r = self._run_once(allowed)
            if r is None:
                break
            seeds_used |= set(np.flatnonzero(r.registered))
            self.log(f"model {attempt}: {int(r.registered.sum())} views registered")
            if best is None or r.registered.sum() > best.registered.sum():
                best = r
            if best.registered.all():
                break
        if best is None:
            raise HarnessError(self.no_initial_pair_message())
        self.r = best
        return best

    def _run_once(self, allowed: set) -> Reconstruction | None:
        if not self.initialise(allowed):
            return None
        failed: dict = {}
        last_ba = self.r.registered.sum()
        while True:
            img = self.register_next(failed)
            if img is None:
                break
            self.triangulate(self._tracks_of(img))
            n_reg = int(self.r.registered.sum())
            if n_reg >= self.cfg["ba_growth"] * last_ba or n_reg <= self.cfg["ba_every_until"]:
                self._global_refine(self.cfg["ba_max_nfev"], rounds=1)
                last_ba = n_reg
            else:
                # between global passes: the new view with its neighbours (COLMAP's local BA), so the poses the
                # next registrations rest on do not drift while the model grows by ba_growth
                if self.cfg["ba_local_size"] > 0:
                    local = self.local_views(img)
                    self.bundle(self.cfg["ba_local_max_nfev"], float(self.cfg["ba_ftol"]), local)
                    self.triangulate(self._tracks_of(img))
                    self.filter_points(np.unique(self.tracks.obs_track[np.isin(self.tracks.obs_image, local)]))
                else:
                    self.filter_points(self._tracks_of(img))
            self._log_progress()
        self._global_refine(self.cfg["final_ba_max_nfev"], rounds=3, ftol=1e-6)
        self.r.stats["mean_reproj_error_px"] = self.mean_reprojection_error()
        self.r.stats["n_points"] = int(np.isfinite(self.r.points[:, 0]).sum())
        self.r.stats["n_ba"] = self.n_ba
        return self.r

    def _tracks_of(self, img: int) -> np.ndarray:
        return np.unique(self.tracks.obs_track[self.tracks.obs_image == img])

    def point_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """Triangulated points (M, 3) and their colours (M, 3) uint8 (from the first observation)."""
        ok = np.isfinite(self.r.points[:, 0])
        first = np.full(self.tracks.n_tracks, -1)
        first[self.tracks.obs_track[::-1]] = np.arange(len(self.tracks.obs_track))[::-1]
        return self.r.points[ok], self.obs_color[first[ok]]

    def point_tracks(self) -> np.ndarray:
        """The observations behind `point_cloud`: (T, 4) float64 rows (index into point_cloud's points, image index,
        u, v pixels), the active observations in registered views of every triangulated point."""
        t = self.tracks
        has_pt = np.isfinite(self.r.points[:, 0])
        dense = np.cumsum(has_pt) - 1  # track id -> row of point_cloud()
        sel = np.flatnonzero(self._usable_obs() & has_pt[t.obs_track])
        return np.column_stack([dense[t.obs_track[sel]], t.obs_image[sel], self.obs_uv[sel]]).astype(np.float64)

    def _sizes(self) -> list[tuple[int, int]]:
        """(width, height) per image: the images' own, else twice the principal point."""
        if self.images is not None:
            return [(int(im.shape[1]), int(im.shape[0])) for im in self.images]
        return [(int(2 * k[0, 2]), int(2 * k[1, 2])) for k in self.K]

    def _log_progress(self) -> None:
        """After a registration (or the initial pair): every registered camera (a new model's first call clears the
        previous model's), the points and the reprojection error, at frame = registration count - 1."""
        if not self.rec.enabled:
            return
        self.rec.set_frame(len(self.r.order) - 1)
        world_from_cam = np.full_like(self.r.cam_from_world, np.nan)
        reg = self.r.registered
        world_from_cam[reg] = invert_pose(self.r.cam_from_world[reg])
        self.rec.log_cameras(world_from_cam, self.K, self._sizes(), reg)
        pts, cols = self.point_cloud()
        self.rec.log_points(pts, cols)
        err = self.mean_reprojection_error()
        self.r.reproj_history.append(err)
        self.rec.log_scalar("reproj_error_px", err)
        self.rec.log_scalar("n_points", len(pts))
