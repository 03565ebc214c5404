"""Seconds per objective + gradient: our sparse GPDM beside GPyTorch's and GPy's Bayesian GP-LVMs.

Same data, same machine, same number of inducing points: the CMU-35 training set (N = 2613, D = 59,
standardised) and synthetic bat flights concatenated to N = 20,000 (as ``bench_scaling.py``), q = 3.
The libraries' models have no dynamics (a GP-LVM, not a GPDM), so this compares the cost of one
evaluation of each package's training objective and its gradient, not the models:

* torch-gpdm: ``GPDM(..., inducing=M)``, Titsias' collapsed bound for the observation GP and the
  dynamics GP, MAP latents;
* GPyTorch 1.15 ``BayesianGPLVM`` as its documentation builds it (a batch of D GPs with their own
  inducing points, a variational distribution over the latents, ``VariationalELBO``), full batch;
* GPy ``BayesianGPLVM`` (collapsed bound, variational latents), one ``_objective_grads`` call.

Packages not installed are reported as such (they are not dependencies of torch-gpdm); GPy needs its
own environment here (``--only gpy`` with that environment's python). One JSON line per
(package, N). CMU-35 reconstruction errors are not computed for the libraries: neither ships a
test-time inference of new latents under missing outputs.

    python benchmarks/bench_gplvm_libraries.py [--inducing 200] [--only torch-gpdm gpytorch gpy]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import numpy as np

from _common import SHARED_DATA, emit

NAME = "gplvm_libraries"


def datasets(sizes) -> dict[str, np.ndarray]:
    from bench_scaling import flights

    out = {}
    mat = SHARED_DATA / "cmu_mocap_walk" / "cmu35WalkJog.mat"
    if mat.exists():
        from torch_gpdm.datasets.cmu35 import load_cmu35

        bench = load_cmu35(mat.parent)
        out["CMU-35 train (2613 x 59)"] = np.concatenate([(s - bench.mean) / bench.sd for s in bench.train])
    for n_frames in sizes:
        data = np.concatenate(flights(n_frames))
        out[f"synthetic flights ({n_frames} x {data.shape[1]})"] = (data - data.mean(0)) / data.std(0)
    return out


def _median_seconds(step, repeats: int = 3) -> float:
    step()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def ours(data: np.ndarray, inducing: int) -> float:
    import torch

    from torch_gpdm import GPDM

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        model = GPDM(torch.as_tensor(data), 3, inducing=inducing)

    def step():
        model.zero_grad()
        model.neg_log_posterior().backward()

    return _median_seconds(step)


def gpytorch_bgplvm(data: np.ndarray, inducing: int) -> float:
    import gpytorch
    import torch
    from gpytorch.models.gplvm import BayesianGPLVM, VariationalLatentVariable

    torch.manual_seed(0)
    y = torch.as_tensor(data, dtype=torch.float64)
    n, d = y.shape

    class Model(BayesianGPLVM):  # as GPyTorch's Bayesian GP-LVM tutorial builds it
        def __init__(self):
            batch = torch.Size([d])
            z = torch.randn(d, inducing, 3, dtype=torch.float64)
            q_u = gpytorch.variational.CholeskyVariationalDistribution(inducing, batch_shape=batch)
            q_f = gpytorch.variational.VariationalStrategy(self, z, q_u, learn_inducing_locations=True)
            prior = gpytorch.priors.NormalPrior(torch.zeros(n, 3, dtype=torch.float64),
                                                torch.ones(n, 3, dtype=torch.float64))
            x_init = torch.nn.Parameter(torch.linalg.svd(y, full_matrices=False)[0][:, :3] * n ** 0.5)
            super().__init__(VariationalLatentVariable(n, d, 3, x_init, prior), q_f)
            self.mean_module = gpytorch.means.ZeroMean()
            self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=3))

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    model = Model().double()
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([d])).double()
    mll = gpytorch.mlls.VariationalELBO(likelihood, model, num_data=n)

    def step():
        model.zero_grad()
        output = model(model.sample_latent_variable())
        loss = -mll(output, y.T).sum()
        loss.backward()

    return _median_seconds(step)


def gpy_bgplvm(data: np.ndarray, inducing: int) -> float:
    import GPy

    model = GPy.models.BayesianGPLVM(data, 3, num_inducing=inducing)
    point = model.optimizer_array.copy()
    return _median_seconds(lambda: model._objective_grads(point))


RUNNERS = {"torch-gpdm": ours, "gpytorch": gpytorch_bgplvm, "gpy": gpy_bgplvm}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--inducing", type=int, default=200)
    parser.add_argument("--frames", type=int, nargs="+", default=[20000])
    parser.add_argument("--only", nargs="+", choices=sorted(RUNNERS), default=sorted(RUNNERS))
    args = parser.parse_args()
    for label, data in datasets(args.frames).items():
        for package in args.only:
            try:
                seconds = RUNNERS[package](data, args.inducing)
            except ImportError as error:
                emit(NAME, package=package, data=label, skipped=f"not installed here ({error})")
                continue
            except MemoryError:
                emit(NAME, package=package, data=label, skipped="out of memory")
                continue
            emit(NAME, package=package, data=label, inducing=args.inducing,
                 seconds_per_evaluation=round(seconds, 4))


if __name__ == "__main__":
    main()
