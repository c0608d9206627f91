"""Speed and memory benchmarks of rlteach against Stable-Baselines3.

Run them with ``rlteach bench`` (see ``book/performance.md``); each
``bench_*.py`` module also runs on its own with ``python -m``.
"""
