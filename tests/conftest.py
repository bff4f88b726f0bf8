"""Shared pytest set-up: a hypothesis profile (LIFD_HYPOTHESIS env var), Triton before GL."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

# Loads Triton before any test opens an OpenGL context (see lifd.envs: in the other order the
# two LLVMs crash the process).
import lifd.envs  # noqa: F401

settings.register_profile("dev", max_examples=60, deadline=None)
settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("LIFD_HYPOTHESIS", "dev"))
