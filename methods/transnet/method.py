"""`transnet` method: TransformationNet relative poses from dense flow, chained or by pose graph.

Per pair (i, j) (consecutive ones for chain=sequential, all within `window` for chain=graph, the default): flow
i -> j at the flow resolution (methods.flow.dense), resized to the network's working resolution, divided by the focal
length; the network gives i_from_j with a translation in units of t_scale x the median scene depth of camera i.

Scale (`scale`), honestly: flow alone cannot tell metric scale.
  "net" (default): the network's translation magnitude (median-depth units, learned on synthetic scenes) is used as
         is; the chain's scale is then consistent only as far as the median depth stays similar along the sequence.
  "first_pair": one global factor so that the first consecutive step has the length of the reference one (reads
         the reference baseline between images 0 and 1, i.e. two known poses, not one; declared as "baseline");
         exact with chain=sequential, the graph then blends that step with the other edges.
  "unit": every relative translation is scaled to length 1 (what a direction-only model gives).
  "chain": the network's rotation and translation direction, with lengths from triangulating the flow and linking
         the views' depths (methods.flow.chain.depth_consistent_scale), as flow-essential does.
The first camera is anchored at the identity (default) or at its reference pose (`anchor=reference`, the seed's
"one known pose"; declared as "first_pose"); the metrics align with Sim(3), so the anchor does not change them.

Graph edges (chain=graph) are checked by the two-view epipolar support on the flow
(methods.flow.twoview.EpipolarSupportCheck): each non-consecutive pair's flow gets its own essential-matrix RANSAC
fit, and the pair is dropped when fewer than `min_support` of its correspondences lie near that fit's epipolar
lines. The network's pose is not what is checked: the check catches flows that failed (periodic texture, motion too
large for DIS), which the network cannot see, and it is what keeps transnet's graph good (methods/transnet/README.md).
With a checkpoint that predicts its own uncertainty (model.py `uncertainty`), the graph weights every edge by the
predicted variances, inflated by low support, and gates edges that disagree with the chain beyond them
(`edge_weights`, `gate`; methods/flow/chain.py); the support is then also computed for consecutive pairs' weights.

Adaptation (`adapt`, on by default; `--preset pretrained` or `--set adapt=false` turns it off): before predicting, a
copy of the network is fine-tuned on the run's own pairs with an epipolar-consistency loss on their flows
(methods/transnet/adapt.py); it reads no reference. With chain=graph it adapts on the pairs the graph keeps
(consecutive ones and those passing the edge check), then predicts them all. The stats record whether it ran
("adapt") and the epipolar residual before and after.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import make_pose, project_rotation
from harness.core.method import Method, MethodResult, StageTimer
from harness.core.options import option
from harness.core.probe import NullProbe
from harness.core.recorder import NullRecorder
from methods.flow.chain import (CHAIN_CHOICES, CHAIN_HELP, ChainOptions, PairEstimate, chain_reference_needs,
                                depth_consistent_scale, run_flow_chain)
from methods.flow.dense import resize_flow
from methods.flow.twoview import EpipolarSupportCheck

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "default.pt"


def network_inputs(model, flows: list[np.ndarray], Ks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The network's inputs for flows i -> j (H, W, 2) [px] with camera-i intrinsics Ks (3, 3) of the flow's image:
    flow / focal at the working resolution (E, 2, h, w) float32 and the working intrinsics (E, 3, 3) float32."""
    from methods.transnet.data import flow_normalised, work_intrinsics

    work_wh = (int(model.config["work_w"]), int(model.config["work_h"]))
    fl, kk = [], []
    for flow, K in zip(flows, Ks):
        h, w = flow.shape[:2]
        Kw = work_intrinsics(K, (w, h), work_wh)
        fl.append(flow_normalised(resize_flow(flow, work_wh), Kw))
        kk.append(Kw)
    if not fl:
        return np.zeros((0, 2, work_wh[1], work_wh[0]), np.float32), np.zeros((0, 3, 3), np.float32)
    return np.stack(fl).astype(np.float32), np.stack(kk).astype(np.float32)


def predict_from_inputs(model, inputs_work: np.ndarray, K_work: np.ndarray, t_scale: float, device: str = "cpu",
                        batch: int = 64) -> tuple[np.ndarray, np.ndarray | None]:
    """(i_from_j (E, 4, 4), log_var (E, 2) or None) from `network_inputs`.

    Rotation: the network's matrix projected to SO(3) (SVD); translation: network output x t_scale, in median-depth
    units of camera i. log_var: the uncertainty head's log expected squared rotation / translation-direction error
    [rad^2], None for a checkpoint without it.
    """
    import torch

    poses, log_vars = [], []
    with torch.no_grad():
        for s in range(0, len(inputs_work), batch):
            out = model(torch.from_numpy(inputs_work[s:s + batch]).to(device),
                        torch.from_numpy(K_work[s:s + batch]).to(device))
            R = project_rotation(out["R"].double().cpu().numpy())
            t = out["t"].double().cpu().numpy() * t_scale
            poses.append(make_pose(R, t))
            if "log_var" in out:
                log_vars.append(out["log_var"].double().cpu().numpy())
    if not poses:
        return np.zeros((0, 4, 4)), None
    return np.concatenate(poses), (np.concatenate(log_vars) if log_vars else None)


def predict_relative_poses(model, t_scale: float, flows: list[np.ndarray], Ks: list[np.ndarray],
                           device: str = "cpu", batch: int = 64) -> np.ndarray:
    """i_from_j (E, 4, 4) for flows i -> j (H, W, 2) [px] with camera-i intrinsics Ks (3, 3) of the flow's image
    (`network_inputs`, then `predict_from_inputs`)."""
    inp, kw = network_inputs(model, flows, Ks)
    return predict_from_inputs(model, inp, kw, t_scale, device, batch)[0]


@dataclass(frozen=True)
class TransNetOptions(ChainOptions):
    """transnet's options: the chain's, and the network's."""

    # transnet's defaults are its best measured configuration (methods/transnet/README.md): the pose graph, with the
    # network adapted to the scene first; `--preset seed` is the seed's pipeline (the pre-trained network, chained)
    chain: str = option("graph", CHAIN_HELP, choices=CHAIN_CHOICES)
    checkpoint: str = option("", "path to a transnet.pt from `harness train transnet`; empty: the shipped default.pt")
    scale: str = option("net", "translation lengths: net, first_pair (reads the reference baseline), unit or chain "
                        "(see the module docstring)", choices=("net", "first_pair", "unit", "chain"))
    # the net is tiny, and on a loaded machine two OpenMP threads made it 40x slower (82 vs 1.9 ms per pair) than one
    torch_threads: int = option(1, "torch CPU threads during inference, restored afterwards (0: leave torch's)",
                                minimum=0)
    adapt: bool = option(True, "adapt the network to the scene first: fine-tune a copy on the scene's own flows with "
                         "an epipolar-consistency loss, no reference needed (methods/transnet/adapt.py)")
    adapt_steps: int = option(60, "adapt: Adam steps on all the run's pairs at once", minimum=1)
    adapt_prior: float = option(0.05, "adapt: weight of the pull towards the unadapted prediction (holds the "
                                "translation length, which the epipolar loss cannot see)", minimum=0.0)


class TransNet(Method):
    name = "transnet"
    description = "TransformationNet (seed 000): relative poses from dense flow by a small ResNet; chained or pose graph"
    Options = TransNetOptions
    presets = {
        "default": {},  # graph, adapted
        "pretrained": {"adapt": False},  # graph of the pre-trained network's predictions as they are
        "seed": {"chain": "sequential", "adapt": False},  # the seed's pipeline: the pre-trained network, chained
        "test": {"chain": "graph", "adapt": False, "flow_max_side": 128, "flow_epe": False},  # reduced run for tests
    }
    min_images = 2
    # The graph's edge check: two-view epipolar support on each pair's flow (see the module docstring).
    edge_check = EpipolarSupportCheck()

    def __init__(self, options: TransNetOptions, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(options, device, seed)
        path = Path(options.checkpoint) if options.checkpoint else DEFAULT_CHECKPOINT
        if not path.is_file():
            raise HarnessError(f"{path}: transnet checkpoint not found (train one: harness train transnet)")
        self.checkpoint_path = path

    @classmethod
    def reference_needs(cls, options: TransNetOptions) -> frozenset[str]:
        needs = set(chain_reference_needs(options))
        if options.scale == "first_pair":
            needs.add("baseline")
        return frozenset(needs)

    def run(self, inputs, recorder=None, probe=None) -> MethodResult:
        import torch

        from methods.transnet.train import load_checkpoint

        recorder = recorder or NullRecorder(self.name)
        probe = probe or NullProbe()
        opts = self.options
        timer = StageTimer()
        torch.manual_seed(self.seed)
        with timer("load_model"):
            model, ckpt = load_checkpoint(self.checkpoint_path, self.device)
            # one warm-up forward (allocator, kernel selection) so `net_ms_per_pair` measures the steady state
            h, w = int(model.config["work_h"]), int(model.config["work_w"])
            predict_relative_poses(model, 1.0, [np.zeros((h, w, 2), np.float32)], [inputs.K[0]], self.device)
        t_scale = float(ckpt["train_config"]["t_scale"])
        direction_only = ckpt["train_config"].get("trans_loss") == "direction"
        per_pair = {}
        adapt_stats: dict = {"adapt": bool(opts.adapt)}

        def estimate(pairs, flows) -> PairEstimate:
            inp, kw = network_inputs(model, flows, [inputs.K[i] for i, _ in pairs])
            net = model
            if opts.adapt:
                from methods.transnet.adapt import adapt_to_scene

                with timer("adapt"):
                    use = np.ones(len(pairs), bool)
                    if opts.chain == "graph" and opts.min_support > 0:
                        # adapt only on the pairs the graph will keep: consecutive ones and those whose flow passes
                        # the edge check (a failed flow has an epipolar geometry too, a wrong one, and the shared
                        # weights would learn it; measured on fountain-P11, methods/transnet/README.md)
                        support = np.asarray(self.edge_check(pairs, flows, inputs.K, None), np.float64)
                        use = np.array([j == i + 1 for i, j in pairs]) | (support >= opts.min_support)
                    sel = np.flatnonzero(use)
                    res = adapt_to_scene(model, inp[sel], kw[sel], [flows[e] for e in sel],
                                         np.stack([inputs.K[pairs[e][0]] for e in sel]),
                                         np.stack([inputs.K[pairs[e][1]] for e in sel]),
                                         {"steps": opts.adapt_steps, "prior_weight": opts.adapt_prior}, self.device)
                    adapt_stats["adapt_pairs"] = int(len(sel))
                net = res.model
                adapt_stats.update({"adapt_steps": res.steps, "adapt_loss_before": res.loss_before,
                                    "adapt_loss_after": res.loss_after,
                                    "adapt_epipolar_px_before": res.epipolar_px_before,
                                    "adapt_epipolar_px_after": res.epipolar_px_after})
            t0, c0 = time.perf_counter(), time.process_time()
            rel, log_var = predict_from_inputs(net, inp, kw, t_scale, self.device)
            per_pair["ms"] = 1000.0 * (time.perf_counter() - t0) / max(1, len(pairs))
            # CPU time of this process (all its threads): less inflated than wall time on a shared machine
            per_pair["cpu_ms"] = 1000.0 * (time.process_time() - c0) / max(1, len(pairs))
            t = rel[:, :3, 3]
            norms = np.linalg.norm(t, axis=1, keepdims=True)
            scale_mode = "unit" if (direction_only and opts.scale == "net") else opts.scale
            if scale_mode == "unit":
                rel[:, :3, 3] = t / np.maximum(norms, 1e-12)
            elif scale_mode == "first_pair":
                first = next(e for e, (i, j) in enumerate(pairs) if (i, j) == (0, 1))
                rel[:, :3, 3] *= inputs.reference.baseline() / max(float(norms[first, 0]), 1e-12)
            stats = dict(adapt_stats)
            if log_var is not None:
                stats["pred_rot_sigma_deg_median"] = float(np.degrees(np.sqrt(np.exp(np.median(log_var[:, 0])))))
                stats["pred_tdir_sigma_deg_median"] = float(np.degrees(np.sqrt(np.exp(np.median(log_var[:, 1])))))
            if scale_mode == "chain":
                rel, scale_stats = depth_consistent_scale(pairs, flows, rel, inputs.K)
                stats.update(scale_stats)
            return PairEstimate(rel, np.ones(len(pairs)), stats, log_var=log_var)

        threads_before = torch.get_num_threads()
        if opts.torch_threads > 0 and self.device == "cpu":
            torch.set_num_threads(opts.torch_threads)
        try:
            result = run_flow_chain(inputs, recorder, probe, opts, estimate, timer, edge_check=self.edge_check)
        finally:
            torch.set_num_threads(threads_before)
        result.stats["net_ms_per_pair"] = per_pair.get("ms", float("nan"))
        result.stats["net_cpu_ms_per_pair"] = per_pair.get("cpu_ms", float("nan"))
        result.stats["checkpoint"] = str(self.checkpoint_path)
        return result
