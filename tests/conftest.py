"""Shared test fixtures: the read-only real data next to the checkout (``../shared/data``).

The data is never copied into the repository; tests that need it skip when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def require_file(relative: str | Path) -> Path:
    """Path of ``SHARED_DATA / relative``, or ``pytest.skip`` naming the missing file."""
    path = SHARED_DATA / relative
    if not path.is_file():
        pytest.skip(f"real-data file not available: {path} (shared data lives in ../shared/data)")
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Root of the shared real data; skips the test when the folder is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not available: {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture
def shared_file(shared_data):
    """``shared_file("cmu_mocap_walk/35_01.amc")`` -> Path, skipping if that file is missing."""
    return require_file


#: the original code's MAP model of a CMU walk, with its exact objective (see its PROVENANCE.md)
REFERENCE_WALK = "wang_gpdm_reference/example_model.npz"


@pytest.fixture(scope="session")
def walk() -> dict:
    """The arrays of the reference walk model (``Y``, ``X``, ``theta``, ``thetad``, ``w``, ...)."""
    with np.load(require_file(REFERENCE_WALK)) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(autouse=True, scope="session")
def single_thread():
    """Run the suite's torch work on one intra-op thread, then restore the setting.

    The test kernels are ~100 x 100: a second thread buys nothing, and on a loaded 2-core
    machine OpenMP's spinning threads made a 4 s fit take 70-140 s."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
