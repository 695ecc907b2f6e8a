"""Side-by-side measurements that print tables; run from the repository root as modules, e.g.
``python -m benchmarks.localize --hloc``. They use the package's public API, the recipes and, for the hloc-style
DISK+LightGlue baseline, ``benchmarks.hloc_baseline``."""
