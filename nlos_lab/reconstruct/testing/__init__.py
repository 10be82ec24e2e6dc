"""Slow, obvious references and synthetic data the fast reconstruction is tested against.

Not used by the reconstruction itself: the tests, the benchmarks and self-checks import these.
"""
