"""CLI and runner behaviour: one-line errors for bad input, nothing half-written, interrupted runs, tables."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from harness.app import registry, runner
from harness.app.cli import main
from harness.app.config import parse_overrides, resolve_method_config
from harness.core.options import coerce_like as coerce
from harness.core.errors import HarnessError
from harness.core.method import Method, MethodResult
from harness.core.options import Options, option
from harness.app.tables import load_results, markdown_table

TINY = ["--set", "dataset.n_views=6", "--set", "dataset.width=160", "--set", "dataset.height=120"]


def invoke(args, **kw):
    return CliRunner().invoke(main, args, catch_exceptions=False, **kw)


def one_line_error(result, *needles):
    assert result.exit_code == 2, result.output
    err = result.stderr.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


def test_help_does_not_import_heavy_modules():
    import subprocess
    import sys

    code = "import sys, harness.app.cli, harness.app.registry; print(','.join(m for m in ('torch','pycolmap','cv2','rerun') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""


def test_list_shows_methods_and_datasets(tmp_path):
    res = invoke(["list", "--data-root", str(tmp_path)])
    assert res.exit_code == 0
    assert "colmap" in res.output and "synthetic-forward" in res.output
    assert f"not found ({tmp_path / 'nerf_llff_data' / 'fern'})" in res.output


def test_unknown_method_suggests_nearest(tmp_path):
    res = invoke(["run", "--method", "colmapp", "--dataset", "synthetic-forward", "--out", str(tmp_path)])
    one_line_error(res, "unknown method 'colmapp'", "did you mean: colmap")
    assert not any(tmp_path.iterdir())


def test_unknown_dataset_suggests_nearest(tmp_path):
    res = invoke(["run", "--method", "colmap", "--dataset", "synthetic-forwrd", "--out", str(tmp_path)])
    one_line_error(res, "unknown dataset 'synthetic-forwrd'", "synthetic-forward")


def test_missing_scene_folder_says_where_and_how_to_get_it(tmp_path):
    res = invoke(["run", "--method", "colmap", "--dataset", "fern", "--data-root", str(tmp_path / "nowhere"),
                  "--out", str(tmp_path / "out")])
    err = one_line_error(res, "dataset 'fern' not found", str(tmp_path / "nowhere" / "nerf_llff_data" / "fern"))
    assert "nerf_llff_data" in err and "download" in err
    assert not (tmp_path / "out").exists()


def test_format_path_missing_folder(tmp_path):
    res = invoke(["run", "-m", "colmap", "-d", f"llff:{tmp_path / 'x'}", "--out", str(tmp_path / "out")])
    one_line_error(res, "llff scene folder not found", str(tmp_path / "x"))


def test_unknown_option_and_bad_value(tmp_path):
    res = invoke(["run", "-m", "colmap", "-d", "synthetic-forward", "--set", "max_num_featurs=10", "--out", str(tmp_path)])
    one_line_error(res, "has no option 'max_num_featurs'")
    res = invoke(["run", "-m", "colmap", "-d", "synthetic-forward", "--set", "dataset.n_views=many", "--out", str(tmp_path)])
    one_line_error(res, "dataset.n_views=many", "expected int")
    res = invoke(["run", "-m", "colmap", "-d", "synthetic-forward", "--set", "dataset.nviews=3", "--out", str(tmp_path)])
    one_line_error(res, "no option 'nviews'", "n_views")
    res = invoke(["run", "-m", "colmap", "-d", "synthetic-forward", "--set", "novalue", "--out", str(tmp_path)])
    one_line_error(res, "expected key=value")


def test_config_coercion():
    assert coerce("a", "3", 1) == 3 and coerce("a", "0.5", 1.0) == 0.5
    assert coerce("a", "yes", False) is True and coerce("a", "off", True) is False
    assert coerce("a", "x", "y") == "x"
    with pytest.raises(HarnessError, match="expected bool"):
        coerce("a", "maybe", True)
    presets = {"default": {"k": 1, "name": "a"}, "fast": {"k": 2}}
    assert resolve_method_config("m", presets, "fast", {"name": "b"}) == {"k": 2, "name": "b"}
    with pytest.raises(HarnessError, match="no preset 'fsat'.*did you mean: fast"):
        resolve_method_config("m", presets, "fsat", {})
    assert parse_overrides(["a=1", "dataset.x=y=z"]) == {"a": "1", "dataset.x": "y=z"}


# --------------------------------------------------------------------------------------------------
# Runs with a test-only method (registered only inside these tests), so runner behaviour is checked
# independently of any real method.


@dataclasses.dataclass(frozen=True)
class _OracleOptions(Options):
    interrupt: bool = option(False, "raise KeyboardInterrupt inside run")
    fail: bool = option(False, "raise a numerical error inside run")


class _ReferenceMethod(Method):
    """Returns the reference poses (declared: "poses"), a known similarity away, with image 1 unregistered."""

    name = "oracle"
    description = "test only"
    Options = _OracleOptions

    @classmethod
    def reference_needs(cls, options):
        return frozenset({"poses"})

    def run(self, inputs, recorder, probe):
        recorder.set_step(0)
        recorder.log_scalar("loss", 1.0)
        if self.options.interrupt:
            raise KeyboardInterrupt
        if self.options.fail:
            raise FloatingPointError("solver diverged\nsecond line")
        from harness.core.geometry import apply_sim3_to_poses, so3_exp

        est = apply_sim3_to_poses(inputs.reference.poses(), so3_exp(np.array([0.1, 0.2, 0.3])), np.array([1.0, 2, 3]), 2.5)
        registered = np.ones(inputs.n_images, bool)
        registered[1] = False
        return MethodResult(est, registered, time_s={"solve": 0.01})


@pytest.fixture
def oracle(monkeypatch):
    monkeypatch.setitem(registry.METHODS, "oracle",
                        registry.MethodSpec("oracle", "tests.test_cli:_ReferenceMethod", "test only"))


def _tiny_request(tmp_path, **kw):
    return runner.RunRequest(method="oracle", dataset="synthetic-forward", out_dir=tmp_path,
                             overrides={"dataset.n_views": "6", "dataset.width": "160", "dataset.height": "120", **kw})


def test_run_writes_json_npz_rrd_and_scores(tmp_path, oracle):
    res = runner.run(_tiny_request(tmp_path))
    assert res["status"] == "ok" and res["n_images"] == 6 and res["n_registered"] == 5
    assert res["metrics"]["ate_rmse"] == pytest.approx(0.0, abs=1e-9)
    assert res["metrics"]["rot_err_deg"] == pytest.approx(0.0, abs=1e-6)
    saved = json.loads(Path(res["_json_path"]).read_text())
    for key in ["method", "preset", "dataset", "seed", "status", "error", "n_images", "n_registered", "metrics",
                "time_s", "recording", "poses", "config", "versions"]:
        assert key in saved
    assert saved["config"]["dataset"]["n_views"] == 6
    assert saved["registered"][1] is False
    npz = np.load(res["poses"])
    assert np.isnan(npz["world_from_cam"][1]).all() and npz["registered"].sum() == 5
    assert Path(res["recording"]).stat().st_size > 0
    assert not list(tmp_path.rglob("*.tmp"))


def test_method_failure_is_recorded_in_one_line(tmp_path, oracle):
    res = runner.run(_tiny_request(tmp_path, fail="true"))
    assert res["status"] == "failed" and res["error"] == "FloatingPointError: solver diverged"
    assert res["metrics"]["ate_rmse"] is None and res["metrics"]["n_registered"] == 0
    assert json.loads(Path(res["_json_path"]).read_text())["status"] == "failed"


def test_interrupted_run_leaves_readable_files(tmp_path, oracle):
    with pytest.raises(KeyboardInterrupt):
        runner.run(_tiny_request(tmp_path, interrupt="true"))
    (json_path,) = tmp_path.rglob("*.json")
    saved = json.loads(json_path.read_text())
    assert saved["status"] == "interrupted" and "interrupted" in saved["error"]
    from rerun.chunk import RrdReader  # noqa: F401  (the recording helper's tests read entity paths back)

    rrd = Path(saved["recording"])
    assert rrd.is_file() and rrd.stat().st_size > 0


def test_cli_interrupt_exit_code(tmp_path, oracle):
    res = invoke(["run", "-m", "oracle", "-d", "synthetic-forward", *TINY, "--set", "interrupt=true", "--out", str(tmp_path)])
    assert res.exit_code == 130
    assert "interrupted" in res.stderr


def test_bench_table_and_compare(tmp_path, oracle):
    res = invoke(["bench", "--methods", "oracle", "--datasets", "synthetic-forward", "--seeds", "0,1", *TINY,
                  "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert "| synthetic-forward | oracle | 2/2 | 5/6 |" in res.stdout
    (bench_dir,) = tmp_path.glob("bench-*")
    assert (bench_dir / "table.md").read_text().strip() == res.stdout.strip()
    summary = json.loads((bench_dir / "results.json").read_text())
    assert len(summary["runs"]) == 2 and len({r["config"]["seed"] for r in summary["runs"]}) == 2
    # all runs of one bench share one recording id
    assert summary["recording_id"]
    again = invoke(["compare", str(bench_dir)])
    assert again.exit_code == 0 and again.stdout.strip() == res.stdout.strip()
    assert load_results([bench_dir / "results.json"]) and markdown_table(load_results([bench_dir]))


def test_compare_rejects_non_results(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    one_line_error(invoke(["compare", str(bad)]), str(bad), "not a readable results JSON")


def test_a_results_copy_elsewhere_finds_its_recording(tmp_path):
    """`harness run --json PATH` puts a copy away from the .rrd: view and snapshot follow its "recording"."""
    from harness.app.commands.view import find_recordings

    rrd = tmp_path / "runs" / "r.rrd"
    rrd.parent.mkdir()
    rrd.write_bytes(b"rrd")
    copy = tmp_path / "copy.json"
    copy.write_text(json.dumps({"recording": str(rrd)}))
    assert find_recordings(copy) == [rrd]
    (tmp_path / "other.json").write_text(json.dumps({"status": "ok"}))  # no recording named
    with pytest.raises(HarnessError, match="no .rrd recording found"):
        find_recordings(tmp_path / "other.json")
