"""Shared test setup. Hypothesis is derandomized (seeded) so every run draws the same cases."""

from hypothesis import settings

settings.register_profile("piezod", derandomize=True, deadline=None, max_examples=60)
settings.load_profile("piezod")
