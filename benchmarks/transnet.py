"""Benchmark of transnet and flow-essential (prints tables; not a test).

    .venv/bin/python benchmarks/transnet.py [--checkpoint PATH] [--seeds 0,1] [--views 20] [--size 320x240]

1. Held-out synthetic sequences (seeds 95000+, disjoint from training's 10000+ and validation's 90000+), both methods x
   chain=sequential/graph: ATE (Sim(3)-aligned, relative to the trajectory spread), per-pair relative rotation error
   and translation-direction error and flow EPE (from the runner's probe, harness.app.evaluation.RunProbe, as in a
   `harness run`), and network time per pair (CPU, excluding flow).
2. fern (if the data root has it): the seed's validation metrics (methods/transnet/seed_metrics.py) for transnet,
   flow-essential and the do-nothing baseline (identity rotation, zero translation).
Timings on a shared CPU are inflated; compare them only side by side.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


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
                    if name == "transnet" and checkpoint:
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


def fern_seed_metrics(checkpoint: str, max_gap: int = 3):
    from harness.app.registry import load_scene
    from harness.core.errors import HarnessError
    from methods.flow.dense import dense_flow, flow_config
    from methods.flow.twoview import relative_pose_from_flow
    from methods.transnet.method import DEFAULT_CHECKPOINT, predict_relative_poses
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
        pred_tn = predict_relative_poses(model, t_scale, flows, [scene.K[i] for i, _ in pairs])
        pred_fe = np.stack([relative_pose_from_flow(f, scene.K[i], scene.K[j], scale="depth")[0]
                            for f, (i, j) in zip(flows, pairs)])
        first = pairs.index((0, 1))
        for norm_name, norm in normalisations.items():
            ref = seed_pair_targets(norm, np.array(pairs))
            for name, pred in {"transnet": pred_tn, "flow-essential": pred_fe}.items():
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
    ap.add_argument("--checkpoint", default="")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--kinds", default="forward,walk,orbit")
    ap.add_argument("--methods", default="transnet,flow-essential")
    ap.add_argument("--skip-synthetic", action="store_true")
    ap.add_argument("--skip-fern", action="store_true")
    ap.add_argument("--json", default="")
    ap.add_argument("--config", default="{}", help='extra method options for both methods, JSON, e.g. {"window": 6}')
    args = ap.parse_args()
    t0 = time.perf_counter()
    size = tuple(int(x) for x in args.size.split("x"))
    rows = [] if args.skip_synthetic else synthetic_bench(
        args.checkpoint, [int(s) for s in args.seeds.split(",")], args.views, size, args.kinds.split(","),
        tuple(args.methods.split(",")), json.loads(args.config))
    if rows:
        summarise(rows)
    fern = [] if args.skip_fern else fern_seed_metrics(args.checkpoint)
    print(f"bench took {time.perf_counter() - t0:.0f} s (shared CPU)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"synthetic": rows, "fern": fern}, f, indent=1)


if __name__ == "__main__":
    main()
