"""`transnet` method: TransformationNet relative poses from dense flow, chained from one known pose or by pose graph.

Per pair (i, j) (consecutive ones for chain=sequential, all within `window` for chain=graph): flow i -> j at the flow
resolution (methods/flow.py), resized to the network's working resolution, divided by the focal length; the network
gives i_from_j with a translation in units of t_scale x the median scene depth of camera i.

Scale (`scale`), honestly: flow alone cannot tell metric scale.
  "net" (default): the network's translation magnitude (median-depth units, learned on synthetic scenes) is used as
         is; the chain's scale is then consistent only as far as the median depth stays similar along the sequence.
  "first_pair": one global factor so that the first consecutive step has the length of the reference one (needs
         the reference poses of images 0 and 1, i.e. two known poses, not one).
  "unit": every relative translation is scaled to length 1 (what a direction-only model gives).
  "chain": the network's rotation and translation direction, with lengths from triangulating the flow and linking
         the views' depths (methods.flow.chain.depth_consistent_scale), as flow-essential does.
The first camera is anchored at its reference pose (`anchor=reference`, the seed's "one known pose") or the identity.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import make_pose, project_rotation
from harness.core.method import MethodResult, StageTimer
from methods.flow.dense import resize_flow
from methods.flow.chain import CHAIN_DEFAULTS, PairEstimate, depth_consistent_scale, run_flow_chain

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "default.pt"


def predict_relative_poses(model, t_scale: float, flows: list[np.ndarray], Ks: list[np.ndarray],
                           device: str = "cpu", batch: int = 64) -> np.ndarray:
    """i_from_j (E, 4, 4) for flows i -> j (H, W, 2) [px] with camera-i intrinsics Ks (3, 3) of the flow's image.

    Rotation: the network's matrix projected to SO(3) (SVD); translation: network output x t_scale, in median-depth
    units of camera i.
    """
    import torch

    from methods.transnet.data import flow_normalised, work_intrinsics

    work_wh = (int(model.config["work_w"]), int(model.config["work_h"]))
    out_poses = []
    with torch.no_grad():
        for s in range(0, len(flows), batch):
            fl, kk = [], []
            for flow, K in zip(flows[s:s + batch], Ks[s:s + batch]):
                h, w = flow.shape[:2]
                Kw = work_intrinsics(K, (w, h), work_wh)
                fl.append(flow_normalised(resize_flow(flow, work_wh), Kw))
                kk.append(Kw)
            out = model(torch.from_numpy(np.stack(fl).astype(np.float32)).to(device),
                        torch.from_numpy(np.stack(kk).astype(np.float32)).to(device))
            R = project_rotation(out["R"].double().cpu().numpy())
            t = out["t"].double().cpu().numpy() * t_scale
            out_poses.append(make_pose(R, t))
    return np.concatenate(out_poses) if out_poses else np.zeros((0, 4, 4))


class TransNet:
    name = "transnet"
    description = "TransformationNet (seed 000): relative poses from dense flow by a small ResNet; chained or pose graph"
    presets = {
        "default": {
            **CHAIN_DEFAULTS,
            "checkpoint": "",  # path to a transnet.pt from `harness train transnet`; "" = the shipped default.pt
            "scale": "net",  # "net" | "first_pair" | "unit" | "chain" (see the module docstring)
            # torch CPU threads during inference (restored afterwards): the net is tiny, and on a loaded machine
            # two OpenMP threads made it 40x slower (82 vs 1.9 ms per pair) than one
            "torch_threads": 1,
        },
        "graph": {"chain": "graph"},
        "test": {"chain": "graph", "flow_max_side": 128, "flow_epe": False},  # reduced run for tests
    }

    def __init__(self, config: dict, device: str, seed: int) -> None:
        self.config = {**self.presets["default"], **config}
        self.device = device
        self.seed = seed
        if self.config["scale"] not in ("net", "first_pair", "unit", "chain"):
            raise HarnessError(f"scale: '{self.config['scale']}' is not one of net, first_pair, unit, chain")
        path = Path(self.config["checkpoint"]) if self.config["checkpoint"] else DEFAULT_CHECKPOINT
        if not path.is_file():
            raise HarnessError(f"{path}: transnet checkpoint not found (train one: harness train transnet)")
        self.checkpoint_path = path

    def run(self, scene, recorder) -> MethodResult:
        import torch

        from methods.transnet.train import load_checkpoint

        cfg = self.config
        timer = StageTimer()
        torch.manual_seed(self.seed)
        with timer("load_model"):
            model, ckpt = load_checkpoint(self.checkpoint_path, self.device)
            # one warm-up forward (allocator, kernel selection) so `net_ms_per_pair` measures the steady state
            h, w = int(model.config["work_h"]), int(model.config["work_w"])
            predict_relative_poses(model, 1.0, [np.zeros((h, w, 2), np.float32)], [scene.K[0]], self.device)
        t_scale = float(ckpt["train_config"]["t_scale"])
        direction_only = ckpt["train_config"].get("trans_loss") == "direction"
        per_pair = {}

        def estimate(pairs, flows) -> PairEstimate:
            import time

            t0, c0 = time.perf_counter(), time.process_time()
            rel = predict_relative_poses(model, t_scale, flows, [scene.K[i] for i, _ in pairs], self.device)
            per_pair["ms"] = 1000.0 * (time.perf_counter() - t0) / max(1, len(pairs))
            # CPU time of this process (all its threads): less inflated than wall time on a shared machine
            per_pair["cpu_ms"] = 1000.0 * (time.process_time() - c0) / max(1, len(pairs))
            t = rel[:, :3, 3]
            norms = np.linalg.norm(t, axis=1, keepdims=True)
            scale_mode = "unit" if (direction_only and cfg["scale"] == "net") else cfg["scale"]
            if scale_mode == "unit":
                rel[:, :3, 3] = t / np.maximum(norms, 1e-12)
            elif scale_mode == "first_pair":
                if scene.world_from_cam is None:
                    raise HarnessError(f"{scene.name}: scale=first_pair needs reference poses of images 0 and 1")
                first = next(e for e, (i, j) in enumerate(pairs) if (i, j) == (0, 1))
                ref_len = np.linalg.norm(scene.world_from_cam[1, :3, 3] - scene.world_from_cam[0, :3, 3])
                rel[:, :3, 3] *= ref_len / max(float(norms[first, 0]), 1e-12)
            stats = {}
            if scale_mode == "chain":
                rel, stats = depth_consistent_scale(pairs, flows, rel, scene.K)
            return PairEstimate(rel, np.ones(len(pairs)), stats)

        threads_before = torch.get_num_threads()
        if int(cfg["torch_threads"]) > 0 and self.device == "cpu":
            torch.set_num_threads(int(cfg["torch_threads"]))
        try:
            result = run_flow_chain(scene, recorder, cfg, estimate, timer)
        finally:
            torch.set_num_threads(threads_before)
        result.stats["net_ms_per_pair"] = per_pair.get("ms", float("nan"))
        result.stats["net_cpu_ms_per_pair"] = per_pair.get("cpu_ms", float("nan"))
        result.stats["checkpoint"] = str(self.checkpoint_path)
        return result
