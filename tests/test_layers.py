"""The layer contract (docs/design.md "Layers"): harness.core < datasets < methods < harness.app.

Two checks: import-linter's static "layers" contract from pyproject.toml (every import statement, also lazy ones
inside functions), and importing each layer alone in a fresh interpreter, which must not pull in a layer above it.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

PROJECT = Path(__file__).resolve().parents[1]
LAYERS = ["harness.core", "datasets", "methods", "harness.app"]
MODULES = {
    "harness.core": ["harness.core.geometry", "harness.core.metrics", "harness.core.scene", "harness.core.method",
                     "harness.core.options", "harness.core.recorder", "harness.core.probe"],
    "datasets": ["datasets.llff", "datasets.blender", "datasets.strecha", "datasets.middlebury", "datasets.matches",
                 "datasets.synthetic"],
    "methods": ["methods.sfm.method", "methods.colmap", "methods.flow.essential", "methods.transnet.method",
                "methods.nerf.method", "methods.transnet.train"],
}


def test_import_linter_layers_contract():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.skip("import-linter is not installed (pip install -e '.[test]')")
    out = subprocess.run([exe, "--config", str(PROJECT / "pyproject.toml")], cwd=PROJECT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-2000:]
    assert "1 kept, 0 broken" in out.stdout


@pytest.mark.parametrize("layer", ["harness.core", "datasets", "methods"])
def test_layer_imports_alone(layer):
    above = LAYERS[LAYERS.index(layer) + 1:]
    code = (
        "import sys\n"
        f"for m in {MODULES[layer]!r}: __import__(m)\n"
        f"bad = sorted(m for m in sys.modules if any(m == a or m.startswith(a + '.') for a in {above!r}))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=PROJECT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"{layer} pulled in upper layers: {out.stdout.strip()}"


def test_no_import_cycle_between_flow_modules():
    """The generic chain never imports an estimator (the edge check is injected)."""
    code = "import sys, methods.flow.chain; print('methods.flow.essential' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=PROJECT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False"
