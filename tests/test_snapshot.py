"""The recordings in the real Rerun viewer (headless, software Vulkan): `harness snapshot` of one run of each method
family and of a bench folder, checked for content: the comparison view is not blank, and it changes when the run's
cameras are taken out of the recording. Skipped, with the viewer's reason, where the viewer cannot start (no Vulkan
driver: .ci/install-viewer-deps installs Mesa's).

Small scenes and test presets: software rendering on a shared 2-core CPU takes a few seconds per picture (each
snapshot starts a viewer of its own).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")
cv2 = pytest.importorskip("cv2")

from harness.app import bench, runner  # noqa: E402
from harness.app.commands import snapshot as snap  # noqa: E402
from harness.app.recording import Recorder, read_rrd_rows  # noqa: E402

# pytest-xdist (--dist loadgroup, pyproject addopts): one headless viewer for the module, started once on one worker.
pytestmark = pytest.mark.xdist_group("snapshot")

TINY = {"dataset.n_views": "8", "dataset.width": "192", "dataset.height": "144"}
COMPARISON = "reference"  # the comparison view's name starts with it (--view takes a prefix)


@pytest.fixture(scope="module")
def viewer():
    """Skips the module's tests, with the viewer's reason, where the headless viewer cannot start."""
    try:
        with snap.headless_viewer():
            pass
    except snap.ViewerUnavailable as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


def _run(runs_dir: Path, method: str, dataset: str = "synthetic-forward", preset: str = "default", **overrides):
    req = runner.RunRequest(method=method, dataset=dataset, preset=preset, out_dir=runs_dir, device="cpu",
                            overrides={**TINY, **overrides})
    res = runner.run(req)
    assert res["status"] == "ok", res["error"]
    return Path(res["_json_path"])


def _image(png: Path) -> np.ndarray:
    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert image is not None, f"{png} is not a PNG"
    return image


def _drawn_fraction(image: np.ndarray) -> float:
    """Share of pixels brighter than the dark background and its grid lines (cameras, points, segments, text)."""
    return float((image.max(axis=2) > 110).mean())


def _without_cameras(rrd: Path, out: Path) -> Path:
    """The recording with every camera, trajectory and error segment dropped (points and images kept)."""
    drop = [e for e in read_rrd_rows(rrd) if "/cam_" in e or e.endswith(("/cameras", "/trajectory", "/errors"))]
    assert drop, "the recording has no camera entity"
    cmd = [sys.executable, "-m", "rerun_cli", "rrd", "filter", "-o", str(out), str(rrd)]
    for entity in drop:
        cmd += ["--drop-entity", "/" + entity]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return out


def _check_comparison(viewer, json_path: Path, tmp_path: Path, min_drawn: float = 0.002) -> np.ndarray:
    """Snapshot of the comparison view of a run and of the same run without its cameras: drawn, and different."""
    rrd = json_path.with_suffix(".rrd")
    shot = _image(snap.take_snapshot([rrd], tmp_path / "comparison.png", view=COMPARISON))
    bare = _image(snap.take_snapshot([_without_cameras(rrd, tmp_path / "bare.rrd")], tmp_path / "bare.png",
                                     view=COMPARISON))
    assert shot.shape[0] > 200 and shot.shape[1] > 300
    assert _drawn_fraction(shot) > min_drawn, f"the comparison view looks blank ({_drawn_fraction(shot):.4f})"
    changed = float((np.abs(shot.astype(int) - bare.astype(int)).max(axis=2) > 40).mean())
    assert changed > 0.002, f"removing the cameras changed only {changed:.4f} of the comparison view"
    return shot


def test_sfm_run(viewer, runs_dir, tmp_path):
    js = _run(runs_dir, "sfm")
    _check_comparison(viewer, js, tmp_path)
    # the whole layout too: the viewer's full window, the comparison on the left
    full = _image(snap.take_snapshot([js.with_suffix(".rrd")], tmp_path / "full.png"))
    h, w = full.shape[:2]
    assert (w, h) == (1920, 1080)
    assert _drawn_fraction(full[int(0.05 * h):int(0.7 * h), : int(0.55 * w)]) > 0.002
    # a view behind another tab (the images tab sits behind the method's own frame): brought to the front and
    # captured, the rendered scene's texture and not an empty panel
    image0 = _image(snap.take_snapshot([js.with_suffix(".rrd")], tmp_path / "image0.png", view="images/0"))
    assert image0.std() > 10 and image0.shape[0] > 50


def test_colmap_run(viewer, runs_dir, tmp_path):
    pytest.importorskip("pycolmap")
    _check_comparison(viewer, _run(runs_dir, "colmap"), tmp_path)


def test_transnet_run(viewer, runs_dir, tmp_path):
    _check_comparison(viewer, _run(runs_dir, "transnet", preset="test"), tmp_path)


def test_barf_run_along_step(viewer, runs_dir, tmp_path):
    js = _run(runs_dir, "barf", dataset="synthetic-orbit", preset="test", init="noise")
    _check_comparison(viewer, js, tmp_path)
    # the cursor can go back along step (the first probe of the poses, step 0), and the picture changes with it
    start = _image(snap.take_snapshot([js.with_suffix(".rrd")], tmp_path / "step0.png", view=COMPARISON,
                                      time_spec="step=0"))
    assert _drawn_fraction(start) > 0.002


def test_bench_folder(viewer, runs_dir, tmp_path):
    _, _, folder = bench.bench(["sfm", "flow-essential"], ["synthetic-forward"], [0], overrides=dict(TINY),
                               out_dir=tmp_path / "bench", device="cpu")
    (png,) = snap.snapshot_target(folder)
    assert png.name == "snapshot-synthetic-forward.png" and png.parent == folder
    full = _image(png)
    h, w = full.shape[:2]
    assert _drawn_fraction(full[int(0.05 * h):int(0.7 * h), : int(0.55 * w)]) > 0.002
    # `harness view BENCH` opens the same: one recording per dataset, under an id of its own, with the bench layout
    from rerun.chunk import RrdReader

    (view,) = snap.bench_views(folder, tmp_path / "view")
    reader = RrdReader(str(view))
    assert reader.recordings()[0].recording_id == f"{folder.name}-synthetic-forward" and len(reader.blueprints()) == 1
    rows = read_rrd_rows(view)
    assert "world/sfm/aligned/cameras" in rows and "world/flow-essential/aligned/cameras" in rows


def test_bad_time_and_view_are_refused(viewer, runs_dir, tmp_path):
    from harness.core.errors import HarnessError

    rrd = _run(runs_dir, "flow-essential", preset="test").with_suffix(".rrd")
    with pytest.raises(HarnessError, match="expected TIMELINE=VALUE"):
        snap.take_snapshot([rrd], tmp_path / "x.png", time_spec="step")
    with pytest.raises(HarnessError, match="no timeline 'step'"):
        snap.take_snapshot([rrd], tmp_path / "x.png", time_spec="step=3")
    with pytest.raises(HarnessError, match="no such view"):
        snap.take_snapshot([rrd], tmp_path / "x.png", view="nothing-like-this")


def test_view_web_serves_the_page(runs_dir, tmp_path):
    """`harness view --web` at the HTTP level: the URL it prints answers 200 with Rerun's web viewer page; SIGTERM
    stops the command and the server it started."""
    import os
    import signal
    import urllib.request

    js = _run(runs_dir, "flow-essential", preset="test")
    web_port, grpc_port = snap._free_port(), snap._free_port()
    proc = subprocess.Popen([sys.executable, "-m", "harness.app.cli", "view", "--web", str(js),
                             "--web-port", str(web_port), "--grpc-port", str(grpc_port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        url = proc.stdout.readline().strip()
        assert url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp"), (url, proc.stderr.read())
        with urllib.request.urlopen(url, timeout=20) as response:
            assert response.status == 200
            assert "rerun" in response.read().decode("utf-8", "replace").lower()
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
    assert proc.returncode == 0
    # the server is gone with it: nothing answers on its port any more
    with pytest.raises(OSError):
        urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=3)


def test_no_graphics_adapter_is_one_line(runs_dir, tmp_path):
    """Where the viewer finds no Vulkan driver (here: pointed at none), snapshot says why in one line, exit 2."""
    import os

    js = _run(runs_dir, "flow-essential", preset="test")
    env = {**os.environ, "VK_ICD_FILENAMES": str(tmp_path / "no-driver.json"), "WGPU_BACKEND": "vulkan"}
    out = subprocess.run([sys.executable, "-m", "harness.app.cli", "snapshot", str(js), "-o", str(tmp_path / "x.png")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "headless Rerun viewer could not start" in lines[0] and "install-viewer-deps" in lines[0]
    assert not (tmp_path / "x.png").exists()


def test_a_view_prefix_must_name_one_view():
    # no viewer needed: _view_id reads the viewer state's views (name, origin, visible, view_id)
    from types import SimpleNamespace

    from harness.core.errors import HarnessError

    views = [SimpleNamespace(name=n, origin=n, visible=True, view_id=i)
             for i, n in enumerate(["render/50/rgb", "render/50/depth", "reference (grey) vs barf (aligned)"])]
    state = SimpleNamespace(views=views)
    assert snap._view_id(state, "render/50/depth") == 1
    assert snap._view_id(state, COMPARISON) == 2
    with pytest.raises(HarnessError, match=r"--view render: matches 2 views \(render/50/depth, render/50/rgb\)"):
        snap._view_id(state, "render")


def test_metrics_plot_frames_the_whole_run(viewer, tmp_path):
    """A metric's plot opens on every step, not on the last ~1000 at the cursor (Rerun's own default framing), nor
    on the steps its own series covers.

    A series ramping 0 -> 10 over the first 1000 of 6000 steps only (another metric runs over every step) must end
    near the top a sixth of the way across its plot, and leave the rest of the plot empty."""
    from tests.test_recording import fake_scene

    rrd = tmp_path / "long.rrd"
    with Recorder(rrd, method="barf") as rec:
        rec.log_scene(fake_scene())
        for s in range(0, 6000, 5):
            rec.set_step(s)
            rec.log_scalar("flat", 0.0)
            if s < 1000:
                rec.log_scalar("early", s / 100.0)
    plot = _image(snap.take_snapshot([rrd], tmp_path / "metrics.png", view="early"))
    h, w = plot.shape[:2]
    ramp_top = plot[int(0.02 * h):int(0.30 * h), int(0.10 * w):int(0.26 * w)]
    rest = plot[int(0.05 * h):int(0.85 * h), int(0.40 * w):int(0.97 * w)]
    assert _drawn_fraction(ramp_top) > 0.002, f"the early steps are not in the plot ({_drawn_fraction(ramp_top):.4f})"
    assert _drawn_fraction(rest) < 0.0005, f"the plot does not span the whole run ({_drawn_fraction(rest):.4f})"


def test_a_missed_shot_leaves_no_notice_in_the_picture(viewer, tmp_path):
    """A view behind a tab is "not found" until painted; each miss puts a notice over the view for some seconds,
    the same in every frame, so the shot must wait it out rather than take two equal frames of it.

    The view holds one white image; the first shot misses (its tab is brought to the front only after the
    viewer answered "not found"), and the picture must still be white where the notice would sit (the top's
    right half). The render tab holds this one view only: a container of one child, which the blueprint reads back
    as a plain path rather than a list (brought to the front, it was never found)."""
    from tests.test_recording import fake_scene

    rrd = tmp_path / "white.rrd"
    with Recorder(rrd, method="barf") as rec:
        rec.log_scene(fake_scene())
        rec.set_step(0)
        # taller than the view (about 4:5): the image fills its height, where the notice sits (at the top)
        rec.log_image("render/0/rgb", np.full((160, 120, 3), 255, np.uint8), jpeg=False)

    class MissFirst:
        """The viewer, whose first shot is asked for before the view's tab is in front."""

        def __init__(self, real):
            self.real, self.missed = real, False

        def take_screenshot(self, view_id):
            if not self.missed:
                self.missed = True
                try:
                    return self.real.take_screenshot(view_id)
                finally:
                    snap._bring_to_front(self.real, view_id)
            return self.real.take_screenshot(view_id)

    with snap.headless_viewer() as real:
        real.open([str(rrd)])
        snap._wait_loaded(real)
        view_id = snap._view_id(real.get_state(), "render/0/rgb")
        png = snap._settled_screenshot(MissFirst(real), view_id)
    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    h, w = image.shape[:2]
    top_right = image[:int(0.04 * h), int(0.6 * w):int(0.9 * w)]
    assert top_right.min() > 200, f"a notice (dark pixels, min {top_right.min()}) is over the white image"


def test_a_few_far_pixels_do_not_flatten_a_depth_image(viewer, tmp_path):
    """A depth ramp 1 -> 2 (left to right) with a 3 x 3 patch at 1000 (a NeRF's background at the far bound): the
    colour map must still run across the ramp, i.e. its left and right quarters differ in colour (they were one
    shade when the map spanned every depth)."""
    from tests.test_recording import fake_scene

    depth = np.tile(np.linspace(1.0, 2.0, 120, dtype=np.float32), (160, 1))
    depth[:3, -3:] = 1000.0
    rrd = tmp_path / "depth.rrd"
    with Recorder(rrd, method="barf") as rec:
        rec.log_scene(fake_scene())
        rec.set_step(0)
        rec.log_depth("render/0/depth", depth)
    image = _image(snap.take_snapshot([rrd], tmp_path / "depth.png", view="render/0/depth")).astype(np.float64)
    h, w = image.shape[:2]
    rows = slice(int(0.3 * h), int(0.7 * h))
    left, right = image[rows, int(0.15 * w):int(0.3 * w)], image[rows, int(0.7 * w):int(0.85 * w)]
    gap = np.abs(left.mean((0, 1)) - right.mean((0, 1))).max()
    assert gap > 60, f"the ramp's two ends are {gap:.0f} apart in colour (0-255)"
