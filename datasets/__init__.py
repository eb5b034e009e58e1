"""Scene loaders (one module per format) and the synthetic scene generator.

This top-level name clashes with the Hugging Face `datasets` package; `harness.app.compat.check_datasets_package()`
detects when that one is imported instead of this one.
"""
