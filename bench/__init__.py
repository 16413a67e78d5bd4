"""soundservo's benchmarks, run from the repository root as `python -m bench.NAME` (`--help` on each).

Shared: bench/cache.py (the one cache root and its folders), bench/options.py (the command-line
conventions: `--seeds` as `soundservo sim` reads it, one-line errors), bench/rooms.py (generated
rooms with exact truth).
"""
