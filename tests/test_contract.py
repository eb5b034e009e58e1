"""The method contract (docs/design.md "Methods"): what a method sees, typed options, composition in the runner.

A toy method registered for these tests reads the reference the way a method could try to; the registered methods
are checked through the runner in tests/test_all_methods.py and for their options below.
"""

from __future__ import annotations

import json
import typing
from pathlib import Path

import numpy as np
import pytest

from harness.app import registry, runner
from harness.core.errors import HarnessError
from harness.core.method import run_on_scene
from harness.core.options import describe_options
from harness.core.scene import ReferenceNotDeclared
from tests.toy_methods import Toy

TINY = {"dataset.n_views": "4", "dataset.width": "96", "dataset.height": "72"}


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(registry.METHODS, "toy", registry.MethodSpec("toy", "tests.toy_methods:Toy", "test"))
    return Toy


def _scene():
    return registry.load_scene("synthetic-forward", options={k.split(".", 1)[1]: v for k, v in TINY.items()})


def test_inputs_carry_no_reference_fields():
    inputs, reference = _scene().split()
    for name in ("world_from_cam", "depth", "points"):
        assert not hasattr(inputs, name)
    assert reference is not None and reference.world_from_cam.shape == (4, 4, 4)


def test_undeclared_reference_read_is_refused(toy):
    scene = _scene()
    with pytest.raises(ReferenceNotDeclared):
        run_on_scene(Toy.create("sneaky"), scene)
    for read in ("poses", "first_pose"):
        res = run_on_scene(Toy.create(read=read), scene)  # declared: allowed
        assert res.registered.all()
    # declaring one key does not open another
    inputs, _ = scene.split({"first_pose"})
    with pytest.raises(ReferenceNotDeclared):
        inputs.reference.poses()


def test_uses_reference_in_results_json(toy, tmp_path):
    res = runner.run(runner.RunRequest("toy", "synthetic-forward", overrides={**TINY, "read": "first_pose"},
                                       out_dir=tmp_path, device="cpu"))
    assert res["status"] == "ok" and res["uses_reference"] == ["first_pose"]
    res = runner.run(runner.RunRequest("toy", "synthetic-forward", overrides=TINY, out_dir=tmp_path / "b",
                                       device="cpu"))
    assert res["uses_reference"] == []
    res = runner.run(runner.RunRequest("toy", "synthetic-forward", preset="sneaky", overrides=TINY,
                                       out_dir=tmp_path / "c", device="cpu"))
    assert res["status"] == "failed" and "without declaring" in res["error"]


def _bad_values(cls) -> list[tuple[str, str]]:
    """(key, value) pairs every one of which the method's Options must refuse."""
    hints = typing.get_type_hints(cls.Options)
    bad = [("no_such_option_xyz", "1")]
    for info in describe_options(cls.Options):
        tp = info.type
        if tp.startswith(("int", "float", "list[int]", "list[float]")):
            bad.append((info.name, "not-a-number"))
        elif tp.startswith("bool"):
            bad.append((info.name, "maybe"))
        if info.choices:
            bad.append((info.name, "not-a-choice"))
        if info.minimum is not None and tp.startswith(("int", "float")):
            bad.append((info.name, str(info.minimum - 1)))
    assert hints
    return bad


@pytest.mark.parametrize("method", sorted(registry.METHODS))
def test_every_bad_option_is_refused_before_anything_is_written(method, tmp_path):
    cls = registry.method_class(method)
    cases = _bad_values(cls)
    assert len(cases) > 1
    for key, value in cases:
        out = tmp_path / f"{key}"
        with pytest.raises(HarnessError) as exc:
            runner.run(runner.RunRequest(method, "synthetic-forward", overrides={**TINY, key: value}, out_dir=out,
                                         device="cpu", json_path=out / "also.json"))
        assert key in str(exc.value), (key, value, str(exc.value))
        assert "\n" not in str(exc.value)
        assert not out.exists() or not any(out.rglob("*")), f"{method} {key}={value} left files"


@pytest.mark.parametrize("method", sorted(registry.METHODS))
def test_every_option_has_help_and_every_preset_resolves(method):
    cls = registry.method_class(method)
    infos = describe_options(cls.Options)
    assert infos and all(i.help.strip() for i in infos), [i.name for i in infos if not i.help.strip()]
    assert "default" in cls.presets
    for preset in cls.presets:
        opts = cls.resolve(preset)
        assert isinstance(opts, cls.Options)
        assert cls.reference_needs(opts) <= {"poses", "first_pose", "baseline"}


def test_harness_options_lists_every_option_of_every_method():
    from click.testing import CliRunner

    from harness.app.cli import main

    out = CliRunner().invoke(main, ["options"])
    assert out.exit_code == 0, out.output
    for name in registry.METHODS:
        cls = registry.method_class(name)
        assert f"{name}: " in out.output
        for info in describe_options(cls.Options):
            assert f"  {info.name} ({info.type}, default" in out.output and info.help in out.output


def test_two_step_run_is_composed_by_the_runner(toy, tmp_path):
    """init=<method> runs the first stage as a full recorded run; both results are linked."""
    res = runner.run(runner.RunRequest("toy", "synthetic-forward", overrides={**TINY, "init": "flow-essential"},
                                       out_dir=tmp_path, device="cpu"))
    assert res["status"] == "ok", res["error"]
    assert res["stats"]["had_initial"] is True
    link = res["init"]
    assert link["method"] == "flow-essential" and Path(link["results"]).is_file()
    first = json.loads(Path(link["results"]).read_text())
    assert first["status"] == "ok" and Path(first["recording"]).is_file()
    # the second stage starts from the first stage's poses: same rotations
    a = np.load(first["poses"])["world_from_cam"]
    b = np.load(res["poses"])["world_from_cam"]
    np.testing.assert_allclose(a[:, :3, :3], b[:, :3, :3], atol=1e-12)
    # and the same again from the JSON, through --init-from's route
    res2 = runner.run(runner.RunRequest("toy", "synthetic-forward", overrides={**TINY, "init": link["results"]},
                                        out_dir=tmp_path / "again", device="cpu"))
    assert res2["init"] == {"results": link["results"]}
    np.testing.assert_allclose(np.load(res2["poses"])["world_from_cam"], b, atol=1e-12)


def test_first_stage_options_are_checked_before_anything_runs(toy, tmp_path):
    with pytest.raises(HarnessError, match="first stage flow-essential"):
        runner.run(runner.RunRequest("toy", "synthetic-forward", out_dir=tmp_path, device="cpu",
                                     overrides={**TINY, "init": "flow-essential", "init.chain": "bogus"}))
    with pytest.raises(HarnessError, match="init=nonsense"):
        runner.run(runner.RunRequest("toy", "synthetic-forward", out_dir=tmp_path, device="cpu",
                                     overrides={**TINY, "init": "nonsense"}))
    assert not tmp_path.exists() or not any(tmp_path.rglob("*"))
