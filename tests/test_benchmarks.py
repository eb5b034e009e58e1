"""The benchmark scripts that tests can run: the prepared device check (benchmarks/device_fern.py) end to end on
the CPU, shrunk, so it cannot rot between the sessions that are lent a GPU (issue 15 item 4), and
benchmarks/pose_modes.py on a poses file of known error."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from tests.conftest import require_data

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "device_fern.py"
SHRUNK = ["--set", "max_size=32", "--set", "n_rays=32", "--set", "n_samples=8"]


def test_device_check_runs_its_three_stages_and_scores_each(tmp_path):
    require_data("nerf_llff_data/fern")
    cmd = [sys.executable, str(SCRIPT), "--device", "cpu", "--probe-steps", "2", "--minutes", "0",
           "--tiny-steps", "4", "--out", str(tmp_path), *SHRUNK]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert [x["stage"] for x in lines] == ["probe", "paper_time_boxed", "tiny"]
    # the time box of 0 minutes runs the probe's steps; each stage ran the steps it says, on every image
    assert [x["steps"] for x in lines] == [2, 2, 4]
    assert [x["preset"] for x in lines] == ["paper", "paper", "tiny"]
    for x in lines:
        assert x["device"] == "cpu" and x["n_registered"] == 20
        assert all(math.isfinite(x[k]) and x[k] > 0 for k in ("barf_rot_deg", "barf_trans_x100", "ate_rel", "time_s"))
        assert x["curve"]["step"][-1] == x["steps"] and len(x["curve"]["barf_rot_deg"]) == len(x["curve"]["step"])
    assert lines[0]["paper_200k_hours_at_this_rate"] > 0
    assert lines[1]["barf_paper"] == {"barf_rot_deg": 0.191, "barf_trans_x100": 0.192, "steps": 200000}
    # the same lines in --out, for the device tool to bring back
    assert [json.loads(x) for x in (tmp_path / "device_fern.json").read_text().splitlines()] == lines


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_device_check_without_cuda_says_so_and_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cuda", "--out", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == ["device_fern: --device cuda, but torch sees no CUDA device"]
    assert not any(tmp_path.iterdir())  # nothing written


def test_device_check_without_the_scene_says_where_it_looked_and_exits_2(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPT), "--device", "cpu", "--data", str(tmp_path / "none"),
                           "--out", str(tmp_path / "out")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("device_fern: dataset 'fern' not found")
    assert str(tmp_path / "none" / "nerf_llff_data" / "fern") in lines[0]
    assert not (tmp_path / "out").exists()  # nothing written


def test_pose_modes_prints_the_modes_and_the_orientation_check_of_a_run(tmp_path):
    """benchmarks/pose_modes.py on a poses file whose orientations are all turned by 0.5 deg about the reference's
    x (centres exact): BARF's 0.5 deg as common pitch, 0 after the orientation alignment, and the centres' rms
    rising from 0; a file without reference poses: one line naming it, exit 2."""
    import numpy as np

    from harness.core import geometry as g

    xs, ys = np.meshgrid(np.linspace(-2, 2, 5), np.linspace(-1, 1, 4))
    centres = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(20)])
    ref = np.stack([g.make_pose(np.eye(3), c) for c in centres])
    est = ref.copy()
    est[:, :3, :3] = g.so3_exp(np.radians([0.5, 0.0, 0.0])) @ est[:, :3, :3]
    np.savez(tmp_path / "run.npz", world_from_cam=est, ref_world_from_cam=ref, registered=np.ones(20, bool))
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "pose_modes.py"), str(tmp_path / "run.json")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    cells = [c.strip() for c in out.stdout.splitlines()[2].strip("|").split("|")]
    assert cells[0] == "run" and float(cells[1]) == pytest.approx(0.5, abs=1e-3)
    assert float(cells[3]) == pytest.approx(0.5, abs=0.01)  # pitch
    assert float(cells[8]) == pytest.approx(0.0, abs=1e-3)
    rms_barf, rms_orient = (float(x) for x in cells[9].split("->"))
    assert rms_barf < 1e-4 and rms_orient > 1e-3
    np.savez(tmp_path / "bad.npz", world_from_cam=est)
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "pose_modes.py"), str(tmp_path / "bad.npz")],
                         capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert bad.returncode == 2 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1
    assert "bad.npz" in bad.stderr
