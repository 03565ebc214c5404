"""Effective samples per second of HMC and of emcee, side by side, on one trajectory target.

Target: 100 new latent steps (300 free coordinates) of the GPDM trained on the reference walk
(the original code's MAP model in ``wang_gpdm_reference``: q=3, second order, linear+RBF), the
training latents, hyperparameters and first two states fixed (TPAMI section 5.1). Both samplers
start at the mean prediction and evaluate the same trajectory density; both ESS values are
Stan's multi-chain estimator on the sampled trajectories (emcee's walkers taken as chains), and
emcee's own autocorrelation-time ESS is printed too. Wall time includes warm-up / burn-in.

HMC moves in the GP's standardised innovations by default (``--precondition innovations``,
:mod:`torch_gpdm.sampling.reparam`: an exact bijection in which the target is a standard normal; its
log-density is computed through the change of variables, log-Jacobian included). Its leapfrog
follows the density's analytic gradient there, ``-eps`` (``--leapfrog-gradient analytic``, the
default: one honest density evaluation per transition, for the Metropolis test, which keeps the
chain exact), or differentiates the honest density by autograd (``autograd``: 12-15x dearer).
emcee gets its recommended >= 2 d walkers on the untransformed density (its cheapest evaluation)
and the same wall-clock budget as HMC (``--emcee-seconds``, default HMC's time), or, with
``--emcee-coordinates innovations``, the same coordinates as HMC.

emcee in 300 dimensions mixes slowly, and the usual ESS estimators need mixed chains: on an
unmixed ensemble Stan's ESS counts the walkers' starting points (about half the walker count)
and emcee's autocorrelation time is under-estimated. So both runs are also scored against
ground truth: ``--exact`` independent exact draws (standard normal innovations pushed through
the exact transform) give each run's ESS from the errors of its means and second moments
(:func:`torch_gpdm.mcmc.diagnostics.ess_against_exact`), which needs no mixing assumption.
``speedup`` is the ratio of those ESS per second; ``speedup_stan`` the ratio of Stan's ESS per
second, printed only when both runs have split R-hat < 1.1. Give emcee more time with
``--emcee-seconds``.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

from torch_gpdm import GPDM
from torch_gpdm.mcmc import diagnostics
from torch_gpdm.mcmc.ensemble import run_emcee
from torch_gpdm.sampling.reparam import InnovationWhitening
from torch_gpdm.sampling.trajectories import TrajectoryTarget, exact_trajectories, sample_trajectories

from _common import SHARED_DATA, emit, require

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
    parser.add_argument("--warmup", type=int, default=30)
    parser.add_argument("--samples", type=int, default=50)
    parser.add_argument("--leapfrog", type=int, default=6, help="leapfrog steps per HMC transition")
    parser.add_argument("--step-size", type=float, default=0.25,
                        help="HMC's initial step size, then adapted (a standard normal in d = 300 needs ~d^-1/4)")
    parser.add_argument("--precondition", default="innovations", choices=["innovations", "laplace", "none"])
    parser.add_argument("--leapfrog-gradient", default="auto", choices=["auto", "analytic", "autograd"],
                        help="what HMC's leapfrog follows (auto: analytic in innovations, else autograd)")
    parser.add_argument("--walkers", type=int, default=0, help="emcee walkers (default 2 T q + 2)")
    parser.add_argument("--emcee-seconds", type=float, default=0.0,
                        help="emcee's wall-clock budget (default: as long as HMC took)")
    parser.add_argument("--emcee-coordinates", default="latents", choices=["latents", "innovations"])
    parser.add_argument("--exact", type=int, default=4000, help="exact draws for the ground truth")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    model = reference_model()

    target = TrajectoryTarget(model, args.steps)
    begin = time.perf_counter()
    exact = exact_trajectories(target, args.exact, generator=torch.Generator().manual_seed(args.seed + 1))
    exact = target.flatten(exact)
    emit("trajectory_exact", steps=args.steps, dims=target.dim, draws=args.exact, seconds=time.perf_counter() - begin)

    generator = torch.Generator().manual_seed(args.seed)
    precondition = None if args.precondition == "none" else args.precondition
    hmc = sample_trajectories(model, args.steps, args.samples, chains=args.chains, warmup=args.warmup,
                              n_steps=args.leapfrog, step_size=args.step_size, adapt_mass=precondition != "innovations",
                              precondition=precondition, leapfrog_gradient=args.leapfrog_gradient,
                              generator=generator)
    hmc_report = hmc.summary()
    hmc_exact = diagnostics.ess_against_exact(hmc.chains.flatten(2), exact)
    emit("trajectory_hmc", steps=args.steps, dims=args.steps * model.latent_dim, chains=args.chains,
         warmup=args.warmup, samples=args.samples, leapfrog=args.leapfrog, precondition=args.precondition,
         leapfrog_gradient=args.leapfrog_gradient,
         step_size=float(np.mean(hmc_report["step_size"])),
         **{k: hmc_report[k] for k in ("acceptance", "divergences", "ess_min", "ess_median", "rhat_max", "seconds",
                                       "ess_per_second")},
         ess_vs_exact=hmc_exact, ess_vs_exact_per_second=hmc_exact["ess"] / hmc_report["seconds"])

    walkers = args.walkers or 2 * target.dim + 2
    centre = target.flatten(target.mean_prediction)
    # a small ball around the mean prediction, about the size of the one-step noise
    initial = centre + target.noise.sqrt() * torch.randn(walkers, target.dim, dtype=centre.dtype, generator=generator)
    density = target
    if args.emcee_coordinates == "innovations":
        whitening = InnovationWhitening(target)
        density, initial = whitening, whitening.from_target(initial)
    budget = args.emcee_seconds or hmc_report["seconds"]
    # Ensemble steps that fit the budget, from a short timed probe; half of them burn-in.
    begin = time.perf_counter()
    run_emcee(density, initial, steps=3, generator=torch.Generator().manual_seed(args.seed))
    per_step = (time.perf_counter() - begin) / 3
    total = max(20, int(budget / per_step))
    ens = run_emcee(density, initial, steps=total - total // 2, burn=total // 2, generator=generator)
    while ens.seconds < budget:  # the probe over-estimated the cost: use the rest of the budget
        more = run_emcee(density, state=ens.state, steps=max(1, int((budget - ens.seconds) / per_step)))
        draws = ens.samples.shape[1]
        ens.acceptance = (draws * ens.acceptance + more.samples.shape[1] * more.acceptance) / (
            draws + more.samples.shape[1])
        ens.samples, ens.state = torch.cat([ens.samples, more.samples], 1), more.state
        ens.seconds += more.seconds
    if args.emcee_coordinates == "innovations":
        with torch.no_grad():  # in chunks: the recursion holds (rows, T, T) and (rows, T, Np) buffers
            flat = ens.samples.reshape(-1, target.dim)
            ens.samples = torch.cat([whitening.to_target(rows) for rows in flat.split(1024)]).reshape(
                ens.samples.shape)
    ens_report = diagnostics.summarize(ens.samples, seconds=ens.seconds)
    ens_exact = diagnostics.ess_against_exact(ens.samples, exact)
    emcee_ess = float(walkers * ens.samples.shape[1] / np.max(ens.autocorr_time()))
    emit("trajectory_emcee", steps=args.steps, dims=target.dim, walkers=walkers, burn=total // 2,
         samples=int(ens.samples.shape[1]), coordinates=args.emcee_coordinates, acceptance=float(ens.acceptance.mean()), ess_min=ens_report["ess_min"],
         ess_median=ens_report["ess_median"], rhat_max=ens_report["rhat_max"], emcee_autocorr_ess_min=emcee_ess,
         seconds=ens.seconds, ess_per_second=ens_report["ess_min"] / ens.seconds, ess_vs_exact=ens_exact,
         ess_vs_exact_per_second=ens_exact["ess"] / ens.seconds)
    # Stan's ESS from chains that have not mixed (R-hat > 1.1) counts their starting points: its
    # ratio is printed only when both samplers pass; the ratio against exact draws always is.
    mixed = {"hmc": hmc_report["rhat_max"] < RHAT_OK, "emcee": ens_report["rhat_max"] < RHAT_OK}
    best_emcee = max(ens_report["ess_min"], emcee_ess) / ens.seconds
    speedup_stan = hmc_report["ess_per_second"] / best_emcee if all(mixed.values()) else None
    hmc_rate, emcee_rate = hmc_exact["ess"] / hmc_report["seconds"], ens_exact["ess"] / ens.seconds
    emit("trajectory_hmc_vs_emcee", steps=args.steps, hmc_ess_vs_exact_per_second=hmc_rate,
         emcee_ess_vs_exact_per_second=emcee_rate, speedup=hmc_rate / emcee_rate if emcee_rate > 0 else None,
         hmc_mixed=mixed["hmc"], emcee_mixed=mixed["emcee"], speedup_stan=speedup_stan, target_speedup=10.0)


if __name__ == "__main__":
    main()
