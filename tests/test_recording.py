"""Recorder: layout, timelines, blueprint, size, no-op mode and readability of unfinished files."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun")

from harness.core.geometry import intrinsics_matrix, look_at  # noqa: E402
from harness.app.recording import Recorder, read_rrd_rows, repair_rrd  # noqa: E402
from methods.flow.visual import flow_to_rgb, log_flow, log_pair  # noqa: E402
from methods.sfm.visual import log_matches  # noqa: E402
from harness.core.scene import Provenance, Scene  # noqa: E402

PROJECT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def strict_mode():
    """Wrong archetype usage raises instead of warning."""
    before = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(before)


def fake_scene(n: int = 3, w: int = 64, h: int = 48, seed: int = 0, texture: str = "smooth") -> Scene:
    """n cameras on a circle looking at the origin, random images (smooth gradients or white noise)."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    poses = np.stack([look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 1.0]), np.zeros(3)) for a in angles])
    K = np.stack([intrinsics_matrix(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2)] * n)
    if texture == "noise":
        images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]
    else:
        yy, xx = np.mgrid[0:h, 0:w]
        images = [
            np.stack([(xx * 255 // w + 40 * k) % 256, yy * 255 // h, np.full_like(xx, 30 * k)], -1).astype(np.uint8)
            for k in range(n)
        ]
    return Scene(
        name="fake",
        image_names=[f"{i:03d}.png" for i in range(n)],
        images=images,
        K=K,
        world_from_cam=poses,
        provenance=Provenance(format="synthetic", path="", pose_quality="exact"),
        points=rng.normal(size=(50, 3)),
    )


def write_small_recording(path: Path | None, n_steps: int = 7, **kwargs) -> Recorder:
    scene = fake_scene()
    rec = Recorder(path, method="sfm", **kwargs)
    with rec:
        rec.log_config({"n_features": 500, "init": "identity"})
        rec.log_scene(scene)
        sizes = [scene.image_size(i) for i in range(scene.n_images)]
        for i in range(scene.n_images):
            rec.set_frame(i)
            rec.log_cameras(scene.world_from_cam, scene.K, sizes, np.arange(scene.n_images) <= i)
        uv = np.random.default_rng(1).uniform(0, 40, (30, 2))
        rec.log_keypoints(0, uv)
        log_matches(rec, 0, 1, scene.images[0], scene.images[1], uv, uv + 3.0, np.arange(30) % 3 > 0, "ransac")
        log_matches(rec, 0, 1, scene.images[0], scene.images[1], uv, uv + 3.0, None, "raw")
        flow = np.zeros((48, 64, 2), np.float32)
        flow[..., 0] = 2.0
        log_flow(rec, 0, 1, flow, image=scene.images[0])
        for s in range(n_steps):
            rec.set_step(s)
            rec.log_scalar("loss", 1.0 / (s + 1))
            estimate = scene.world_from_cam.copy()
            estimate[1:, :3, 3] += 0.01 * s
            registered = np.array([True, True, s > 2])
            rec.log_cameras(estimate, scene.K, sizes, registered)
        rec.log_points(scene.points, np.full((50, 3), 200, np.uint8))
        rec.log_image("render/0/rgb", scene.images[0])
        rec.log_depth("render/0/depth", np.full((48, 64), 3.0, np.float32))
        rec.log_text("done", level="info")
        rec.log_result_summary({"ate_rmse": 0.01, "n_registered": 3, "auc_rot_5": None})
    return rec


def test_layout_and_timelines(tmp_path):
    path = tmp_path / "run.rrd"
    write_small_recording(path, n_steps=7)
    rows = read_rrd_rows(path)
    for entity in [
        "world", "world/gt/cam_0", "world/gt/cam_2", "world/gt/trajectory", "world/gt/points",
        "world/sfm/aligned/cameras", "world/sfm/aligned/errors", "world/sfm/aligned/trajectory",
        "raw", "raw/sfm/cameras", "raw/sfm/trajectory", "raw/sfm/points",
        "images/0", "images/2", "images/0/keypoints", "matches/0_1", "matches/0_1/ransac", "matches/0_1/raw",
        "flow/0_1", "flow/0_1/arrows", "flow/0_1/image", "render/0/rgb", "render/0/depth",
        "metrics/loss", "log", "config", "summary",
    ]:  # fmt: skip
        assert entity in rows, f"{entity} missing; have {sorted(rows)}"
    assert rows["world"] == {"static": 1} and rows["raw"] == {"static": 1}
    assert rows["world/gt/cam_0"].get("static") == 1 and "frame" not in rows["world/gt/cam_0"]
    assert rows["images/0"] == {"static": 1}
    assert rows["metrics/loss"]["step"] == 7
    # the method's frame: one row per estimate, all cameras in it (3 along frame, then 7 along step; frame is sticky)
    assert rows["raw/sfm/cameras"]["frame"] == 3 + 7
    assert rows["raw/sfm/cameras"]["step"] == 7
    # the comparison needs 3 registered cameras: frame 2; then a Clear at step 0 (cam_2 unregistered for s <= 2)
    # and the 4 steps with all three
    assert rows["world/sfm/aligned/cameras"]["frame"] == 1 + 1 + 4
    assert rows["world/sfm/aligned/cameras"]["step"] == 1 + 4
    assert rows["world/sfm/aligned/errors"]["step"] == 1 + 4
    assert rows["raw/sfm/trajectory"]["step"] == 7
    assert rows["matches/0_1"] == {"static": 1}  # side-by-side image once per pair
    assert not [e for e in rows if e.startswith("world/sfm/cam_") or e.startswith("raw/sfm/cam_")]


def test_blueprint_is_in_the_file(tmp_path):
    path = tmp_path / "run.rrd"
    write_small_recording(path)
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    assert reader.recordings()[0].application_id == "pose-harness"
    blueprints = reader.blueprints()
    assert len(blueprints) >= 1
    chunks = reader.stream(store=blueprints[-1]).to_chunks()
    view_paths = {c.entity_path for c in chunks if "/view/" in c.entity_path}
    # 3D + metrics + 1 image view per input image + flow + matches + render rgb/depth + log + config/summary.
    assert len(view_paths) >= 2 + 3 + 1 + 1 + 2 + 1 + 2


def test_pose_round_trip_float32(tmp_path):
    """The Transform3D read back is world_from_cam (parent-from-child) to float32 precision."""
    path = tmp_path / "run.rrd"
    scene = fake_scene()
    with Recorder(path, method="m") as rec:
        rec.log_scene(scene)
    from rerun.chunk import RrdReader

    (chunk,) = [c for c in RrdReader(path).stream() if c.entity_path == "/world/gt/cam_1" and c.is_static]
    batch = chunk.to_record_batch()
    names = batch.schema.names
    t = np.asarray(batch.column(names.index("Transform3D:translation")).to_pylist()[0], dtype=np.float64)
    m = np.asarray(batch.column(names.index("Transform3D:mat3x3")).to_pylist()[0], dtype=np.float64)
    rel = batch.column(names.index("Transform3D:relation")).to_pylist()[0]
    np.testing.assert_allclose(t.ravel(), scene.world_from_cam[1, :3, 3], atol=1e-6)
    # Rerun's Mat3x3 is column-major.
    np.testing.assert_allclose(m.reshape(3, 3).T, scene.world_from_cam[1, :3, :3], atol=1e-6)
    assert rel == [rr.TransformRelation.ParentFromChild.value] or rel == rr.TransformRelation.ParentFromChild.value


def test_shared_recording_id_and_overlay(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    for path, method in [(a, "sfm"), (b, "colmap")]:
        with Recorder(path, method=method, recording_id="bench-1", overlay=True) as rec:
            rec.log_scene(fake_scene())
            rec.set_step(0)
            rec.log_scalar("loss", 1.0)
            rec.log_image("render/0/rgb", np.zeros((8, 8, 3), np.uint8))
    from rerun.chunk import RrdReader

    assert RrdReader(a).recordings()[0].recording_id == RrdReader(b).recordings()[0].recording_id == "bench-1"
    assert "metrics/sfm/loss" in read_rrd_rows(a) and "metrics/colmap/loss" in read_rrd_rows(b)
    assert "render/colmap/0/rgb" in read_rrd_rows(b)


def test_default_recording_ids_differ(tmp_path):
    ids = {Recorder(None, method="m").recording_id for _ in range(3)}
    assert len(ids) == 3


def test_none_path_is_a_no_op(tmp_path):
    rec = write_small_recording(None)
    assert not rec.enabled
    assert list(tmp_path.iterdir()) == []
    # ...and it never imports the SDK (or OpenCV), so it costs nothing.
    script = (
        "import sys, numpy as np; from harness.app.recording import Recorder; from methods.flow.visual import log_flow; "
        "r = Recorder(None, method='m'); r.set_step(1); r.log_scalar('a', 1); log_flow(r, 0, 1, np.zeros((4, 4, 2))); "
        "r.close(); "
        "print('rerun' in sys.modules, 'cv2' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=PROJECT, capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["False", "False"], out.stderr


def test_gt_name_is_reserved():
    with pytest.raises(ValueError):
        Recorder(None, method="gt")


def test_flushed_file_is_readable_before_close(tmp_path):
    """A run that is killed after a flush (no close, no footer) leaves a readable file."""
    path = tmp_path / "partial.rrd"
    script = textwrap.dedent(
        f"""
        import os, numpy as np, rerun as rr
        rr.set_strict_mode(True)
        from harness.app.recording import Recorder
        rec = Recorder({str(path)!r}, method="m")
        for s in range(5):
            rec.set_step(s)
            rec.log_scalar("loss", float(s))
        rec.flush()
        os._exit(0)   # like SIGKILL: no close(), no atexit, no footer
        """
    )
    subprocess.run([sys.executable, "-c", script], cwd=PROJECT, check=True, timeout=120)
    rows = read_rrd_rows(path)
    assert rows["metrics/loss"]["step"] == 5
    assert rows["world"] == {"static": 1}


def test_keyboard_interrupt_closes_the_file(tmp_path):
    """Ctrl-C inside `with Recorder(...)` still writes a complete file with footer."""
    path = tmp_path / "interrupted.rrd"
    with pytest.raises(KeyboardInterrupt):
        with Recorder(path, method="m") as rec:
            rec.set_step(0)
            rec.log_scalar("loss", 1.0)
            raise KeyboardInterrupt
    from rerun.chunk import RrdReader

    store = RrdReader(path).store()  # needs the footer/manifest
    assert len(store) > 0
    assert read_rrd_rows(path)["metrics/loss"]["step"] == 1


def test_truncated_file_can_be_repaired(tmp_path):
    path = tmp_path / "full.rrd"
    write_small_recording(path, n_steps=3)
    data = path.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    fixed = tmp_path / "fixed.rrd"
    repair_rrd(cut, fixed)
    rows = read_rrd_rows(fixed)
    assert "world" in rows and "images/0" in rows


def test_flow_colours():
    flow = np.zeros((4, 8, 2), np.float32)
    flow[:, :4, 0] = 5.0  # right -> hue 0 (red)
    flow[:, 4:, 1] = 5.0  # down -> hue 90 deg (yellow-green in HSV)
    flow[0, 0] = np.nan
    rgb = flow_to_rgb(flow)
    assert rgb.dtype == np.uint8 and rgb.shape == (4, 8, 3)
    np.testing.assert_array_equal(rgb[1, 1], [255, 0, 0])
    assert rgb[1, 5, 1] == 255 and rgb[1, 5, 2] == 0 and 120 <= rgb[1, 5, 0] <= 135
    np.testing.assert_array_equal(rgb[0, 0], [0, 0, 0])
    assert flow_to_rgb(np.zeros((2, 2, 2), np.float32)).max() == 0


def test_twenty_view_recording_is_small(tmp_path):
    """20 views of 504x378 random texture (worst case for JPEG) + cameras + 200 steps of metrics stay < 6 MB."""
    scene = fake_scene(n=20, w=504, h=378, texture="noise")
    path = tmp_path / "big.rrd"
    with Recorder(path, method="nerf") as rec:
        rec.log_scene(scene)
        for s in range(200):
            rec.set_step(s)
            rec.log_scalar("loss", 1.0 / (s + 1))
            if s % 20 == 0:
                rec.log_cameras(scene.world_from_cam, scene.K, [scene.image_size(i) for i in range(20)])
    size = path.stat().st_size
    print(f"20-view 504x378 noise recording: {size / 1e6:.2f} MB")
    assert size < 6e6
    assert read_rrd_rows(path)["images/19"] == {"static": 1}


@pytest.mark.real_data
def test_fern_twenty_views_size(tmp_path):
    """The 20 LLFF fern images at 504x378 (images_8) as JPEG: a few MB at most."""
    import cv2

    from tests.conftest import require_data

    folder = require_data("nerf_llff_data/fern/images_8")
    files = sorted(folder.iterdir())[:20]
    images = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB) for f in files]
    h, w = images[0].shape[:2]
    scene = fake_scene(n=len(images), w=w, h=h)
    scene.images = images
    path = tmp_path / "fern.rrd"
    with Recorder(path, method="sfm") as rec:
        rec.log_scene(scene)
        rec.log_cameras(scene.world_from_cam, scene.K, [scene.image_size(i) for i in range(len(images))])
    size = path.stat().st_size
    print(f"fern {len(images)} views {w}x{h}: {size / 1e6:.2f} MB")
    assert size < 6e6
    assert read_rrd_rows(path)[f"images/{len(images) - 1}"] == {"static": 1}


def _translations(path, entity):
    from rerun.chunk import RrdReader

    out = []
    for c in RrdReader(path).stream():
        if c.entity_path != entity:
            continue
        batch = c.to_record_batch()
        if "Transform3D:translation" in batch.schema.names:
            col = batch.column(batch.schema.names.index("Transform3D:translation")).to_pylist()
            out += [np.asarray(v, np.float64).ravel() for v in col if v is not None]
    return out


def test_relative_pose_view(tmp_path):
    """The pair/ view: camera i at the origin, camera j as estimated (the method's log_pair) and as the reference
    (the runner's probe), both at unit baseline in camera i's frame, directions kept: the method never learns the
    reference's baseline length. A failed estimate clears est_j."""
    from harness.app.evaluation import RunProbe
    from harness.core.geometry import invert_pose, make_pose, so3_exp
    from harness.core.scene import Reference

    path = tmp_path / "run.rrd"
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    ref = make_pose(so3_exp(np.array([0.0, 0.05, 0.0])), np.array([2.0, 0.0, 0.5]))
    est = make_pose(so3_exp(np.array([0.0, 0.04, 0.0])), np.array([0.3, 0.0, 0.1]))  # another scale
    world_from_cam = np.stack([np.eye(4), ref, ref @ ref])
    with Recorder(path, method="transnet") as rec:
        probe = RunProbe(Reference(world_from_cam), np.stack([K] * 3), [(64, 48)] * 3, rec)
        rec.set_frame(1)
        log_pair(rec, 0, 1, est, K, K, (64, 48))
        probe.relative_pose(0, 1, est)
        rec.set_frame(2)
        log_pair(rec, 1, 2, None, K, K, (64, 48))
        probe.relative_pose(1, 2, None)
    rows = read_rrd_rows(path)
    for entity in ("pair", "pair/cam_i", "pair/ref_j", "pair/est_j", "pair/baseline_est", "pair/baseline_ref"):
        assert entity in rows, f"{entity} missing; have {sorted(rows)}"
    assert rows["pair/ref_j"]["frame"] == 2 and rows["pair/est_j"]["frame"] == 2  # frame 2: pose, then a Clear
    (t,) = _translations(path, "/pair/est_j")
    np.testing.assert_allclose(np.linalg.norm(t), 1.0, rtol=1e-6)
    np.testing.assert_allclose(t, est[:3, 3] / np.linalg.norm(est[:3, 3]), atol=1e-6)
    t_ref = _translations(path, "/pair/ref_j")
    rel = invert_pose(world_from_cam[0]) @ world_from_cam[1]
    np.testing.assert_allclose(t_ref[0], rel[:3, 3] / np.linalg.norm(rel[:3, 3]), atol=1e-6)
    summary = probe.summary()
    assert summary["pairs"][0][:2] == [0, 1] and summary["pair_rot_err_deg_mean"] == pytest.approx(
        np.degrees(0.01), rel=1e-3)


# --- the comparison view ----------------------------------------------------------------------------


def _last_column(path, entity, column):
    """The last row's value of `column` (e.g. "LineStrips3D:strips") at `entity`, as Python lists."""
    from rerun.chunk import RrdReader

    value = None
    for c in RrdReader(path).stream():
        if c.entity_path.lstrip("/") != entity:
            continue
        batch = c.to_record_batch()
        if column in batch.schema.names:
            rows = [v for v in batch.column(batch.schema.names.index(column)).to_pylist() if v is not None]
            value = rows[-1] if rows else value
    return value


def _result(scene, registered, noise_cam=None, points=None, tracks=None):
    """A MethodResult: the reference poses through a Sim(3) (rotated, scaled by 2, shifted), camera `noise_cam` off."""
    from harness.core.geometry import apply_sim3_to_poses, so3_exp
    from harness.core.method import MethodResult

    R = so3_exp(np.array([0.3, -0.2, 0.5]))
    est = apply_sim3_to_poses(scene.world_from_cam, R, np.array([1.0, 2.0, 3.0]), 2.0)
    if noise_cam is not None:
        est[noise_cam, :3, 3] += 0.5
    if points is not None:
        points = 2.0 * points @ R.T + np.array([1.0, 2.0, 3.0])
    return MethodResult(est, np.asarray(registered, bool), points=points, tracks=tracks)


def test_comparison_of_a_run_that_logged_no_frame(tmp_path):
    """colmap, glomap and the NeRF family log no camera along `frame`: log_comparison logs the final estimate along
    it in image order, raw and aligned; the aligned centres land on the reference; far points are left out of the
    comparison; points without colours take them from the images at their tracks."""
    from harness.app.recording import ALIGNED_FRUSTUM_SCALE, frustum_strips

    scene = fake_scene(n=6)
    registered = np.array([True, True, False, True, True, True])
    points = np.concatenate([scene.points[:10], [[500.0, 0.0, 0.0]]])  # the last one is an outlier
    tracks = np.array([[0, 2, 10.0, 20.0], [0, 3, 5.0, 5.0], [1, 4, 63.0, 47.0]])  # point, image, u, v
    result = _result(scene, registered, points=points, tracks=tracks)
    path = tmp_path / "run.rrd"
    with Recorder(path, method="colmap") as rec:
        rec.log_scene(scene)
        rec.log_cameras(result.world_from_cam, scene.K, [scene.image_size(i) for i in range(6)], registered)
        rec.log_comparison(scene, result)
        assert rec.timeline() == "frame"
    rows = read_rrd_rows(path)
    # 5 registered images: one row per registered image along frame, each with the images up to it
    assert rows["raw/colmap/cameras"]["frame"] == 5 and rows["world/colmap/aligned/cameras"]["frame"] == 5
    assert rows["world/colmap/aligned/errors"]["frame"] == 5
    strips = np.asarray(_last_column(path, "world/colmap/aligned/cameras", "LineStrips3D:strips"), np.float64)
    assert strips.shape == (5, 13, 3)
    np.testing.assert_allclose(strips[:, 1], scene.world_from_cam[registered, :3, 3], atol=1e-4)  # the apexes
    expected = frustum_strips(scene.world_from_cam[registered], scene.K[registered], [(64, 48)] * 5,
                              ALIGNED_FRUSTUM_SCALE * rec._gt_plane_distance)
    np.testing.assert_allclose(strips, expected, atol=1e-4)
    aligned_points = np.asarray(_last_column(path, "world/colmap/aligned/points", "Points3D:positions"))
    assert len(aligned_points) == 10  # the outlier is not in the comparison...
    np.testing.assert_allclose(aligned_points, scene.points[:10], atol=1e-4)
    assert len(_last_column(path, "raw/colmap/points", "Points3D:positions")) == 11  # ...but stays in its frame
    colors = _last_column(path, "raw/colmap/points", "Points3D:colors")
    rgba = lambda c: [(c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255]  # noqa: E731 - Rerun packs RGBA in a u32
    assert rgba(colors[0]) == list(scene.images[2][20, 10]) and rgba(colors[1]) == list(scene.images[4][47, 63])
    assert rgba(colors[2]) == [128, 128, 128]  # no observation: grey


def test_error_segments_are_coloured_by_each_cameras_error(tmp_path):
    from harness.app.recording import error_colors

    scene = fake_scene(n=6)
    result = _result(scene, np.ones(6, bool), noise_cam=4)
    path = tmp_path / "run.rrd"
    with Recorder(path, method="sfm") as rec:
        rec.log_scene(scene)
        rec.set_frame(5)
        rec.log_cameras(result.world_from_cam, scene.K, [scene.image_size(i) for i in range(6)])
    segments = np.asarray(_last_column(path, "world/sfm/aligned/errors", "LineStrips3D:strips"), np.float64)
    assert segments.shape == (6, 2, 3)
    np.testing.assert_allclose(segments[:, 0], scene.world_from_cam[:, :3, 3], atol=1e-5)  # from the reference
    lengths = np.linalg.norm(segments[:, 1] - segments[:, 0], axis=1)
    assert lengths.argmax() == 4 and lengths[4] > 2 * np.delete(lengths, 4).max()  # least squares spreads it
    green, red = error_colors(np.array([1e-4, 1.0]))
    assert green[1] > 150 and green[0] < 100 and red[0] > 200 and red[1] < 100
    colors = _last_column(path, "world/sfm/aligned/errors", "LineStrips3D:colors")
    assert (colors[4] >> 24) & 255 > 200  # the camera that is off: red


def test_unordered_scenes_draw_no_trajectory(tmp_path):
    """Blender's views are an unordered set: a line through them in index order is a tangle, so none is drawn."""
    scene = fake_scene(n=5)
    scene.provenance = Provenance(format="blender", path="", pose_quality="exact")
    path = tmp_path / "run.rrd"
    with Recorder(path, method="barf") as rec:
        rec.log_scene(scene)
        rec.set_step(0)
        rec.log_cameras(scene.world_from_cam, scene.K, [scene.image_size(i) for i in range(5)])
        assert rec.timeline() == "step"  # cameras along step only: the viewer opens on step
        rec.log_comparison(scene, _result(scene, np.ones(5, bool)))
        assert rec.timeline() == "step"
    rows = read_rrd_rows(path)
    assert not [e for e in rows if e.endswith("trajectory")], sorted(rows)
    assert "world/barf/aligned/cameras" in rows and rows["raw/barf/cameras"]["frame"] == 5  # frame exists too


def test_time_panel_is_bound_to_a_timeline_with_data(tmp_path):
    """No timeline is named in the layout before anything temporal exists; `frame` once the comparison logged it."""
    scene = fake_scene(n=4)
    with Recorder(tmp_path / "run.rrd", method="colmap") as rec:
        rec.log_scene(scene)
        assert rec.timeline() is None
        rec.log_text("no time set")
        assert rec.timeline() is None
        rec.log_comparison(scene, _result(scene, np.ones(4, bool)))
        assert rec.timeline() == "frame"
    with Recorder(tmp_path / "sfm.rrd", method="sfm") as rec:
        rec.log_scene(scene)
        rec.set_step(3)  # bundle adjustment along step, cameras along frame (and step): frame wins
        rec.log_scalar("ba_cost", 1.0)
        rec.set_frame(0)
        rec.log_cameras(scene.world_from_cam, scene.K, [scene.image_size(i) for i in range(4)])
        assert rec.timeline() == "frame"


def _views(container) -> list:
    """(container name, view class name, view name, origin, contents) of every view under a blueprint container."""
    out = []
    for item in getattr(container, "contents", None) or []:
        if hasattr(item, "origin"):
            out.append((getattr(container, "name", None), type(item).__name__, item.name, item.origin, item.contents))
        else:
            out.extend(_views(item))
    return out


def test_each_metric_gets_a_plot_of_its_own():
    """One time-series view per scalar (each its own y axis): the probe's pose errors under the comparison, the
    method's own in a `metrics` tab; a single run with no probe has its own under the comparison. An overlay plots
    each metric once, with every method's series in it, and keeps its methods' own curves in the tab (the row
    under the comparison holds their score tables)."""
    from harness.app.recording import comparison_blueprint

    def plots(bp):
        return {v[2]: (v[0], v[3], v[4]) for v in _views(bp.root_container) if v[1] == "TimeSeriesView"}

    single = plots(comparison_blueprint(["barf"], reference=True,
                                        metrics=["loss", "psnr_train", "eval/barf_rot_deg", "eval/barf_trans_x100"]))
    assert single == {"eval/barf_rot_deg": ("pose error", "metrics/eval/barf_rot_deg", "$origin/**"),
                      "eval/barf_trans_x100": ("pose error", "metrics/eval/barf_trans_x100", "$origin/**"),
                      "loss": ("metrics", "metrics/loss", "$origin/**"),
                      "psnr_train": ("metrics", "metrics/psnr_train", "$origin/**")}
    no_probe = plots(comparison_blueprint(["sfm"], reference=False, metrics=["ba_cost", "n_points"]))
    assert set(no_probe) == {"ba_cost", "n_points"} and {v[0] for v in no_probe.values()} == {"metrics"}
    overlay = plots(comparison_blueprint(["sfm", "colmap"], reference=True, metrics=["reproj_error_px"],
                                         overlay=True))
    assert overlay == {"reproj_error_px": ("metrics", "metrics",
                                           ["+ metrics/sfm/reproj_error_px", "+ metrics/colmap/reproj_error_px"])}

    def under_comparison(bp):  # the left column: the comparison above the row of scores and plots
        return [v[2] for v in _views(bp.root_container.contents[0]) if v[1] == "TimeSeriesView"]

    assert under_comparison(comparison_blueprint(["sfm"], reference=True, metrics=["ba_cost"])) == ["ba_cost"]
    assert under_comparison(comparison_blueprint(["sfm", "colmap"], reference=True, metrics=["ba_cost"],
                                                 overlay=True)) == []
    assert under_comparison(comparison_blueprint(["barf", "nerfmm"], reference=True, overlay=True,
                                                 metrics=["loss", "eval/barf_rot_deg"])) == ["eval/barf_rot_deg"]
    assert not plots(comparison_blueprint(["sfm"], reference=True, metrics=[]))


def test_recorder_lays_out_the_metrics_it_logged(tmp_path):
    """The blueprint sent at close has a plot for each name log_scalar got, in first-logged order."""
    scene = fake_scene(n=3)
    with Recorder(tmp_path / "run.rrd", method="barf") as rec:
        rec.log_scene(scene)
        for step in range(3):
            rec.set_step(step)
            rec.log_scalar("loss", 1.0 / (step + 1))
            rec.log_scalar("eval/barf_rot_deg", 3.0 - step)
        names = [v[2] for v in _views(rec.build_blueprint().root_container) if v[1] == "TimeSeriesView"]
    assert names == ["eval/barf_rot_deg", "loss"]


def test_view_geometry():
    from harness.app.recording import frustum_strips, points_near_cameras, view_eye

    scene = fake_scene(n=8)  # a ring at height 1 around the origin, z up
    eye = view_eye(scene.world_from_cam)
    assert eye["eye_up"] @ np.array([0, 0, 1.0]) > 0.9  # up from the cameras, not Rerun's -y
    assert eye["position"][2] > 2.0  # seen from above
    # a run that registered no image (colmap once found no model on the reduced scene) has no eye, no crash
    assert view_eye(np.zeros((0, 4, 4))) is None
    assert view_eye(np.full((3, 4, 4), np.nan)) is None
    K = scene.K[0]
    strip = frustum_strips(np.eye(4)[None], K[None], [(64, 48)], 2.0)[0]
    np.testing.assert_allclose(strip[1], 0.0)  # apex at the centre
    corner = strip[0]  # the top-left pixel corner at depth 2
    np.testing.assert_allclose(corner[2], 2.0)
    np.testing.assert_allclose((K @ (corner / corner[2]))[:2], [0.0, 0.0], atol=1e-9)
    pts = np.array([[0, 0, 0], [1, 1, 0], [0, 1, 1], [1e4, 0, 0], [np.nan, 0, 0]], float)
    np.testing.assert_array_equal(points_near_cameras(pts, scene.world_from_cam[:, :3, 3]),
                                  [True, True, True, False, False])


def test_depth_display_range_ignores_a_few_far_pixels():
    from harness.app.recording import depth_display_range

    d = np.tile(np.linspace(1.0, 2.0, 100), (100, 1))
    d[:3, :3] = 1000.0
    d[5, 5], d[6, 6] = 0.0, np.inf  # no data
    lo, hi = depth_display_range(d)
    assert 1.0 <= lo < 1.05 and 1.95 < hi <= 2.0
    assert depth_display_range(np.zeros((4, 4))) is None and depth_display_range(np.full((4, 4), 3.0)) is None
