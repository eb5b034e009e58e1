"""Tests for methods/transnet (network, data augmentation, training, checkpoint, method) and methods/flow/chain."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from harness.app.evaluation import RunProbe  # noqa: E402
from harness.app.registry import load_scene  # noqa: E402
from harness.core.geometry import invert_pose, is_rotation, make_pose, so3_exp  # noqa: E402
from harness.core.method import StageTimer, run_on_scene  # noqa: E402
from harness.core.metrics import evaluate_poses  # noqa: E402
from harness.core.options import resolve_options  # noqa: E402
from harness.core.probe import NullProbe  # noqa: E402
from harness.core.recorder import NullRecorder  # noqa: E402
from methods.flow.chain import ChainOptions, PairEstimate, run_flow_chain  # noqa: E402
from methods.flow.posegraph import window_edges  # noqa: E402
from methods.transnet.data import augment, flow_normalised  # noqa: E402
from methods.transnet.model import TransformationNet, count_parameters  # noqa: E402


def _probe_for(scene) -> RunProbe:
    """The runner's probe on `scene`'s reference (evaluation stats come from its summary)."""
    _, reference = scene.split()
    return RunProbe(reference, scene.K, [scene.image_size(k) for k in range(scene.n_images)], NullRecorder())


def _chain_options(**values) -> ChainOptions:
    """Checked chain options (the dataclass defaults with `values`), for run_flow_chain with a test estimator."""
    return resolve_options(ChainOptions, {"default": {}}, "default", values)


@pytest.fixture(scope="module")
def tiny_scene():
    return load_scene("synthetic-forward", options={"n_views": 5, "seed": 7, "width": 96, "height": 72,
                                                    "supersample": 1, "n_points": 0})


@pytest.mark.parametrize("rot_repr", ["matrix", "6d"])
def test_model_shapes_and_ranges(rot_repr):
    model = TransformationNet({"rot_repr": rot_repr, "width": 8}).eval()
    flow = torch.randn(3, 2, 48, 64) * 0.02
    K = torch.tensor([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]]).repeat(3, 1, 1)
    out = model(flow, K)
    assert out["t"].shape == (3, 3) and out["R"].shape == (3, 3, 3)
    assert out["residual"].shape == flow.shape
    assert out["t"].abs().max() < 1.0  # tanh output
    if rot_repr == "6d":
        assert is_rotation(out["R"].detach().double().numpy(), atol=1e-5)
    else:  # initialised at (tanh(2/T) x) identity: the projection is exactly the identity
        from harness.core.geometry import project_rotation

        assert np.allclose(project_rotation(out["R"].detach().double().numpy()), np.eye(3), atol=1e-5)


def test_default_network_is_small():
    model = TransformationNet()
    assert count_parameters(model) * 2 < 1_000_000  # float16 checkpoint well under 2 MB


def _plane_flow(K, w, h, i_from_j, depth=4.0):
    """Exact flow i -> j of a fronto-parallel plane at z = depth in camera i."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    P = rays * depth
    j_from_i = invert_pose(i_from_j)
    Pj = P @ j_from_i[:3, :3].T + j_from_i[:3, 3]
    uv = Pj @ K.T
    uv = uv[..., :2] / uv[..., 2:]
    return (uv - np.stack([xs, ys], -1)).astype(np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_augmentation_keeps_flow_and_label_consistent(seed):
    """Augmented flow must be the exact flow of the augmented label (plane scene, so the flow is known)."""
    w, h = 64, 48
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    rel = make_pose(so3_exp(np.array([0.01, -0.02, 0.015])), np.array([0.1, -0.05, 0.2]))
    flow = _plane_flow(K, w, h, rel)
    cfg = {"aug_prob": 1.0, "aug_roll_deg": 5.0, "aug_shift_frac": 0.05, "aug_pure_prob": 0.0,
           "aug_mirror_prob": 0.5}
    rng = np.random.default_rng(seed)
    f2, K2, rel2 = augment(flow, K, rel, rng, cfg)
    assert not np.allclose(rel2, rel)
    expected = _plane_flow(K2, w, h, rel2)
    assert np.abs(f2 - expected).max() < 1e-3
    pure = augment(flow, K, rel, np.random.default_rng(seed), {**cfg, "aug_pure_prob": 1.0})
    assert np.allclose(pure[2][:3, 3], 0) and np.abs(pure[0] - _plane_flow(pure[1], w, h, pure[2])).max() < 1e-3


def test_flow_normalised_divides_by_focal():
    flow = np.ones((4, 5, 2), np.float32)
    K = np.array([[2.0, 0, 2], [0, 4.0, 1.5], [0, 0, 1]])
    out = flow_normalised(flow, K)
    assert out.shape == (2, 4, 5) and np.allclose(out[0], 0.5) and np.allclose(out[1], 0.25)


def test_train_checkpoint_round_trip(tmp_path):
    from methods.transnet.train import TRAIN_PRESETS, load_checkpoint, main

    path = main(dict(TRAIN_PRESETS["tiny"]), tmp_path, "cpu", 0, NullRecorder("transnet"))
    assert path.is_file() and path.with_suffix(".json").is_file()
    model, ckpt = load_checkpoint(path)
    assert ckpt["model_config"]["width"] == TRAIN_PRESETS["tiny"]["width"]
    assert ckpt["train_config"]["steps"] == TRAIN_PRESETS["tiny"]["steps"]
    assert ckpt["provenance"]["train_scenes"][0]["dataset"] == "synthetic-forward"
    assert ckpt["history"] and "val" in ckpt["history"][-1]
    # the photographic scenes, their texture sources (file hash, licence) and the photo validation are recorded
    assert any(s["dataset"] == "photo-planes" for s in ckpt["provenance"]["train_scenes"])
    assert all(len(t["sha256"]) == 64 for t in ckpt["provenance"]["photo_textures"])
    assert "val_photo" in ckpt["history"][-1] and ckpt["model_config"]["uncertainty"]
    model2, _ = load_checkpoint(path)
    x = torch.randn(2, 2, 48, 64) * 0.02
    K = torch.tensor([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]]).repeat(2, 1, 1)
    with torch.no_grad():
        assert torch.equal(model(x, K)["R"], model2(x, K)["R"])


@pytest.mark.parametrize("chain", ["sequential", "graph"])
def test_transnet_method_reduced_run(tiny_scene, chain):
    from methods.transnet.method import DEFAULT_CHECKPOINT, TransNet

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped default checkpoint")
    method = TransNet.create(chain=chain, window=2, flow_max_side=96, anchor="reference")
    probe = _probe_for(tiny_scene)
    result = run_on_scene(method, tiny_scene, probe=probe)
    assert result.world_from_cam.shape == (5, 4, 4) and result.registered.all()
    assert np.allclose(result.world_from_cam[0], tiny_scene.world_from_cam[0])  # anchored at the known pose
    assert is_rotation(result.world_from_cam[:, :3, :3], atol=1e-6)
    evaluation = probe.summary()
    for key in ("pair_rot_err_deg_mean", "pair_tdir_err_deg_mean", "flow_epe_mean_px"):
        assert np.isfinite(evaluation[key]), key
    assert np.isfinite(result.stats["net_ms_per_pair"])
    assert {"flow", "pose", "chain"} <= set(result.time_s)


def test_flow_essential_reduced_run(tiny_scene):
    from methods.flow.essential import FlowEssential

    method = FlowEssential.create(chain="graph", window=2, flow_max_side=96, min_inliers=15)
    probe = _probe_for(tiny_scene)
    result = run_on_scene(method, tiny_scene, probe=probe)
    assert result.registered.all()
    evaluation = probe.summary()
    assert evaluation["pair_rot_err_deg_median"] < 2.0  # exact synthetic scene, 96x72: RANSAC on flow is accurate
    assert evaluation["pair_tdir_err_deg_median"] < 20.0


def test_chain_graph_beats_sequential_with_known_noise(tiny_scene):
    """run_flow_chain with an estimator = reference relative poses + independent noise: the graph drifts less."""
    scene = load_scene("synthetic-forward", options={"n_views": 16, "seed": 3, "width": 32, "height": 24,
                                                     "supersample": 1, "n_points": 0})
    inputs, _ = scene.split()
    ratios = []
    for seed in range(6):
        rng = np.random.default_rng(seed)

        def estimate(pairs, flows):
            rel = []
            for i, j in pairs:
                ref = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j]
                step = np.linalg.norm(ref[:3, 3])
                rel.append(make_pose(ref[:3, :3] @ so3_exp(rng.normal(0, np.deg2rad(0.5), 3)),
                                     ref[:3, 3] + rng.normal(0, 0.3 * step / (j - i), 3)))
            return PairEstimate(np.stack(rel), np.ones(len(pairs)))

        ate = {}
        for chain in ("sequential", "graph"):
            options = _chain_options(chain=chain, window=4, flow_epe=False, flow_max_side=32,
                                     min_support=0.0)  # the flows of this 32x24 scene are not what is tested
            res = run_flow_chain(inputs, NullRecorder("t"), NullProbe(), options, estimate, StageTimer())
            ate[chain] = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)["ate_rmse"]
        ratios.append(ate["graph"] / ate["sequential"])
    assert np.mean(ratios) < 0.6, ratios


def test_seed_metrics_known_values():
    from methods.transnet.seed_metrics import (fit_translation_scale, seed_losses, seed_normalised_poses,
                                               seed_pair_targets)

    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[:, :3, 3] = [[0, 0, 0], [2, 0, 0], [4, 0, 0]]
    norm = seed_normalised_poses(poses)
    assert np.allclose(norm[:, :3, 3], [[-1, 0, 0], [0, 0, 0], [1, 0, 0]])  # centred, inside the unit sphere
    ref = seed_pair_targets(norm, np.array([(0, 1), (1, 2)]))
    assert np.allclose(ref[:, :3, 3], [[1, 0, 0], [1, 0, 0]])
    pred = ref.copy()
    pred[:, :3, 3] *= 0.5
    pred[0, :3, :3] = so3_exp(np.array([0.0, 0.0, 0.1]))
    losses = seed_losses(pred, ref)
    assert losses["translation_mse"] == pytest.approx(0.25 / 3)
    # ||Rz(0.1) - I||_F^2 = 8 sin^2(0.05) over 9 entries, for one of the two pairs
    assert losses["rotation_mse"] == pytest.approx(8 * np.sin(0.05) ** 2 / 18)
    assert fit_translation_scale(pred[:, :3, 3], ref[:, :3, 3]) == pytest.approx(2.0)


def test_loop_candidates_find_the_closure_of_a_cyclic_sequence():
    """Views that are circular shifts of one texture (a 360-degree pan): the last view looks like the first, so
    the closing pair is a candidate; every candidate lies beyond the window and is a near neighbour on the circle."""
    from methods.flow.chain import loop_candidates, thumbnail_similarity

    rng = np.random.default_rng(0)
    n, shift = 16, 6
    # wrap-around blur: the texture is periodic, so view n-1 continues into view 0 seamlessly
    noise = rng.uniform(0, 255, (48, n * shift)).astype(np.float32)
    texture = cv2.GaussianBlur(np.tile(noise, 3), (0, 0), 8)[:, n * shift: 2 * n * shift]
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    images = [np.repeat(np.roll(texture, -shift * k, axis=1)[:, :64, None], 3, 2) for k in range(n)]
    sim = thumbnail_similarity(images)
    assert np.allclose(np.diag(sim), 1.0)
    cand = loop_candidates(sim, window=2, per_image=1)
    assert (0, n - 1) in {tuple(p) for p in cand.tolist()}
    assert (cand[:, 1] - cand[:, 0] > 2).all()
    cyclic = np.minimum(cand[:, 1] - cand[:, 0], n - (cand[:, 1] - cand[:, 0]))
    assert (cyclic <= 2).all(), cand.tolist()
    assert loop_candidates(sim, window=2, per_image=0).shape == (0, 2)


def test_loop_edges_shrink_the_drift_of_a_closed_orbit():
    """run_flow_chain on a closed synthetic orbit with reference relative poses + independent noise: the loop-closure
    candidates include the pair that closes the circle, and with them the graph's ATE is lower than with the window
    alone (mean ratio over 6 noise draws)."""
    scene = load_scene("synthetic-orbit", options={"n_views": 16, "seed": 3, "width": 48, "height": 36,
                                                   "supersample": 1, "n_points": 0})
    inputs, _ = scene.split()
    ratios = []
    for draw in range(6):
        seen: list[set] = []
        ate = {}
        for loops in (0, 2):
            rng = np.random.default_rng(draw)

            def estimate(pairs, flows):
                seen.append(set(pairs))
                rel = []
                for i, j in pairs:
                    ref = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j]
                    rel.append(make_pose(ref[:3, :3] @ so3_exp(rng.normal(0, np.deg2rad(1.5), 3)),
                                         ref[:3, 3] + rng.normal(0, 0.05 * np.linalg.norm(ref[:3, 3]), 3)))
                return PairEstimate(np.stack(rel), np.ones(len(pairs)))

            options = _chain_options(chain="graph", window=2, loops=loops, flow_epe=False, flow_max_side=48,
                                     min_support=0.0)  # the estimator is not the flow's: no support check
            res = run_flow_chain(inputs, NullRecorder("t"), NullProbe(), options, estimate, StageTimer())
            ate[loops] = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)["ate_rmse"]
            n_window = len(window_edges(16, 2))
            assert res.stats["n_loop_candidates"] == len(seen[-1]) - n_window
        assert (0, 15) in seen[1] and res.stats["n_loop_candidates"] > 0
        ratios.append(ate[2] / ate[0])
    print("ATE with loops / without, per draw:", np.round(ratios, 3).tolist())
    assert np.mean(ratios) < 0.85, ratios  # measured mean 0.73 (without loop edges it is 1 by construction)


def test_flow_methods_declare_their_reference_needs():
    """Default presets read no reference; anchor=reference declares the first pose, scale=first_pair the baseline;
    string options outside their choices are refused before anything runs."""
    from harness.core.errors import HarnessError
    from methods.flow.essential import FlowEssential
    from methods.transnet.method import TransNet

    for cls in (TransNet, FlowEssential):
        for preset in cls.presets:
            assert cls.reference_needs(cls.resolve(preset)) == frozenset(), (cls.name, preset)
        assert cls.reference_needs(cls.resolve("default", {"anchor": "reference"})) == {"first_pose"}
        with pytest.raises(HarnessError, match="chain"):
            cls.resolve("default", {"chain": "loop"})
    assert TransNet.reference_needs(TransNet.resolve("default", {"scale": "first_pair"})) == {"baseline"}
    with pytest.raises(HarnessError, match="scale"):
        TransNet.resolve("default", {"scale": "metric"})
    with pytest.raises(HarnessError, match="robust"):
        FlowEssential.resolve("default", {"robust": "lmeds"})
    # adaptation reads no reference; flow-essential predicts no uncertainty, so it cannot be asked to weight by it
    assert TransNet.reference_needs(TransNet.resolve("default", {"adapt": True, "chain": "graph"})) == frozenset()
    with pytest.raises(HarnessError, match="edge_weights"):
        FlowEssential.resolve("default", {"edge_weights": "uncertainty"})


def test_transnet_reads_only_the_declared_reference(tiny_scene):
    """anchor=reference without the declaration raises before any flow is computed; scale=first_pair, declared,
    gives the first step the reference baseline."""
    from harness.core.scene import ReferenceNotDeclared
    from methods.transnet.method import DEFAULT_CHECKPOINT, TransNet

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped default checkpoint")
    inputs, _ = tiny_scene.split()  # nothing declared
    with pytest.raises(ReferenceNotDeclared):
        TransNet.create(anchor="reference", flow_max_side=96).run(inputs, NullRecorder("transnet"), NullProbe())
    # the chain keeps that first step exactly (the graph blends it with the other edges)
    result = run_on_scene(TransNet.create(scale="first_pair", chain="sequential", flow_max_side=96), tiny_scene)
    ref = tiny_scene.world_from_cam
    step = np.linalg.norm(result.world_from_cam[1, :3, 3] - result.world_from_cam[0, :3, 3])
    assert step == pytest.approx(np.linalg.norm(ref[1, :3, 3] - ref[0, :3, 3]), rel=1e-9)


def test_transnet_graph_edges_are_checked_by_the_injected_check(tiny_scene):
    """transnet's graph edge check is the two-view epipolar support (an EpipolarSupportCheck it hands the chain);
    whatever check the method holds is the one the chain calls, on every pair, and its verdict drops pairs."""
    from methods.flow.twoview import EpipolarSupportCheck
    from methods.transnet.method import DEFAULT_CHECKPOINT, TransNet

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped default checkpoint")
    assert isinstance(TransNet.edge_check, EpipolarSupportCheck)
    calls = []

    def reject_all(pairs, flows, K, estimate):
        calls.append(list(pairs))
        assert len(flows) == len(pairs) and len(estimate.i_from_j) == len(pairs)
        return np.zeros(len(pairs))

    method = TransNet.create("test", window=2, loops=0, flow_max_side=96)
    method.edge_check = reject_all
    result = run_on_scene(method, tiny_scene)
    assert calls == [[tuple(p) for p in window_edges(5, 2).tolist()]]
    n_non_consecutive = sum(j - i > 1 for i, j in calls[0])
    assert result.stats["n_pairs_dropped_support"] == n_non_consecutive > 0
    assert result.registered.all()  # consecutive pairs are never dropped


# --- photographic training scenes, degradations, uncertainty, adaptation, uncertainty-weighted graph -------------


def test_photo_scene_is_exact_and_deterministic():
    """A photographic-planes scene: same seed same arrays, another seed other ones; its images agree with its exact
    poses and depth (image j sampled through the ground-truth flow reproduces image i where the flow is valid)."""
    from datasets.synthetic import gt_flow
    from methods.transnet import photo

    a = photo.load(seed=3, n_views=3, width=96, degrade=False)
    b = photo.load(seed=3, n_views=3, width=96, degrade=False)
    c = photo.load(seed=4, n_views=3, width=96, degrade=False)
    assert np.array_equal(np.stack(a.images), np.stack(b.images)) and np.array_equal(a.world_from_cam, b.world_from_cam)
    assert not np.array_equal(a.world_from_cam, c.world_from_cam)
    assert a.provenance.pose_quality == "exact" and np.isfinite(a.depth).all()
    assert is_rotation(a.world_from_cam[:, :3, :3])
    flow, valid = gt_flow(a, 0, 1)
    h, w = a.images[0].shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    warped = cv2.remap(a.images[1].astype(np.float32), xs + flow[..., 0], ys + flow[..., 1], cv2.INTER_LINEAR)
    interior = valid & cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    err = np.abs(warped - a.images[0].astype(np.float32)).mean(-1)[interior]
    assert interior.mean() > 0.4 and np.median(err) < 6.0, (interior.mean(), np.median(err))


def test_photo_texture_splits_are_disjoint_and_licensed():
    from methods.transnet import photo

    train, test = photo.TextureBank.load("train"), photo.TextureBank.load("test")
    for tr, te, src in zip(train.images, test.images, photo.TEXTURE_SOURCES):
        assert tr.shape[0] == te.shape[0] and tr.shape[1] > te.shape[1] > 0, src
    assert all(p["licence"] and len(p["sha256"]) == 64 for p in train.provenance)
    with pytest.raises(Exception, match="split"):
        photo.TextureBank.load("val")


def test_photo_motion_is_rotation_dominated_like_llff():
    """The hand-held motion: a few degrees of rotation and a few percent of the depth per step (fern: ~3 degrees,
    ~0.07), so most of the flow comes from the rotation."""
    from methods.transnet import photo

    stats = [photo.relative_motion_stats(photo.load(seed=s, n_views=4, width=64, motion="handheld", degrade=False))
             for s in range(3)]
    for st in stats:
        assert 0.3 < st["rot_deg_median"] < 10.0 and 0.005 < st["step_over_depth_median"] < 0.15, st


def test_degrade_views_is_deterministic_and_changes_the_images(tiny_scene):
    from methods.transnet.photo import degrade_views

    images = tiny_scene.images[:2]
    a = degrade_views(images, np.random.default_rng(0))
    b = degrade_views(images, np.random.default_rng(0))
    c = degrade_views(images, np.random.default_rng(1))
    assert all(x.shape == y.shape and x.dtype == np.uint8 for x, y in zip(a, images))
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    assert np.abs(a[0].astype(float) - images[0]).mean() > 1.0


def test_uncertainty_head_reads_but_does_not_move_the_pose_branches():
    model = TransformationNet({"width": 8, "uncertainty": True})
    flow = torch.randn(3, 2, 48, 64) * 0.02
    K = torch.tensor([[55.0, 0, 31.5], [0, 55.0, 23.5], [0, 0, 1]]).repeat(3, 1, 1)
    out = model(flow, K)
    assert out["log_var"].shape == (3, 2)
    out["log_var"].sum().backward()
    assert all(p.grad is None or not p.grad.any() for n, p in model.named_parameters()
               if not n.startswith("uncertainty."))
    assert any(p.grad is not None and p.grad.any() for n, p in model.named_parameters() if n.startswith("uncertainty."))
    assert "log_var" not in TransformationNet({"width": 8})(flow, K)  # off by default: old checkpoints load


def test_pose_mask_keeps_failed_flows_out_of_the_pose_loss():
    """Samples outside the pose mask get no pose gradient (they still train the uncertainty head)."""
    from methods.transnet.train import TRAIN_DEFAULTS, compute_loss

    cfg = dict(TRAIN_DEFAULTS)
    targets = torch.from_numpy(np.stack([make_pose(so3_exp(np.array([0.0, 0.02 * k, 0.0])), [0.05, 0, 0.1])
                                         for k in range(3)])).float()
    t = torch.zeros(3, 3, requires_grad=True)
    R = torch.eye(3).repeat(3, 1, 1).requires_grad_(True)
    log_var = torch.zeros(3, 2, requires_grad=True)
    loss, parts = compute_loss({"t": t, "R": R, "log_var": log_var}, targets, cfg, torch.tensor([True, False, True]))
    loss.backward()
    assert not t.grad[1].any() and not R.grad[1].any() and t.grad[0].any()
    assert log_var.grad[1].abs().sum() > 0 and "unc" in parts


def test_polar_rotation_and_sampson_distance():
    from harness.core.geometry import project_rotation
    from methods.transnet.adapt import polar_rotation, sampson_px

    rng = np.random.default_rng(0)
    M = so3_exp(rng.normal(0, 0.3, (4, 3))) + rng.normal(0, 0.05, (4, 3, 3))
    assert np.allclose(polar_rotation(torch.from_numpy(M)).numpy(), project_rotation(M), atol=1e-8)
    # exact correspondences of a known motion have zero Sampson distance; moved points do not
    i_from_j = make_pose(so3_exp(np.array([0.02, -0.03, 0.01])), np.array([0.2, 0.05, 0.1]))
    X_i = np.column_stack([rng.uniform(-1, 1, (50, 2)) * 3, rng.uniform(3, 6, 50)])
    X_j = (X_i - i_from_j[:3, 3]) @ i_from_j[:3, :3]
    x_i, x_j = X_i[:, :2] / X_i[:, 2:], X_j[:, :2] / X_j[:, 2:]
    as_t = lambda a: torch.from_numpy(np.asarray(a, np.float64))[None]  # noqa: E731
    d = sampson_px(as_t(i_from_j[:3, :3]), as_t(i_from_j[:3, 3] * 7.0), as_t(x_i), as_t(x_j), torch.tensor([100.0]))
    assert d.max() < 1e-6
    d_off = sampson_px(as_t(i_from_j[:3, :3]), as_t(i_from_j[:3, 3]), as_t(x_i), as_t(x_j + 0.01), torch.tensor([100.0]))
    assert d_off.median() > 0.1


def test_adaptation_fits_the_scenes_epipolar_geometry(tiny_scene):
    """Adapting the shipped network to a scene's own flows (no reference) lowers the epipolar residual and the
    translation-direction error against the reference; deterministic for a seed; the run records that it ran."""
    from harness.core.metrics import translation_direction_error_deg
    from methods.flow.dense import dense_flow
    from methods.transnet.adapt import adapt_to_scene
    from methods.transnet.method import DEFAULT_CHECKPOINT, TransNet, network_inputs, predict_from_inputs
    from methods.transnet.train import load_checkpoint

    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip("no shipped default checkpoint")
    scene = tiny_scene
    pairs = [(i, j) for i in range(5) for j in range(i + 1, min(5, i + 3))]
    flows = [dense_flow(scene.images[i], scene.images[j], {"flow_max_side": 96}) for i, j in pairs]
    K_i, K_j = scene.K[[i for i, _ in pairs]], scene.K[[j for _, j in pairs]]
    model, ckpt = load_checkpoint(DEFAULT_CHECKPOINT)
    inp, kw = network_inputs(model, flows, list(K_i))
    ref = np.stack([invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j] for i, j in pairs])
    t_scale = float(ckpt["train_config"]["t_scale"])

    def tdir_err(m):
        rel = predict_from_inputs(m, inp, kw, t_scale)[0]
        return float(np.mean(translation_direction_error_deg(rel[:, :3, 3], ref[:, :3, 3])))

    torch.manual_seed(0)
    res = adapt_to_scene(model, inp, kw, flows, K_i, K_j, {"steps": 30})
    torch.manual_seed(0)
    again = adapt_to_scene(model, inp, kw, flows, K_i, K_j, {"steps": 30})
    assert res.epipolar_px_after < res.epipolar_px_before and res.loss_after < res.loss_before
    assert tdir_err(res.model) < tdir_err(model)
    assert tdir_err(res.model) == tdir_err(again.model)
    on = run_on_scene(TransNet.create("test", adapt=True, adapt_steps=5, flow_max_side=96), scene)
    off = run_on_scene(TransNet.create("test", flow_max_side=96), scene)
    assert on.stats["adapt"] is True and on.stats["adapt_steps"] == 5 and "adapt" in on.time_s
    assert off.stats["adapt"] is False and "adapt_steps" not in off.stats
    # graph: it adapts only on the pairs the graph keeps (consecutive ones and those passing the edge check)
    graph = TransNet.create("test", adapt=True, adapt_steps=5, flow_max_side=96, window=2, loops=0)
    graph.edge_check = lambda pairs, flows, K, estimate: np.zeros(len(pairs))
    res = run_on_scene(graph, scene)
    assert res.stats["adapt_pairs"] == scene.n_images - 1 < res.stats["n_pairs"]


def _noisy_estimator(scene, rng, sigma_rot_deg, sigma_dir_deg, bad=(), claimed_log_var=None):
    """An estimator with known errors: the reference relative pose, rotation noise and translation-direction noise
    of the given sigmas; pairs in `bad` are off by 25 degrees in rotation and direction. log_var: the true variances
    (or `claimed_log_var`)."""
    from harness.core.geometry import so3_exp as exp

    def estimate(pairs, flows):
        rel, lv = [], []
        for i, j in pairs:
            ref = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j]
            s_r, s_d = np.deg2rad(sigma_rot_deg), np.deg2rad(sigma_dir_deg)
            if (i, j) in bad:
                noise_r, noise_d = exp(np.deg2rad([0.0, 25.0, 0.0])), exp(np.deg2rad([25.0, 0.0, 0.0]))
            else:
                noise_r, noise_d = exp(rng.normal(0, s_r / np.sqrt(3), 3)), exp(rng.normal(0, s_d / np.sqrt(2), 3))
            rel.append(make_pose(ref[:3, :3] @ noise_r, noise_d @ ref[:3, 3]))
            lv.append([2 * np.log(s_r), 2 * np.log(s_d)])
        log_var = np.array(lv) if claimed_log_var is None else np.full((len(pairs), 2), claimed_log_var)
        return PairEstimate(np.stack(rel), np.ones(len(pairs)), log_var=log_var)

    return estimate


def test_uncertainty_weighted_graph_gates_a_confident_bad_edge_and_beats_the_chain():
    """A graph whose estimator claims small variances everywhere but got two long edges badly wrong: the
    chain-consistency gate drops exactly those, and the weighted graph is better than the chain (mean over noise
    draws) while the uniform graph, which keeps them, is not as good."""
    scene = load_scene("synthetic-forward", options={"n_views": 12, "seed": 3, "width": 32, "height": 24,
                                                     "supersample": 1, "n_points": 0})
    inputs, _ = scene.split()
    bad = {(2, 5), (6, 8)}
    ate = {"sequential": [], "uniform": [], "uncertainty": []}
    for draw in range(4):
        for mode in ate:
            rng = np.random.default_rng(draw)
            options = _chain_options(chain="graph" if mode != "sequential" else "sequential", window=3, loops=0,
                                     min_support=0.0, flow_epe=False, flow_max_side=32,
                                     edge_weights="uniform" if mode == "sequential" else mode)
            res = run_flow_chain(inputs, NullRecorder("t"), NullProbe(), options,
                                 _noisy_estimator(scene, rng, 0.5, 3.0, bad), StageTimer())
            ate[mode].append(evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)["ate_rmse"])
            if mode == "uncertainty":
                assert res.stats["n_pairs_gated"] == len(bad) and res.stats["edge_weights"] == "uncertainty"
    mean = {k: float(np.mean(v)) for k, v in ate.items()}
    print("ATE mean:", mean)
    assert mean["uncertainty"] < mean["sequential"] and mean["uncertainty"] < mean["uniform"], mean


def test_overconfident_uncertainty_falls_back_to_the_chain():
    """An estimator that claims far too little uncertainty: the gate drops (nearly) every long edge, so the graph is
    (nearly) the chain instead of something worse."""
    scene = load_scene("synthetic-forward", options={"n_views": 10, "seed": 5, "width": 32, "height": 24,
                                                     "supersample": 1, "n_points": 0})
    inputs, _ = scene.split()
    results = {}
    for mode in ("sequential", "uncertainty"):
        options = _chain_options(chain="graph" if mode != "sequential" else "sequential", window=3, loops=0,
                                 min_support=0.0, flow_epe=False, flow_max_side=32, edge_weights="auto")
        est = _noisy_estimator(scene, np.random.default_rng(0), 1.0, 5.0, claimed_log_var=2 * np.log(1e-4))
        results[mode] = run_flow_chain(inputs, NullRecorder("t"), NullProbe(), options, est, StageTimer())
    n_long = len(window_edges(10, 3)) - 9
    assert results["uncertainty"].stats["n_pairs_gated"] >= n_long - 1
    a = evaluate_poses(results["uncertainty"].world_from_cam, scene.world_from_cam)["ate_rmse"]
    b = evaluate_poses(results["sequential"].world_from_cam, scene.world_from_cam)["ate_rmse"]
    assert a < 1.2 * b, (a, b)


def test_pool_cache_round_trip(tmp_path, monkeypatch):
    """A cached pool is the same arrays as a built one, and a changed spec is a different pool."""
    from methods.transnet.data import cached_pool
    from methods.transnet.train import load_training_scene

    monkeypatch.setenv("HARNESS_CACHE", str(tmp_path))
    specs = [{"dataset": "synthetic-forward", "options": {"n_views": 3, "seed": 5, "width": 48, "height": 36,
                                                           "supersample": 1, "n_points": 0}, "degrade": 5}]
    a = cached_pool(specs, (32, 24), {}, 1, load_training_scene)
    assert len(list((tmp_path / "transnet_pools").glob("*.npz"))) == 1
    b = cached_pool(specs, (32, 24), {}, 1, load_training_scene)
    assert np.array_equal(a.flows, b.flows) and np.array_equal(a.targets, b.targets) and a.scenes == b.scenes
    assert np.array_equal(a.flow_epe, b.flow_epe, equal_nan=True)
    cached_pool([{**specs[0], "degrade": 6}], (32, 24), {}, 1, load_training_scene)
    assert len(list((tmp_path / "transnet_pools").glob("*.npz"))) == 2
