"""Hypothesis profiles of the fuzz suite (docs/reliability.md, "Fuzzing").

``ci`` (the default): derandomized — the same examples on every run, no example database —
and small, so the folder stays within about a minute on a loaded 2-core machine.
``long``: ``HYPOTHESIS_PROFILE=long`` runs 80× as many examples per property (2000 where CI
runs 25), randomized, for a search before a release; a failure prints the seed to replay it.
Expensive properties (a checkpoint load, a socket round trip) run a fraction of the profile's
count (``fuzz.common.examples``).
"""

import os

from hypothesis import HealthCheck, settings

_COMMON = {"deadline": None, "database": None, "print_blob": True,
           "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large,
                                     HealthCheck.function_scoped_fixture]}
settings.register_profile("ci", max_examples=25, derandomize=True, **_COMMON)
settings.register_profile("long", max_examples=2000, derandomize=False, **_COMMON)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
