"""Fitting: it learns a known synthetic cycle better than PCA + linear dynamics, both schedules
decrease the objective, fits on real data stay finite, the reference walk reaches the original
code's optimum, and numerical trouble ends in a typed error or a recovery, never NaN parameters.

Known values: the synthetic cycle is generated here; the baseline (PCA + least-squares VAR) is
implemented here in numpy; the target -3549.27 is what the original MATLAB code reaches
(PROVENANCE.md of wang_gpdm_reference); final objectives are re-evaluated with ``reference_gpdm``.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from torch_gpdm import GPDM, GPDMNumericalError, JitterWarning, NotPositiveDefiniteError
from torch_gpdm.datasets import load_amc, load_bat_csv
from torch_gpdm.lbfgs import LBFGS
from torch_gpdm.linalg import safe_cholesky
from torch_gpdm.training import fit, weight_options

import reference_gpdm as ref
from conftest import require_file

pytestmark = pytest.mark.filterwarnings("ignore:.*constant data columns:UserWarning")

WALK_AMC = "cmu_mocap_walk/07_01-walk.amc"
BAT_CSV = "bat_brown_aeml_kinematics/BatData_Riskin_Cynopterus_05.csv"
BAT_MARKERS = ["shdR", "elbR", "wstR", "mcp3R", "ip3R", "t3R", "t4R"]  # t4R has occlusion gaps
ORIGINAL_CODE_OPTIMUM = -3549.27  # the original code after 100 x 10 SCG iterations


def params_finite(model: GPDM) -> bool:
    return all(torch.isfinite(p).all() for p in model.parameters())


def check_fit(model: GPDM, result) -> list[float]:
    history = result.history.objective
    assert result.model is model
    assert len(history) == result.history.rounds + 1 >= 2
    assert all(math.isfinite(v) for v in history), history
    assert history[-1] < history[0]
    assert params_finite(model)
    assert float(model.obs_kernel.params[1].detach()) == 1.0  # the amplitude stays fixed
    return history


def reference_objective(model: GPDM, balance=1.0) -> float:
    a = model.to_wang()
    return ref.neg_log_posterior(a["Y"], a["X"], a["theta"], a["thetad"], a["w"], a["segments"], a["model_type"], balance)


# ------------------------------------------------------------------- a known cycle
def pca_var_forecast(train: list[np.ndarray], q: int, order: int, steps: int) -> np.ndarray:
    """Baseline: PCA to q dims, least-squares VAR(order) with intercept on the PCA latents,
    rolled forward ``steps`` frames from the end of the last training sequence, mapped back."""
    stacked = np.concatenate(train)
    mean = stacked.mean(axis=0)
    _, _, vt = np.linalg.svd(stacked - mean, full_matrices=False)
    basis = vt[:q].T
    latents = [(s - mean) @ basis for s in train]
    rows, targets = [], []
    for z in latents:
        for t in range(order, len(z)):
            rows.append(np.concatenate([z[t - k] for k in range(1, order + 1)] + [[1.0]]))
            targets.append(z[t])
    coef, *_ = np.linalg.lstsq(np.array(rows), np.array(targets), rcond=None)
    history = list(latents[-1][-order:])
    out = []
    for _ in range(steps):
        row = np.concatenate([history[-k] for k in range(1, order + 1)] + [[1.0]])
        history.append(row @ coef)
        out.append(history[-1])
    return np.array(out) @ basis.T + mean


def rmse(a, b) -> float:
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


@pytest.mark.parametrize("seed", [0, 1])
def test_cycle_forecast_beats_pca_linear_dynamics(seed):
    period, noise, horizon = 20, 0.02, 30  # horizon: 1.5 periods past the end of the training data
    sequences, _, _ = ref.circle_cycle(seed, period=period, noise=noise, lengths=(90, 70))
    train = [sequences[0], sequences[1][:-horizon]]
    held_out = sequences[1][-horizon:]

    model = GPDM(train, 3)  # default: second order, velocity, linear + RBF
    result = fit(model, rounds=20, iterations=10)
    check_fit(model, result)
    predicted, variance = model.project(model.mean_trajectory(horizon))
    assert predicted.shape == (horizon, 12) and torch.isfinite(variance).all()
    gpdm_error = rmse(predicted.numpy(), held_out)

    baselines = {f"VAR({o}) q={q}": rmse(pca_var_forecast(train, q, o, horizon), held_out) for o in (1, 2) for q in (2, 3)}
    best = min(baselines.values())
    assert gpdm_error < 0.5 * best, (gpdm_error, baselines)
    assert gpdm_error < 5 * noise, (gpdm_error, baselines)  # close to the noise level
    # and it is a real forecast: much better than predicting the mean frame
    assert gpdm_error < 0.2 * rmse(np.concatenate(train).mean(0), held_out)


@pytest.mark.parametrize("schedule", ["joint", "alternating"])
@pytest.mark.parametrize("balance", [1.0, "auto"])
def test_schedules_and_balance_decrease_objective(schedule, balance):
    sequences, _, _ = ref.circle_cycle(3, lengths=(40, 30), D=8)
    model = GPDM(sequences, 2, order=1, output="position") if schedule == "alternating" else GPDM(sequences, 2)
    start = float(model.neg_log_posterior(balance).detach())
    result = fit(model, schedule=schedule, balance=balance, rounds=5, iterations=5)
    history = check_fit(model, result)
    lam = 8 / 2 if balance == "auto" else 1.0
    assert result.history.balance == lam and result.history.schedule == schedule
    assert history[-1] < start
    # the history is the objective at the fitted parameters, by an independent computation
    assert history[-1] == pytest.approx(reference_objective(model, lam), rel=1e-9)
    assert (model.w > 0).all() and torch.isfinite(model.w).all()


def test_fit_without_w_updates_keeps_w():
    sequences, _, _ = ref.circle_cycle(4, lengths=(40,), D=6)
    model = GPDM(sequences, 2)
    w0 = model.w.detach().clone()
    check_fit(model, fit(model, rounds=3, iterations=5, update_w=False))
    assert torch.equal(model.w.detach(), w0)
    assert model.log_w.requires_grad  # restored after the fit


@pytest.mark.parametrize("inducing", [None, 12])  # the exact fit's hand-written gradient, and autograd
def test_parameters_fixed_after_construction_stay_put_and_the_rest_move(inducing):
    sequences, _, _ = ref.circle_cycle(4, lengths=(40,), D=6)
    model = GPDM(sequences, 2, inducing=inducing)
    model.dyn_kernel.fix("beta", "gamma")
    model.obs_kernel.fix("beta")
    assert model.obs_kernel.fixed == ("amp", "beta")  # amp was fixed by the constructor: both now
    dyn0, obs0 = model.dyn_kernel.log_params.detach().clone(), model.obs_kernel.log_params.detach().clone()
    check_fit(model, fit(model, rounds=3, iterations=5))
    dyn, obs = model.dyn_kernel.log_params.detach(), model.obs_kernel.log_params.detach()
    held = [model.dyn_kernel.names.index(n) for n in ("beta", "gamma")]
    free = [i for i in range(dyn.numel()) if i not in held]
    assert torch.equal(dyn[held], dyn0[held]) and not torch.equal(dyn[free], dyn0[free])
    assert torch.equal(obs[1:], obs0[1:]) and obs[0] != obs0[0]  # [gamma, amp, beta]: gamma alone moves
    with pytest.raises(ValueError, match="cannot fix unknown parameters"):
        model.obs_kernel.fix("lengthscale")


@pytest.mark.parametrize("update_w", [True, False])
@pytest.mark.parametrize("inducing", [None, 12])
def test_learned_w_moves_and_the_objective_falls(update_w, inducing):
    model = _cycle_model(inducing=inducing)
    w0 = model.w.detach().clone()
    check_fit(model, fit(model, rounds=5, iterations=10, update_w=update_w, learn_w=True))
    assert not torch.allclose(model.w.detach(), w0)
    assert model.log_w.requires_grad  # restored after the fit


def test_learned_w_converges_to_the_closed_form():
    """``ln w`` alone in the fit's L-BFGS block and closure, from a perturbed w, to convergence:
    there w must be the closed-form maximiser of ``docs/gpdm-objective.md`` (what ``update_w``
    computes) and the autograd gradient for ``ln w`` vanish. A wrong hand-written gradient for
    ``ln w`` would stop it elsewhere. (The whole fit with ``learn_w=True`` does not converge here:
    once the fit holds its noise precisions on the box edge instead of stalling there, the
    observation kernel's lengthscale keeps shrinking, still -0.08 a round after 1000 rounds.)"""
    from torch_gpdm.training import FitHistory, _lbfgs, _Objective

    sequences, _, _ = ref.circle_cycle(5, lengths=(50,), D=6)
    model = GPDM(sequences, 2)
    fit(model, rounds=20, iterations=10)
    with torch.no_grad():
        model.log_w.add_(0.3 * torch.randn(model.log_w.shape, generator=torch.Generator().manual_seed(0),
                                           dtype=model.log_w.dtype))
    closure = _Objective(model, [model.log_w], 1.0, FitHistory("joint", 1.0, "lbfgs"))
    _lbfgs([model.log_w], 100).step(closure)
    learned = model.w.detach().clone()
    model.zero_grad()
    model.neg_log_posterior(1.0, boxed_priors=True).backward()
    assert float(model.log_w.grad.abs().max()) < 1e-6
    model.update_w()
    torch.testing.assert_close(learned, model.w.detach(), rtol=1e-8, atol=0.0)


def test_learned_w_is_refused_for_a_data_parallel_fit():
    model = _cycle_model()
    model.shard = object()  # stands in for torch_gpdm.distributed's shard: refused before any work
    with pytest.raises(ValueError, match="learn_w is for fits on one process"):
        fit(model, learn_w=True)


@pytest.mark.parametrize("case", ["exact", "sparse", "beta at the box", "alternating", "learned w"])
def test_each_rounds_objective_is_the_models_objective(case):
    """The objective recorded after a round (taken from the optimiser's last value when the round
    rejected nothing) is the model's objective there, re-evaluated independently (the numpy
    reference for exact models), including when a hyperparameter is held at the box's edge."""
    model = _cycle_model(inducing=12 if case == "sparse" else None)
    if case == "beta at the box":
        with torch.no_grad():
            model.obs_kernel.log_params[2] = math.log(1e6) + 1.0  # beyond the box: projected onto its edge
    recorded = []

    def callback(round_index, objective):
        again = reference_objective(model) if case != "sparse" else float(model.neg_log_posterior().detach())
        recorded.append((objective, again))

    fit(model, rounds=6, iterations=5, schedule="alternating" if case == "alternating" else "joint",
        learn_w=case == "learned w", callback=callback)
    assert len(recorded) >= 2
    # With beta on the box, K_Y's condition number is ~1.7e7: two correct evaluations may differ by
    # cond * eps ~ 2e-9 relative (1.1e-10 seen on an AVX-512 machine, against the numpy reference).
    tolerance = 1e-9 if case == "beta at the box" else 1e-10
    for objective, again in recorded:
        assert objective == pytest.approx(again, rel=tolerance)
    if case == "beta at the box":
        assert float(model.obs_kernel.log_params[2]) <= math.log(1e6)


def test_fit_rejects_bad_options():
    sequences, _, _ = ref.circle_cycle(4, lengths=(30,), D=6)
    model = GPDM(sequences, 2)
    with pytest.raises(ValueError, match="schedule"):
        fit(model, schedule="sgd")
    with pytest.raises(ValueError, match="weights must be one of"):
        weight_options("adam")
    assert weight_options("lbfgs") == {"update_w": False, "learn_w": True}
    with pytest.raises(ValueError, match="rounds"):
        fit(model, rounds=0)
    with pytest.raises(ValueError, match="balance"):
        fit(model, balance="foo")
    with pytest.raises(ValueError, match="threads"):
        fit(model, threads=0)


@pytest.mark.parametrize(("threads", "during"), [("auto", 1), (None, 3), (2, 2)])
def test_fit_threads_apply_during_the_fit_and_are_restored(threads, during):
    sequences, _, _ = ref.circle_cycle(4, lengths=(30,), D=6)  # 29 frames: a small fit
    model = GPDM(sequences, 2)
    seen = []
    previous = torch.get_num_threads()
    torch.set_num_threads(3)
    try:
        fit(model, rounds=2, iterations=2, threads=threads, callback=lambda *_: seen.append(torch.get_num_threads()))
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(previous)
    assert seen and set(seen) == {during}


# ---------------------------------------------------------------------- real data
def test_reference_walk_reaches_original_optimum(walk):
    model = GPDM(walk["Y"], 3, center=False)  # the original's initialisation and defaults
    assert model.wang_model_type == (0, 1, 5)
    result = fit(model, rounds=60, iterations=10)
    history = check_fit(model, result)
    assert history[-1] <= ORIGINAL_CODE_OPTIMUM, history[-1]
    assert history[-1] == pytest.approx(reference_objective(model), rel=1e-9)


def test_fit_on_reference_walk_balanced(walk):
    model = GPDM(walk["Y"], 3, center=False)
    check_fit(model, fit(model, balance="auto", rounds=5, iterations=10, schedule="alternating"))


def test_fit_on_cmu_walk_amc():
    data = load_amc(require_file(WALK_AMC))
    frames = data.sequences[0][::2]  # 60 Hz, as the GPDM demos use it
    model = GPDM(frames, 3)
    result = fit(model, rounds=8, iterations=10)
    check_fit(model, result)
    assert result.history.final_objective == pytest.approx(reference_objective(model), rel=1e-9)


@pytest.mark.parametrize("gaps", ["split", "interpolate"])
def test_fit_on_bat_markers(gaps):
    data = load_bat_csv(require_file(BAT_CSV), markers=BAT_MARKERS, gaps=gaps)
    assert len(data.sequences) > 1  # the gaps in t4R cut the trial
    sequences = [s[::2] for s in data.sequences]  # every 2nd frame keeps the fit short
    model = GPDM(sequences, 3)
    assert model.lengths.numel() == len(sequences)
    check_fit(model, fit(model, rounds=6, iterations=10, schedule="alternating" if gaps == "split" else "joint"))


# ---------------------------------------------------------------- numerical trouble
def test_safe_cholesky_jitter_and_failure():
    singular = torch.ones(6, 6, dtype=torch.float64)
    with pytest.warns(JitterWarning, match="jitter"):
        factor = safe_cholesky(singular, what="test kernel")
    assert torch.isfinite(factor).all()
    torch.testing.assert_close(factor @ factor.T, singular, atol=1e-6, rtol=0)
    indefinite = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    with pytest.raises(NotPositiveDefiniteError, match="test kernel.*not positive definite.*(remove|fewer)"):
        safe_cholesky(indefinite, what="test kernel")
    for i, j in [(1, 1), (2, 0)]:  # NaN anywhere in the lower triangle (the part Cholesky reads)
        nan = torch.eye(3, dtype=torch.float64)
        nan[i, j] = float("nan")
        with pytest.raises(NotPositiveDefiniteError):
            safe_cholesky(nan, what="test kernel")
    inf = torch.eye(3, dtype=torch.float64)
    inf[1, 1] = float("inf")
    with pytest.raises(NotPositiveDefiniteError, match="NaN or inf"):
        safe_cholesky(inf, what="test kernel")
    assert issubclass(NotPositiveDefiniteError, GPDMNumericalError)


@pytest.mark.parametrize("where", [(1, 1), (2, 0)])
def test_safe_cholesky_names_nan(where):
    nan = torch.eye(3, dtype=torch.float64)
    nan[where] = float("nan")
    with pytest.raises(NotPositiveDefiniteError, match="NaN"):
        safe_cholesky(nan, what="test kernel")


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_duplicate_frames_and_near_zero_noise(dtype):
    """Identical latent rows and beta = 1e6: the kernels are (nearly) singular. The model must
    either factor them (with a JitterWarning) and fit to finite values, or raise
    NotPositiveDefiniteError; never NaN."""
    rng = np.random.default_rng(0)
    X = np.repeat(rng.standard_normal((10, 2)), 4, axis=0)  # every frame four times
    Y = np.tanh(X @ rng.standard_normal((2, 6)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model = GPDM(torch.tensor(Y, dtype=dtype), 2, X=torch.tensor(X, dtype=dtype),
                         theta=[1.0, 1.0, 1e6], thetad=[0.9, 1.0, 0.1, 1e6])
            value = model.neg_log_posterior()
            assert torch.isfinite(value)
            result = fit(model, rounds=3, iterations=5)
        except NotPositiveDefiniteError as error:
            assert "positive definite" in str(error)
            return
    check_fit(model, result)
    for w in caught:
        if issubclass(w.category, RuntimeWarning):
            assert issubclass(w.category, JitterWarning), w


def _cycle_model(seed=5, inducing=None):
    sequences, _, _ = ref.circle_cycle(seed, lengths=(50,), D=6)
    return GPDM(sequences, 2, inducing=inducing)


def _corrupt_every(monkeypatch, model, period: int, corrupt) -> None:
    """Make every ``period``-th optimiser evaluation of the objective return ``corrupt(value)``."""
    original = model.neg_log_posterior
    calls = {"n": 0}

    def corrupted(*args, **kwargs):
        value = original(*args, **kwargs)
        if kwargs.get("boxed_priors"):  # only the optimiser's evaluations
            calls["n"] += 1
            if calls["n"] % period == 0:
                return corrupt(value)
        return value

    monkeypatch.setattr(model, "neg_log_posterior", corrupted)


def test_transient_nan_objective_is_rejected(monkeypatch):
    """NaN at some trial points of the line search: the fit backs off and recovers."""
    model = _cycle_model()
    _corrupt_every(monkeypatch, model, 3, lambda value: value * float("nan"))
    result = fit(model, rounds=5, iterations=5)
    check_fit(model, result)
    assert result.history.failed_evaluations > 0


def test_nan_gradient_is_rejected(monkeypatch):
    model = _cycle_model()
    # finite value, NaN gradient
    _corrupt_every(monkeypatch, model, 4, lambda value: value + 0.0 * torch.sqrt(-model.X.sum().abs() - 1.0))
    result = fit(model, rounds=4, iterations=5)
    check_fit(model, result)
    assert result.history.failed_evaluations > 0


def test_non_finite_initial_objective_raises(monkeypatch):
    model = _cycle_model()
    monkeypatch.setattr(model, "neg_log_posterior", lambda *a, **k: torch.tensor(float("inf"), dtype=torch.float64))
    with pytest.raises(GPDMNumericalError, match="initial"):
        fit(model, rounds=2, iterations=2)
    assert params_finite(model)


def test_diverged_step_restores_last_finite_state(monkeypatch):
    """An optimiser step that leaves NaN in the latents: GPDMNumericalError with advice, and the
    model is back at the parameters of the last completed round."""
    model = _cycle_model()
    saved = {}
    original_step = LBFGS.step
    steps = {"n": 0}

    def poisoned_step(self, closure):
        out = original_step(self, closure)
        steps["n"] += 1
        if steps["n"] == 3:
            with torch.no_grad():
                model.X[0, 0] = float("nan")
        return out

    def remember(round_index, objective):
        saved[round_index] = {k: v.detach().clone() for k, v in model.state_dict().items()}

    monkeypatch.setattr(LBFGS, "step", poisoned_step)
    with pytest.raises(GPDMNumericalError, match="diverged.*restored.*(balance|fewer)"):
        fit(model, rounds=5, iterations=5, callback=remember)
    assert params_finite(model)
    last = saved[max(saved)]
    for name, tensor in model.state_dict().items():
        assert torch.equal(tensor, last[name]), name
    assert model.log_w.requires_grad


def test_persistent_nan_objective_raises_or_history_stays_finite(monkeypatch):
    """From some point on the objective is NaN everywhere (parameters stay finite). The fit must
    end with GPDMNumericalError, or return a finite history; it must not report NaN as success."""
    model = _cycle_model()
    original = model.neg_log_posterior
    calls = {"n": 0}

    def broken(*args, **kwargs):
        calls["n"] += 1
        value = original(*args, **kwargs)
        return value * float("nan") if calls["n"] > 8 else value

    monkeypatch.setattr(model, "neg_log_posterior", broken)
    try:
        result = fit(model, rounds=5, iterations=5)
    except GPDMNumericalError as error:
        assert "diverged" in str(error) and "balance" in str(error)
        assert params_finite(model)
        return
    assert params_finite(model)
    assert all(math.isfinite(v) for v in result.history.objective), result.history.objective


def test_a_log_hyperparameter_on_the_box_edge_pointing_out_is_held():
    """The rule entry by entry: on the upper edge a descent direction outwards (negative gradient)
    is zeroed, inwards kept; the mirror on the lower edge; inside the box nothing changes."""
    from torch_gpdm.constraints import LOG_LOWER, LOG_UPPER
    from torch_gpdm.training import hold_at_box

    values = torch.tensor([LOG_UPPER, LOG_UPPER, LOG_LOWER, LOG_LOWER, 0.0], dtype=torch.float64)
    grad = torch.tensor([-2.0, 3.0, 4.0, -5.0, -6.0], dtype=torch.float64)
    assert hold_at_box(values, grad).tolist() == [0.0, 3.0, 0.0, -5.0, -6.0]
    inside, slope = torch.tensor([0.5, -0.5], dtype=torch.float64), grad[:2]
    assert hold_at_box(inside, slope) is slope


def test_the_fits_closure_holds_a_noise_precision_on_the_box_edge():
    """A 120-frame synthetic flight fitted 30 rounds: its dynamics noise precision is on the upper
    edge (ln 1e6) and the objective's gradient there points out of the box, where the boxed
    objective is flat. The closure L-BFGS sees gives that entry zero and every other entry the
    hand-written gradient's value (a stall there looked like convergence: README, box edge)."""
    from torch_gpdm.constraints import LOG_UPPER
    from torch_gpdm.datasets import synthetic_bat_flight
    from torch_gpdm.objective import objective_and_gradients
    from torch_gpdm.training import FitHistory, _Objective

    model = GPDM(synthetic_bat_flight(120).sequences, latent_dim=3)
    fit(model, rounds=30, progress=False)
    assert float(model.dyn_kernel.log_params[-1]) >= LOG_UPPER
    _, raw = objective_and_gradients(model, 1.0, boxed_priors=True)
    assert float(raw["dyn_kernel.log_params"][-1]) < 0  # outwards
    params = [model.X, model.obs_kernel.log_params, model.dyn_kernel.log_params]
    _Objective(model, params, 1.0, FitHistory("joint", 1.0, "closed-form"))()
    assert float(model.dyn_kernel.log_params.grad[-1]) == 0.0
    torch.testing.assert_close(model.dyn_kernel.log_params.grad[:-1], raw["dyn_kernel.log_params"][:-1],
                               rtol=1e-12, atol=0)
    torch.testing.assert_close(model.X.grad, raw["X"], rtol=1e-12, atol=0)
