"""The NeRF family's view in a recording: a training image rendered at its current pose.

Layout (through the generic recorder; namespaced by method in benches):
    render/<view>/rgb      the rendered colour (JPEG), at the current `step`
    render/<view>/depth    the rendered depth, in the initial poses' units
Scrubbing the `step` timeline shows the field (and the view's pose) converge.
"""

from __future__ import annotations

import numpy as np


def log_render(recorder, trainer, view: int, world_per_norm: float) -> None:
    """Render training image `view` with `trainer` (methods.nerf.trainer.NerfTrainer) at its current pose and log
    colour and depth at `render/<view>/...` (current time). world_per_norm: length of one normalised-frame unit
    in the initial poses' units (depth is logged in those). Renders nothing when the recorder is off: a full
    image costs as much as many training steps, and rendering draws no random numbers, so skipping it changes
    no result."""
    if not recorder.enabled:
        return
    rgb, depth = trainer.render_image(int(view))
    recorder.log_image(f"render/{int(view)}/rgb", (rgb * 255).astype(np.uint8))
    recorder.log_depth(f"render/{int(view)}/depth", depth * world_per_norm)
