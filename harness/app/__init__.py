"""The application layer: runner, CLI, bench, registry, recording and tables (on top of everything else)."""
