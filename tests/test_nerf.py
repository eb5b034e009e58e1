"""NeRF building blocks (known answers), gradients into poses, and reduced runs of barf / nerfmm / nerf."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.core.geometry import invert_pose, intrinsics_matrix, look_at, project, se3_exp as se3_exp_np
from harness.core.method import run_on_scene
from harness.core.metrics import barf_errors, barf_rotation_modes
from harness.core.recorder import NullRecorder
from harness.core.scene import InitialEstimate, Provenance, Scene
from methods.nerf.encoding import c2f_alpha, c2f_weights, positional_encoding
from methods.nerf.method import Barf, Nerf, NerfMM, object_frame
from methods.nerf.poses import PoseCorrections, depth_mirror, perturb_poses, se3_exp
from methods.nerf.rays import (camera_directions, importance_s, intersect_box, ndc_from_points, pixel_grid, rays_world,
                               stratified_s, t_from_s)
from methods.nerf.render import composite, sample_deltas
from methods.nerf.trainer import AUTO_BY_SPACE, NerfTrainer, Space, resolve_auto



def orbit_poses(n: int, radius: float = 4.0) -> np.ndarray:
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([look_at(radius * np.array([np.cos(a), np.sin(a), 0.6]), np.zeros(3)) for a in angles])


# --------------------------------------------------------------------------------------------------
# encoding


def test_c2f_weights_known_values():
    assert torch.allclose(c2f_weights(0.0, 4), torch.zeros(4))
    assert torch.allclose(c2f_weights(4.0, 4), torch.ones(4))
    # alpha = 1.5: band 0 fully open, band 1 half (cos(pi/2) = 0 -> 0.5), others closed
    assert torch.allclose(c2f_weights(1.5, 4), torch.tensor([1.0, 0.5, 0.0, 0.0]), atol=1e-6)
    # BARF's alpha: linear in progress between start and end, clamped
    assert c2f_alpha(0.05, 6, 0.1, 0.5) == 0.0
    assert c2f_alpha(0.3, 6, 0.1, 0.5) == pytest.approx(3.0)
    assert c2f_alpha(0.9, 6, 0.1, 0.5) == 6.0


def test_positional_encoding_known_values():
    x = torch.tensor([[0.25]])
    enc = positional_encoding(x, 2)
    expect = [0.25, math.sin(math.pi / 4), math.cos(math.pi / 4), math.sin(math.pi / 2), math.cos(math.pi / 2)]
    assert torch.allclose(enc[0], torch.tensor(expect), atol=1e-6)
    gated = positional_encoding(x, 2, torch.tensor([1.0, 0.0]))
    assert torch.allclose(gated[0], torch.tensor(expect[:3] + [0.0, 0.0]), atol=1e-6)
    assert positional_encoding(torch.zeros(7, 3), 6).shape == (7, 3 * 13)


# --------------------------------------------------------------------------------------------------
# rays


def test_rays_reproject_with_harness_project():
    rng = np.random.default_rng(0)
    world_from_cam = look_at(np.array([1.0, -3.0, 2.0]), np.array([0.1, 0.2, 0.0]))
    K = intrinsics_matrix(120.0, 110.0, 31.5, 23.5)
    uv = pixel_grid(48, 64)[rng.choice(48 * 64, 50, replace=False)]
    d_cam = camera_directions(uv, torch.tensor(K, dtype=torch.float32))
    o, d = rays_world(d_cam, torch.tensor(world_from_cam, dtype=torch.float32))
    depth = torch.tensor(rng.uniform(1.0, 6.0, 50), dtype=torch.float32)
    points = (o + depth[:, None] * d).double().numpy()
    uv_back, z = project(K, invert_pose(world_from_cam), points)
    assert np.allclose(uv_back, uv.numpy(), atol=1e-3)  # float32 rays
    assert np.allclose(z, depth.numpy(), atol=1e-4)  # unit-z directions: t is camera depth


def test_box_intersection_and_samples():
    o = torch.tensor([[0.0, 0.0, -5.0], [0.0, 3.0, -5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t0, t1, hit = intersect_box(o, d, 1.0)
    assert hit.tolist() == [True, False]
    assert t0[0].item() == pytest.approx(4.0) and t1[0].item() == pytest.approx(6.0)
    t = t_from_s(t0[:1], t1[:1], stratified_s(1, 4, perturb=False))
    assert torch.allclose(t, torch.tensor([[4.25, 4.75, 5.25, 5.75]]))
    t = t_from_s(t0[:1], t1[:1], stratified_s(1, 16, perturb=True, generator=torch.Generator().manual_seed(0)))
    assert bool((t >= 4).all() and (t <= 6).all() and (t.diff() > 0).all())
    ti = t_from_s(torch.tensor([1.0]), torch.tensor([100.0]), stratified_s(1, 3, perturb=False), inverse_depth=True)
    assert torch.allclose(1 / ti, torch.tensor([[1 - 0.99 / 6, 0.505, 0.01 + 0.99 / 6]]), atol=1e-5)


def test_ndc_maps_frustum_to_cube():
    # a point on the image corner ray at depth near -> (+-1, +-1, -1); at infinity z -> 1
    f, w, h, near = 50.0, 100, 80, 2.0
    p = torch.tensor([[w / 2 / f * near, h / 2 / f * near, near], [0.0, 0.0, 1e6]])
    n = ndc_from_points(p, f, w, h, near)
    assert torch.allclose(n[0], torch.tensor([1.0, 1.0, -1.0]), atol=1e-5)
    assert n[1, 2].item() == pytest.approx(1.0, abs=1e-5)


# --------------------------------------------------------------------------------------------------
# rendering


def test_composite_known_answers():
    t = torch.tensor([[1.0, 2.0]])
    deltas = sample_deltas(t, torch.tensor([3.0]), torch.tensor([1.0]))
    assert torch.allclose(deltas, torch.tensor([[1.0, 1.0]]))
    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    # empty volume -> background
    out = composite(torch.zeros(1, 2), rgb, deltas, t, background=1.0)
    assert torch.allclose(out["rgb"], torch.ones(1, 3)) and out["opacity"].item() == pytest.approx(0.0)
    # alpha = 0.5 at each sample: weights 0.5, 0.25; background gets 0.25
    sigma = torch.full((1, 2), math.log(2.0))
    out = composite(sigma, rgb, deltas, t, background=0.0)
    assert torch.allclose(out["weights"], torch.tensor([[0.5, 0.25]]), atol=1e-6)
    assert torch.allclose(out["rgb"], torch.tensor([[0.5, 0.25, 0.0]]), atol=1e-6)
    assert out["depth"].item() == pytest.approx(0.5 * 1 + 0.25 * 2 + 0.25 * 2, abs=1e-6)
    # opaque first sample hides the second
    out = composite(torch.tensor([[1e4, 1e4]]), rgb, deltas, t, background=1.0)
    assert torch.allclose(out["rgb"], torch.tensor([[1.0, 0.0, 0.0]]), atol=1e-5)


# --------------------------------------------------------------------------------------------------
# poses


def test_se3_exp_matches_geometry_and_has_finite_gradient_at_zero():
    rng = np.random.default_rng(1)
    xi = rng.normal(size=(5, 6)) * np.array([1, 1, 1, 0.8, 0.8, 0.8])
    xi[0] = 0.0
    xi[1, 3:] = 1e-5
    ours = se3_exp(torch.tensor(xi, dtype=torch.float64)).numpy()
    assert np.allclose(ours, se3_exp_np(xi), atol=1e-10)
    z = torch.zeros(1, 6, dtype=torch.float64, requires_grad=True)
    se3_exp(z)[0, :3, :].sum().backward()
    assert torch.isfinite(z.grad).all() and z.grad.abs().sum() > 0


def test_se3_exp_agrees_with_kornia_values_and_gradients():
    # kornia's Se3.exp is an independent implementation (quaternions) with the same [rho, omega] order
    from kornia.geometry.liegroup import Se3

    rng = np.random.default_rng(4)
    xi = torch.tensor(rng.normal(size=(6, 6)) * 0.3, dtype=torch.float64)
    xi[0] = 0.0  # the corrections start here
    weights = torch.tensor(rng.normal(size=(6, 3, 4)), dtype=torch.float64)
    grads = []
    for exp in (se3_exp, lambda v: Se3.exp(v).matrix()):
        x = xi.clone().requires_grad_(True)
        T = exp(x)
        (T[:, :3, :] * weights).sum().backward()
        grads.append((T.detach(), x.grad))
    assert torch.allclose(grads[0][0], grads[1][0], atol=1e-12)
    assert torch.allclose(grads[0][1], grads[1][1], atol=1e-9)


def test_noise_protocol_is_right_multiplied():
    poses = orbit_poses(50)
    noisy = perturb_poses(poses, 0.15, np.random.default_rng(0))
    local = np.linalg.inv(poses) @ noisy  # the perturbation in each camera's frame
    assert np.allclose(local[:, 3], [0, 0, 0, 1])
    rot, _ = barf_errors(noisy, poses)
    assert 5.0 < rot.mean() < 25.0  # ~0.15 * sqrt(3) rad before alignment


def _forward_rig(n: int = 8, seed: int = 0) -> np.ndarray:
    """(n, 4, 4) a forward-facing rig: centres within 0.05 across the +z view (0.01 along it), turns of ~1 deg."""
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :2, 3] = rng.uniform(-0.05, 0.05, (n, 2))
    poses[:, 2, 3] = rng.uniform(-0.01, 0.01, n)
    poses[:, :3, :3] = se3_exp_np(np.c_[np.zeros((n, 3)), rng.normal(0, 0.02, (n, 3))])[:, :3, :3]
    return poses


def test_depth_mirror_sees_the_mirrored_scene_as_the_rig_sees_the_scene():
    """The depth mirror negates each centre's offset across the view and turns each camera so that the scene with
    its inverse depths mirrored about the pivot's, rho' = 2 m - rho, projects where the scene did: up to second
    order, a small fraction of the parallax between the views. Without the turns the mirrored rig would be off by
    more than the parallax; mirrored twice, the rig comes back."""
    poses = _forward_rig()
    m = 0.3  # the pivot's inverse depth
    mirrored = depth_mirror(poses, m)
    centres, mirrored_centres = poses[:, :3, 3], mirrored[:, :3, 3]
    across = centres[:, :2] - centres[:, :2].mean(0)
    assert np.allclose(mirrored_centres[:, :2] - centres[:, :2].mean(0), -across, atol=1e-3)  # axis ~ +z
    assert np.allclose(depth_mirror(mirrored, m), poses, atol=1e-5)
    K = intrinsics_matrix(200.0, 200.0, 100.0, 75.0)
    rng = np.random.default_rng(1)
    rho = rng.uniform(0.1, 0.5, 200)  # depths 2-10 in front of the rig; mirrored: 0.1-0.5 as well
    bearing = np.c_[rng.uniform(-0.25, 0.25, (200, 2)), np.ones(200)]
    mean_centre = centres.mean(0)
    scene = mean_centre + bearing / rho[:, None]
    scene_mirrored = mean_centre + bearing / (2 * m - rho)[:, None]
    residual, parallax, unturned = [], [], []
    ref_uv = project(K, invert_pose(poses[0]), scene)[0]
    flat = mirrored.copy()
    flat[:, :3, :3] = poses[:, :3, :3]
    for i in range(len(poses)):
        uv = project(K, invert_pose(poses[i]), scene)[0]
        residual.append(np.abs(project(K, invert_pose(mirrored[i]), scene_mirrored)[0] - uv).max())
        unturned.append(np.abs(project(K, invert_pose(flat[i]), scene_mirrored)[0] - uv).max())
        shift = uv - ref_uv
        parallax.append(np.abs(shift - shift.mean(0)).max())  # what a common image shift cannot explain
    assert max(parallax) > 2.0  # px: the views do differ
    assert max(residual) < 0.25 * max(parallax)
    assert min(unturned[1:]) > max(residual) and max(unturned) > max(parallax)
    # the pivot, which the mirror maps to itself, stays at its pixel in every view
    pivot = mean_centre + poses[:, :3, 2].mean(0) / np.linalg.norm(poses[:, :3, 2].mean(0)) / m
    for before, after in zip(poses, mirrored):
        assert np.allclose(project(K, invert_pose(before), pivot[None])[0],
                           project(K, invert_pose(after), pivot[None])[0], atol=1e-6)


def _tiny_trainer(refine=True, learn_focal=False, steps=10, seed=0, **options):
    n, h, w = 4, 12, 12
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 1, (n, h, w, 3)).astype(np.float32)
    K = np.repeat(intrinsics_matrix(20.0, 20.0, 5.5, 5.5)[None], n, 0)
    cfg = Barf.resolve("default", {"steps": steps, "n_rays": 64, "n_samples": 8, "grid_resolutions": [4, 8],
                                   **options}).to_dict()
    fixed = np.array([True, False, False, False])
    return NerfTrainer(cfg, images, K, orbit_poses(n), np.ones(n, bool), fixed, Space("box", 1.5), "cpu", seed,
                       refine, learn_focal, True)


def test_gradient_flows_into_pose_params_but_not_the_fixed_camera():
    tr = _tiny_trainer(learn_focal=True)
    tr.it = 5  # past the start of coarse-to-fine so some band is open
    R = 64
    idx = torch.arange(R) % 4
    uv = tr.uv[torch.arange(R)]
    out = tr.render_rays(uv, idx, tr.poses(idx), tr.intrinsics(idx), False, 1.0)
    loss = ((out["rgb"] - 0.3) ** 2).mean()
    loss.backward()
    g = tr.poses.xi.grad
    assert g is not None and torch.isfinite(g).all()
    assert g[0].abs().sum() == 0  # gauge camera
    assert (g[1:].abs().sum(-1) > 0).all()
    assert tr.log_focal.grad is not None and tr.log_focal.grad.abs() > 0


def test_auto_steps_rays_and_samples_resolve_per_field_space():
    """steps / n_rays / n_samples / n_importance / balanced_images / lr_pose_end / n_samples_late left at none
    resolve per field space; both run 1024 rays x 12000 steps (ndc's in place of 2048 x 6000; the box's since stop
    24, twice its old 6000), ndc at 16 stratified samples a ray in its first half and three times that in its
    second (stop 26; the box's 8 + 24 ray-samples per run), balancing the images and decaying the pose lr less in
    ndc only, and a value that is set is kept (a set n_samples turns the late samples off). The trainer's schedule
    runs over the resolved steps and ends at the resolved lr."""
    cfg = Barf.resolve("default", {}).to_dict()
    assert all(cfg[k] is None for k in ("steps", "n_rays", "n_samples", "n_importance", "balanced_images",
                                        "n_samples_late"))
    budget = {}
    for kind in ("box", "ndc"):
        r = resolve_auto(cfg, kind)
        late = r["n_samples_late"] or r["n_samples"]
        per_ray = (1 - r["samples_late_from"]) * late + r["samples_late_from"] * r["n_samples"]
        budget[kind] = r["steps"] * r["n_rays"] * (per_ray + r["n_importance"])
    assert budget["box"] == 12000 * 1024 * 32
    assert budget["ndc"] == pytest.approx(budget["box"])
    assert resolve_auto(cfg, "ndc")["n_samples_late"] == 3 * resolve_auto(cfg, "ndc")["n_samples"]
    assert resolve_auto(cfg, "box")["n_samples_late"] == 0
    assert resolve_auto({**cfg, "n_samples": 64}, "ndc")["n_samples_late"] == 0
    assert resolve_auto({**cfg, "n_samples": 64, "n_samples_late": 96}, "ndc")["n_samples_late"] == 96
    assert AUTO_BY_SPACE["ndc"]["steps"] == AUTO_BY_SPACE["box"]["steps"] == 12000
    assert resolve_auto({**cfg, "steps": 30, "n_rays": 7}, "ndc")["steps"] == 30
    assert resolve_auto(cfg, "ndc")["balanced_images"] is True
    assert resolve_auto(cfg, "box")["balanced_images"] is False
    assert resolve_auto({**cfg, "balanced_images": False}, "ndc")["balanced_images"] is False
    # twice the pixels in ndc (stop 26: fern's tilt halves), the box's lego numbers at 100 px; 0 (as loaded) kept
    assert cfg["max_size"] is None
    assert (resolve_auto(cfg, "box")["max_size"], resolve_auto(cfg, "ndc")["max_size"]) == (100, 200)
    assert resolve_auto({**cfg, "max_size": 0}, "ndc")["max_size"] == 0
    # the pose lr decays 10x less in ndc (from identity the last common tilt still moves late), 100x in the box
    assert cfg["lr_pose_end"] is None
    assert resolve_auto(cfg, "ndc")["lr_pose_end"] == pytest.approx(cfg["lr_pose"] / 10)
    assert resolve_auto(cfg, "box")["lr_pose_end"] == pytest.approx(cfg["lr_pose"] / 100)
    assert resolve_auto({**cfg, "lr_pose_end": 1e-5}, "ndc")["lr_pose_end"] == 1e-5
    # in ndc the field lr is back at its start once the starts are compared (stops 30-31: fern's weak modes still
    # fall late), for barf lifted to 1.5x its start (stop 32; NeRF-- diverged there), in the box it decays to its
    # end; the presets measured before it keep the full decay, and a value set wins
    assert cfg["lr_field_floor"] is None
    assert (resolve_auto(cfg, "box")["lr_field_floor"], resolve_auto(cfg, "ndc")["lr_field_floor"]) == (0.0, 1.0)
    for cls, in_ndc in ((Barf, 1.5), (NerfMM, 1.0), (Nerf, 1.0)):
        method = cls.create("tiny")
        assert (method.resolved_config("box")["lr_field_floor"], method.resolved_config("ndc")["lr_field_floor"]) \
            == (0.0, in_ndc)
        assert cls.create("tiny", lr_field_floor=0.6).resolved_config("ndc")["lr_field_floor"] == 0.6
        assert method.resolved_config("ndc")["n_samples_late"] == resolve_auto(cfg, "ndc")["n_samples_late"]
    for preset in ("medium", "paper", "refine", "refine_rough"):
        assert resolve_auto(Barf.resolve(preset, {}).to_dict(), "ndc")["lr_field_floor"] == 0.0
        assert Barf.create(preset).resolved_config("ndc")["lr_field_floor"] == 0.0
    # the method resolves once (it needs max_size before the images exist) and hands the trainer the result:
    # resolving that again must change nothing (a resolved n_samples must not turn the late samples off)
    for kind in ("box", "ndc"):
        assert resolve_auto(resolve_auto(cfg, kind), kind) == resolve_auto(cfg, kind)
    tiny = {**cfg, "n_rays": 64, "n_samples": 8, "grid_resolutions": [4, 8]}
    n, h, w = 4, 12, 12
    images = np.random.default_rng(0).uniform(0, 1, (n, h, w, 3)).astype(np.float32)
    K = np.repeat(intrinsics_matrix(20.0, 20.0, 5.5, 5.5)[None], n, 0)
    tr = NerfTrainer(tiny, images, K, orbit_poses(n), np.ones(n, bool), np.zeros(n, bool), Space("box", 1.5),
                     "cpu", 0, True, False, True)
    assert tr.steps == AUTO_BY_SPACE["box"]["steps"] and int(tr.cfg["n_rays"]) == 64
    tr.it = tr.steps // 2
    assert 0.0 < tr.alpha() < tr.field.n_c2f  # half-way through the resolved run: bands still opening
    tr.it = tr.steps
    tr._set_lr()
    assert tr.opt_pose.param_groups[0]["lr"] == pytest.approx(AUTO_BY_SPACE["box"]["lr_pose_end"])


def test_field_lr_floor_stops_the_decay_there_and_leaves_the_early_run_and_the_pose_lr_alone():
    """lr_field_floor (a multiple of lr_field, here under 1): the field's lr follows the exponential schedule until
    it reaches the floor and stays there; before that step, and for the pose optimiser throughout, the lr is the one without
    a floor (a floor above the schedule's value at start_steps: the next test)."""
    plain, floored = _tiny_trainer(steps=100, lr_field_floor=0.0), _tiny_trainer(steps=100, lr_field_floor=0.2)
    lr0, lr1 = float(plain.cfg["lr_field"]), float(plain.cfg["lr_field_end"])
    floor = 0.2 * lr0
    assert lr1 < floor
    knee = np.log(lr0 / floor) / np.log(lr0 / lr1)  # the fraction of the run where the schedule reaches the floor
    for it in range(0, 101, 5):
        for tr in (plain, floored):
            tr.it = it
            tr._set_lr()
        field_plain, field_floored = (t.opt_field.param_groups[0]["lr"] for t in (plain, floored))
        if it / 100 < knee:
            assert field_floored == field_plain
        else:
            assert field_floored == pytest.approx(floor) and field_plain <= floor * (1 + 1e-9)
        assert floored.opt_pose.param_groups[0]["lr"] == plain.opt_pose.param_groups[0]["lr"]
    assert field_plain == pytest.approx(lr1)  # at the end the plain run is at its end lr, below the floor


@pytest.mark.parametrize("floor", [1.0, 1.5])
def test_field_lr_floor_above_the_schedule_waits_for_the_compare_step_then_lifts_the_lr(floor):
    """A floor above the schedule's value at start_steps (where a run from identity compares its starts) leaves
    every step before it on the plain schedule, so the starts and their choice cannot change, and holds the lr at
    the floor from that step on: back at lr_field (1.0), or past it (1.5, the ndc auto since stop 32)."""
    plain = _tiny_trainer(steps=100, lr_field_floor=0.0, start_steps=0.3)
    held = _tiny_trainer(steps=100, lr_field_floor=floor, start_steps=0.3)
    lr_field = float(held.cfg["lr_field"])
    for it in range(0, 101):
        for tr in (plain, held):
            tr.it = it
            tr._set_lr()
        field_plain, field_held = (t.opt_field.param_groups[0]["lr"] for t in (plain, held))
        if it < 30:
            assert field_held == field_plain
        else:
            assert field_held == pytest.approx(floor * lr_field) and field_plain < 0.6 * lr_field


def test_balanced_images_give_every_training_image_its_share_and_edge_rays_stay_in_their_image():
    """balanced_images: per step each training image gets n // N or one more of the uniform rays and of the edge
    rays (a held-out image none), an edge ray lands in the image it was drawn for, and inside an image the edge
    rays still follow the gradient: on an image that is flat but for one bright square, edge rays fall on the
    square's border far more often than its share of pixels. Without it the counts are random (multinomial)."""
    n, h, w = 6, 16, 16
    images = np.full((n, h, w, 3), 0.5, np.float32)
    images[:, 6:10, 6:10] = 1.0  # gradient only around the square
    train = np.array([1, 1, 0, 1, 1, 1], bool)
    K = np.repeat(intrinsics_matrix(20.0, 20.0, 7.5, 7.5)[None], n, 0)
    base = {"steps": 10, "n_rays": 103, "n_samples": 8, "grid_resolutions": [4, 8], "edge_fraction": 0.5}

    def draws(balanced):
        cfg = Barf.resolve("default", {**base, "balanced_images": balanced}).to_dict()
        tr = NerfTrainer(cfg, images, K, orbit_poses(n), train, np.zeros(n, bool), Space("box", 1.5), "cpu", 0,
                         True, False, True)
        return [tr.sample_pixels(103) for _ in range(20)]

    n_uniform = 103 - round(103 * 0.5)  # sample_pixels rounds the edge share; the uniform rays come first
    border = np.zeros((h, w), bool)
    border[4:12, 4:12] = True
    border[7:9, 7:9] = False  # the square's inside is flat too
    on_border = []
    for idx, pix in draws(True):
        idx, pix = idx.numpy(), pix.numpy()
        for part in (slice(0, n_uniform), slice(n_uniform, None)):
            counts = np.bincount(idx[part], minlength=n)
            assert counts[2] == 0 and counts[train].max() - counts[train].min() <= 1
        on_border.append(border.reshape(-1)[pix[n_uniform:]].mean())
    assert np.mean(on_border) > 3 * border.mean()  # 0.23 of the pixels; measured 0.88
    spread = [np.ptp(np.bincount(idx.numpy(), minlength=n)[train]) for idx, _ in draws(False)]
    assert max(spread) > 2  # random images per ray: some steps are far from even


def test_frozen_poses_do_not_move():
    tr = _tiny_trainer(refine=False, steps=3)
    before = tr.current_poses()
    for _ in range(3):
        tr.step()
    assert np.array_equal(before, tr.current_poses())


def test_object_frame_of_orbit():
    c, s = object_frame(orbit_poses(8, radius=2.0))
    assert np.allclose(c, 0, atol=1e-9) and s == pytest.approx(4.0 / np.linalg.norm([2.0, 0.0, 1.2]))
    c, s = object_frame(np.repeat(np.eye(4)[None], 5, 0))
    assert np.allclose(c, 0) and s == 1.0


# --------------------------------------------------------------------------------------------------
# reduced runs on a tiny generated scene


def tiny_scene(n: int = 6, size: int = 16) -> Scene:
    """An orbit of n cameras looking at a smooth coloured ball, rendered analytically (white background)."""
    poses = orbit_poses(n)
    f = size * 1.2
    K = intrinsics_matrix(f, f, (size - 1) / 2, (size - 1) / 2)
    uv = pixel_grid(size, size).double().numpy()
    images = []
    for T in poses:
        d = (np.column_stack([uv, np.ones(len(uv))]) - [K[0, 2], K[1, 2], 0]) / [f, f, 1]
        d = d @ T[:3, :3].T
        o = T[:3, 3]
        # ray-sphere (radius 0.8 at the origin)
        b = d @ o
        a = np.sum(d * d, 1)
        disc = b * b - a * (o @ o - 0.64)
        hit = disc > 0
        t = (-b - np.sqrt(np.maximum(disc, 0))) / a
        p = o + t[:, None] * d
        col = np.where(hit[:, None], 0.5 + 0.5 * np.sin(3 * p), 1.0)
        images.append((col.reshape(size, size, 3) * 255).astype(np.uint8))
    return Scene(name="tiny-ball", image_names=[f"{i}" for i in range(n)], images=images,
                 K=np.repeat(K[None], n, 0), world_from_cam=poses,
                 provenance=Provenance("generated", "", "exact"))


REDUCED = {"steps": 20, "n_rays": 96, "n_samples": 12, "grid_resolutions": [8, 16], "log_every": 10,
           "render_every": 20, "progress": False, "max_size": 16}


def run_probe(scene: Scene, recorder=None):
    """The runner's probe on `scene`'s reference (the test's side: it may read the reference)."""
    from harness.app.evaluation import RunProbe

    _, reference = scene.split()
    return RunProbe(reference, scene.K, [scene.image_size(i) for i in range(scene.n_images)],
                    recorder or NullRecorder())


@pytest.mark.parametrize("cls", [Barf, NerfMM, Nerf])
def test_reduced_run_each_method(cls):
    scene = tiny_scene()
    overrides = dict(REDUCED)
    if cls is not Nerf:
        overrides.update(init="noise", init_noise=0.02)
    result = run_on_scene(cls.create("default", **overrides), scene)
    assert result.registered.all()
    assert np.all(np.isfinite(result.world_from_cam))
    assert result.stats["iters_per_s"] > 0 and np.isfinite(result.stats["psnr_train"])
    if cls is Nerf:  # frozen known poses come back exactly (up to float32)
        assert np.allclose(result.world_from_cam, scene.world_from_cam, atol=1e-5)
    else:
        rot, _ = barf_errors(result.world_from_cam, scene.world_from_cam)
        assert rot.mean() < 10.0
    if cls is NerfMM:
        assert result.K is not None and result.stats["focal_scale"] > 0


def test_reference_needs_follow_init():
    assert Barf.reference_needs(Barf.resolve()) == frozenset()  # identity
    assert Barf.reference_needs(Barf.resolve("refine", {"init": "sfm"})) == frozenset()
    assert Barf.reference_needs(Barf.resolve(overrides={"init": "noise"})) == {"poses"}
    assert Nerf.reference_needs(Nerf.resolve()) == {"poses"}  # init=reference
    assert Barf.init_option == "init" and set(Barf.init_builtin) == {"identity", "noise", "reference"}


def test_bad_option_values_are_refused_before_a_run():
    from harness.core.errors import HarnessError

    for key, value in (("space", "cube"), ("field", "hash"), ("ndc_bounds", "depth"), ("pose_pivot", "x"),
                       ("triplane_combine", "sum"), ("steps", 0), ("edge_fraction", 1.5), ("n_rays", -1)):
        with pytest.raises(HarnessError, match=key):
            Barf.create("default", **{key: value})


def test_same_seed_same_numbers():
    scene = tiny_scene(n=4)
    overrides = {**REDUCED, "steps": 10, "init": "noise"}
    a = run_on_scene(Barf.create("default", seed=3, **overrides), scene)
    b = run_on_scene(Barf.create("default", seed=3, **overrides), scene)
    assert np.array_equal(a.world_from_cam, b.world_from_cam)


class _FixedLossTrainer:
    """A stand-in for NerfTrainer in _pick_start: every step returns the same MSE; its poses are `poses` and every
    pixel of its renders is at depth `depth`."""

    def __init__(self, mse: float, it: int = 0, poses: np.ndarray | None = None, depth: float = 2.0):
        self.mse, self.it, self.poses, self.depth = mse, it, poses, depth

    def step(self) -> float:
        self.it += 1
        return self.mse

    def current_poses(self) -> np.ndarray:
        return self.poses

    def render_image(self, i: int):
        return np.zeros((3, 4, 3)), np.full((3, 4), self.depth)


def test_pick_start_keeps_the_first_unless_another_fits_by_the_margin():
    """starts > 1: the other starts train as many steps as the first has; the first is kept unless another's psnr
    over the window beats it by start_margin_db (0.5 dB here); among the others the best wins."""
    from rich.progress import Progress

    method = Barf.create("default", starts=3, start_margin_db=0.5)
    first_mse = 0.01  # 20 dB
    progress = Progress(disable=True)
    task = progress.add_task("train", total=1)

    def pick(other_db: list[float]):
        made = iter(other_db)
        return method._pick_start(_FixedLossTrainer(first_mse, it=40), [first_mse] * 40, 3, False, 0,
                                  lambda seed: _FixedLossTrainer(10 ** (-next(made) / 10)), progress, task)

    kept, record = pick([20.3, 20.4])  # within the margin: the first start goes on
    assert record["kept"] == 0 and record["steps"] == 40 and record["psnr"][0] == pytest.approx(20.0)
    kept, record = pick([20.6, 21.5])  # both clear it: the better one
    assert record["kept"] == 2 and kept.it == 40 and record["psnr"][2] == pytest.approx(21.5)
    assert len(set(record["seeds"])) == 3 and record["seeds"][0] == method.seed


def test_the_mirror_start_challenges_the_best_start_by_the_margin():
    """With a mirror, the best start so far is challenged last by its depth mirror (about the inverse depth it
    renders), which goes on only if it beats that start by start_margin_db (0.5 dB here), whichever start that
    is."""
    from rich.progress import Progress

    method = Barf.create("default", starts=2, start_margin_db=0.5)
    progress = Progress(disable=True)
    task = progress.add_task("train", total=1)
    rig = _forward_rig(4)

    def pick(second_db: float, mirror_db: float):
        made: list[tuple[int, np.ndarray | None]] = []

        def make_trainer(seed, world_from_cam=None):
            made.append((seed, world_from_cam))
            db = second_db if world_from_cam is None else mirror_db
            return _FixedLossTrainer(10 ** (-db / 10), poses=_forward_rig(4, seed=len(made)), depth=4.0)

        kept, record = method._pick_start(_FixedLossTrainer(0.01, it=40, poses=rig, depth=2.0), [0.01] * 40, 2,
                                          True, 1, make_trainer, progress, task)
        return kept, record, made

    kept, record, made = pick(20.2, 20.4)  # neither beats the first (20 dB) by the margin
    assert record["kept"] == 0 and record["mirror_of"] == 0 and record["disparity"] == pytest.approx(0.5)
    assert np.allclose(made[1][1], depth_mirror(rig, 0.5))  # the first start's poses, mirrored about 1 / 2
    assert len(set(record["seeds"])) == 3 and record["psnr"][2] == pytest.approx(20.4)
    kept, record, made = pick(20.2, 20.6)
    assert record["kept"] == 2 and kept.it == 40
    kept, record, made = pick(21.0, 21.4)  # the second start wins; its mirror must beat it by the margin too
    assert record["kept"] == 1 and record["mirror_of"] == 1 and record["disparity"] == pytest.approx(0.25)
    assert np.allclose(made[1][1], depth_mirror(_forward_rig(4, seed=1), 0.25))
    kept, record, made = pick(21.0, 21.6)
    assert record["kept"] == 2


def test_starts_keep_the_first_start_s_run_when_it_is_not_beaten():
    """A run with starts=2 and a margin no start can reach is the run without them, step for step (the other
    start draws from its own generators), and says what it compared."""
    scene = tiny_scene(n=4)
    overrides = {**REDUCED, "steps": 12, "init": "noise"}
    single = run_on_scene(Barf.create("default", seed=3, **overrides), scene)
    texts: list[str] = []

    class TextRecorder(NullRecorder):
        def log_text(self, message: str, level: str = "INFO") -> None:
            texts.append(message)

    double = run_on_scene(Barf.create("default", seed=3, starts=2, mirror_start=True, start_steps=0.5,
                                      start_margin_db=99.0, **overrides), scene, recorder=TextRecorder("barf"))
    assert np.array_equal(single.world_from_cam, double.world_from_cam)
    psnr, seeds = double.stats["starts"]["psnr"], double.stats["starts"]["seeds"]
    assert [t for t in texts if "start" in t] == [
        f"barf: the first start goes on at step 6; psnr_train over the last 6 steps: start 1 {psnr[0]:.2f} dB "
        f"(seed 3), start 2 {psnr[1]:.2f} dB (seed {seeds[1]}), start 3 (start 1 mirrored) {psnr[2]:.2f} dB "
        f"(seed {seeds[2]})"]
    assert double.stats["starts"]["kept"] == 0 and double.stats["starts"]["steps"] == 6
    assert "starts" not in single.stats


def test_init_from_an_earlier_stage_and_holdout():
    scene = tiny_scene()
    start = perturb_poses(scene.world_from_cam, 0.01, np.random.default_rng(2))
    registered = np.array([True, True, True, True, False, True])
    initial = InitialEstimate(start, registered, K=scene.K, source="run.json")
    method = Nerf.create("default", **REDUCED, init="run.json", holdout_every=3, test_pose_steps=5)
    assert Nerf.reference_needs(method.options) == frozenset()  # another stage's poses: no reference read
    probe = run_probe(scene)
    result = run_on_scene(method, scene, probe=probe, initial=initial)
    # image 4 was not registered by the earlier run; 0 and 3 are held out
    assert result.registered.tolist() == [False, True, True, False, False, True]
    assert np.allclose(result.world_from_cam[result.registered], start[result.registered], atol=1e-5)
    psnr_test = probe.summary()["psnr_test"]
    assert np.isfinite(psnr_test["psnr"]) and psnr_test["views"] == [0, 3]
    assert "psnr_test" not in result.stats


def test_init_stage_without_initial_poses_is_one_line_error():
    from harness.core.errors import HarnessError

    # the runner resolves a method name or a results .json into inputs.initial; without it the method refuses
    for init in ("missing.json", "no-such-method"):
        with pytest.raises(HarnessError, match=f"init={init}"):
            run_on_scene(Barf.create("default", **REDUCED, init=init), tiny_scene())
    wrong = InitialEstimate(np.repeat(np.eye(4)[None], 3, 0), np.ones(3, bool))
    with pytest.raises(HarnessError, match="3 images"):
        run_on_scene(Barf.create("default", **REDUCED, init="sfm"), tiny_scene(), initial=wrong)


def test_object_pivot_orbits_about_the_looked_at_point():
    pose = look_at(np.array([0.0, -4.0, 1.0]), np.zeros(3))
    depth = np.linalg.norm([0.0, -4.0, 1.0])
    corr = PoseCorrections(pose[None], np.zeros(1, bool), np.array([depth]))
    with torch.no_grad():
        corr.xi[0, 3:] = torch.tensor([0.0, 0.2, 0.0])  # rotate about the camera's y axis
    moved = corr.all()[0].detach().double().numpy()
    # the origin stays on the optical axis at the same depth; the centre moved on a sphere
    p_cam = invert_pose(moved) @ np.array([0.0, 0.0, 0.0, 1.0])
    assert np.allclose(p_cam[:3], [0.0, 0.0, depth], atol=1e-5)
    assert np.linalg.norm(moved[:3, 3]) == pytest.approx(depth, abs=1e-5)
    assert not np.allclose(moved[:3, 3], pose[:3, 3], atol=1e-2)


def test_layout_rotation_turns_the_free_centres_about_their_anchor_and_finds_a_tilted_layout():
    """pose_layout: the shared rotation turns the free cameras' centres about the fixed camera (their anchor) and
    leaves every orientation; fitting it alone to a centre layout tilted 3 deg about x brings the centres there.
    The trainer steps it with the poses."""
    rng = np.random.default_rng(0)
    init = np.repeat(np.eye(4)[None], 6, 0)
    init[:, :2, 3] = rng.uniform(-1, 1, (6, 2))  # a forward-facing rig: centres spread in the image plane
    fixed = np.zeros(6, bool)
    fixed[0] = True
    corr = PoseCorrections(init, fixed, layout=True)
    tilt = se3_exp_np(np.array([0, 0, 0, math.radians(3.0), 0, 0]))[:3, :3]
    anchor = init[0, :3, 3]
    target = torch.as_tensor(anchor + (init[:, :3, 3] - anchor) @ tilt.T, dtype=torch.float32)
    opt = torch.optim.Adam([corr.layout], lr=2e-3)
    errors = []
    for _ in range(300):
        err = (corr.all()[:, :3, 3] - target).pow(2).sum(-1).mean()
        errors.append(float(err.detach()))
        opt.zero_grad()
        err.backward()
        opt.step()
    moved = corr.all().detach().double().numpy()
    assert errors[-1] < 1e-3 * errors[0]
    assert np.allclose(moved[:, :3, :3], init[:, :3, :3], atol=1e-6)  # orientations kept
    assert np.allclose(moved[0], init[0], atol=1e-6)  # the fixed camera stays
    assert math.degrees(float(corr.layout.detach().norm())) == pytest.approx(3.0, abs=0.05)

    for layout in (False, True):
        tr = _tiny_trainer(pose_layout=layout)
        assert (tr.poses.layout is not None) == layout
        if layout:
            tr.step()
            assert any(p is tr.poses.layout for g in tr.opt_pose.param_groups for p in g["params"])
            assert float(tr.poses.layout.detach().abs().sum()) > 0  # stepped


def test_grid_level_weights_keep_the_coarsest_level_open():
    from methods.nerf.field import level_weights

    assert torch.allclose(level_weights(0.0, 4), torch.tensor([1.0, 0.0, 0.0, 0.0]))
    assert torch.allclose(level_weights(1.5, 4), torch.tensor([1.0, 1.0, 0.5, 0.0]), atol=1e-6)
    assert torch.allclose(level_weights(3.0, 4), torch.ones(4))


def test_fix_first_pins_the_first_training_camera(monkeypatch):
    import methods.nerf.trainer as trainer_mod

    seen = {}
    real = trainer_mod.NerfTrainer

    class Spy(real):
        def __init__(self, config, images, K, init, train, fixed, *a, **k):
            seen[config["init"]] = fixed.copy()
            super().__init__(config, images, K, init, train, fixed, *a, **k)

    monkeypatch.setattr(trainer_mod, "NerfTrainer", Spy)
    scene = tiny_scene(n=4)
    for init, fix in (("noise", "false"), ("reference", "true")):
        run_on_scene(Barf.create("default", **{**REDUCED, "steps": 2, "init": init, "fix_first": fix}), scene)
    assert seen["noise"].sum() == 0
    assert seen["reference"].tolist() == [True, False, False, False]
    # auto: every camera free under noise (each carries its own perturbation) and identity (held, the first camera
    # ended the worst placed), the first held for known or another run's poses
    for init in ("noise", "identity", "reference"):
        run_on_scene(Barf.create("default", **{**REDUCED, "steps": 2, "init": init}), scene)
    assert seen["noise"].sum() == 0
    assert seen["identity"].sum() == 0
    assert seen["reference"].tolist() == [True, False, False, False]


def test_recording_has_camera_steps_renders_and_curves(tmp_path):
    from harness.app.recording import Recorder, read_rrd_rows

    scene = tiny_scene(n=4)
    path = tmp_path / "barf.rrd"
    with Recorder(path, method="barf") as rec:
        probe = run_probe(scene, rec)
        result = run_on_scene(Barf.create("default", **{**REDUCED, "render_every": 10}, init="noise"), scene, rec,
                              probe)
    rows = read_rrd_rows(path)
    view = 2  # the middle training image
    for entity in ["metrics/eval/barf_rot_deg", "metrics/loss", "metrics/psnr_train", "metrics/c2f_alpha",
                   "metrics/modes/barf_common_deg", "metrics/modes/barf_toe_deg_per_unit",
                   "metrics/modes/barf_remainder_deg", f"render/{view}/rgb", f"render/{view}/depth",
                   "raw/barf/cameras"]:
        assert rows.get(entity, {}).get("step", 0) >= 2, entity
    curve = probe.summary()["curves"]["barf"]
    assert curve["step"] == [0, 10, 20] and all(np.isfinite(curve["barf_rot_deg"]))
    # the last point of the rotation error's split is the returned poses' split
    final = barf_rotation_modes(result.world_from_cam, scene.world_from_cam, result.registered)
    assert curve["barf_toe_deg_per_unit"][-1] == pytest.approx(final["toe_deg_per_unit"], rel=1e-4, abs=1e-6)
    assert [curve[f"barf_{a}_deg"][-1] for a in ("pitch", "yaw", "roll")] == pytest.approx(final["common_deg"],
                                                                                          rel=1e-4, abs=1e-6)
    assert curve["barf_common_deg"][-1] == pytest.approx(np.linalg.norm(final["common_deg"]), rel=1e-4, abs=1e-6)


def test_refinement_lowers_the_pose_error():
    # BARF's noise protocol on the tiny ball (field warm-up at the noisy poses, then a small pose lr): the error
    # of the result against the reference is below that of the noisy start, and the probe's curve says the same
    scene = tiny_scene()
    probe = run_probe(scene)
    method = Barf.create("default", **{**REDUCED, "steps": 100, "log_every": 25}, init="noise", init_noise=0.1,
                         pose_warmup=0.3, lr_pose=5e-3, lr_pose_end=1e-3)
    result = run_on_scene(method, scene, probe=probe)
    noisy = perturb_poses(scene.world_from_cam, 0.1, np.random.default_rng(0))  # the method's start (seed 0)
    rot_start, _ = barf_errors(noisy, scene.world_from_cam)
    rot_end, _ = barf_errors(result.world_from_cam, scene.world_from_cam, result.registered)
    assert rot_end.mean() < 0.9 * rot_start.mean()
    curve = probe.summary()["curves"]["barf"]
    assert curve["step"] == [0, 25, 50, 75, 100]
    assert curve["barf_rot_deg"][0] == pytest.approx(rot_start.mean())
    assert curve["barf_rot_deg"][-1] == pytest.approx(rot_end.mean())


# --------------------------------------------------------------------------------------------------
# issue 5: NDC near/far from the initial poses, pose warm-up, the refine preset


def test_bounds_from_depths_ignores_outliers():
    from methods.nerf.bounds import bounds_from_depths

    rng = np.random.default_rng(0)
    depths = np.concatenate([rng.uniform(4.0, 20.0, 990), [1e-4] * 5, [1e6] * 5, [np.nan, -3.0]])
    near, far = bounds_from_depths(depths, 1.0, 99.0, 0.8, 1.25)
    # 1st / 99th percentiles of U(4, 20) lie within 0.3 of 4 and 20; 0.5 % outliers each side do not reach them
    assert 0.8 * 3.9 < near < 0.8 * 4.4 and 1.25 * 19.6 < far < 1.25 * 20.1
    with pytest.raises(ValueError):
        bounds_from_depths(np.array([1.0, 2.0]))


def test_point_depths_in_front_and_inside_only():
    from methods.nerf.bounds import point_depths

    K = intrinsics_matrix(50.0, 50.0, 49.5, 39.5)[None]
    pose = np.eye(4)[None]
    points = np.array([[0.0, 0.0, 3.0], [0.5, -0.5, 7.0], [0.0, 0.0, -2.0], [100.0, 0.0, 1.0], [np.nan, 0, 1]])
    assert np.allclose(point_depths(points, pose, K, (100, 80)), [3.0, 7.0])
    moved = np.eye(4)
    moved[2, 3] = 1.0  # camera 1 unit forward: depths shrink by 1
    assert np.allclose(point_depths(points[:2], moved[None], K, (100, 80)), [2.0, 6.0])


def test_wide_baseline_pairs_take_the_farthest_camera():
    from methods.nerf.bounds import wide_baseline_pairs

    poses = np.repeat(np.eye(4)[None], 5, 0)
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 3.0, 4.0]
    assert wide_baseline_pairs(poses, np.ones(5, bool), 2) == [(0, 4)]
    usable = np.array([True, True, True, False, False])
    assert wide_baseline_pairs(poses, usable, 3) == [(0, 1), (0, 2)]  # 1: 0 and 2 tie, the first wins


def _shifted_texture_pair(shift_px: int, size: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """Images a, b of a fronto-parallel textured plane seen by cameras at x = 0 and x = baseline: b(u) = a(u + shift)."""
    import cv2

    rng = np.random.default_rng(1)
    big = cv2.resize(rng.uniform(0, 255, (size // 4, size // 2 + 8, 3)).astype(np.float32), (2 * size, size),
                     interpolation=cv2.INTER_CUBIC)
    big = np.clip(big + rng.normal(0, 12, big.shape), 0, 255).astype(np.uint8)
    return big[:, :size].copy(), big[:, shift_px:shift_px + size].copy()


def test_flow_points_triangulate_a_plane_at_its_depth():
    from methods.nerf.bounds import bounds_from_depths, flow_points, point_depths

    f, baseline, shift = 80.0, 0.5, 8
    depth = f * baseline / shift  # 5.0: a point at depth Z moves by f b / Z px between the two cameras
    a, b = _shifted_texture_pair(shift)
    K = np.repeat(intrinsics_matrix(f, f, 47.5, 47.5)[None], 2, 0)
    poses = np.repeat(np.eye(4)[None], 2, 0)
    poses[1, 0, 3] = baseline
    pts = flow_points([a, b], K, poses, np.ones(2, bool), flow_max_side=0, step=4, min_angle_deg=0.5)
    assert len(pts) > 100
    d = point_depths(pts, poses, K, (96, 96))
    assert np.median(np.abs(d - depth)) < 0.05 * depth  # median within 5 % (DIS flow, ~0.4 px)
    near, far = bounds_from_depths(d)
    assert near < depth < far
    # the same pair at twice the baseline: the bounds follow the poses' scale (no reference involved)
    poses[1, 0, 3] = 2 * baseline
    d2 = point_depths(flow_points([a, b], K, poses, np.ones(2, bool), flow_max_side=0), poses, K, (96, 96))
    assert np.median(d2) == pytest.approx(2 * np.median(d), rel=0.02)


def test_pose_warmup_freezes_poses_then_releases_them():
    tr = _tiny_trainer(steps=10)
    tr.cfg = {**tr.cfg, "pose_warmup": 0.5}
    before = tr.current_poses()
    for _ in range(5):
        tr.step()
    assert np.array_equal(before, tr.current_poses())  # 5 of 10 steps: still frozen
    for _ in range(5):
        tr.step()
    moved = np.abs(tr.current_poses() - before).max(axis=(1, 2))
    assert moved[0] == 0 and (moved[1:] > 0).all()  # the gauge camera never moves


def test_a_trainer_built_twice_from_one_seed_repeats_its_numbers():
    """The field's decoder is drawn from the seed too (make_field), not from whatever torch's global generator holds:
    two trainers from one seed take the same steps, whatever was drawn between them; another seed differs."""
    def poses_after_steps(seed_global: int, seed: int = 0):
        torch.manual_seed(seed_global)  # the global generator's state must not matter
        tr = _tiny_trainer(steps=5, seed=seed)
        for _ in range(5):
            tr.step()
        return tr.current_poses()

    assert np.array_equal(poses_after_steps(1), poses_after_steps(2))
    assert not np.array_equal(poses_after_steps(1), poses_after_steps(1, seed=1))


def _ndc_scene(n: int = 4, size: int = 24) -> Scene:
    """A forward-facing scene: cameras on a short line in x looking along +z at a textured plane at depth 6."""
    f = size * 1.0
    K = intrinsics_matrix(f, f, (size - 1) / 2, (size - 1) / 2)
    poses = np.repeat(np.eye(4)[None], n, 0)
    poses[:, 0, 3] = np.linspace(0.0, 0.6, n)
    uv = pixel_grid(size, size).double().numpy()
    images = []
    for T in poses:
        x = (uv[:, 0] - K[0, 2]) / f * 6.0 + T[0, 3]
        y = (uv[:, 1] - K[1, 2]) / f * 6.0
        col = 0.5 + 0.4 * np.stack([np.sin(2.1 * x), np.cos(1.7 * y), np.sin(1.3 * (x + y))], -1)
        images.append((col.reshape(size, size, 3) * 255).astype(np.uint8))
    return Scene(name="tiny-plane", image_names=[f"{i}" for i in range(n)], images=images,
                 K=np.repeat(K[None], n, 0), world_from_cam=poses, provenance=Provenance("generated", "", "exact"),
                 bounds=np.tile([5.0, 7.0], (n, 1)))


def test_ndc_bounds_sources_of_an_init_run():
    from harness.core.errors import HarnessError

    scene = _ndc_scene()
    start = scene.world_from_cam * np.array([1, 1, 1, 3.0])  # the init run's own scale: 3x the reference
    start[:, 3, 3] = 1.0
    plane = np.column_stack([np.random.default_rng(0).uniform(-2, 2, (300, 2)), np.full(300, 18.0)])
    with_points = InitialEstimate(start, np.ones(4, bool), K=scene.K, points=plane, source="pts.json")
    without_points = InitialEstimate(start, np.ones(4, bool), K=scene.K, source="nopts.json")

    def run(initial, **overrides):
        method = Barf.create("refine", **{**REDUCED, "max_size": 24, "space": "ndc", **overrides})
        return run_on_scene(method, scene, initial=initial)

    res = run(with_points, init="pts.json")
    assert res.stats["ndc_bounds_source"] == "points"
    assert 0.7 * 18 < res.stats["ndc_near"] < 18 < res.stats["ndc_far"] < 1.3 * 18  # init's scale, not 6
    res = run(without_points, init="nopts.json")
    assert res.stats["ndc_bounds_source"] == "flow" and res.stats["ndc_near"] < 18 < res.stats["ndc_far"]
    res = run(None, init="identity")  # every camera at the first: near = 1 is the unit, far = infinity
    assert res.stats["ndc_bounds_source"] == "unbounded" and res.stats["ndc_near"] == 1.0
    assert res.stats["ndc_far"] is None
    res = run(None, init="identity", ndc_bounds="scene")  # the dataset's LLFF bounds, asked for
    assert res.stats["ndc_bounds_source"] == "scene" and res.stats["ndc_near"] == pytest.approx(4.5)
    with pytest.raises(HarnessError, match="ndc_bounds=scene"):
        run(with_points, init="pts.json", ndc_bounds="scene")


def test_pose_prior_holds_poses_near_the_init():
    moved = {}
    for prior in (0.0, 1e4):
        tr = _tiny_trainer(steps=8)
        tr.cfg = {**tr.cfg, "pose_prior": prior, "lr_pose": 1e-2, "lr_pose_end": 1e-2}
        for _ in range(8):
            tr.step()
        moved[prior] = float(tr.poses.xi.detach()[1:].norm(dim=-1).mean())
    assert moved[0.0] > 0 and moved[1e4] < 0.5 * moved[0.0]


# --------------------------------------------------------------------------------------------------
# issue 15: occupancy culling, identity start on forward-facing scenes, refinement at the init's resolution


class _BallField(torch.nn.Module):
    """Density 50 inside the ball |x| < 0.3 (colour from the position), 0 outside; the fields' interface."""

    n_c2f = 1

    def forward(self, x: torch.Tensor, alpha: float):
        inside = (x.norm(dim=-1) < 0.3).float()
        return 50.0 * inside, 0.5 + 0.5 * torch.tanh(x)


def test_importance_samples_follow_the_weights():
    # all weight on the sample of bin 3 of 8: the surface it saw lies between samples 2 and 3, so the weight is
    # widened to bins 2..4 and every draw but the uniform share's lands in [2/8, 5/8); uniform weights: even
    w = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [1.0] * 8])
    s = importance_s(w, 400, perturb=True, generator=torch.Generator().manual_seed(0))
    inside = ((s[0] >= 2 / 8) & (s[0] < 5 / 8)).float().mean().item()
    assert inside > 0.98
    assert torch.histc(s[1], 8, 0.0, 1.0).tolist() == [50.0] * 8
    assert bool((s >= 0).all() and (s <= 1).all())
    # no weight at all (an empty ray): the uniform share spreads the draws over the whole interval
    s = importance_s(torch.zeros(1, 4), 8, perturb=False)
    assert torch.allclose(s, (torch.arange(8) + 0.5)[None] / 8)


def test_importance_sampling_finds_the_surface_that_stratified_samples_blur():
    # the same number of samples with gradients (32): 8 stratified + 24 where the first pass saw the ball give
    # depths far closer to a dense (1024-sample) render than 32 stratified ones
    tr = _tiny_trainer()
    tr.field = _BallField()
    idx = torch.arange(tr.h * tr.w) % tr.n
    pix = torch.arange(tr.h * tr.w)

    def render(n_samples, n_importance):
        tr.cfg = {**tr.cfg, "n_samples": n_samples, "n_importance": n_importance}
        return tr.render_rays(tr.uv[pix], idx, tr.poses(idx), tr.intrinsics(idx), False, 1.0)

    dense, stratified, importance = render(1024, 0), render(32, 0), render(8, 24)
    hit = dense["opacity"] > 0.5
    assert int(hit.sum()) >= 10
    err_stratified = (stratified["depth"] - dense["depth"])[hit].abs().mean()
    err_importance = (importance["depth"] - dense["depth"])[hit].abs().mean()
    assert err_importance < 0.3 * err_stratified, (err_importance, err_stratified)


def _ball_depth_at_step(tr, it, **cfg):
    """Depths (H * W,) of every pixel of tr's images (pixel k of image k mod N) at step `it` with cfg merged into
    tr's config, jittered (perturb) from one fixed draw so that two configs compare sample for sample."""
    tr.cfg, tr.it = {**tr.cfg, **cfg}, it
    tr.gen.manual_seed(3)
    idx = torch.arange(tr.h * tr.w) % tr.n
    pix = torch.arange(tr.h * tr.w)
    return tr.render_rays(tr.uv[pix], idx, tr.poses(idx), tr.intrinsics(idx), True, 1.0)["depth"]


def test_importance_from_samples_all_stratified_before_and_follows_the_weights_after():
    # importance_from=0.5 of 10 steps: at step 4 a ray's 8 + 24 samples are 32 stratified (the same depths as
    # n_samples=32 with the same draws); at step 5 the 24 follow the first pass, as with importance_from=0
    tr = _tiny_trainer(steps=10)
    tr.field = _BallField()

    def render(it, **cfg):
        return _ball_depth_at_step(tr, it, **cfg)

    switched = {"n_samples": 8, "n_importance": 24, "importance_from": 0.5}
    before = render(4, **switched)
    assert tr.samples_per_ray() == (32, 0)
    assert torch.equal(before, render(4, n_samples=32, n_importance=0, importance_from=0.0))
    after = render(5, **switched)
    assert tr.samples_per_ray() == (8, 24)
    assert torch.equal(after, render(5, n_samples=8, n_importance=24, importance_from=0.0))
    assert not torch.equal(before, after)


def test_n_samples_late_takes_over_from_samples_late_from_and_not_before():
    # n_samples_late=32 from 0.5 of 10 steps: step 4 renders as n_samples=8 alone, step 5 as n_samples=32 (the
    # same draws), and the finer quadrature is nearer a dense render's depth on the ball
    tr = _tiny_trainer(steps=10)
    tr.field = _BallField()

    def render(it, **cfg):
        return _ball_depth_at_step(tr, it, n_importance=0, **cfg)

    late = {"n_samples": 8, "n_samples_late": 32, "samples_late_from": 0.5}
    before = render(4, **late)
    assert tr.samples_per_ray() == (8, 0)
    assert torch.equal(before, render(4, n_samples=8, n_samples_late=0))
    after = render(5, **late)
    assert tr.samples_per_ray() == (32, 0)
    assert torch.equal(after, render(5, n_samples=32, n_samples_late=0))
    dense = render(5, n_samples=1024, n_samples_late=0)
    hit = dense > 0
    assert (after - dense)[hit].abs().mean() < (before - dense)[hit].abs().mean()


def test_rays_that_miss_the_box_have_no_depth():
    # the ball field in a 1.5 box seen from ~9 away: the corner rays miss the box; their depth is 0 (a DepthImage's
    # "no data"), the others' lies within the box's depth range, so a render's depth colour map spans the object
    tr = _tiny_trainer()
    tr.field = _BallField()
    tr.poses = PoseCorrections(orbit_poses(4, radius=8.0), np.zeros(4, bool))
    _, depth = tr.render_image(0)
    missed = depth == 0
    assert missed.any() and not missed.all()
    distance = 8.0 * math.sqrt(1 + 0.6 ** 2)
    assert depth[~missed].min() > distance - 1.5 * math.sqrt(3) and depth[~missed].max() < distance + 1.5 * math.sqrt(3)


def test_occupancy_grid_marks_only_empty_cells_empty():
    from methods.nerf.occupancy import OccupancyGrid

    grid = OccupancyGrid(16, 0.01, lambda x: torch.full_like(x[:, 0], 0.1), torch.device("cpu"), seed=0)
    assert grid.occupied_fraction() == 1.0  # nothing culled before the first refresh
    grid.refresh(lambda x: _BallField()(x, 1.0)[0])
    pts = torch.tensor([[0.0, 0.0, 0.0], [0.25, 0.0, 0.0], [0.9, 0.9, 0.9], [-0.8, 0.1, 0.5], [5.0, 5.0, 5.0]])
    assert grid.mask(pts).tolist() == [True, True, False, False, False]  # outside the cube: clamped to a corner
    # the ball's cells plus a one-cell dilation: a small share of the cube
    assert 0.005 < grid.occupied_fraction() < 0.1


def test_occupancy_culling_renders_the_same_as_evaluating_every_sample():
    tr = _tiny_trainer()
    tr.cfg = {**tr.cfg, "occupancy": True, "occupancy_resolution": 32, "occupancy_threshold": 1e-4,
              "occupancy_start": 0.0, "occupancy_every": 4}
    from methods.nerf.occupancy import OccupancyGrid

    tr.field = _BallField()
    tr.occupancy = OccupancyGrid(32, 1e-4, tr._sample_spacing, tr.device, seed=0)
    idx = torch.arange(tr.h * tr.w) % tr.n
    pix = torch.arange(tr.h * tr.w)
    poses = tr.poses(idx)
    full = tr.render_rays(tr.uv[pix], idx, poses, tr.intrinsics(idx), False, 1.0)
    tr._update_occupancy()
    assert tr.occupancy_active
    drawn, evaluated = tr.samples_drawn, tr.samples_evaluated
    culled = tr.render_rays(tr.uv[pix], idx, poses, tr.intrinsics(idx), False, 1.0)
    assert tr.samples_evaluated - evaluated < 0.2 * (tr.samples_drawn - drawn)  # most samples were skipped
    assert torch.allclose(full["rgb"], culled["rgb"], atol=1e-6)  # ...and they held nothing


def test_blurred_targets_fall_to_the_images():
    tr = _tiny_trainer(steps=10)
    tr.cfg = {**tr.cfg, "blur_start": 2.0, "blur_end": 0.5}
    tr.blur_sigmas, tr.blurred = tr._blur_pyramid(tr.images.view(tr.n, tr.h, tr.w, 3).numpy(), 2.0)
    assert tr.blur_sigmas == [2.0, 1.0, 0.5, 0.0]
    idx, pix = torch.arange(4), torch.tensor([0, 30, 70, 143])
    sharp = tr.images[idx, pix]
    assert torch.allclose(tr.targets(idx, pix), tr.blurred[0, idx, pix])  # step 0: the most blurred level
    tr.it = 2  # sigma 2 * (1 - 0.2 / 0.5) = 1.2: between the 2 px and 1 px levels
    assert tr.blur_sigma() == pytest.approx(1.2)
    assert torch.allclose(tr.targets(idx, pix), 0.2 * tr.blurred[0, idx, pix] + 0.8 * tr.blurred[1, idx, pix])
    tr.it = 5
    assert torch.equal(tr.targets(idx, pix), sharp)  # from blur_end on: the images themselves
    # blurring lowers the contrast of random pixels
    assert tr.blurred[0].std() < 0.5 * tr.images.std()


def _rotation_scene(n: int = 6, size: int = 24, max_deg: float = 6.0, seed: int = 0) -> Scene:
    """Cameras at one centre, turned by up to max_deg about x and y (less about z), seeing a colour pattern at
    infinity: a capture that identity (every camera at the first) starts from with rotation errors only."""
    from harness.core.geometry import so3_exp

    rng = np.random.default_rng(seed)
    f = float(size)
    K = intrinsics_matrix(f, f, (size - 1) / 2, (size - 1) / 2)
    poses = np.repeat(np.eye(4)[None], n, 0)
    for i in range(1, n):
        poses[i, :3, :3] = so3_exp(np.radians(rng.uniform(-max_deg, max_deg, 3)) * np.array([1.0, 1.0, 0.3]))
    uv = pixel_grid(size, size).double().numpy()
    d_cam = np.column_stack([(uv[:, 0] - K[0, 2]) / f, (uv[:, 1] - K[1, 2]) / f, np.ones(len(uv))])
    images = []
    for T in poses:
        d = d_cam @ T[:3, :3].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        col = 0.5 + 0.4 * np.stack([np.sin(7 * d[:, 0] + 2 * d[:, 1]), np.cos(6 * d[:, 1]),
                                    np.sin(5 * (d[:, 0] - d[:, 1]))], -1)
        images.append((col.reshape(size, size, 3) * 255).astype(np.uint8))
    return Scene(name="tiny-pan", image_names=[str(i) for i in range(n)], images=images, K=np.repeat(K[None], n, 0),
                 world_from_cam=poses, provenance=Provenance("generated", "", "exact"))


def test_identity_start_in_ndc_lowers_the_rotation_error():
    # init=identity, space=ndc: near = 1, far = infinity (no bounds given, none read); the cameras' rotations
    # relative to the first (the frame identity means; every camera is free under identity, so the error is
    # measured gauge-free, relative to camera 0) come down from the identity start. Seed 0, 100 steps: 5.5 ->
    # 0.38 deg mean (2.04 with fix_first=true); the test asks for below 0.6 x the start
    from harness.core.metrics import relative_rotation_errors

    scene = _rotation_scene()
    method = Barf.create("default", **{**REDUCED, "max_size": 0, "steps": 100, "n_rays": 256, "n_samples": 8,
                                       "grid_resolutions": [8, 16, 32], "lr_pose": 5e-3, "lr_pose_end": 1e-3},
                         space="ndc", init="identity")
    result = run_on_scene(method, scene)
    assert result.stats["ndc_bounds_source"] == "unbounded" and result.stats["ndc_far"] is None
    assert result.stats["fix_first"] is False
    ref, n = scene.world_from_cam, len(scene.world_from_cam)
    # the pairs (0, j) lead relative_rotation_errors' np.triu_indices order
    start = relative_rotation_errors(np.repeat(np.eye(4)[None], n, 0), ref)[: n - 1]
    end = relative_rotation_errors(result.world_from_cam, ref)[: n - 1]
    assert end.mean() < 0.6 * start.mean()


def test_auto_max_size_trains_ndc_at_200_px():
    """max_size left at none: a forward-facing run (ndc) trains on images area-downsampled to 200 px on the long
    side (AUTO_BY_SPACE), and says so in its stats; a set max_size is kept."""
    scene = _rotation_scene(n=3, size=240)
    for max_size, size in ((None, 200), (60, 60)):
        method = Barf.create("default", **{**REDUCED, "max_size": max_size, "steps": 2, "n_rays": 32,
                                           "n_samples": 4}, space="ndc", init="identity")
        result = run_on_scene(method, scene)
        assert result.stats["max_size"] == (200 if max_size is None else max_size)
        assert result.stats["train_size"] == [size, size]


def test_a_methods_own_auto_reaches_the_trainer():
    """Barf.auto_by_space (the field lr at 1.5x its start after the starts, in ndc) is what a run trains with, and
    says so in its stats; NeRF-- keeps AUTO_BY_SPACE's 1.0 (stop 32: at 1.5 it diverged on fern)."""
    scene = _rotation_scene(n=3, size=40)
    for cls, floor in ((Barf, 1.5), (NerfMM, 1.0)):
        method = cls.create("default", **{**REDUCED, "max_size": 0, "steps": 2, "n_rays": 32, "n_samples": 4},
                            space="ndc", init="identity")
        assert run_on_scene(method, scene).stats["lr_field_floor"] == floor


class _ScaledBall(_BallField):
    def __init__(self, factor: float):
        super().__init__()
        self.factor = factor

    def forward(self, x: torch.Tensor, alpha: float):
        sigma, rgb = super().forward(x, alpha)
        return self.factor * sigma, rgb


def test_ndc_density_scale_is_the_unit_of_the_rendering_intervals():
    # opacity = 1 - exp(-sigma delta): measuring delta in units of near / 16 must render like 16x the density in
    # near units (the unit the tiny preset's fern runs were tuned at; methods/nerf/method.py ndc_density_scale)
    n, h, w = 2, 8, 8
    images = np.full((n, h, w, 3), 0.5, np.float32)
    K = np.repeat(intrinsics_matrix(10.0, 10.0, 3.5, 3.5)[None], n, 0)
    poses = np.repeat(np.eye(4)[None], n, 0)
    renders = {}
    # density 0.5 inside the ball: far from opaque in near units, so the unit shows in the opacity
    for scale, factor in ((16.0, 0.01), (1.0, 0.16), (1.0, 0.01)):
        cfg = Barf.resolve("default", {"n_rays": 64, "n_samples": 16, "grid_resolutions": [4, 8],
                                       "ndc_density_scale": scale}).to_dict()
        space = Space("ndc", near=1.0, far=4.0, ref_from_world=torch.eye(4), focal=10.0, width=w, height=h)
        tr = NerfTrainer(cfg, images, K, poses, np.ones(n, bool), np.ones(n, bool), space, "cpu", 0, False, False,
                         False)
        tr.field = _ScaledBall(factor)
        idx = torch.zeros(h * w, dtype=torch.long)
        pix = torch.arange(h * w)
        renders[(scale, factor)] = tr.render_rays(tr.uv[pix], idx, tr.poses(idx), tr.intrinsics(idx), False, 1.0)
    a, b, unit = renders[(16.0, 0.01)], renders[(1.0, 0.16)], renders[(1.0, 0.01)]
    assert torch.allclose(a["opacity"], b["opacity"], atol=1e-6) and torch.allclose(a["rgb"], b["rgb"], atol=1e-6)
    assert a["opacity"].max() > unit["opacity"].max() + 0.2  # and the unit does change what is rendered


def test_space_auto_picks_ndc_for_forward_facing_captures_only():
    from harness.core.geometry import so3_exp
    from methods.nerf.method import choose_space

    n = 12
    orbit = orbit_poses(n)  # cameras all around an object
    assert choose_space("identity", True, np.repeat(np.eye(4)[None], n, 0))[0] == "ndc"  # LLFF bounds
    # identity without LLFF bounds (synthetic-forward): still ndc, a box would sit on the cameras themselves
    assert choose_space("identity", False, np.repeat(np.eye(4)[None], n, 0))[0] == "ndc"
    assert choose_space("reference", True, orbit)[0] == "ndc"  # LLFF bounds with the dataset's frame
    assert choose_space("noise", False, orbit)[0] == "box"  # Blender: no bounds
    assert choose_space("sfm", False, orbit)[0] == "box"
    forward = np.repeat(np.eye(4)[None], n, 0)
    for k in range(n):  # a hand-held forward capture: axes within ~10 deg, centres on a small plane
        forward[k, :3, :3] = so3_exp(np.radians([5.0 * np.sin(k), 5.0 * np.cos(k), 1.0]))
        forward[k, :3, 3] = [0.1 * np.cos(k), 0.1 * np.sin(k), 0.0]
    kind, why = choose_space("sfm", False, forward)
    assert kind == "ndc" and "within" in why
    half = orbit[: n // 2]  # half an orbit: axes 150 deg apart
    assert choose_space("transnet", False, half)[0] == "box"
