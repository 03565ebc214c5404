"""``torch-gpdm sample``: HMC samples of new latent trajectories from a trained model.

Writes into ``--out DIR``: ``samples.csv`` (every sample's latent states and their projection
to the data's units, with predictive sd), ``samples.npz`` (the same as arrays), ``diagnostics.json``
(``acceptance``, ``ess_min``, ``rhat_max``, ``seconds`` and more) and the latent-space figure
``fig2_latent_samples.png``. Every file is written atomically.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
from pathlib import Path

import numpy as np
import torch

from torch_gpdm import __version__
from torch_gpdm.files import atomic_write, write_json
from torch_gpdm.model import GPDM

from .arguments import nonnegative_int, positive_float, positive_int
from .outputs import Output, RunLock, check_outputs

log = logging.getLogger("torch_gpdm.sample")


def _save_npz(path: Path, **arrays) -> Path:
    buffer = io.BytesIO()
    np.savez(buffer, **{name: a.detach().cpu().numpy() for name, a in arrays.items()})
    return atomic_write(path, lambda stream: stream.write(buffer.getvalue()))


#: what ``--out DIR`` receives
OUTPUTS = ("samples.csv", "samples.npz", "fig2_latent_samples.png", "diagnostics.json")
#: fewest draws per chain: split R-hat and the ESS need this many to mean anything
MIN_DRAWS = 50
#: draws per trajectory kept: the chains' ESS runs well below their draw count, so they draw this many times more
DRAWS_PER_SAMPLE = 4


def draws_per_chain(samples: int, chains: int) -> int:
    """Draws each chain makes for ``samples`` kept trajectories: enough that the effective sample
    size can reach ``samples`` (:data:`DRAWS_PER_SAMPLE` draws a kept one) and the diagnostics
    are sound (:data:`MIN_DRAWS`)."""
    return max(MIN_DRAWS, math.ceil(DRAWS_PER_SAMPLE * samples / chains))


def kept_draws(total: int, samples: int) -> torch.Tensor:
    """``samples`` indices spread evenly over ``total`` chain-major draws (every chain, early and late)."""
    return torch.linspace(0, total - 1, samples).round().long()


def cmd_sample(args) -> int:
    check_outputs([Output("--out", Path(args.out), names=OUTPUTS)], [args.model])
    with RunLock(Path(args.out)):
        return _sample(args)


def _sample(args) -> int:
    from torch_gpdm.plotting import plot_trajectory_samples
    from torch_gpdm.sampling.trajectories import sample_trajectories

    from .gpdm import write_trajectory

    model = GPDM.load(args.model)
    chains = args.chains
    per_chain = draws_per_chain(args.samples, chains)
    generator = torch.Generator(device=model.X.device).manual_seed(args.seed)
    options = {"adapt_step_size": args.adapt, "adapt_mass": args.adapt_mass,
               "precondition": None if args.precondition == "none" else args.precondition,
               "leapfrog_gradient": args.leapfrog_gradient, "step_size": args.step_size}
    log.info("sampling %d chains x %d draws after %d warm-up transitions (%d leapfrog steps each, %s coordinates)",
             chains, per_chain, args.warmup, args.leapfrog, args.precondition)
    result = sample_trajectories(model, args.steps, per_chain, chains=chains, warmup=args.warmup,
                                 n_steps=args.leapfrog, generator=generator, progress=args.progress, **options)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = result.summary()  # the diagnostics of every draw
    kept = kept_draws(chains * per_chain, args.samples)
    report.update(draws=chains * per_chain, draws_per_chain=per_chain, chains=chains, samples=args.samples)
    result = dataclasses.replace(result, chains=result.latents[kept][None], obs_mean=result.obs_mean[kept],
                                 obs_var=result.obs_var[kept])
    report.update(model=str(args.model), seed=args.seed, warmup=args.warmup, leapfrog=args.leapfrog,
                  adapt_step_size=args.adapt, adapt_mass=args.adapt_mass, precondition=args.precondition,
                  leapfrog_gradient=args.leapfrog_gradient, torch_gpdm_version=__version__)
    write_trajectory(out / "samples.csv", model, result.latents)
    _save_npz(out / "samples.npz", latents=result.latents, obs_mean=result.obs_mean, obs_var=result.obs_var,
              mean_prediction=result.mean_prediction, start=result.start)
    plot_trajectory_samples(model, result, path=out / "fig2_latent_samples.png")
    write_json(out / "diagnostics.json", report)
    def shown(value, fmt):
        return "n/a" if value is None else format(value, fmt)

    print(
        f"sampled {chains} chains x {per_chain} draws of {args.steps} steps (after {args.warmup} warm-up transitions "
        f"of {args.leapfrog} leapfrog steps, {args.precondition} coordinates) in {report['seconds']:.1f} s and kept "
        f"{args.samples} evenly spaced draws: "
        f"acceptance {report['acceptance']:.2f}, ESS min {shown(report['ess_min'], '.1f')}, "
        f"R-hat max {shown(report['rhat_max'], '.3f')}, {report['divergences']} divergences; wrote {out}/"
    )
    if report["rhat_max"] is None or report["rhat_max"] > 1.05 or (report["ess_min"] or 0) < args.samples:
        log.warning("R-hat %s or the smallest ESS %s (of %d samples asked for) says the chains have not mixed: "
                    "sample longer (--warmup, --chains) before reading spreads off these samples",
                    shown(report["rhat_max"], ".3f"), shown(report["ess_min"], ".1f"), args.samples)
    return 0


def register(commands) -> None:
    """Add the ``sample`` subcommand to the ``torch-gpdm`` parser's subcommands."""
    parser = commands.add_parser("sample", help="HMC samples of new latent trajectories from a trained model")
    parser.add_argument("model", type=Path, help="checkpoint written by 'fit' or 'demo'")
    parser.add_argument("--steps", type=positive_int, default=100, help="new latent steps per trajectory (default 100)")
    parser.add_argument("--samples", type=positive_int, default=20, help="trajectories to keep in all (default 20)")
    parser.add_argument("--out", type=Path, required=True, help="folder to write")
    parser.add_argument("--chains", type=positive_int, default=16, help="independent chains, batched (default 16: "
                        "about the cost of 4)")
    parser.add_argument("--warmup", type=nonnegative_int, default=30,
                        help="adapting transitions per chain (default 30)")
    parser.add_argument("--leapfrog", type=positive_int, default=6,
                        help="leapfrog steps per transition (default 6; the original moved the latents with 100)")
    parser.add_argument("--step-size", type=positive_float, default=0.25,
                        help="first leapfrog step size, adapted in warm-up (default 0.25)")
    parser.add_argument("--adapt", choices=("dual_averaging", "band"), default="dual_averaging",
                        help="step-size rule: dual averaging to 0.8, or the original's 0.6-0.9 band")
    parser.add_argument("--adapt-mass", action="store_true", help="adapt a diagonal mass matrix in warm-up")
    parser.add_argument("--precondition", choices=("laplace", "innovations", "none"), default="innovations",
                        help="sample in the GP's standardised innovations (default: an exact bijection in which "
                             "the target is a standard normal, so long trajectories mix), in coordinates whitened at "
                             "the mode, or move the latents themselves as the original code did")
    parser.add_argument("--leapfrog-gradient", choices=("auto", "analytic", "autograd"), default="auto",
                        help="what the leapfrog follows: with innovations, the density's analytic gradient "
                             "there (auto/analytic: one density evaluation per transition, still exact) or "
                             "autograd through the transform (12-15x dearer per leapfrog step)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.set_defaults(run=cmd_sample)
