"""Shared pytest set-up: a hypothesis profile chosen by the LIFD_HYPOTHESIS env var."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile("dev", max_examples=60, deadline=None)
settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("LIFD_HYPOTHESIS", "dev"))
