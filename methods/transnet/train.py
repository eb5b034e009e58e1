"""Training loop for TransformationNet: `harness train transnet` calls `main(config, out_dir, device, seed, recorder)`.

Data: pairs from many synthetic scenes rendered on the fly by datasets.synthetic (different seeds and trajectories;
exact relative poses; `fov_range` varies their field of view, `degrade` gives their images a real camera's
degradations), photographic planes (`photo_scenes`, methods/transnet/photo.py: photographs as textures, varied
intrinsics and depth ranges, hand-held motion, degraded images), optionally plus real scenes (`real_train`);
validation on held-out synthetic scenes (seeds disjoint from training), on photographic planes with the test split's
textures (`photo_val_scenes`) and optionally on real scenes (`real_val`, e.g. fern: its reference poses are
COLMAP's; logged, never used to choose anything during training). All flows are the method's DIS flow.
Curves go to the recorder along `step` (metrics/train/*, metrics/val/*). The checkpoint (`transnet.pt`, plus a
`transnet.json` sidecar) carries the model config, the training config and the data provenance.

Loss (seed: "MSE loss between the true value and the estimated value" on [R, t]):
  rot_loss "mse":      mean over the 9 entries of (R_pred - R)^2 (rot_repr "matrix"), weighted by rot_weight;
  rot_loss "geodesic": angle(R_pred, R)^2 [rad^2] (rot_repr "6d"), weighted by rot_weight;
  trans_loss "mse":    mean over 3 of (t_pred - t / t_scale)^2 (t in median-depth units of camera i);
  trans_loss "direction": |t_pred / |t_pred| - t / |t||^2 on pairs with non-zero translation (up to scale; the run
                       then takes the scale from the known first pair or gives unit steps, see method.py).
  trans_loss "mse+direction" (default): mse + dir_weight x direction.
The seed weights R and t equally (rot_weight 1); 9 rotation entries that barely leave the identity then contribute
little, so the presets weight rotation up.
Pairs whose DIS flow failed (median end-point error above `max_flow_epe_px` against the ground truth) take no part
in the pose loss; without the uncertainty head they are left out, with it they teach it what a failed flow costs.
Uncertainty (`uncertainty`): unc_weight x the Gaussian negative log-likelihood e exp(-s) + s of the head's log_var s
for the detached squared errors e of this prediction (rotation: |R_pred - R|_F^2 / 2 ~ angle^2; direction:
|t_pred / |t_pred| - t / |t||^2 ~ angle^2, on moving pairs), so the head learns the expected squared error without
pulling the pose.
"""

from __future__ import annotations

import io
import os
import time
from pathlib import Path

import numpy as np

from harness.core.atomic import atomic_write_bytes, atomic_write_json
from methods.flow.dense import FLOW_DEFAULTS
from methods.transnet.data import AUG_DEFAULTS, PairPool, batch_arrays, cached_pool
from methods.transnet.model import MODEL_DEFAULTS

TRAIN_DEFAULTS: dict = {
    **MODEL_DEFAULTS,
    **AUG_DEFAULTS,
    **FLOW_DEFAULTS,
    "t_scale": 0.4,  # network translation output 1.0 = 0.4 x median depth of camera i
    "rot_weight": 30.0,
    "rot_loss": "mse",  # "mse" (with rot_repr matrix) | "geodesic" (with rot_repr 6d)
    "trans_loss": "mse+direction",  # "mse" (seed) | "direction" (up to scale) | "mse+direction"
    "dir_weight": 0.2,  # weight of the direction term in "mse+direction"
    "train_scenes": 24,  # synthetic scenes per trajectory kind listed in `trajectories`, seeds 10000 + k
    "val_scenes": 2,  # held-out synthetic scenes per kind, seeds 90000 + k
    "trajectories": "forward,walk,orbit",
    "scene_views": 10,  # views per synthetic scene (orbit scenes get 4x, so steps stay ~9-10 degrees)
    "scene_width": 160,
    "scene_height": 120,
    "scene_supersample": 1,
    "max_gap": 3,  # pairs (i, j) with |i - j| <= max_gap, both directions
    "orbit_max_gap": 1,  # orbit views are ~9 degrees apart; DIS fails on most pairs further apart
    "max_flow_epe_px": 1.0,  # pairs whose flow median EPE vs ground truth exceeds this [px]: no pose loss (0: all)
    "uncertainty": True,  # train the uncertainty head (model.py); the graph weights edges by it
    "unc_weight": 0.1,
    "fov_range": "",  # "lo,hi": synthetic scenes' horizontal fov [deg] spread over this range ("": the loader's 60)
    "degrade": False,  # synthetic scenes' images degraded as by a real camera before the flow (photo.degrade_views)
    "photo_scenes": 0,  # photographic-planes training scenes (methods/transnet/photo.py), seeds 10000 + k
    "photo_val_scenes": 0,  # photographic-planes validation scenes with the test split's textures, seeds 90000 + k
    "photo_views": 6,
    "photo_width": 320,
    "photo_share": 0.0,  # fraction of each batch drawn from photographic scenes (0: as one more dataset kind)
    "pool_cache": True,  # keep the rendered pairs' flows in $HARNESS_CACHE/transnet_pools (data.cached_pool)
    "real_train": "",  # comma-separated real LLFF scenes added to training (names under the data root, or llff:PATH)
    "real_val": "fern",  # comma-separated real LLFF scenes for validation (skipped if not found)
    "steps": 2000,
    "batch": 32,
    "lr": 2e-3,
    "weight_decay": 1e-4,
    "val_every": 250,
    "threads": 0,  # torch CPU threads (0: leave torch's default)
}
TRAIN_DEFAULTS["width"] = 12

TRAIN_PRESETS: dict[str, dict] = {
    # 2 CPU cores: rendering 72+6 small procedural scenes (cached in HARNESS_CACHE after the first run) and 120+4
    # photographic ones, then training (see methods/transnet/README.md for the time)
    "cpu": {**TRAIN_DEFAULTS, "threads": 1, "train_scenes": 24, "steps": 3000, "fov_range": "40,80",
            "degrade": True, "photo_scenes": 120, "photo_val_scenes": 4, "photo_share": 0.5,
            # degraded 320x240 images: a median EPE of 1-2 px is noisy flow, not a failed one (9 % of the
            # photographic pairs are above 5 px: those failed)
            "max_flow_epe_px": 2.0},
    # the preset of the checkpoint shipped on 2026-12-14 (commit 769448f): procedural scenes only, clean images, fov
    # 60, no uncertainty head (its recipe, for comparing; today's code gives other weights from it, see
    # methods/transnet/README.md)
    "cpu-v1": {**TRAIN_DEFAULTS, "threads": 1, "train_scenes": 48, "steps": 3000, "uncertainty": False},
    "gpu": {**TRAIN_DEFAULTS, "train_scenes": 80, "scene_width": 256, "scene_height": 192, "steps": 20000,
            "batch": 128, "val_every": 1000, "width": 24},
    # tests: seconds
    "tiny": {**TRAIN_DEFAULTS, "train_scenes": 1, "val_scenes": 1, "trajectories": "forward", "scene_views": 4,
             "scene_width": 64, "scene_height": 48, "steps": 6, "batch": 4, "val_every": 3, "real_val": "",
             "width": 8, "max_gap": 2, "fov_range": "40,80", "degrade": True, "photo_scenes": 1,
             "photo_val_scenes": 1, "photo_views": 3, "photo_width": 64, "photo_share": 0.5},
}


def scene_specs(cfg: dict, split: str) -> list[dict]:
    """Scene specs (dataset + loader options, "degrade" seed) for split "train" or "val" (disjoint seed ranges):
    the synthetic trajectories, then the photographic planes (validation: the test split's textures)."""
    n = int(cfg["train_scenes"] if split == "train" else cfg["val_scenes"])
    base = 10000 if split == "train" else 90000
    fov = [float(x) for x in str(cfg["fov_range"]).split(",")] if str(cfg["fov_range"]).strip() else []
    if fov and len(fov) != 2:
        from harness.core.errors import HarnessError

        raise HarnessError(f"train transnet: fov_range '{cfg['fov_range']}' is not 'lo,hi'")
    specs = []
    for kind in [k.strip() for k in str(cfg["trajectories"]).split(",") if k.strip()]:
        for k in range(n):
            views = int(cfg["scene_views"]) * (4 if kind == "orbit" else 1)
            options = {"n_views": views, "seed": base + k, "width": int(cfg["scene_width"]),
                       "height": int(cfg["scene_height"]), "supersample": int(cfg["scene_supersample"]),
                       "n_points": 0}
            if fov:  # a low-discrepancy spread over the range, the same for every trajectory kind
                options["fov"] = round(fov[0] + (fov[1] - fov[0]) * ((0.5 + 0.618034 * k) % 1.0), 2)
            spec = {"dataset": f"synthetic-{kind}", "options": options}
            if cfg["degrade"]:
                spec["degrade"] = base + k
            specs.append(spec)
    n_photo = int(cfg["photo_scenes"] if split == "train" else cfg["photo_val_scenes"])
    for k in range(n_photo):
        specs.append({"dataset": "photo-planes",
                      "options": {"seed": base + k, "split": "train" if split == "train" else "test",
                                  "n_views": int(cfg["photo_views"]), "width": int(cfg["photo_width"])}})
    return specs


def _real_specs(names: str) -> list[dict]:
    return [{"dataset": n.strip(), "options": {}} for n in str(names).split(",") if n.strip()]


def compute_loss(out: dict, targets, cfg: dict, pose_mask=None):
    """(total, parts dict) for network outputs and target i_from_j (B, 4, 4) torch tensors.

    pose_mask: (B,) bool, the samples that take part in the pose loss (None: all); the uncertainty loss (when the
    model predicts log_var) takes every sample.
    """
    import torch

    R_t = targets[:, :3, :3]
    t_t = targets[:, :3, 3] / float(cfg["t_scale"])
    b = len(targets)
    mask = torch.ones(b, dtype=torch.bool) if pose_mask is None else pose_mask
    weight = mask.float() / mask.float().sum().clamp_min(1.0)  # per-sample weights of the pose loss's means
    if cfg["rot_loss"] == "geodesic":
        from methods.transnet.model import geodesic_angle

        rot = ((geodesic_angle(out["R"], R_t) ** 2) * weight).sum()
    else:
        rot = (((out["R"] - R_t) ** 2).mean((1, 2)) * weight).sum()
    norm = t_t.norm(dim=1)
    moving = norm > 1e-6
    d_p = torch.nn.functional.normalize(out["t"], dim=1)
    d_t = t_t / norm.clamp_min(1e-6)[:, None]
    dir_err2 = ((d_p - d_t) ** 2).sum(1)
    w_dir = weight * moving.float()
    direction = (dir_err2 * w_dir).sum() / w_dir.sum().clamp_min(1e-12) if bool((w_dir > 0).any()) \
        else out["t"].sum() * 0.0
    mse = (((out["t"] - t_t) ** 2).mean(1) * weight).sum()
    if cfg["trans_loss"] == "direction":
        trans = direction
    elif cfg["trans_loss"] == "mse+direction":
        # the MSE alone is dominated by the long steps (walk, orbit); forward-facing steps are ~0.1 of t_scale and
        # their direction was left unlearnt (70 degrees median error) without this term
        trans = mse + float(cfg["dir_weight"]) * direction
    else:
        trans = mse
    total = float(cfg["rot_weight"]) * rot + trans
    parts = {"rot": float(rot.detach()), "trans": float(trans.detach())}
    if "log_var" in out:
        s = out["log_var"]
        e_rot = (((out["R"] - R_t) ** 2).sum((1, 2)) / 2).detach()
        nll_rot = e_rot * torch.exp(-s[:, 0]) + s[:, 0]
        nll_dir = (dir_err2.detach() * torch.exp(-s[:, 1]) + s[:, 1]) * moving.float()
        unc = nll_rot.mean() + nll_dir.sum() / moving.float().sum().clamp_min(1.0)
        total = total + float(cfg.get("unc_weight", 0.1)) * unc
        parts["unc"] = float(unc.detach())
    return total, parts


def evaluate_pool(model, pool: PairPool, cfg: dict, device: str, batch: int = 256) -> dict:
    """Validation metrics on a pool (no augmentation): loss, rotation error [deg], translation direction [deg]."""
    import torch

    from harness.core.geometry import project_rotation, rotation_angle_between
    from harness.core.metrics import translation_direction_error_deg

    model.eval()
    losses, rot_err, tdir, log_var = [], [], [], []
    with torch.no_grad():
        for s in range(0, len(pool), batch):
            idx = np.arange(s, min(len(pool), s + batch))
            f, K, tg = batch_arrays(pool, idx, None, None)
            out = model(torch.from_numpy(f).to(device), torch.from_numpy(K).to(device))
            loss, _ = compute_loss(out, torch.from_numpy(tg).float().to(device), cfg)
            losses.append(float(loss) * len(idx))
            R = project_rotation(out["R"].double().cpu().numpy())
            rot_err.append(np.degrees(rotation_angle_between(R, tg[:, :3, :3])))
            tdir.append(translation_direction_error_deg(out["t"].double().cpu().numpy(), tg[:, :3, 3]))
            if "log_var" in out:
                log_var.append(out["log_var"].double().cpu().numpy())
    model.train()
    rot_err, tdir = np.concatenate(rot_err), np.concatenate(tdir)
    result = {"loss": float(np.sum(losses) / len(pool)), "rot_err_deg_median": float(np.median(rot_err)),
              "tdir_err_deg_median": float(np.nanmedian(tdir)), "n_pairs": len(pool)}
    if log_var and len(pool) > 2:
        from scipy.stats import spearmanr

        sigma = np.degrees(np.sqrt(np.exp(np.concatenate(log_var))))
        ok = np.isfinite(tdir)
        # how well the predicted sigma ranks the actual errors (1: perfectly)
        result["rot_sigma_spearman"] = float(spearmanr(sigma[:, 0], rot_err).statistic)
        result["tdir_sigma_spearman"] = float(spearmanr(sigma[ok, 1], tdir[ok]).statistic)
    return result


def load_training_scene(dataset: str, options: dict | None = None):
    """A scene for training or validation, loaded by datasets directly (this module sits below harness.app).

    dataset: "synthetic-<trajectory>" (datasets.synthetic, with `options` as its loader keywords), "photo-planes"
    (methods.transnet.photo.load with `options`), or a real LLFF
    scene: "llff:PATH", or a name under <data root>/nerf_llff_data/ (data root: $HARNESS_DATA, else ./data, as the
    harness's). Raises HarnessError when a real scene is not there.
    """
    from datasets import llff, synthetic
    from harness.core.errors import HarnessError

    options = dict(options or {})
    if dataset.startswith("synthetic-"):
        scene = synthetic.load(trajectory=dataset.removeprefix("synthetic-"), **options)
    elif dataset == "photo-planes":
        from methods.transnet import photo

        scene = photo.load(**options)
    else:
        fmt, sep, rest = dataset.partition(":")
        if sep and fmt != "llff":
            raise HarnessError(f"train transnet: real scene '{dataset}': only LLFF scenes are read "
                               "(a name under the data root, or llff:PATH)")
        path = Path(rest) if sep else Path(os.environ.get("HARNESS_DATA") or "data") / "nerf_llff_data" / dataset
        if not path.is_dir():
            raise HarnessError(f"train transnet: LLFF scene '{dataset}' not found: looked for {path}")
        scene = llff.load(path, **options)
    scene.name = dataset
    return scene


def main(config: dict, out_dir: Path, device: str, seed: int, recorder) -> Path:
    """Train TransformationNet; returns the checkpoint path (out_dir / "transnet.pt").

    config: TRAIN_PRESETS entry merged with user overrides (unknown keys are rejected by the caller).
    recorder: a RecorderLike (the CLI gives harness.app.recording.Recorder); curves along `step`.
    """
    import torch

    from harness.core.errors import HarnessError
    from methods.transnet.model import TransformationNet, count_parameters

    cfg = {**TRAIN_DEFAULTS, **config}
    unknown = set(config) - set(TRAIN_DEFAULTS)
    if unknown:
        raise HarnessError(f"train transnet: unknown keys {', '.join(sorted(unknown))}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if int(cfg["threads"]) > 0:
        torch.set_num_threads(int(cfg["threads"]))
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    work_wh = (int(cfg["work_w"]), int(cfg["work_h"]))
    t0 = time.perf_counter()

    def progress(tag):
        return lambda k, n: recorder.log_text(f"{tag}: rendered and flowed {k}/{n} scenes")

    train_specs = scene_specs(cfg, "train") + _real_specs(cfg["real_train"])
    gaps = {"synthetic-orbit": int(cfg["orbit_max_gap"])}
    epe = float(cfg["max_flow_epe_px"])
    # with the uncertainty head, pairs whose flow failed stay (for the head only); without it they are left out
    cache = bool(cfg["pool_cache"])
    pool = cached_pool(train_specs, work_wh, cfg, int(cfg["max_gap"]), load_training_scene, progress("train"), gaps,
                       0.0 if cfg["uncertainty"] else epe, cache)
    flow_ok = ~(pool.flow_epe > epe) if epe > 0 else np.ones(len(pool), bool)  # NaN EPE (no depth): counts
    # validation keeps every pair (no EPE filter): it measures what the method meets at run time
    val_specs = scene_specs(cfg, "val")
    val_pool = cached_pool([s for s in val_specs if s["dataset"] != "photo-planes"], work_wh, cfg,
                           int(cfg["max_gap"]), load_training_scene, progress("val"), gaps, cache=cache)
    real_val = []
    photo_val = [s for s in val_specs if s["dataset"] == "photo-planes"]
    if photo_val:  # reported as one more validation set, beside the real ones
        real_val.append(("photo", cached_pool(photo_val, work_wh, cfg, int(cfg["max_gap"]), load_training_scene,
                                              progress("val photo"), gaps, cache=cache)))
    for spec in _real_specs(cfg["real_val"]):
        try:
            real_val.append((spec["dataset"], cached_pool([spec], work_wh, cfg, 1, load_training_scene,
                                                          cache=False)))
        except HarnessError as exc:  # a real scene that is not there is skipped, and said so
            recorder.log_text(f"real_val {spec['dataset']} skipped: {exc}", level="WARN")
    t_data = time.perf_counter() - t0

    model = TransformationNet({k: cfg[k] for k in MODEL_DEFAULTS}).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=float(cfg["lr"]), weight_decay=float(cfg["weight_decay"]))
    steps = int(cfg["steps"])
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=float(cfg["lr"]), total_steps=max(steps, 1),
                                                pct_start=0.1)
    history = []
    t1 = time.perf_counter()
    # every dataset kind (synthetic-forward, -walk, -orbit, each real scene) is drawn equally often: orbit scenes
    # have 4x the views and would otherwise dominate the pairs
    kinds = np.array([train_specs[s]["dataset"] for s in pool.scene_ids])
    _, kind_idx, kind_count = np.unique(kinds, return_inverse=True, return_counts=True)
    draw_p = 1.0 / kind_count[kind_idx]
    photo = kinds == "photo-planes"
    share = float(cfg["photo_share"])
    if share > 0 and photo.any() and (~photo).any():  # photographic pairs get `share` of the draws
        draw_p = np.where(photo, share * draw_p / draw_p[photo].sum(), (1 - share) * draw_p / draw_p[~photo].sum())
    draw_p /= draw_p.sum()
    for step in range(1, steps + 1):
        idx = rng.choice(len(pool), int(cfg["batch"]), p=draw_p)
        f, K, tg = batch_arrays(pool, idx, rng, cfg)
        out = model(torch.from_numpy(f).to(device), torch.from_numpy(K).to(device))
        loss, parts = compute_loss(out, torch.from_numpy(tg).float().to(device), cfg,
                                   torch.from_numpy(flow_ok[idx]).to(device))
        opt.zero_grad()
        loss.backward()
        # the pose branches' gradients are clipped on their own: the uncertainty head's (large while it learns the
        # error scale) must not shrink them
        torch.nn.utils.clip_grad_norm_([p for n, p in model.named_parameters() if not n.startswith("uncertainty.")],
                                       5.0)
        opt.step()
        sched.step()
        recorder.set_step(step)
        if step % 10 == 0 or step == 1:
            recorder.log_scalar("train/loss", float(loss.detach()))
            recorder.log_scalar("train/rot_loss", parts["rot"])
            recorder.log_scalar("train/trans_loss", parts["trans"])
            if "unc" in parts:
                recorder.log_scalar("train/unc_loss", parts["unc"])
        if step % int(cfg["val_every"]) == 0 or step == steps:
            val = evaluate_pool(model, val_pool, cfg, device)
            entry = {"step": step, "train_loss": float(loss.detach()), "val": val, "elapsed_s": time.perf_counter() - t1}
            for name, vp in real_val:
                entry[f"val_{name}"] = evaluate_pool(model, vp, cfg, device)
            history.append(entry)
            for key, v in val.items():
                if key != "n_pairs":
                    recorder.log_scalar(f"val/{key}", v)
            for name, _ in real_val:
                for key, v in entry[f"val_{name}"].items():
                    if key != "n_pairs":
                        recorder.log_scalar(f"val_{name}/{key}", v)
            recorder.log_text(f"step {step}: train {float(loss.detach()):.4f} val {val['loss']:.4f} "
                              f"rot {val['rot_err_deg_median']:.2f} deg tdir {val['tdir_err_deg_median']:.1f} deg")
    t_train = time.perf_counter() - t1

    from harness.core.versions import versions

    model = model.cpu().eval()
    provenance = {
        "train_scenes": train_specs, "val_scenes": val_specs,
        "real_val": [n for n, _ in real_val if n != "photo"],
        "n_train_pairs": len(pool), "n_train_pairs_flow_failed": int((~flow_ok).sum()),
        "n_val_pairs": len(val_pool), "seed": seed, "device": device,
        "time_s": {"data": t_data, "train": t_train}, "versions": versions(),
        "generator": "datasets.synthetic and methods.transnet.photo (exact poses)",
        "photo_textures": _photo_texture_provenance(train_specs), "n_parameters": count_parameters(model),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    ckpt = {"state_dict": {k: v.half() if v.is_floating_point() else v for k, v in model.state_dict().items()},
            "model_config": model.config, "train_config": cfg, "provenance": provenance, "history": history,
            "format": "transnet-v1 (float16 weights)"}
    path = out_dir / "transnet.pt"
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    atomic_write_bytes(path, buf.getvalue())
    meta = {k: ckpt[k] for k in ("model_config", "train_config", "provenance", "history", "format")}
    atomic_write_json(path.with_suffix(".json"), meta, indent=1)
    return path


def _photo_texture_provenance(specs: list[dict]) -> list[dict]:
    """The photographic texture sources (file, sha256, licence) when any training scene is a photographic one."""
    if not any(s["dataset"] == "photo-planes" for s in specs):
        return []
    from methods.transnet.photo import TextureBank

    return TextureBank.load("train").provenance


def load_checkpoint(path: Path, device: str = "cpu"):
    """(model in eval mode on device, checkpoint dict) from a transnet.pt."""
    import torch

    from methods.transnet.model import TransformationNet

    ckpt = torch.load(Path(path), map_location="cpu", weights_only=False)
    model = TransformationNet(ckpt["model_config"])
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in ckpt["state_dict"].items()})
    return model.to(device).eval(), ckpt
