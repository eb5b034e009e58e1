"""Classical incremental Structure-from-Motion (the `sfm` method), written in this project.

Modules by topic: epipolar (8-point F, RANSAC, E from F, pose candidates, cheirality), triangulation,
pnp, bundle (sparse bundle adjustment), features (SIFT and given-matches front ends), incremental (the
reconstruction loop) and method (the harness Method class `SfM`). The estimators are pure numpy/scipy
functions; failures on degenerate input raise `DegenerateError`.
"""

from methods.sfm.errors import DegenerateError

__all__ = ["DegenerateError"]
