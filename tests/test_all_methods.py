"""One reduced run of every registered method through the real runner (nerfstudio's integration-test idea).

Each method runs with its "test" preset when it has one (the smallest configuration that exercises the whole
method), else "default", on a small synthetic forward-facing scene. The assertion is on behaviour every
method shares: the run completes, writes its files, registers the anchor view at least, and reports metrics.
Accuracy bars per method live in that method's own tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness.app import registry, runner


@pytest.mark.parametrize("method", sorted(registry.METHODS))
def test_reduced_run_of_every_method(method, tmp_path):
    cls = registry.method_class(method)
    preset = "test" if "test" in cls.presets else "default"
    overrides = {"dataset.n_views": "8", "dataset.width": "256", "dataset.height": "192"}
    if method in ("colmap", "glomap"):
        # One thread: COLMAP's threads draw from their own generators, so its result can depend on their timing.
        # colmap found no model on this scene in 2 of ~5 full CI runs from a fresh clone (one serial, one beside
        # another test worker), never alone or in the working checkout; 19 of its 28 pairs verify as calibrated
        # with 308-412 inliers. verbose: on a failure pytest shows COLMAP's own log.
        overrides.update({"num_threads": "1", "verbose": "true"})
    req = runner.RunRequest(method=method, dataset="synthetic-forward", preset=preset, out_dir=tmp_path,
                            device="cpu", overrides=overrides)
    res = runner.run(req)
    assert res["status"] == "ok", res["error"]
    assert res["n_images"] == 8 and res["n_registered"] >= 3, res.get("stats")
    assert res["metrics"]["ate_rel"] is not None and res["metrics"]["ate_rel"] >= 0
    saved = json.loads(Path(res["_json_path"]).read_text())
    assert saved["status"] == "ok" and Path(saved["recording"]).stat().st_size > 0
