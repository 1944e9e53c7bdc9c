"""Suite-wide test settings.

Hypothesis's per-example deadline is a timing assertion, and on a shared, noisy machine a
single slow example (a preemption, a first import) is not a bug in the code under test: the
deadline is off everywhere. Timing bounds live in the tests that need them, as generous safety
bounds, and timing claims in ``bench/``.
"""

from hypothesis import settings

settings.register_profile("twoport", deadline=None)
settings.load_profile("twoport")
