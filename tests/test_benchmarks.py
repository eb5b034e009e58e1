"""The prepared device check (benchmarks/device_fern.py) runs end to end on the CPU, shrunk, so it cannot rot
between the sessions that are lent a GPU (issue 15 item 4)."""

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
