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
        for i in range(scene.n_images):
            rec.set_frame(i)
            rec.log_camera(i, scene.world_from_cam[i], scene.K[i], scene.image_size(i))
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
            rec.log_cameras(estimate, scene.K, [scene.image_size(i) for i in range(3)], registered)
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
        "world/sfm/cam_1", "world/sfm/trajectory", "world/sfm/points",
        "images/0", "images/2", "images/0/keypoints", "matches/0_1", "matches/0_1/ransac", "matches/0_1/raw",
        "flow/0_1", "flow/0_1/arrows", "flow/0_1/image", "render/0/rgb", "render/0/depth",
        "metrics/loss", "log", "config", "summary",
    ]:  # fmt: skip
        assert entity in rows, f"{entity} missing; have {sorted(rows)}"
    assert rows["world"] == {"static": 1}
    assert rows["world/gt/cam_0"].get("static") == 1 and "frame" not in rows["world/gt/cam_0"]
    assert rows["images/0"] == {"static": 1}
    assert rows["metrics/loss"]["step"] == 7
    # frame timeline: one row from log_camera (frame 1) + 7 from log_cameras.
    assert rows["world/sfm/cam_1"]["frame"] == 1 + 7
    assert rows["world/sfm/cam_1"]["step"] == 7
    # cam_2 (logged by log_camera) is unregistered for s <= 2: one Clear at s=0, then 4 registered steps.
    assert rows["world/sfm/cam_2"]["step"] == 1 + 4
    assert rows["world/sfm/trajectory"]["step"] == 7
    assert rows["matches/0_1"] == {"static": 1}  # side-by-side image once per pair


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
