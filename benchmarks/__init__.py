"""Benchmarks: ``python -m benchmarks [NAME ...] [-- ARGS]`` runs ``benchmarks/bench_<NAME>.py`` (all without a name).

Each module has ``main(argv: list[str] | None = None) -> int`` and prints its results as a
markdown table with the command, the machine and the date, ready for docs/benchmarks.md.
"""
