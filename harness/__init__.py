"""pose-harness: an experiment harness for camera-pose estimation.

Layers (each imports only the ones below it; tests/test_layers.py checks it):

    harness.app     runner, CLI, bench, registry, recording (Rerun), tables   -- the application
    methods         pose-estimation methods, one package or module per family
    datasets        loaders (one per format) and the synthetic generator
    harness.core    conventions, geometry, metrics, scene / inputs / reference types, method protocol, options
"""

__version__ = "0.2.0"
