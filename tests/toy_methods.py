"""Small methods for tests of the runner's contract and of its fault handling (registered by the tests only).

Toy returns identity poses (or its first stage's), after reading the reference it is told to read. Its `fault`
option injects what the fault tests need at a known point of the run: a signal to its own process, an exception,
or a large log (to fill a small disk).
"""

from __future__ import annotations

import dataclasses
import os
import signal

import numpy as np

from harness.core.method import Method, MethodResult
from harness.core.options import Options, option


@dataclasses.dataclass(frozen=True)
class ToyOptions(Options):
    read: str = option("none", "what reference the toy reads", choices=("none", "poses", "first_pose"))
    declare: bool = option(True, "declare what it reads")
    init: str = option("identity", "start: identity, or a method / results JSON (first stage)")
    fault: str = option("none", "fault to inject in run()", choices=("none", "sigterm", "sighup", "sigint", "raise",
                                                                      "big_log"))


class Toy(Method):
    """Returns its initial poses (or identity) after reading the reference it was told to read."""

    name = "toy"
    description = "test method"
    Options = ToyOptions
    presets = {"default": {}, "sneaky": {"read": "poses", "declare": False}}
    init_option = "init"
    init_builtin = ("identity",)

    @classmethod
    def reference_needs(cls, options):
        return frozenset({options.read} - {"none"}) if options.declare else frozenset()

    def run(self, inputs, recorder=None, probe=None):
        n = inputs.n_images
        if self.options.fault in ("sigterm", "sighup", "sigint"):
            os.kill(os.getpid(), getattr(signal, self.options.fault.upper()))
        elif self.options.fault == "raise":
            raise RuntimeError("injected failure")
        elif self.options.fault == "big_log":
            noise = np.random.default_rng(self.seed).integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
            for k in range(8):  # ~25 MB of incompressible pixels
                recorder.set_step(k)
                recorder.log_image("render/noise", noise, jpeg=False)
        poses = np.repeat(np.eye(4)[None], n, 0)
        if self.options.read == "poses":
            poses = inputs.reference.poses()
        elif self.options.read == "first_pose":
            poses[:] = inputs.reference.first_pose()
        if inputs.initial is not None:
            poses = inputs.initial.world_from_cam.copy()
        poses[:, :3, 3] += np.arange(n)[:, None] * [1.0, 0, 0]  # distinct centres, so the metrics are defined
        return MethodResult(poses, np.ones(n, bool), stats={"had_initial": inputs.initial is not None})
