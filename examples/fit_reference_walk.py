"""Check the objective against the original GPDM code, then refit its walk from scratch.

Needs ../shared/data/wang_gpdm_reference (skips with a message otherwise). Quick when CI is set.
"""

import os
import sys
import warnings
from pathlib import Path

import numpy as np

from torch_gpdm import GPDM

REFERENCE = Path(__file__).resolve().parents[1].parent / "shared/data/wang_gpdm_reference/example_model.npz"


def main() -> None:
    if not REFERENCE.exists():
        sys.exit(f"reference model not found at {REFERENCE}")
    arrays = np.load(REFERENCE)
    warnings.simplefilter("ignore", UserWarning)  # the reference Y keeps 4 constant columns
    reference = GPDM.from_wang(
        arrays["Y"], arrays["X"], arrays["theta"], arrays["thetad"], arrays["w"], arrays["segments"], arrays["modelType"]
    )
    print(f"objective at the original's MAP point: {reference.neg_log_posterior().item():.10f} (original: -3549.9764075214)")

    model = GPDM(arrays["Y"], latent_dim=3, center=False)  # the original's initialisation
    model, history = model.fit(rounds=10 if os.environ.get("CI") else 100, iterations=10)
    print(f"refit from PCA: {history.objective[0]:.2f} -> {history.final_objective:.2f} in {history.seconds:.1f} s")


if __name__ == "__main__":
    main()
