"""Shared fixtures: the course's assets (skipped where absent) and a fixed-seed RNG.

The suite runs on every core, one pytest worker per core (``-n auto`` in pyproject.toml): most of a test's time is
Dr.Jit tracing and compiling kernels, on one thread, so one process left a 2-core machine half idle. Each worker's
Dr.Jit pool gets its share of the cores, so that the workers' kernels do not oversubscribe them.
"""
import os

import numpy as np
import pytest

import materials  # noqa: F401  (first: chooses libLLVM and the variant before Mitsuba starts)
from scenes.assets import asset

if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    import drjit as dr

    dr.set_thread_count(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))


@pytest.fixture
def shared_asset():
    """``shared_asset("tp", "bumpmap.png")`` -> Path, or skip the test when the assets are absent."""

    def get(*parts):
        path = asset(*parts)
        if path is None:
            pytest.skip(f"shared asset {'/'.join(parts)} not available (set PBRFIT_ASSETS)")
        return path

    return get


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
