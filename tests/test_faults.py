"""Fault injection: signals, full disks, unwritable folders, name clashes, bad result files (issue 16).

Each test asserts what is on disk afterwards: either a run's complete set (.rrd closed, .npz, JSON last) or nothing
of it, never an .rrd without its JSON. Faults are injected at known points: the toy method signals its own process
inside `run`, a patched loader or writer signals during loading or writing, a tmpfs of a few hundred KB fills up,
and a non-root user meets a read-only folder.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from harness.app import bench, recording, registry, runner, tables
from harness.core.errors import HarnessError

PROJECT = Path(__file__).resolve().parents[1]
TINY = {"dataset.n_views": "4", "dataset.width": "96", "dataset.height": "72"}


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(registry.METHODS, "toy", registry.MethodSpec("toy", "tests.toy_methods:Toy", "test"))


def _req(out, **kw):
    overrides = {**TINY, **kw.pop("overrides", {})}
    return runner.RunRequest("toy", "synthetic-forward", overrides=overrides, out_dir=Path(out), device="cpu", **kw)


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in Path(folder).rglob("*") if p.is_file()) if Path(folder).exists() else []


def _assert_no_orphans(folder: Path) -> None:
    """Every .rrd has its JSON beside it, and every JSON its .npz."""
    for rrd in Path(folder).rglob("*.rrd"):
        assert rrd.with_suffix(".json").is_file(), f"{rrd} has no JSON"
    for js in Path(folder).rglob("*.json"):
        if js.name not in ("results.json", "also.json"):
            assert js.with_suffix(".npz").is_file(), f"{js} has no .npz"


# --- signals -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fault, signum", [("sigterm", signal.SIGTERM), ("sighup", signal.SIGHUP),
                                           ("sigint", signal.SIGINT)])
def test_signal_during_the_method_writes_an_interrupted_run(toy, tmp_path, fault, signum):
    with pytest.raises(runner.RunInterrupted) as exc:
        runner.run(_req(tmp_path, overrides={"fault": fault}))
    assert exc.value.signum == signum and exc.value.written
    (js,) = list(tmp_path.rglob("*.json"))
    res = json.loads(js.read_text())
    assert res["status"] == "interrupted" and signal.Signals(signum).name in res["error"]
    from rerun.chunk import RrdReader

    RrdReader(str(js.with_suffix(".rrd"))).store()  # closed: footer written, readable as a whole
    _assert_no_orphans(tmp_path)


def test_an_ignored_hangup_stays_ignored(toy, tmp_path, monkeypatch):
    """`nohup harness run ...`: SIGHUP was ignored before the run, so a hangup does not end it."""
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        res = runner.run(_req(tmp_path, overrides={"fault": "sighup"}))
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert res["status"] == "ok"
    _assert_no_orphans(tmp_path)


def test_signal_during_loading_writes_nothing(toy, tmp_path, monkeypatch):
    real = registry.load_scene_resolved

    def load_then_signal(*args, **kwargs):
        real(*args, **kwargs)
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(registry, "load_scene_resolved", load_then_signal)
    with pytest.raises(runner.RunInterrupted) as exc:
        runner.run(_req(tmp_path))
    assert exc.value.signum == signal.SIGTERM and not exc.value.written
    assert _files(tmp_path) == []


def test_signal_while_writing_leaves_nothing_half_written(toy, tmp_path, monkeypatch):
    real = runner.atomic_write_json

    def signal_then_write(path, obj):
        os.kill(os.getpid(), signal.SIGTERM)
        real(path, obj)

    monkeypatch.setattr(runner, "atomic_write_json", signal_then_write)
    with pytest.raises(runner.RunInterrupted) as exc:
        runner.run(_req(tmp_path))
    assert not exc.value.written
    assert [p for p in _files(tmp_path) if p.suffix in (".rrd", ".json", ".npz")] == []


def _cli(args, env=None, user=None, timeout=300):
    """`harness ARGS` in a fresh interpreter with the toy method registered (it is not in the shipped registry)."""
    code = ("import sys; from harness.app import registry; "
            "registry.register_method('toy', 'tests.toy_methods:Toy', 'test'); "
            "from harness.app.cli import main; sys.argv = ['harness'] + sys.argv[1:]; main()")
    cmd = [sys.executable, "-c", code, *args]
    if user is not None:
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups", *cmd]
    full_env = {**os.environ, "PYTHONPATH": str(PROJECT), **(env or {})}
    return subprocess.run(cmd, cwd=PROJECT, capture_output=True, text=True, timeout=timeout, env=full_env)


def test_cli_exit_status_is_128_plus_signal(tmp_path):
    sets = [a for k, v in {**TINY, "fault": "sigterm"}.items() for a in ("--set", f"{k}={v}")]
    out = _cli(["run", "-m", "toy", "-d", "synthetic-forward", "--device", "cpu", "--out", str(tmp_path), *sets])
    assert out.returncode == 128 + signal.SIGTERM, out.stderr
    assert "results written with status 'interrupted'" in out.stderr
    assert "Traceback" not in out.stderr and "Fatal Python error" not in out.stderr
    _assert_no_orphans(tmp_path)
    assert len(list(tmp_path.rglob("*.json"))) == 1


# --- output locations ---------------------------------------------------------------------------------------------

@pytest.fixture
def small_tmpfs(tmp_path):
    """A 400 KB tmpfs (root only); skipped where it cannot be mounted."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True)
    if ok.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {ok.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_leaves_previous_files_intact_and_no_orphans(toy, small_tmpfs, monkeypatch):
    monkeypatch.setattr(runner, "MIN_FREE_BYTES", 0)  # let the run start on the tiny disk, so the write fails
    # Rerun's disconnect() on the full disk blocked for good in about 1 of 15 runs here: the recorder's close gives
    # up after these limits (its own defaults, 120 + 30 s, are for real runs), and the run still fails in one line
    monkeypatch.setattr(recording, "FLUSH_TIMEOUT_S", 10.0)
    monkeypatch.setattr(recording, "DISCONNECT_TIMEOUT_S", 5.0)
    first = runner.run(_req(small_tmpfs, json_path=small_tmpfs / "also.json"))
    assert first["status"] == "ok"
    before = (small_tmpfs / "also.json").read_bytes()
    with pytest.raises(HarnessError) as exc:
        runner.run(_req(small_tmpfs, overrides={"fault": "big_log"}, json_path=small_tmpfs / "also.json",
                        force=True))
    message = str(exc.value)
    assert "could not be written" in message and "\n" not in message
    assert (small_tmpfs / "also.json").read_bytes() == before  # the earlier result is intact
    _assert_no_orphans(small_tmpfs)
    assert len(list(small_tmpfs.rglob("*.rrd"))) == 1  # only the first run's


def test_too_little_free_space_is_refused_before_the_run(toy, small_tmpfs):
    with pytest.raises(HarnessError, match="MB free"):
        runner.run(_req(small_tmpfs / "out"))
    assert _files(small_tmpfs) == []


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("setpriv") is None,
                    reason="needs root to run the CLI as another user (setpriv)")
@pytest.mark.parametrize("target", ["--out", "--json"])
def test_unwritable_output_is_one_line_before_the_run(target):
    # outside pytest's tmp_path, whose parents only root may enter
    scratch = Path(tempfile.mkdtemp(prefix="harness-nobody-"))
    scratch.chmod(0o777)
    locked = scratch / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    out_dir = locked / "runs" if target == "--out" else scratch / "runs"
    args = ["run", "-m", "toy", "-d", "synthetic-forward", "--device", "cpu", "--out", str(out_dir),
            *[a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]]
    if target == "--json":
        args += ["--json", str(locked / "r.json")]
    try:
        out = _cli(args, user="65534", env={"HARNESS_CACHE": str(scratch / "cache"), "HOME": str(scratch)})
        assert out.returncode == 2, out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "not writable" in lines[0] and str(locked) in lines[0], out.stderr
        assert _files(locked) == [] and not (scratch / "runs").exists()
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def test_existing_results_are_not_overwritten_without_force(toy, tmp_path):
    target = tmp_path / "copy.json"
    target.write_text("{}")
    with pytest.raises(HarnessError, match="--force"):
        runner.run(_req(tmp_path / "out", json_path=target))
    assert target.read_text() == "{}" and _files(tmp_path / "out") == []
    res = runner.run(_req(tmp_path / "out", json_path=target, force=True))
    assert json.loads(target.read_text())["run_id"] == res["run_id"]


def test_bad_seeds_are_refused_naming_the_option(toy, tmp_path):
    for seed in (-1, 2**64):
        with pytest.raises(HarnessError, match="--seed"):
            runner.run(_req(tmp_path, seed=seed))
    assert _files(tmp_path) == []


# --- benches ------------------------------------------------------------------------------------------------------

def _fern_copy(root: Path, name: str) -> Path:
    from tests.conftest import require_data

    src = require_data("nerf_llff_data/fern")
    dst = root / name / "fern"
    dst.mkdir(parents=True)
    (dst / "poses_bounds.npy").write_bytes((src / "poses_bounds.npy").read_bytes())
    images = next(p for p in (src / "images_8", src / "images") if p.is_dir())
    shutil.copytree(images, dst / images.name)
    return dst


def test_bench_keys_runs_by_dataset_identity_not_folder_name(toy, tmp_path):
    a, b = _fern_copy(tmp_path, "A"), _fern_copy(tmp_path, "B")
    results, table, bench_dir = bench.bench(["toy"], [f"llff:{a}", f"llff:{b}"], [0], out_dir=tmp_path / "out",
                                            device="cpu")
    assert [r["status"] for r in results] == ["ok", "ok"]
    assert results[0]["_json_path"] != results[1]["_json_path"]
    assert len(list(bench_dir.rglob("*.json"))) == 3  # two runs + results.json
    _assert_no_orphans(bench_dir)


def test_bench_refuses_the_same_run_twice(toy, tmp_path):
    with pytest.raises(HarnessError, match="plans one run twice"):
        bench.bench(["toy"], ["synthetic-forward"], [0, 0], out_dir=tmp_path, device="cpu")
    assert _files(tmp_path) == []


def test_bench_with_a_poisoned_dataset_ends_with_its_table(toy, tmp_path):
    good = _fern_copy(tmp_path, "good")
    bad = _fern_copy(tmp_path, "bad")
    arr = np.load(bad / "poses_bounds.npy")
    arr[3, 0] = np.nan
    np.save(bad / "poses_bounds.npy", arr)
    results, table, bench_dir = bench.bench(["toy"], [f"llff:{good}", f"llff:{bad}", "synthetic-forward"], [0],
                                            overrides=None, out_dir=tmp_path / "out", device="cpu")
    status = {r["dataset"]: r for r in results}
    assert status[f"llff:{good}"]["status"] == "ok" and status["synthetic-forward"]["status"] == "ok"
    poisoned = status[f"llff:{bad}"]
    assert poisoned["status"] == "failed" and "poses_bounds.npy" in poisoned["error"]
    assert len(table.splitlines()) == 2 + 3 and "poses_bounds.npy" in table
    assert (bench_dir / "table.md").is_file()
    _assert_no_orphans(bench_dir)


# --- readers ------------------------------------------------------------------------------------------------------

def test_compare_skips_files_that_are_not_results(toy, tmp_path):
    res = runner.run(_req(tmp_path))
    (tmp_path / "garbage.json").write_text("{not json")
    (tmp_path / "other.json").write_text(json.dumps({"hello": 1}))
    (tmp_path / "typed.json").write_text(json.dumps({"method": 3, "status": "ok"}))
    (tmp_path / "list.json").write_text("[1, 2]")
    warnings: list[str] = []
    rows = tables.load_results([tmp_path], warn=warnings.append)
    assert [r["run_id"] for r in rows] == [res["run_id"]]
    assert len(warnings) == 4 and all(w.count("\n") == 0 for w in warnings)
    assert any("garbage.json" in w for w in warnings)
    assert "toy" in tables.markdown_table(rows)


def test_repair_rrd_refuses_missing_and_garbage_input(tmp_path):
    from harness.app.recording import repair_rrd

    with pytest.raises(HarnessError, match="no such recording"):
        repair_rrd(tmp_path / "missing.rrd", tmp_path / "out.rrd")
    garbage = tmp_path / "garbage.rrd"
    garbage.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(HarnessError, match="not a readable Rerun recording"):
        repair_rrd(garbage, tmp_path / "out.rrd")
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    with pytest.raises(HarnessError):
        repair_rrd(empty, tmp_path / "out.rrd")
    assert not (tmp_path / "out.rrd").exists()


def test_stale_temporary_folders_are_swept(tmp_path):
    from harness.core.tempdirs import PREFIX, run_tempdir, sweep_stale

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    stale = tmp_path / f"{PREFIX}colmap-{dead}-123456"  # an all-digit random part must not be taken as the pid
    stale.mkdir()
    with run_tempdir("colmap", root=tmp_path) as live:
        removed = sweep_stale(tmp_path)
        assert removed == [stale] and live.is_dir()
    assert not live.exists() and list(tmp_path.iterdir()) == []


def test_a_scene_smaller_than_the_method_needs_is_refused_before_anything_is_written(tmp_path):
    """A one-image scene ran to "ok" before; the runner checks the method's declared minimum after loading."""
    one = _fern_copy(tmp_path, "one")
    np.save(one / "poses_bounds.npy", np.load(one / "poses_bounds.npy")[:1])
    for folder in [p for p in one.iterdir() if p.is_dir()]:
        for image in sorted(folder.iterdir())[1:]:
            image.unlink()
    out = tmp_path / "out"
    with pytest.raises(HarnessError, match="sfm needs at least 2 images; scene .* has 1"):
        runner.run(runner.RunRequest("sfm", f"llff:{one}", out_dir=out, device="cpu"))
    assert _files(out) == []


def test_ctrl_c_during_loading_says_nothing_was_written(toy, tmp_path, monkeypatch):
    from click.testing import CliRunner

    from harness.app.cli import main

    def interrupted_load(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(registry, "load_scene_resolved", interrupted_load)
    out = CliRunner().invoke(main, ["run", "-m", "toy", "-d", "synthetic-forward", "--out", str(tmp_path),
                                    *[a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]])
    assert out.exit_code == 130
    assert "nothing was written" in out.stderr and "results written" not in out.stderr
    assert _files(tmp_path) == []
