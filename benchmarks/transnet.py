"""Benchmark of transnet and flow-essential (prints tables; not a test).

    .venv/bin/python benchmarks/transnet.py [--sections protocol,synthetic,real,fern] [--checkpoint PATH] [--adapt]
                                            [--seeds 0,1] [--views 20] [--size 320x240] [--json OUT]

0. The generalisation protocol (`protocol`): per-pair relative-pose errors of consecutive pairs on families of
   scenes reported separately: the procedural generator at its training settings (held-out seeds), the same
   generator at settings no training used, photographic planes with held-out textures, and real captures (fern,
   fountain-P11, templeSparseRing; from the data root). Each family: transnet (and, with --adapt, transnet adapted
   to each scene without reference poses), flow-essential's two-view fit on the same flow, and the identity
   baseline; the checkpoint's training families are read from its provenance and printed beside the table.
1. Held-out synthetic sequences (seeds 95000+, disjoint from training's 10000+ and validation's 90000+), both methods x
   chain=sequential/graph: ATE (Sim(3)-aligned, relative to the trajectory spread), per-pair relative rotation error
   and translation-direction error and flow EPE (from the runner's probe, harness.app.evaluation.RunProbe, as in a
   `harness run`), and network time per pair (CPU, excluding flow).
2. Real trajectories (`real`): fern, fountain-P11 and templeSparseRing (those the data root has), both methods x
   chain=sequential/graph as `harness run --set chain=C` runs them ("transnet" is the pre-trained network,
   adapt=false; with --adapt also transnet adapt=true, transnet's default):
   ate_rel, rotation error and AUC@5 of the relative rotations over all pairs (harness.core.metrics.evaluate_poses).
3. fern (if the data root has it): the seed's validation metrics (methods/transnet/seed_metrics.py) for transnet,
   flow-essential and the do-nothing baseline (identity rotation, zero translation).
Timings on a shared CPU are inflated; compare them only side by side.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

# The protocol's families: (dataset, loader options) per scene; consecutive pairs of each scene are scored.
_PROC = {"supersample": 1, "n_points": 0}
PROTOCOL_FAMILIES: dict[str, dict] = {
    "procedural": {
        "about": "datasets.synthetic forward / walk (10 views) / orbit (40 views, 9-degree steps) at 160x120, fov 60 "
                 "(the shipped checkpoint's training settings), held-out seeds 96000-96001",
        "scenes": [(f"synthetic-{kind}", {"n_views": 10 * (4 if kind == "orbit" else 1), "seed": 96000 + k,
                                          "width": 160, "height": 120, **_PROC})
                   for kind in ("forward", "walk", "orbit") for k in range(2)],
    },
    "procedural-settings": {
        "about": "the same generator at settings no training used: 320x240, fov 40 or 85, hand-held jitter "
                 "(pose_noise 1.5)",
        "scenes": [("synthetic-forward", {"n_views": 10, "seed": 97000, "width": 320, "height": 240, "fov": 40.0,
                                          "pose_noise": 1.5, **_PROC}),
                   ("synthetic-forward", {"n_views": 10, "seed": 97001, "width": 320, "height": 240, "fov": 85.0,
                                          **_PROC}),
                   ("synthetic-walk", {"n_views": 10, "seed": 97002, "width": 320, "height": 240, "fov": 85.0,
                                       "pose_noise": 1.5, **_PROC})],
    },
    "photo-test": {
        "about": "photographic planes (methods/transnet/photo.py) with the test split's textures (texture content "
                 "no training scene had), random intrinsics, hand-held / pan / dolly / wide motion, degraded images",
        "scenes": [("photo-planes", {"seed": 95000 + k, "split": "test", "n_views": 8}) for k in range(4)],
    },
    "fern": {"about": "real: LLFF fern (COLMAP reference)", "scenes": [("fern", {})], "real": True},
    "fountain-P11": {"about": "real: Strecha fountain-P11 (calibrated reference)", "scenes": [("fountain-P11", {})],
                     "real": True},
    "templeSparseRing": {"about": "real: Middlebury templeSparseRing (calibrated reference)",
                         "scenes": [("templeSparseRing", {})], "real": True},
}


def _load_protocol_scene(dataset: str, options: dict):
    from harness.app.registry import load_scene
    from methods.transnet import photo

    if dataset == "photo-planes":
        return photo.load(**options)
    return load_scene(dataset, options=options)


def training_families(ckpt: dict) -> dict[str, str]:
    """What a checkpoint was trained on, per protocol family: "seen", "held-out seeds", "kind only (held-out
    textures)" or "never", from its provenance's training scenes."""
    specs = ckpt.get("provenance", {}).get("train_scenes", [])
    datasets = {s["dataset"] for s in specs}
    procedural = any(d.startswith("synthetic-") for d in datasets)
    out = {"procedural": "held-out seeds" if procedural else "never",
           "procedural-settings": "never",
           "photo-test": "kind only (held-out textures)" if "photo-planes" in datasets else "never"}
    settings = {(s["options"].get("fov", 60.0), s["options"].get("width")) for s in specs
                if s["dataset"].startswith("synthetic-")}
    if any(fov != 60.0 for fov, _ in settings):
        out["procedural-settings"] = "varied fov in training, not these scenes"
    for name, fam in PROTOCOL_FAMILIES.items():
        if fam.get("real"):
            out[name] = "seen" if name in datasets else "never"
    return out


def _pair_errors(pred: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and translation-direction errors [deg] (E,) of predicted vs reference i_from_j (E, 4, 4); inf where
    the prediction failed (NaN)."""
    from harness.core.geometry import rotation_angle_between
    from harness.core.metrics import translation_direction_error_deg

    ok = np.isfinite(pred).reshape(len(pred), -1).all(1)
    rot = np.full(len(pred), np.inf)
    tdir = np.full(len(pred), np.inf)
    if ok.any():
        rot[ok] = np.degrees(rotation_angle_between(pred[ok, :3, :3], ref[ok, :3, :3]))
        tdir[ok] = translation_direction_error_deg(pred[ok, :3, 3], ref[ok, :3, 3])
    return rot, tdir


def protocol(checkpoint: str, adapt: bool = False, families: list[str] | None = None) -> list[dict]:
    """One row per (family, method): median and mean consecutive-pair rotation / translation-direction errors.

    Methods: transnet (the checkpoint), transnet+adapt (with `adapt`: adapted to each scene on that scene's
    consecutive flows, methods/transnet/adapt.py), flow-essential (methods.flow.twoview.relative_pose_from_flow with
    flow-essential's defaults), identity (R = I; translation direction = the family's mean reference direction, an
    oracle constant that knows the typical motion but not the pair). transnet rows also give the uncertainty head's
    calibration where it exists: the Spearman correlation of predicted sigma and actual error, and the fraction of
    errors within 2 predicted sigmas.
    """
    from scipy.stats import spearmanr

    from harness.core.errors import HarnessError
    from harness.core.geometry import invert_pose, make_pose
    from methods.flow.dense import dense_flow, flow_config
    from methods.flow.twoview import relative_pose_from_flow
    from methods.transnet.adapt import adapt_to_scene
    from methods.transnet.method import DEFAULT_CHECKPOINT, network_inputs, predict_from_inputs
    from methods.transnet.train import load_checkpoint

    model, ckpt = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    t_scale = float(ckpt["train_config"]["t_scale"])
    seen = training_families(ckpt)
    fcfg = flow_config({})
    rows = []
    for name in families or list(PROTOCOL_FAMILIES):
        fam = PROTOCOL_FAMILIES[name]
        preds: dict[str, list] = {"transnet": [], "flow-essential": []}
        if adapt:
            preds["transnet+adapt"] = []
        refs, log_vars, t0 = [], [], time.perf_counter()
        try:
            scenes = [_load_protocol_scene(d, o) for d, o in fam["scenes"]]
        except HarnessError as exc:
            print(f"protocol: {name} skipped: {exc}", flush=True)
            continue
        for scene in scenes:
            pairs = [(i, i + 1) for i in range(scene.n_images - 1)]
            P = scene.world_from_cam
            refs.append(np.stack([invert_pose(P[i]) @ P[j] for i, j in pairs]))
            flows = [dense_flow(scene.images[i], scene.images[j], fcfg) for i, j in pairs]
            K_i = np.stack([scene.K[i] for i, _ in pairs])
            K_j = np.stack([scene.K[j] for _, j in pairs])
            inp, kw = network_inputs(model, flows, list(K_i))
            rel, lv = predict_from_inputs(model, inp, kw, t_scale)
            preds["transnet"].append(rel)
            log_vars.append(lv)
            if adapt:
                adapted = adapt_to_scene(model, inp, kw, flows, K_i, K_j).model
                preds["transnet+adapt"].append(predict_from_inputs(adapted, inp, kw, t_scale)[0])
            preds["flow-essential"].append(np.stack([relative_pose_from_flow(f, ki, kj, scale="depth")[0]
                                                     for f, ki, kj in zip(flows, K_i, K_j)]))
        ref = np.concatenate(refs)
        mean_dir = ref[:, :3, 3] / np.linalg.norm(ref[:, :3, 3], axis=1, keepdims=True).clip(1e-12)
        mean_dir = mean_dir.mean(0)
        identity = np.repeat(make_pose(np.eye(3), mean_dir)[None], len(ref), 0)
        for method, pred in [*((m, np.concatenate(p)) for m, p in preds.items()), ("identity", identity)]:
            rot, tdir = _pair_errors(pred, ref)
            row = {"family": name, "seen_in_training": seen.get(name, "never"), "method": method,
                   "n_pairs": len(ref), "n_failed": int(np.isinf(rot).sum()),
                   "rot_err_deg_median": float(np.median(rot)), "rot_err_deg_mean": float(np.mean(rot[np.isfinite(rot)])),
                   "tdir_err_deg_median": float(np.nanmedian(tdir)),
                   "tdir_err_deg_mean": float(np.nanmean(tdir[np.isfinite(tdir)]))}
            if method == "transnet" and all(lv is not None for lv in log_vars):
                lv = np.concatenate(log_vars)
                sig = np.degrees(np.sqrt(np.exp(lv)))
                for k, (err, key) in enumerate(((rot, "rot"), (tdir, "tdir"))):
                    ok = np.isfinite(err)
                    row[f"{key}_sigma_deg_median"] = float(np.median(sig[:, k]))
                    row[f"{key}_sigma_spearman"] = float(spearmanr(sig[ok, k], err[ok]).statistic)
                    row[f"{key}_within_2sigma"] = float(np.mean(err[ok] <= 2 * sig[ok, k]))
            rows.append(row)
            print(json.dumps(row), flush=True)
        print(f"protocol: {name} took {time.perf_counter() - t0:.0f} s", flush=True)
    return rows


def print_protocol(rows: list[dict], checkpoint_label: str) -> None:
    """The protocol's rows as a markdown table, one block per family."""
    print(f"\nprotocol, checkpoint {checkpoint_label}: consecutive pairs, errors in degrees (median / mean)")
    print("| family | trained on it | method | pairs | failed | rot err | t-dir err | sigma rot / t-dir (rho) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        sigma = ""
        if "rot_sigma_deg_median" in r:
            sigma = (f"{r['rot_sigma_deg_median']:.2f} ({r['rot_sigma_spearman']:+.2f}) / "
                     f"{r['tdir_sigma_deg_median']:.1f} ({r['tdir_sigma_spearman']:+.2f})")
        print(f"| {r['family']} | {r['seen_in_training']} | {r['method']} | {r['n_pairs']} | {r['n_failed']} | "
              f"{r['rot_err_deg_median']:.2f} / {r['rot_err_deg_mean']:.2f} | "
              f"{r['tdir_err_deg_median']:.1f} / {r['tdir_err_deg_mean']:.1f} | {sigma} |")


def synthetic_bench(checkpoint: str, seeds: list[int], n_views: int, size: tuple[int, int], kinds: list[str],
                    methods: tuple[str, ...] = ("transnet", "flow-essential"), extra: dict | None = None):
    """One row per (scene, method, chain); `extra`: method options for both methods (on top of the default preset)."""
    from harness.app.evaluation import RunProbe
    from harness.app.registry import load_scene
    from harness.core.method import run_on_scene
    from harness.core.metrics import evaluate_poses
    from harness.core.recorder import NullRecorder
    from methods.flow.essential import FlowEssential
    from methods.transnet.method import TransNet

    rows = []
    for kind in kinds:
        for seed in seeds:
            views = n_views * (2 if kind == "orbit" else 1)
            scene = load_scene(f"synthetic-{kind}", options={"n_views": views, "seed": 95000 + seed,
                                                              "width": size[0], "height": size[1], "n_points": 0})
            for name, cls in (("transnet", TransNet), ("flow-essential", FlowEssential)):
                if name not in methods:
                    continue
                for chain in ("sequential", "graph"):
                    options = {"chain": chain, **(extra or {})}
                    if name == "transnet":
                        options = {"adapt": False, **options}  # the pre-trained network unless extra says
                        if checkpoint:
                            options["checkpoint"] = checkpoint
                    _, reference = scene.split()
                    probe = RunProbe(reference, scene.K, [scene.image_size(k) for k in range(scene.n_images)],
                                     NullRecorder(name))
                    res = run_on_scene(cls.create("default", **options), scene, probe=probe)
                    evaluation = probe.summary()
                    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
                    rows.append({"scene": f"{kind}-{seed}", "method": name, "chain": chain,
                                 "ate_rel": m["ate_rel"], "ate_rmse": m["ate_rmse"], "rot_err_deg": m["rot_err_deg"],
                                 "pair_rot_deg": evaluation.get("pair_rot_err_deg_median_consecutive"),
                                 "pair_tdir_deg": evaluation.get("pair_tdir_err_deg_median_consecutive"),
                                 "epe_px": evaluation.get("flow_epe_mean_px"),
                                 "net_ms_per_pair": res.stats.get("net_ms_per_pair"),
                                 "net_cpu_ms_per_pair": res.stats.get("net_cpu_ms_per_pair"),
                                 "pose_s": res.time_s.get("pose"), "n_pairs": res.stats.get("n_pairs"),
                                 "n_loop_edges": res.stats.get("n_loop_edges")})
                    print(json.dumps(rows[-1]), flush=True)
    return rows


REAL_SCENES = ("fern", "fountain-P11", "templeSparseRing")


def real_trajectories(checkpoint: str, methods: tuple[str, ...] = ("transnet", "flow-essential"),
                      adapt: bool = False, scenes: tuple[str, ...] = REAL_SCENES, extra: dict | None = None) -> list[dict]:
    """One row per (real scene, method, chain): the trajectory metrics of a default run (what `harness run --method M
    --dataset S --set chain=C` prints), plus consecutive-pair errors from the run's probe. Scenes the data root does
    not have are skipped, and said so. extra: method options for every run (on top of the default preset)."""
    from harness.app.evaluation import RunProbe
    from harness.app.registry import load_scene
    from harness.core.errors import HarnessError
    from harness.core.method import run_on_scene
    from harness.core.metrics import evaluate_poses
    from harness.core.recorder import NullRecorder
    from methods.flow.essential import FlowEssential
    from methods.transnet.method import TransNet

    extra_all = extra
    variants = []
    if "transnet" in methods:
        variants.append(("transnet", TransNet, {"adapt": False}))  # the pre-trained network as it is
        if adapt:
            variants.append(("transnet+adapt", TransNet, {"adapt": True}))
    if "flow-essential" in methods:
        variants.append(("flow-essential", FlowEssential, {}))
    rows = []
    for name in scenes:
        try:
            scene = load_scene(name)
        except HarnessError as exc:
            print(f"real: {name} skipped: {exc}", flush=True)
            continue
        for label, cls, extra in variants:
            for chain in ("sequential", "graph"):
                options = {"chain": chain, **(extra_all or {}), **extra}
                if cls is TransNet and checkpoint:
                    options["checkpoint"] = checkpoint
                _, reference = scene.split()
                probe = RunProbe(reference, scene.K, [scene.image_size(k) for k in range(scene.n_images)],
                                 NullRecorder(label))
                t0 = time.perf_counter()
                res = run_on_scene(cls.create("default", **options), scene, probe=probe)
                evaluation = probe.summary()
                m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
                rows.append({"scene": name, "method": label, "chain": chain, "ate_rel": m["ate_rel"],
                             "rot_err_deg": m["rot_err_deg"], "auc_rot_5": m["auc_rot_5"],
                             "pair_rot_deg": evaluation.get("pair_rot_err_deg_median_consecutive"),
                             "pair_tdir_deg": evaluation.get("pair_tdir_err_deg_median_consecutive"),
                             "n_pairs": res.stats.get("n_pairs"), "n_dropped": res.stats.get("n_pairs_dropped_support"),
                             "n_gated": res.stats.get("n_pairs_gated"), "edge_weights": res.stats.get("edge_weights"),
                             "adapt": res.stats.get("adapt"), "time_s": time.perf_counter() - t0})
                print(json.dumps(rows[-1]), flush=True)
    return rows


def print_real(rows: list[dict], checkpoint_label: str) -> None:
    print(f"\nreal trajectories, checkpoint {checkpoint_label}")
    print("| scene | method | chain | ate_rel | rot err ° | AUC@5 | pair rot ° | pair t-dir ° | dropped / gated |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        f = lambda v, p: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
        print(f"| {r['scene']} | {r['method']} | {r['chain']} | {f(r['ate_rel'], 4)} | {f(r['rot_err_deg'], 2)} | "
              f"{f(r['auc_rot_5'], 3)} | {f(r['pair_rot_deg'], 2)} | {f(r['pair_tdir_deg'], 1)} | "
              f"{r['n_dropped']} / {r['n_gated']} |")


def fern_seed_metrics(checkpoint: str, max_gap: int = 3, adapt: bool = False):
    """The seed's fern metrics (methods/transnet/seed_metrics.py) per pair set, normalisation and scale; with `adapt`
    also transnet adapted to fern on each pair set's own flows (methods/transnet/adapt.py, no reference read)."""
    from harness.app.registry import load_scene
    from harness.core.errors import HarnessError
    from methods.flow.dense import dense_flow, flow_config
    from methods.flow.twoview import relative_pose_from_flow
    from methods.transnet.adapt import adapt_to_scene
    from methods.transnet.method import DEFAULT_CHECKPOINT, network_inputs, predict_from_inputs
    from methods.transnet.seed_metrics import (fit_translation_scale, nerf_llff_normalised_poses, seed_losses,
                                               seed_normalised_poses, seed_pair_targets)
    from methods.transnet.train import load_checkpoint

    try:
        scene = load_scene("fern")
    except HarnessError as exc:
        print(f"fern skipped: {exc}")
        return []
    model, ckpt = load_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    t_scale = float(ckpt["train_config"]["t_scale"])
    n = scene.n_images
    normalisations = {"unit_sphere": seed_normalised_poses(scene.world_from_cam)}
    if scene.bounds is not None:
        normalisations["nerf_bd_factor"] = nerf_llff_normalised_poses(scene.world_from_cam, scene.bounds)
    rows = []
    pair_sets = {
        "consecutive": [(i, i + 1) for i in range(n - 1)],
        f"gap<={max_gap},both": [(i, j) for i in range(n) for j in range(n) if 0 < abs(i - j) <= max_gap],
    }
    fcfg = flow_config({})
    for set_name, pairs in pair_sets.items():
        flows = [dense_flow(scene.images[i], scene.images[j], fcfg) for i, j in pairs]
        inp, kw = network_inputs(model, flows, [scene.K[i] for i, _ in pairs])
        pred_tn = predict_from_inputs(model, inp, kw, t_scale)[0]
        pred_fe = np.stack([relative_pose_from_flow(f, scene.K[i], scene.K[j], scale="depth")[0]
                            for f, (i, j) in zip(flows, pairs)])
        predictions = {"transnet": pred_tn, "flow-essential": pred_fe}
        if adapt:
            adapted = adapt_to_scene(model, inp, kw, flows, np.stack([scene.K[i] for i, _ in pairs]),
                                     np.stack([scene.K[j] for _, j in pairs])).model
            predictions["transnet+adapt"] = predict_from_inputs(adapted, inp, kw, t_scale)[0]
        first = pairs.index((0, 1))
        for norm_name, norm in normalisations.items():
            ref = seed_pair_targets(norm, np.array(pairs))
            for name, pred in predictions.items():
                ok = np.isfinite(pred).reshape(len(pred), -1).all(1)
                for scale_name in ("first_pair", "oracle_fit"):
                    p = pred.copy()
                    if scale_name == "first_pair":
                        s = np.linalg.norm(ref[first, :3, 3]) / max(np.linalg.norm(p[first, :3, 3]), 1e-12)
                    else:
                        s = fit_translation_scale(p[ok, :3, 3], ref[ok, :3, 3])
                    p[:, :3, 3] *= s
                    p[~ok] = np.eye(4)
                    rows.append({"pairs": set_name, "norm": norm_name, "method": name, "scale": scale_name,
                                 **seed_losses(p, ref), "failed": int((~ok).sum())})
            zero = np.repeat(np.eye(4)[None], len(pairs), 0)
            rows.append({"pairs": set_name, "norm": norm_name, "method": "identity+zero", "scale": "-",
                         **seed_losses(zero, ref), "failed": 0})
    rows.append({"pairs": "seed (Form 5-1)", "method": "seed TransformationNet", "scale": "?",
                 "translation_mse": 0.0086, "rotation_mse": 0.0597, "failed": None})
    for r in rows:
        print(json.dumps(r), flush=True)
    return rows


def summarise(rows: list[dict]) -> None:
    """Mean over scenes per (method, chain) for the synthetic rows, and graph/sequential ATE ratios."""
    from collections import defaultdict

    agg = defaultdict(list)
    for r in rows:
        agg[(r["method"], r["chain"])].append(r)
    print(f"{'method':16s} {'chain':10s} {'ate_rel':>8s} {'pair_rot':>9s} {'pair_tdir':>9s} {'epe':>6s} {'ms/pair':>8s}")
    for (m, c), rs in sorted(agg.items()):
        def mean(k):
            v = [r[k] for r in rs if r[k] is not None]
            return float(np.mean(v)) if v else float("nan")
        print(f"{m:16s} {c:10s} {mean('ate_rel'):8.4f} {mean('pair_rot_deg'):9.3f} {mean('pair_tdir_deg'):9.2f} "
              f"{mean('epe_px'):6.3f} {mean('net_ms_per_pair'):8.2f}")
    for m in sorted({r["method"] for r in rows}):
        seq = {r["scene"]: r["ate_rel"] for r in rows if r["method"] == m and r["chain"] == "sequential"}
        gra = {r["scene"]: r["ate_rel"] for r in rows if r["method"] == m and r["chain"] == "graph"}
        ratios = [gra[s] / seq[s] for s in seq if s in gra and seq[s]]
        print(f"{m}: ATE graph/sequential per scene {np.round(ratios, 3).tolist()} mean {np.mean(ratios):.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default="protocol,synthetic,real,fern",
                    help="comma-separated: protocol, synthetic (chains on held-out sequences), real (trajectories on "
                         "the real scenes), fern (seed metrics)")
    ap.add_argument("--families", default=",".join(PROTOCOL_FAMILIES), help="protocol families")
    ap.add_argument("--adapt", action="store_true", help="protocol, real, fern: also transnet adapted to each scene")
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--kinds", default="forward,walk,orbit")
    ap.add_argument("--methods", default="transnet,flow-essential")
    ap.add_argument("--json", default="")
    ap.add_argument("--config", default="{}", help='extra method options for both methods, JSON, e.g. {"window": 6}')
    args = ap.parse_args()
    t0 = time.perf_counter()
    sections = {s.strip() for s in args.sections.split(",") if s.strip()}
    unknown = sections - {"protocol", "synthetic", "real", "fern"}
    if unknown:
        ap.error(f"unknown sections {', '.join(sorted(unknown))}")
    size = tuple(int(x) for x in args.size.split("x"))
    proto = []
    if "protocol" in sections:
        proto = protocol(args.checkpoint, args.adapt, [f.strip() for f in args.families.split(",") if f.strip()])
        print_protocol(proto, args.checkpoint or "default.pt")
    rows = [] if "synthetic" not in sections else synthetic_bench(
        args.checkpoint, [int(s) for s in args.seeds.split(",")], args.views, size, args.kinds.split(","),
        tuple(args.methods.split(",")), json.loads(args.config))
    if rows:
        summarise(rows)
    real = []
    if "real" in sections:
        real = real_trajectories(args.checkpoint, tuple(args.methods.split(",")), args.adapt,
                                 extra=json.loads(args.config))
        print_real(real, args.checkpoint or "default.pt")
    fern = fern_seed_metrics(args.checkpoint, adapt=args.adapt) if "fern" in sections else []
    print(f"bench took {time.perf_counter() - t0:.0f} s (shared CPU)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"protocol": proto, "synthetic": rows, "real": real, "fern": fern}, f, indent=1)


if __name__ == "__main__":
    main()
