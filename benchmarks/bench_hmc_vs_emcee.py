"""Effective samples per second of HMC and of emcee, side by side, on one trajectory target.

Target: 100 new latent steps (300 free coordinates) of the GPDM trained on the reference walk
(the original code's MAP model in ``wang_gpdm_reference``: q=3, second order, linear+RBF), the
training latents, hyperparameters and first two states fixed (TPAMI section 5.1). Both samplers
start at the mean prediction and evaluate the same batched log-density; both ESS values are
Stan's multi-chain estimator on the sampled trajectories (emcee's walkers taken as chains), and
emcee's own autocorrelation-time ESS is printed too. Wall time includes warm-up / burn-in.

emcee in 300 dimensions needs >= 602 walkers and mixes slowly: its ESS from a short run is an
over-estimate (the autocorrelation time is under-estimated), which favours emcee here. A speed-up
is printed only when both runs have split R-hat < 1.1 (otherwise ``speedup`` is null: an ESS
from unmixed chains counts their starting points).
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch
from _common import SHARED_DATA, emit, require

from torch_gpdm import GPDM, diagnostics
from torch_gpdm.ensemble import run_emcee
from torch_gpdm.sampling import TrajectoryTarget, sample_trajectories

#: the split R-hat below which a run's ESS is trusted
RHAT_OK = 1.1


def reference_model() -> GPDM:
    data = np.load(require(SHARED_DATA / "wang_gpdm_reference" / "example_model.npz"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the reference Y has 4 constant columns
        return GPDM.from_wang(data["Y"], data["X"], data["theta"], data["thetad"], data["w"], data["segments"],
                              data["modelType"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=100, help="new latent steps T")
    parser.add_argument("--chains", type=int, default=16, help="HMC chains, batched (16 cost about as much as 4)")
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--samples", type=int, default=200)
    parser.add_argument("--leapfrog", type=int, default=20, help="leapfrog steps per HMC transition")
    parser.add_argument("--walkers", type=int, default=0, help="emcee walkers (default 2 T q + 2)")
    parser.add_argument("--burn", type=int, default=200)
    parser.add_argument("--emcee-steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = reference_model()

    generator = torch.Generator().manual_seed(args.seed)
    hmc = sample_trajectories(model, args.steps, args.samples, chains=args.chains, warmup=args.warmup,
                              n_steps=args.leapfrog, adapt_mass=True, generator=generator)
    hmc_report = hmc.summary()
    emit("trajectory_hmc", steps=args.steps, dims=args.steps * model.latent_dim, chains=args.chains,
         warmup=args.warmup, samples=args.samples, leapfrog=args.leapfrog,
         **{k: hmc_report[k] for k in ("acceptance", "divergences", "ess_min", "ess_median", "rhat_max", "seconds",
                                       "ess_per_second")})

    target = TrajectoryTarget(model, args.steps)
    walkers = args.walkers or 2 * target.dim + 2
    centre = target.flatten(target.mean_prediction)
    # a small ball around the mean prediction, about the size of the one-step noise
    initial = centre + target.noise.sqrt() * torch.randn(walkers, target.dim, dtype=centre.dtype, generator=generator)
    ens = run_emcee(target, initial, steps=args.emcee_steps, burn=args.burn, generator=generator)
    ens_report = diagnostics.summarize(ens.samples, seconds=ens.seconds)
    emcee_ess = float(walkers * ens.samples.shape[1] / np.max(ens.autocorr_time()))
    emit("trajectory_emcee", steps=args.steps, dims=target.dim, walkers=walkers, burn=args.burn,
         samples=args.emcee_steps, acceptance=float(ens.acceptance.mean()), ess_min=ens_report["ess_min"],
         ess_median=ens_report["ess_median"], rhat_max=ens_report["rhat_max"], emcee_autocorr_ess_min=emcee_ess,
         seconds=ens.seconds, ess_per_second=ens_report["ess_min"] / ens.seconds)
    best_emcee = max(ens_report["ess_min"], emcee_ess) / ens.seconds
    # An ESS from chains that have not mixed (R-hat > 1.1) counts the starting points, not the
    # target: no speed-up is claimed unless both samplers pass.
    mixed = {"hmc": hmc_report["rhat_max"] < RHAT_OK, "emcee": ens_report["rhat_max"] < RHAT_OK}
    speedup = hmc_report["ess_per_second"] / best_emcee if all(mixed.values()) else None
    emit("trajectory_hmc_vs_emcee", steps=args.steps, hmc_ess_per_second=hmc_report["ess_per_second"],
         emcee_ess_per_second=best_emcee, hmc_mixed=mixed["hmc"], emcee_mixed=mixed["emcee"], speedup=speedup,
         target_speedup=10.0)


if __name__ == "__main__":
    main()
