"""Tests of the pycolmap baselines (methods/colmap.py): conversions, and full runs on synthetic and real scenes."""

from __future__ import annotations

import numpy as np
import pytest

from datasets.llff import load as load_llff
from datasets.strecha import load as load_strecha
from harness.core.geometry import (
    intrinsics_matrix,
    invert_pose,
    make_pose,
    so3_exp,
    world_from_cam_from_cam_from_world,
)
from harness.core.method import run_on_scene
from harness.core.metrics import evaluate_poses, relative_rotation_errors
from harness.core.scene import Provenance, Scene
from tests.conftest import require_data

pycolmap = pytest.importorskip("pycolmap")

from methods.colmap import (  # noqa: E402
    ColmapGlobal,
    ColmapIncremental,
    _group_by_intrinsics,
    colmap_params_from_K,
    world_from_cam_from_rigid3d,
)

METHODS = [ColmapIncremental, ColmapGlobal]


# --------------------------------------------------------------------------------------------------
# Pure conversions


def test_colmap_params_shift_principal_point_by_half_pixel():
    K = intrinsics_matrix(500.0, 510.0, 159.5, 119.5)
    np.testing.assert_allclose(colmap_params_from_K(K), [500.0, 510.0, 160.0, 120.0])


def test_rigid3d_conversion_inverts_cam_from_world():
    rng = np.random.default_rng(0)
    R = so3_exp(rng.normal(size=3))
    t = rng.normal(size=3)
    rigid = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
    expected = world_from_cam_from_cam_from_world(R, t)
    np.testing.assert_allclose(world_from_cam_from_rigid3d(rigid), expected, atol=1e-12)
    np.testing.assert_allclose(invert_pose(expected), make_pose(R, t), atol=1e-12)


def test_group_by_intrinsics_one_group_per_distinct_K_and_size():
    K1 = intrinsics_matrix(500, 500, 160, 120)
    K2 = intrinsics_matrix(600, 600, 160, 120)
    K = np.stack([K1, K2, K1, K1])
    sizes = [(320, 240), (320, 240), (320, 240), (640, 480)]
    assert _group_by_intrinsics(K, sizes) == [[0, 2], [1], [3]]


@pytest.mark.parametrize("cls", METHODS)
def test_presets_share_the_default_keys(cls):
    assert "default" in cls.presets and "fast" in cls.presets
    default = cls.resolve("default").to_dict()
    for name in cls.presets:
        preset = cls.resolve(name).to_dict()  # presets are partial overrides of the options' defaults
        assert set(preset) == set(default)
        assert all(type(preset[k]) is type(default[k]) for k in preset)


# --------------------------------------------------------------------------------------------------
# Synthetic scene


@pytest.fixture(scope="module")
def synthetic_scene() -> Scene:
    from datasets.synthetic import load

    return load(trajectory="forward", n_views=8, width=320, height=240)


def _recorder(tmp_path, method: str):
    from harness.app.recording import Recorder

    return Recorder(tmp_path / f"{method}.rrd", method=method)


@pytest.mark.parametrize("cls", METHODS)
def test_synthetic_scene_all_registered_and_accurate(cls, synthetic_scene, tmp_path):
    rec = _recorder(tmp_path, cls.name)
    result = run_on_scene(cls.create("fast"), synthetic_scene, rec)
    if rec is not None:
        rec.close()
        from rerun.chunk import RrdReader

        entities = {c.entity_path for c in RrdReader(tmp_path / f"{cls.name}.rrd").stream()}
        for entity in [f"/raw/{cls.name}/points", f"/raw/{cls.name}/cameras", "/metrics/reproj_error_px", "/images/0/keypoints"]:
            assert entity in entities, sorted(entities)
    n = len(synthetic_scene.images)
    assert result.registered.all(), f"{cls.name}: registered {result.registered.sum()}/{n}"
    err = evaluate_poses(result.world_from_cam, synthetic_scene.world_from_cam, result.registered)
    # Measured 0.66-0.79 % on synthetic-forward (8 views, 320x240).
    assert err["ate_rel"] < 0.015, err
    # The aligned rotation error (about 0.3 deg here) is dominated by the centre-only Sim(3) fit on a small
    # baseline; relative rotations need no alignment and measure the estimate itself (measured <= 0.05 deg).
    assert np.mean(relative_rotation_errors(result.world_from_cam, synthetic_scene.world_from_cam)) < 0.1
    assert result.points.shape[1] == 3 and len(result.points) == len(result.point_colors) > 100
    assert result.point_colors.dtype == np.uint8
    assert 0.0 < result.stats["mean_reproj_error_px"] < 1.0
    assert result.stats["n_models"] >= 1
    assert set(result.time_s) == {"features", "matching", "mapping"}


@pytest.mark.parametrize("cls", METHODS)
def test_tracks_reproject_and_model_files_are_kept(cls, synthetic_scene):
    """tracks: every observation of every point (harness pixels), within a few px of its point's projection;
    artifacts: COLMAP's own text model, readable by pycolmap, with the same number of points."""
    result = run_on_scene(cls.create("fast"), synthetic_scene)
    tracks = result.tracks
    assert tracks.shape[1] == 4 and len(tracks) >= 2 * len(result.points)
    point, image = tracks[:, 0].astype(int), tracks[:, 1].astype(int)
    assert set(point) == set(range(len(result.points))) and result.registered[image].all()
    cam_from_world = invert_pose(result.world_from_cam[image])
    p = np.einsum("mij,mj->mi", cam_from_world[:, :3, :3], result.points[point]) + cam_from_world[:, :3, 3]
    uv = np.einsum("mij,mj->mi", result.K[image], p)
    e = np.linalg.norm(uv[:, :2] / uv[:, 2:3] - tracks[:, 2:4], axis=1)
    assert np.median(e) < 1.0 and np.percentile(e, 99) < 4.0
    names = set(result.artifacts)
    assert {"colmap_model/cameras.txt", "colmap_model/images.txt", "colmap_model/points3D.txt"} <= names
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as folder:
        for name, data in result.artifacts.items():
            (Path(folder) / Path(name).name).write_bytes(data)
        model = pycolmap.Reconstruction(folder)
    assert model.num_points3D() == len(result.points) and model.num_reg_images() == result.registered.sum()
    # images under the scene's names, each at its scene index's pose (the workspace's 00000.png names stay inside)
    for image in model.images.values():
        i = synthetic_scene.image_names.index(image.name)
        centre = image.projection_center()
        assert np.allclose(centre, result.world_from_cam[i][:3, 3], atol=1e-6)


def test_selected_pairs_are_the_ones_matched(synthetic_scene):
    """pairs=sequential: COLMAP matches exactly the pairs methods.sfm.pairs selects (match_image_pairs)."""
    from methods.sfm.pairs import select_pairs

    options = ColmapIncremental.resolve("fast", {"pairs": "sequential", "pairs_window": 2, "pairs_retrieval": 1})
    expected = select_pairs(synthetic_scene.images, options)
    assert len(expected) < 28
    result = run_on_scene(ColmapIncremental(options), synthetic_scene)
    assert result.stats["n_matched_pairs"] == len(expected)
    assert 0 < result.stats["n_verified_pairs"] <= len(expected)
    assert result.registered.all()


@pytest.mark.parametrize("cls", METHODS)
def test_same_seed_gives_same_poses(cls, synthetic_scene):
    # All cores: image ids must not depend on thread timing (they did before images were imported first).
    a = run_on_scene(cls.create("fast", seed=3), synthetic_scene)
    b = run_on_scene(cls.create("fast", seed=3), synthetic_scene)
    np.testing.assert_array_equal(a.registered, b.registered)
    np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-9, equal_nan=True)


def test_one_camera_per_distinct_K_and_intrinsics_stay_fixed(synthetic_scene):
    scene = synthetic_scene.subset(range(len(synthetic_scene.images)))
    # A 1e-3 px change keeps the images consistent but must give a second COLMAP camera.
    scene.K = scene.K.copy()
    scene.K[1::2, 0, 0] += 1e-3
    result = run_on_scene(ColmapIncremental.create("fast"), scene)
    assert result.registered.all()
    assert result.stats["n_cameras"] == 2
    np.testing.assert_allclose(result.K, scene.K, atol=1e-9)


def _blank_scene(n: int = 4) -> Scene:
    """n uniform grey 160 x 120 images: no features, so COLMAP reconstructs nothing (and quickly)."""
    images = [np.full((120, 160, 3), 128, np.uint8) for _ in range(n)]
    K = np.repeat(intrinsics_matrix(150, 150, 79.5, 59.5)[None], n, 0)
    return Scene("blank", [f"{i}.png" for i in range(n)], images, K, None, Provenance("test", "", "none"))


@pytest.mark.parametrize("cls", METHODS)
def test_featureless_images_give_empty_result_not_exception(cls):
    result = run_on_scene(cls.create("fast"), _blank_scene())
    assert not result.registered.any()
    assert np.isnan(result.world_from_cam).all()
    assert result.stats["n_models"] == 0 and "failure" in result.stats


# --------------------------------------------------------------------------------------------------
# Temporary workspace (issue 16)


@pytest.mark.parametrize("cls,mapper", [(ColmapIncremental, "incremental_mapping"), (ColmapGlobal, "global_mapping")])
def test_ctrl_c_during_mapping_leaves_no_temporary_folder(cls, mapper, tmp_path, monkeypatch):
    import os
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    during = []

    def interrupted(*args, **kwargs):
        during.extend(p.name for p in tmp_path.glob("pose-harness-tmp-*"))
        raise KeyboardInterrupt

    monkeypatch.setattr(pycolmap, mapper, interrupted)
    level = pycolmap.logging.minloglevel
    with pytest.raises(KeyboardInterrupt):
        run_on_scene(cls.create("fast"), _blank_scene())
    assert len(during) == 1 and during[0].startswith(f"pose-harness-tmp-colmap-{os.getpid()}-"), during
    assert not list(tmp_path.glob("pose-harness-tmp-*"))
    assert pycolmap.logging.minloglevel == level


def test_exception_before_mapping_leaves_no_temporary_folder(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))

    def broken(*args, **kwargs):
        raise RuntimeError("extraction failed")

    monkeypatch.setattr(pycolmap, "extract_features", broken)
    with pytest.raises(RuntimeError, match="extraction failed"):
        run_on_scene(ColmapIncremental.create("fast"), _blank_scene())
    assert not list(tmp_path.glob("pose-harness-tmp-*"))


@pytest.mark.parametrize("cls", METHODS)
def test_reads_no_reference_and_needs_two_images(cls):
    for name in cls.presets:
        assert cls.reference_needs(cls.resolve(name)) == frozenset()
    assert cls.min_images == 2


# --------------------------------------------------------------------------------------------------
# Real data (shared data root)


@pytest.mark.real_data
@pytest.mark.slow
@pytest.mark.parametrize("cls", METHODS)
def test_fern_registers_all_with_small_rotation_error(cls):
    scene = load_llff(require_data("nerf_llff_data/fern"))
    result = run_on_scene(cls.create("default"), scene)
    assert result.registered.sum() == 20
    err = evaluate_poses(result.world_from_cam, scene.world_from_cam, result.registered)
    # The reference is itself COLMAP (full resolution), so agreement is limited by that, not by exactness.
    assert err["rot_err_deg"] < 1.0, err
    assert err["ate_rel"] < 0.03, err


@pytest.mark.real_data
@pytest.mark.slow
@pytest.mark.parametrize("cls", METHODS)
def test_fountain_metric_ate_few_millimetres(cls):
    scene = load_strecha(require_data("strecha/fountain-P11"))
    result = run_on_scene(cls.create("default"), scene)
    assert result.registered.sum() == 11
    err = evaluate_poses(result.world_from_cam, scene.world_from_cam, result.registered)
    assert err["ate_rmse"] < 0.01, err  # metres; the camera centres span about 10 m
    assert err["rot_err_deg"] < 0.2, err
