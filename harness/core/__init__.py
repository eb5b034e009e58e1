"""The core layer: pose conventions, geometry, metrics, scene and reference types, the method protocol.

Imports nothing of the project above it (datasets, methods, harness.app)."""
