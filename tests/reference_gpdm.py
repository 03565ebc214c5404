"""An independent plain-numpy (float64) GPDM, written straight from ``docs/gpdm-objective.md``.

It shares no code with ``torch_gpdm``: dynamics pairs are built with explicit loops per
sequence, log-determinants come from ``numpy.linalg.slogdet`` and every ``K^-1 b`` from
``numpy.linalg.solve``. The tests use it as the source of known values; it is itself
checked against the published reference value of the original MATLAB code.
(It also holds ``circle_cycle``, a known synthetic cycle, which does not touch ``torch_gpdm``.)

Storage follows the original code: ``theta = [gamma, amp, beta]``; ``thetad`` is
``[gamma, amp, beta]`` (kernel 1, RBF), ``[lin, beta]`` (kernel 2, linear) or
``[lin, gamma, amp, beta]`` (kernel 5, linear + RBF); ``segments`` are 1-based first rows;
``model_type = (input, output, kernel)`` with input 0 = ``[x_{t-1}, x_{t-2}]``,
1 = ``[x_{t-1}, x_{t-1} - x_{t-2}]``, 2 = ``x_{t-1}``; output 0 = position, 1 = velocity.
"""

from __future__ import annotations

import math

import numpy as np

KAPPA_SQ = 1e6
LOW, HIGH = 1e-6, 1e6
LN_2PI = math.log(2.0 * math.pi)


def clamp(params) -> np.ndarray:
    """Hyperparameters as the kernels see them: clamped to ``[1e-6, 1e6]``."""
    return np.clip(np.asarray(params, dtype=np.float64).ravel(), LOW, HIGH)


def _sqdist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty((a.shape[0], b.shape[0]))
    for i in range(a.shape[0]):
        diff = b - a[i]
        out[i] = (diff * diff).sum(axis=1)
    return out


def rbf_cross(a, b, gamma, amp) -> np.ndarray:
    return amp * np.exp(-0.5 * gamma * _sqdist(np.atleast_2d(a), np.atleast_2d(b)))


def obs_cross(a, b, theta) -> np.ndarray:
    """Noise-free observation kernel ``amp exp(-gamma/2 |a-b|^2)``."""
    gamma, amp, _ = clamp(theta)
    return rbf_cross(a, b, gamma, amp)


def obs_gram(X, theta) -> np.ndarray:
    beta = clamp(theta)[2]
    return obs_cross(X, X, theta) + np.eye(len(X)) / beta


def dyn_cross(a, b, thetad, kernel: int) -> np.ndarray:
    """Noise-free dynamics kernel between rows of ``a`` and ``b`` for kernel code 1, 2 or 5."""
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    p = clamp(thetad)
    if kernel == 1:
        gamma, amp, _ = p
        return rbf_cross(a, b, gamma, amp)
    if kernel == 2:
        lin, _ = p
        return lin * (a @ b.T)
    if kernel == 5:
        lin, gamma, amp, _ = p
        return lin * (a @ b.T) + rbf_cross(a, b, gamma, amp)
    raise ValueError(kernel)


def dyn_noise(thetad) -> float:
    return 1.0 / clamp(thetad)[-1]


def dyn_gram(U, thetad, kernel: int) -> np.ndarray:
    return dyn_cross(U, U, thetad, kernel) + np.eye(len(U)) * dyn_noise(thetad)


def bounds(segments, n: int) -> list[tuple[int, int]]:
    """0-based ``(first, last)`` rows (inclusive) of each sequence from 1-based ``segments``."""
    starts = [int(round(s)) - 1 for s in np.asarray(segments, dtype=np.float64).ravel()]
    ends = [s - 1 for s in starts[1:]] + [n - 1]
    return list(zip(starts, ends))


def order_of(input_code: int) -> int:
    return 1 if input_code == 2 else 2


def dyn_input(prev, before, input_code: int) -> np.ndarray:
    """One dynamics input ``u_t`` from ``x_{t-1}`` and ``x_{t-2}``."""
    if input_code == 2:
        return np.array(prev, dtype=np.float64)
    if input_code == 0:
        return np.concatenate([prev, before])
    if input_code == 1:
        return np.concatenate([prev, prev - before])
    raise ValueError(input_code)


def dynamics_pairs(X, segments, model_type):
    """``U (Np, d)``, ``V (Np, q)``, built sequence by sequence with explicit loops."""
    X = np.asarray(X, dtype=np.float64)
    inp, out, _ = (int(c) for c in np.asarray(model_type).ravel())
    order = order_of(inp)
    U, V = [], []
    for s, e in bounds(segments, len(X)):
        for t in range(s + order, e + 1):
            before = X[t - 2] if order == 2 else None
            U.append(dyn_input(X[t - 1], before, inp))
            V.append(X[t] - X[t - 1] if out == 1 else X[t].copy())
    return np.array(U), np.array(V)


def _gauss_columns(K, B) -> tuple[float, float]:
    """``(logdet K, sum_k b_k' K^-1 b_k)`` for the columns of ``B``."""
    sign, logdet = np.linalg.slogdet(K)
    assert sign > 0, "kernel matrix not positive definite"
    quad = float((B * np.linalg.solve(K, B)).sum())
    return float(logdet), quad


def resolve_balance(balance, D: int, q: int) -> float:
    return D / q if balance == "auto" else float(balance)


def log_posterior_terms(Y, X, theta, thetad, w, segments, model_type, balance=1.0) -> dict:
    """``L_Y``, ``L_dyn`` (unbalanced), the thetad prior and the objective ``-(L_Y + L_X)``."""
    Y = np.asarray(Y, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64).ravel()
    theta = np.asarray(theta, dtype=np.float64).ravel()
    thetad = np.asarray(thetad, dtype=np.float64).ravel()
    inp, _, kernel = (int(c) for c in np.asarray(model_type).ravel())
    N, D = Y.shape
    q = X.shape[1]
    lam = resolve_balance(balance, D, q)

    logdet_y, quad_y = _gauss_columns(obs_gram(X, theta), Y * w)
    L_Y = (
        -0.5 * D * N * LN_2PI
        - 0.5 * D * logdet_y
        - 0.5 * quad_y
        + N * np.log(w).sum()
        - np.log(theta).sum()
        + D * math.log(2.0)
        - 0.5 * D * math.log(2.0 * math.pi * KAPPA_SQ)
        - 0.5 / KAPPA_SQ * (w * w).sum()
    )

    U, V = dynamics_pairs(X, segments, model_type)
    Np = len(U)
    logdet_x, quad_x = _gauss_columns(dyn_gram(U, thetad, kernel), V)
    L_dyn = -0.5 * q * Np * LN_2PI - 0.5 * q * logdet_x - 0.5 * quad_x
    for s, _ in bounds(segments, N):
        L_dyn += -0.5 * q * LN_2PI - 0.5 * float(X[s] @ X[s])
        if order_of(inp) == 2:
            step = X[s + 1] - X[s]
            L_dyn += -0.5 * q * LN_2PI - 0.5 * float(step @ step)
    thetad_prior = -np.log(thetad).sum()
    L_X = lam * L_dyn + thetad_prior
    return {"L_Y": L_Y, "L_dyn": L_dyn, "thetad_prior": thetad_prior, "objective": -(L_Y + L_X)}


def neg_log_posterior(Y, X, theta, thetad, w, segments, model_type, balance=1.0) -> float:
    return float(log_posterior_terms(Y, X, theta, thetad, w, segments, model_type, balance)["objective"])


def closed_form_w(Y, X, theta) -> np.ndarray:
    """``w_d = sqrt(N / (y_d' K_Y^-1 y_d + 1/kappa^2))``."""
    Y = np.asarray(Y, dtype=np.float64)
    K = obs_gram(np.asarray(X, dtype=np.float64), theta)
    quad = (Y * np.linalg.solve(K, Y)).sum(axis=0)
    return np.sqrt(len(Y) / (quad + 1.0 / KAPPA_SQ))


# ----------------------------------------------------------------------------- prediction
def dyn_predict(X, segments, model_type, thetad, query_inputs):
    """Dynamics GP output mean ``(M, q)`` and variance ``(M,)`` at inputs ``(M, d)``:
    ``mu = V' K^-1 k(u)``, ``var = k(u,u) + 1/beta - k' K^-1 k``."""
    kernel = int(np.asarray(model_type).ravel()[2])
    U, V = dynamics_pairs(X, segments, model_type)
    K = dyn_gram(U, thetad, kernel)
    query_inputs = np.atleast_2d(query_inputs)
    mean = np.empty((len(query_inputs), V.shape[1]))
    var = np.empty(len(query_inputs))
    for i, u in enumerate(query_inputs):
        k = dyn_cross(u[None], U, thetad, kernel)[0]
        solved = np.linalg.solve(K, k)
        mean[i] = V.T @ solved
        var[i] = dyn_cross(u[None], u[None], thetad, kernel)[0, 0] + dyn_noise(thetad) - k @ solved
    return mean, var


def one_step(X, segments, model_type, thetad, prev, before=None):
    """Next-state mean ``(M, q)`` and variance ``(M,)`` from ``x_{t-1}``, ``x_{t-2}`` rows."""
    inp, out, _ = (int(c) for c in np.asarray(model_type).ravel())
    prev = np.atleast_2d(np.asarray(prev, dtype=np.float64))
    before = None if before is None else np.atleast_2d(np.asarray(before, dtype=np.float64))
    U = np.array([dyn_input(prev[i], None if before is None else before[i], inp) for i in range(len(prev))])
    mean, var = dyn_predict(X, segments, model_type, thetad, U)
    return (prev + mean if out == 1 else mean), var


def mean_trajectory(X, segments, model_type, thetad, steps: int, start):
    """Mean prediction ``(steps, q)`` rolled forward from ``start (order, q)``."""
    inp = int(np.asarray(model_type).ravel()[0])
    hist = [np.asarray(s, dtype=np.float64) for s in np.atleast_2d(start)]
    out = []
    for _ in range(steps):
        before = hist[-2] if order_of(inp) == 2 else None
        mean, _ = one_step(X, segments, model_type, thetad, hist[-1], before)
        hist.append(mean[0])
        out.append(mean[0])
    return np.array(out)


def obs_predict(Y, X, theta, w, column_mean, latents):
    """Observation mean ``Y' K_Y^-1 k(x) + mean`` ``(M, D)`` and variance
    ``(k(x,x) + 1/beta - k' K^-1 k) / w_d^2`` ``(M, D)``."""
    Y = np.asarray(Y, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64).ravel()
    K = obs_gram(X, theta)
    beta = clamp(theta)[2]
    latents = np.atleast_2d(latents)
    mean = np.empty((len(latents), Y.shape[1]))
    var = np.empty((len(latents), Y.shape[1]))
    for i, x in enumerate(latents):
        k = obs_cross(x[None], X, theta)[0]
        solved = np.linalg.solve(K, k)
        mean[i] = Y.T @ solved + np.asarray(column_mean).ravel()
        scalar = obs_cross(x[None], x[None], theta)[0, 0] + 1.0 / beta - k @ solved
        var[i] = scalar / w**2
    return mean, var


def trajectory_log_prob(X, segments, model_type, thetad, trajectory) -> float:
    """``sum_t log N(x_t; mean_t, var_t I)`` over ``t >= order`` of a ``(T, q)`` trajectory."""
    inp = int(np.asarray(model_type).ravel()[0])
    order = order_of(inp)
    traj = np.asarray(trajectory, dtype=np.float64)
    q = traj.shape[1]
    total = 0.0
    for t in range(order, len(traj)):
        before = traj[t - 2] if order == 2 else None
        mean, var = one_step(X, segments, model_type, thetad, traj[t - 1], before)
        r = traj[t] - mean[0]
        total += -0.5 * q * math.log(2 * math.pi * var[0]) - 0.5 * float(r @ r) / var[0]
    return total


# ------------------------------------------------------------------------ synthetic data
def circle_cycle(seed: int = 0, *, period: float = 20.0, D: int = 12, lengths=(90, 70), phases=(0.0, 1.3),
                 noise: float = 0.02, offset: float = 3.0):
    """A known periodic cycle: ``x(t) = (cos 2 pi t / period, sin 2 pi t / period)`` mapped to
    ``D`` dimensions by the fixed smooth nonlinear map ``y = sin(x A + b) C + offset``, plus
    Gaussian noise. Returns ``(sequences [(T_i, D)], latents [(T_i, 2)], clean [(T_i, D)])``."""
    rng = np.random.default_rng(seed)
    A = 1.5 * rng.standard_normal((2, D))
    b = rng.uniform(0.0, 2.0 * np.pi, D)
    C = rng.standard_normal((D, D)) / np.sqrt(D)
    sequences, latents, clean = [], [], []
    for length, phase in zip(lengths, phases):
        t = np.arange(length)
        x = np.stack([np.cos(2 * np.pi * t / period + phase), np.sin(2 * np.pi * t / period + phase)], axis=1)
        y = np.sin(x @ A + b) @ C + offset
        latents.append(x)
        clean.append(y)
        sequences.append(y + noise * rng.standard_normal(y.shape))
    return sequences, latents, clean
