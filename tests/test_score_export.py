"""`harness score` and `harness export` end to end (issue 10): round trips, the other tools' own writers and CLI,
one-line refusals that write nothing.

The runs scored here come from `Noisy` (below), a method that returns the reference poses moved by a similarity
and perturbed, with a focal 3% off the scene's and 3D points tracked in every registered image: every format
has something to carry. It runs through the normal runner (RunRequest.method_class), so its .json/.npz are real.
"""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from harness.app import registry, runner
from harness.app.commands.export import export
from harness.app.commands.score import score
from harness.core.geometry import apply_sim3_to_poses, invert_pose, make_pose, project, so3_exp
from harness.core.method import Method, MethodResult
from harness.core.options import Options, option

# pytest-xdist (--dist loadgroup, pyproject addopts): its module-scoped runs are made once, on one worker.
pytestmark = pytest.mark.xdist_group("score_export")

DATASET = "synthetic-forward"
TINY = {"dataset.n_views": "8", "dataset.width": "96", "dataset.height": "72"}
TINY_ARGS = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
FOCAL_OFF = 1.03
VENV_BIN = Path(sys.executable).parent


@dataclasses.dataclass(frozen=True)
class NoisyOptions(Options):
    unregistered: int = option(-1, "image left unregistered (-1: none)", minimum=-1)


class Noisy(Method):
    """Reference poses under a similarity, with 0.5 degree / 2% noise; K 3% off; 40 points seen by every image."""

    name = "noisy"
    Options = NoisyOptions
    min_images = 3

    @classmethod
    def reference_needs(cls, options):
        return frozenset({"poses"})

    def run(self, inputs, recorder, probe):
        rng = np.random.default_rng(self.seed)
        ref = inputs.reference.poses()
        n = len(ref)
        R0, t0, s0 = so3_exp(np.array([0.3, -0.2, 1.1])), np.array([5.0, -1.0, 2.0]), 2.5
        noisy = ref @ make_pose(so3_exp(rng.normal(scale=np.radians(0.5), size=(n, 3))),
                                rng.normal(scale=0.02, size=(n, 3)))
        poses = apply_sim3_to_poses(noisy, R0, t0, s0)
        K = inputs.K.copy()
        K[:, 0, 0] *= FOCAL_OFF
        K[:, 1, 1] *= FOCAL_OFF
        registered = np.ones(n, bool)
        if self.options.unregistered >= 0:
            registered[self.options.unregistered] = False
        # points in front of the first camera, in the method's frame
        local = np.c_[rng.uniform(-1, 1, (40, 2)), rng.uniform(3, 6, 40)]
        points = local @ poses[0, :3, :3].T + poses[0, :3, 3]
        tracks = []
        for i in np.flatnonzero(registered):
            uv, z = project(K[i], invert_pose(poses[i]), points)
            tracks += [(p, i, u, v) for p, ((u, v), depth) in enumerate(zip(uv, z)) if depth > 0]
        return MethodResult(poses, registered, K=K, points=points,
                            point_colors=rng.integers(0, 256, (40, 3)).astype(np.uint8), tracks=np.array(tracks))


def _run(out: Path, method_class=Noisy, **overrides) -> dict:
    return runner.run(runner.RunRequest(method=method_class.name, dataset=DATASET,
                                        overrides={**TINY, **{k: str(v) for k, v in overrides.items()}},
                                        out_dir=out, device="cpu", method_class=method_class))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, dict]:
    out = tmp_path_factory.mktemp("runs")
    return {"full": _run(out), "partial": _run(out, unregistered=3)}


def invoke(command, args):
    return CliRunner().invoke(command, [str(a) for a in args], catch_exceptions=False)


def do_export(run: dict, fmt: str, *extra) -> Path:
    res = invoke(export, [run["_json_path"], "--to", fmt, *extra])
    assert res.exit_code == 0, res.output + res.stderr
    return Path(res.stdout.strip().rsplit(" written to ", 1)[1])


def do_score(poses: Path, out: Path, *extra, json_dir: Path | None = None) -> tuple[dict, object]:
    """`harness score` of `poses` on the tiny synthetic scene; (its results JSON, the CliRunner result)."""
    json_dir = json_dir or out
    json_dir.mkdir(parents=True, exist_ok=True)
    js = json_dir / f"score-{len(list(json_dir.glob('score-*.json')))}.json"
    res = invoke(score, ["--dataset", DATASET, "--poses", poses, "--out", out, "--json", js, *TINY_ARGS, *extra])
    assert res.exit_code == 0, res.output + res.stderr
    return json.loads(js.read_text()), res


def assert_same_metrics(a: dict, b: dict, tol: float = 1e-9) -> None:
    assert a["metrics"].keys() == b["metrics"].keys()
    for key, value in a["metrics"].items():
        other = b["metrics"][key]
        assert (value is None) == (other is None), key
        if value is not None:
            assert abs(value - other) <= tol, (key, value, other)


def npz(results: dict) -> dict:
    with np.load(Path(results["_json_path"] if "_json_path" in results else results["poses"]).with_suffix(".npz"),
                 allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


# --------------------------------------------------------------------------------------------------
# Round trips: export, then score, gives the run's metrics


ROUND_TRIPS = [("full", "tum", ()), ("full", "kitti", ()), ("full", "colmap", ()), ("full", "colmap", ("--binary",)),
               ("full", "nerfstudio", ()), ("full", "llff", ()),
               ("partial", "tum", ()), ("partial", "colmap", ()), ("partial", "nerfstudio", ())]


@pytest.mark.parametrize("which, fmt, extra", ROUND_TRIPS)
def test_export_then_score_gives_the_same_metrics(runs, tmp_path, which, fmt, extra):
    run = runs[which]
    target = do_export(run, fmt, "-o", tmp_path / f"exported-{fmt}", *extra)
    scored, res = do_score(target, tmp_path / "out")
    assert scored["status"] == "ok" and scored["method"] == f"external:exported-{fmt}"
    assert scored["registered"] == run["registered"]
    assert_same_metrics(run, scored)
    est, got = npz(run), npz(scored)
    reg = est["registered"]
    np.testing.assert_allclose(got["world_from_cam"][reg], est["world_from_cam"][reg], atol=1e-9)
    if fmt in ("colmap", "nerfstudio", "llff"):  # the file's intrinsics, against the scene's
        assert scored["stats"]["focal_err_rel_mean"] == pytest.approx(FOCAL_OFF - 1, abs=1e-9)
        np.testing.assert_allclose(got["K"][reg], est["K"][reg], atol=1e-9)
    if fmt == "colmap":  # points and their tracks come back
        np.testing.assert_allclose(got["points"], est["points"], atol=1e-12)
        keep = np.isin(est["tracks"][:, 1], np.flatnonzero(reg))
        key = lambda t: np.lexsort((t[:, 1], t[:, 0]))  # noqa: E731
        np.testing.assert_allclose(got["tracks"][key(got["tracks"])], est["tracks"][keep][key(est["tracks"][keep])],
                                   atol=1e-9)


def test_score_writes_what_run_writes(runs, tmp_path):
    run = runs["full"]
    scored, res = do_score(do_export(run, "tum", "-o", tmp_path / "mine.txt"), tmp_path / "out")
    assert set(scored) == set(json.loads(Path(run["_json_path"]).read_text()))
    for key in ("rrd", "npz"):
        assert Path(scored["recording" if key == "rrd" else "poses"]).is_file()
    assert scored["config"]["method"]["format"] == "tum" and scored["config"]["method"]["poses"].endswith("mine.txt")
    assert scored["stats"]["match_rule"] == "timestamp=index" and scored["uses_reference"] == []
    assert "| synthetic-forward | external:mine |" in res.stdout  # the table row
    from rerun.chunk import RrdReader

    paths = {c.entity_path for c in RrdReader(scored["recording"]).stream()}
    # the recorder's own layout (docs/design.md): the file's cameras aligned over the reference, under the method
    assert any(p.startswith("/world/external_mine/aligned") for p in paths), sorted(paths)
    assert any(p.startswith("/world/gt/") for p in paths), sorted(paths)


def test_reference_export_scores_perfectly(runs, tmp_path):
    for fmt in ("tum", "colmap", "llff"):
        scored, _ = do_score(do_export(runs["full"], fmt, "--reference", "-o", tmp_path / f"ref-{fmt}"),
                             tmp_path / "out")
        assert scored["metrics"]["ate_rmse"] < 1e-9 and scored["metrics"]["rot_err_deg"] < 1e-6
        if fmt != "tum":
            assert scored["stats"]["focal_err_rel_max"] < 1e-12  # the scene's own K


# --------------------------------------------------------------------------------------------------
# The other tools' own writers and command line


def _evo_trajectory(run: dict):
    from evo.core.trajectory import PoseTrajectory3D

    arrays = npz(run)
    reg = np.flatnonzero(arrays["registered"])
    return PoseTrajectory3D(poses_se3=list(arrays["world_from_cam"][reg]), timestamps=reg.astype(float))


def test_evo_writers_score_the_same_as_the_run(runs, tmp_path):
    from evo.core.trajectory import PosePath3D
    from evo.tools import file_interface

    for which in ("full", "partial"):
        run = runs[which]
        file_interface.write_tum_trajectory_file(str(tmp_path / f"{which}.tum"), _evo_trajectory(run))
        scored, _ = do_score(tmp_path / f"{which}.tum", tmp_path / "out")
        assert scored["registered"] == run["registered"]
        assert_same_metrics(run, scored)
    run = runs["full"]
    file_interface.write_kitti_poses_file(str(tmp_path / "full.kitti"),
                                          PosePath3D(poses_se3=list(npz(run)["world_from_cam"])))
    scored, _ = do_score(tmp_path / "full.kitti", tmp_path / "out")
    assert_same_metrics(run, scored)


def evo_ape_rmse(reference: Path, estimate: Path, results_zip: Path) -> tuple[float, float]:
    """`evo_ape tum REF EST --align --correct_scale`: (the rmse it prints, the rmse of its --save_results zip)."""
    import zipfile

    proc = subprocess.run([str(VENV_BIN / "evo_ape"), "tum", str(reference), str(estimate), "--align",
                           "--correct_scale", "--save_results", str(results_zip)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    printed = re.search(r"^\s*rmse\s+([0-9.eE+-]+)\s*$", proc.stdout, re.MULTILINE)
    assert printed, proc.stdout
    with zipfile.ZipFile(results_zip) as archive:
        saved = json.loads(archive.read("stats.json"))["rmse"]
    return float(printed.group(1)), float(saved)


@pytest.mark.parametrize("which", ["full", "partial"])
def test_evo_ape_command_line_reports_the_harness_ate(runs, tmp_path, which):
    run = runs[which]
    estimate = do_export(run, "tum", "-o", tmp_path / "est.txt")
    reference = do_export(run, "tum", "--reference", "-o", tmp_path / "ref.txt")
    printed, saved = evo_ape_rmse(reference, estimate, tmp_path / "ape.zip")
    assert abs(printed - run["metrics"]["ate_rmse"]) <= 5e-7  # evo prints 6 decimals
    assert abs(saved - run["metrics"]["ate_rmse"]) <= 1e-9


def test_pycolmap_own_writer_scores_the_same_as_the_run(runs, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    run = runs["partial"]
    model = pycolmap.Reconstruction(str(do_export(run, "colmap", "-o", tmp_path / "ours")))
    (tmp_path / "pycolmap").mkdir()
    model.write(str(tmp_path / "pycolmap"))  # pycolmap's own (binary) writer
    assert (tmp_path / "pycolmap" / "images.bin").is_file()
    scored, _ = do_score(tmp_path / "pycolmap", tmp_path / "out")
    assert scored["stats"]["colmap_files"] == "binary"
    assert_same_metrics(run, scored)


@pytest.mark.real_data
@pytest.mark.slow
def test_colmap_model_of_a_fern_run_written_by_pycolmap_scores_the_same(tmp_path):
    """`harness run --method colmap --dataset fern`; the model it keeps in its .files folder and its COLMAP export,
    each read and written again by pycolmap's own Reconstruction.write, scored on fern: the run's metrics."""
    from tests.conftest import require_data

    pycolmap = pytest.importorskip("pycolmap")
    require_data("nerf_llff_data/fern")
    run = runner.run(runner.RunRequest(method="colmap", dataset="fern", out_dir=tmp_path / "runs", device="cpu"))
    assert run["status"] == "ok", run["error"]
    names = [str(n) for n in npz(run)["image_names"]]
    models = {"exported": do_export(run, "colmap", "-o", tmp_path / "exported")}
    if run.get("files"):
        models.update(kept=next(Path(run["files"]).rglob("images.txt")).parent)
    for label, source in models.items():
        model = pycolmap.Reconstruction(str(source))
        # both models name their images as the scene does, so any tool matches them back
        assert {image.name for image in model.images.values()} <= set(names), label
        written = tmp_path / f"pycolmap-{label}"
        written.mkdir()
        model.write(str(written))
        js = tmp_path / f"{label}.json"
        res = invoke(score, ["--dataset", "fern", "--poses", written, "--out", tmp_path / "out",
                             "--json", js, "--name", f"external:colmap-{label}"])
        assert res.exit_code == 0, res.output + res.stderr
        scored = json.loads(js.read_text())
        assert_same_metrics(run, scored)
        assert scored["stats"]["colmap_files"] == "binary" and scored["stats"]["focal_err_rel_max"] < 1e-9


# --------------------------------------------------------------------------------------------------
# Tables: external rows beside built-in ones


def test_external_rows_sit_beside_built_in_rows_of_a_bench_table(tmp_path, monkeypatch):
    from harness.app import bench
    from harness.app.tables import load_results, markdown_table

    monkeypatch.setitem(registry.METHODS, "toy", registry.MethodSpec("toy", "tests.toy_methods:Toy", "test"))
    results, _, bench_dir = bench.bench(["toy"], [DATASET], [0], overrides=dict(TINY), out_dir=tmp_path,
                                        device="cpu")
    run_json = next(bench_dir.rglob("s0-*.json"))
    exported = do_export({"_json_path": str(run_json)}, "tum")
    scored, _ = do_score(exported, bench_dir, "--name", "external:toy-tum", json_dir=tmp_path / "json")
    table = markdown_table(load_results([bench_dir]))
    rows = [line for line in table.splitlines() if line.startswith(f"| {DATASET} |")]
    assert sorted(r.split("|")[2].strip() for r in rows) == ["external:toy-tum", "toy"]
    assert rows[0].split("|")[5:9] == rows[1].split("|")[5:9]  # the same ATE, ate_rel, rotation error, AUC


# --------------------------------------------------------------------------------------------------
# Bad input: one line naming the file (and line), exit 2, nothing written


def _colmap(folder: Path, images: str, cameras: str = "1 PINHOLE 96 72 80 80 48 36\n") -> Path:
    folder.mkdir()
    if cameras is not None:
        (folder / "cameras.txt").write_text(cameras)
    (folder / "images.txt").write_text(images)
    return folder


def _transforms(path: Path, names: list[str]) -> Path:
    path.write_text(json.dumps({"camera_angle_x": 1.0, "frames": [
        {"file_path": n, "transform_matrix": np.eye(4).tolist()} for n in names]}))
    return path


TUM_OK = "0 0 0 0 0 0 0 1\n"
BAD_INPUTS = {
    # name: (make the file in tmp_path -> path, fragments of the one line)
    "short line": (lambda d: _write(d / "p.txt", TUM_OK + "1 0 0 0\n"), ["p.txt:2", "expected 8 fields", "got 4"]),
    "malformed line": (lambda d: _write(d / "p.txt", TUM_OK + "1 0 0 x 0 0 0 1\n"), ["p.txt:2", "got 'x'"]),
    "not a rotation (matrix)": (lambda d: _write(d / "p.txt", "1 0 0 0 0 1 0 0 0 0 3 0\n"),
                                ["p.txt:1", "not a rotation matrix", "det 3", "max |R^T R - I| 8"]),
    "not a rotation (quaternion)": (lambda d: _write(d / "p.txt", TUM_OK + "1 0 0 0 0 0 0 2\n"),
                                    ["p.txt:2", "not a rotation", "norm is 2"]),
    "nan": (lambda d: _write(d / "p.txt", TUM_OK + "1 nan 0 0 0 0 0 1\n"), ["p.txt:2", "has nan"]),
    "inf": (lambda d: _write(d / "p.txt", "1 0 0 inf 0 1 0 0 0 0 1 0\n"), ["p.txt:1", "has inf"]),
    "duplicate names": (lambda d: _transforms(d / "transforms.json", ["view_001.png", "view_002.png", "view_001.png"]),
                        ["transforms.json: frame 2: duplicate image 'view_001.png' (also at frame 0)"]),
    "names that match no image": (
        lambda d: _transforms(d / "transforms.json", [f"img_{k}.png" for k in range(9)] + ["view_000.png"]),
        ["transforms.json: 9 of 10 names match no image of scene synthetic-forward (8 images)",
         "'img_0.png' (frame 0)", "'img_4.png' (frame 4)", "... 9 in all"]),
    "colmap folder without cameras": (lambda d: _colmap(d / "model", "1 1 0 0 0 0 0 0 1 view_000.png\n\n", None),
                                      ["model: COLMAP model lacks cameras.txt / cameras.bin", "found: images.txt"]),
    "colmap folder without images": (lambda d: _write(d / "model" / "cameras.txt", "1 PINHOLE 96 72 80 80 48 36\n"),
                                     ["model: COLMAP model lacks images.txt / images.bin", "found: cameras.txt"]),
    "empty file": (lambda d: _write(d / "p.txt", ""), ["p.txt: empty file"]),
    "empty colmap model": (lambda d: _colmap(d / "model", "# nothing\n"), ["images.txt: empty model"]),
    "undetectable format": (lambda d: _write(d / "p.txt", "1 2 3 4 5\n"),
                            ["p.txt: cannot tell the format (tried tum", "kitti", "colmap", "llff", "nerfstudio",
                             "harness", "--format"]),
    "undetectable folder": (lambda d: _write(d / "folder" / "notes.md", "hello"),
                            ["folder: cannot tell the format of this folder (tried colmap"]),
}


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path if path.suffix != ".md" else path.parent


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, case):
    make, fragments = BAD_INPUTS[case]
    path = make(tmp_path)
    out = tmp_path / "out"
    res = invoke(score, ["--dataset", DATASET, "--poses", path, "--out", out, *TINY_ARGS])
    assert res.exit_code == 2, res.output
    line = res.stderr.strip()
    assert line.startswith("error: ") and "\n" not in line and "Traceback" not in line, line
    for fragment in fragments:
        assert fragment in line, f"{fragment!r} not in {line!r}"
    assert not out.exists() or not any(out.rglob("*"))


def test_score_refuses_bad_options_before_writing(runs, tmp_path):
    tum = do_export(runs["full"], "tum", "-o", tmp_path / "p.txt")
    out = tmp_path / "out"
    cases = [
        (["--set", "model=1"], "model=1: only COLMAP files have sub-models"),
        (["--set", "model=x"], "expected int"),
        (["--set", "poses=other.txt"], "--set poses=...: give it as --poses"),
        (["--set", "init.preset=x"], "harness score has no first stage"),
        (["--name", "colmap"], "--name colmap: that is a built-in method's name"),
        (["--set", "dataset.n_frames=3"], "has no option 'n_frames'"),
    ]
    for extra, fragment in cases:
        res = invoke(score, ["--dataset", DATASET, "--poses", tum, "--out", out, *TINY_ARGS, *extra])
        assert res.exit_code == 2 and fragment in res.stderr, (extra, res.stderr)
    res = invoke(score, ["--dataset", "synthetic-nowhere", "--poses", tum, "--out", out])
    assert res.exit_code == 2 and "unknown dataset 'synthetic-nowhere'" in res.stderr
    assert not out.exists()


def test_export_refusals(runs, tmp_path):
    run = runs["partial"]
    cases = [
        (["--to", "kitti"], "kitti has no way to mark an unregistered image, and 1 of 8 are (view_003.png)"),
        (["--to", "llff"], "llff has no way to mark an unregistered image"),
        (["--to", "tum", "--binary"], "--binary applies to --to colmap only"),
    ]
    for extra, fragment in cases:
        res = invoke(export, [run["_json_path"], *extra, "-o", tmp_path / "x"])
        assert res.exit_code == 2 and fragment in res.stderr, (extra, res.stderr)
    assert not (tmp_path / "x").exists()
    target = do_export(run, "tum", "-o", tmp_path / "t.txt")
    res = invoke(export, [run["_json_path"], "--to", "tum", "-o", target])
    assert res.exit_code == 2 and "exists; export never overwrites unless asked (--force)" in res.stderr
    assert invoke(export, [run["_json_path"], "--to", "tum", "-o", target, "--force"]).exit_code == 0
    res = invoke(export, [tmp_path / "missing.json", "--to", "tum"])
    assert res.exit_code == 2 and "missing.json: results file not found" in res.stderr


def test_export_without_the_scene_assumes_image_sizes_and_says_so(runs, tmp_path):
    run = dict(json.loads(Path(runs["full"]["_json_path"]).read_text()))
    run["dataset"] = "fern"  # a dataset this data root does not hold
    js = tmp_path / "run.json"
    js.write_text(json.dumps(run))
    js.with_suffix(".npz").write_bytes(Path(runs["full"]["_json_path"]).with_suffix(".npz").read_bytes())
    res = CliRunner().invoke(export, [str(js), "--to", "colmap", "--data-root", str(tmp_path / "no-data")],
                             catch_exceptions=False)
    assert res.exit_code == 0, res.stderr
    assert "image sizes assumed from the principal points (2 cx + 1, 2 cy + 1): dataset 'fern' not found" in res.stderr
    assert "1 PINHOLE 96 72 " in (tmp_path / "run.colmap" / "cameras.txt").read_text()  # centred: exact here


def test_colmap_sub_models_the_largest_or_model_n_said_on_stderr_and_in_stats(runs, tmp_path):
    do_export(runs["full"], "colmap", "-o", tmp_path / "sparse" / "0")
    do_export(runs["partial"], "colmap", "-o", tmp_path / "sparse" / "1", "--binary")
    scored, res = do_score(tmp_path, tmp_path / "out")
    assert "took COLMAP sub-model 0 (8 images; the largest; --set model=N takes another); others: 1: 7" in res.stderr
    assert scored["stats"]["colmap_model"] == "0" and scored["stats"]["colmap_models"] == {"0": 8, "1": 7}
    assert_same_metrics(runs["full"], scored)
    scored, res = do_score(tmp_path / "sparse", tmp_path / "out", "--set", "model=1", "--force")
    assert "took COLMAP sub-model 1 (7 images; asked with model=N); others: 0: 8" in res.stderr
    assert scored["stats"]["colmap_model"] == "1" and scored["config"]["method"]["model"] == 1
    assert_same_metrics(runs["partial"], scored)


def test_score_of_a_runs_own_files_gives_its_metrics(runs, tmp_path):
    for which in ("full", "partial"):
        run = runs[which]
        for path in (Path(run["_json_path"]), Path(run["_json_path"]).with_suffix(".npz")):
            scored, _ = do_score(path, tmp_path / "out", "--force")
            assert scored["stats"]["poses_format"] == "harness" and scored["registered"] == run["registered"]
            assert_same_metrics(run, scored)
            assert scored["stats"]["focal_err_rel_mean"] == pytest.approx(FOCAL_OFF - 1, abs=1e-12)
