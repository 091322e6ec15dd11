"""The project's benchmarks: one module per figure in docs/benchmarks.md.

Each module runs as `python -m benchmarks.<name> [options]` from the repository root (with `source
scripts/env.sh`), has a `main(argv=None) -> int` that parses its own options, and can be imported by tests.
"""
