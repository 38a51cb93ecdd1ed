"""Shared fixtures: paths to the peers' real data in ../shared/data and a seeded RNG."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

TESTS_DIR = Path(__file__).resolve().parent
sys.path.insert(0, str(TESTS_DIR))  # so tests can `import strategies`

SHARED_DATA = TESTS_DIR.parent.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the real peer data (read-only); tests that need it skip if it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
sys.path.insert(0, str(TESTS_DIR / "registration"))  # shared simulated pointer sessions


@pytest.fixture(scope="session")
def phantom_plan_dir(tmp_path_factory) -> Path:
    """The twin's phantom (seed 0) exported as a plan bundle at 1 mm voxels (`endoar plan export`), read-only."""
    from endoar.anatomy.plan import export_phantom_plan

    out = tmp_path_factory.mktemp("phantom_plan") / "plan"
    export_phantom_plan(out, seed=0, voxel_mm=1.0)
    return out
