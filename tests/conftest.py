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


# ------------------------------------------------------------------ the command-line tests' fixtures


class Ran:
    """A finished command: its exit ``code`` and what it wrote to ``out`` / ``err``."""

    def __init__(self, code: int, out: str, err: str):
        self.code, self.out, self.err = code, out, err

    def refused(self, *words: str) -> bool:
        """Exit 2 with one error line (no traceback) that holds every word."""
        lines = [line for line in self.err.splitlines() if line.strip()]
        return (self.code == 2 and "Traceback" not in self.err and len(lines) == 1 and "error:" in lines[0]
                and all(w in lines[0] for w in words))


def cycle_data(frames: int = 60, dims: int = 5, seed: int = 0) -> np.ndarray:
    """A noisy loop in ``dims`` channels (a stand-in for a gait)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 6 * np.pi, frames)
    latent = np.stack([np.cos(t), np.sin(t)], axis=1)
    return np.tanh(latent @ rng.standard_normal((2, dims))) + 0.01 * rng.standard_normal((frames, dims))


@pytest.fixture
def cli(capsys):
    """``cli(*argv) -> Ran``: a ``torch-gpdm`` command run in-process, its exit code and output."""
    from torch_gpdm.app.cli.main import main

    def run(*argv):
        capsys.readouterr()
        try:
            code = main([str(a) for a in argv])
        except SystemExit as stop:  # argparse's usage errors
            code = stop.code
        captured = capsys.readouterr()
        return Ran(code, captured.out, captured.err)

    return run


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A GPDM (q=2) on a noisy loop, fitted for a few rounds and saved as ``fit`` saves it."""
    from torch_gpdm.app.cli.main import main

    folder = tmp_path_factory.mktemp("tiny")
    np.save(folder / "data.npy", cycle_data())
    assert main(["fit", str(folder / "data.npy"), "--latent-dim", "2", "--rounds", "2",
                 "--out", str(folder / "model.pt")]) == 0
    return folder / "model.pt"
