"""`harness plot`: figures of a run (trajectory from above and the side, errors per image, the NeRF curves along
step) and of a bench (summary.png), written with matplotlib's Agg backend; the numbers behind them checked."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("matplotlib")
cv2 = pytest.importorskip("cv2")

from click.testing import CliRunner  # noqa: E402

from harness.app import figures, runner  # noqa: E402
from harness.app.cli import main  # noqa: E402
from harness.core.errors import HarnessError  # noqa: E402

# pytest-xdist (--dist loadgroup, pyproject addopts): its module-scoped run is made once, on one worker.
pytestmark = pytest.mark.xdist_group("figures")

TINY = {"dataset.n_views": "6", "dataset.width": "160", "dataset.height": "120"}


def _picture(png: Path) -> np.ndarray:
    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert image is not None, f"{png} is not a picture"
    assert image.shape[0] > 300 and image.shape[1] > 500
    assert (image < 200).mean() > 0.01, f"{png} is (nearly) blank"
    return image


@pytest.fixture(scope="module")
def flow_run(tmp_path_factory):
    req = runner.RunRequest(method="flow-essential", dataset="synthetic-forward", preset="test", device="cpu",
                            out_dir=tmp_path_factory.mktemp("runs"), overrides=dict(TINY))
    res = runner.run(req)
    assert res["status"] == "ok", res["error"]
    return Path(res["_json_path"])


def test_run_figures(flow_run, tmp_path):
    result = CliRunner().invoke(main, ["plot", str(flow_run), "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    written = [Path(line) for line in result.output.split()]
    names = sorted(p.name.split("-")[-1] for p in written)
    assert names == ["errors.png", "trajectory.png"]  # no curves along step for a flow run
    for png in written:
        assert png.parent == tmp_path
        _picture(png)


def test_aligned_estimate_numbers(flow_run):
    """The figures' errors are the comparison's: the estimate Sim(3)-aligned onto the reference (align_sim3)."""
    from harness.core.geometry import apply_sim3_to_poses, so3_exp

    results, arrays = figures.load_run(flow_run)
    ref = arrays["ref_world_from_cam"]
    exact = dict(arrays, world_from_cam=apply_sim3_to_poses(ref, so3_exp(np.array([0.1, 0.2, -0.3])),
                                                             np.array([3.0, -1.0, 2.0]), 0.5),
                 registered=np.array([True, True, False, True, True, True]))
    ref_c, est_c, rot = figures.aligned_estimate(exact)
    np.testing.assert_allclose(est_c[exact["registered"]], ref_c[exact["registered"]], atol=1e-9)
    assert np.isnan(est_c[2]).all() and np.isnan(rot[2]) and np.nanmax(rot) < 1e-6
    side, forward, up = figures.scene_axes(ref)
    np.testing.assert_allclose([side @ forward, side @ up, forward @ up], 0.0, atol=1e-9)
    assert figures.aligned_estimate(dict(arrays, registered=np.array([True, True] + [False] * 4))) is None


def test_nerf_curves(tmp_path):
    req = runner.RunRequest(method="barf", dataset="synthetic-orbit", preset="test", device="cpu", out_dir=tmp_path,
                            overrides={**TINY, "init": "noise"})
    res = runner.run(req)
    assert res["status"] == "ok", res["error"]
    curve = res["evaluation"]["curves"]["barf"]
    assert curve["step"] == [0, 10, 20] and len(curve["barf_rot_deg"]) == 3  # the whole curve is kept
    steps, psnr = figures.read_scalars(Path(res["recording"]), "metrics/psnr_train")
    assert list(steps) == [10, 20] and np.isfinite(psnr).all()
    written = figures.run_figures(Path(res["_json_path"]), tmp_path / "figures")
    assert sorted(p.name.split("-")[-1] for p in written) == ["curves.png", "errors.png", "trajectory.png"]
    for png in written:
        _picture(png)


def _bench_results(folder: Path) -> Path:
    def run(method, dataset, seed, ate_rel, auc, status="ok"):
        return {"method": method, "dataset": dataset, "seed": seed, "status": status, "preset": "default",
                "metrics": {"ate_rel": ate_rel, "auc_rot_5": auc} if status == "ok" else {}, "time_s": {},
                "n_images": 10, "n_registered": 10 if status == "ok" else 0}

    runs = [run("sfm", "fern", 0, 0.007, 0.97), run("sfm", "fern", 1, 0.009, 0.95), run("colmap", "fern", 0, 0.002, 0.99),
            run("sfm", "fountain-P11", 0, 0.02, 0.9), run("colmap", "fountain-P11", 0, None, None, status="failed")]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps({"runs": runs, "methods": ["sfm", "colmap"]}))
    (folder / "table.md").write_text("| table |\n")
    return folder


def test_bench_summary(tmp_path):
    folder = _bench_results(tmp_path / "bench-1")
    result = CliRunner().invoke(main, ["plot", str(folder)])
    assert result.exit_code == 0, result.output
    assert Path(result.output.strip()) == folder / "summary.png"
    _picture(folder / "summary.png")
    out = figures.bench_summary(folder / "results.json", tmp_path / "elsewhere" / "s.png")
    assert out.is_file()


def test_plot_refuses_what_it_cannot_draw(tmp_path):
    result = CliRunner().invoke(main, ["plot", str(tmp_path)])
    assert result.exit_code == 2 and "not a bench folder" in result.output
    result = CliRunner().invoke(main, ["plot", str(tmp_path / "missing.json")])
    assert result.exit_code == 2 and "no results JSON" in result.output
    with pytest.raises(HarnessError, match="not a readable results JSON"):
        bad = tmp_path / "bad.json"
        bad.write_text("{")
        figures.run_figures(bad)
