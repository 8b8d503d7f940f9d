"""Benchmarks of lightning_canon: ``python -m benchmarks [--json PATH] [--quick]``.

Each ``bench_*`` module holds one measurement as a plain function returning a dict of figures
(no work at import); :mod:`benchmarks.__main__` runs them in one process and prints the ratios
against their targets.
"""
