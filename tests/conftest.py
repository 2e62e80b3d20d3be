"""Shared fixtures."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.shipped import shipped_path


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded generator: every test is reproducible."""
    return np.random.default_rng(20041)


@pytest.fixture(scope="session")
def hdri_dir() -> Path:
    """Folder of the four CC0 HDR maps shipped with the package."""
    return shipped_path("hdri")
