"""The leapfrog integrator, physically: a harmonic oscillator's energy and exact time reversal.

Known values are analytic: for ``H = k x^2 / 2 + p^2 / 2`` the exact flow is a rotation with
angular frequency ``sqrt(k)``, and leapfrog's energy error is ``O(eps^2)`` without drift.
"""

from __future__ import annotations

import math

import pytest
import torch

from torch_gpdm.mcmc.integrator import hamiltonian, leapfrog

STIFFNESS = torch.tensor([1.0, 4.0, 0.25], dtype=torch.float64)  # three independent oscillators


def oscillator(x):
    """``log p(x) = -k x^2 / 2`` for a batch ``(C, 3)`` and its gradient."""
    return -0.5 * (STIFFNESS * x * x).sum(-1), -STIFFNESS * x


def start(chains=2):
    generator = torch.Generator().manual_seed(3)
    x = torch.randn(chains, 3, dtype=torch.float64, generator=generator)
    p = torch.randn(chains, 3, dtype=torch.float64, generator=generator)
    return x, p


@pytest.mark.parametrize("eps", [0.1, 0.05])
def test_energy_is_conserved_to_second_order_without_drift(eps):
    x, p = start()
    h0 = hamiltonian(oscillator(x)[0], p, 1.0)
    errors = []
    for _ in range(400):  # 400 short integrations of 5 steps each: about 30 periods at eps=0.1
        end = leapfrog(x, p, oscillator, eps, 5)
        x, p = end.position, end.momentum
        errors.append((hamiltonian(end.log_prob, p, 1.0) - h0).abs().max())
    errors = torch.stack(errors)
    # The shadow Hamiltonian bounds the error by ~ eps^2 k^2 |x|^2 / 8; it stays bounded (no drift).
    assert errors.max() < 0.6 * eps**2 * float(h0.max())
    assert errors[-100:].max() < 1.5 * errors[:100].max()


def test_energy_error_scales_with_step_size_squared():
    x, p = start()
    h0 = hamiltonian(oscillator(x)[0], p, 1.0)
    worst = []
    for eps in (0.08, 0.04):
        end = leapfrog(x, p, oscillator, eps, round(8.0 / eps))
        worst.append(float((hamiltonian(end.log_prob, end.momentum, 1.0) - h0).abs().max()))
    assert worst[0] / worst[1] == pytest.approx(4.0, rel=0.35)


def test_trajectory_follows_the_exact_flow():
    x, p = start()
    eps, steps = 1e-3, 1500
    end = leapfrog(x, p, oscillator, eps, steps)
    omega, t = STIFFNESS.sqrt(), eps * steps
    exact_x = x * torch.cos(omega * t) + p / omega * torch.sin(omega * t)
    exact_p = -x * omega * torch.sin(omega * t) + p * torch.cos(omega * t)
    assert torch.allclose(end.position, exact_x, atol=1e-5)
    assert torch.allclose(end.momentum, exact_p, atol=1e-5)


def test_time_reversal_returns_exactly_to_the_start():
    x, p = start(4)
    forward = leapfrog(x, p, oscillator, torch.tensor([0.1, 0.2, 0.3, 0.05], dtype=torch.float64), 50)
    back = leapfrog(forward.position, -forward.momentum, oscillator,
                    torch.tensor([0.1, 0.2, 0.3, 0.05], dtype=torch.float64), 50)
    assert torch.allclose(back.position, x, atol=1e-12, rtol=0)
    assert torch.allclose(-back.momentum, p, atol=1e-12, rtol=0)


def test_mass_matrix_scales_the_flow():
    """With ``M^-1 = m`` the oscillator's frequency becomes ``sqrt(k m)``."""
    x, p = start()
    inverse_mass = torch.tensor([2.0, 0.5, 1.0], dtype=torch.float64)
    eps, steps = 1e-3, 1000
    end = leapfrog(x, p, oscillator, eps, steps, inverse_mass=inverse_mass)
    omega, t = (STIFFNESS * inverse_mass).sqrt(), eps * steps
    exact_x = x * torch.cos(omega * t) + p * inverse_mass / omega * torch.sin(omega * t)
    assert torch.allclose(end.position, exact_x, atol=1e-5)


def test_a_chain_hitting_nan_is_frozen_and_flagged_the_others_go_on():
    def nan_beyond_one(x):
        lp, grad = oscillator(x)
        return torch.where(x[:, 0] > 1.0, math.nan, lp), grad

    x = torch.tensor([[0.9, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    p = torch.tensor([[5.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    end = leapfrog(x, p, nan_beyond_one, 0.1, 10)
    assert end.finite.tolist() == [False, True]
    assert torch.isfinite(end.position).all() and torch.isfinite(end.log_prob).all()
    assert end.position[0, 0] <= 1.0
    alone = leapfrog(x[1:], p[1:], oscillator, 0.1, 10)
    assert torch.equal(end.position[1], alone.position[0])


def test_bad_step_count_is_named():
    x, p = start()
    with pytest.raises(ValueError, match="n_steps"):
        leapfrog(x, p, oscillator, 0.1, 0)
