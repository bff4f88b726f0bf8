"""Shared pytest set-up: a hypothesis profile (LIFD_HYPOTHESIS env var), Triton before GL, and
what a test does when no OpenGL context exists (`no_gl`)."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import NoReturn

import pytest
from hypothesis import HealthCheck, settings

# Loads Triton before any test opens an OpenGL context (see lifd.envs: in the other order the
# two LLVMs crash the process).
import lifd.envs  # noqa: F401

settings.register_profile("dev", max_examples=60, deadline=None)
settings.register_profile(
    "ci", max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("LIFD_HYPOTHESIS", "dev"))


def _no_gl(reason: object) -> NoReturn:
    """Skip a rendering test without OpenGL; under ``CI=true`` fail instead (a broken GL stack on
    the CI machine must not read as green)."""
    message = f"no OpenGL context for MuJoCo: {reason}"
    if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
        pytest.fail(f"{message} (CI=true: rendering must work here)")
    pytest.skip(message)


@pytest.fixture(scope="session")
def no_gl() -> Callable[[object], NoReturn]:
    """``no_gl(reason)``: skip (or fail under ``CI=true``) a test that cannot render."""
    return _no_gl
