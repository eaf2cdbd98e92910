"""Test-wide settings.

Hypothesis draws fresh random examples on every run by default, which is what a developer wants
locally: each run explores new cases. CI sets ``HYPOTHESIS_PROFILE=ci`` (see ``.ci/run``): the
same examples on every run (``derandomize``), so a submission's CI result depends on its code and
not on the draw, and a failure prints the blob that reproduces it.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
